"""EM (Baum-Welch) on the flattened two-level chain of every failure model.

E-step (:func:`expected_counts`): the engine's normalised
:func:`~hhmm_jax.inference.forward_scan` gives filtered ``alpha_t [B, M, 2, 2]``
and normalisers ``c_t``; a reverse scan then runs the scaled backward
recursion (``beta_t`` with ``sum alpha_t beta_t = 1``, exactly as
:func:`~hhmm_jax.inference.backward_scan`) and accumulates the expected counts
in its carry, so no ``[T, B, M, 2, 2, 2]`` array is built. With
``w_t = beta_t * lik_t / c_t`` (``lik_t [z']`` the emission likelihood):

- lower ``xi[u, z, z'] = alpha_{t-1}[u, z] A_low[u, z, z'] w_t[u, z']`` on
  active non-boundary steps;
- upper ``xi[u, u'] = (sum_z alpha_{t-1}[u, z]) A_up[u, u'] sum_z' pi_low[u', z'] w_t[u', z']``
  at boundary steps after the first;
- ``pi_low[u, z]`` from ``gamma_t = alpha_t beta_t`` at boundary steps,
  ``pi_up[u]`` from ``gamma_t`` summed over ``z`` at the first boundary step;
- ``emission[c, z, y]`` from ``gamma_t`` summed over ``u`` on active steps where ``y_t[c]`` is observed.

Per-model statistics ``[B, M, ...]`` are pooled by group with segment sums
over ``model_group``. A model whose evidence is impossible under the current
parameters (log-likelihood ``-inf``) contributes no counts.

M-step: :func:`learning.stats.normalise` with the structure mask and the
optional Dirichlet pseudo-counts (then EM climbs the log *posterior*; the
reported history is always the log-likelihood). Rows without expected counts
keep their current value, so the log-likelihood never decreases (for ML) and
no NaN appears.

Semi-supervised: where a label is known (``labels.u`` / ``labels.z`` >= 0 on
an active step) the evidence of that step is multiplied by the indicator of
the labelled state (:func:`clamp_from_labels`); the statuses are not used as
evidence by EM (the noisy-OR parameters are estimated separately, see
:func:`learning.counting.estimate_noisy_or`).

The loop (:func:`fit_em`) is one ``jax.lax.while_loop`` inside one ``jit``:
it stops when the relative log-likelihood change ``|l_k - l_{k-1}| / |l_{k-1}|``
falls below ``tol`` or after ``max_iter`` iterations. A second call with the
same shapes, dtypes and ``max_iter`` reuses the compiled loop.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (ModelParams, emission_likelihood, gather_model_params, predict, pull_back,
                            start_state)
from hhmm_jax.inference import FilterState, forward_scan
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Labels
from learning.inputs import check_batch, check_labels, check_loop_settings
from learning.order import canonical_order
from learning.stats import (Counts, check_group_coverage, check_params_for, check_structure, models_per_group,
                            normalise, pool_by_group, pseudo_counts, structure_mask)

TRACE_COUNT = {"fit_em": 0, "expected_counts": 0}
"""How often the jitted functions were traced (a test checks that a second call does not retrace)."""


class EMResult(NamedTuple):
    """Result of :func:`fit_em`.

    Attributes:
      params: the fitted parameters (JAX arrays in the fit's dtype).
      log_likelihood: ``[max_iter]`` log-likelihood of the parameters before
        each M-step (entry ``i`` belongs to iteration ``i``); NaN past ``n_iter``.
      n_iter: ``[]`` int, iterations run (M-steps applied).
      converged: ``[]`` bool, the tolerance was met before ``max_iter``.
      final_log_likelihood: ``[]`` log-likelihood of the returned ``params``.
    """

    params: HHMMParams
    log_likelihood: jax.Array
    n_iter: jax.Array
    converged: jax.Array
    final_log_likelihood: jax.Array


def _time_major(batch: PlanBatch):
    return (jnp.moveaxis(batch.symbols, 1, 0), jnp.moveaxis(batch.active, 1, 0),
            jnp.moveaxis(batch.boundary, 1, 0))


def _first_boundary(boundary_tbm):
    return boundary_tbm & ~(jnp.cumsum(boundary_tbm, axis=0) > boundary_tbm)


def clamp_from_labels(batch: PlanBatch, labels: Labels, dtype=jnp.float32) -> jax.Array:
    """``[B, T, M, 2, 2]`` evidence indicator: 1 on states ``(u, z)`` consistent with the known labels.

    A ``-1`` label leaves its level unconstrained. Check the labels first with
    :func:`learning.inputs.check_labels`.
    """
    u = jnp.asarray(labels.u).astype(jnp.int32)[..., None, None]
    z = jnp.asarray(labels.z).astype(jnp.int32)[..., None, None]
    uu = jnp.arange(2)[:, None]
    zz = jnp.arange(2)[None, :]
    ok = ((u < 0) | (u == uu)) & ((z < 0) | (z == zz))
    return (ok & jnp.asarray(batch.active)[..., None, None] | ~jnp.asarray(batch.active)[..., None, None]
            ).astype(dtype)


def _forward_clamped(mp: ModelParams, batch: PlanBatch, ev_tbm, dtype):
    """The engine's forward recursion with an extra evidence factor ``ev [T, B, M, 2, 2]``."""
    B, T, K, M, C = batch.shape
    init = FilterState(start_state(mp), jnp.zeros((B, M), bool), jnp.zeros((B, M), dtype))

    def step(state, xs):
        sym_t, act_t, bnd_t, ev_t = xs
        st = bnd_t & ~state.started
        pred = predict(state.alpha, mp, act_t, bnd_t, st)
        lik = emission_likelihood(mp.emission, sym_t)
        joint = pred * lik[..., None, :] * ev_t
        c = joint.sum((-2, -1))
        ok = act_t & (c > 0) & jnp.isfinite(c)
        alpha = jnp.where(ok[..., None, None], joint / jnp.where(ok, c, 1)[..., None, None], pred)
        log_c = jnp.where(ok, jnp.log(jnp.where(ok, c, 1)), jnp.where(act_t, -jnp.inf, 0.0))
        return FilterState(alpha, state.started | bnd_t, state.log_likelihood + log_c), (alpha, log_c, ok)

    sym, act, bnd = _time_major(batch)
    final, (alphas, log_c, ok) = jax.lax.scan(step, init, (sym, act, bnd, ev_tbm))
    return final, alphas, log_c, ok


def _forward(mp, batch, clamp, dtype):
    if clamp is None:
        return forward_scan(mp, batch, dtype)
    return _forward_clamped(mp, batch, jnp.moveaxis(jnp.asarray(clamp, dtype), 1, 0), dtype)


def _e_step(params: HHMMParams, batch: PlanBatch, clamp, n_groups: int, dtype):
    """Expected counts ``[G, ...]`` and the total log-likelihood ``[]`` (module docstring)."""
    B, T, K, M, C = batch.shape
    mp = gather_model_params(params, batch.model_group, dtype)
    V = mp.emission.shape[-1]
    final, alphas, log_c, ok = _forward(mp, batch, clamp, dtype)
    model_ll = jnp.where(batch.model_mask, final.log_likelihood, 0.0)
    good = batch.model_mask & jnp.isfinite(model_ll)                         # [B, M]
    sym, act, bnd = _time_major(batch)
    st = _first_boundary(bnd)
    alpha_prev = jnp.concatenate([start_state(mp)[None], alphas[:-1]], axis=0)
    ev = None if clamp is None else jnp.moveaxis(jnp.asarray(clamp, dtype), 1, 0)
    vs = jnp.arange(V)

    def step(carry, xs):
        beta, acc = carry
        if ev is None:
            sym_t, act_t, bnd_t, st_t, logc_t, ok_t, a_t, ap_t = xs
            ev_t = 1.0
        else:
            sym_t, act_t, bnd_t, st_t, logc_t, ok_t, a_t, ap_t, ev_t = xs
        lik = emission_likelihood(mp.emission, sym_t)                         # [B, M, 2]
        inv_c = jnp.where(ok_t, jnp.exp(-jnp.where(ok_t, logc_t, 0.0)), 1.0)
        w = jnp.where(ok_t[..., None, None], beta * lik[..., None, :] * ev_t * inv_c[..., None, None], beta)
        gamma = a_t * beta
        m_ok = ok_t & good
        lower = (m_ok & ~bnd_t)[..., None, None, None]
        upper = (m_ok & bnd_t & ~st_t)[..., None, None]
        xi_low = ap_t[..., :, :, None] * mp.A_low * w[..., :, None, :]
        per_u = (mp.pi_low * w).sum(-1)                                        # [B, M, u']
        xi_up = ap_t.sum(-1)[..., :, None] * mp.A_up * per_u[..., None, :]
        yo = (sym_t.astype(jnp.int32)[..., None] == vs).astype(dtype)         # [B, M, C, V]
        gz = jnp.where(m_ok[..., None], gamma.sum(-2), 0.0)                   # [B, M, z]
        acc = Counts(
            pi_up=acc.pi_up + jnp.where((m_ok & st_t)[..., None], gamma.sum(-1), 0.0),
            A_up=acc.A_up + jnp.where(upper, xi_up, 0.0),
            pi_low=acc.pi_low + jnp.where((m_ok & bnd_t)[..., None, None], gamma, 0.0),
            A_low=acc.A_low + jnp.where(lower, xi_low, 0.0),
            emission=acc.emission + gz[..., None, :, None] * yo[..., :, None, :])
        return (pull_back(w, mp, act_t, bnd_t, st_t), acc), None

    zeros = Counts(jnp.zeros((B, M, 2), dtype), jnp.zeros((B, M, 2, 2), dtype), jnp.zeros((B, M, 2, 2), dtype),
                   jnp.zeros((B, M, 2, 2, 2), dtype), jnp.zeros((B, M, C, 2, V), dtype))
    xs = (sym, act, bnd, st, log_c, ok, alphas, alpha_prev) + (() if ev is None else (ev,))
    (_, per_model), _ = jax.lax.scan(step, (jnp.ones((B, M, 2, 2), dtype), zeros), xs, reverse=True)
    counts = pool_by_group(per_model, batch.model_group, batch.model_mask, n_groups)
    return counts, model_ll.sum()


@functools.partial(jax.jit, static_argnames=("n_groups", "dtype"))
def _expected_counts_jit(params, batch, clamp, n_groups, dtype):
    TRACE_COUNT["expected_counts"] += 1
    params = HHMMParams(*(jnp.asarray(x, dtype) for x in params))
    return _e_step(params, batch, clamp, n_groups, dtype)


def _resolve_dtype(dtype):
    if dtype is None:
        return jnp.dtype(jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype: float64 needs jax.config.update('jax_enable_x64', True)")
    if dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(f"dtype: {dtype} is not float32 or float64")
    return dtype


def expected_counts(params: HHMMParams, batch: PlanBatch, spec: Spec, labels: Labels | None = None,
                    dtype=None, validate: bool = True) -> tuple[Counts, jax.Array]:
    """One E-step: expected :class:`Counts` ``[G, ...]`` and the log-likelihood ``[]`` (jitted)."""
    dtype = _resolve_dtype(dtype)
    if validate:
        check_params_for(params, spec)
        check_batch(batch, spec, "batch")
        if labels is not None:
            check_labels(batch, labels, "labels")
    clamp = None if labels is None else clamp_from_labels(batch, labels, dtype)
    return _expected_counts_jit(params, batch, clamp, len(spec.groups), dtype)


@functools.partial(jax.jit, static_argnames=("n_groups", "max_iter", "dtype"))
def _fit_em_jit(params0, batch, clamp, structure, prior, tol, n_groups, max_iter, dtype):
    TRACE_COUNT["fit_em"] += 1
    params0 = HHMMParams(*(jnp.asarray(x, dtype) for x in params0))
    tol = jnp.asarray(tol, dtype)

    def cond(state):
        _, it, _, done = state
        return (it < max_iter) & ~done

    def body(state):
        p, it, hist, _ = state
        counts, ll = _e_step(p, batch, clamp, n_groups, dtype)
        new = normalise(counts, structure, p, prior)
        prev = hist[jnp.maximum(it - 1, 0)]
        rel = jnp.abs(ll - prev) / jnp.maximum(jnp.abs(prev), jnp.finfo(dtype).tiny)
        done = (it > 0) & jnp.isfinite(ll) & jnp.isfinite(prev) & (rel < tol)
        return new, it + 1, hist.at[it].set(ll), done

    hist0 = jnp.full((max_iter,), jnp.nan, dtype)
    params, n_iter, hist, done = jax.lax.while_loop(cond, body, (params0, jnp.asarray(0), hist0,
                                                                 jnp.asarray(False)))
    mp = gather_model_params(params, batch.model_group, dtype)
    final, _, _, _ = _forward(mp, batch, clamp, dtype)
    final_ll = jnp.where(batch.model_mask, final.log_likelihood, 0.0).sum()
    return EMResult(params, hist, n_iter, done, final_ll)


def fit_em(init: HHMMParams, batch: PlanBatch, spec: Spec, *, labels: Labels | None = None,
           tol: float = 1e-6, max_iter: int = 100, prior: float | Counts | None = None,
           structure: Counts | None = None, on_empty: str = "keep", reorder: bool = True,
           dtype=None) -> EMResult:
    """Fit the CPTs by EM from ``init`` (unsupervised, or semi-supervised with ``labels``).

    Args:
      init: starting parameters; their zeros are the structural zeros unless
        ``structure`` is given; ``cause_strength`` / ``leak`` are kept.
      batch: the observations ``[B, T, K, M, C]``.
      spec: their specification (the batch and ``init`` are checked against it).
      labels: optional known labels (``-1`` = unknown); the evidence is
        clamped where they are given (module docstring).
      tol: relative log-likelihood change that stops the loop, in ``[0, 1)``
        (0 runs ``max_iter`` iterations unless the change is exactly 0).
      max_iter: the most iterations (static: it sizes the history).
      prior: Dirichlet pseudo-counts (scalar or :class:`Counts`), or None (ML).
      structure: bool masks of allowed entries (default: ``init > 0``).
      on_empty: ``"keep"`` or ``"error"`` for a group with no data and no prior.
      reorder: apply :func:`learning.order.canonical_order` to the result (label switching).
      dtype: float32 or float64 (default float64 if x64 is enabled).
    Returns:
      :class:`EMResult`.
    """
    tol, max_iter = check_loop_settings(tol, max_iter)
    dtype = _resolve_dtype(dtype)
    check_params_for(init, spec, "init")
    check_batch(batch, spec, "batch")
    if labels is not None:
        check_labels(batch, labels, "labels")
    structure = structure_mask(init, spec) if structure is None else structure
    check_structure(structure, spec)
    a = None if prior is None else pseudo_counts(structure, prior)
    check_group_coverage(spec, models_per_group(batch.model_group, batch.model_mask, len(spec.groups)), a,
                         on_empty)
    clamp = None if labels is None else clamp_from_labels(batch, labels, dtype)
    structure = Counts(*(jnp.asarray(s) for s in structure))
    a = None if a is None else Counts(*(jnp.asarray(x, dtype) for x in a))
    batch = PlanBatch(*(jnp.asarray(x) for x in batch))
    res = _fit_em_jit(init, batch, clamp, structure, a, tol, len(spec.groups), max_iter, dtype)
    if reorder:
        res = res._replace(params=canonical_order(res.params, structure))
    return res


__all__ = ["EMResult", "fit_em", "expected_counts", "clamp_from_labels", "TRACE_COUNT"]
