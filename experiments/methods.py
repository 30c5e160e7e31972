"""The isolation methods the main job compares, and their registry.

An *evaluation case* is one plan at its isolated failed action ``k*`` (the
first failed action by default: where the paper's detector fires and
isolation runs). Every method returns, for each case, a score per model
(its belief that the model is faulty) and, where it has one, a per-step
belief curve for onset-to-isolation times and a set it proposes itself.

:data:`METHODS` is the one registry of methods: each :class:`Method` names
its function, the parameter set it uses (``"hand"``, ``"em"`` or
``"counted"``), its title and its candidate rule. The pipeline, ``hhmm-fi
evaluate``, the report and the plots read it; a new method is one entry.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import numpy as np

from hhmm_jax.batch import derive_masks
from hhmm_jax.inference import filter_exact
from hhmm_jax.isolation import condition_on_action, select_action
from hhmm_jax.paper import paper_posterior
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec, default_object_name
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
      names: ``[n, M]`` str display names of the models (:func:`model_display_names`, ``""`` padding).
    """

    plan: np.ndarray
    action: np.ndarray
    candidates: np.ndarray
    truth: np.ndarray
    model_type: np.ndarray
    model_mask: np.ndarray
    onset: np.ndarray
    end_step: np.ndarray
    names: np.ndarray


class MethodOutput(NamedTuple):
    """What one method says about the cases (:meth:`Method.apply` applies its candidate rule).

    Attributes:
      scores: ``[n, M]`` belief that each model is faulty at ``k*`` (:meth:`Method.apply`: 0 off
        the candidates).
      candidates: ``[n, M]`` bool models the method ranks: set by :meth:`Method.apply` from the
        method's candidate rule (a method's function returns None, or its own set, which is ignored).
      per_step: ``[n, T, M]`` belief per step, or None.
      predicted_set: ``[n, M]`` bool a set the method proposes itself (e.g. the
        noisy-OR's most probable cause set), or None (then: scores over a threshold).
    """

    scores: np.ndarray
    candidates: np.ndarray
    per_step: np.ndarray | None
    predicted_set: np.ndarray | None


def model_display_names(spec: Spec, batch, object_names=None) -> tuple[list[list[str]], list[list[str]]]:
    """Display names and object names of each plan's models, ``([B][M], [B][M])`` (``""`` padding).

    A model bound to an object is ``type(object)`` (e.g. ``vision(B)``), else its type; objects are
    named by ``object_names [B][O_b]`` (a trace file's) or ``A, B, ...``
    (:func:`hhmm_jax.spec.default_object_name`), as :func:`hhmm_jax.spec.instantiate_models` names them.
    """
    mt, mo, mm = (np.asarray(x) for x in (batch.model_type, batch.model_object, batch.model_mask))
    names, objects = [], []
    for b in range(mt.shape[0]):
        n, o = [], []
        for m in range(mt.shape[1]):
            obj = ""
            if mm[b, m] and mo[b, m] >= 0:
                obj = object_names[b][mo[b, m]] if object_names is not None else default_object_name(int(mo[b, m]))
            ft = spec.failure_types[mt[b, m]].name if mm[b, m] else ""
            n.append(f"{ft}({obj})" if obj else ft)
            o.append(obj)
        names.append(n)
        objects.append(o)
    return names, objects


def evaluation_cases(traces: Traces, spec: Spec, at="first") -> Cases:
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
    names = np.asarray(model_display_names(spec, batch, traces.object_names)[0], dtype=str)[plan]
    return Cases(plan, k, related, u_action == 1, np.asarray(batch.model_type)[plan],
                 np.asarray(batch.model_mask)[plan], onset, end, names)


def _at_cases(per_action: np.ndarray, cases: Cases) -> np.ndarray:
    return np.asarray(per_action)[cases.plan, cases.action]


def paper_mode(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """The paper's Algorithm 1 with the given (hand-set) CPTs."""
    post = paper_posterior(traces.batch, params)
    scores = np.where(cases.candidates, _at_cases(post.action_upper_faulty, cases), 0.0)
    return MethodOutput(scores, cases.candidates, np.asarray(post.upper_faulty)[cases.plan], None)


def exact_mode(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """Exact filtering on the flattened chain; beliefs at the end of ``k*``."""
    f = filter_exact(params, traces.batch)
    return MethodOutput(_at_cases(f.p_up_action_end, cases), None, np.asarray(f.p_up)[cases.plan], None)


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
    return MethodOutput(np.asarray(post.marginal)[cases.plan], None, np.asarray(f.p_up)[cases.plan],
                        np.asarray(post.map_set)[cases.plan])


def without_relations(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
    """Exact mode with every model active during every action (registered with every model a candidate).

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
    return MethodOutput(_at_cases(f.p_up_action_end, cases), None, np.asarray(f.p_up)[cases.plan], None)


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
    return MethodOutput(final, None, per_step, None)


MethodFunction = Callable[[Traces, Cases, Spec, HHMMParams], MethodOutput]

CANDIDATE_RULES: dict[str, Callable[[Cases], np.ndarray]] = {
    "related": lambda cases: cases.candidates,      # the models related to k* (the paper's candidates)
    "all": lambda cases: cases.model_mask,          # every model of the plan
}
"""Named candidate rules: ``Cases -> [n, M]`` bool, the models a method ranks."""

PARAMETER_SETS = ("hand", "em", "counted")
"""The parameter sets a method can use: hand-set CPTs, EM-learned, learned by supervised counting."""


@dataclasses.dataclass(frozen=True)
class Method:
    """One isolation method of the comparison.

    Attributes:
      name: its key in :data:`METHODS`, in files (``metrics.json``, ``cases.csv``) and plots.
      run: ``(traces, cases, spec, params) -> MethodOutput``.
      params: the parameter set it uses, one of :data:`PARAMETER_SETS`.
      title: a short description for tables and plots.
      candidates: the models it ranks: a rule of :data:`CANDIDATE_RULES` or ``Cases -> [n, M] bool``.
    """

    name: str
    run: MethodFunction
    params: str
    title: str
    candidates: str | Callable[[Cases], np.ndarray] = "related"

    def __post_init__(self):
        if self.params not in PARAMETER_SETS:
            raise ValueError(f"params: {self.params!r} is not one of {list(PARAMETER_SETS)}")
        if isinstance(self.candidates, str) and self.candidates not in CANDIDATE_RULES:
            raise ValueError(f"candidates: {self.candidates!r} is not one of {list(CANDIDATE_RULES)} or a function")

    def candidate_mask(self, cases: Cases) -> np.ndarray:
        """``[n, M]`` bool: the models this method ranks in each case."""
        rule = CANDIDATE_RULES[self.candidates] if isinstance(self.candidates, str) else self.candidates
        return np.asarray(rule(cases), bool) & cases.model_mask

    def apply(self, traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> MethodOutput:
        """Run the method; scores are 0 and proposed sets False off its candidates."""
        out = self.run(traces, cases, spec, params)
        cand = self.candidate_mask(cases)
        pred = None if out.predicted_set is None else np.asarray(out.predicted_set, bool) & cand
        return MethodOutput(np.where(cand, np.asarray(out.scores), 0.0), cand, out.per_step, pred)


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("paper_mode", paper_mode, "hand", "paper mode, hand-set CPTs"),
    Method("exact", exact_mode, "em", "exact, EM-learned CPTs"),
    Method("exact_detection", exact_detection, "em", "exact + detection (noisy-OR), EM"),
    Method("no_relations", without_relations, "em", "exact without relations, EM", candidates="all"),
    Method("symptom_count", symptom_counting, "hand", "symptom counting heuristic"),
    Method("exact_counted", exact_mode, "counted", "exact, counted CPTs (reference)"),
)}
"""The methods in report order: name -> :class:`Method`. A new method is one entry here."""

MAIN_METHOD = "exact"
"""The method the paired comparisons (``metrics.json`` ``paired``) set against every other."""
