"""Benchmark of exact filtering on the reference workload (issues 2 and 6).

Workload: ``B`` plans of ``T=256`` steps, ``K=16`` actions, ``M=8`` failure
models (5 objects: vision x5, localization, gripper, external), one 3-symbol
channel per model (the benchmark spec of :func:`hhmm_jax.sampling.reference_spec`),
uniformly random int8 symbols on active steps (``-1`` on passive ones), default
parameters. Output: per-step P(u = faulty) ``[B, T, M]`` (float32 unless a row
says otherwise).

Variants (``--variants``):

- ``exact``: :func:`hhmm_jax.inference.filter_exact` (the reference path; it
  also returns p_low, per-action values and log-likelihoods).
- ``scan``, ``scan_u4``, ...: :func:`hhmm_jax.fast.filter_fast` with the lax.scan (``engine="xla"``)
  engine (``_uN``: ``unroll=N``), p_up only.
- ``pallas``, ``pallas_bf16``, ``pallas_end``: the Pallas GPU kernel, p_up
  per step in float32 / bfloat16, or only p_up at each action's end; further
  options as suffixes (``pallas_end_bb32_pf_u2``: 32 plans a program, prefetch,
  2 steps a loop iteration; see :func:`pallas_variant`).
- ``pallas_mosaic``, ``pallas_mosaic_end``, ...: the same filter by the Mosaic GPU kernel
  (:func:`hhmm_jax.fast_mosaic.filter_mosaic`, Hopper GPUs), with the options that apply to it.
- ``dynamax``: ``dynamax.hidden_markov_model.hmm_filter`` vmapped over the
  ``B*M`` flattened 4-state chains, on prebuilt ``[T-1, 4, 4]`` transition
  matrices and ``[T, 4]`` log-likelihoods (building them is not timed).
- ``numpy``: a vectorised NumPy float64 4x4 forward pass (small B only).

For each, it reports the compile time, the median of ``--repeat`` timed calls
(after a warm-up, with ``block_until_ready``) as plans/s, the compiled
program's memory (XLA memory analysis: arguments + outputs + temporaries) and,
on a GPU, the device's running ``peak_bytes_in_use``, next to the bytes of the
inputs the variant reads and of its outputs, and the largest difference from
``exact`` (or from the NumPy reference where ``exact`` was not run).

Usage::

    PYTHONPATH=. python benchmarks/bench_inference.py --sizes 1e3,1e4 --out bench_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.fast import choose_engine, filter_fast
from hhmm_jax.fast_mosaic import filter_mosaic
from hhmm_jax.inference import filter_exact
from hhmm_jax.params import default_params
from hhmm_jax.sampling import reference_spec, reference_structure


# ---- workload ---------------------------------------------------------------------------------------

def make_workload(B: int, T: int = 256, K: int = 16, M: int = 8, seed: int = 0, unique: int = 32768):
    """The reference workload as a NumPy :class:`PlanBatch` (vectorised).

    Plan structures (object classes, action order and durations) are drawn for
    ``min(B, unique)`` plans and repeated cyclically (building structures is
    the slow part on the host); the symbols are drawn fresh for every plan.
    """
    spec = reference_spec()
    rng = np.random.default_rng(seed)
    n = min(B, unique)
    sk = reference_structure(rng, n, T, K, M)
    if B > n:
        idx = np.arange(B) % n
        sk = PlanBatch(*(x[idx] for x in sk))
    raw = np.frombuffer(rng.bytes(B * T * M), np.uint8).reshape(B, T, M, 1)
    sym = np.where(sk.active[..., None], (raw % 3).astype(np.int8), np.int8(-1))   # uniform on {0, 1, 2}
    return spec, sk._replace(symbols=sym)


def slim(batch: PlanBatch) -> PlanBatch:
    """The fields the fast path reads (``masks='derive'``); the ``[B, T, M]`` masks dropped."""
    return batch._replace(active=None, boundary=None, step_mask=None)


def nbytes(tree) -> int:
    return int(sum(np.dtype(x.dtype).itemsize * int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree)))


# ---- dynamax inputs and NumPy reference ----------------------------------------------------------------

@jax.jit
def dynamax_inputs(params, batch):
    """Per-lane ``pi [L, 4]``, transitions ``[L, T-1, 4, 4]`` and log-likelihoods ``[L, T, 4]``."""
    f32 = jnp.float32
    g = jnp.clip(batch.model_group, 0, None)
    pi_up, A_up = jnp.asarray(params.pi_up, f32)[g], jnp.asarray(params.A_up, f32)[g]
    pi_low, A_low = jnp.asarray(params.pi_low, f32)[g], jnp.asarray(params.A_low, f32)[g]
    em = jnp.asarray(params.emission, f32)[g][:, :, 0]                  # [B, M, 2, V] (C = 1)
    pi = (pi_up[..., :, None] * pi_low).reshape(*g.shape, 4)             # [B, M, 4]
    eye_u = jnp.eye(2, dtype=f32)
    low = (eye_u[:, None, :, None] * A_low[..., :, :, None, :]).reshape(*g.shape, 4, 4)
    up = jnp.broadcast_to(A_up[..., :, None, :, None] * pi_low[..., None, None, :, :],
                          (*g.shape, 2, 2, 2, 2)).reshape(*g.shape, 4, 4)
    start_m = jnp.broadcast_to(pi[..., None, :], (*g.shape, 4, 4))
    act, bnd = batch.active, batch.boundary                              # [B, T, M]
    first = bnd & (jnp.cumsum(bnd, axis=1) == 1)
    A = jnp.where(first[..., None, None], start_m[:, None],
                  jnp.where(bnd[..., None, None], up[:, None],
                            jnp.where(act[..., None, None], low[:, None], jnp.eye(4, dtype=f32))))
    A = jnp.moveaxis(A, 2, 1)[:, :, 1:]                                  # [B, M, T-1, 4, 4]
    y = jnp.moveaxis(batch.symbols[..., 0].astype(jnp.int32), 2, 1)       # [B, M, T]
    lik = jnp.take_along_axis(em[:, :, None], jnp.clip(y, 0, None)[..., None, None], axis=-1)[..., 0]  # [B,M,T,2]
    ll = jnp.where((y >= 0)[..., None], jnp.log(lik), 0.0)
    ll = jnp.tile(ll, (1, 1, 1, 2))                                       # state 2u+z -> z
    L = g.shape[0] * g.shape[1]
    return pi.reshape(L, 4), A.reshape(L, *A.shape[2:]), ll.reshape(L, *ll.shape[2:])


def numpy_filter(params, batch: PlanBatch) -> np.ndarray:
    """Float64 NumPy reference: explicit 4x4 transitions per lane and step, p_up ``[B, T, M]``."""
    B, T, K, M, C = batch.shape
    p = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params)
    g = np.clip(np.asarray(batch.model_group), 0, None)
    pi = (p.pi_up[g][..., :, None] * p.pi_low[g]).reshape(B, M, 4)
    low = np.zeros((B, M, 4, 4))
    up = np.zeros((B, M, 4, 4))
    for u in range(2):
        for z in range(2):
            for u2 in range(2):
                for z2 in range(2):
                    if u == u2:
                        low[..., 2 * u + z, 2 * u2 + z2] = p.A_low[g][..., u, z, z2]
                    up[..., 2 * u + z, 2 * u2 + z2] = p.A_up[g][..., u, u2] * p.pi_low[g][..., u2, z2]
    em = p.emission[g]                                                    # [B, M, C, 2, V]
    act, bnd = np.asarray(batch.active), np.asarray(batch.boundary)
    started = np.zeros((B, M), bool)
    alpha = pi.copy()
    out = np.zeros((B, T, M))
    valid = np.asarray(batch.step_mask)[:, :, None] & np.asarray(batch.model_mask)[:, None, :]
    for t in range(T):
        a_t, b_t = act[:, t], bnd[:, t]
        s_t = b_t & ~started
        pred = np.where(a_t[..., None], np.einsum("bms,bmst->bmt", alpha, low), alpha)
        pred = np.where(b_t[..., None], np.einsum("bms,bmst->bmt", alpha, up), pred)
        pred = np.where(s_t[..., None], pi, pred)
        lik = np.ones((B, M, 2))
        for c in range(C):
            y = np.asarray(batch.symbols)[:, t, :, c].astype(np.int64)
            e = np.take_along_axis(em[:, :, c], np.clip(y, 0, None)[..., None, None], axis=-1)[..., 0]
            lik *= np.where((y >= 0)[..., None], e, 1.0)
        joint = pred * np.tile(lik, (1, 1, 2))
        cn = joint.sum(-1, keepdims=True)
        ok = a_t[..., None] & (cn > 0)
        alpha = np.where(ok, joint / np.where(ok, cn, 1.0), pred)
        started |= b_t
        out[:, t] = np.where(valid[:, t], alpha[..., 2] + alpha[..., 3], 0.0)
    return out


# ---- timing -------------------------------------------------------------------------------------------

def _memory_analysis(compiled) -> int | None:
    try:
        ma = compiled.memory_analysis()
        return int(ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
                   - getattr(ma, "alias_size_in_bytes", 0))
    except Exception:
        return None


def _peak_bytes() -> int | None:
    try:
        st = jax.devices()[0].memory_stats()
        return int(st["peak_bytes_in_use"]) if st and "peak_bytes_in_use" in st else None
    except Exception:
        return None


def time_jitted(fn, args, repeat: int):
    """(compile_s, median_s, all_s, out, program_bytes) of a jitted ``fn(*args)``."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))          # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), times, out, _memory_analysis(compiled)


VARIANTS = {
    # name: (kind, kwargs)
    "scan": ("fast", dict(engine="xla")),
    "scan_u2": ("fast", dict(engine="xla", unroll=2)),
    "scan_c256": ("fast", dict(engine="xla", chunk_plans=256)),
    "scan_c4096": ("fast", dict(engine="xla", chunk_plans=4096)),
    "scan_nochunk": ("fast", dict(engine="xla", chunk_plans=None)),
    "scan_u4": ("fast", dict(engine="xla", unroll=4)),
    "scan_u8": ("fast", dict(engine="xla", unroll=8)),
    "scan_end": ("fast", dict(engine="xla", outputs=("p_up_action_end",))),
    # Viterbi (hhmm_jax.fast_viterbi): all ViterbiResult fields; checked against viterbi_exact's log_prob
    "viterbi_exact": ("viterbi", dict(reference=True)),      # hhmm_jax.inference.viterbi_exact
    "viterbi_scan": ("viterbi", dict(engine="xla")),
    "viterbi_pallas": ("viterbi", dict(engine="pallas")),
    "viterbi_pallas_u2": ("viterbi", dict(engine="pallas", unroll=2)),
    "viterbi_pallas_u4": ("viterbi", dict(engine="pallas", unroll=4)),
}


PALLAS_EXAMPLES = ("pallas", "pallas_bf16", "pallas_end", "pallas_end_bb32", "pallas_end_bb32_pf_u2",
                   "pallas_bb32_w8", "pallas_u1_div", "pallas_mosaic", "pallas_mosaic_end")


def pallas_variant(name: str):
    """``("fast", kwargs)`` of a Pallas filter variant named ``pallas`` + ``_``-separated options, else
    ``None``: ``end`` (p_up at each action's end only), ``bf16`` (bfloat16 output), ``bbN`` (N plans a
    program), ``wN`` (N warps a program), ``pf`` (prefetch), ``uN`` (N steps a loop iteration), ``rcp``
    / ``div`` (``fast_reciprocal`` on / off). Options left out take :func:`filter_fast`'s defaults
    (``pallas_u1_div`` is the kernel as it was before those defaults changed). ``mosaic``: ``("mosaic",
    kwargs)`` of :func:`~hhmm_jax.fast_mosaic.filter_mosaic` (not ``wN`` or ``pf``)."""
    parts = name.split("_")
    if parts[0] != "pallas":
        return None
    kw, mosaic = dict(engine="pallas"), False
    for opt in parts[1:]:
        num = opt[2:] if opt.startswith("bb") else opt[1:]
        if not opt:
            return None
        elif opt == "mosaic":
            mosaic = True
        elif opt == "end":
            kw["outputs"] = ("p_up_action_end",)
        elif opt == "bf16":
            kw["out_dtype"] = jnp.bfloat16
        elif opt == "pf":
            kw["prefetch"] = True
        elif opt in ("rcp", "div"):
            kw["fast_reciprocal"] = opt == "rcp"
        elif opt[:2] == "bb" and num.isdigit():
            kw["block_plans"] = int(num)
        elif opt[0] in "wu" and num.isdigit():
            kw["num_warps" if opt[0] == "w" else "unroll"] = int(num)
        else:
            return None
    if mosaic:
        del kw["engine"]
        return None if {"num_warps", "prefetch"} & set(kw) else ("mosaic", kw)
    return "fast", kw


def variant(name: str):
    """``(kind, kwargs)`` of a variant name (:data:`VARIANTS` or :func:`pallas_variant`), else ``None``."""
    return VARIANTS.get(name) or pallas_variant(name)


def run_viterbi(B, batch_np, variants, repeat, params, max_exact, record):
    """The Viterbi rows (full batch: the result's -1 conventions read the batch's masks)."""
    from hhmm_jax.fast_viterbi import choose_engine as choose_viterbi, viterbi_fast
    from hhmm_jax.inference import viterbi_exact
    dev = jax.devices()[0]
    ref = None
    for name in variants:
        kw = variant(name)[1]
        if name == "viterbi_exact" and B > max_exact:
            continue
        full = jax.device_put(batch_np, dev)
        fn = viterbi_exact if kw.get("reference") else (lambda p, b, kw=kw: viterbi_fast(p, b, **kw))
        try:
            c, med, ts, out, pb = time_jitted(fn, (params, full), repeat)
        except Exception as e:
            record(name, None, None, [], None, nbytes(full), None, None, f"failed: {type(e).__name__}: {str(e)[:300]}")
            continue
        err = None if ref is None else float(jnp.max(jnp.abs(out.log_prob - ref) / jnp.maximum(1.0, jnp.abs(ref))))
        if ref is None:
            ref = out.log_prob
        engine = ("exact", "reference") if kw.get("reference") else choose_viterbi(params, full, kw["engine"])
        record(name, c, med, ts, pb, nbytes(full), nbytes(out), err,
               f"engine={engine[0]} ({engine[1]}); max_abs_err = max relative log_prob difference from the first row")
        del out, full


def run_size(B, variants, repeat, params, max_exact, max_dynamax, max_numpy, log, whole=None, interpret=False):
    batch_np = PlanBatch(*(x[:B] for x in whole)) if whole is not None else make_workload(B)[1]
    rows = []
    sb = slim(batch_np)
    ref_up = None          # (source, array on device)
    dev = jax.devices()[0]

    def record(name, compile_s, med, times, prog_bytes, in_bytes, out_bytes, err, note=""):
        row = dict(B=B, variant=name, compile_s=compile_s, median_s=med, times_s=times,
                   plans_per_s=B / med if med else None, program_bytes=prog_bytes, peak_bytes=_peak_bytes(),
                   input_bytes=in_bytes, output_bytes=out_bytes, max_abs_err=err, note=note)
        rows.append(row)
        log(row)

    vit = [v for v in variants if variant(v) and variant(v)[0] == "viterbi"]
    order = [v for v in variants if v not in ("exact", "dynamax", "numpy") and v not in vit]
    # the exact path first (it is the reference the others are checked against)
    if "exact" in variants and B <= max_exact:
        full = jax.device_put(batch_np, dev)
        fn = lambda p, b: filter_exact(p, b)
        try:
            c, med, ts, out, pb = time_jitted(fn, (params, full), repeat)
            ref_up = ("exact", out.p_up)
            record("exact", c, med, ts, pb, nbytes(full), nbytes(out), 0.0, "all outputs (p_up, p_low, end, ll)")
            del out
        except Exception as e:  # e.g. out of memory at large B
            record("exact", None, None, [], None, nbytes(full), None, None, f"failed: {type(e).__name__}: {str(e)[:200]}")
        del full
    if "numpy" in variants and B <= max_numpy:
        t0 = time.perf_counter()
        ref = numpy_filter(params, batch_np)
        med = time.perf_counter() - t0
        err = float(np.max(np.abs(np.asarray(ref_up[1]) - ref))) if ref_up else None
        if ref_up is None:
            ref_up = ("numpy", jnp.asarray(ref, jnp.float32))
        record("numpy", 0.0, med, [med], None, nbytes(batch_np), ref.nbytes, err, "float64, one run, vs exact")
    for name in order:
        kind, kw = variant(name)
        kw = dict(kw)
        outputs = kw.pop("outputs", ("p_up",))
        if interpret and (kind == "mosaic" or kw.get("engine") == "pallas"):
            kw["interpret"] = True
        b_dev = jax.device_put(sb, dev)
        filt = filter_mosaic if kind == "mosaic" else filter_fast
        fn = lambda p, b, kw=kw, outputs=outputs, filt=filt: filt(p, b, outputs=outputs, **kw)
        try:
            c, med, ts, out, pb = time_jitted(fn, (params, b_dev), repeat)
        except Exception as e:
            record(name, None, None, [], None, nbytes(b_dev), None, None, f"failed: {type(e).__name__}: {str(e)[:300]}")
            continue
        err = None
        if ref_up is not None:
            if out.p_up is not None:
                err = float(jnp.max(jnp.abs(out.p_up.astype(jnp.float32) - ref_up[1])))
            elif out.p_up_action_end is not None:
                T = batch_np.shape[1]
                idx = jnp.clip(jnp.asarray(batch_np.action_end) - 1, 0, T - 1)[:, :, None]
                ref_end = jnp.take_along_axis(ref_up[1], idx, axis=1)
                err = float(jnp.max(jnp.abs(out.p_up_action_end - ref_end)))
        if kind == "mosaic":
            engine = ("mosaic_gpu", "filter_mosaic")
        elif kw.get("interpret"):
            engine = ("pallas", "interpret mode")
        else:
            engine = choose_engine(params, sb, kw.get("engine", "auto"))
        record(name, c, med, ts, pb, nbytes(b_dev), nbytes(out), err,
               f"engine={engine[0]} ({engine[1]}) outputs={outputs} {kw} vs {ref_up and ref_up[0]}")
        if ref_up is None and out.p_up is not None and out.p_up.dtype == jnp.float32:
            ref_up = (name, out.p_up)       # no exact run at this size: later rows are checked against this one
        del out, b_dev
    if "dynamax" in variants and B <= max_dynamax:
        try:
            from dynamax.hidden_markov_model import hmm_filter
        except ImportError as e:
            record("dynamax", None, None, [], None, None, None, None, f"not installed: {e}")
        else:
            full = jax.device_put(batch_np, dev)
            pi, A, ll = jax.block_until_ready(dynamax_inputs(params, full))
            del full
            Bm = batch_np.shape[3]

            def dyn(pi, A, ll):
                post = jax.vmap(hmm_filter)(pi, A, ll)
                pr = post.filtered_probs                                  # [L, T, 4]
                return (pr[..., 2] + pr[..., 3]).reshape(B, Bm, -1).transpose(0, 2, 1)

            try:
                c, med, ts, out, pb = time_jitted(dyn, (pi, A, ll), repeat)
                err = float(jnp.max(jnp.abs(out - ref_up[1]))) if ref_up else None
                record("dynamax", c, med, ts, pb, nbytes((pi, A, ll)), nbytes(out), err,
                       "vmap(hmm_filter) over B*M chains, prebuilt [T-1,4,4] transitions")
                del out
            except Exception as e:
                record("dynamax", None, None, [], None, nbytes((pi, A, ll)), None, None,
                       f"failed: {type(e).__name__}: {str(e)[:200]}")
            del pi, A, ll
    if vit:
        run_viterbi(B, batch_np, vit, repeat, params, max_exact, record)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1e3,1e4", help="comma-separated plan counts, e.g. 1e3,1e4,1e5,1e6")
    ap.add_argument("--variants", default="exact,numpy,scan,dynamax",
                    help=f"comma-separated: exact, numpy, dynamax, {', '.join(VARIANTS)}, and Pallas filters "
                         f"named pallas[_mosaic][_end][_bf16][_bbN][_wN][_pf][_uN][_rcp] "
                         f"(e.g. {', '.join(PALLAS_EXAMPLES)})")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--max-exact", type=float, default=1e5, help="largest B for the exact path")
    ap.add_argument("--max-dynamax", type=float, default=1e5, help="largest B for dynamax")
    ap.add_argument("--max-numpy", type=float, default=1e3, help="largest B for the NumPy reference")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument("--interpret", action="store_true",
                    help="run the Pallas kernels in interpret mode (a CPU check of the variants; the timings "
                         "mean nothing)")
    args = ap.parse_args(argv)
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    for v in variants:
        if variant(v) is None and v not in ("exact", "dynamax", "numpy"):
            ap.error(f"unknown variant {v!r}")
    params = default_params(reference_spec())
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
    dev = jax.devices()[0]
    info = dict(device=str(getattr(dev, "device_kind", dev.platform)), platform=dev.platform,
                n_devices=jax.device_count(), jax=jax.__version__, host=platform.node(),
                cpu_count=os.cpu_count(), argv=sys.argv)
    print(json.dumps(info), flush=True)
    rows = []

    def log(row):
        print(json.dumps({k: v for k, v in row.items() if k != "times_s"}), flush=True)

    t0 = time.perf_counter()
    _, whole = make_workload(max(sizes))
    print(f"workload of {max(sizes)} plans built in {time.perf_counter() - t0:.1f} s", flush=True)
    for B in sizes:
        rows += run_size(B, variants, args.repeat, params, args.max_exact, args.max_dynamax, args.max_numpy, log,
                         whole, args.interpret)
    # the table
    print(f"\ndevice: {info['device']} ({info['platform']}), jax {info['jax']}")
    hdr = f"{'B':>8} {'variant':<16} {'plans/s':>10} {'median s':>9} {'compile s':>9} " \
          f"{'prog MB':>8} {'peak MB':>8} {'in+out MB':>9} {'max|err|':>9}"
    print(hdr)
    dyn = {r["B"]: r["plans_per_s"] for r in rows if r["variant"] == "dynamax" and r["plans_per_s"]}
    for r in rows:
        f = lambda x, s: (s % x) if x is not None else "-"
        io = (r["input_bytes"] or 0) + (r["output_bytes"] or 0)
        ratio = f"  x{r['plans_per_s'] / dyn[r['B']]:.1f} dynamax" if r["plans_per_s"] and r["B"] in dyn else ""
        print(f"{r['B']:>8} {r['variant']:<16} {f(r['plans_per_s'], '%10.3g'):>10} {f(r['median_s'], '%9.4f'):>9} "
              f"{f(r['compile_s'], '%9.2f'):>9} {f(r['program_bytes'] and r['program_bytes'] / 1e6, '%8.1f'):>8} "
              f"{f(r['peak_bytes'] and r['peak_bytes'] / 1e6, '%8.1f'):>8} {io / 1e6:>9.1f} "
              f"{f(r['max_abs_err'], '%9.2g'):>9}{ratio}"
              + (f"  [{r['note'][:60]}]" if r["note"].startswith(("failed", "not")) else "")
              + ("  [ran the scan engine]" if r["variant"].startswith("pallas") and "engine=xla" in r["note"] else ""))
    if args.out:
        from hhmm_jax.fileio import atomic_write_text
        atomic_write_text(args.out, json.dumps(dict(info=info, rows=rows), indent=1))


if __name__ == "__main__":
    main()
