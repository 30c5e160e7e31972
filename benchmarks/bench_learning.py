"""Benchmark of the learning package's EM (not a test).

1. Seconds per EM iteration of the general engine vs batch size (the
   reference workload of :func:`hhmm_jax.sampling.reference_workload`).
2. The flat workload side by side: N sequences of length T, 2 states,
   3 symbols, a fixed number of EM iterations: ours (the general engine on a
   batch built from the flat spec, one compiled while-loop) vs hmmlearn
   ``CategoricalHMM.fit`` vs dynamax ``CategoricalHMM.fit_em`` wrapped in ``jit``
   (skipped if dynamax does not import).

Usage::

    .venv/bin/python benchmarks/bench_learning.py [--N 10000] [--T 64] [--iters 10]
        [--dtype float32] [--repeats 3] [--out results.json]

Times are the best of ``--repeats`` runs after one warm-up (compile) run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import sys  # noqa: E402

import jax  # noqa: E402

# 64-bit mode only for a float64 run: dynamax's float32 fit breaks under x64 (its M-step promotes)
jax.config.update("jax_enable_x64", "float64" in sys.argv)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hhmm_jax.params import default_params  # noqa: E402
from hhmm_jax.sampling import reference_spec, reference_workload  # noqa: E402
from learning.em import fit_em  # noqa: E402
from learning.flat import flat_batch, flat_params, flat_spec  # noqa: E402


def _best(fn, repeats):
    fn()  # warm-up / compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_batch_sizes(sizes, iters, dtype, repeats, T=64, K=8, M=8, engines=("auto",), unique=1 << 16):
    """Seconds per EM iteration on the reference workload, per engine.

    The batch is validated, transferred and compiled for once per (size,
    engine) (:func:`learning.em.prepare_em`); the timed call is the compiled
    loop alone (:func:`learning.em.run_prepared`): ``iters`` E- and M-steps plus
    the final log-likelihood pass. Above ``unique`` plans the sampled plans
    are repeated (sampling a million plans on the host is the slow part; the
    E-step does not see the repetition).
    """
    from learning.em import choose_engine, prepare_em, run_prepared
    spec = reference_spec()
    init = default_params(spec)
    rows = []
    for B in sizes:
        first_fit = None   # the first engine's result at this size: the others are compared with it
        batch = reference_workload(jax.random.key(0), min(B, unique), T=T, K=K, M=M)
        batch = type(batch)(*(np.asarray(x) for x in batch))
        if B > unique:
            idx = np.arange(B) % unique
            batch = type(batch)(*(x[idx] for x in batch))
        for engine in engines:
            try:
                chosen, why = choose_engine(batch, None, jnp.dtype(dtype), engine)
                prep = prepare_em(init, batch, spec, tol=0.0, max_iter=iters, dtype=dtype, engine=engine,
                                  validate=B <= unique)
                t0 = time.perf_counter()
                fit = jax.block_until_ready(run_prepared(prep))
                first = time.perf_counter() - t0
                s = _best(lambda: jax.block_until_ready(run_prepared(prep).params), repeats)
            except Exception as e:  # noqa: BLE001 -- e.g. out of memory: record it and go on
                rows.append({"B": B, "T": T, "K": K, "M": M, "engine": engine, "error": f"{type(e).__name__}: "
                             f"{str(e)[:300]}"})
                print(f"  B={B:8d} engine={engine}: failed ({type(e).__name__}: {str(e)[:200]})")
                continue
            finally:
                prep = None
            ll = [float(x) for x in np.asarray(fit.log_likelihood)] + [float(fit.final_log_likelihood)]
            row = {"B": B, "T": T, "K": K, "M": M, "engine": chosen, "engine_reason": why,
                   "iters": iters, "first_call_s": first, "seconds": s, "seconds_per_iter": s / iters,
                   "log_likelihood": ll}
            if first_fit is None:
                first_fit = (chosen, fit)
            else:   # agreement with the first engine: same data, same start, same iterations
                diffs = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
                                               fit.params, first_fit[1].params)
                row["vs_engine"] = first_fit[0]
                row["max_abs_param_diff"] = max(jax.tree_util.tree_leaves(diffs))
                row["final_ll_rel_diff"] = abs(ll[-1] - float(first_fit[1].final_log_likelihood)) / abs(ll[-1])
            rows.append(row)
            print(f"  B={B:8d} T={T} K={K} M={M} engine={chosen:7s}: {s / iters * 1e3:9.2f} ms/iter "
                  f"({iters} iterations + final log-likelihood in {s:.3f} s; first call {first:.1f} s); "
                  f"log-likelihood {ll[0]:.6g} -> {ll[-1]:.6g}"
                  + (f"; vs {row['vs_engine']}: max |param diff| {row['max_abs_param_diff']:.2e}, "
                     f"final ll rel. diff {row['final_ll_rel_diff']:.2e}" if "vs_engine" in row else ""))
    return rows


def flat_data(N, T, seed=0):
    rng = np.random.default_rng(seed)
    start = np.array([0.7, 0.3])
    trans = np.array([[0.9, 0.1], [0.2, 0.8]])
    emis = np.array([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6]])
    z = np.zeros((N, T), int)
    z[:, 0] = rng.random(N) < start[1]
    for t in range(1, T):
        z[:, t] = rng.random(N) < trans[z[:, t - 1], 1]
    cdf = np.cumsum(emis, 1)
    y = (rng.random((N, T))[..., None] > cdf[z][..., :-1]).sum(-1)
    init = (np.array([0.5, 0.5]), np.array([[0.6, 0.4], [0.4, 0.6]]),
            np.array([[0.5, 0.3, 0.2], [0.2, 0.3, 0.5]]))
    return y, init


def bench_flat(N, T, iters, dtype, repeats):
    y, (s0, t0, e0) = flat_data(N, T)
    out = {}
    spec = flat_spec(3)
    batch = flat_batch(y, spec=spec)
    p0 = flat_params(s0, t0, e0)

    def ours():
        r = fit_em(p0, batch, spec, tol=0.0, max_iter=iters, reorder=False, dtype=dtype)
        jax.block_until_ready(r.params)
        return r

    out["ours"] = _best(ours, repeats)
    ll_ours = float(ours().log_likelihood[iters - 1])
    print(f"  ours    : {out['ours']:.3f} s  (last logL {ll_ours:.2f})")

    try:
        from hmmlearn import hmm

        X = y.reshape(-1, 1)
        lengths = np.full(N, T)

        def theirs():
            m = hmm.CategoricalHMM(n_components=2, n_features=3, init_params="", params="ste", n_iter=iters,
                                   tol=0.0, implementation="scaling")
            m.startprob_, m.transmat_, m.emissionprob_ = s0, t0, e0
            m.fit(X, lengths)
            return m

        out["hmmlearn"] = _best(theirs, 1)
        print(f"  hmmlearn: {out['hmmlearn']:.3f} s  (last logL {theirs().monitor_.history[-1]:.2f})")
    except ImportError:
        out["hmmlearn"] = None
        print("  hmmlearn: not installed")

    try:
        from dynamax.hidden_markov_model import CategoricalHMM

        dt = jnp.dtype(dtype)
        model = CategoricalHMM(num_states=2, emission_dim=1, num_classes=3)
        params, props = model.initialize(jax.random.key(0), initial_probs=jnp.asarray(s0, dt),
                                         transition_matrix=jnp.asarray(t0, dt),
                                         emission_probs=jnp.asarray(e0[:, None, :], dt))
        emissions = jnp.asarray(y[..., None])
        fit = jax.jit(lambda p, e: model.fit_em(p, props, e, num_iters=iters, verbose=False))

        def dyn():
            p, lps = fit(params, emissions)
            jax.block_until_ready(lps)
            return lps

        out["dynamax_jit"] = _best(dyn, repeats)
        print(f"  dynamax : {out['dynamax_jit']:.3f} s  (last log-prob {float(dyn()[-1]):.2f}, includes its prior)")
    except Exception as e:  # noqa: BLE001 -- optional dependency, any failure means "skip"
        out["dynamax_jit"] = None
        out["dynamax_error"] = f"{type(e).__name__}: {e}"
        print(f"  dynamax : skipped ({type(e).__name__}: {e})")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--N", type=int, default=10_000)
    ap.add_argument("--T", type=int, default=64)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="64,256,1024,4096")
    ap.add_argument("--ref-T", type=int, default=64, help="steps of the batch-size sweep's plans (default 64)")
    ap.add_argument("--ref-K", type=int, default=8, help="actions of the batch-size sweep's plans (default 8)")
    ap.add_argument("--sweep-iters", type=int, default=5, help="EM iterations timed per size in the sweep")
    ap.add_argument("--engines", default="auto", help="comma-separated E-step engines for the sweep: auto, xla, pallas")
    ap.add_argument("--no-flat", action="store_true", help="skip the flat hmmlearn/dynamax comparison")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    print(f"devices: {jax.devices()}, dtype {args.dtype}")
    print("EM seconds per iteration vs batch size (reference workload):")
    rows = bench_batch_sizes([int(float(s)) for s in args.sizes.split(",") if s], args.sweep_iters, args.dtype,
                             args.repeats, T=args.ref_T, K=args.ref_K,
                             engines=[e for e in args.engines.split(",") if e])
    flat = {}
    if args.no_flat:
        args_out(args, rows, flat)
        return 0
    print(f"flat workload N={args.N} T={args.T} 2 states 3 symbols, {args.iters} EM iterations:")
    flat = bench_flat(args.N, args.T, args.iters, args.dtype, args.repeats)
    print("\n| method | seconds | vs ours |\n|---|---|---|")
    for k in ("ours", "hmmlearn", "dynamax_jit"):
        v = flat.get(k)
        print(f"| {k} | {'-' if v is None else f'{v:.3f}'} | "
              f"{'-' if v is None else f'{v / flat['ours']:.2f}x'} |")
    args_out(args, rows, flat)
    return 0


def args_out(args, rows, flat):
    if args.out:
        doc = {"args": vars(args), "machine": platform.platform(), "cpu_count": os.cpu_count(),
               "devices": [str(d) for d in jax.devices()],
               "jax": jax.__version__, "batch_sizes": rows, "flat": flat}
        from hhmm_jax.fileio import atomic_write_text
        atomic_write_text(args.out, json.dumps(doc, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
