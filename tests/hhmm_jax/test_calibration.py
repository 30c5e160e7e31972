"""The Platt map (hhmm_jax.calibration): the fit against scikit-learn's logistic regression and a brute-force
grid, what it recovers from labels of known calibration, its order preservation, bad input and its file."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hhmm_jax.calibration import (CALIBRATION_SCHEMA, IDENTITY, PlattMap, apply_platt, fit_platt, load_calibration,
                                  save_calibration)
from hhmm_jax.fileio import FileFormatError


def _logit(p):
    return np.log(p) - np.log1p(-p)


def _labels(rng, n, slope, intercept=0.0):
    """``(p, y)``: forecasts spread over (0, 1), labels drawn with log-odds ``intercept + slope * logit p``."""
    p = 1 / (1 + np.exp(-rng.normal(0, 3, n)))
    q = 1 / (1 + np.exp(-(intercept + slope * _logit(p))))
    return p, rng.random(n) < q


def test_the_maximum_likelihood_fit_is_scikit_learns_logistic_regression():
    from sklearn.linear_model import LogisticRegression
    p, y = _labels(np.random.default_rng(0), 800, 0.6, -0.4)
    cal = fit_platt(p, y, prior_precision=0)
    import inspect
    unpenalised = {"alpha": 0.0} if "alpha" in inspect.signature(LogisticRegression).parameters else {"penalty": None}
    lr = LogisticRegression(**unpenalised, tol=1e-12, max_iter=10_000).fit(_logit(p)[:, None], y)
    np.testing.assert_allclose([cal.intercept, cal.slope], [lr.intercept_[0], lr.coef_[0, 0]], rtol=1e-5, atol=1e-6)
    assert cal.pairs == 800 and cal.positives == int(y.sum())


def test_the_penalised_fit_is_the_minimum_of_its_objective_on_a_grid():
    p, y = _labels(np.random.default_rng(1), 60, 0.5)
    cal = fit_platt(p, y, prior_precision=2.0)
    z = _logit(p)

    def objective(a, b):
        s = a + b * z
        return np.sum(np.logaddexp(0, s) - y * s) + 0.5 * 2.0 * (a ** 2 + (b - 1) ** 2)

    grid = [(a, b) for a in np.linspace(cal.intercept - 0.2, cal.intercept + 0.2, 41)
            for b in np.linspace(cal.slope - 0.2, cal.slope + 0.2, 41)]
    best = min(grid, key=lambda ab: objective(*ab))
    assert objective(cal.intercept, cal.slope) <= objective(*best) + 1e-9
    np.testing.assert_allclose([cal.intercept, cal.slope], best, atol=0.011)


@pytest.mark.parametrize("slope,intercept", [(1.0, 0.0), (0.5, 0.0), (0.5, -1.0), (2.0, 0.5)])
def test_the_fit_recovers_the_miscalibration_that_made_the_labels(slope, intercept):
    """Calibrated forecasts give the identity; forecasts twice as sure as the labels give slope 0.5."""
    p, y = _labels(np.random.default_rng(2), 40_000, slope, intercept)
    cal = fit_platt(p, y)
    assert abs(cal.slope - slope) < 0.05 * slope and abs(cal.intercept - intercept) < 0.06


def test_the_map_makes_overconfident_forecasts_calibrated():
    rng = np.random.default_rng(3)
    p, y = _labels(rng, 20_000, 0.4)
    q, yq = _labels(rng, 20_000, 0.4)
    cal = fit_platt(p, y)
    bins = np.minimum((q * 10).astype(int), 9)

    def gap(f):
        return sum(abs(f[bins == b].sum() - yq[bins == b].sum()) for b in range(10)) / len(q)

    assert gap(apply_platt(cal, q)) < 0.015 < gap(q)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(1e-12, 1 - 1e-12), min_size=2, max_size=30),
       st.floats(-5, 5), st.floats(0.01, 10))
def test_the_map_is_increasing_so_no_ranking_changes(p, a, b):
    p = np.asarray(p)
    q = apply_platt(PlattMap(a, b, 10, 3), p)
    assert np.all((q >= 0) & (q <= 1))
    order = np.argsort(p, kind="stable")
    assert np.all(np.diff(q[order]) >= 0)
    strictly = np.diff(p[order]) > 0
    assert np.all(np.diff(_logit(np.clip(q[order], 1e-300, 1 - 1e-16)))[strictly] >= 0)


def test_the_identity_changes_nothing_and_no_data_fits_the_identity():
    p = np.array([0.0, 1e-30, 0.3, 1.0])
    np.testing.assert_array_equal(apply_platt(IDENTITY, p), p)
    assert fit_platt(np.zeros(0), np.zeros(0, bool)) == IDENTITY
    assert apply_platt(PlattMap(0.0, 1.0, 5, 2), np.array([1.0]))[0] < 1.0   # a fitted map clips saturated 1s


def test_saturated_forecasts_stay_finite_and_separable_labels_need_the_prior():
    p = np.array([0.0, 0.0, 1.0, 1.0, 0.2, 0.9])
    y = np.array([0, 0, 1, 1, 0, 1], bool)
    cal = fit_platt(p, y)
    assert np.isfinite([cal.intercept, cal.slope]).all() and cal.slope > 0
    with pytest.raises(ValueError, match="same label"):
        fit_platt(np.array([0.2, 0.7]), np.array([1, 1]), prior_precision=0)


@pytest.mark.parametrize("p,y,kw,match", [
    (np.zeros((2, 2)), np.zeros((2, 2)), {}, "1-D arrays"),
    (np.zeros(3), np.zeros(2), {}, "one length"),
    (np.array([0.2, 1.5]), np.array([0, 1]), {}, r"in \[0, 1\]"),
    (np.array([0.2, np.nan]), np.array([0, 1]), {}, "finite"),
    (np.array([0.2, 0.4]), np.array([0, 2]), {}, "0/1 or bool"),
    (np.array([0.2, 0.4]), np.array([0, 1]), {"eps": 0.0}, "eps"),
    (np.array([0.2, 0.4]), np.array([0, 1]), {"prior_precision": -1.0}, "prior_precision"),
])
def test_bad_input_is_refused_with_the_field_named(p, y, kw, match):
    with pytest.raises(ValueError, match=match):
        fit_platt(p, y, **kw)


def test_labels_that_run_against_the_forecasts_are_refused():
    """A decreasing map would reverse every ranking: refused, not fitted."""
    p, y = _labels(np.random.default_rng(4), 2000, -1.0)
    with pytest.raises(ValueError, match="slope"):
        fit_platt(p, y)


def test_the_file_round_trips_and_damaged_files_name_the_problem(tmp_path):
    cal = PlattMap(-0.7, 0.47, 403, 146)
    path = save_calibration(tmp_path / "c.json", cal, provenance={"data": "x.npz"})
    back, prov = load_calibration(path)
    assert back == cal and prov == {"data": "x.npz"}
    doc = json.loads(path.read_text())
    assert doc["schema"] == CALIBRATION_SCHEMA and doc["schema_version"] == 1 and doc["kind"] == "platt"
    bad = tmp_path / "bad.json"
    for change, match in ((lambda d: d.update(kind="isotonic"), "kind"), (lambda d: d.update(slope=-1.0), "slope > 0"),
                          (lambda d: d.update(pairs="many"), "'pairs' must be an integer"),
                          (lambda d: d.update(positives=500), "positives"), (lambda d: d.pop("intercept"), "intercept"),
                          (lambda d: d.update(schema_version=2), "schema_version"),
                          (lambda d: d.update(schema="hhmm_fi.params"), "expected a 'hhmm_fi.calibration' file")):
        d = json.loads(path.read_text())
        change(d)
        bad.write_text(json.dumps(d))
        with pytest.raises(FileFormatError, match=match):
            load_calibration(bad)
    bad.write_text("")
    with pytest.raises(FileFormatError, match="empty"):
        load_calibration(bad)
    bad.write_text(path.read_text()[:40])
    with pytest.raises(FileFormatError, match="not valid JSON"):
        load_calibration(bad)
    with pytest.raises(ValueError, match="slope > 0"):
        save_calibration(tmp_path / "n.json", PlattMap(0.0, 0.0, 1, 0))
    assert not (tmp_path / "n.json").exists()
