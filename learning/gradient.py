"""Gradient fitting with optax: the marginal likelihood, or a discriminative isolation objective.

Parameterisation: every CPT row is a masked softmax of free logits,
``theta[row, j] = exp(l_j) / sum_{j' allowed} exp(l_j')`` over the entries
the structure allows; disallowed entries (structural zeros, padding symbols
and channels) are exactly 0 (their logits act as ``-inf``) and get no
gradient. ``cause_strength`` and ``leak`` are kept fixed.

Objectives (both to be *maximised*; the optimiser minimises their negative
mean):

- ``"likelihood"``: ``log P(y)`` of each plan (the engine's
  :func:`~hhmm_jax.inference.forward_scan`), averaged over plans.
- ``"isolation"``: the log-probability of the true cause under the isolation
  posterior. A *case* is a failed action ``k`` (status ``failure``) of a plan
  with at least one related model whose true ``u_action`` is faulty. For the
  related models ``m`` of ``k`` let ``p_m`` be the filtered
  ``P(u_m = faulty | y_0..y_e)`` at the action's last step ``e``; the
  isolation posterior is ``q_m = p_m / sum_{j related} p_j`` (the normalised
  ranking scores: the probability that ``m`` is *the* cause if exactly one
  related model is), and the case's objective is ``log sum_{m true cause} q_m``.
  It is averaged over cases. :func:`isolation_accuracy` is the matching
  metric: the fraction of cases whose top-ranked model (largest ``p_m``) is a
  true cause.

Training: minibatches of ``batch_size`` plans drawn without replacement from
the training split each epoch (fixed shapes: one compilation), validation
objective on the held-out split after each epoch, early stopping after
``patience`` epochs without improvement; the best-validation parameters are
returned.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hhmm_jax.batch import PlanBatch, take_plans
from hhmm_jax.chain import gather_model_params
from hhmm_jax.inference import forward_scan, resolve_dtype
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import STATUS_CODES, Spec
from hhmm_jax.traces import Labels
from learning.inputs import checked_fit_inputs
from hhmm_jax.counts import Counts
from hhmm_jax.params import CPT_FIELDS

OBJECTIVES = ("likelihood", "isolation")


class Logits(NamedTuple):
    """Free parameters: one logit per CPT entry (shapes as :class:`HHMMParams`'s CPT fields)."""

    pi_up: jax.Array
    A_up: jax.Array
    pi_low: jax.Array
    A_low: jax.Array
    emission: jax.Array


def to_logits(params: HHMMParams, structure: Counts, dtype=jnp.float32, floor: float = 1e-8) -> Logits:
    """``log theta`` on allowed entries (clipped at ``floor``), 0 elsewhere (unused)."""
    out = []
    for f, s in zip(CPT_FIELDS, structure):
        p = jnp.asarray(getattr(params, f), dtype)
        out.append(jnp.where(jnp.asarray(s), jnp.log(jnp.maximum(p, floor)), 0.0))
    return Logits(*out)


def from_logits(logits: Logits, structure: Counts, base: HHMMParams) -> HHMMParams:
    """Masked softmax of each row; rows with no allowed entry are all 0. Other fields from ``base``."""
    out = {}
    for f, l, s in zip(CPT_FIELDS, logits, structure):
        s = jnp.asarray(s)
        l = jnp.where(s, l, 0.0)
        mx = jax.lax.stop_gradient(jnp.max(jnp.where(s, l, -jnp.inf), -1, keepdims=True))
        mx = jnp.where(jnp.isfinite(mx), mx, 0.0)
        e = jnp.where(s, jnp.exp(l - mx), 0.0)
        tot = e.sum(-1, keepdims=True)
        out[f] = e / jnp.where(tot > 0, tot, 1.0)
    dt = logits.pi_up.dtype
    return HHMMParams(**out, cause_strength=jnp.asarray(base.cause_strength, dt), leak=jnp.asarray(base.leak, dt))


def _forward(params, batch, dtype):
    mp = gather_model_params(params, batch.model_group, dtype)
    return forward_scan(mp, batch, dtype)


def plan_log_likelihood(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> jax.Array:
    """``[B]`` log P(y) of each plan (differentiable)."""
    final, _, _, _ = _forward(params, batch, dtype)
    return jnp.where(batch.model_mask, final.log_likelihood, 0.0).sum(-1)


def isolation_cases(params: HHMMParams, batch: PlanBatch, labels: Labels, dtype=jnp.float32):
    """Per-action isolation quantities (differentiable in ``params``).

    Returns:
      ``(log_q_true [B, K], is_case [B, K] bool, correct [B, K] bool)``:
      ``log sum_{true causes} q_m`` (0 off cases), the case mask, and whether
      the top-ranked related model is a true cause (module docstring).
    """
    _, beliefs, _, _ = _forward(params, batch, dtype)                    # Belief of [T, B, M] arrays
    p_up = jnp.moveaxis(beliefs.p[1], 0, 1)                              # [B, T, M]
    T = p_up.shape[1]
    end = jnp.clip(batch.action_end - 1, 0, T - 1)
    p = jnp.take_along_axis(p_up, end[:, :, None], axis=1)               # [B, K, M]
    related = batch.related
    true = related & (jnp.asarray(labels.u_action) == 1)
    failed = batch.action_mask & (batch.action_status == STATUS_CODES["failure"])
    is_case = failed & true.any(-1)
    tiny = jnp.finfo(dtype).tiny
    num = jnp.where(true, p, 0.0).sum(-1)
    den = jnp.where(related, p, 0.0).sum(-1)
    log_q = jnp.log(jnp.maximum(num, tiny)) - jnp.log(jnp.maximum(den, tiny))
    top = jnp.argmax(jnp.where(related, p, -1.0), axis=-1)
    correct = jnp.take_along_axis(true, top[..., None], axis=-1)[..., 0]
    return jnp.where(is_case, log_q, 0.0), is_case, correct & is_case


def isolation_accuracy(params: HHMMParams, batch: PlanBatch, labels: Labels, dtype=None) -> tuple[float, int]:
    """``(accuracy, n_cases)``: fraction of isolation cases whose top-ranked model is a true cause."""
    dtype = resolve_dtype(dtype)
    _, is_case, correct = _isolation_jit(params, batch, labels, dtype)
    n = int(np.asarray(is_case).sum())
    return (float(np.asarray(correct).sum()) / n if n else float("nan")), n


@functools.partial(jax.jit, static_argnames=("dtype",))
def _isolation_jit(params, batch, labels, dtype):
    params = HHMMParams(*(jnp.asarray(x, dtype) for x in params))
    return isolation_cases(params, batch, labels, dtype)


def _objective(logits, structure, base, batch, labels, objective: str, dtype):
    params = from_logits(logits, structure, base)
    if objective == "likelihood":
        ll = plan_log_likelihood(params, batch, dtype)
        n = jnp.maximum(batch.step_mask.any(-1).sum(), 1)
        return -ll.sum() / n
    log_q, is_case, _ = isolation_cases(params, batch, labels, dtype)
    return -log_q.sum() / jnp.maximum(is_case.sum(), 1)


class GradientResult(NamedTuple):
    """Result of :func:`fit_gradient`.

    Attributes:
      params: the best-validation parameters.
      train_loss: ``[n_epochs]`` mean minibatch loss per epoch (negative objective).
      val_loss: ``[n_epochs]`` validation loss after each epoch.
      best_epoch: the epoch of ``params`` (``-1``: the initial parameters were best).
      n_epochs: epochs run.
      stopped_early: patience ran out before ``max_epochs``.
    """

    params: HHMMParams
    train_loss: np.ndarray
    val_loss: np.ndarray
    best_epoch: int
    n_epochs: int
    stopped_early: bool


def fit_gradient(init: HHMMParams, batch: PlanBatch, spec: Spec, key, *, objective: str = "likelihood",
                 labels: Labels | None = None, structure: Counts | None = None,
                 optimizer: optax.GradientTransformation | None = None, learning_rate: float = 0.05,
                 batch_size: int = 64, max_epochs: int = 50, val_fraction: float = 0.2, patience: int = 5,
                 dtype=None) -> GradientResult:
    """Fit the CPTs by gradient steps on ``objective`` (module docstring).

    Args:
      init: starting parameters (zeros are structural unless ``structure`` is given).
      batch: the plans ``[B, ...]``; ``labels`` required for ``"isolation"``.
      spec: their specification.
      key: PRNG key for the split and the minibatch order.
      optimizer: an optax transformation (default ``optax.adam(learning_rate)``).
      batch_size: plans per minibatch (at most the training split's size).
      val_fraction: share of plans held out for early stopping, in ``(0, 1)``.
      patience: epochs without validation improvement before stopping.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: {objective!r} is not one of {OBJECTIVES}")
    if objective == "isolation" and labels is None:
        raise ValueError("labels: the 'isolation' objective needs labels (the true causes)")
    if not 0 < float(val_fraction) < 1:
        raise ValueError(f"val_fraction: {val_fraction} must lie in (0, 1)")
    if int(max_epochs) < 1 or int(patience) < 1:
        raise ValueError("max_epochs / patience: must be >= 1")
    dtype = resolve_dtype(dtype)
    structure = checked_fit_inputs(init, batch, spec, labels, structure)
    structure = Counts(*(jnp.asarray(s) for s in structure))
    real = np.flatnonzero(np.asarray(batch.step_mask).any(-1))
    key_split, key_order = jax.random.split(key)
    perm = real[np.asarray(jax.random.permutation(key_split, len(real)))]
    n_val = max(1, int(round(len(real) * float(val_fraction))))
    if len(real) - n_val < 1:
        raise ValueError(f"batch: {len(real)} plans are too few to hold out {n_val} for validation")
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    batch_size = int(min(batch_size, len(train_idx)))
    if batch_size < 1:
        raise ValueError(f"batch_size: {batch_size} must be >= 1")
    jb = PlanBatch(*(jnp.asarray(x) for x in batch))
    if labels is None:
        labels = Labels(*(jnp.full(np.shape(f), -1, jnp.int8) for f in (batch.active, batch.active,
                                                                         batch.related)))
    jl = Labels(*(jnp.asarray(x) for x in labels))
    val_b, val_l = take_plans(jb, val_idx), Labels(*(x[val_idx] for x in jl))
    base = HHMMParams(*(jnp.asarray(x, dtype) for x in init))
    opt = optimizer if optimizer is not None else optax.adam(learning_rate)
    logits = to_logits(base, structure, dtype)
    state = opt.init(logits)

    @jax.jit
    def update(logits, state, idx):
        mb, ml = take_plans(jb, idx), Labels(*(x[idx] for x in jl))
        loss, g = jax.value_and_grad(_objective)(logits, structure, base, mb, ml, objective, dtype)
        upd, state = opt.update(g, state, logits)
        return optax.apply_updates(logits, upd), state, loss

    @jax.jit
    def val_loss(logits):
        return _objective(logits, structure, base, val_b, val_l, objective, dtype)

    best, best_loss, best_epoch = logits, float(val_loss(logits)), -1
    train_hist, val_hist, waited, stopped = [], [], 0, False
    n_mb = len(train_idx) // batch_size
    for epoch in range(int(max_epochs)):
        order = train_idx[np.asarray(jax.random.permutation(jax.random.fold_in(key_order, epoch), len(train_idx)))]
        losses = []
        for i in range(n_mb):
            logits, state, loss = update(logits, state, jnp.asarray(order[i * batch_size:(i + 1) * batch_size]))
            losses.append(float(loss))
        train_hist.append(float(np.mean(losses)))
        v = float(val_loss(logits))
        val_hist.append(v)
        if v < best_loss - 1e-12:
            best, best_loss, best_epoch, waited = logits, v, epoch, 0
        else:
            waited += 1
            if waited >= patience:
                stopped = True
                break
    params = from_logits(best, structure, base)
    return GradientResult(params, np.asarray(train_hist), np.asarray(val_hist), best_epoch,
                          len(train_hist), stopped)


__all__ = ["Logits", "to_logits", "from_logits", "plan_log_likelihood", "isolation_cases", "isolation_accuracy",
           "fit_gradient", "GradientResult", "OBJECTIVES"]
