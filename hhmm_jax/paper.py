"""Paper mode: Algorithm 1 of Altan & Sariel-Talay, literally, batched in JAX.

Each failure model ``m`` of each plan ``b`` keeps an upper belief ``b_up``
over ``u in {ok, faulty}`` (start ``pi_up``). For every action ``k`` on which
the model is active (``batch.related[b, k, m]``):

1. *Predict*: ``b_pred = b_up @ A_up``, except at the model's first active
   action, where ``b_pred = pi_up``.
2. *updateLowerLevelModels*: a 2-state lower HMM over the action's steps,
   "started from the current upper belief". This module reads that phrase as
   the ``b_pred``-weighted mixture of the lower parameters::

       P(z_start = z)   = sum_u b_pred[u] * pi_low[u, z]
       P(z' | z)        = sum_u b_pred[u] * A_low[u, z, z']     (fixed for the action)

   and filters it with the emission CPTs: ``f_t = P(z_t = faulty | y of this
   action up to t)`` (normalised forward recursion).
3. *transitToUpperLevel* at the action's last step: ``m_k = max_t f_t`` over
   the action's steps and ``b_up = normalise(b_pred * [1 - m_k, m_k])``.
4. *updateModels* (Algorithm 2): a passive model generates no state; its
   last state is extended (its belief is carried unchanged).

(The upper prior enters twice, in the lower start and before the soft
evidence; the exact mode, :mod:`hhmm_jax.inference`, does not. That is the
paper's method and it is kept on purpose.)

*labelLowerLevelLatents* is the Viterbi path of each action's lower HMM (the
same mixture parameters as the filter). *labelUpperLevelLatents* is the
Viterbi path of the model's upper chain over its active actions: start
``pi_up``, transitions ``A_up`` between consecutive active actions, and the
soft evidence ``[1 - m_k, m_k]`` used as the emission likelihood of action ``k``.

Zero-likelihood evidence (structural zeros in the parameters that make an
observation impossible) is handled by *ignoring that piece of evidence*:

* lower filter: if ``sum_z prior[z] * lik[z] == 0`` the step's symbols are
  dropped and the filtered belief is the predicted one;
* upper update: if ``sum_u b_pred[u] * [1 - m, m][u] == 0`` (e.g.
  ``b_pred = [1, 0]`` and ``m = 1``) the belief stays ``b_pred``;
* Viterbi (both levels): if every state's path score becomes ``-inf`` after
  adding a step's log-likelihood, that log-likelihood is dropped.

``1 - m_k`` is computed as ``min_t P(z_t = ok | ...)`` (the same number
without the cancellation of ``1 - m_k`` when ``m_k`` is near 1).

All recursions are normalised (Viterbi scores are shifted so that their max
is 0), so arbitrarily long plans neither underflow nor overflow. Ties in a
Viterbi ``argmax`` go to the lower state index (``ok``).

Running actions: an action with status ``running`` is treated as ending at its
last observed step, so its committed values are provisional.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import ModelParams, emission_likelihood, gather_model_params
from hhmm_jax.inference import check_param_values, resolve_dtype
from hhmm_jax.params import HHMMParams


class PaperPosterior(NamedTuple):
    """Paper-mode results for a batch (all arrays; a pytree).

    Attributes:
      lower_faulty: ``[B, T, M]`` filtered lower ``P(z_t = faulty | y of the
        action so far)`` on active steps; ``0`` elsewhere.
      upper_faulty: ``[B, T, M]`` upper ``P(u = faulty)`` per step. During an
        active action: the provisional ``normalise(b_pred * [1 - r_t, r_t])``
        with ``r_t`` the running max of ``lower_faulty`` over the action so
        far (equal to the committed value at the action's last step); on
        passive steps the last committed value; before the model's first
        active action ``pi_up[faulty]``. ``0`` on padded steps and models.
      action_upper_faulty: ``[B, K, M]`` committed upper ``P(u = faulty)``
        after action ``k`` (passive actions carry the last value); ``0`` on
        padded actions and models.
      action_max_lower: ``[B, K, M]`` ``m_k = max_t lower_faulty`` over the
        steps of action ``k`` where the model is related; ``0`` elsewhere.
      lower_labels: ``[B, T, M]`` int8 Viterbi ``z`` labels of each action's
        lower HMM (``labelLowerLevelLatents``); ``-1`` off active steps.
      upper_labels: ``[B, K, M]`` int8 Viterbi ``u`` labels over the model's
        active actions (``labelUpperLevelLatents``); ``-1`` where not related.
    """

    lower_faulty: Any
    upper_faulty: Any
    action_upper_faulty: Any
    action_max_lower: Any
    lower_labels: Any
    upper_labels: Any


class PaperCarry(NamedTuple):
    """State of the paper-mode recursion between steps (the online form).

    Attributes:
      committed: ``[B, M, 2]`` last committed upper belief (``pi_up`` at start).
      seen: ``[B, M]`` bool, the model has completed an active action.
      predicted: ``[B, M, 2]`` ``b_pred`` of the current (or last) active action.
      lower: ``[B, M, 2]`` filtered lower belief at the last active step.
      running_max: ``[B, M]`` max of ``lower[..., 1]`` over the current action.
      running_min_ok: ``[B, M]`` min of ``lower[..., 0]`` (``1 - running_max``, without cancellation).
      viterbi_score: ``[B, M, 2]`` lower Viterbi log-scores (max-shifted to 0).
    """

    committed: Any
    seen: Any
    predicted: Any
    lower: Any
    running_max: Any
    running_min_ok: Any
    viterbi_score: Any


class StepInput(NamedTuple):
    """One time step of a batch, as the online step consumes it.

    Attributes:
      symbols: ``[B, M, C]`` int symbols (``-1`` missing).
      active: ``[B, M]`` bool, the model is active at this step.
      boundary: ``[B, M]`` bool, first step of an action on which the model is active.
      last: ``[B, M]`` bool, last step of such an action (``transitToUpperLevel`` fires).
    """

    symbols: Any
    active: Any
    boundary: Any
    last: Any


class StepOutput(NamedTuple):
    """Per-step outputs of :func:`paper_step` (all ``[B, M]`` unless noted)."""

    lower_faulty: Any
    upper_faulty: Any
    running_max: Any
    running_min_ok: Any
    backpointer: Any      # [B, M, 2] int8: best previous z for each current z
    best_label: Any       # [B, M] int8: argmax of the Viterbi score at this step


# ---- helpers -------------------------------------------------------------------------------

def _normalise_or(x, fallback):
    """``x / sum(x)`` over the last axis, or ``fallback`` where the sum is 0."""
    s = x.sum(-1, keepdims=True)
    ok = s > 0
    return jnp.where(ok, x / jnp.where(ok, s, 1), fallback)


def _safe_log(x):
    return jnp.where(x > 0, jnp.log(jnp.where(x > 0, x, 1)), -jnp.inf)


def step_inputs(batch: PlanBatch) -> StepInput:
    """Time-major :class:`StepInput` of a whole batch (fields with a leading ``T`` axis)."""
    T = batch.step_mask.shape[1]
    sa = jnp.clip(batch.step_action, 0, None)
    end_of_step = jnp.take_along_axis(batch.action_end, sa, axis=1)       # [B, T]
    is_last = batch.step_mask & (jnp.arange(T)[None, :] == end_of_step - 1)
    last = batch.active & is_last[:, :, None]
    sym = jnp.moveaxis(jnp.asarray(batch.symbols), 1, 0)
    return StepInput(sym, jnp.moveaxis(batch.active, 1, 0), jnp.moveaxis(batch.boundary, 1, 0),
                     jnp.moveaxis(last, 1, 0))


def init_carry(tables: ModelParams) -> PaperCarry:
    """The recursion's state before any step: committed belief ``pi_up``."""
    B, M = tables.pi_up.shape[:2]
    dt = tables.pi_up.dtype
    return PaperCarry(committed=tables.pi_up, seen=jnp.zeros((B, M), bool),
                      predicted=tables.pi_up, lower=jnp.zeros((B, M, 2), dt).at[..., 0].set(1),
                      running_max=jnp.zeros((B, M), dt), running_min_ok=jnp.ones((B, M), dt),
                      viterbi_score=jnp.zeros((B, M, 2), dt))


def paper_step(tables: ModelParams, carry: PaperCarry, x: StepInput) -> tuple[PaperCarry, StepOutput]:
    """One observation step of paper mode for every plan and model (the online form).

    Args:
      tables: per-model parameters (:func:`~hhmm_jax.chain.gather_model_params`).
      carry: the state after the previous step (:func:`init_carry` at the start).
      x: this step's symbols and masks.
    Returns:
      ``(carry, out)``: the new state and this step's :class:`StepOutput`.
    """
    act, bnd, last = x.active, x.boundary, x.last
    lik = emission_likelihood(tables.emission, x.symbols)                        # [B, M, 2]
    # Predict the upper belief at the first step of an active action.
    up_pred = jnp.einsum("bmi,bmij->bmj", carry.committed, tables.A_up)
    up_pred = jnp.where(carry.seen[..., None], up_pred, tables.pi_up)
    predicted = jnp.where(bnd[..., None], up_pred, carry.predicted)
    # Lower HMM started from the upper belief: mixtures weighted by b_pred.
    start = jnp.einsum("bmu,bmuz->bmz", predicted, tables.pi_low)
    trans = jnp.einsum("bmu,bmuij->bmij", predicted, tables.A_low)
    prior = jnp.where(bnd[..., None], start, jnp.einsum("bmi,bmij->bmj", carry.lower, trans))
    lower = _normalise_or(prior * lik, prior)
    f = lower[..., 1]
    run_max = jnp.where(bnd, f, jnp.maximum(carry.running_max, f))
    # 1 - running max, computed as the running min of P(z = ok) (no cancellation near m = 1).
    run_min_ok = jnp.where(bnd, lower[..., 0], jnp.minimum(carry.running_min_ok, lower[..., 0]))
    evidence = jnp.stack([run_min_ok, run_max], -1)
    provisional = _normalise_or(predicted * evidence, predicted)
    # Lower Viterbi (log domain, max-shifted).
    cand = carry.viterbi_score[..., :, None] + _safe_log(trans)                   # [B, M, i, j]
    best_prev = jnp.argmax(cand, axis=-2)
    score = jnp.where(bnd[..., None], _safe_log(start), jnp.max(cand, axis=-2))
    with_obs = score + _safe_log(lik)
    possible = jnp.any(with_obs > -jnp.inf, axis=-1, keepdims=True)
    score = jnp.where(possible, with_obs, score)
    score = score - jnp.max(score, axis=-1, keepdims=True)
    best_label = jnp.argmax(score, axis=-1)

    a3 = act[..., None]
    new = PaperCarry(
        committed=jnp.where(last[..., None], provisional, carry.committed),
        seen=carry.seen | last,
        predicted=predicted,
        lower=jnp.where(a3, lower, carry.lower),
        running_max=jnp.where(act, run_max, carry.running_max),
        running_min_ok=jnp.where(act, run_min_ok, carry.running_min_ok),
        viterbi_score=jnp.where(a3, score, carry.viterbi_score))
    out = StepOutput(
        lower_faulty=jnp.where(act, f, 0),
        upper_faulty=jnp.where(act, provisional[..., 1], new.committed[..., 1]),
        running_max=jnp.where(act, run_max, 0),
        running_min_ok=jnp.where(act, run_min_ok, 1),
        backpointer=best_prev.astype(jnp.int8),
        best_label=best_label.astype(jnp.int8))
    return new, out


def _lower_viterbi_backtrack(x: StepInput, out: StepOutput):
    """Backtrack each action's lower Viterbi path: ``[T, B, M]`` int8 labels, ``-1`` off active steps."""
    B, M = x.active.shape[1:]

    def back(c, inp):
        z_next, bp_next = c
        act, last, best, bp = inp
        follow = jnp.take_along_axis(bp_next, z_next[..., None].astype(jnp.int32), -1)[..., 0]
        z = jnp.where(last, best, follow)
        z = jnp.where(act, z, jnp.int8(-1))
        c_new = (jnp.where(act, z, z_next), jnp.where(act[..., None], bp, bp_next))
        return c_new, z

    init = (jnp.zeros((B, M), jnp.int8), jnp.zeros((B, M, 2), jnp.int8))
    _, labels = jax.lax.scan(back, init, (x.active, x.last, out.best_label, out.backpointer), reverse=True)
    return labels


def _upper_viterbi(tables: ModelParams, related, soft_evidence):
    """Viterbi over each model's upper chain with soft evidence ``[1 - m_k, m_k]``.

    Args:
      related: ``[B, K, M]`` bool.
      soft_evidence: ``[B, K, M, 2]`` ``[1 - m_k, m_k]``.
    Returns:
      ``[B, K, M]`` int8 labels, ``-1`` where not related.
    """
    B, K, M = related.shape
    rel_k = jnp.moveaxis(related, 1, 0)                          # [K, B, M]
    ev_k = jnp.moveaxis(soft_evidence, 1, 0)                    # [K, B, M, 2]
    log_pi, log_A = _safe_log(tables.pi_up), _safe_log(tables.A_up)

    def fwd(c, inp):
        score, seen = c
        rel, ev = inp
        cand = score[..., :, None] + log_A
        bp = jnp.argmax(cand, axis=-2)
        s = jnp.where(seen[..., None], jnp.max(cand, axis=-2), log_pi)
        with_ev = s + _safe_log(ev)
        s = jnp.where(jnp.any(with_ev > -jnp.inf, -1, keepdims=True), with_ev, s)
        s = s - jnp.max(s, -1, keepdims=True)
        r3 = rel[..., None]
        new_carry = (jnp.where(r3, s, score), seen | rel)
        return new_carry, (bp.astype(jnp.int8), jnp.argmax(s, -1).astype(jnp.int8))

    init = (jnp.zeros((B, M, 2), log_pi.dtype), jnp.zeros((B, M), bool))
    _, (bps, best) = jax.lax.scan(fwd, init, (rel_k, ev_k))

    def back(c, inp):
        z_next, bp_next, any_later = c
        rel, bst, bp = inp
        follow = jnp.take_along_axis(bp_next, z_next[..., None].astype(jnp.int32), -1)[..., 0]
        z = jnp.where(any_later, follow, bst)
        z = jnp.where(rel, z, jnp.int8(-1))
        c_new = (jnp.where(rel, z, z_next), jnp.where(rel[..., None], bp, bp_next), any_later | rel)
        return c_new, z

    init_b = (jnp.zeros((B, M), jnp.int8), jnp.zeros((B, M, 2), jnp.int8), jnp.zeros((B, M), bool))
    _, labels = jax.lax.scan(back, init_b, (rel_k, best, bps), reverse=True)
    return jnp.moveaxis(labels, 0, 1)


def _paper_posterior(params: HHMMParams, batch: PlanBatch, dtype) -> PaperPosterior:
    tables = gather_model_params(params, batch.model_group, dtype)
    x = step_inputs(batch)
    _, out = jax.lax.scan(lambda c, xi: paper_step(tables, c, xi), init_carry(tables), x)
    lower_labels = jnp.moveaxis(_lower_viterbi_backtrack(x, out), 0, 1)
    lower = jnp.moveaxis(out.lower_faulty, 0, 1)                 # [B, T, M]
    valid = batch.step_mask[:, :, None] & batch.model_mask[:, None, :]
    upper = jnp.where(valid, jnp.moveaxis(out.upper_faulty, 0, 1), 0)
    run_max = jnp.moveaxis(out.running_max, 0, 1)
    end_step = jnp.clip(batch.action_end - 1, 0, None)[:, :, None]    # [B, K, 1]
    amask = batch.action_mask[:, :, None] & batch.model_mask[:, None, :]
    action_upper = jnp.where(amask, jnp.take_along_axis(upper, end_step, axis=1), 0)
    m_action = jnp.where(batch.related, jnp.take_along_axis(run_max, end_step, axis=1), 0)
    ok_action = jnp.take_along_axis(jnp.moveaxis(out.running_min_ok, 0, 1), end_step, axis=1)
    upper_labels = _upper_viterbi(tables, batch.related, jnp.stack([ok_action, m_action], -1))
    return PaperPosterior(lower, upper, action_upper, m_action, lower_labels, upper_labels)


_paper_posterior_jit = jax.jit(_paper_posterior, static_argnums=(2,))


def paper_posterior(params: HHMMParams, batch: PlanBatch, dtype=jnp.float32) -> PaperPosterior:
    """Paper-mode filtering, upper updates and Viterbi labels for a batch (jitted).

    Args:
      params: :class:`HHMMParams` (any float arrays; cast to ``dtype``).
      batch: a :class:`PlanBatch` (``B`` plans, ``T`` steps, ``K`` actions, ``M`` models).
      dtype: ``jnp.float32`` (default) or ``jnp.float64`` (needs ``jax_enable_x64``).
    Returns:
      :class:`PaperPosterior` with the documented shapes.

    The arguments come in the order of :func:`~hhmm_jax.inference.filter_exact` (parameters first);
    the old order ``(batch, params)`` is refused with a ``TypeError`` saying so.
    """
    dtype = resolve_dtype(dtype)
    if isinstance(params, PlanBatch) and isinstance(batch, HHMMParams):
        raise TypeError("paper_posterior(params, batch): the arguments are (params, batch), as for filter_exact; "
                        "got (batch, params)")
    if not isinstance(batch, PlanBatch):
        raise TypeError(f"batch: expected a PlanBatch, got {type(batch).__name__}")
    B, T, K, M, C = batch.shape
    em = np.shape(params.emission)
    if len(em) != 4 or em[1] != C or em[2] != 2:
        raise ValueError(f"params.emission: shape {em} does not fit the batch's C={C} channels "
                         "(expected [G, C, 2, V])")
    G = em[0]
    g = np.asarray(batch.model_group)
    mm = np.asarray(batch.model_mask)
    if np.any(mm & ((g < 0) | (g >= G))):
        raise ValueError(f"batch.model_group: indices outside 0..{G - 1} of the parameter table")
    check_param_values(params)
    return _paper_posterior_jit(params, batch, dtype)


__all__ = ["PaperPosterior", "PaperCarry", "StepInput", "StepOutput", "paper_posterior",
           "paper_step", "init_carry", "step_inputs", "emission_likelihood"]
