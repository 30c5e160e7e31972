"""The UCI study's baselines on synthetic traces: summary features against NumPy, and each classifier
learns a separable problem from its training fold."""

import numpy as np
import pytest

from experiments import uci_baselines as ub


def test_summary_features_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.integers(-30, 30, size=(4, 15, 6))
    f = ub.summary_features(x)
    assert f.shape == (4, 30)
    for n in range(4):
        for c in range(6):
            s = x[n, :, c].astype(float)
            want = [s.mean(), s.std(), s.min(), s.max(), np.polyfit(np.arange(15), s, 1)[0]]
            np.testing.assert_allclose(f[n, 5 * c:5 * c + 5], want, atol=1e-9)


def _toy(n, rng):
    # class "up" drifts upward on Fx, "flat" does not, "neg" sits low on Tz
    y = np.asarray(["up", "flat", "neg"] * n)
    x = rng.normal(0, 1, size=(len(y), 15, 6))
    x[y == "up", :, 0] += np.linspace(0, 8, 15)
    x[y == "neg", :, 5] -= 6
    return x, y


@pytest.mark.parametrize("name", [n for n in ub.BASELINES if n != "majority"])
def test_baseline_learns_a_separable_problem(name):
    rng = np.random.default_rng(1)
    (xtr, ytr), (xte, yte) = _toy(8, rng), _toy(5, rng)
    opts = ub.BaselineOptions(n_estimators=10, gaussian_states=2)
    pred = ub.run_baselines(xtr, ytr, xte, opts, seed=0, names=[name])[name]
    assert pred.shape == (15,) and np.mean(pred == yte) >= 0.8


def test_majority_and_unknown_name():
    x = np.zeros((5, 15, 6))
    y = np.asarray(["a", "b", "b", "c", "b"])
    assert list(ub.majority(x, y, x[:2], ub.BaselineOptions(), 0)) == ["b", "b"]
    with pytest.raises(ValueError, match="unknown"):
        ub.run_baselines(x, y, x, ub.BaselineOptions(), 0, names=["svm"])


def test_random_forest_is_seeded():
    rng = np.random.default_rng(2)
    (xtr, ytr), (xte, _) = _toy(6, rng), _toy(6, rng)
    opts = ub.BaselineOptions(n_estimators=5)
    a, b = (ub.random_forest(xtr, ytr, xte, opts, seed=3) for _ in range(2))
    np.testing.assert_array_equal(a, b)
