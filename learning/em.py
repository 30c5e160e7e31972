"""EM (Baum-Welch) on the flattened two-level chain of every failure model.

E-step (:func:`expected_counts`, implemented in :mod:`learning.estep`): the
engine's normalised forward recursion gives filtered ``alpha_t`` and
normalisers ``c_t``; a reverse scan then runs the scaled backward recursion
(``beta_t`` with ``sum alpha_t beta_t = 1``, as
:func:`~hhmm_jax.inference.backward_scan`) and accumulates the expected counts
in its carry, so no ``[T, B, M, 2, 2, 2]`` array is built. (The recursions are
re-laid out state-major for speed; tests check them against
:func:`~hhmm_jax.inference.filter_exact` / :func:`~hhmm_jax.inference.smooth_exact`.) With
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

from hhmm_jax.batch import PlanBatch
from hhmm_jax.inference import resolve_dtype
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Labels
from learning.estep import e_step, log_likelihood
from learning.inputs import check_batch, check_labels, check_loop_settings, checked_fit_inputs
from learning.order import canonical_order
from learning.stats import (Counts, check_group_coverage, check_params_for, models_per_group, normalise,
                            pseudo_counts)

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


def clamp_from_labels(batch: PlanBatch, labels: Labels, dtype=jnp.float32) -> jax.Array:
    """``[B, T, M, 2, 2]`` evidence indicator: 1 on states ``(u, z)`` consistent with the known labels.

    A ``-1`` label leaves its level unconstrained; passive steps are all ones.
    Check the labels first with :func:`learning.inputs.check_labels`.
    """
    u = jnp.asarray(labels.u).astype(jnp.int32)[..., None, None]
    z = jnp.asarray(labels.z).astype(jnp.int32)[..., None, None]
    uu = jnp.arange(2)[:, None]
    zz = jnp.arange(2)[None, :]
    ok = ((u < 0) | (u == uu)) & ((z < 0) | (z == zz))
    passive = ~jnp.asarray(batch.active)[..., None, None]
    return (ok | passive).astype(dtype)


def _e_step(params, batch, clamp, n_groups, dtype):
    return e_step(params, batch, None if clamp is None else jnp.asarray(clamp, dtype), n_groups, dtype)


@functools.partial(jax.jit, static_argnames=("n_groups", "dtype"))
def _expected_counts_jit(params, batch, clamp, n_groups, dtype):
    TRACE_COUNT["expected_counts"] += 1
    params = HHMMParams(*(jnp.asarray(x, dtype) for x in params))
    return _e_step(params, batch, clamp, n_groups, dtype)


def expected_counts(params: HHMMParams, batch: PlanBatch, spec: Spec, labels: Labels | None = None,
                    dtype=None, validate: bool = True) -> tuple[Counts, jax.Array]:
    """One E-step: expected :class:`Counts` ``[G, ...]`` and the log-likelihood ``[]`` (jitted)."""
    dtype = resolve_dtype(dtype)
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
    final_ll = log_likelihood(params, batch, None if clamp is None else jnp.asarray(clamp, dtype), dtype)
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
    dtype = resolve_dtype(dtype)
    structure = checked_fit_inputs(init, batch, spec, labels, structure)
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
