"""A fast exact filter for large plan batches (issue 6).

:func:`filter_fast` computes the same filtered beliefs as
:func:`hhmm_jax.inference.filter_exact` (the reference, kept unchanged), with
the same conventions (see that module's docstring), but is organised for
throughput:

- **Layout.** Every model of every plan is a "lane"; the carry is four
  ``[B, M]`` arrays (one per state ``(u, z)``) plus the per-lane
  log-likelihood and "started" flag, so batch x models is the fastest axis
  and no ``[..., 2, 2]`` minor axes or einsums appear.
- **Masks from structure.** ``active`` and ``boundary`` are not read from the
  ``[B, T, M]`` masks of the batch: they are derived inside the loop from
  ``step_action [B, T]`` and a per-model bit mask of related actions
  (``related [B, K, M]`` packed into one ``int32`` per model, ``K <= 31``).
  This relies on the batch invariants that :func:`~hhmm_jax.batch.build_batch`
  and :func:`~hhmm_jax.batch.validate_batch` guarantee: actions tile the plan's
  steps in order (so step ``t`` starts an action iff ``step_action[t] !=
  step_action[t-1]``), ``step_action`` is ``-1`` exactly off the plan's steps,
  and ``active``/``boundary`` equal :func:`~hhmm_jax.batch.derive_masks`.
  ``masks="given"`` reads the batch's ``active``/``boundary`` instead.
- **Per-model parameters** are gathered once per lane (no one-hot einsum over
  symbols): the log-emission of a channel is a select over its ``V``
  symbols.
- **Numerics.** The step is :func:`hhmm_jax.chain.filter_step`, the reference's
  own: beliefs per u-block with the log-odds of ``u`` carried (compensated)
  beside them, emissions combined in the log domain, the log-likelihood summed
  with compensation (issue 15). That costs more special-function instructions
  a lane step than the earlier joint normalisation (three reciprocals, four
  logarithms and two exponentials instead of one reciprocal and one
  logarithm): the speeds quoted here and in BENCHMARKS.md were measured before
  the change and have to be measured again on a GPU.
- **Reduced outputs** on request: ``outputs=`` names the fields to compute
  (the others are ``None``), ``out_dtype=jnp.bfloat16`` halves the per-step
  output bytes.
- **Two engines.** ``method="scan"``: a ``lax.scan`` over time in plain XLA
  (every backend; ``unroll=`` is passed to the scan; on a CPU it runs over
  chunks of ~1024 plans one after another so that a chunk's carry stays in
  cache, ``chunk_plans=``). ``method="pallas"``: a
  Pallas (Triton) GPU kernel, one program per block of plans, looping over
  time with the whole carry in registers, reading the symbols once and
  writing each output once (by default four steps a loop iteration,
  ``unroll=``, and the normaliser's reciprocal by the GPU's 1-ulp
  instruction, ``fast_reciprocal=``). ``method="auto"`` picks Pallas on a GPU where it
  applies, else the scan. Where neither applies (float64, ``K > 31`` without
  given masks, ...) it falls back to :func:`filter_exact`.

Everything is per-plan independent, so the functions are ``jit``-able and
work on batches sharded over the plan axis (see :mod:`hhmm_jax.sharding`).
"""

from __future__ import annotations

import functools
import warnings
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (ChainRows, chain_rows, emission_evidence, emission_pairs, filter_step, kahan_add, marginals,
                            start_belief)
from hhmm_jax.inference import FilterResult, check_compatible, check_param_values, filter_exact, resolve_dtype
from hhmm_jax.params import HHMMParams

ALL_OUTPUTS = ("p_up", "p_low", "p_up_action_end", "log_likelihood")
"""Fields of :class:`~hhmm_jax.inference.FilterResult` that :func:`filter_fast` can compute
(``log_likelihood`` also gives ``model_log_likelihood``)."""

MAX_K_BITS = 31

PALLAS_UNROLL = 4
"""Time steps a loop iteration of the Pallas filter kernel by default (``unroll=None``). On an H100
at B = 1e6 with the fast reciprocal, 4 ran 1.17x (per-step output) and 1.18x (per-action) the
speed of 1 with the division, 2 ran 1.12x and 1.16x, 8 another 3% over 4 at three times the
compile time (BENCHMARKS.md, fifth session)."""


# ---- per-lane parameters ---------------------------------------------------------------------------

def _param_table(params: HHMMParams, dtype) -> tuple[jax.Array, int, int]:
    """``[G, P]`` rows: pi_up(2), A_up(4), pi_low(4), A_low(8), emission(C*2*V), row-major."""
    G, C, _, V = np.shape(params.emission)
    parts = [jnp.reshape(jnp.asarray(getattr(params, k), dtype), (G, -1))
             for k in ("pi_up", "A_up", "pi_low", "A_low", "emission")]
    return jnp.concatenate(parts, axis=1), C, V


def _unpack(p):
    """Name the rows of a ``[P, ...]`` parameter stack (any trailing lane shape)."""
    pi_up = (p[0], p[1])
    A_up = ((p[2], p[3]), (p[4], p[5]))
    pi_low = ((p[6], p[7]), (p[8], p[9]))
    A_low = (((p[10], p[11]), (p[12], p[13])), ((p[14], p[15]), (p[16], p[17])))
    return pi_up, A_up, pi_low, A_low


def _emission_rows(p, C, V):
    """``E[c][z][v]`` rows of the parameter stack."""
    return [[[p[18 + (c * 2 + z) * V + v] for v in range(V)] for z in range(2)] for c in range(C)]


def _related_bits(related) -> jax.Array:
    """``[B, M]`` int32 with bit ``k`` set where model ``m`` is related to action ``k``."""
    K = related.shape[1]
    w = jnp.left_shift(jnp.int32(1), jnp.arange(K, dtype=jnp.int32))
    return jnp.sum(jnp.where(related, w[None, :, None], 0), axis=1, dtype=jnp.int32)


# ---- one step on lanes (shared by both engines) ------------------------------------------------------

def step_masks(sa_t, sa_prev, rel):
    """``(act, bnd, step_ok)`` of one step on lanes, derived from the step actions and related bits.

    ``sa_t``/``sa_prev``: this and the previous step's action (``-1`` off the plan),
    broadcasting to the lanes; ``rel``: the lanes' related-action bits. A lane is
    active where its model is related to the step's action, and at a boundary on
    an active step whose action differs from the previous step's.
    """
    step_ok = sa_t >= 0
    act = (jnp.bitwise_and(jnp.right_shift(rel, jnp.maximum(sa_t, 0)), 1) != 0) & step_ok
    return act, act & (sa_t != sa_prev), step_ok


def lane_masks(started, sa_t, sa_prev, rel, act_given=None, bnd_given=None):
    """``(act, bnd, start, step_ok)`` of one step on lanes: derived by :func:`step_masks`, or the given
    ``act``/``bnd`` (``masks="given"``); ``start`` is the lane's first boundary (``started``: it had one
    before this step)."""
    if act_given is None:
        act, bnd, step_ok = step_masks(sa_t, sa_prev, rel)
    else:
        act, bnd, step_ok = act_given, bnd_given, sa_t >= 0
    return act, bnd, bnd & jnp.logical_not(started), step_ok


def lane_rows(p, C: int, V: int) -> ChainRows:
    """The :class:`~hhmm_jax.chain.ChainRows` of a ``[P, ...]`` parameter stack (logs taken here, once
    a kernel program)."""
    return chain_rows(*_unpack(p), _emission_rows(p, C, V))


def exact_reciprocal(x):
    """``1 / x`` (a division; Triton lowers it to ``div.full.f32``, 2 ulp, with range fix-ups)."""
    return 1.0 / x


def mufu_reciprocal(x):
    """``1 / x`` by the GPU's special-function unit (PTX ``rcp.approx.ftz.f32``, 1 ulp; one
    instruction). For normal ``x`` in a Pallas Triton kernel only (denormal ``x`` flushes to 0)."""
    from jax.experimental.pallas import triton as plgpu
    (r,) = plgpu.elementwise_inline_asm("rcp.approx.ftz.f32 $0, $1;", args=[x], constraints="=r,r", pack=1,
                                        result_shape_dtypes=[jax.ShapeDtypeStruct(x.shape, x.dtype)])
    return r


def kernel_reciprocal(fast_reciprocal: bool, interpret: bool):
    """The reciprocal a Pallas kernel normalises with: :func:`mufu_reciprocal` where asked for on a GPU,
    else :func:`exact_reciprocal` (interpret mode cannot run the PTX instruction)."""
    return mufu_reciprocal if fast_reciprocal and not interpret else exact_reciprocal


def check_unroll(unroll, allow_none: bool = False) -> None:
    """``ValueError`` naming ``unroll`` unless it is a whole number of steps >= 1 (or ``None``, where
    ``allow_none``: the engine's default)."""
    if unroll is None and allow_none:
        return
    if unroll is None or int(unroll) < 1:
        raise ValueError(f"unroll: {unroll}; use a whole number of time steps >= 1"
                         + (" (or None: the engine's default)" if allow_none else ""))


def _step_math(bel, ll, comp, started, sa_t, sa_prev, rel, act_given, bnd_given, ys, rows, V, want_ll=True,
               reciprocal=exact_reciprocal):
    """One filter step on lane arrays of any common shape (:func:`hhmm_jax.chain.filter_step`).

    ``bel``: the :class:`~hhmm_jax.chain.Belief` carry; ``ll``/``comp``: the compensated
    log-likelihood sum; ``sa_t``/``sa_prev`` broadcast to the lane shape; ``ys``: ``C`` int arrays
    of symbols; ``rows``: :func:`lane_rows`. Returns ``(bel, ll, comp, started, step_ok)``.
    ``want_ll=False``: ``ll`` and ``comp`` are returned unchanged. ``reciprocal``:
    :func:`exact_reciprocal` or :func:`mufu_reciprocal`.
    """
    act, bnd, start, step_ok = lane_masks(started, sa_t, sa_prev, rel, act_given, bnd_given)
    lik, shift = emission_evidence(rows.log_emission, ys, V)
    bel, inc, _ = filter_step(bel, rows, emission_pairs(lik), shift, act, bnd, start, reciprocal)
    if want_ll:
        ll, comp = kahan_add(ll, comp, inc)
    return bel, ll, comp, started | bnd, step_ok


# ---- engine 1: lax.scan over time on [B, M] lanes -------------------------------------------------------

def _divisor_at_most(n: int, cap: int) -> int:
    for d in range(min(n, cap), 0, -1):
        if n % d == 0:
            return d
    return 1


def over_plan_chunks(fn, batch: PlanBatch, chunk: int):
    """``fn(batch)`` run over consecutive chunks of about ``chunk`` plans (a divisor of ``B``, via
    ``lax.map``) and reassembled; ``fn`` returns a pytree of arrays with a leading plan axis. On a
    CPU the carry and per-lane parameters of a chunk stay in cache across the time loop.
    ``chunk`` 0, or no divisor of at least 64: one call."""
    B = batch.symbols.shape[0]
    c = _divisor_at_most(B, chunk) if chunk else B
    if c >= B or c < 64:
        return fn(batch)
    split = lambda x: None if x is None else x.reshape(B // c, c, *x.shape[1:])
    res = jax.lax.map(fn, PlanBatch(*(split(x) for x in batch)))
    return jax.tree_util.tree_map(lambda v: v.reshape(B, *v.shape[2:]), res)


def default_chunk_plans(chunk_plans: int | None) -> int:
    """The ``chunk_plans`` convention of the scan engines: ``-1`` -> 1024 on a CPU, 0 elsewhere."""
    if chunk_plans == -1:
        return 1024 if jax.default_backend() == "cpu" else 0
    return int(chunk_plans or 0)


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
        bel, ll, comp, started, step_ok = _step_math(bel, ll, comp, started, sa_t, sa_prev, rel, x.get("act"),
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

def kernel_lanes(prm_ref, rel_ref, P, C, V):
    """A lane kernel's per-block set-up from its parameter and related-bits blocks (refs in a
    kernel, or the :func:`kernel_inputs` arrays themselves in the scan engine).

    Returns ``(mm, rows, rel, bel0)``: the model mask ``[BB, M]``, the lanes'
    :class:`~hhmm_jax.chain.ChainRows` (:func:`lane_rows`), the related bits and the start
    belief ``pi_up x pi_low`` (:func:`~hhmm_jax.chain.start_belief`), all of lane shape ``[BB, M]``.
    """
    lane = [prm_ref[j] for j in range(P)]                       # each [BB, M]
    rows = lane_rows(lane, C, V)
    return lane[P - 1] > 0.5, rows, rel_ref[...], start_belief(rows)


def fori_unrolled(n: int, body, init, unroll: int = 1):
    """``lax.fori_loop(0, n, body, init)`` with ``unroll`` consecutive ``body(i, carry)`` calls a loop
    iteration (fewer loop-control instructions in a kernel), then a loop over the ``n % unroll`` last
    steps. ``n`` and ``unroll`` are static."""
    if unroll == 1:
        return jax.lax.fori_loop(0, n, body, init)

    def steps(i, carry):
        for j in range(unroll):
            carry = body(i * unroll + j, carry)
        return carry

    carry = jax.lax.fori_loop(0, n // unroll, steps, init)
    return jax.lax.fori_loop(n // unroll * unroll, n, body, carry) if n % unroll else carry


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
        bel, ll, comp, started, step_ok = _step_math(bel, ll, comp, started, sa_t, sa_prev, rel, None, None, ys,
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


def pallas_applicable(batch: PlanBatch, params: HHMMParams | None = None) -> tuple[bool, str]:
    """Whether the Pallas engine can run this batch on the default backend (and why not)."""
    B, T, K, M, C = batch.shape
    if jax.default_backend() != "gpu":
        return False, f"backend is {jax.default_backend()}, the kernel is for GPUs (Triton)"
    if K > MAX_K_BITS:
        return False, f"K={K} > {MAX_K_BITS} actions (related-action bit mask)"
    if M & (M - 1) or K & (K - 1):
        return False, f"M={M} and K={K} must be powers of two (Triton tensor sizes)"
    try:
        from jax.experimental import pallas  # noqa: F401
    except Exception as e:  # pragma: no cover
        return False, f"Pallas unavailable: {e}"
    return True, ""


def kernel_inputs(params: HHMMParams, batch: PlanBatch):
    """The arrays a lane kernel reads: ``(sym, sa, rel, lane, V)``.

    ``sym [B, T, M]`` (one channel) or ``[B, T, M, C]`` int8 symbols, ``sa [B, T]``
    int32 step actions, ``rel [B, M]`` int32 related-action bits, ``lane [P, B, M]``
    float32 per-lane parameter rows (:func:`_param_table` order, then the model
    mask as 0/1 in the last row), ``V`` the symbols per channel.
    """
    B, T, K, M, C = batch.shape
    table, _, V = _param_table(params, jnp.float32)
    g = jnp.clip(batch.model_group, 0, None)
    mmf = batch.model_mask.astype(jnp.float32)[..., None]
    lane = jnp.moveaxis(jnp.concatenate([table[g], mmf], axis=-1), -1, 0)   # [P, B, M]
    sym = batch.symbols if C > 1 else batch.symbols[..., 0]                 # [B, T, M(, C)]
    return sym, batch.step_action.astype(jnp.int32), _related_bits(batch.related), lane, V


def block_size(block_plans: int, B: int) -> int:
    """Plans per kernel program: ``block_plans`` rounded down to a power of two (Triton), at most ``B``'s."""
    bp = 1 << (max(int(block_plans), 1).bit_length() - 1)
    return int(min(bp, 1 << (max(B, 1) - 1).bit_length()))


def pad_to_blocks(BB: int, sym, sa, rel, lane, *more):
    """Pad the plan axis of a lane kernel's inputs to a multiple of the block ``BB`` (or of a chunk of
    launches): ``(Bp, arrays)``.

    On an H100 a partly filled last block (``B`` not a multiple of ``BB``)
    corrupted outputs of *other* blocks (seen with this module's kernel at
    B = 4093, block 16, and with the Viterbi kernel), so every kernel runs on
    whole blocks and the caller slices ``[:B]``. Padded plans have no steps
    (``step_action = -1``), no related actions and no models (lane rows 0).
    ``more``: ``(array, axis, fill)`` triples padded the same way.
    """
    B = sa.shape[0]
    Bp = -(-B // BB) * BB

    def grow(x, axis, fill):
        if Bp == B:
            return x
        return jnp.pad(x, [(0, Bp - B) if a == axis else (0, 0) for a in range(x.ndim)], constant_values=fill)

    return Bp, (grow(sym, 0, -1), grow(sa, 0, -1), grow(rel, 0, 0), grow(lane, 1, 0.0),
                *(grow(x, axis, fill) for x, axis, fill in more))


def kernel_in_specs(BB: int, T: int, M: int, C: int, P: int) -> list:
    """The ``BlockSpec`` of each :func:`kernel_inputs` array (``sym, sa, rel, lane``): one program
    reads a block of ``BB`` plans, all steps and models."""
    from jax.experimental import pallas as pl
    sym_block = (BB, T, M) if C == 1 else (BB, T, M, C)
    sym_map = (lambda i: (i, 0, 0)) if C == 1 else (lambda i: (i, 0, 0, 0))
    return [pl.BlockSpec(sym_block, sym_map), pl.BlockSpec((BB, T), lambda i: (i, 0)),
            pl.BlockSpec((BB, M), lambda i: (i, 0)), pl.BlockSpec((P, BB, M), lambda i: (0, i, 0))]


def symbols_at(sym_ref, t, C):
    """The ``C`` int32 symbol arrays ``[BB, M]`` of step ``t`` from a kernel's symbol block."""
    if C == 1:
        return [sym_ref[:, t, :].astype(jnp.int32)]
    return [sym_ref[:, t, :, c].astype(jnp.int32) for c in range(C)]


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
        kw["compiler_params"] = _triton_params(num_warps)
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


def _triton_params(num_warps):
    from jax.experimental import pallas as pl
    try:
        from jax.experimental.pallas import triton as plgpu
    except Exception:  # pragma: no cover
        plgpu = None
    for mod, name in ((plgpu, "CompilerParams"), (plgpu, "TritonCompilerParams"), (pl, "GPUCompilerParams")):
        cls = getattr(mod, name, None) if mod is not None else None
        if cls is not None:
            return cls(num_warps=num_warps, num_stages=1)
    raise RuntimeError("no Triton compiler parameters in this JAX")    # pragma: no cover


# ---- the public entry point -------------------------------------------------------------------------------

@functools.partial(jax.jit, static_argnames=("method", "outputs", "out_dtype", "unroll", "masks",
                                             "block_plans", "num_warps", "interpret", "chunk_plans", "prefetch",
                                             "fast_reciprocal"))
def _fast(params, batch, method, outputs, out_dtype, unroll, masks, block_plans, num_warps, interpret,
          chunk_plans, prefetch, fast_reciprocal=False):
    if method == "pallas":
        res = _pallas_impl(params, batch, outputs, out_dtype, block_plans, num_warps, interpret, prefetch, unroll,
                           fast_reciprocal)
    else:
        res = _scan_chunked(params, batch, outputs, out_dtype, unroll, masks, chunk_plans)
    return FilterResult(res.get("p_up") if "p_up" in outputs else None, res.get("p_low"),
                        res.get("p_up_action_end"), res.get("log_likelihood"), res.get("model_log_likelihood"))


def with_scan_fallback(name: str, method: str, chosen: str, run: Callable[[str], object]):
    """``run(chosen)``; if the automatically chosen Pallas kernel cannot be built or run here (its
    lowering is missing or fails), warn in one line and return ``run("scan")``, the XLA scan engine
    (same results to float32 rounding). An explicit ``method="pallas"`` still raises."""
    if chosen != "pallas" or method != "auto":
        return run(chosen)
    try:
        return run("pallas")
    except Exception as e:  # noqa: BLE001 -- any failure to lower, compile or launch the kernel
        warnings.warn(f"{name}: the Pallas kernel is unavailable here ({type(e).__name__}: {str(e)[:200]}); "
                      "using the XLA scan engine (method='scan' skips the kernel, method='pallas' raises)",
                      RuntimeWarning, stacklevel=3)
        return run("scan")


METHODS = ("auto", "pallas", "scan", "exact")
"""The engines :func:`filter_fast` and :func:`~hhmm_jax.fast_viterbi.viterbi_fast` accept."""

OUT_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16))
"""The probability output dtypes of :func:`filter_fast`."""


def check_method(method) -> None:
    """``ValueError`` naming ``method`` unless it is one of :data:`METHODS`."""
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method: {method!r}; use one of {', '.join(repr(m) for m in METHODS)}")


def choose_method(params: HHMMParams, batch: PlanBatch, method: str = "auto", dtype=jnp.float32,
                  masks: str = "derive") -> tuple[str, str]:
    """The engine :func:`filter_fast` will use: ``("pallas" | "scan" | "exact", reason)``."""
    check_method(method)
    B, T, K, M, C = batch.shape
    if jnp.dtype(dtype) != jnp.float32:
        return "exact", f"dtype {jnp.dtype(dtype)}: the fast engines are float32"
    if method == "exact":
        return "exact", "asked for"
    if masks == "derive" and K > MAX_K_BITS:
        return "exact", f"K={K} > {MAX_K_BITS}: the related-action bit mask does not fit (pass masks='given')"
    if method == "scan":
        return "scan", "asked for"
    ok, why = pallas_applicable(batch, params)
    if method == "pallas":
        if not ok and masks == "derive":
            return "scan", f"Pallas does not apply: {why}"
        return ("pallas", "asked for") if masks == "derive" else ("scan", "Pallas needs masks='derive'")
    return ("pallas", "GPU") if ok and masks == "derive" else ("scan", why or "masks='given'")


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


def filter_fast(params: HHMMParams, batch: PlanBatch, *, outputs: Sequence[str] = ALL_OUTPUTS,
                out_dtype=jnp.float32, method: str = "auto", dtype=jnp.float32, unroll: int | None = None,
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
      method: ``"auto"`` (Pallas on a GPU where it applies, else the scan; if the kernel
        cannot be built or run, a one-line warning and the scan: :func:`with_scan_fallback`),
        ``"pallas"``, ``"scan"`` or ``"exact"`` (the reference path).
      dtype: ``float32`` (fast engines) or ``float64`` (falls back to :func:`filter_exact`).
      unroll: time steps a loop iteration: ``lax.scan`` unrolling of the scan engine,
        consecutive steps in one iteration of the Pallas kernel's time loop. ``None``
        (default): 1 for the scan, :data:`PALLAS_UNROLL` for the kernel.
      masks: ``"derive"`` (from ``step_action`` and ``related``; see the module
        docstring for the invariants) or ``"given"`` (read ``active``/``boundary``;
        scan engine only).
      block_plans, num_warps: Pallas launch shape (plans per program, warps per program).
      interpret: run the Pallas kernel in interpret mode (tests on a CPU).
      chunk_plans: the scan engine runs over consecutive chunks of about this many
        plans (a divisor of ``B``) one after the other, so that a chunk's carry
        stays in cache; ``None``/``0``: one chunk; ``-1`` (default): 1024 on a
        CPU, one chunk elsewhere.
      prefetch: the Pallas kernel loads step ``t + 1``'s symbols and action index
        while step ``t`` computes (software pipelining by hand). Same results;
        on an H100 +9% for per-action output with ``block_plans=32``, +1% with
        16, -5% for per-step output, hence off by default (BENCHMARKS.md).
      fast_reciprocal: the Pallas kernel normalises with the GPU's 1-ulp
        reciprocal instruction (``rcp.approx.ftz``) instead of a 2-ulp division
        (8 fewer instructions a lane step; on an H100 +6-7%, and the same
        p_up to the bit as the division over 1e6 plans). ``False``: the
        division. Interpret mode always divides.
    """
    outputs, out_dt = check_outputs(outputs, out_dtype)
    if masks not in ("derive", "given"):
        raise ValueError(f"masks: {masks!r}; use 'derive' or 'given'")
    check_method(method)
    dtype = resolve_dtype(dtype)
    check_unroll(unroll, allow_none=True)
    check_compatible(params, batch)
    check_param_values(params)
    if interpret and method == "pallas":
        chosen = "pallas"
    else:
        chosen, _ = choose_method(params, batch, method, dtype, masks)
    if chosen == "exact":
        full = filter_exact(params, batch, dtype=dtype)
        keep = {"p_up": "p_up" in outputs, "p_low": "p_low" in outputs,
                "p_up_action_end": "p_up_action_end" in outputs,
                "log_likelihood": "log_likelihood" in outputs, "model_log_likelihood": "log_likelihood" in outputs,
                "log_odds_action_end": "p_up_action_end" in outputs}
        return FilterResult(*(v if keep[k] else None for k, v in full._asdict().items()))
    def run(engine: str) -> FilterResult:
        steps = (PALLAS_UNROLL if engine == "pallas" else 1) if unroll is None else int(unroll)
        return _fast(params, batch, engine, outputs, out_dt, steps, masks, int(block_plans), int(num_warps),
                     bool(interpret), default_chunk_plans(chunk_plans), bool(prefetch), bool(fast_reciprocal))
    return with_scan_fallback("filter_fast", method, chosen, run)


__all__ = ["filter_fast", "choose_method", "check_method", "pallas_applicable", "with_scan_fallback", "ALL_OUTPUTS",
           "METHODS", "OUT_DTYPES", "PALLAS_UNROLL", "fori_unrolled"]
