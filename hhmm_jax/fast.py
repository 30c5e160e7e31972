"""A fast exact filter for large plan batches.

:func:`filter_fast` computes the same filtered beliefs as
:func:`hhmm_jax.inference.filter_exact` (the reference, kept unchanged), with
the same conventions (see that module's docstring), but is organised for
throughput:

- **Layout.** The lanes of :mod:`hhmm_jax.lanes`: every model of every plan is
  a lane; the carry is the :class:`~hhmm_jax.chain.Belief` of ``[B, M]`` lane
  arrays plus the per-lane log-likelihood and "started" flag, so batch x
  models is the fastest axis and no ``[..., 2, 2]`` minor axes or einsums
  appear.
- **Masks from structure.** ``active`` and ``boundary`` are not read from the
  ``[B, T, M]`` masks of the batch: they are derived inside the loop from
  ``step_action [B, T]`` and a per-model bit mask of related actions
  (:func:`~hhmm_jax.lanes.step_masks`; ``K <= 31``; the batch invariants this
  relies on are in :mod:`hhmm_jax.lanes`). ``masks="given"`` reads the batch's
  ``active``/``boundary`` instead.
- **Per-model parameters** are gathered once per lane (no one-hot einsum over
  symbols): the log-emission of a channel is a select over its ``V`` symbols.
- **Numerics.** The step is :func:`hhmm_jax.chain.filter_step`, the reference's
  own (:func:`~hhmm_jax.lanes.lane_filter_step`): beliefs per u-block with the
  log-odds of ``u`` carried (compensated) beside them, emissions combined in
  the log domain, the log-likelihood summed with compensation.
- **Reduced outputs** on request: ``outputs=`` names the fields to compute
  (the others are ``None``), ``out_dtype=jnp.bfloat16`` halves the per-step
  output bytes.
- **Two engines** (:data:`ENGINES`). ``engine="xla"``: a ``lax.scan`` over time
  in plain XLA (every backend; ``unroll=`` is passed to the scan; on a CPU it
  runs over chunks of ~1024 plans one after another so that a chunk's carry
  stays in cache, ``chunk_plans=``). ``engine="pallas"``: a Pallas (Triton) GPU
  kernel, one program per block of plans, looping over time with the whole
  carry in registers, reading the symbols once and writing each output once
  (by default :data:`PALLAS_UNROLL` steps a loop iteration, ``unroll=``, and the
  normaliser's reciprocal by the GPU's 1-ulp instruction, ``fast_reciprocal=``);
  ``interpret=True`` runs it in Pallas' interpreter. ``engine="auto"`` picks
  Pallas on a GPU where it applies, else XLA. Where neither applies (float64,
  ``K > 31`` without given masks) it falls back to :func:`filter_exact`.

Everything is per-plan independent, so the functions are ``jit``-able and
work on batches sharded over the plan axis (see :mod:`hhmm_jax.sharding`).
"""

from __future__ import annotations

import functools
import warnings
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import marginals
from hhmm_jax.inference import FilterResult, check_compatible, check_param_values, filter_exact, resolve_dtype
from hhmm_jax.lanes import (MAX_K_BITS, block_size, check_unroll, default_chunk_plans, exact_reciprocal,
                            fori_unrolled, kernel_in_specs, kernel_inputs, kernel_lanes, kernel_reciprocal,
                            lane_filter_step, over_plan_chunks, pad_to_blocks, pallas_applicable, symbols_at,
                            triton_compiler_params)
from hhmm_jax.params import HHMMParams

ALL_OUTPUTS = ("p_up", "p_low", "p_up_action_end", "log_likelihood")
"""Fields of :class:`~hhmm_jax.inference.FilterResult` that :func:`filter_fast` can compute
(``log_likelihood`` also gives ``model_log_likelihood``)."""

PALLAS_UNROLL = 4
"""Time steps a loop iteration of the Pallas filter kernel by default (``unroll=None``); the
benchmarks behind the choice are in docs/benchmarks.md."""


# ---- engine 1: lax.scan over time on [B, M] lanes -------------------------------------------------------

def _scan_chunked(params, batch: PlanBatch, outputs, out_dtype, unroll, masks, chunk):
    """:func:`_scan_impl` over chunks of plans (:func:`over_plan_chunks`)."""
    return over_plan_chunks(lambda b: _scan_impl(params, b, outputs, out_dtype, unroll, masks), batch, chunk)


def _scan_impl(params, batch: PlanBatch, outputs, out_dtype, unroll, masks):
    B, T, K, M, C = batch.shape
    dtype = jnp.float32
    _, _, rel, lane, V = kernel_inputs(params, batch)           # lane [P, B, M]
    _, rows, _, bel0 = kernel_lanes(lane, rel, lane.shape[0], C, V)
    mm = batch.model_mask
    rel = rel if masks == "derive" else None
    sym_tm = jnp.moveaxis(batch.symbols, 1, 0)                 # [T, B, M, C] (int8)
    sa_tm = jnp.moveaxis(batch.step_action.astype(jnp.int32), 1, 0)   # [T, B]
    want_up, want_low = "p_up" in outputs or "p_up_action_end" in outputs, "p_low" in outputs
    want_ll = "log_likelihood" in outputs
    xs = {"sym": sym_tm, "sa": sa_tm}
    if masks == "given":
        xs["act"] = jnp.moveaxis(batch.active, 1, 0)
        xs["bnd"] = jnp.moveaxis(batch.boundary, 1, 0)

    def step(carry, x):
        bel, ll, comp, started, sa_prev = carry
        sa_t = x["sa"][:, None]
        ys = [x["sym"][..., c].astype(jnp.int32) for c in range(C)]
        bel, ll, comp, started, step_ok = lane_filter_step(bel, ll, comp, started, sa_t, sa_prev, rel, x.get("act"),
                                                     x.get("bnd"), ys, rows, V, want_ll)
        valid = step_ok & mm
        p_up, p_low = marginals(bel)
        out = {}
        if want_up:
            out["p_up"] = jnp.where(valid, p_up, 0.0).astype(out_dtype)
        if want_low:
            out["p_low"] = jnp.where(valid, p_low, 0.0).astype(out_dtype)
        return (bel, ll, comp, started, sa_t), out

    zeros = jnp.zeros((B, M), dtype)
    init = (bel0, zeros, zeros, jnp.zeros((B, M), bool), jnp.full((B, 1), -1, jnp.int32))
    (_, ll, _, _, _), ys = jax.lax.scan(step, init, xs, unroll=unroll)
    res = {k: jnp.moveaxis(v, 0, 1) for k, v in ys.items()}       # [B, T, M]
    if "p_up_action_end" in outputs:
        idx = jnp.clip(batch.action_end - 1, 0, T - 1)[:, :, None]
        end = jnp.take_along_axis(res["p_up"], idx, axis=1)
        res["p_up_action_end"] = jnp.where(batch.action_mask[:, :, None] & mm[:, None, :], end, 0.0).astype(out_dtype)
    if "log_likelihood" in outputs:
        mll = jnp.where(mm, ll, 0.0)
        res["log_likelihood"], res["model_log_likelihood"] = mll.sum(-1), mll
    return res


# ---- engine 2: a Pallas (Triton) kernel -----------------------------------------------------------------

def _pallas_kernel(sym_ref, sa_ref, rel_ref, prm_ref, amask_ref, *out_refs, T, K, C, V, P, flags, out_dtype,
                   prefetch=False, unroll=1, reciprocal=exact_reciprocal):
    want_up, want_low, want_end, want_ll = flags
    mm, rows, rel, bel0 = kernel_lanes(prm_ref, rel_ref, P, C, V)
    BB, M = rel.shape
    zeros = jnp.zeros((BB, M), jnp.float32)
    outs = list(out_refs)
    up_ref = outs.pop(0) if want_up else None
    low_ref = outs.pop(0) if want_low else None
    end_ref = outs.pop(0) if want_end else None
    ll_ref = outs.pop(0) if want_ll else None

    if want_end:
        from jax.experimental.pallas import triton as plgpu
        plan_i = jax.lax.broadcasted_iota(jnp.int32, (BB, M), 0)
        model_i = jax.lax.broadcasted_iota(jnp.int32, (BB, M), 1)
        # slots of actions the plan does not have are never scattered to: zero them (disjoint addresses,
        # so no ordering is needed against the scatters below)
        keep = (amask_ref[...] > 0)[:, :, None]                    # [BB, K, 1]
        plgpu.store(end_ref, jnp.zeros((BB, K, M), out_dtype), mask=jnp.broadcast_to(~keep, (BB, K, M)))

        def store_end(p_up, action, last):
            """p_up [BB, M] into its action's slot [b, action[b], m] where ``last`` (one masked store)."""
            slot = jnp.maximum(action, 0)
            plgpu.store(end_ref.at[plan_i, slot, model_i], p_up.astype(out_dtype), mask=last)

    def load(t):   # step t's action index [BB, 1] (scalar ref indexing: no value slicing) and symbols
        return sa_ref[:, t][:, None], symbols_at(sym_ref, t, C)

    def body(t, carry):
        bel, ll, comp, started, sa_prev, p_up_prev = carry[:6]
        if prefetch:   # step t's inputs were loaded by step t - 1; load step t + 1's before computing
            sa_t, ys = carry[6], list(carry[7])
            sa_next, ys_next = load(jnp.minimum(t + 1, T - 1))
        else:
            sa_t, ys = load(t)
        if want_end:
            # step t - 1 was the last of its action where step t's action differs: store its p_up now
            # (no look-ahead load of step t + 1's action; the plan's last step is stored after the loop)
            store_end(p_up_prev, sa_prev, (sa_prev >= 0) & (sa_t != sa_prev))
        bel, ll, comp, started, step_ok = lane_filter_step(bel, ll, comp, started, sa_t, sa_prev, rel, None, None, ys,
                                                     rows, V, want_ll, reciprocal)
        valid = step_ok & mm
        p_up, p_low = marginals(bel)
        p_up = jnp.where(valid, p_up, 0.0)
        if want_up:
            up_ref[:, t, :] = p_up.astype(out_dtype)
        if want_low:
            low_ref[:, t, :] = jnp.where(valid, p_low, 0.0).astype(out_dtype)
        new = (bel, ll, comp, started, jnp.broadcast_to(sa_t, (BB, M)), p_up)
        return new + (sa_next, tuple(ys_next)) if prefetch else new

    init = (bel0, zeros, zeros, jnp.zeros((BB, M), jnp.bool_), jnp.full((BB, M), -1, jnp.int32), zeros)
    if prefetch:
        sa0, ys0 = load(0)
        init = init + (sa0, tuple(ys0))
    carry = fori_unrolled(T, body, init, unroll)
    _, ll, _, started, sa_last, p_up_last = carry[:6]
    if want_end:
        store_end(p_up_last, sa_last, sa_last >= 0)   # the last step (T - 1) ends any action still running
    if want_ll:
        ll_ref[...] = jnp.where(mm, ll, 0.0)


def _pallas_impl(params, batch: PlanBatch, outputs, out_dtype, block_plans, num_warps, interpret=False,
                 prefetch=False, unroll=1, fast_reciprocal=False):
    from jax.experimental import pallas as pl
    B, T, K, M, C = batch.shape
    sym, sa, rel, lane, V = kernel_inputs(params, batch)
    P = lane.shape[0]
    BB = block_size(block_plans, B)
    B0 = B
    B, (sym, sa, rel, lane, amask) = pad_to_blocks(BB, sym, sa, rel, lane,
                                                   (batch.action_mask.astype(jnp.int32), 0, 0))
    flags = ("p_up" in outputs, "p_low" in outputs, "p_up_action_end" in outputs, "log_likelihood" in outputs)
    grid = (pl.cdiv(B, BB),)
    in_specs = kernel_in_specs(BB, T, M, C, P) + [pl.BlockSpec((BB, K), lambda i: (i, 0))]
    out_shape, out_specs = [], []
    if flags[0]:
        out_shape.append(jax.ShapeDtypeStruct((B, T, M), out_dtype))
        out_specs.append(pl.BlockSpec((BB, T, M), lambda i: (i, 0, 0)))
    if flags[1]:
        out_shape.append(jax.ShapeDtypeStruct((B, T, M), out_dtype))
        out_specs.append(pl.BlockSpec((BB, T, M), lambda i: (i, 0, 0)))
    if flags[2]:
        out_shape.append(jax.ShapeDtypeStruct((B, K, M), out_dtype))
        out_specs.append(pl.BlockSpec((BB, K, M), lambda i: (i, 0, 0)))
    if flags[3]:
        out_shape.append(jax.ShapeDtypeStruct((B, M), jnp.float32))
        out_specs.append(pl.BlockSpec((BB, M), lambda i: (i, 0)))
    kernel = functools.partial(_pallas_kernel, T=T, K=K, C=C, V=V, P=P, flags=flags, out_dtype=out_dtype,
                               prefetch=prefetch, unroll=unroll,
                               reciprocal=kernel_reciprocal(fast_reciprocal, interpret))
    kw = {}
    if not interpret:
        kw["compiler_params"] = triton_compiler_params(num_warps)
    outs = pl.pallas_call(kernel, out_shape=out_shape, grid=grid, in_specs=in_specs, out_specs=out_specs,
                          interpret=interpret, **kw)(sym, sa, rel, lane, amask)
    outs = [x[:B0] for x in outs]
    res = {}
    for name, f in zip(("p_up", "p_low", "p_up_action_end"), flags[:3]):
        if f:
            res[name] = outs.pop(0)
    if flags[3]:
        mll = outs.pop(0)
        res["log_likelihood"], res["model_log_likelihood"] = mll.sum(-1), mll
    return res


# ---- the engine vocabulary ------------------------------------------------------------------------------

ENGINES = ("auto", "xla", "pallas")
"""The ``engine=`` values of every fast entry point (:func:`filter_fast`,
:func:`~hhmm_jax.fast_viterbi.viterbi_fast`, the sharded ones, the E-step): ``"xla"``, a
``lax.scan`` in plain XLA (every backend); ``"pallas"``, the Pallas (Triton) GPU kernel
(``interpret=True``: in Pallas' interpreter, on any backend); ``"auto"``, Pallas on a GPU where
it applies, else XLA."""

RENAMED = {"scan": "engine='xla'", "pallas_interpret": "engine='pallas', interpret=True",
           "exact": "filter_exact / viterbi_exact (the reference path, no fast engine)"}
"""Old engine spellings and what replaces them (named by the errors of :func:`check_engine`)."""


def check_engine(engine, interpret=False) -> None:
    """``ValueError`` naming ``engine`` unless it is one of :data:`ENGINES` (an old spelling gets its
    replacement), or naming ``interpret`` unless it is a bool."""
    if isinstance(engine, str) and engine in RENAMED:
        raise ValueError(f"engine={engine!r} is now {RENAMED[engine]}")
    if not isinstance(engine, str) or engine not in ENGINES:
        raise ValueError(f"engine: {engine!r}; use one of {', '.join(repr(e) for e in ENGINES)} "
                         "(and interpret=True for the Pallas kernel in interpret mode)")
    if not isinstance(interpret, bool):
        raise ValueError(f"interpret: expected True or False, got {interpret!r}")


def rejects_method(fn):
    """``fn``, raising a ``TypeError`` that names the ``engine=`` spelling where called with the old
    ``method=`` keyword."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if "method" in kwargs:
            m = kwargs["method"]
            new = RENAMED.get(m, f"engine={m!r}") if isinstance(m, str) else "engine=..."
            raise TypeError(f"{fn.__name__}: method={m!r} is now {new}")
        return fn(*args, **kwargs)
    return wrapper


def with_scan_fallback(name: str, engine: str, chosen: str, run: Callable[[str], object]):
    """``run(chosen)``; if the automatically chosen Pallas kernel cannot be built or run here (its
    lowering is missing or fails), warn in one line and return ``run("xla")``, the XLA scan engine
    (same results to float32 rounding). An explicit ``engine="pallas"`` still raises."""
    if chosen != "pallas" or engine != "auto":
        return run(chosen)
    try:
        return run("pallas")
    except Exception as e:  # noqa: BLE001 -- any failure to lower, compile or launch the kernel
        warnings.warn(f"{name}: the Pallas kernel is unavailable here ({type(e).__name__}: {str(e)[:200]}); "
                      "using the XLA scan engine (engine='xla' skips the kernel, engine='pallas' raises)",
                      RuntimeWarning, stacklevel=3)
        return run("xla")


# ---- the public entry point -------------------------------------------------------------------------------

@functools.partial(jax.jit, static_argnames=("engine", "outputs", "out_dtype", "unroll", "masks",
                                             "block_plans", "num_warps", "interpret", "chunk_plans", "prefetch",
                                             "fast_reciprocal"))
def filter_jitted(params, batch, engine, outputs, out_dtype, unroll, masks, block_plans, num_warps, interpret,
                  chunk_plans, prefetch, fast_reciprocal=False):
    """The jitted core of :func:`filter_fast` on checked arguments, the engine already chosen
    (``"xla"`` or ``"pallas"``); lowering it shows the compiled program of one configuration."""
    if engine == "pallas":
        res = _pallas_impl(params, batch, outputs, out_dtype, block_plans, num_warps, interpret, prefetch, unroll,
                           fast_reciprocal)
    else:
        res = _scan_chunked(params, batch, outputs, out_dtype, unroll, masks, chunk_plans)
    return FilterResult(res.get("p_up") if "p_up" in outputs else None, res.get("p_low"),
                        res.get("p_up_action_end"), res.get("log_likelihood"), res.get("model_log_likelihood"))


OUT_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16))
"""The probability output dtypes of :func:`filter_fast`."""


def choose_engine(params: HHMMParams, batch: PlanBatch, engine: str = "auto", dtype=jnp.float32,
                  masks: str = "derive") -> tuple[str, str]:
    """The engine :func:`filter_fast` will use: ``("pallas" | "xla" | "exact", reason)`` (``"exact"``:
    float64, or ``K > 31`` with derived masks, run :func:`filter_exact`)."""
    check_engine(engine)
    B, T, K, M, C = batch.shape
    if jnp.dtype(dtype) != jnp.float32:
        return "exact", f"dtype {jnp.dtype(dtype)}: the fast engines are float32"
    if masks == "derive" and K > MAX_K_BITS:
        return "exact", f"K={K} > {MAX_K_BITS}: the related-action bit mask does not fit (pass masks='given')"
    if engine == "xla":
        return "xla", "asked for"
    ok, why = pallas_applicable(batch, params)
    if engine == "pallas":
        if not ok and masks == "derive":
            return "xla", f"Pallas does not apply: {why}"
        return ("pallas", "asked for") if masks == "derive" else ("xla", "Pallas needs masks='derive'")
    return ("pallas", "GPU") if ok and masks == "derive" else ("xla", why or "masks='given'")


def check_outputs(outputs: Sequence[str], out_dtype) -> tuple[tuple[str, ...], np.dtype]:
    """``(outputs, out_dtype)`` of a fast filter call, checked: the fields in :data:`ALL_OUTPUTS` order and
    the dtype one of :data:`OUT_DTYPES`; ``ValueError`` naming the argument otherwise."""
    unknown = set(outputs) - set(ALL_OUTPUTS)
    fields = tuple(o for o in ALL_OUTPUTS if o in set(outputs))
    if unknown or not fields:
        raise ValueError(f"outputs: unknown fields {sorted(unknown)}; choose from {ALL_OUTPUTS}")
    try:
        out_dt = jnp.dtype(out_dtype)
    except TypeError:
        out_dt = None
    if out_dt not in OUT_DTYPES:
        raise ValueError(f"out_dtype: {out_dtype!r} is not supported; use jnp.float32 or jnp.bfloat16 "
                         "(the probability outputs)")
    return fields, out_dt


@rejects_method
def filter_fast(params: HHMMParams, batch: PlanBatch, *, outputs: Sequence[str] = ALL_OUTPUTS,
                out_dtype=jnp.float32, engine: str = "auto", dtype=jnp.float32, unroll: int | None = None,
                masks: str = "derive", block_plans: int = 16, num_warps: int = 4,
                interpret: bool = False, chunk_plans: int | None = -1, prefetch: bool = False,
                fast_reciprocal: bool = True) -> FilterResult:
    """Filtered beliefs, as :func:`~hhmm_jax.inference.filter_exact`, computed faster.

    Args:
      params, batch: as for :func:`filter_exact`.
      outputs: the :class:`FilterResult` fields to compute (subset of :data:`ALL_OUTPUTS`);
        fields not asked for are ``None``. ``("p_up",)`` is the benchmark's output.
      out_dtype: dtype of the probability outputs (``float32`` or ``bfloat16``);
        the recursion itself is always float32.
      engine: :data:`ENGINES`: ``"auto"`` (Pallas on a GPU where it applies, else XLA; if the
        kernel cannot be built or run, a one-line warning and XLA: :func:`with_scan_fallback`),
        ``"xla"`` (the scan) or ``"pallas"`` (the kernel).
      dtype: ``float32`` (fast engines) or ``float64`` (falls back to :func:`filter_exact`).
      unroll: time steps a loop iteration: ``lax.scan`` unrolling of the scan engine,
        consecutive steps in one iteration of the Pallas kernel's time loop. ``None``
        (default): 1 for the scan, :data:`PALLAS_UNROLL` for the kernel.
      masks: ``"derive"`` (from ``step_action`` and ``related``; see the module
        docstring for the invariants) or ``"given"`` (read ``active``/``boundary``;
        scan engine only).
      block_plans, num_warps: Pallas launch shape (plans per program, warps per program).
      interpret: with ``engine="pallas"``, run the kernel in Pallas' interpreter (any backend).
      chunk_plans: the scan engine runs over consecutive chunks of about this many
        plans (a divisor of ``B``) one after the other, so that a chunk's carry
        stays in cache; ``None``/``0``: one chunk; ``-1`` (default): 1024 on a
        CPU, one chunk elsewhere.
      prefetch: the Pallas kernel loads step ``t + 1``'s symbols and action index
        while step ``t`` computes (software pipelining by hand). Same results.
      fast_reciprocal: the Pallas kernel normalises with the GPU's 1-ulp
        reciprocal instruction (``rcp.approx.ftz``) instead of a 2-ulp division
        (fewer instructions a lane step). ``False``: the division. Interpret
        mode always divides.
    """
    outputs, out_dt = check_outputs(outputs, out_dtype)
    if masks not in ("derive", "given"):
        raise ValueError(f"masks: {masks!r}; use 'derive' or 'given'")
    check_engine(engine, interpret)
    dtype = resolve_dtype(dtype)
    check_unroll(unroll, allow_none=True)
    check_compatible(params, batch)
    check_param_values(params)
    if interpret and engine == "pallas":
        chosen = "pallas"
    else:
        chosen, _ = choose_engine(params, batch, engine, dtype, masks)
    if chosen == "exact":
        full = filter_exact(params, batch, dtype=dtype)
        keep = {"p_up": "p_up" in outputs, "p_low": "p_low" in outputs,
                "p_up_action_end": "p_up_action_end" in outputs,
                "log_likelihood": "log_likelihood" in outputs, "model_log_likelihood": "log_likelihood" in outputs,
                "log_odds_action_end": "p_up_action_end" in outputs}
        return FilterResult(*(v if keep[k] else None for k, v in full._asdict().items()))
    def run(which: str) -> FilterResult:
        steps = (PALLAS_UNROLL if which == "pallas" else 1) if unroll is None else int(unroll)
        return filter_jitted(params, batch, which, outputs, out_dt, steps, masks, int(block_plans),
                             int(num_warps), bool(interpret), default_chunk_plans(chunk_plans), bool(prefetch),
                             bool(fast_reciprocal))
    return with_scan_fallback("filter_fast", engine, chosen, run)


__all__ = ["filter_fast", "filter_jitted", "choose_engine", "check_engine", "rejects_method", "with_scan_fallback",
           "ALL_OUTPUTS", "ENGINES", "RENAMED", "OUT_DTYPES", "PALLAS_UNROLL"]
