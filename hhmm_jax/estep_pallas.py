"""The EM E-step as one Pallas (Triton) GPU kernel.

:func:`e_step_pallas` returns what :func:`hhmm_jax.estep.e_step` returns
(expected :class:`~hhmm_jax.counts.Counts` pooled by group and the total
log-likelihood), without clamped evidence, in float32, with the same
recursions (see :mod:`hhmm_jax.estep`), in the lanes layout of
:mod:`hhmm_jax.lanes` (as the fast filter): every model of every plan is a
lane, one program runs a block of plans, and

1. a forward loop over ``t`` (:func:`~hhmm_jax.lanes.lane_filter_step`, masks
   derived from ``step_action`` and the related-action bits) writes each
   step's filtered u-blocks and log-odds of ``u`` (:class:`~hhmm_jax.chain.Belief`
   ``b`` and ``d``) of its lanes to a scratch output ``[5, B, T, M]``;
2. a backward loop ``t = T-1 .. 0`` reads the belief at ``t - 1`` back
   (written by the same program in the same layout), recomputes the step's
   prediction, emission evidence and normaliser from it, runs the per-u-block
   backward recursion (:func:`~hhmm_jax.chain.smooth_step`) and accumulates
   every expected count of its lanes in registers
   (:func:`hhmm_jax.estep.transition_counts` and the emission counts);
3. the per-lane counts ``[S, B, M]`` are pooled into groups by a segment sum
   in XLA.

So the ``[T, ...]`` likelihood, normaliser and posterior arrays of the XLA
E-step never exist; the only per-step traffic is the scratch (20 bytes per
lane and step, written once and read once). The batch runs in chunks of
``chunk_plans`` plans (``lax.map``) so that the scratch stays small.

Per-lane statistics: the rows of the parameter table
(:func:`hhmm_jax.lanes.row_layout`, ``S = 18 + 2 C V``): ``pi_up[u]`` (2),
``A_up[u, u']`` (4), ``pi_low[u, z]`` (4), ``A_low[u, z, z']`` (8),
``emission[c, z, v]`` (``2 C V``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (belief_from, block_normalisers, emission_evidence, emission_pairs, end_future, evidence_ok,
                            predict, smooth_step)
from hhmm_jax.counts import Counts, pool_by_group
from hhmm_jax.estep import transition_counts
from hhmm_jax.lanes import (block_size, check_unroll, exact_reciprocal, fori_unrolled, kernel_in_specs, kernel_inputs,
                            kernel_lanes, kernel_reciprocal, lane_filter_step, lane_masks, pad_to_blocks, row_layout,
                            symbols_at, triton_compiler_params)
from hhmm_jax.params import HHMMParams

DEFAULT_CHUNK_PLANS = 1 << 17
"""Plans per kernel launch (the scratch of a launch is ``20 T M`` bytes per plan)."""

N_SCRATCH = 5
"""Floats of the scratch per lane and step: the filtered blocks ``b[u][z]`` (4) and the log-odds ``d``."""


def n_stats(C: int, V: int) -> int:
    """Per-lane statistics of the kernel (module docstring): the rows of the parameter table."""
    return row_layout(C, V).n_params


def backward_step(fut, acc, prev, started, sa_t, sa_prev, ys, rel, rows, V, good, reciprocal=exact_reciprocal):
    """One step ``t`` of the backward pass with the expected counts, on lanes.

    ``fut``: the :class:`~hhmm_jax.chain.Future` message at ``t``; ``acc``: the ``S`` per-lane
    statistics (module docstring); ``prev``: the filtered :class:`~hhmm_jax.chain.Belief` at ``t - 1``
    (the start belief at ``t = 0``); ``started``: the lane had its first boundary before ``t``;
    ``good``: the lane's evidence is possible (its counts are kept); ``reciprocal``: as the forward
    pass's (:func:`hhmm_jax.lanes.kernel_reciprocal`). Returns ``(Future at t - 1, acc)``.
    """
    act, bnd, start, _ = lane_masks(started, sa_t, sa_prev, rel)
    pred, p_hat = predict(prev, rows, act, bnd, start)
    lik, shift = emission_evidence(rows.log_emission, ys, V)
    e = emission_pairs(lik)
    ok, _ = evidence_ok(p_hat, block_normalisers(pred.b, e)[1], shift, act)    # as the forward pass
    post, fut = smooth_step(fut, pred, e, ok, rows, act, bnd, start, reciprocal)
    m = ok & good
    new = list(transition_counts(post, prev, p_hat, rows, bnd, start, m))
    for y in ys:
        for z in range(2):
            gz = post.gamma[0][z] + post.gamma[1][z]
            new += [jnp.where(m & (y == v), gz, 0.0) for v in range(V)]
    return fut, tuple(x + d for x, d in zip(acc, new))


def _kernel(sym_ref, sa_ref, rel_ref, prm_ref, belief_ref, cnt_ref, ll_ref, *, T, C, V, P, unroll=1,
            fast_reciprocal=False, interpret=False):
    mm, rows, rel, bel0 = kernel_lanes(prm_ref, rel_ref, P, C, V)
    BB, M = rel.shape
    # fast_reciprocal: the normalisers' reciprocals by the GPU's instruction (a division in interpret mode)
    reciprocal = kernel_reciprocal(fast_reciprocal, interpret)

    # 1. forward: the filtered blocks and log-odds to the scratch; the step of each lane's first boundary
    def forward(t, carry):
        bel, ll, comp, started, sa_prev, first = carry
        sa_t = sa_ref[:, t][:, None]
        ys = symbols_at(sym_ref, t, C)
        bel, ll, comp, now, _ = lane_filter_step(bel, ll, comp, started, sa_t, sa_prev, rel, None, None, ys, rows, V,
                                           reciprocal=reciprocal)
        for j in range(4):
            belief_ref[j, :, t, :] = bel.b[j // 2][j % 2]
        belief_ref[4, :, t, :] = bel.d
        first = jnp.where(now & jnp.logical_not(started), t, first)
        return bel, ll, comp, now, jnp.broadcast_to(sa_t, (BB, M)), first

    zeros = jnp.zeros((BB, M), jnp.float32)
    init = (bel0, zeros, zeros, jnp.zeros((BB, M), jnp.bool_), jnp.full((BB, M), -1, jnp.int32),
            jnp.full((BB, M), T, jnp.int32))
    _, ll, _, _, _, first = fori_unrolled(T, forward, init, unroll)
    good = mm & (ll > -jnp.inf)

    # 2. backward: per-u-block messages and the expected counts
    def backward(i, carry):
        fut, acc = carry
        t = T - 1 - i
        tp = jnp.maximum(t - 1, 0)
        sa_t = sa_ref[:, t][:, None]
        sa_prev = jnp.where(t > 0, sa_ref[:, tp][:, None], -1)
        stored = belief_from(tuple(tuple(belief_ref[2 * u + z, :, tp, :] for z in range(2)) for u in range(2)),
                             belief_ref[4, :, tp, :], reciprocal=reciprocal)
        prev = jax.tree_util.tree_map(lambda x, x0: jnp.where(t > 0, x, x0), stored, bel0)   # belief at t - 1
        return backward_step(fut, acc, prev, t > first, sa_t, sa_prev, symbols_at(sym_ref, t, C), rel, rows, V,
                             good, reciprocal)

    S = n_stats(C, V)
    _, acc = fori_unrolled(T, backward, (end_future(zeros), (zeros,) * S), unroll)
    for s in range(S):
        cnt_ref[s, :, :] = acc[s]
    ll_ref[...] = jnp.where(mm, ll, 0.0)


def _launch(sym, sa, rel, lane, *, T, M, C, V, block_plans, num_warps, interpret, unroll=1, fast_reciprocal=False):
    """One ``pallas_call`` over ``B`` plans: ``(counts [S, B, M], ll [B, M])``."""
    from jax.experimental import pallas as pl
    B0 = sa.shape[0]
    P = lane.shape[0]
    S = n_stats(C, V)
    BB = block_size(block_plans, B0)
    B, (sym, sa, rel, lane) = pad_to_blocks(BB, sym, sa, rel, lane)
    in_specs = kernel_in_specs(BB, T, M, C, P)
    out_shape = [jax.ShapeDtypeStruct((N_SCRATCH, B, T, M), jnp.float32),
                 jax.ShapeDtypeStruct((S, B, M), jnp.float32),
                 jax.ShapeDtypeStruct((B, M), jnp.float32)]
    out_specs = [pl.BlockSpec((N_SCRATCH, BB, T, M), lambda i: (0, i, 0, 0)),
                 pl.BlockSpec((S, BB, M), lambda i: (0, i, 0)),
                 pl.BlockSpec((BB, M), lambda i: (i, 0))]
    kw = {} if interpret else {"compiler_params": triton_compiler_params(num_warps)}
    kernel = functools.partial(_kernel, T=T, C=C, V=V, P=P, unroll=unroll, fast_reciprocal=fast_reciprocal,
                               interpret=interpret)
    _, counts, ll = pl.pallas_call(kernel, out_shape=out_shape, grid=(pl.cdiv(B, BB),), in_specs=in_specs,
                                   out_specs=out_specs, interpret=interpret, **kw)(sym, sa, rel, lane)
    return counts[:, :B0], ll[:B0]


def _per_model(counts, C: int, V: int) -> Counts:
    """The kernel's per-lane statistics ``[S, B, M]`` as :class:`Counts` of ``[B, M, ...]`` arrays."""
    x = jnp.moveaxis(counts, 0, -1)
    return Counts(*(b.take(x) for b in row_layout(C, V).params))


def e_step_pallas(params: HHMMParams, batch: PlanBatch, n_groups: int, *, block_plans: int = 16,
                  num_warps: int = 4, interpret: bool = False, chunk_plans: int = DEFAULT_CHUNK_PLANS,
                  unroll: int = 1, fast_reciprocal: bool = False) -> tuple[Counts, jax.Array]:
    """Expected :class:`Counts` ``[G, ...]`` (float32) and the log-likelihood ``[]`` (jit-able).

    Same results as :func:`hhmm_jax.estep.e_step` with ``ev=None`` within
    float32 rounding. Needs the batch invariants of :mod:`hhmm_jax.lanes`
    and ``K <= 31``; ``interpret=True`` runs the kernel in Pallas' interpreter
    (any backend). ``unroll``: time steps a loop iteration (both loops);
    ``fast_reciprocal``: the normalisers' reciprocals by the GPU's 1-ulp
    instruction instead of divisions (as :func:`hhmm_jax.fast.filter_fast`); both off
    by default.
    """
    check_unroll(unroll)
    B, T, K, M, C = batch.shape
    sym, sa, rel, lane, V = kernel_inputs(params, batch)
    run = functools.partial(_launch, T=T, M=M, C=C, V=V, block_plans=block_plans, num_warps=num_warps,
                            interpret=interpret, unroll=int(unroll), fast_reciprocal=bool(fast_reciprocal))

    def pooled(sym, sa, rel, lane, group, mask):
        counts, ll = run(sym, sa, rel, lane)
        return pool_by_group(_per_model(counts, C, V), group, mask, n_groups), ll.sum()

    chunk = int(chunk_plans or 0)
    if chunk <= 0 or B <= chunk:
        return pooled(sym, sa, rel, lane, batch.model_group, batch.model_mask)
    # whole chunks: the padded plans have no steps and no models, so they add nothing
    Bp, arrays = pad_to_blocks(chunk, sym, sa, rel, lane, (batch.model_group, 0, 0), (batch.model_mask, 0, False))
    n = Bp // chunk
    xs = tuple(jnp.moveaxis(x.reshape(x.shape[:axis] + (n, chunk) + x.shape[axis + 1:]), axis, 0)
               for x, axis in zip(arrays, (0, 0, 0, 1, 0, 0)))
    counts, ll = jax.lax.map(lambda a: pooled(*a), xs)
    return jax.tree_util.tree_map(lambda x: x.sum(0), counts), ll.sum()


__all__ = ["e_step_pallas", "backward_step", "n_stats", "DEFAULT_CHUNK_PLANS"]
