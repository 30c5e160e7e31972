"""Exact inference on the flattened two-level chain of every failure model.

Every function takes :class:`~hhmm_jax.params.HHMMParams` and a
:class:`~hhmm_jax.batch.PlanBatch` and treats the ``M`` models of each of the
``B`` plans as independent 4-state chains (``s = (u, z)``; see
:mod:`hhmm_jax.chain`). Recursions are normalised per step and per u-block,
with the log-odds of ``u`` carried beside them (filter, smoother), or
max-shifted in log space (Viterbi); log-likelihoods and Viterbi offsets are
summed with compensation. So they are stable at any ``T``, and a branch of
``u`` that one long action makes very unlikely is not lost (issue 15).

Choices (METHOD.md leaves them open):

- Before a model's first active action it has no state; its reported
  distribution there is the prior ``pi_up x pi_low`` and its Viterbi labels are ``-1``.
- Passive steps carry no evidence and the identity transition.
- If an observation has zero likelihood under every state (a structural zero
  contradicted by data), the plan's log-likelihood becomes ``-inf`` and the
  filter keeps its prediction for that step instead of producing NaN.
- Computation runs in ``dtype`` (float32 by default). float64 needs
  ``jax.config.update("jax_enable_x64", True)``.
- Parameters are checked at every entry point (:func:`check_param_values`:
  finite, non-negative, stochastic rows), outside ``jit``; traced values (a
  caller's own ``jit``) are not checked.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (Belief, ModelParams, emission_evidence, emission_log_likelihood, emission_pairs,
                            end_future, filter_step, gather_model_params, kahan_add, log_params, marginals,
                            max_predict, model_rows, predict, smooth_step, start_belief)
from hhmm_jax.params import CPT_FIELDS, HHMMParams


# ---- results -------------------------------------------------------------------------------

class FilterResult(NamedTuple):
    """Online (filtered) beliefs: each value uses the observations up to and including its step.

    Attributes:
      p_up: ``[B, T, M]`` P(u_t = faulty | y_{0..t}): the model's failure probability.
      p_low: ``[B, T, M]`` P(z_t = faulty | y_{0..t}): the step-level symptom belief.
      p_up_action_end: ``[B, K, M]`` ``p_up`` at each action's last step.
      log_likelihood: ``[B]`` log P(y) of each plan (sum over its models).
      model_log_likelihood: ``[B, M]`` log P(y^m) of each model.
      log_odds_action_end: ``[B, K, M]`` ``log P(u = faulty) - log P(u = ok)`` at each action's last
        step, to full precision where ``p_up_action_end`` saturates at 0 or 1 (``+-inf``: certain);
        0 on padding. For tie-breaking in :func:`~hhmm_jax.isolation.rank_candidates`.
        ``None`` from :func:`~hhmm_jax.fast.filter_fast`'s fast engines.
    """

    p_up: jax.Array
    p_low: jax.Array
    p_up_action_end: jax.Array
    log_likelihood: jax.Array
    model_log_likelihood: jax.Array
    log_odds_action_end: jax.Array | None = None


class SmoothResult(NamedTuple):
    """Smoothed beliefs given all of each plan's observations.

    Attributes:
      p_up: ``[B, T, M]`` P(u_t = faulty | y).
      p_low: ``[B, T, M]`` P(z_t = faulty | y).
      p_up_action: ``[B, K, M]`` P(u during action k = faulty | y).
      log_likelihood: ``[B]``.
    """

    p_up: jax.Array
    p_low: jax.Array
    p_up_action: jax.Array
    log_likelihood: jax.Array


class ViterbiResult(NamedTuple):
    """The jointly most probable ``(u, z)`` path of every model.

    Attributes:
      u: ``[B, T, M]`` int8 upper labels; ``-1`` before the model's first active action and on padding.
      z: ``[B, T, M]`` int8 lower labels on active steps, ``-1`` elsewhere.
      u_action: ``[B, K, M]`` int8 upper label during each related action, ``-1`` elsewhere.
      log_prob: ``[B]`` log P(best paths, y) summed over the plan's models.
    """

    u: jax.Array
    z: jax.Array
    u_action: jax.Array
    log_prob: jax.Array


class FilterState(NamedTuple):
    """The online filter's carry for a batch of running robots (lane arrays ``[B, M]``).

    Attributes:
      belief: the :class:`~hhmm_jax.chain.Belief` ``P(u, z | y so far)`` per u-block, with the log-odds of ``u``.
      started: ``[B, M]`` bool, the model has had an active step.
      log_likelihood: ``[B, M]`` accumulated log P(y so far) per model.
      compensation: ``[B, M]`` the rounding error of that sum (compensated summation).
    """

    belief: Belief
    started: jax.Array
    log_likelihood: jax.Array
    compensation: jax.Array


# ---- validation at the boundary ------------------------------------------------------------

def _x64_enabled() -> bool:
    return bool(jax.config.jax_enable_x64)


def resolve_dtype(dtype=None):
    """The computation dtype: float32 or float64 (``None``: float64 if x64 is enabled, else float32).

    Raises ``ValueError`` for other dtypes, and for float64 while 64-bit JAX is off.
    """
    if dtype is None:
        return jnp.dtype(jnp.float64 if _x64_enabled() else jnp.float32)
    dtype = jnp.dtype(dtype)
    if dtype not in (jnp.float32, jnp.float64):
        raise ValueError(f"dtype: {dtype} is not supported; use float32 or float64")
    if dtype == jnp.float64 and not _x64_enabled():
        raise ValueError("dtype=float64 needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
                         "before creating arrays")
    return dtype


def check_compatible(params: HHMMParams, batch: PlanBatch) -> None:
    """Shape checks of ``params`` against ``batch`` (raises ``ValueError`` naming the field)."""
    B, T, K, M, C = batch.shape
    G, Cp, _, V = np.shape(params.emission)
    if Cp != C:
        raise ValueError(f"params.emission has {Cp} channels but batch.symbols has {C}; "
                         "use parameters made for the batch's spec")
    if np.shape(params.A_low) != (G, 2, 2, 2) or np.shape(params.pi_up) != (G, 2):
        raise ValueError("params: inconsistent group axis across fields")
    for leaf in (batch.model_group, batch.symbols):
        if isinstance(leaf, jax.core.Tracer):
            return
    lo, hi = _extent(batch.model_group, batch.model_mask)
    if hi is not None and (hi >= G or lo < 0):
        raise ValueError(f"batch.model_group: group index {hi if hi >= G else lo} but params have {G} groups")
    top = _largest(batch.symbols)
    if top is not None and top >= V:
        raise ValueError(f"batch.symbols: symbol {top} but params.emission has only {V} symbols")


def check_param_values(params: HHMMParams, atol: float = 1e-5) -> None:
    """``ValueError`` naming the field, group and row unless every CPT of ``params`` is a probability
    table: finite, non-negative, each row (last axis) summing to 1 within ``atol``; an emission row may
    also be all zero (a channel the group's failure type lacks).

    Skipped where a field is traced (under ``jit``: the caller outside it checks). Device arrays are
    reduced on their device (one boolean per field comes back, as :func:`check_compatible` does);
    anything else is checked in NumPy. :func:`hhmm_jax.params.validate_params` checks the same and
    more against a spec (padding symbols, shapes, cause strengths) when parameters are loaded.
    """
    leaves = [getattr(params, k) for k in CPT_FIELDS]
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    if any(isinstance(x, jax.Array) for x in leaves):
        if not np.asarray(_bad_tables(leaves, atol)).any():
            return
    _explain_bad_tables(params, atol)


def _bad_rows(x, xp, atol, may_be_empty):
    """Per-row flags ``(not finite, negative, bad sum)`` of a table (rows on the last axis)."""
    s = x.sum(-1)
    sum_bad = xp.abs(s - 1) > atol
    if may_be_empty:
        sum_bad = sum_bad & (s != 0)
    return ~xp.isfinite(x).all(-1), (x < 0).any(-1), sum_bad


@functools.partial(jax.jit, static_argnames=("atol",))
def _bad_tables(leaves, atol):
    return jnp.stack([jnp.stack([f.any() for f in _bad_rows(jnp.asarray(x), jnp, atol, k == "emission")])
                      for k, x in zip(CPT_FIELDS, leaves)])


def _explain_bad_tables(params: HHMMParams, atol: float) -> None:
    """Raise the :func:`check_param_values` error for the first bad row (NumPy; no-op if none)."""
    fixes = ("contains NaN or inf; use finite probabilities",
             "contains negative entries; probabilities are >= 0",
             "sums to {s:.6g}, not 1; normalise the row (each CPT row is a probability distribution)")
    for name in CPT_FIELDS:
        x = np.asarray(getattr(params, name), np.float64)
        for flags, fix in zip(_bad_rows(x, np, atol, name == "emission"), fixes):
            if flags.any():
                idx = tuple(int(i) for i in np.argwhere(flags)[0])
                rest = "".join(f"[{i}]" for i in idx[1:])
                raise ValueError(f"params.{name}[group {idx[0]}]{rest}: row {x[idx].tolist()} "
                                 + fix.format(s=x[idx].sum()))


# Batch-wide reductions run where the array lives: a device array on its device (one scalar comes back,
# not the array), anything else in NumPy.

def _largest(x) -> int | None:
    """The largest value of integer array ``x`` (``None`` if empty)."""
    xp = jnp if isinstance(x, jax.Array) else np
    return int(xp.max(x)) if np.size(x) else None


def _extent(x, mask) -> tuple[int | None, int | None]:
    """``(min, max)`` of integer array ``x`` where ``mask`` (``(None, None)`` where nothing is)."""
    xp = jnp if isinstance(x, jax.Array) else np
    x, mask = xp.asarray(x), xp.asarray(mask)
    if x.size == 0 or not bool(xp.any(mask)):
        return None, None
    info = np.iinfo(x.dtype)
    return int(xp.min(xp.where(mask, x, info.max))), int(xp.max(xp.where(mask, x, info.min)))


# ---- the scans -----------------------------------------------------------------------------

def _fresh_state(mp: ModelParams, dtype) -> FilterState:
    B, M = mp.pi_up.shape[:2]
    zeros = jnp.zeros((B, M), dtype)
    bel = start_belief(model_rows(mp))
    return FilterState(bel, jnp.zeros((B, M), bool), zeros, zeros)


def init_filter_state(params: HHMMParams, model_group: jax.Array, dtype=jnp.float32) -> FilterState:
    """A fresh online filter for robots with models ``model_group [B, M]``."""
    dtype = resolve_dtype(dtype)
    check_param_values(params)
    return _fresh_state(gather_model_params(params, model_group, dtype), dtype)


def _channels(symbols_t) -> list:
    """``[..., C]`` int symbols -> the ``C`` int32 arrays of :func:`~hhmm_jax.chain.emission_evidence`."""
    return [symbols_t[..., c].astype(jnp.int32) for c in range(symbols_t.shape[-1])]


def _filter_step(state: FilterState, rows, V, symbols_t, active_t, boundary_t):
    start = boundary_t & ~state.started
    lik, shift = emission_evidence(rows.log_emission, _channels(symbols_t), V)
    bel, inc, ok = filter_step(state.belief, rows, emission_pairs(lik), shift, active_t, boundary_t, start)
    ll, comp = kahan_add(state.log_likelihood, state.compensation, inc)
    return FilterState(bel, state.started | boundary_t, ll, comp), (bel, inc, ok)


def filter_update(params: HHMMParams, state: FilterState, model_group: jax.Array, symbols_t: jax.Array,
                  active_t: jax.Array, boundary_t: jax.Array) -> tuple[FilterState, jax.Array, jax.Array]:
    """Advance the online filter by one observation step (what a robot's monitor calls each period).

    Args:
      state: the carry from :func:`init_filter_state` or the previous call.
      model_group: ``[B, M]`` group of each model.
      symbols_t: ``[B, M, C]`` this step's symbols (``-1`` missing).
      active_t: ``[B, M]`` bool, the model is related to the running action.
      boundary_t: ``[B, M]`` bool, this is the first step of that action.
    Returns:
      ``(new_state, p_up [B, M], p_low [B, M])`` filtered P(faulty) at this step.

    ``params`` are checked (:func:`check_param_values`) unless they are traced (under ``jit``).
    """
    check_param_values(params)
    mp = gather_model_params(params, model_group, state.log_likelihood.dtype)
    new, (bel, _, _) = _filter_step(state, model_rows(mp), mp.emission.shape[-1], symbols_t, active_t, boundary_t)
    return (new,) + marginals(bel)


def _time_major(batch: PlanBatch):
    return (jnp.moveaxis(batch.symbols, 1, 0), jnp.moveaxis(batch.active, 1, 0),
            jnp.moveaxis(batch.boundary, 1, 0))


def forward_scan(mp: ModelParams, batch: PlanBatch, dtype):
    """Run the forward recursion over ``T`` (per u-block, log-odds of ``u`` carried).

    Returns:
      ``(final_state, beliefs, log_c [T, B, M], ok [T, B, M])`` where ``beliefs`` is the
      :class:`~hhmm_jax.chain.Belief` of every step (fields with a leading ``T`` axis; the filtered
      distribution), ``log_c[t]`` the step's ``log P(y_t | y_<t)`` (0 on passive steps), and
      ``ok[t]`` whether evidence was absorbed.
    """
    rows = model_rows(mp)
    V = mp.emission.shape[-1]

    def step(state, xs):
        return _filter_step(state, rows, V, *xs)

    final, (beliefs, log_c, ok) = jax.lax.scan(step, _fresh_state(mp, dtype), _time_major(batch))
    return final, beliefs, log_c, ok


def _valid(batch: PlanBatch) -> jax.Array:
    """``[B, T, M]`` bool: a real step of a real model."""
    return batch.step_mask[:, :, None] & batch.model_mask[:, None, :]


def _gather_steps(x_btm: jax.Array, steps_bk: jax.Array) -> jax.Array:
    """``x[b, steps[b, k], m]`` for ``x [B, T, M]`` and ``steps [B, K]`` (clipped)."""
    T = x_btm.shape[1]
    return jnp.take_along_axis(x_btm, jnp.clip(steps_bk, 0, T - 1)[:, :, None], axis=1)


@functools.partial(jax.jit, static_argnames=("dtype",))
def _filter(params, batch, dtype):
    mp = gather_model_params(params, batch.model_group, dtype)
    final, beliefs, _, _ = forward_scan(mp, batch, dtype)
    p_up, p_low, log_odds = _per_step(batch, *marginals(beliefs), beliefs.d)
    amask = batch.action_mask[:, :, None] & batch.model_mask[:, None, :]
    end, end_odds = (jnp.where(amask, _gather_steps(x, batch.action_end - 1), 0.0) for x in (p_up, log_odds))
    model_ll = jnp.where(batch.model_mask, final.log_likelihood, 0.0)
    return FilterResult(p_up, p_low, end, model_ll.sum(-1), model_ll, end_odds)


def filter_exact(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> FilterResult:
    """Filtered P(faulty) of both levels for every model and step (see :class:`FilterResult`)."""
    dtype = resolve_dtype(dtype)
    check_compatible(params, batch)
    check_param_values(params)
    return _filter(params, batch, dtype)


def _per_step(batch: PlanBatch, *xs):
    """Time-major ``[T, B, M]`` arrays -> ``[B, T, M]``, 0 off the plans' steps and models."""
    valid = _valid(batch)
    return tuple(jnp.where(valid, jnp.moveaxis(x, 0, 1), 0.0) for x in xs)


def backward_scan(mp: ModelParams, batch: PlanBatch, beliefs: Belief, ok: jax.Array):
    """The backward pass over ``T`` after :func:`forward_scan`: ``(P(u = 1 | y), P(z = 1 | y))``, each
    ``[T, B, M]``, from the per-u-block messages of :func:`~hhmm_jax.chain.smooth_step`."""
    rows = model_rows(mp)
    V = mp.emission.shape[-1]
    symbols, active, boundary = _time_major(batch)
    start = boundary & ~(jnp.cumsum(boundary, axis=0) > boundary)      # [T, B, M] the first boundary
    first = start_belief(rows)
    prev = jax.tree_util.tree_map(lambda f, x: jnp.concatenate([jnp.broadcast_to(f, x.shape[1:])[None], x[:-1]]),
                                  first, beliefs)                        # the belief at t - 1

    def step(fut, xs):
        bel_prev, sym_t, act_t, bnd_t, st_t, ok_t = xs
        pred, _ = predict(bel_prev, rows, act_t, bnd_t, st_t)
        lik, _ = emission_evidence(rows.log_emission, _channels(sym_t), V)
        post, fut = smooth_step(fut, pred, emission_pairs(lik), ok_t, rows, act_t, bnd_t, st_t)
        p_low = jnp.minimum(post.gamma[0][1] + post.gamma[1][1], 1.0)
        return fut, (post.p_u[1], p_low)

    _, (p_up, p_low) = jax.lax.scan(step, end_future(first.d), (prev, symbols, active, boundary, start, ok),
                                    reverse=True)
    return p_up, p_low


@functools.partial(jax.jit, static_argnames=("dtype",))
def _smooth(params, batch, dtype):
    mp = gather_model_params(params, batch.model_group, dtype)
    final, beliefs, _, ok = forward_scan(mp, batch, dtype)
    p_up, p_low = _per_step(batch, *backward_scan(mp, batch, beliefs, ok))
    act = _gather_steps(p_up, batch.action_start)
    act = jnp.where(batch.action_mask[:, :, None] & batch.model_mask[:, None, :], act, 0.0)
    ll = jnp.where(batch.model_mask, final.log_likelihood, 0.0).sum(-1)
    return SmoothResult(p_up, p_low, act, ll)


def smooth_exact(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> SmoothResult:
    """Smoothed marginals of both levels (forward-backward; see :class:`SmoothResult`)."""
    dtype = resolve_dtype(dtype)
    check_compatible(params, batch)
    check_param_values(params)
    return _smooth(params, batch, dtype)


@functools.partial(jax.jit, static_argnames=("dtype",))
def _viterbi(params, batch, dtype):
    B, T, K, M, C = batch.shape
    mp = gather_model_params(params, batch.model_group, dtype)
    lmp = log_params(mp)
    symbols, active, boundary = _time_major(batch)

    rows = model_rows(mp)
    V = mp.emission.shape[-1]

    def step(carry, xs):
        delta, offset, comp, started = carry
        sym_t, act_t, bnd_t = xs
        start = bnd_t & ~started
        pred, bp = max_predict(delta, lmp, act_t, bnd_t, start)
        log_lik = jnp.stack(emission_log_likelihood(rows.log_emission, _channels(sym_t), V), -1)
        val = jnp.where(act_t[..., None, None], pred + log_lik[..., None, :], pred)
        shift = val.max((-2, -1))
        shift = jnp.where(jnp.isfinite(shift) & act_t, shift, 0.0)
        offset, comp = kahan_add(offset, comp, shift)
        return (val - shift[..., None, None], offset, comp, started | bnd_t), bp

    zeros = jnp.zeros((B, M), dtype)
    init = (lmp.pi_up[..., :, None] + lmp.pi_low, zeros, zeros, jnp.zeros((B, M), bool))
    (delta, offset, _, ever_started), bps = jax.lax.scan(step, init, (symbols, active, boundary))
    flat = delta.reshape(B, M, 4)
    last = flat.argmax(-1)
    best = jnp.where(ever_started, flat.max(-1) + offset, 0.0)

    def back(s_next, bp_t):
        # bp_t[b, m, u, z]: predecessor at t-1 of state (u, z) at t
        s_prev = jnp.take_along_axis(bp_t.reshape(B, M, 4), s_next[..., None], axis=-1)[..., 0]
        return s_prev.astype(jnp.int32), s_next

    _, states = jax.lax.scan(back, last.astype(jnp.int32), bps, reverse=True)   # [T, B, M]
    return viterbi_result(batch, jnp.moveaxis(states, 0, 1), best)


def viterbi_result(batch: PlanBatch, states: jax.Array, best: jax.Array) -> ViterbiResult:
    """The :class:`ViterbiResult` of a decoded path: ``states [B, T, M]`` (``2 u + z``, any int
    dtype) and the per-model best log-probability ``best [B, M]``, with the masks and ``-1``
    conventions documented there (shared by :func:`viterbi_exact` and the fast decoder)."""
    s = states.astype(jnp.int32)
    started = jnp.cumsum(batch.boundary, axis=1) > 0
    u = jnp.where(started & batch.step_mask[:, :, None], s // 2, -1).astype(jnp.int8)
    z = jnp.where(batch.active, s % 2, -1).astype(jnp.int8)
    u_act = jnp.where(batch.related, _gather_steps(u, batch.action_start), -1).astype(jnp.int8)
    return ViterbiResult(u, z, u_act, jnp.where(batch.model_mask, best, 0.0).sum(-1))


def viterbi_exact(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> ViterbiResult:
    """Jointly most probable ``(u, z)`` labels of both levels (see :class:`ViterbiResult`)."""
    dtype = resolve_dtype(dtype)
    check_compatible(params, batch)
    check_param_values(params)
    return _viterbi(params, batch, dtype)


__all__ = ["FilterResult", "SmoothResult", "ViterbiResult", "FilterState", "filter_exact", "smooth_exact",
           "viterbi_exact", "init_filter_state", "filter_update", "forward_scan", "backward_scan",
           "check_compatible", "check_param_values", "resolve_dtype", "viterbi_result"]
