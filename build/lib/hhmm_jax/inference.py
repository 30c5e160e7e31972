"""Exact inference on the flattened two-level chain of every failure model.

Every function takes :class:`~hhmm_jax.params.HHMMParams` and a
:class:`~hhmm_jax.batch.PlanBatch` and treats the ``M`` models of each of the
``B`` plans as independent 4-state chains (``s = (u, z)``; see
:mod:`hhmm_jax.chain`). Recursions are normalised per step (filter, smoother)
or max-shifted in log space (Viterbi), so they are stable at any ``T``.

Choices (METHOD.md leaves them open):

- Before a model's first active action it has no state; its reported
  distribution there is the prior ``pi_up x pi_low`` and its Viterbi labels are ``-1``.
- Passive steps carry no evidence and the identity transition.
- If an observation has zero likelihood under every state (a structural zero
  contradicted by data), the plan's log-likelihood becomes ``-inf`` and the
  filter keeps its prediction for that step instead of producing NaN.
- Computation runs in ``dtype`` (float32 by default). float64 needs
  ``jax.config.update("jax_enable_x64", True)``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (ModelParams, absorbs_evidence, emission_likelihood, gather_model_params, log_params,
                            max_predict, predict, pull_back, start_state)
from hhmm_jax.params import HHMMParams


# ---- results -------------------------------------------------------------------------------

class FilterResult(NamedTuple):
    """Online (filtered) beliefs: each value uses the observations up to and including its step.

    Attributes:
      p_up: ``[B, T, M]`` P(u_t = faulty | y_{0..t}): the model's failure probability.
      p_low: ``[B, T, M]`` P(z_t = faulty | y_{0..t}): the step-level symptom belief.
      p_up_action_end: ``[B, K, M]`` ``p_up`` at each action's last step.
      log_likelihood: ``[B]`` log P(y) of each plan (sum over its models).
      model_log_likelihood: ``[B, M]`` log P(y^m) of each model.
    """

    p_up: jax.Array
    p_low: jax.Array
    p_up_action_end: jax.Array
    log_likelihood: jax.Array
    model_log_likelihood: jax.Array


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
    """The online filter's carry for a batch of running robots.

    Attributes:
      alpha: ``[B, M, 2, 2]`` P(u, z | y so far).
      started: ``[B, M]`` bool, the model has had an active step.
      log_likelihood: ``[B, M]`` accumulated log P(y so far) per model.
    """

    alpha: jax.Array
    started: jax.Array
    log_likelihood: jax.Array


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

def init_filter_state(params: HHMMParams, model_group: jax.Array, dtype=jnp.float32) -> FilterState:
    """A fresh online filter for robots with models ``model_group [B, M]``."""
    dtype = resolve_dtype(dtype)
    mp = gather_model_params(params, model_group, dtype)
    B, M = model_group.shape
    return FilterState(start_state(mp), jnp.zeros((B, M), bool), jnp.zeros((B, M), dtype))


def _filter_step(state: FilterState, mp: ModelParams, symbols_t, active_t, boundary_t):
    start = boundary_t & ~state.started
    pred = predict(state.alpha, mp, active_t, boundary_t, start)
    lik = emission_likelihood(mp.emission, symbols_t)
    joint = pred * lik[..., None, :]
    c = joint.sum((-2, -1))
    ok = absorbs_evidence(active_t, c)
    alpha = jnp.where(ok[..., None, None], joint / jnp.where(ok, c, 1)[..., None, None], pred)
    log_c = jnp.where(ok, jnp.log(jnp.where(ok, c, 1)), jnp.where(active_t, -jnp.inf, 0.0))
    new = FilterState(alpha, state.started | boundary_t, state.log_likelihood + log_c)
    return new, (alpha, log_c, ok)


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
    """
    mp = gather_model_params(params, model_group, state.alpha.dtype)
    new, (alpha, _, _) = _filter_step(state, mp, symbols_t, active_t, boundary_t)
    return new, alpha[..., 1, :].sum(-1), alpha[..., :, 1].sum(-1)


def _time_major(batch: PlanBatch):
    return (jnp.moveaxis(batch.symbols, 1, 0), jnp.moveaxis(batch.active, 1, 0),
            jnp.moveaxis(batch.boundary, 1, 0))


def forward_scan(mp: ModelParams, batch: PlanBatch, dtype):
    """Run the normalised forward recursion over ``T``.

    Returns:
      ``(final_state, alphas [T, B, M, 2, 2], log_c [T, B, M], ok [T, B, M])`` where
      ``alphas[t]`` is the filtered distribution, ``log_c[t]`` the log normaliser
      (0 on passive steps), and ``ok[t]`` whether evidence was absorbed.
    """
    B, T, K, M, C = batch.shape
    init = FilterState(start_state(mp), jnp.zeros((B, M), bool), jnp.zeros((B, M), dtype))

    def step(state, xs):
        return _filter_step(state, mp, *xs)

    final, (alphas, log_c, ok) = jax.lax.scan(step, init, _time_major(batch))
    return final, alphas, log_c, ok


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
    final, alphas, _, _ = forward_scan(mp, batch, dtype)
    valid = _valid(batch)
    p_up = jnp.where(valid, jnp.moveaxis(alphas[..., 1, :].sum(-1), 0, 1), 0.0)
    p_low = jnp.where(valid, jnp.moveaxis(alphas[..., :, 1].sum(-1), 0, 1), 0.0)
    end = _gather_steps(p_up, batch.action_end - 1)
    end = jnp.where(batch.action_mask[:, :, None] & batch.model_mask[:, None, :], end, 0.0)
    model_ll = jnp.where(batch.model_mask, final.log_likelihood, 0.0)
    return FilterResult(p_up, p_low, end, model_ll.sum(-1), model_ll)


def filter_exact(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> FilterResult:
    """Filtered P(faulty) of both levels for every model and step (see :class:`FilterResult`)."""
    dtype = resolve_dtype(dtype)
    check_compatible(params, batch)
    return _filter(params, batch, dtype)


def backward_scan(mp: ModelParams, batch: PlanBatch, log_c: jax.Array, ok: jax.Array, dtype) -> jax.Array:
    """Scaled backward recursion: ``betas [T, B, M, 2, 2]`` with ``sum_s alpha_t beta_t = 1``."""
    B, T, K, M, C = batch.shape
    symbols, active, boundary = _time_major(batch)
    started_before = jnp.cumsum(boundary, axis=0) > boundary          # [T, B, M] started at an earlier step
    start = boundary & ~started_before
    c = jnp.exp(log_c)

    def step(beta_next, xs):
        sym_t, act_t, bnd_t, st_t, c_t, ok_t = xs
        # beta_next is beta at step t; produce beta at t-1 via step t's transition
        lik = emission_likelihood(mp.emission, sym_t)
        w = jnp.where(ok_t[..., None, None], beta_next * lik[..., None, :] / jnp.where(ok_t, c_t, 1)[..., None, None],
                      beta_next)
        beta_prev = pull_back(w, mp, act_t, bnd_t, st_t)
        return beta_prev, beta_next

    ones = jnp.ones((B, M, 2, 2), dtype)
    _, betas = jax.lax.scan(step, ones, (symbols, active, boundary, start, c, ok), reverse=True)
    return betas


@functools.partial(jax.jit, static_argnames=("dtype",))
def _smooth(params, batch, dtype):
    mp = gather_model_params(params, batch.model_group, dtype)
    final, alphas, log_c, ok = forward_scan(mp, batch, dtype)
    betas = backward_scan(mp, batch, log_c, ok, dtype)
    gamma = alphas * betas
    gamma = gamma / jnp.maximum(gamma.sum((-2, -1), keepdims=True), jnp.finfo(dtype).tiny)
    valid = _valid(batch)
    p_up = jnp.where(valid, jnp.moveaxis(gamma[..., 1, :].sum(-1), 0, 1), 0.0)
    p_low = jnp.where(valid, jnp.moveaxis(gamma[..., :, 1].sum(-1), 0, 1), 0.0)
    act = _gather_steps(p_up, batch.action_start)
    act = jnp.where(batch.action_mask[:, :, None] & batch.model_mask[:, None, :], act, 0.0)
    ll = jnp.where(batch.model_mask, final.log_likelihood, 0.0).sum(-1)
    return SmoothResult(p_up, p_low, act, ll)


def smooth_exact(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> SmoothResult:
    """Smoothed marginals of both levels (forward-backward; see :class:`SmoothResult`)."""
    dtype = resolve_dtype(dtype)
    check_compatible(params, batch)
    return _smooth(params, batch, dtype)


@functools.partial(jax.jit, static_argnames=("dtype",))
def _viterbi(params, batch, dtype):
    B, T, K, M, C = batch.shape
    mp = gather_model_params(params, batch.model_group, dtype)
    lmp = log_params(mp)
    symbols, active, boundary = _time_major(batch)

    def step(carry, xs):
        delta, offset, started = carry
        sym_t, act_t, bnd_t = xs
        start = bnd_t & ~started
        pred, bp = max_predict(delta, lmp, act_t, bnd_t, start)
        log_lik = jnp.log(emission_likelihood(mp.emission, sym_t))
        val = jnp.where(act_t[..., None, None], pred + log_lik[..., None, :], pred)
        shift = val.max((-2, -1))
        shift = jnp.where(jnp.isfinite(shift) & act_t, shift, 0.0)
        return (val - shift[..., None, None], offset + shift, started | bnd_t), bp

    init = (jnp.log(start_state(mp)), jnp.zeros((B, M), dtype), jnp.zeros((B, M), bool))
    (delta, offset, ever_started), bps = jax.lax.scan(step, init, (symbols, active, boundary))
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
    return _viterbi(params, batch, dtype)


__all__ = ["FilterResult", "SmoothResult", "ViterbiResult", "FilterState", "filter_exact", "smooth_exact",
           "viterbi_exact", "init_filter_state", "filter_update", "forward_scan", "backward_scan",
           "check_compatible", "resolve_dtype", "viterbi_result"]
