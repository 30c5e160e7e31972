"""A fast exact Viterbi decoder for large plan batches.

:func:`viterbi_fast` returns what :func:`hhmm_jax.inference.viterbi_exact`
returns (a :class:`~hhmm_jax.inference.ViterbiResult`: ``u``, ``z`` ``[B, T, M]``
int8, ``u_action`` ``[B, K, M]`` int8, ``log_prob`` ``[B]``; same ``-1``
conventions, same first-maximum tie rule), in the lane layout of
:mod:`hhmm_jax.lanes`: the carry is four ``[B, M]`` arrays of log-delta (states
``(u, z) = 00, 01, 10, 11``) plus the per-lane offset and "started" flag, and
``active``/``boundary`` are derived from ``step_action`` and the related-action
bit mask (``K <= 31``; see that module's docstring for the batch invariants).
The step (:func:`lane_max_step`) is the lanes form of :func:`hhmm_jax.chain.max_predict`.
The backpointers of a step are packed 2 bits per state into one int8 per lane
(bits ``2s, 2s+1`` hold the predecessor of state ``s``).

Engines (:data:`~hhmm_jax.fast.ENGINES`): ``engine="xla"``, a ``lax.scan`` over time writing ``[T, B, M]`` int8
backpointers, then a reverse scan to backtrack (every backend);
``engine="pallas"``, one Pallas (Triton) GPU kernel per block of plans that
runs the forward max-product loop with the carry in registers, writes each
step's backpointer byte to a ``[B, T, M]`` int8 buffer and, in the same
program, reads them back for t = T-1..0 to emit the state path ``[B, T, M]``
(``fused=False``: a forward and a backward kernel; ``interpret=True``: in Pallas'
interpreter). Plans are padded to a multiple of the block.
``engine="auto"`` picks Pallas on a GPU where it applies, else XLA;
float64 or ``K > 31`` fall back to :func:`viterbi_exact`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import emission_log_likelihood, kahan_add
from hhmm_jax.fast import check_engine, rejects_method, with_scan_fallback
from hhmm_jax.inference import (ViterbiResult, check_compatible, check_param_values, resolve_dtype, viterbi_exact,
                                viterbi_result)
from hhmm_jax.lanes import (MAX_K_BITS, block_size, check_unroll, default_chunk_plans, emission_rows, fori_unrolled,
                            kernel_in_specs, kernel_inputs, lane_masks, over_plan_chunks, pad_to_blocks,
                            pallas_applicable, row_layout, symbols_at, transition_rows, triton_compiler_params)
from hhmm_jax.params import HHMMParams


# ---- one max-product step on lanes (shared by both engines) ----------------------------------------------

def _i32(x):
    return jnp.int32(x)


def _first_max(x0, x1):
    """``(max, x1 > x0)``: the value and the argmax (first maximum wins ties)."""
    pick = x1 > x0
    return jnp.where(pick, x1, x0), pick


def lane_max_step(d, offset, comp, started, sa_t, sa_prev, rel, ys, lprm, LE, V):
    """One Viterbi step on lanes: the lanes form of :func:`hhmm_jax.chain.max_predict`, then the step's
    emission log-likelihood (:func:`~hhmm_jax.chain.emission_log_likelihood`) and the shift.

    ``d``: 4 lane arrays of log-delta at ``t - 1``; ``offset``/``comp`` (float32: the shifts so far,
    summed with compensation), ``started`` (bool) lane arrays; ``sa_t``/``sa_prev``: step actions
    broadcasting to the lanes; ``rel``: related bits; ``ys``: ``C`` int32 symbol arrays; ``lprm``:
    :func:`~hhmm_jax.lanes.transition_rows` of the log-parameters; ``LE``: log-emission rows ``[c][z][v]``.
    Returns ``(d, offset, comp, started, bp)`` with ``bp`` the packed backpointers (int32 in 0..255).
    """
    pi_up, A_up, pi_low, A_low = lprm
    act, bnd, start, _ = lane_masks(started, sa_t, sa_prev, rel)
    # boundary: best z for each u, then the best u for each u'
    top = [_first_max(d[2 * u], d[2 * u + 1]) for u in range(2)]
    up_val, up_prev = [], []
    for v in range(2):
        val, pick = _first_max(top[0][0] + A_up[0][v], top[1][0] + A_up[1][v])
        up_val.append(val)
        up_prev.append(jnp.where(pick, _i32(2) + top[1][1].astype(jnp.int32), top[0][1].astype(jnp.int32)))
    keep = start | jnp.logical_not(act)
    ll = emission_log_likelihood(LE, ys, V)
    new, bps = [], []
    for s in range(4):
        u, w = divmod(s, 2)
        low, pick = _first_max(d[2 * u] + A_low[u][0][w], d[2 * u + 1] + A_low[u][1][w])
        val = jnp.where(start, pi_up[u] + pi_low[u][w],
                        jnp.where(bnd, up_val[u] + pi_low[u][w], jnp.where(act, low, d[s])))
        new.append(jnp.where(act, val + ll[w], val))
        bp = jnp.where(keep, _i32(s), jnp.where(bnd, up_prev[u], _i32(2 * u) + pick.astype(jnp.int32)))
        bps.append(jnp.left_shift(bp, _i32(2 * s)))
    shift = jnp.maximum(jnp.maximum(new[0], new[1]), jnp.maximum(new[2], new[3]))
    shift = jnp.where(act & (shift > -jnp.inf) & (shift < jnp.inf), shift, jnp.float32(0))
    packed = jnp.bitwise_or(jnp.bitwise_or(bps[0], bps[1]), jnp.bitwise_or(bps[2], bps[3]))
    offset, comp = kahan_add(offset, comp, shift)
    return tuple(x - shift for x in new), offset, comp, started | bnd, packed


def _to_int8(packed):
    """int32 in 0..255 -> the int8 with the same bits (explicit wrap-around)."""
    return jnp.where(packed >= 128, packed - 256, packed).astype(jnp.int8)


def _back(bp_int8, s):
    """The state at ``t - 1`` of lanes in state ``s`` (int32) at ``t``, from step ``t``'s packed byte."""
    return jnp.bitwise_and(jnp.right_shift(bp_int8.astype(jnp.int32), 2 * s), 3)


def lane_log_rows(lane, C, V):
    """``(lprm, LE)``: the log transition rows (:func:`~hhmm_jax.lanes.transition_rows`) and log-emission rows
    ``[c][z][v]`` of a parameter stack (``log 0 = -inf``)."""
    n = row_layout(C, V).n_transition
    return transition_rows([jnp.log(x) for x in lane[:n]]), [[[jnp.log(x) for x in z] for z in c]
                                                             for c in emission_rows(lane, C, V)]


def _start_delta(lprm):
    pi_up, _, pi_low, _ = lprm
    return tuple(pi_up[u] + pi_low[u][z] for u in range(2) for z in range(2))


def _final(d, offset, started):
    """``(last state (int32, first maximum), best log-prob (0 where never started))`` of each lane."""
    val, last = d[0], jnp.zeros(d[0].shape, jnp.int32)
    for s in range(1, 4):
        gt = d[s] > val
        val, last = jnp.where(gt, d[s], val), jnp.where(gt, _i32(s), last)
    return last, jnp.where(started, val + offset, jnp.float32(0))


# ---- engine 1: lax.scan ---------------------------------------------------------------------------------

def _scan_impl(params, batch: PlanBatch, unroll=1):
    """``(states [B, T, M] int8, best [B, M] float32)``."""
    B, T, K, M, C = batch.shape
    _, _, rel, lane, V = kernel_inputs(params, batch)
    lprm, LE = lane_log_rows(lane, C, V)
    xs = (jnp.moveaxis(batch.symbols, 1, 0), jnp.moveaxis(batch.step_action.astype(jnp.int32), 1, 0))

    def fwd(carry, x):
        d, off, comp, started, sa_prev = carry
        sym_t, sa_t = x[0], x[1][:, None]
        ys = [sym_t[..., c].astype(jnp.int32) for c in range(C)]
        d, off, comp, started, bp = lane_max_step(d, off, comp, started, sa_t, sa_prev, rel, ys, lprm, LE, V)
        return (d, off, comp, started, sa_t), _to_int8(bp)

    d0 = tuple(jnp.broadcast_to(x, (B, M)) for x in _start_delta(lprm))
    zeros = jnp.zeros((B, M), jnp.float32)
    init = (d0, zeros, zeros, jnp.zeros((B, M), bool), jnp.full((B, 1), -1, jnp.int32))
    (d, off, _, started, _), bps = jax.lax.scan(fwd, init, xs, unroll=unroll)    # bps [T, B, M] int8
    last, best = _final(d, off, started)

    def bwd(s, bp_t):
        return _back(bp_t, s), s.astype(jnp.int8)

    _, states = jax.lax.scan(bwd, last, bps, reverse=True, unroll=unroll)     # [T, B, M]
    return jnp.moveaxis(states, 0, 1), best


# ---- engine 2: a Pallas (Triton) kernel -------------------------------------------------------------------

def _forward_part(sym_ref, sa_ref, rel_ref, prm_ref, bp_ref, T, C, V, P, unroll):
    """The forward max-product loop of one block: writes ``bp_ref[:, t, :]``; returns ``(last, best)``."""
    lprm, LE = lane_log_rows([prm_ref[j] for j in range(P)], C, V)    # each [BB, M]
    rel = rel_ref[...]
    BB, M = rel.shape

    def fwd(t, carry):
        d, off, comp, started, sa_prev = carry
        sa_t = sa_ref[:, t][:, None]                              # [BB, 1]
        ys = symbols_at(sym_ref, t, C)
        d, off, comp, started, bp = lane_max_step(d, off, comp, started, sa_t, sa_prev, rel, ys, lprm, LE, V)
        bp_ref[:, t, :] = _to_int8(bp)
        return d, off, comp, started, jnp.broadcast_to(sa_t, (BB, M))

    zeros = jnp.zeros((BB, M), jnp.float32)
    init = (_start_delta(lprm), zeros, zeros, jnp.zeros((BB, M), jnp.bool_), jnp.full((BB, M), -1, jnp.int32))
    d, off, _, started, _ = fori_unrolled(T, fwd, init, unroll)
    return _final(d, off, started)


def _backward_part(bp_ref, path_ref, last, T, unroll):
    """Backtrack one block for t = T-1..0 from the states ``last`` at T-1, writing ``path_ref[:, t, :]``."""
    def bwd(i, s):
        t = T - 1 - i
        path_ref[:, t, :] = s.astype(jnp.int8)
        return _back(bp_ref[:, t, :], s)

    fori_unrolled(T, bwd, last, unroll)


def _fused_kernel(sym_ref, sa_ref, rel_ref, prm_ref, bp_ref, path_ref, best_ref, *, T, C, V, P, unroll):
    # the backward loop reads this program's own bytes of bp_ref, in the tile they were written in
    last, best = _forward_part(sym_ref, sa_ref, rel_ref, prm_ref, bp_ref, T, C, V, P, unroll)
    best_ref[...] = best
    _backward_part(bp_ref, path_ref, last, T, unroll)


def _forward_kernel(sym_ref, sa_ref, rel_ref, prm_ref, bp_ref, last_ref, best_ref, *, T, C, V, P, unroll):
    last, best = _forward_part(sym_ref, sa_ref, rel_ref, prm_ref, bp_ref, T, C, V, P, unroll)
    best_ref[...] = best
    last_ref[...] = last.astype(jnp.int8)


def _backward_kernel(bp_ref, last_ref, path_ref, *, T, unroll):
    _backward_part(bp_ref, path_ref, last_ref[...].astype(jnp.int32), T, unroll)


def _pallas_impl(params, batch: PlanBatch, block_plans, num_warps, interpret=False, fused=True, unroll=1):
    """``(backpointers [B, T, M] int8, states [B, T, M] int8, best [B, M] float32)``: one kernel per
    block of plans (``fused``), or a forward and a backward kernel.

    The plans are padded to a multiple of the block (:func:`~hhmm_jax.lanes.pad_to_blocks`)."""
    from jax.experimental import pallas as pl
    B, T, K, M, C = batch.shape
    sym, sa, rel, lane, V = kernel_inputs(params, batch)                    # lane [P, B, M]
    P = lane.shape[0]
    BB = block_size(block_plans, B)
    Bp, (sym, sa, rel, lane) = pad_to_blocks(BB, sym, sa, rel, lane)
    btm = pl.BlockSpec((BB, T, M), lambda i: (i, 0, 0))
    bm = pl.BlockSpec((BB, M), lambda i: (i, 0))
    in_specs = kernel_in_specs(BB, T, M, C, P)
    int8_btm = jax.ShapeDtypeStruct((Bp, T, M), jnp.int8)
    best_shape = jax.ShapeDtypeStruct((Bp, M), jnp.float32)
    call = functools.partial(pl.pallas_call, grid=(pl.cdiv(Bp, BB),), interpret=interpret,
                             **({} if interpret else {"compiler_params": triton_compiler_params(num_warps)}))
    static = dict(T=T, C=C, V=V, P=P, unroll=unroll)
    if fused:
        outs = call(functools.partial(_fused_kernel, **static), in_specs=in_specs, out_specs=[btm, btm, bm],
                    out_shape=[int8_btm, int8_btm, best_shape])(sym, sa, rel, lane)
    else:
        bp, last, best = call(functools.partial(_forward_kernel, **static), in_specs=in_specs,
                              out_specs=[btm, bm, bm],
                              out_shape=[int8_btm, jax.ShapeDtypeStruct((Bp, M), jnp.int8), best_shape]
                              )(sym, sa, rel, lane)
        states = call(functools.partial(_backward_kernel, T=T, unroll=unroll), in_specs=[btm, bm], out_specs=btm,
                      out_shape=int8_btm)(bp, last)
        outs = (bp, states, best)
    return tuple(x[:B] for x in outs)


# ---- labels, the entry point ------------------------------------------------------------------------------

@functools.partial(jax.jit, static_argnames=("engine", "block_plans", "num_warps", "interpret", "fused",
                                             "chunk_plans", "unroll"))
def _fast_viterbi(params, batch, engine, block_plans, num_warps, interpret, fused, chunk_plans=0, unroll=1):
    if engine == "pallas":
        _, states, best = _pallas_impl(params, batch, block_plans, num_warps, interpret, fused, unroll)
    else:
        states, best = over_plan_chunks(lambda b: _scan_impl(params, b, unroll), batch, chunk_plans)
    return viterbi_result(batch, states, best)


def choose_engine(params: HHMMParams, batch: PlanBatch, engine: str = "auto",
                  dtype=jnp.float32) -> tuple[str, str]:
    """The engine :func:`viterbi_fast` will use: ``("pallas" | "xla" | "exact", reason)`` (``"exact"``:
    float64 or ``K > 31``, run :func:`viterbi_exact`)."""
    check_engine(engine)
    K = batch.shape[2]
    if jnp.dtype(dtype) != jnp.float32:
        return "exact", f"dtype {jnp.dtype(dtype)}: the fast engines are float32"
    if K > MAX_K_BITS:
        return "exact", f"K={K} > {MAX_K_BITS}: the related-action bit mask does not fit"
    if engine == "xla":
        return "xla", "asked for"
    ok, why = pallas_applicable(batch, params)
    if ok:
        return "pallas", "asked for" if engine == "pallas" else "GPU"
    return "xla", f"Pallas does not apply: {why}"


@rejects_method
def viterbi_fast(params: HHMMParams, batch: PlanBatch, *, engine: str = "auto", dtype=jnp.float32,
                 block_plans: int = 16, num_warps: int = 4, interpret: bool = False,
                 fused: bool = True, chunk_plans: int | None = -1, unroll: int = 1) -> ViterbiResult:
    """Jointly most probable ``(u, z)`` paths, as :func:`~hhmm_jax.inference.viterbi_exact`, faster.

    Args:
      params, batch: as for :func:`viterbi_exact` (``batch`` with ``B`` plans, ``T`` steps,
        ``K`` actions, ``M`` models).
      engine: :data:`~hhmm_jax.fast.ENGINES`: ``"auto"`` (Pallas on a GPU where it applies, else
        XLA; a kernel that cannot be built falls back with a warning), ``"xla"`` or ``"pallas"``.
      dtype: ``float32`` (fast engines) or ``float64`` (falls back to :func:`viterbi_exact`).
      block_plans, num_warps: Pallas launch shape (plans per program, warps per program).
      interpret: with ``engine="pallas"``, run the kernel in Pallas' interpreter (any backend).
      fused: Pallas: forward and backtrack in one kernel (default), or in two (the backpointers
        pass through global memory between launches).
      chunk_plans: the scan engine runs over chunks of about this many plans (as
        :func:`~hhmm_jax.fast.filter_fast`; ``-1``: 1024 on a CPU, one chunk elsewhere).
      unroll: time steps a loop iteration (both loops of the Pallas kernel; the scans of
        the scan engine). Same results.
    Returns:
      :class:`ViterbiResult`: ``u``, ``z`` ``[B, T, M]`` int8, ``u_action`` ``[B, K, M]`` int8,
      ``log_prob`` ``[B]`` float32. Labels equal the reference's except where paths tie
      within float32 rounding.
    """
    dtype = resolve_dtype(dtype)
    check_engine(engine, interpret)
    check_unroll(unroll)
    check_compatible(params, batch)
    check_param_values(params)
    if interpret and engine == "pallas" and dtype == jnp.float32 and batch.shape[2] <= MAX_K_BITS:
        chosen = "pallas"
    else:
        chosen, _ = choose_engine(params, batch, engine, dtype)
    if chosen == "exact":
        return viterbi_exact(params, batch, dtype=dtype)
    return with_scan_fallback("viterbi_fast", engine, chosen, lambda which: _fast_viterbi(
        params, batch, which, int(block_plans), int(num_warps), bool(interpret), bool(fused),
        default_chunk_plans(chunk_plans), int(unroll)))


__all__ = ["viterbi_fast", "choose_engine", "lane_max_step", "lane_log_rows"]
