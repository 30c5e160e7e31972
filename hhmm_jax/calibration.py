"""Recalibration of fault posteriors: a Platt map fitted on labelled failures.

A model that treats correlated evidence as independent counts it more than once, and its
posteriors come out too sure. A Platt map corrects that on the log-odds scale,

    logit p' = intercept + slope * logit p,        logit p = log p - log(1 - p),

with ``(intercept, slope)`` the maximum a posteriori fit of a logistic regression of the labels
``y`` (candidate faulty or not) on ``logit p`` over labelled (case, candidate) pairs. A weak
Gaussian prior centred on the identity map (``intercept 0, slope 1``) keeps the fit finite on
separable labels and makes it the identity on no data. ``slope > 0`` is required, so the map is
strictly increasing: it never reorders the candidates of a case (top-k and a MAP set are
unchanged, only the probabilities move), up to the clip: probabilities are clipped to
``[eps, 1 - eps]`` first (float32 posteriors saturate at 0 and 1), so values beyond the clip tie.

File format (JSON, written atomically): ``schema`` ``"hhmm_fi.calibration"``, ``schema_version``
1, ``kind`` ``"platt"``, ``intercept``, ``slope``, ``eps``, ``pairs`` (labelled pairs fitted on,
0 for the identity), ``positives`` (of them, faulty), ``provenance``, ``written_by``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from hhmm_jax.fileio import FileFormatError, atomic_write_json, read_json
from hhmm_jax.provenance import environment_info

CALIBRATION_SCHEMA = "hhmm_fi.calibration"
CALIBRATION_VERSION = 1
EPS = 1e-12
"""Default clip of probabilities before the log-odds. Float32 has no value between ``1 - 1e-12`` and 1,
so at the top only exact 1s are clipped (they were tied already); at the bottom only values below
``1e-12`` are merged. A larger clip would tie posteriors that the raw ranking tells apart."""
PRIOR_PRECISION = 1.0
"""Precision of the Gaussian prior on ``(intercept, slope - 1)``: about one pseudo-pair of evidence."""


class PlattMap(NamedTuple):
    """``logit p' = intercept + slope * logit(clip(p, eps, 1 - eps))``.

    Attributes:
      intercept, slope: the map (``slope > 0``).
      pairs: labelled (case, candidate) pairs it was fitted on (0: not fitted, the identity).
      positives: of them, the faulty ones.
      eps: the clip of ``p`` before the log-odds.
    """

    intercept: float = 0.0
    slope: float = 1.0
    pairs: int = 0
    positives: int = 0
    eps: float = EPS


IDENTITY = PlattMap()
"""The map that changes nothing (used where no labelled failures exist)."""


def _logit(p: np.ndarray, eps: float) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), eps, 1.0 - eps)
    return np.log(p) - np.log1p(-p)


def _check_pairs(p, y) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, np.float64)
    y_arr = np.asarray(y)
    if p.ndim != 1 or y_arr.shape != p.shape:
        raise ValueError(f"p, y: need two 1-D arrays of one length (one entry per labelled pair); got shapes "
                         f"{p.shape} and {y_arr.shape}")
    if not np.isfinite(p).all() or (p < 0).any() or (p > 1).any():
        raise ValueError("p: probabilities must be finite and in [0, 1]")
    if y_arr.dtype != bool and not np.isin(y_arr, (0, 1)).all():
        raise ValueError("y: labels must be 0/1 or bool (1 = the candidate was faulty)")
    return p, y_arr.astype(np.float64)


def fit_platt(p, y, *, eps: float = EPS, prior_precision: float = PRIOR_PRECISION,
              max_iter: int = 100, tol: float = 1e-10) -> PlattMap:
    """The Platt map of labelled pairs (Newton's method on the penalised log-likelihood).

    Args:
      p: ``[N]`` posteriors ``P(candidate faulty)`` of labelled (case, candidate) pairs.
      y: ``[N]`` whether each candidate was faulty (bool or 0/1).
      eps: clip of ``p`` before the log-odds, in ``(0, 0.5)``.
      prior_precision: precision of the Gaussian prior on ``(intercept, slope - 1)`` (``>= 0``;
        0 is the plain maximum-likelihood fit, which needs both labels and non-separable data).
    Returns:
      :class:`PlattMap`; :data:`IDENTITY`-valued (with ``pairs = 0``) when ``N = 0``.
    Raises:
      ValueError: malformed inputs, or a fit with ``slope <= 0`` (the posteriors rank the labelled
        pairs no better than chance; a decreasing map would reverse every ranking).
    """
    if not 0 < eps < 0.5:
        raise ValueError(f"eps: {eps!r} must be in (0, 0.5)")
    if not (math.isfinite(prior_precision) and prior_precision >= 0):
        raise ValueError(f"prior_precision: {prior_precision!r} must be a finite number >= 0")
    p, y = _check_pairs(p, y)
    if p.size == 0:
        return PlattMap(eps=eps)
    if prior_precision == 0 and (y.min() == y.max()):
        raise ValueError("y: every labelled pair has the same label; a maximum-likelihood Platt map needs "
                         "faulty and healthy candidates (or prior_precision > 0)")
    x = np.stack([np.ones_like(p), _logit(p, eps)], axis=1)          # [N, 2]
    centre = np.array([0.0, 1.0])

    def objective(w):   # the negative log posterior: sum log(1 + e^s) - y s, plus the prior
        s = x @ w
        return float(np.sum(np.logaddexp(0.0, s) - y * s) + 0.5 * prior_precision * np.sum((w - centre) ** 2))

    w, f = centre.copy(), objective(centre)
    for _ in range(max_iter):
        q = 0.5 * (1.0 + np.tanh(0.5 * (x @ w)))                      # sigmoid, no overflow
        grad = x.T @ (q - y) + prior_precision * (w - centre)
        hess = (x * (q * (1 - q))[:, None]).T @ x + prior_precision * np.eye(2)
        step = np.linalg.lstsq(hess, grad, rcond=None)[0]
        t = 1.0                       # backtracking: a full Newton step overshoots where q saturates
        f_new = objective(w - step)
        while t > 1e-10 and f_new > f - 1e-4 * t * float(grad @ step):
            t *= 0.5
            f_new = objective(w - t * step)
        w, f = w - t * step, f_new
        if np.max(np.abs(t * step)) < tol:
            break
    if not np.isfinite(w).all():
        raise ValueError("p, y: the Platt fit did not converge (separable labels? use prior_precision > 0)")
    if w[1] <= 0:
        raise ValueError(f"p, y: the fitted slope is {w[1]:.3g} <= 0: on these labelled pairs the posteriors "
                         "rank faulty candidates no better than healthy ones, so no increasing map fits")
    return PlattMap(float(w[0]), float(w[1]), int(p.size), int(y.sum()), eps)


def apply_platt(cal: PlattMap, p) -> np.ndarray:
    """``p'`` (float64, the shape of ``p``): ``p`` through the map. The identity returns ``p`` unclipped."""
    p = np.asarray(p, np.float64)
    if cal.pairs == 0 and cal.intercept == 0.0 and cal.slope == 1.0:
        return p
    z = cal.intercept + cal.slope * _logit(p, cal.eps)
    return 1.0 / (1.0 + np.exp(-z))


def save_calibration(path: str | Path, cal: PlattMap, provenance: Mapping | None = None) -> Path:
    """Write ``cal`` atomically (format in the module docstring)."""
    _check_map(cal, str(path))
    return atomic_write_json(path, {"schema": CALIBRATION_SCHEMA, "schema_version": CALIBRATION_VERSION,
                                    "kind": "platt", **cal._asdict(), "provenance": dict(provenance or {}),
                                    "written_by": environment_info()})


def load_calibration(path: str | Path) -> tuple[PlattMap, dict]:
    """``(map, provenance)`` of a calibration file; :class:`FileFormatError` naming the file and field."""
    doc = read_json(path, CALIBRATION_SCHEMA, (CALIBRATION_VERSION,))
    if doc.get("kind") != "platt":
        raise FileFormatError(f"{path}: kind {doc.get('kind')!r} is not supported (this version reads 'platt')")
    values = {}
    for field, kind in (("intercept", float), ("slope", float), ("pairs", int), ("positives", int), ("eps", float)):
        v = doc.get(field)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not isinstance(v, int)):
            raise FileFormatError(f"{path}: field {field!r} must be a{'n integer' if kind is int else ' number'}, "
                                  f"found {v!r}; re-create the file with hhmm-fi calibrate")
        values[field] = kind(v)
    cal = PlattMap(**values)
    _check_map(cal, str(path), FileFormatError)
    return cal, dict(doc.get("provenance") or {})


def _check_map(cal: PlattMap, where: str, error=ValueError) -> None:
    if not (math.isfinite(cal.intercept) and math.isfinite(cal.slope) and cal.slope > 0):
        raise error(f"{where}: a Platt map needs a finite intercept and a finite slope > 0 "
                    f"(found {cal.intercept!r}, {cal.slope!r})")
    if not 0 < cal.eps < 0.5:
        raise error(f"{where}: eps {cal.eps!r} must be in (0, 0.5)")
    if not 0 <= cal.positives <= cal.pairs:
        raise error(f"{where}: positives {cal.positives} must be between 0 and pairs ({cal.pairs})")


__all__ = ["PlattMap", "IDENTITY", "fit_platt", "apply_platt", "save_calibration", "load_calibration",
           "CALIBRATION_SCHEMA", "CALIBRATION_VERSION", "EPS", "PRIOR_PRECISION"]
