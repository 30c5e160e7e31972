"""The isolation methods the main job compares, each turning traces into per-case scores.

An *evaluation case* is one plan at its isolated failed action ``k*`` (the
first failed action by default: where the paper's detector fires and
isolation runs). Every method returns, for each case, a score per model
(its belief that the model is faulty), the candidate models it ranks, and,
where it has one, a per-step belief curve for onset-to-isolation times.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from hhmm_jax.batch import derive_masks
from hhmm_jax.inference import filter_exact
from hhmm_jax.isolation import condition_on_action, select_action
from hhmm_jax.paper import paper_posterior
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Traces


class Cases(NamedTuple):
    """The evaluation cases of a batch (NumPy).

    Attributes:
      plan: ``[n]`` plan index of each case.
      action: ``[n]`` the isolated (failed) action ``k*``.
      candidates: ``[n, M]`` bool, models related to ``k*`` (the paper's candidates).
      truth: ``[n, M]`` bool, model truly faulty during ``k*``.
      model_type: ``[n, M]`` int failure-type index (``-1`` padding).
      model_mask: ``[n, M]`` bool real models.
      onset: ``[n, M]`` int first step at which the model's true ``u`` was faulty, ``-1`` never.
      end_step: ``[n]`` the last step of ``k*``.
    """

    plan: np.ndarray
    action: np.ndarray
    candidates: np.ndarray
    truth: np.ndarray
    model_type: np.ndarray
    model_mask: np.ndarray
    onset: np.ndarray
    end_step: np.ndarray


class MethodOutput(NamedTuple):
    """What one method says about the cases.

    Attributes:
      scores: ``[n, M]`` belief that each model is faulty at ``k*`` (0 off candidates).
      candidates: ``[n, M]`` bool models the method ranks.
      per_step: ``[n, T, M]`` belief per step, or None.
      predicted_set: ``[n, M]`` bool a set the method proposes itself (e.g. the
        noisy-OR's most probable cause set), or None (then: scores over a threshold).
    """

    scores: np.ndarray
    candidates: np.ndarray
    per_step: np.ndarray | None
    predicted_set: np.ndarray | None


def evaluation_cases(traces: Traces, at="first") -> Cases:
    """Plans with a failed action, at their first (or last) failed action."""
    batch, labels = traces.batch, traces.labels
    sel = select_action(batch, at)
    plan = np.flatnonzero(np.asarray(sel.found))
    k = np.asarray(sel.action_index)[plan]
    related = np.asarray(batch.related)[plan, k]
    u_action = np.asarray(labels.u_action)[plan, k]
    u = np.asarray(labels.u)[plan]
    faulty_steps = u == 1
    onset = np.where(faulty_steps.any(1), faulty_steps.argmax(1), -1)
    end = np.asarray(batch.action_end)[plan, k] - 1
    return Cases(plan, k, related, u_action == 1, np.asarray(batch.model_type)[plan],
                 np.asarray(batch.model_mask)[plan], onset, end)


def _at_cases(per_action: np.ndarray, cases: Cases) -> np.ndarray:
    return np.asarray(per_action)[cases.plan, cases.action]


def paper_mode(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """The paper's Algorithm 1 with the given (hand-set) CPTs."""
    post = paper_posterior(params, traces.batch)
    scores = np.where(cases.candidates, _at_cases(post.action_upper_faulty, cases), 0.0)
    return MethodOutput(scores, cases.candidates, np.asarray(post.upper_faulty)[cases.plan], None)


def exact_mode(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """Exact filtering on the flattened chain; beliefs at the end of ``k*``."""
    f = filter_exact(params, traces.batch)
    scores = np.where(cases.candidates, _at_cases(f.p_up_action_end, cases), 0.0)
    return MethodOutput(scores, cases.candidates, np.asarray(f.p_up)[cases.plan], None)


def exact_detection(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """Exact filtering, then the noisy-OR posterior conditioned on ``k*``'s failure."""
    f = filter_exact(params, traces.batch)
    B = traces.batch.symbols.shape[0]
    at = np.zeros(B, np.int64)
    at[cases.plan] = cases.action
    has_case = np.zeros(B, bool)
    has_case[cases.plan] = True
    # plans without a case are conditioned on their first action (ignored below)
    post = condition_on_action(f.p_up_action_end, traces.batch, params, at=at)
    scores = np.where(cases.candidates, np.asarray(post.marginal)[cases.plan], 0.0)
    return MethodOutput(scores, cases.candidates, np.asarray(f.p_up)[cases.plan],
                        np.asarray(post.map_set)[cases.plan] & cases.candidates)


def without_relations(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """Exact mode with every model active during every action, all models candidates.

    Uses the simulator's unmasked symbols (``extras["all_symbols"]``) where the
    traces have them, so passive models see their sensors too.
    """
    nospec = spec.without_relations()
    b = traces.batch
    related, active, boundary = derive_masks(
        nospec, np.asarray(b.step_action), np.asarray(b.step_mask), np.asarray(b.action_type),
        np.asarray(b.action_object), np.asarray(b.action_start), np.asarray(b.action_mask),
        np.asarray(b.model_type), np.asarray(b.model_object), np.asarray(b.model_mask))
    symbols = traces.extras.get("all_symbols", b.symbols)
    symbols = np.where(active[..., None], np.asarray(symbols), np.int8(-1)).astype(np.int8)
    batch = b._replace(symbols=symbols, related=related, active=active, boundary=boundary)
    f = filter_exact(params, batch)
    cand = cases.model_mask.copy()
    scores = np.where(cand, _at_cases(f.p_up_action_end, cases), 0.0)
    return MethodOutput(scores, cand, np.asarray(f.p_up)[cases.plan], None)


def symptom_counting(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """A heuristic: the fraction of non-nominal symbols each candidate saw up to ``k*``'s end.

    Symbol 0 of every channel is the nominal reading; the score of a model is
    (non-nominal observed symbols) / (observed symbols), over all of its
    channels and active steps so far. No probabilities, no time structure.
    """
    sym = np.asarray(traces.batch.symbols)[cases.plan].astype(np.int64)      # [n, T, M, C]
    observed = sym >= 0
    abnormal = sym > 0
    T = sym.shape[1]
    upto = (np.arange(T)[None, :] <= cases.end_step[:, None])[:, :, None, None]
    n_obs = np.cumsum((observed & upto).sum(-1), axis=1)                       # [n, T, M]
    n_abn = np.cumsum((abnormal & upto).sum(-1), axis=1)
    per_step = np.where(n_obs > 0, n_abn / np.maximum(n_obs, 1), 0.0)
    final = per_step[np.arange(len(cases.plan)), cases.end_step]
    scores = np.where(cases.candidates, final, 0.0)
    return MethodOutput(scores, cases.candidates, per_step, None)


Method = Callable[[Traces, Cases, Spec, HHMMParams], MethodOutput]

METHODS: dict[str, Method] = {
    "paper_mode": paper_mode,
    "exact": exact_mode,
    "exact_detection": exact_detection,
    "no_relations": without_relations,
    "symptom_count": symptom_counting,
}
"""Method name -> function. Which parameters each gets is the main job's choice."""

