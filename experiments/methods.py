"""The isolation methods the main job compares, and their registry.

An *evaluation case* is one plan at its isolated failed action ``k*`` (the
first failed action by default: where the paper's detector fires and
isolation runs). Every method returns, for each case, a score per model
(its belief that the model is faulty) and, where it has one, a per-step
belief curve for onset-to-isolation times and a set it proposes itself.

:data:`METHODS` is the one registry of methods: each :class:`Method` names
its function, the parameter set it uses (one of :data:`PARAMETER_SETS`),
its title and its candidate rule. The pipeline, ``hhmm-fi evaluate``, the
report and the plots read it; a new method is one entry.

The headline method, :data:`MAIN_METHOD`, is ``exact_detection``: exact
filtering with EM-learned CPTs, then the noisy-OR posterior conditioned on the
failure of ``k*`` (the plain filter's ``P(u = faulty)`` is not conditioned on
the failure, so on failure cases it runs low), then a Platt map fitted on the
labelled fleet (:mod:`hhmm_jax.calibration`; the identity without labelled
failures). The map is increasing, so it moves the probabilities and never the
ranking; ``exact_detection_raw`` is the same posterior without it. The baselines a reviewer asks
for sit beside it: the paper's Algorithm 1, the same posterior with hand-set
CPTs, a model without the relation table that reads every sensor, symptom
counting, and classifiers trained on the labelled fleet's symptom features
(:func:`symptom_features`); the same posterior with counted CPTs (labels) and,
for a model-source fleet, with the true parameters (the Bayes ceiling) are
references.

Ties: a method's scores may tie. Top-1 accuracy gives a tied case the
expected hit of a uniformly random tie-break
(:func:`experiments.metrics.topk_hits`); wherever one model must be named
(case records, confusion matrices, ``hhmm-fi isolate``) the lower model index
comes first (:func:`experiments.metrics.order_by_score`). ``metrics.json``
counts the tied cases (``summary`` ``ties``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import numpy as np

from hhmm_jax.batch import derive_masks
from hhmm_jax.calibration import PlattMap, apply_platt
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
    post = paper_posterior(params, traces.batch)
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


class Calibrated(NamedTuple):
    """The parameter set ``"em_calibrated"``: EM-learned parameters and the Platt map of their
    failure-conditioned posterior (:func:`calibration_pairs`), fitted on the labelled fleet."""

    params: HHMMParams
    calibration: PlattMap


def exact_detection_calibrated(traces: Traces, cases: Cases, spec: Spec, cal: Calibrated) -> MethodOutput:
    """:func:`exact_detection`, its posterior through the Platt map (same ranking and MAP set)."""
    if not isinstance(cal, Calibrated):
        raise TypeError(f"cal: a calibrated method needs a Calibrated parameter set, got {type(cal).__name__}")
    out = exact_detection(traces, cases, spec, cal.params)
    return out._replace(scores=apply_platt(cal.calibration, out.scores))


def calibration_pairs(traces: Traces, cases: Cases, spec: Spec, params: HHMMParams) -> tuple[np.ndarray, np.ndarray]:
    """``(p [N], y [N] bool)``: :func:`exact_detection`'s posterior and the truth of every candidate of the
    ``cases`` of labelled ``traces`` (what :func:`hhmm_jax.calibration.fit_platt` fits on)."""
    if not len(cases.plan):
        return np.zeros(0), np.zeros(0, bool)
    cand = np.asarray(cases.candidates, bool) & np.asarray(cases.model_mask, bool)
    scores = np.asarray(exact_detection(traces, cases, spec, params).scores, np.float64)
    return scores[cand], np.asarray(cases.truth, bool)[cand]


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


class Labelled(NamedTuple):
    """The parameter set ``"labelled"``: a labelled fleet to train on, and which failed action its cases are at.

    Attributes:
      traces: the labelled fleet (``labels.u_action`` says which models were truly faulty).
      at: ``"first"`` or ``"last"`` failed action, as the evaluated cases.
    """

    traces: Traces
    at: str = "first"


def symptom_feature_names(spec: Spec) -> list[str]:
    """The names of :func:`symptom_features`' columns, in order."""
    C = spec.n_channels
    names = []
    for what in ("action_abnormal", "action_severity", "plan_abnormal"):
        names += [f"{what}[{t},{c}]" for t in spec.failure_type_names for c in range(C)]
    names += [f"type={t}" for t in spec.failure_type_names]
    names += [f"action={a}" for a in spec.action_types]
    names += [f"type={t},action={a}" for t in spec.failure_type_names for a in spec.action_types]
    names += ["earlier_related_successes", "earlier_related_failures", "earlier_failures", "one_over_candidates"]
    return names


def symptom_features(traces: Traces, cases: Cases, spec: Spec) -> np.ndarray:
    """Per-model symptom features at each case's action ``k*``, ``[n, M, D]`` float64.

    Columns (:func:`symptom_feature_names`): for each failure type and channel, a slot that only
    that type's models fill (so a linear model weighs each type's channels on their own):
    ``action_abnormal`` the fraction of the model's observed symbols during ``k*`` that are not
    nominal (symbol > 0), ``action_severity`` their mean ``symbol / (symbols - 1)`` during ``k*``,
    ``plan_abnormal`` the non-nominal fraction over the plan up to ``k*``'s end; then one-hots of
    the model's failure type, of ``k*``'s action type and of the pair; then the action status
    history: ``log(1 + n)`` of the earlier actions related to the model that succeeded, of those
    that failed, and of all earlier failed actions; and ``1 / (number of candidates)``. A channel
    without observations gives 0. Only the recorded symbols are read (what the methods see).
    """
    b = traces.batch
    F, C, A = len(spec.failure_types), spec.n_channels, len(spec.action_types)
    n = len(cases.plan)
    sym = np.asarray(b.symbols)[cases.plan].astype(np.int64)                 # [n, T, M, C]
    T, M = sym.shape[1], sym.shape[2]
    mtype = np.clip(cases.model_type, 0, F - 1)                                # [n, M]
    levels = np.maximum(np.asarray(spec.n_symbols_table())[mtype] - 1, 1)     # [n, M, C]
    step_action = np.asarray(b.step_action)[cases.plan]                        # [n, T]
    in_action = (step_action == cases.action[:, None])[:, :, None, None]
    upto = (np.arange(T)[None, :] <= cases.end_step[:, None])[:, :, None, None]
    observed = sym >= 0

    def mean_over(values, steps):                                              # [n, M, C]
        count = (observed & steps).sum(1)
        return np.where(count > 0, (np.where(observed & steps, values, 0)).sum(1) / np.maximum(count, 1), 0.0)

    per_channel = [mean_over(sym > 0, in_action), mean_over(sym / levels[:, None], in_action),
                   mean_over(sym > 0, upto)]
    type_hot = np.eye(F)[mtype] * cases.model_mask[..., None]                 # [n, M, F]
    slots = [(type_hot[..., :, None] * x[..., None, :]).reshape(n, M, F * C) for x in per_channel]
    atype = np.asarray(b.action_type)[cases.plan, cases.action]
    action_hot = np.broadcast_to(np.eye(A)[atype][:, None, :], (n, M, A))
    pair_hot = (type_hot[..., :, None] * action_hot[..., None, :]).reshape(n, M, F * A)
    K = np.asarray(b.action_status).shape[1]
    earlier = (np.arange(K)[None, :] < cases.action[:, None]) & np.asarray(b.action_mask)[cases.plan]   # [n, K]
    failed = np.asarray(b.action_status)[cases.plan] == 1
    related = np.asarray(b.related)[cases.plan] & earlier[..., None]          # [n, K, M]
    history = np.stack([np.log1p((related & ~failed[..., None]).sum(1)),
                        np.log1p((related & failed[..., None]).sum(1)),
                        np.broadcast_to(np.log1p((earlier & failed).sum(1))[:, None], (n, M))], -1)
    n_cand = np.broadcast_to((1.0 / np.maximum(cases.candidates.sum(1), 1))[:, None, None], (n, M, 1))
    return np.concatenate(slots + [type_hot, action_hot, pair_hot, history, n_cand], axis=-1).astype(np.float64)


SUPERVISED_SEED = 0
"""The classifiers' ``random_state`` (same labelled fleet, same predictions)."""


def supervised_classifier(kind: str):
    """An unfitted scikit-learn classifier: ``"lr"`` standardised logistic regression, ``"gb"`` gradient boosting."""
    from sklearn.ensemble import GradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    if kind == "lr":
        return make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000, random_state=SUPERVISED_SEED))
    if kind == "gb":
        return GradientBoostingClassifier(n_estimators=100, max_depth=3, learning_rate=0.1,
                                          random_state=SUPERVISED_SEED)
    raise ValueError(f"kind: {kind!r} is not 'lr' or 'gb'")


def training_rows(labelled: Labelled, spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    """``(X [R, D], y [R] bool)``: one row per candidate of each labelled case, labelled by its truth."""
    cases = evaluation_cases(labelled.traces, spec, at=labelled.at)
    features = symptom_features(labelled.traces, cases, spec)
    return features[cases.candidates], cases.truth[cases.candidates]


def supervised_scores(kind: str, labelled: Labelled, traces: Traces, cases: Cases, spec: Spec) -> np.ndarray:
    """``[n, M]`` P(model faulty) of a classifier fitted on the labelled fleet's candidates.

    With fewer than two classes among the training rows (no data, or no faulty or no healthy
    candidate) every model gets the training rows' faulty fraction (0.5 without rows): all tied.
    """
    X, y = training_rows(labelled, spec)
    features = symptom_features(traces, cases, spec)
    if len(np.unique(y)) < 2:
        return np.full(features.shape[:2], float(y.mean()) if y.size else 0.5)
    model = supervised_classifier(kind).fit(X, y)
    flat = features.reshape(-1, features.shape[-1])
    return model.predict_proba(flat)[:, list(model.classes_).index(True)].reshape(features.shape[:2])


def _supervised(kind: str) -> Callable:
    def run(traces: Traces, cases: Cases, spec: Spec, labelled: Labelled) -> MethodOutput:
        if not isinstance(labelled, Labelled):
            raise TypeError(f"labelled: a supervised method needs a Labelled fleet, got {type(labelled).__name__}")
        return MethodOutput(supervised_scores(kind, labelled, traces, cases, spec), None, None, None)
    run.__name__ = run.__qualname__ = f"supervised_{kind}"
    run.__doc__ = (f"A {'logistic regression' if kind == 'lr' else 'gradient boosting'} classifier on "
                   ":func:`symptom_features`, fitted on the labelled fleet: ``P(model faulty)``.")
    return run


supervised_lr = _supervised("lr")
supervised_gb = _supervised("gb")


MethodFunction = Callable[[Traces, Cases, Spec, HHMMParams], MethodOutput]

CANDIDATE_RULES: dict[str, Callable[[Cases], np.ndarray]] = {
    "related": lambda cases: cases.candidates,      # the models related to k* (the paper's candidates)
    "all": lambda cases: cases.model_mask,          # every model of the plan
}
"""Named candidate rules: ``Cases -> [n, M]`` bool, the models a method ranks."""

PARAMETER_SETS = ("hand", "em", "em_calibrated", "counted", "truth", "labelled")
"""The parameter sets a method can use: hand-set CPTs, EM-learned, EM-learned with the Platt map of
their posterior (a :class:`Calibrated`), learned by supervised counting, the generating parameters
(a model-source fleet's; the Bayes ceiling), or the labelled fleet itself (a :class:`Labelled`, for
methods trained on it)."""


@dataclasses.dataclass(frozen=True)
class Method:
    """One isolation method of the comparison.

    Attributes:
      name: its key in :data:`METHODS`, in files (``metrics.json``, ``cases.csv``) and plots.
      run: ``(traces, cases, spec, params) -> MethodOutput``; ``params`` is the parameter set's
        value (:class:`~hhmm_jax.params.HHMMParams`, or a :class:`Labelled` fleet).
      params: the parameter set it uses, one of :data:`PARAMETER_SETS`; a run without that set
        (e.g. no labelled fleet, or ``truth`` off the model source) leaves the method out.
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
    Method("exact_detection", exact_detection_calibrated, "em_calibrated",
           "EM-HHMM: exact, conditioned on the failure, Platt-calibrated"),
    Method("exact_detection_raw", exact_detection, "em", "EM-HHMM: exact, conditioned on the failure, uncalibrated"),
    Method("exact", exact_mode, "em", "EM-HHMM: exact filter, not conditioned"),
    Method("exact_hand", exact_detection, "hand", "exact, failure-conditioned, hand-set CPTs"),
    Method("paper_mode", paper_mode, "hand", "paper mode, hand-set CPTs"),
    Method("no_relations", without_relations, "em", "exact without relations, all sensors, EM", candidates="all"),
    Method("symptom_count", symptom_counting, "hand", "symptom counting heuristic"),
    Method("supervised_lr", supervised_lr, "labelled", "logistic regression, labelled fleet"),
    Method("supervised_gb", supervised_gb, "labelled", "gradient boosting, labelled fleet"),
    Method("exact_counted", exact_detection, "counted", "exact, failure-conditioned, counted CPTs (reference)"),
    Method("exact_truth", exact_detection, "truth", "exact, failure-conditioned, true CPTs (Bayes ceiling)"),
)}
"""The methods in report order: name -> :class:`Method`. A new method is one entry here."""

MAIN_METHOD = "exact_detection"
"""The headline method (EM-HHMM, failure-conditioned, calibrated on the labelled fleet), which the paired comparisons (``metrics.json``
``paired``) set against every other."""

REFERENCE_METHODS = ("exact_counted", "exact_truth")
"""Methods that see what a deployed robot cannot (the labels' counted CPTs, the true parameters): ceilings,
not contenders."""
