"""Exact McNemar and the repeat summary against independent oracles (brute force, scipy)."""

import itertools

import numpy as np
import pytest

from experiments.paired_tests import compare_repeats, mcnemar_exact


def _brute_p(b, c):
    # two-sided exact test: total probability of all splits of the n discordant items at least as unlikely
    n = b + c
    probs = {}
    for bits in itertools.product((0, 1), repeat=n):
        k = sum(bits)
        probs[k] = probs.get(k, 0) + 0.5 ** n
    obs = probs[b]
    return min(1.0, sum(p for p in probs.values() if p <= obs + 1e-15))


def _pair(b, c, both=3, neither=2):
    a = [True] * b + [False] * c + [True] * both + [False] * neither
    o = [False] * b + [True] * c + [True] * both + [False] * neither
    return np.asarray(a), np.asarray(o)


@pytest.mark.parametrize("b, c", [(0, 0), (0, 5), (5, 0), (3, 4), (1, 9), (7, 2), (6, 6)])
def test_mcnemar_matches_brute_force(b, c):
    t = mcnemar_exact(*_pair(b, c))
    assert (t["a_only"], t["b_only"]) == (b, c)
    assert t["p"] == pytest.approx(_brute_p(b, c), abs=1e-12)


def test_mcnemar_matches_scipy_binomtest():
    stats = pytest.importorskip("scipy.stats")
    for b, c in [(2, 18), (10, 25), (30, 31), (0, 40)]:
        assert mcnemar_exact(*_pair(b, c))["p"] == pytest.approx(stats.binomtest(b, b + c, 0.5).pvalue, rel=1e-9)
    assert mcnemar_exact(*_pair(0, 5))["p"] == pytest.approx(2 / 32)


def test_mcnemar_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="correct_a"):
        mcnemar_exact([True, False], [True])


def test_compare_repeats():
    a = np.array([[1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 0, 0]], bool)
    b = np.array([[1, 0, 0, 0], [1, 1, 0, 0], [1, 1, 0, 0]], bool)
    r = compare_repeats(a, b)
    assert (r["wins"], r["ties"], r["losses"]) == (1, 1, 1)
    assert r["diff_mean"] == pytest.approx(np.mean([0.5, -0.25, 0.0]))
    assert r["diff_sd"] == pytest.approx(np.std([0.5, -0.25, 0.0], ddof=1))
    assert [t["p"] for t in r["per_repeat"]] == [0.5, 1.0, 1.0]
    assert r["a_better_p05"] == r["b_better_p05"] == 0 and r["p_median"] == 1.0
    strong = compare_repeats(np.ones((2, 20), bool), np.zeros((2, 20), bool))
    assert strong["a_better_p05"] == 2 and strong["b_better_p05"] == 0
