"""Supervised estimation from labelled traces (the true ``u`` and ``z`` are known).

Counts per model (then pooled by group with segment sums; a ``-1`` label
contributes nothing, so partially labelled traces are fine):

- ``pi_up[u]``: ``u`` at the model's first boundary step (its first active action);
- ``A_up[u, u']``: ``(u_{t-1}, u_t)`` at later boundary steps (``u`` is
  extended over passive steps, so ``u_{t-1}`` is the state of the previous
  active action);
- ``pi_low[u, z]``: ``(u_t, z_t)`` at boundary steps;
- ``A_low[u, z, z']``: ``(u_t, z_{t-1}, z_t)`` at active non-boundary steps;
- ``emission[c, z, y]``: ``(z_t, y_t[c])`` at active steps with an observed symbol.

:func:`fit_supervised` normalises them with :func:`learning.stats.normalise`
(ML, or Dirichlet MAP with ``prior``; structural zeros kept; rows without
labelled data keep the initial parameters, with or without a prior; traces
without plans are refused).

Noisy-OR (:func:`estimate_noisy_or`): with the true ``u_action`` known, the
status of each finished action is ``OR`` of latent activations ``x_i ~
Bernoulli(c_{g_i})`` of its related faulty models and of a leak ``x_0 ~
Bernoulli(leak)``. The estimator is maximum likelihood by EM on these
activations: given a failure, ``E[x_i] = c_i / P(fail)``; given a success,
``E[x_i] = 0``; then ``c_g`` = mean of ``E[x_i]`` over (action, faulty model
of group g) pairs and ``leak`` = mean of ``E[x_0]`` over actions. A group never
faulty at a finished action keeps its initial strength.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Labels, Traces
from learning.inputs import check_batch, check_labels
from hhmm_jax.counts import Counts, pool_by_group
from learning.stats import (DirichletPrior, check_counts, check_group_coverage, check_has_plans, check_params_for,
                            check_structure, models_per_group, normalise, observations_per_group, resolve_prior,
                            structure_mask)


def _onehot(x, n, dtype):
    return (x[..., None] == jnp.arange(n)).astype(dtype)


def per_model_label_counts(batch: PlanBatch, labels: Labels, V: int, dtype=jnp.float32) -> Counts:
    """Counts of each model from labels (jit-able): fields ``[B, M, ...]`` as :class:`Counts`."""
    u = jnp.asarray(labels.u).astype(jnp.int32)
    z = jnp.asarray(labels.z).astype(jnp.int32)
    active = jnp.asarray(batch.active)
    boundary = jnp.asarray(batch.boundary)
    first = boundary & ~(jnp.cumsum(boundary, axis=1) > boundary)          # [B, T, M]
    later = boundary & ~first
    inner = active & ~boundary
    B, T, M = u.shape
    pad = jnp.full((B, 1, M), -1, jnp.int32)
    u_prev = jnp.concatenate([pad, u[:, :-1]], axis=1)
    z_prev = jnp.concatenate([pad, z[:, :-1]], axis=1)
    uo, zo = _onehot(u, 2, dtype), _onehot(z, 2, dtype)
    upo, zpo = _onehot(u_prev, 2, dtype), _onehot(z_prev, 2, dtype)
    f = lambda m: m.astype(dtype)
    pi_up = jnp.einsum("btm,btmu->bmu", f(first), uo)
    A_up = jnp.einsum("btm,btmu,btmv->bmuv", f(later), upo, uo)
    pi_low = jnp.einsum("btm,btmu,btmz->bmuz", f(boundary), uo, zo)
    A_low = jnp.einsum("btm,btmu,btmz,btmw->bmuzw", f(inner), uo, zpo, zo)
    y = jnp.asarray(batch.symbols).astype(jnp.int32)                        # [B, T, M, C]
    yo = _onehot(y, V, dtype) * f(active)[..., None, None]                  # -1 -> zero row
    emission = jnp.einsum("btmz,btmcv->bmczv", zo, yo)
    return Counts(pi_up, A_up, pi_low, A_low, emission)


@functools.partial(jax.jit, static_argnames=("n_groups", "V", "dtype"))
def _label_counts(batch, labels, n_groups, V, dtype):
    per = per_model_label_counts(batch, labels, V, dtype)
    return pool_by_group(per, batch.model_group, batch.model_mask, n_groups)


def label_counts(traces: Traces, spec: Spec, dtype=jnp.float32, validate: bool = True) -> Counts:
    """Counts ``[G, ...]`` of every CPT entry from labelled traces (see the module docstring)."""
    if validate:
        check_batch(traces.batch, spec)
        check_labels(traces.batch, traces.labels)
    return _label_counts(traces.batch, traces.labels, len(spec.groups), spec.n_symbols_max, jnp.dtype(dtype))


class SupervisedFit(NamedTuple):
    """Result of :func:`fit_supervised`.

    Attributes:
      params: the estimate (NumPy float64).
      counts: the pooled :class:`Counts` ``[G, ...]`` it came from.
      n_models: ``[G]`` models of each group in the data.
    """

    params: HHMMParams
    counts: Counts
    n_models: np.ndarray


def fit_supervised(traces: Traces, spec: Spec, init: HHMMParams, *,
                   prior: float | Counts | DirichletPrior | None = None,
                   structure: Counts | None = None, on_empty: str = "keep",
                   noisy_or: bool = False) -> SupervisedFit:
    """ML (``prior=None``) or Dirichlet-MAP estimates of every CPT from labelled traces.

    Args:
      traces: batch and labels.
      spec: their specification.
      init: initial/prior parameters: rows without data keep these; their
        zeros are the structural zeros unless ``structure`` is given.
      prior: pseudo-counts per allowed entry (scalar) or per entry
        (:class:`Counts`), MAP under ``Dirichlet(1 + prior)``; or a
        :class:`~learning.stats.DirichletPrior` (``centre=None``: ``init``).
      structure: bool masks (default :func:`structure_mask` of ``init``).
      on_empty: ``"keep"`` (a group without labelled observations keeps
        ``init``, prior or not) or ``"error"`` (raise if a group has none).
      noisy_or: also estimate ``cause_strength`` and ``leak`` (:func:`estimate_noisy_or`).
    """
    check_params_for(init, spec, "init")
    check_batch(traces.batch, spec)
    check_labels(traces.batch, traces.labels)
    structure = structure_mask(init, spec) if structure is None else structure
    check_structure(structure, spec)
    a = resolve_prior(prior, structure, init)
    check_has_plans(traces.batch, "traces.batch")
    n_models = models_per_group(traces.batch.model_group, traces.batch.model_mask, len(spec.groups))
    check_group_coverage(spec, observations_per_group(traces.batch, len(spec.groups), traces.labels), on_empty)
    counts = label_counts(traces, spec, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32,
                          validate=False)
    counts = Counts(*(np.asarray(c, np.float64) for c in counts))
    params = fit_from_counts(counts, structure, init, a)
    if noisy_or:
        c, leak = estimate_noisy_or(traces, spec, init)
        params = params._replace(cause_strength=c, leak=leak)
    return SupervisedFit(params, counts, n_models)


def fit_from_counts(counts: Counts, structure: Counts, fallback: HHMMParams,
                    prior: Counts | None = None) -> HHMMParams:
    """Validated host-side :func:`~learning.stats.normalise` (NumPy float64 result)."""
    check_counts(counts)
    if prior is not None:
        check_counts(prior, "prior")
    counts = Counts(*(np.asarray(c, np.float64) for c in counts))
    fb = HHMMParams(*(np.asarray(x, np.float64) for x in fallback))
    prior = None if prior is None else Counts(*(np.asarray(x, np.float64) for x in prior))
    return normalise(counts, Counts(*(np.asarray(x, bool) for x in structure)), fb, prior, xp=np)


def estimate_noisy_or(traces: Traces, spec: Spec, init: HHMMParams, n_iter: int = 200,
                      tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """ML noisy-OR ``(cause_strength [G], leak [])`` from statuses and true ``u_action`` (EM; module docstring)."""
    b = traces.batch
    ua = np.asarray(traces.labels.u_action)
    finished = _finished(b)
    if np.any(np.asarray(b.related) & finished[:, :, None] & (ua < 0)):
        raise ValueError("traces.labels.u_action: unknown (-1) on a related finished action; "
                         "the noisy-OR estimator needs the true upper state of every related model")
    return estimate_noisy_or_soft(b, (ua == 1).astype(np.float64), spec, init, n_iter, tol)


def _finished(b: PlanBatch) -> np.ndarray:
    status = np.asarray(b.action_status).astype(np.int64)                    # [B, K]
    return np.asarray(b.action_mask) & ((status == 0) | (status == 1))


def estimate_noisy_or_soft(batch: PlanBatch, p_fault, spec: Spec, init: HHMMParams, n_iter: int = 200,
                           tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """ML noisy-OR ``(cause_strength [G], leak [])`` from statuses when the upper states are uncertain.

    ``p_fault [B, K, M]``: ``P(u_{m,k} = faulty)`` of each related model at each
    action from other evidence (the HHMM's smoothed beliefs from the symbols;
    0 or 1 where the state is known). Each finished action's status is the OR
    of activations ``a_i = u_i x_i``, ``x_i ~ Bernoulli(c_{g_i})``, over its
    related models (``u_i ~ Bernoulli(p_i)``, independent) and a leak
    ``a_0 ~ Bernoulli(leak)``. EM on ``(u_i, a_i)``, with
    ``K_-i = (1 - leak) prod_{j != i} (1 - p_j c_j)`` and ``P(fail) = 1 - K_-i (1 - p_i c_i)``:

    - failure: ``E[a_i] = p_i c_i / P(fail)``, ``E[u_i] = p_i (1 - (1 - c_i) K_-i) / P(fail)``,
      ``E[a_0] = leak / P(fail)``;
    - success: ``E[a_i] = E[a_0] = 0``, ``E[u_i] = p_i (1 - c_i) / (1 - p_i c_i)``;
    - M-step: ``c_g = sum E[a_i] / sum E[u_i]`` over the (action, model of group ``g``)
      pairs, ``leak`` = mean ``E[a_0]`` over finished actions.

    Each action is a separate term (a composite likelihood: the persistence of
    ``u`` across actions enters through ``p``). With ``p`` in {0, 1} this is the
    supervised :func:`estimate_noisy_or`. A group with no probable fault at a
    finished action keeps its initial strength; a failure impossible under the
    current values (no cause, no leak) is skipped.
    """
    b = batch
    fail = _finished(b) & (np.asarray(b.action_status).astype(np.int64) == 1)
    finished = _finished(b)
    p = np.asarray(p_fault, np.float64)
    if p.shape != np.shape(b.related):
        raise ValueError(f"p_fault: shape {p.shape}, expected {np.shape(b.related)} [B, K, M]")
    if not np.all(np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError("p_fault: probabilities must be finite and in [0, 1]")
    G = len(spec.groups)
    group = np.clip(np.asarray(b.model_group), 0, G - 1)                      # [B, M]
    pair = np.asarray(b.related) & np.asarray(b.model_mask)[:, None, :] & finished[:, :, None]   # [B, K, M]
    p = np.where(pair, p, 0.0)
    onehot = ((group[:, None, :, None] == np.arange(G)) & pair[..., None]).astype(np.float64)   # [B, K, M, G]
    M = p.shape[-1]
    others = ~np.eye(M, dtype=bool)                                            # [i, j]: j != i
    c = np.asarray(init.cause_strength, np.float64).copy()
    leak = float(np.asarray(init.leak, np.float64))
    n_actions = finished.sum()
    if n_actions == 0:
        return c, np.asarray(leak)
    for _ in range(int(n_iter)):
        pc = p * c[group][:, None, :]                                          # [B, K, M]
        keep_j = 1 - pc
        k_minus = (1 - leak) * np.prod(np.where(others, keep_j[..., None, :], 1.0), axis=-1)   # [B, K, M]
        p_fail = 1 - (1 - leak) * np.prod(keep_j, axis=-1)                     # [B, K]
        ok = fail & (p_fail > 0)
        inv = np.where(ok, 1 / np.where(p_fail > 0, p_fail, 1), 0.0)
        e_a = pc * inv[..., None]
        cs = c[group][:, None, :]
        e_u_fail = p * (1 - (1 - cs) * k_minus) * inv[..., None]
        e_u_ok = np.where(keep_j > 0, p * (1 - cs) / np.where(keep_j > 0, keep_j, 1), 0.0)
        e_u = np.where(fail[..., None], e_u_fail, np.where(finished[..., None], e_u_ok, 0.0))
        num = np.einsum("bkm,bkmg->g", e_a, onehot)
        den = np.einsum("bkm,bkmg->g", e_u, onehot)
        new_c = np.where(den > 0, num / np.where(den > 0, den, 1), c)
        new_leak = float((leak * inv).sum() / n_actions)
        done = np.max(np.abs(new_c - c)) < tol and abs(new_leak - leak) < tol
        c, leak = np.clip(new_c, 0, 1), min(max(new_leak, 0.0), 1.0)
        if done:
            break
    return c, np.asarray(leak)


__all__ = ["per_model_label_counts", "label_counts", "fit_supervised", "fit_from_counts", "SupervisedFit",
           "estimate_noisy_or", "estimate_noisy_or_soft"]
