"""Evaluation metrics for failure isolation (pure NumPy, no JAX, no pandas).

Vocabulary and shapes
---------------------
One *evaluation case* is one plan at its isolated failed action ``k*``.
Every function works on per-case arrays with ``n`` cases and ``M`` failure
models (padded; the candidate mask says which models count):

``scores [n, M] float``
    The method's score per model, for the paper and exact modes the posterior
    probability ``P(u_i,k* = faulty | evidence)``.  Entries that are not
    candidates may be NaN or masked (``numpy.ma``); a *candidate* with a NaN
    score is an error (``ValueError``), never silently dropped.  Ranking
    metrics only use the order of the scores, so a heuristic may give counts;
    calibration metrics require probabilities in [0, 1].
``candidates [n, M] bool``
    The models related to the failed action (the ones the method ranks).
``truth [n, M] bool``
    Models truly faulty at ``k*`` (ground truth of the simulator).
``fault_type [n, M]`` int or str
    The type (or any grouping label) of each model, for per-fault-type
    breakdowns; labels are turned into strings.
``predicted [n, M] bool``
    An isolated set, e.g. the candidates over ``theta``
    (:func:`threshold_isolated_set`) or the most probable cause set of the
    noisy-OR detection model.
``onset_step [n, M] int`` / ``isolation_step [n, M] int``
    Step at which the fault became active and the first step at which the
    model's filtered probability reached ``theta`` (-1 = unknown / never);
    see :func:`first_crossing_step`.

Decisions (written down because the data admits several readings)
-----------------------------------------------------------------
* **Truth is restricted to the candidates** for ranking and set metrics: a
  method cannot isolate a model it is not asked about.  Cases with a true
  fault outside the candidates are *counted* (``n_true_outside_candidates``).
* **Top-k and multiple faults**: a case is a top-k hit when *any* true cause
  is among the k highest-ranked candidates.
* **Cases without a true cause** among the candidates (a failure from noise
  or the leak) have no correct top-1 answer.  They are excluded from the
  top-k denominator but reported (``n_no_true_cause``, and the false-alarm
  rate of :func:`no_cause_summary`); cases with no candidate at all are
  reported as ``n_no_candidates``.
* **Ties** in the scores are resolved by ``tie_policy``: ``"expected"``
  (default) gives the expected hit under a uniformly random tie-break (a
  fractional credit), ``"optimistic"`` / ``"pessimistic"`` the best / worst
  tie-break.  Functions that must pick one model (confusion matrix, case
  records) take the lowest model index among tied scores
  (:func:`order_by_score`).  Ties are exact equality, and the cases whose
  top score is shared by two or more candidates are counted
  (:func:`top_tie_summary`, ``ties`` in :func:`summary_rows`).
* **Isolated set over theta**: candidates with ``score >= theta``, the
  paper's rule, as :func:`hhmm_jax.isolation.rank_candidates` lists them
  (``p == theta`` is isolated); the confusion matrix's ``theta`` and
  :func:`first_crossing_step` use the same ``>=``.
* **Per-case precision/recall** with an empty denominator: an empty
  prediction has precision 1 if the true set is also empty, else 0; an empty
  true set has recall 1 if the prediction is also empty, else 0; F1 is
  ``2tp / (2tp + fp + fn)`` and 1 when both sets are empty.  So a case scores
  1 exactly when the sets agree.  Pooled (micro) values with an empty
  denominator are NaN (``None`` in JSON).
* **Calibration** treats each (case, candidate model) pair as one binary
  forecast ``p`` of the event "this model is faulty"; equal-width bins on
  [0, 1], the last bin closed on the right.
* **Confidence intervals**: Wilson score interval for proportions (also for
  fractional hit counts from ties; ``(nan, nan)`` when there are no cases:
  no data, no interval, never a vacuous ``(0, 1)``); percentile bootstrap
  over *cases*, with an explicit seed, for F1 and ECE; a *paired* bootstrap
  (the same resampled cases for both methods) for the difference of two
  methods' top-1 accuracy (:func:`paired_top1_difference`).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hhmm_jax.fileio import atomic_write_csv

NONE_LABEL = "none"
TIE_POLICIES = ("expected", "optimistic", "pessimistic")


# --------------------------------------------------------------------------
# Input checking
# --------------------------------------------------------------------------


def _as_2d_bool(array, name: str, shape: tuple[int, int]) -> np.ndarray:
    out = np.asarray(array)
    if out.shape != shape:
        raise ValueError(f"{name} has shape {out.shape}, expected {shape}")
    if out.dtype != np.bool_:
        if not np.all(np.isin(out, (0, 1))):
            raise ValueError(f"{name} must be boolean (or 0/1)")
        out = out.astype(bool)
    return out


def prepare_scores(scores, candidates=None) -> tuple[np.ndarray, np.ndarray]:
    """Normalise scores and the candidate mask.

    Args:
      scores: ``[n, M]`` float, NaN or masked (``numpy.ma``) where not a
        candidate.
      candidates: ``[n, M]`` bool, or None to take the finite, unmasked
        entries as the candidates.

    Returns:
      ``(scores [n, M] float64 with NaN off the candidates, candidates [n, M]
      bool)``.

    Raises:
      ValueError: wrong shapes, or a candidate whose score is NaN / masked.
    """
    if np.ma.isMaskedArray(scores):
        mask = np.ma.getmaskarray(scores)
        values = np.ma.getdata(scores).astype(np.float64, copy=True)
        values[mask] = np.nan
    else:
        values = np.array(scores, dtype=np.float64, copy=True)
    if values.ndim != 2:
        raise ValueError(f"scores must be [n, M], got shape {values.shape}")
    if candidates is None:
        cand = np.isfinite(values)
    else:
        cand = _as_2d_bool(candidates, "candidates", values.shape)
        bad = cand & ~np.isfinite(values)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise ValueError(
                f"{int(bad.sum())} candidate score(s) are NaN/inf/masked, "
                f"first at case {i}, model {j}"
            )
    values[~cand] = np.nan
    return values, cand


def _prepare(scores, candidates, truth):
    values, cand = prepare_scores(scores, candidates)
    true_all = _as_2d_bool(truth, "truth", values.shape)
    return values, cand, true_all & cand, true_all & ~cand


def fault_type_labels(fault_type, shape: tuple[int, int]) -> np.ndarray:
    """``fault_type [n, M]`` (or ``[M]``, shared by all cases) as a str array."""
    labels = np.asarray(fault_type)
    if labels.ndim == 1:
        labels = np.broadcast_to(labels, shape)
    if labels.shape != shape:
        raise ValueError(f"fault_type has shape {labels.shape}, expected {shape}")
    return labels.astype(str)


# --------------------------------------------------------------------------
# Confidence intervals
# --------------------------------------------------------------------------


def normal_quantile(confidence: float) -> float:
    """Two-sided standard-normal critical value, e.g. 0.95 -> 1.95996."""
    if not 0.0 < confidence < 1.0:
        raise ValueError("confidence must be in (0, 1)")
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: float, n: float, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n``.

    ``(p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)``.  ``successes``
    may be fractional (expected hits under random tie-breaking).  Returns
    ``(nan, nan)`` when ``n == 0`` (``None`` in JSON): the project's one
    definition, used by every study.  Example: 8/10 at 95% -> (0.490, 0.943).
    """
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError("successes must lie in [0, n]")
    z = normal_quantile(confidence)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_interval(
    statistic: Callable[[np.ndarray], float],
    n_cases: int,
    *,
    n_resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Percentile bootstrap over cases.

    Args:
      statistic: maps an index array ``[n_cases]`` of (resampled) case
        indices to a float; may return NaN (such replicates are dropped and
        counted).
      n_cases: number of cases ``n``.
      n_resamples, confidence: as named.
      seed: seed of ``numpy.random.default_rng`` (explicit, reproducible).

    Returns:
      ``{estimate, low, high, confidence, n_resamples, n_valid, seed}`` where
      ``estimate = statistic(arange(n))``.
    """
    estimate = float(statistic(np.arange(n_cases))) if n_cases else math.nan
    out = {"estimate": estimate, "low": math.nan, "high": math.nan,
           "confidence": confidence, "n_resamples": n_resamples, "n_valid": 0, "seed": seed}
    if n_cases == 0 or n_resamples <= 0:
        return out
    rng = np.random.default_rng(seed)
    replicates = np.array(
        [statistic(rng.integers(0, n_cases, size=n_cases)) for _ in range(n_resamples)],
        dtype=np.float64,
    )
    replicates = replicates[np.isfinite(replicates)]
    out["n_valid"] = int(replicates.size)
    if replicates.size:
        alpha = (1.0 - confidence) / 2.0
        out["low"], out["high"] = (float(v) for v in np.quantile(replicates, [alpha, 1.0 - alpha]))
    return out


def paired_bootstrap(x, y, *, n_resamples: int = 2000, confidence: float = 0.95,
                     seed: int = 0) -> dict[str, Any]:
    """Percentile-bootstrap interval of ``mean(x - y)`` over paired cases.

    Args:
      x, y: ``[n]`` float, two methods' per-case values on the *same* cases
        (e.g. top-1 hits); each replicate resamples case indices with
        replacement (:func:`bootstrap_interval`) and takes the mean paired
        difference, so what the cases share cancels.
      n_resamples, confidence, seed: as in :func:`bootstrap_interval`.

    Returns:
      ``{difference, low, high, confidence, n_cases, n_resamples, seed}``;
      ``difference = mean(x - y)``; all NaN when ``n == 0``.
    """
    x, y = (np.asarray(v, dtype=np.float64) for v in (x, y))
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"x and y must be [n] of the same cases, got shapes {x.shape} and {y.shape}")
    d = x - y
    if not np.isfinite(d).all():
        raise ValueError("x and y must be finite (one value per case and method)")
    boot = bootstrap_interval(lambda idx: float(d[idx].mean()), d.size, n_resamples=n_resamples,
                              confidence=confidence, seed=seed)
    return {"difference": boot["estimate"], "low": boot["low"], "high": boot["high"], "confidence": confidence,
            "n_cases": int(d.size), "n_resamples": n_resamples, "seed": seed}


# --------------------------------------------------------------------------
# Ranking: top-1 / top-k
# --------------------------------------------------------------------------


def order_by_score(scores, candidates=None) -> np.ndarray:
    """Model indices ordered by decreasing score, ``[n, M]`` int.

    Non-candidates come last; ties keep the lower model index first (stable).
    """
    values, cand = prepare_scores(scores, candidates)
    keyed = np.where(cand, -values, np.inf)
    return np.argsort(keyed, axis=1, kind="stable")


def tied_at_top(scores, candidates=None) -> np.ndarray:
    """``[n]`` bool: cases whose highest candidate score is shared by two or more candidates (exact equality)."""
    values, cand = prepare_scores(scores, candidates)
    best = np.max(np.where(cand, values, -np.inf), axis=1, initial=-np.inf)
    return (cand & (values == best[:, None])).sum(axis=1) >= 2


def top_tie_summary(scores, candidates, truth) -> dict[str, int]:
    """How many cases have a tie at the top: ``n_tied`` of all cases, ``n_tied_evaluable`` of those with a
    true cause among the candidates (top-1's denominator, where :func:`topk_hits` credits the tie)."""
    values, cand, true, _ = _prepare(scores, candidates, truth)
    tied = tied_at_top(values, cand)
    return {"n_tied": int(tied.sum()), "n_tied_evaluable": int((tied & true.any(axis=1)).sum())}


def top_candidate(scores, candidates=None) -> np.ndarray:
    """Index of the top-ranked candidate per case, ``[n]`` int (-1 if none)."""
    values, cand = prepare_scores(scores, candidates)
    top = order_by_score(values, cand)[:, 0]
    return np.where(cand.any(axis=1), top, -1)


def topk_hits(scores, candidates, truth, k: int = 1, tie_policy: str = "expected") -> np.ndarray:
    """Per-case top-k hit, ``[n]`` float in [0, 1].

    1 when some true cause (among the candidates) is among the ``k``
    highest-scoring candidates; with tied scores at the k-th place the value
    follows ``tie_policy`` (see the module docstring; "expected" gives
    ``1 - C(t-r, m) / C(t, m)`` for ``t`` tied candidates, ``r`` of them true,
    ``m`` places left).  Cases without candidates or without a true cause
    among them get 0 (use :func:`evaluable_cases` to exclude them).
    """
    if k < 1:
        raise ValueError("k must be >= 1")
    if tie_policy not in TIE_POLICIES:
        raise ValueError(f"tie_policy must be one of {TIE_POLICIES}")
    values, cand, true, _ = _prepare(scores, candidates, truth)
    n_cand = cand.sum(axis=1)
    ordered = np.sort(np.where(cand, values, -np.inf), axis=1)[:, ::-1]
    kth_index = np.clip(np.minimum(k, n_cand) - 1, 0, None)
    kth = ordered[np.arange(values.shape[0]), kth_index][:, None]
    with np.errstate(invalid="ignore"):
        above = cand & (values > kth)
        tied = cand & (values == kth)
    above_true = (above & true).any(axis=1)
    n_above = above.sum(axis=1)
    n_tied = tied.sum(axis=1)
    n_tied_true = (tied & true).sum(axis=1)
    places = np.clip(np.minimum(k - n_above, n_tied), 0, None)
    if tie_policy == "optimistic":
        tie_hit = ((n_tied_true > 0) & (places > 0)).astype(np.float64)
    elif tie_policy == "pessimistic":
        tie_hit = (places > n_tied - n_tied_true).astype(np.float64)
    else:
        miss = np.ones(values.shape[0])
        for i in range(k):  # prod_{i<m} (t - r - i) / (t - i): all m picks miss
            active = i < places
            num = np.clip(n_tied - n_tied_true - i, 0, None)
            den = np.maximum(n_tied - i, 1)
            miss = np.where(active, miss * num / den, miss)
        tie_hit = 1.0 - miss
    hit = np.where(above_true, 1.0, tie_hit)
    return np.where((n_cand > 0) & true.any(axis=1), hit, 0.0)


def evaluable_cases(candidates, truth) -> np.ndarray:
    """``[n]`` bool: cases with at least one true cause among the candidates."""
    cand = np.asarray(candidates, dtype=bool)
    return (cand & np.asarray(truth, dtype=bool)).any(axis=1)


def topk_accuracy(
    scores,
    candidates,
    truth,
    k: int = 1,
    *,
    tie_policy: str = "expected",
    confidence: float = 0.95,
) -> dict[str, Any]:
    """Top-k accuracy of the cause with its Wilson interval.

    Returns a dict: ``k, accuracy, hits`` (may be fractional with ties),
    ``n_evaluable`` (denominator: cases with a true cause among the
    candidates), ``ci_low, ci_high``, and the cases left out of the
    denominator, reported not dropped: ``n_no_candidates``,
    ``n_no_true_cause`` (candidates but none truly faulty), plus
    ``n_true_outside_candidates`` (cases with a true fault that is not a
    candidate), ``n_cases`` (all cases).
    """
    values, cand, true, outside = _prepare(scores, candidates, truth)
    hits = topk_hits(values, cand, true, k, tie_policy)
    evaluable = true.any(axis=1)
    has_cand = cand.any(axis=1)
    n_eval = int(evaluable.sum())
    n_hits = float(hits[evaluable].sum())
    low, high = wilson_interval(n_hits, n_eval, confidence)
    return {
        "k": int(k),
        "tie_policy": tie_policy,
        "accuracy": n_hits / n_eval if n_eval else math.nan,
        "hits": n_hits,
        "n_evaluable": n_eval,
        "ci_low": low,
        "ci_high": high,
        "confidence": confidence,
        "n_cases": int(values.shape[0]),
        "n_no_candidates": int((~has_cand).sum()),
        "n_no_true_cause": int((has_cand & ~evaluable).sum()),
        "n_true_outside_candidates": int(outside.any(axis=1).sum()),
    }


def paired_top1_difference(scores_a, candidates_a, scores_b, candidates_b, truth, *,
                           tie_policy: str = "expected", n_resamples: int = 2000,
                           confidence: float = 0.95, seed: int = 0) -> dict[str, Any]:
    """Top-1 accuracy of method A minus method B on the same cases, with a paired bootstrap interval.

    Both methods are scored on the cases evaluable for both (a true cause
    among A's candidates and among B's), by :func:`topk_hits` (``k = 1``).
    Returns :func:`paired_bootstrap`'s dict plus ``top1_a`` and ``top1_b``
    on those cases.
    """
    hits, evaluable = [], []
    for scores, cand in ((scores_a, candidates_a), (scores_b, candidates_b)):
        values, c, true, _ = _prepare(scores, cand, truth)
        hits.append(topk_hits(values, c, true, 1, tie_policy))
        evaluable.append(true.any(axis=1))
    if hits[0].shape != hits[1].shape:
        raise ValueError(f"the two methods have {hits[0].size} and {hits[1].size} cases; give the same cases")
    common = evaluable[0] & evaluable[1]
    a, b = hits[0][common], hits[1][common]
    out = paired_bootstrap(a, b, n_resamples=n_resamples, confidence=confidence, seed=seed)
    out["top1_a"] = float(a.mean()) if a.size else math.nan
    out["top1_b"] = float(b.mean()) if b.size else math.nan
    return out


def case_fault_type_groups(candidates, truth, fault_type) -> dict[str, np.ndarray]:
    """Cases grouped by the fault type of their true causes.

    Returns ``{label: [n] bool}``, labels sorted, plus ``"none"`` for cases
    with no true cause among the candidates.  A multi-fault case whose causes
    have different types belongs to each of those groups (groups overlap).
    """
    cand = np.asarray(candidates, dtype=bool)
    true = cand & np.asarray(truth, dtype=bool)
    labels = fault_type_labels(fault_type, true.shape)
    groups = {str(t): (true & (labels == t)).any(axis=1) for t in sorted(set(labels[true].tolist()))}
    groups[NONE_LABEL] = ~true.any(axis=1)
    return groups


def topk_accuracy_by_fault_type(
    scores, candidates, truth, fault_type, k: int = 1, *, tie_policy: str = "expected",
    confidence: float = 0.95,
) -> dict[str, dict[str, Any]]:
    """:func:`topk_accuracy` per group of :func:`case_fault_type_groups`.

    Within a group, a case is a hit when any of its true causes (of any type)
    is in the top k.  The ``"none"`` group has no evaluable cases by
    construction; it is kept so that its size is visible.
    """
    values, cand, true, _ = _prepare(scores, candidates, truth)
    return {
        label: topk_accuracy(values[mask], cand[mask], true[mask], k,
                             tie_policy=tie_policy, confidence=confidence)
        for label, mask in case_fault_type_groups(cand, true, fault_type).items()
    }


# --------------------------------------------------------------------------
# Isolated sets: precision / recall / F1
# --------------------------------------------------------------------------


def threshold_isolated_set(scores, candidates, theta: float) -> np.ndarray:
    """``[n, M]`` bool: the candidates with ``score >= theta`` (the paper's rule)."""
    values, cand = prepare_scores(scores, candidates)
    with np.errstate(invalid="ignore"):
        return cand & (values >= theta)


def set_counts(predicted, truth, candidates=None) -> dict[str, np.ndarray]:
    """Per-case counts ``tp, fp, fn`` (``[n]`` int) of a predicted set.

    Both sets are restricted to ``candidates`` when given.
    """
    pred = np.asarray(predicted, dtype=bool)
    true = _as_2d_bool(truth, "truth", pred.shape)
    if pred.ndim != 2:
        raise ValueError("predicted must be [n, M]")
    if candidates is not None:
        cand = _as_2d_bool(candidates, "candidates", pred.shape)
        pred, true = pred & cand, true & cand
    return {
        "tp": (pred & true).sum(axis=1),
        "fp": (pred & ~true).sum(axis=1),
        "fn": (~pred & true).sum(axis=1),
    }


def _ratio(num, den) -> float:
    return float(num) / float(den) if den else math.nan


def _prf_from_totals(tp, fp, fn) -> dict[str, Any]:
    precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    return {"tp": int(tp), "fp": int(fp), "fn": int(fn), "precision": precision,
            "recall": recall, "f1": _ratio(2 * tp, 2 * tp + fp + fn)}


def per_case_prf(tp, fp, fn) -> dict[str, np.ndarray]:
    """Per-case precision, recall, F1 (``[n]`` float) with the conventions of
    the module docstring (an empty-vs-empty case scores 1 everywhere)."""
    tp, fp, fn = (np.asarray(a, dtype=np.float64) for a in (tp, fp, fn))
    n_pred, n_true = tp + fp, tp + fn
    precision = np.where(n_pred > 0, tp / np.maximum(n_pred, 1), (n_true == 0).astype(float))
    recall = np.where(n_true > 0, tp / np.maximum(n_true, 1), (n_pred == 0).astype(float))
    den = 2 * tp + fp + fn
    f1 = np.where(den > 0, 2 * tp / np.maximum(den, 1), 1.0)
    return {"precision": precision, "recall": recall, "f1": f1}


def set_precision_recall_f1(predicted, truth, candidates=None, fault_type=None) -> dict[str, Any]:
    """Precision / recall / F1 of an isolated set against the true set.

    Args:
      predicted: ``[n, M]`` bool isolated set.
      truth: ``[n, M]`` bool truly faulty models.
      candidates: optional ``[n, M]`` bool; both sets are restricted to it.
      fault_type: optional ``[n, M]`` labels for per-type (per-label) results.

    Returns:
      ``micro`` (pooled tp/fp/fn over all (case, model) pairs),
      ``macro_case`` (mean of per-case P/R/F1, see :func:`per_case_prf`),
      ``exact_match`` (fraction of cases whose sets agree exactly),
      ``n_cases``; with ``fault_type`` also ``by_fault_type`` (pooled counts
      over the models of each type) and ``macro_type`` (unweighted mean of
      the per-type values that are defined).
    """
    counts = set_counts(predicted, truth, candidates)
    per_case = per_case_prf(counts["tp"], counts["fp"], counts["fn"])
    n = int(counts["tp"].shape[0])
    out: dict[str, Any] = {
        "n_cases": n,
        "micro": _prf_from_totals(counts["tp"].sum(), counts["fp"].sum(), counts["fn"].sum()),
        "macro_case": {key: float(v.mean()) if n else math.nan for key, v in per_case.items()},
        "exact_match": float(((counts["fp"] == 0) & (counts["fn"] == 0)).mean()) if n else math.nan,
    }
    if fault_type is not None:
        pred = np.asarray(predicted, dtype=bool)
        true = np.asarray(truth, dtype=bool)
        if candidates is not None:
            cand = np.asarray(candidates, dtype=bool)
            pred, true = pred & cand, true & cand
            in_scope = cand
        else:
            in_scope = np.ones_like(pred)
        labels = fault_type_labels(fault_type, pred.shape)
        by_type = {}
        for t in sorted(set(labels[in_scope].tolist())):
            sel = labels == t
            by_type[t] = _prf_from_totals((pred & true & sel).sum(), (pred & ~true & sel).sum(),
                                          (~pred & true & sel).sum())
        out["by_fault_type"] = by_type
        out["macro_type"] = {
            key: (float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan)
            for key in ("precision", "recall", "f1")
            for vals in [np.array([d[key] for d in by_type.values()], dtype=float)]
        }
    return out


def no_cause_summary(scores, candidates, truth, theta: float, confidence: float = 0.95) -> dict[str, Any]:
    """The cases with candidates but no true cause among them.

    ``false_alarm_rate`` is the fraction of them where some candidate is
    isolated (``score >= theta``), with its Wilson interval.
    """
    values, cand, true, _ = _prepare(scores, candidates, truth)
    mask = cand.any(axis=1) & ~true.any(axis=1)
    alarms = int(threshold_isolated_set(values, cand, theta)[mask].any(axis=1).sum())
    n = int(mask.sum())
    low, high = wilson_interval(alarms, n, confidence)
    return {"n_cases": n, "n_false_alarms": alarms,
            "false_alarm_rate": alarms / n if n else math.nan, "ci_low": low, "ci_high": high,
            "theta": float(theta)}


# --------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------


def _probability_pairs(scores, truth, candidates):
    values, cand, true, _ = _prepare(scores, candidates, truth)
    p = values[cand]
    if p.size and (p.min() < 0.0 or p.max() > 1.0):
        raise ValueError("calibration needs probabilities in [0, 1]")
    return p, true[cand].astype(np.float64), cand


def _bin_index(p: np.ndarray, n_bins: int) -> np.ndarray:
    return np.minimum((p * n_bins).astype(np.int64), n_bins - 1)


def _pair_bin_sums(p: np.ndarray, y: np.ndarray, n_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``count, sum_p, sum_y [B]`` of forecast pairs ``p, y [N]``."""
    idx = _bin_index(p, n_bins)
    return (np.bincount(idx, minlength=n_bins).astype(np.int64), np.bincount(idx, weights=p, minlength=n_bins),
            np.bincount(idx, weights=y, minlength=n_bins))


def reliability_bins(scores, truth, candidates=None, n_bins: int = 10) -> dict[str, Any]:
    """Reliability-diagram bins and calibration errors.

    Each (case, candidate) pair is a forecast ``p`` of "model faulty".
    Bins are ``[j/B, (j+1)/B)``, the last one ``[1-1/B, 1]``.

    Returns:
      ``bin_edges [B+1]``, ``count [B]``, ``mean_confidence [B]`` (mean p,
      NaN if empty), ``fraction_positive [B]`` (observed frequency of
      faulty, NaN if empty), ``ece = sum_b (n_b/N) |conf_b - freq_b|``,
      ``mce`` (max gap over non-empty bins), ``brier`` (mean (p - y)²),
      ``n_pairs``.
    """
    p, y, _ = _probability_pairs(scores, truth, candidates)
    count, sum_p, sum_y = _pair_bin_sums(p, y, n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.where(count > 0, sum_p / count, np.nan)
        freq = np.where(count > 0, sum_y / count, np.nan)
    gaps = np.abs(conf - freq)
    n = int(p.size)
    return {
        "bin_edges": np.linspace(0.0, 1.0, n_bins + 1),
        "count": count,
        "mean_confidence": conf,
        "fraction_positive": freq,
        "ece": float(np.nansum(count * gaps) / n) if n else math.nan,
        "mce": float(np.nanmax(gaps)) if n else math.nan,
        "brier": float(np.mean((p - y) ** 2)) if n else math.nan,
        "n_pairs": n,
    }


def reliability_bin_sums(scores, truth, candidates=None, n_bins: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-bin ``count [B]`` (int), ``sum_p [B]`` and ``sum_y [B]`` over the (case, candidate) pairs.

    The bins of :func:`reliability_bins`; sums of disjoint sets of cases add, so
    :func:`ece_from_bin_sums` of added sums is the ECE of the pooled pairs.
    """
    p, y, _ = _probability_pairs(scores, truth, candidates)
    return _pair_bin_sums(p, y, n_bins)


def ece_from_bin_sums(count, sum_p, sum_y) -> float:
    """ECE ``sum_b |sum_p_b - sum_y_b| / N`` (= ``sum_b (n_b/N)|conf_b - freq_b|``); NaN with no pairs."""
    total = np.sum(count)
    return float(np.abs(np.asarray(sum_p) - np.asarray(sum_y)).sum() / total) if total else math.nan


def expected_calibration_error(scores, truth, candidates=None, n_bins: int = 10) -> float:
    """ECE of the per-model probabilities (see :func:`reliability_bins`)."""
    return reliability_bins(scores, truth, candidates, n_bins)["ece"]


def _per_case_bin_sums(scores, truth, candidates, n_bins):
    """Per-case bin sums ``count, sum_p, sum_y`` each ``[n, B]``."""
    values, cand, true, _ = _prepare(scores, candidates, truth)
    _probability_pairs(values, true, cand)  # range check
    idx = _bin_index(np.nan_to_num(values), n_bins)
    one_hot = (idx[..., None] == np.arange(n_bins)) & cand[..., None]
    return (one_hot.sum(axis=1), (one_hot * np.nan_to_num(values)[..., None]).sum(axis=1),
            (one_hot * true[..., None]).sum(axis=1))


def bootstrap_ece_interval(scores, truth, candidates=None, n_bins: int = 10, *,
                           n_resamples: int = 1000, confidence: float = 0.95, seed: int = 0) -> dict[str, Any]:
    """Percentile-bootstrap interval of the ECE, resampling cases."""
    count, sum_p, sum_y = _per_case_bin_sums(scores, truth, candidates, n_bins)

    def ece(idx):
        return ece_from_bin_sums(count[idx].sum(0), sum_p[idx].sum(0), sum_y[idx].sum(0))

    return bootstrap_interval(ece, count.shape[0], n_resamples=n_resamples,
                              confidence=confidence, seed=seed)


def bootstrap_f1_interval(predicted, truth, candidates=None, *, average: str = "micro",
                          n_resamples: int = 1000, confidence: float = 0.95, seed: int = 0) -> dict[str, Any]:
    """Percentile-bootstrap interval of the set F1 (``average`` "micro" or
    "macro_case"), resampling cases."""
    counts = set_counts(predicted, truth, candidates)
    tp, fp, fn = counts["tp"], counts["fp"], counts["fn"]
    if average == "micro":
        def f1(idx):
            a, b, c = tp[idx].sum(), fp[idx].sum(), fn[idx].sum()
            return 2 * a / (2 * a + b + c) if (2 * a + b + c) else math.nan
    elif average == "macro_case":
        case_f1 = per_case_prf(tp, fp, fn)["f1"]

        def f1(idx):
            return float(case_f1[idx].mean())
    else:
        raise ValueError("average must be 'micro' or 'macro_case'")
    return bootstrap_interval(f1, tp.shape[0], n_resamples=n_resamples,
                              confidence=confidence, seed=seed)


# --------------------------------------------------------------------------
# Accuracy against the threshold
# --------------------------------------------------------------------------


def threshold_curve(scores, candidates, truth, thetas=None) -> dict[str, np.ndarray]:
    """Set metrics of the isolated set ``score >= theta`` as theta varies.

    Args:
      thetas: ``[K]`` thresholds (default 0, 0.01, ..., 1).

    Returns ``[K]`` arrays: ``thetas``; ``accuracy`` (exact match of the
    isolated set with the true candidate set, over all cases with
    candidates; a no-cause case is right when nothing is isolated);
    ``hit_rate`` (evaluable cases where some true cause is isolated);
    ``precision``, ``recall``, ``f1`` (micro); ``false_alarm_rate`` (no-cause
    cases where something is isolated); and ``mean_set_size``.
    """
    values, cand, true, _ = _prepare(scores, candidates, truth)
    thetas = np.linspace(0.0, 1.0, 101) if thetas is None else np.asarray(thetas, dtype=np.float64)
    has_cand = cand.any(axis=1)
    evaluable = true.any(axis=1)
    no_cause = has_cand & ~evaluable
    keys = ("accuracy", "hit_rate", "precision", "recall", "f1", "false_alarm_rate", "mean_set_size")
    out = {key: np.full(thetas.shape, np.nan) for key in keys}
    for i, theta in enumerate(thetas):
        pred = threshold_isolated_set(values, cand, theta)
        tp, fp, fn = (pred & true).sum(1), (pred & ~true).sum(1), (~pred & true).sum(1)
        micro = _prf_from_totals(tp.sum(), fp.sum(), fn.sum())
        exact = (fp == 0) & (fn == 0)
        if has_cand.any():
            out["accuracy"][i] = exact[has_cand].mean()
            out["mean_set_size"][i] = pred.sum(1)[has_cand].mean()
        if evaluable.any():
            out["hit_rate"][i] = (tp > 0)[evaluable].mean()
        if no_cause.any():
            out["false_alarm_rate"][i] = (pred.any(1))[no_cause].mean()
        for key in ("precision", "recall", "f1"):
            out[key][i] = micro[key]
    out["thetas"] = thetas
    return out


# --------------------------------------------------------------------------
# Time from fault onset to isolation
# --------------------------------------------------------------------------


def first_crossing_step(probs_over_time, onset_step, theta: float, step_valid=None) -> np.ndarray:
    """First step at or after onset at which ``P(u = faulty)`` reaches theta.

    Args:
      probs_over_time: ``[n, T, M]`` filtered probability per case, step and
        model.
      onset_step: ``[n, M]`` (or ``[n]``, shared by all models) int step at
        which the fault became active; negative = no fault / unknown.
      theta: threshold (``p >= theta``, as the isolated set).
      step_valid: optional ``[n, T]`` bool, False on padded steps.

    Returns:
      ``[n, M]`` int: the first step ``t >= onset`` with ``p[t] >= theta``,
      -1 when it never happens or the onset is negative.
    """
    probs = np.asarray(probs_over_time, dtype=np.float64)
    if probs.ndim != 3:
        raise ValueError("probs_over_time must be [n, T, M]")
    n, T, M = probs.shape
    onset = np.asarray(onset_step)
    if onset.ndim == 1:
        onset = np.broadcast_to(onset[:, None], (n, M))
    if onset.shape != (n, M):
        raise ValueError(f"onset_step has shape {onset.shape}, expected {(n, M)} or {(n,)}")
    steps = np.arange(T)[None, :, None]
    crossed = (probs >= theta) & (steps >= onset[:, None, :]) & (onset[:, None, :] >= 0)
    if step_valid is not None:
        valid = np.asarray(step_valid, dtype=bool)
        if valid.shape != (n, T):
            raise ValueError(f"step_valid has shape {valid.shape}, expected {(n, T)}")
        crossed &= valid[:, :, None]
    first = np.argmax(crossed, axis=1)
    return np.where(crossed.any(axis=1), first, -1)


def isolation_delay_summary(onset_step, isolation_step, truth) -> dict[str, Any]:
    """Steps from fault onset to isolation, over the truly faulty models.

    Args:
      onset_step, isolation_step: ``[n, M]`` int (-1 = unknown / never).
      truth: ``[n, M]`` bool; only true faults with a known onset count.

    Returns:
      ``n_faults`` (true faults with known onset), ``n_isolated``,
      ``n_never`` (never isolated: reported, not folded into the delays),
      ``fraction_isolated``, and over the isolated ones ``median``, ``q25``,
      ``q75``, ``iqr``, ``mean``, ``min``, ``max`` and ``delays`` (list).
    """
    onset = np.asarray(onset_step)
    iso = np.asarray(isolation_step)
    true = _as_2d_bool(truth, "truth", onset.shape)
    if iso.shape != onset.shape:
        raise ValueError("isolation_step and onset_step differ in shape")
    faults = true & (onset >= 0)
    isolated = faults & (iso >= 0)
    delays = (iso - onset)[isolated].astype(np.float64)
    n_faults, n_iso = int(faults.sum()), int(isolated.sum())
    out = {"n_faults": n_faults, "n_isolated": n_iso, "n_never": n_faults - n_iso,
           "fraction_isolated": n_iso / n_faults if n_faults else math.nan,
           "delays": delays}
    if n_iso:
        q25, med, q75 = np.quantile(delays, [0.25, 0.5, 0.75])
        out.update(median=float(med), q25=float(q25), q75=float(q75), iqr=float(q75 - q25),
                   mean=float(delays.mean()), min=float(delays.min()), max=float(delays.max()))
    else:
        out.update({key: math.nan for key in ("median", "q25", "q75", "iqr", "mean", "min", "max")})
    return out


# --------------------------------------------------------------------------
# Confusion matrix of fault types
# --------------------------------------------------------------------------


def confusion_matrix(scores, candidates, truth, fault_type, *, theta: float | None = None,
                     labels: Sequence[str] | None = None) -> dict[str, Any]:
    """True fault type x top-ranked fault type, with a "none" row and column.

    Row (true): the type of the highest-scoring true cause among the
    candidates (so a top-1 hit lands on the diagonal in multi-fault cases),
    "none" when there is none.  Column (predicted): the type of the
    top-ranked candidate, "none" when there is no candidate or, with
    ``theta``, when the top score is below ``theta``.  Ties: lowest model
    index.  Returns ``{labels, matrix [L, L] int, rows: "true", columns:
    "predicted"}``.
    """
    values, cand, true, _ = _prepare(scores, candidates, truth)
    types = fault_type_labels(fault_type, values.shape)
    n = values.shape[0]
    rows = np.arange(n)
    order = order_by_score(values, cand)
    top = order[:, 0]
    top_ok = cand.any(axis=1)
    if theta is not None:
        top_ok &= values[rows, top] >= theta
    predicted = np.where(top_ok, types[rows, top], NONE_LABEL)
    true_ranked = np.take_along_axis(true, order, axis=1)
    first_true = order[rows, np.argmax(true_ranked, axis=1)]
    actual = np.where(true.any(axis=1), types[rows, first_true], NONE_LABEL)
    if labels is None:
        labels = sorted(set(types[cand].tolist()) | set(actual.tolist()) | set(predicted.tolist()) - {NONE_LABEL})
        labels = [x for x in labels if x != NONE_LABEL] + [NONE_LABEL]
    labels = [str(x) for x in labels]
    if NONE_LABEL not in labels:
        labels.append(NONE_LABEL)
    position = {label: i for i, label in enumerate(labels)}
    matrix = np.zeros((len(labels), len(labels)), dtype=np.int64)
    for a, p in zip(actual.tolist(), predicted.tolist()):
        if a not in position or p not in position:
            raise ValueError(f"label {a!r} or {p!r} missing from labels")
        matrix[position[a], position[p]] += 1
    return {"labels": labels, "matrix": matrix, "rows": "true", "columns": "predicted"}


# --------------------------------------------------------------------------
# Everything for one method
# --------------------------------------------------------------------------


def evaluate_method(
    scores,
    candidates,
    truth,
    *,
    fault_type=None,
    theta: float = 0.5,
    ks: Sequence[int] = (1, 2, 3),
    predicted_set=None,
    onset_step=None,
    isolation_step=None,
    thetas=None,
    n_bins: int = 10,
    n_bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    tie_policy: str = "expected",
) -> dict[str, Any]:
    """All metrics for one method (inputs as in the module docstring).

    Returns a dict (pass through :func:`to_jsonable` before ``json.dump``):
    ``topk`` ({"top-k": topk_accuracy}), ``ties`` (:func:`top_tie_summary`), ``topk_by_fault_type``,
    ``threshold_set`` (set P/R/F1 of ``score >= theta`` with bootstrap F1
    interval), ``predicted_set`` (same for the given set, when given),
    ``no_cause`` (false alarms), ``calibration`` (reliability bins + ECE
    bootstrap interval; None with a reason when the scores are not
    probabilities), ``threshold_curve``, ``confusion`` (with fault types),
    ``isolation_delay`` (with onsets and isolation steps).
    """
    values, cand, true, _ = _prepare(scores, candidates, truth)
    boot = {"n_resamples": n_bootstrap, "confidence": confidence, "seed": seed}
    out: dict[str, Any] = {"n_cases": int(values.shape[0]), "theta": float(theta)}
    out["topk"] = {f"top-{k}": topk_accuracy(values, cand, true, k, tie_policy=tie_policy,
                                             confidence=confidence) for k in ks}
    out["ties"] = top_tie_summary(values, cand, true)
    if fault_type is not None:
        out["topk_by_fault_type"] = {
            f"top-{k}": topk_accuracy_by_fault_type(values, cand, true, fault_type, k,
                                                    tie_policy=tie_policy, confidence=confidence)
            for k in ks}

    def set_block(pred):
        block = set_precision_recall_f1(pred, true, cand, fault_type)
        block["f1_micro_ci"] = bootstrap_f1_interval(pred, true, cand, average="micro", **boot)
        block["f1_macro_case_ci"] = bootstrap_f1_interval(pred, true, cand, average="macro_case", **boot)
        return block

    out["threshold_set"] = set_block(threshold_isolated_set(values, cand, theta))
    if predicted_set is not None:
        out["predicted_set"] = set_block(_as_2d_bool(predicted_set, "predicted_set", values.shape))
    out["no_cause"] = no_cause_summary(values, cand, true, theta, confidence)
    finite = values[cand]
    if finite.size and (finite.min() < 0.0 or finite.max() > 1.0):
        out["calibration"] = None
        out["calibration_skipped"] = "scores are not probabilities in [0, 1]"
    else:
        calib = reliability_bins(values, true, cand, n_bins)
        calib["ece_ci"] = bootstrap_ece_interval(values, true, cand, n_bins, **boot)
        out["calibration"] = calib
    out["threshold_curve"] = threshold_curve(values, cand, true, thetas)
    if fault_type is not None:
        out["confusion"] = confusion_matrix(values, cand, true, fault_type)
    if onset_step is not None and isolation_step is not None:
        out["isolation_delay"] = isolation_delay_summary(onset_step, isolation_step, truth)
    return out


# --------------------------------------------------------------------------
# Serialisation: JSON and one-record-per-case CSV
# --------------------------------------------------------------------------


def to_jsonable(obj: Any) -> Any:
    """Recursively turn results into JSON-ready Python values.

    NumPy arrays -> lists, NumPy scalars -> Python scalars, NaN / inf ->
    None, tuples / sets -> lists (sets sorted), Paths -> str, dataclasses ->
    dicts, mapping keys -> str.  ``json.dumps(to_jsonable(x),
    allow_nan=False)`` then succeeds.
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (set, frozenset)):
        return [to_jsonable(v) for v in sorted(obj, key=str)]
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    raise TypeError(f"cannot make {type(obj).__name__} JSON-serialisable")


def case_records(
    scores,
    candidates,
    truth,
    *,
    method: str,
    theta: float = 0.5,
    model_names=None,
    fault_type=None,
    predicted_set=None,
    case_ids: Sequence[Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """One record (dict) per case, for :func:`write_csv`.

    Fields: ``case, method, n_candidates, n_true, top_model, top_score,
    top_fault_type`` (with fault types), ``top1_hit`` (expected hit, ties
    fractional), ``isolated`` (candidates over theta), ``true_causes``,
    ``predicted_set`` (when given); sets are ``;``-joined model names
    (``model_names [M]`` shared by all cases or ``[n, M]`` per case, default
    the indices). ``extra`` fields (e.g. ``{"seed": 7}``) lead every record.
    """
    values, cand, true, _ = _prepare(scores, candidates, truth)
    n, M = values.shape
    names = np.asarray(model_names if model_names is not None else np.arange(M)).astype(str)
    if names.ndim == 1:
        names = np.broadcast_to(names, (n, M)) if names.shape == (M,) else names
    if names.shape != (n, M):
        raise ValueError(f"model_names has shape {names.shape}, expected ({M},) or ({n}, {M})")
    types = fault_type_labels(fault_type, values.shape) if fault_type is not None else None
    ids = list(case_ids) if case_ids is not None else list(range(n))
    top = top_candidate(values, cand)
    hits = topk_hits(values, cand, true, 1)
    evaluable = true.any(axis=1)
    isolated = threshold_isolated_set(values, cand, theta)
    pred = _as_2d_bool(predicted_set, "predicted_set", values.shape) & cand if predicted_set is not None else None

    def joined(i, row):
        return ";".join(names[i, j] for j in np.flatnonzero(row))

    records = []
    for i in range(n):
        record = {
            **(extra or {}),
            "case": ids[i],
            "method": method,
            "n_candidates": int(cand[i].sum()),
            "n_true": int(true[i].sum()),
            "top_model": names[i, top[i]] if top[i] >= 0 else "",
            "top_score": float(values[i, top[i]]) if top[i] >= 0 else math.nan,
        }
        if types is not None:
            record["top_fault_type"] = str(types[i, top[i]]) if top[i] >= 0 else NONE_LABEL
        record["top1_hit"] = float(hits[i]) if evaluable[i] else math.nan
        record["isolated"] = joined(i, isolated[i])
        record["true_causes"] = joined(i, true[i])
        if pred is not None:
            record["predicted_set"] = joined(i, pred[i])
        records.append(record)
    return records


def write_csv(path: str | Path, records: Sequence[Mapping[str, Any]],
              fieldnames: Sequence[str] | None = None) -> Path:
    """Write one row per record with the ``csv`` module, atomically, and return the path.

    ``fieldnames`` default to the union of the records' keys in first-seen
    order; missing fields are empty, NaN / None are written as empty cells.
    """
    path = Path(path)
    if fieldnames is None:
        fieldnames = list(dict.fromkeys(key for record in records for key in record))

    def cell(value):
        if value is None or (isinstance(value, (float, np.floating)) and not math.isfinite(value)):
            return ""
        if isinstance(value, np.generic):
            return value.item()
        return value

    return atomic_write_csv(path, ({key: cell(value) for key, value in record.items()} for record in records),
                            fieldnames)


# --------------------------------------------------------------------------
# Across methods: summary rows and bar-chart arrays
# --------------------------------------------------------------------------


SUMMARY_FIELDS = ("method", "description", "cases", "top1", "top1_ci", "top2", "f1_micro", "ece", "ties")
"""The columns of :func:`summary_rows` (``metrics.json`` ``summary``; a stable schema)."""


def summary_rows(results_by_method: Mapping[str, Mapping[str, Any]],
                 titles: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """The headline figures, one row per method of :func:`evaluate_method` results (in their order).

    Each row has :data:`SUMMARY_FIELDS`: ``method``, ``description``
    (``titles[method]``, default the name), ``cases`` (the top-1
    denominator: cases with a true cause among the candidates), ``top1``
    with its Wilson interval ``top1_ci = [low, high]``, ``top2``,
    ``f1_micro`` (the set over theta, micro-averaged), ``ece`` (``None``
    when the scores are not probabilities) and ``ties`` (of the ``cases``,
    those whose top score is shared by two or more candidates; ``None``
    for results without the count).
    """
    rows = []
    for name, res in results_by_method.items():
        t1, t2 = res["topk"]["top-1"], res["topk"].get("top-2", {})
        calib = res.get("calibration") or {}
        rows.append({
            "method": name, "description": (titles or {}).get(name, name),
            "cases": t1.get("n_evaluable", res["n_cases"]),
            "top1": t1["accuracy"], "top1_ci": [t1["ci_low"], t1["ci_high"]],
            "top2": t2.get("accuracy"),
            "f1_micro": res["threshold_set"]["micro"]["f1"],
            "ece": calib.get("ece"),
            "ties": res.get("ties", {}).get("n_tied_evaluable"),
        })
    return rows


def summary_table(results_by_method: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """A longer report table than :func:`summary_rows` (whose figures it shows), one row per method.

    Columns: method, n_evaluable, top-k accuracy with its Wilson interval
    (``top-1``, ``top-1 CI``, ...), threshold-set micro / per-case F1 with
    bootstrap interval, predicted-set micro F1 (when present), ECE with its
    bootstrap interval (NaN when not probabilities), false-alarm rate, and
    median onset-to-isolation delay (when present).
    """

    def ci(low, high):
        return "" if low is None or not np.isfinite([low, high]).all() else f"[{low:.3f}, {high:.3f}]"

    rows = []
    for head, res in zip(summary_rows(results_by_method), results_by_method.values()):
        row: dict[str, Any] = {"method": head["method"], "n_evaluable": head["cases"],
                               "n_no_true_cause": res["topk"]["top-1"]["n_no_true_cause"]}
        for key, acc in res["topk"].items():
            row[key] = acc["accuracy"]
            row[f"{key} CI"] = ci(acc["ci_low"], acc["ci_high"])
        block = res["threshold_set"]
        row["F1 micro (theta)"] = head["f1_micro"]
        row["F1 micro CI"] = ci(block["f1_micro_ci"]["low"], block["f1_micro_ci"]["high"])
        row["F1 per case (theta)"] = block["macro_case"]["f1"]
        if "predicted_set" in res:
            row["F1 micro (predicted set)"] = res["predicted_set"]["micro"]["f1"]
        calib = res.get("calibration")
        row["ECE"] = math.nan if head["ece"] is None else head["ece"]
        row["ECE CI"] = ci(calib["ece_ci"]["low"], calib["ece_ci"]["high"]) if calib else ""
        row["false-alarm rate"] = res["no_cause"]["false_alarm_rate"]
        if "isolation_delay" in res:
            delay = res["isolation_delay"]
            row["median delay"] = delay["median"]
            row["delay IQR"] = delay["iqr"]
            row["never isolated"] = delay["n_never"]
        rows.append(row)
    return rows


def accuracy_bar_arrays(
    results_by_method: Mapping[str, Mapping[str, Any]],
    keys: Sequence[str] = ("top-1", "top-3"),
    *,
    fault_type_key: str | None = None,
) -> dict[str, Any]:
    """``[G, S]`` arrays ``values, ci_low, ci_high`` for ``plots.plot_accuracy_bars``.

    Without ``fault_type_key``: groups = methods, series = ``keys``.  With
    it (e.g. "top-1"): groups = fault types (union over methods, "none"
    left out as it has no accuracy), series = methods.  Missing entries are
    NaN.
    """
    methods = list(results_by_method)
    if fault_type_key is None:
        groups, series = methods, list(keys)

        def entry(g, s):
            return results_by_method[g]["topk"].get(s)
    else:
        types = []
        for res in results_by_method.values():
            for t in res.get("topk_by_fault_type", {}).get(fault_type_key, {}):
                if t != NONE_LABEL and t not in types:
                    types.append(t)
        groups, series = types, methods

        def entry(g, s):
            return results_by_method[s].get("topk_by_fault_type", {}).get(fault_type_key, {}).get(g)

    out = {name: np.full((len(groups), len(series)), np.nan) for name in ("values", "ci_low", "ci_high")}
    for i, g in enumerate(groups):
        for j, s in enumerate(series):
            acc = entry(g, s)
            if acc is not None:
                out["values"][i, j] = acc["accuracy"]
                out["ci_low"][i, j] = acc["ci_low"]
                out["ci_high"][i, j] = acc["ci_high"]
    out["group_labels"], out["series_labels"] = groups, series
    return out
