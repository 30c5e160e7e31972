"""Metrics of experiments/metrics.py against hand-computed cases and properties."""

import csv
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from experiments import metrics as m

NAN = np.nan

# Four cases, three models.  Hand-computed below.
#   case 0: top = model 0 (true)                       -> top-1 hit
#   case 1: model 2 not a candidate; top = 0 (false), 2nd = 1 (true)
#   case 2: truth {0, 1}; top = 2 (false), 2nd = 0 (true)
#   case 3: no true cause (reported separately)
SCORES = np.array([
    [0.9, 0.2, 0.1],
    [0.6, 0.3, NAN],
    [0.6, 0.5, 0.8],
    [0.7, 0.4, 0.2],
])
CANDIDATES = np.array([
    [1, 1, 1],
    [1, 1, 0],
    [1, 1, 1],
    [1, 1, 1],
], dtype=bool)
TRUTH = np.array([
    [1, 0, 0],
    [0, 1, 0],
    [1, 1, 0],
    [0, 0, 0],
], dtype=bool)
TYPES = np.array(["arm", "gripper", "camera"])


def test_top1_and_topk_by_hand():
    top1 = m.topk_accuracy(SCORES, CANDIDATES, TRUTH, 1)
    assert top1["n_evaluable"] == 3
    assert top1["hits"] == 1
    assert top1["accuracy"] == pytest.approx(1 / 3)
    assert top1["n_no_true_cause"] == 1
    assert top1["n_no_candidates"] == 0
    assert top1["n_cases"] == 4
    top2 = m.topk_accuracy(SCORES, CANDIDATES, TRUTH, 2)
    assert top2["accuracy"] == pytest.approx(1.0)
    lo, hi = m.wilson_interval(1, 3)
    assert (top1["ci_low"], top1["ci_high"]) == pytest.approx((lo, hi))
    np.testing.assert_allclose(m.topk_hits(SCORES, CANDIDATES, TRUTH, 1), [1, 0, 0, 0])


def test_truth_outside_candidates_is_counted_not_credited():
    truth = TRUTH.copy()
    truth[1] = [0, 0, 1]  # the only true fault is not a candidate
    result = m.topk_accuracy(SCORES, CANDIDATES, truth, 1)
    assert result["n_true_outside_candidates"] == 1
    assert result["n_no_true_cause"] == 2
    assert result["n_evaluable"] == 2


def test_ties_follow_the_policy():
    scores = np.array([[0.5, 0.5, 0.1]])
    truth = np.array([[1, 0, 0]], dtype=bool)
    cand = np.ones_like(truth)
    assert m.topk_hits(scores, cand, truth, 1, "expected")[0] == pytest.approx(0.5)
    assert m.topk_hits(scores, cand, truth, 1, "optimistic")[0] == 1.0
    assert m.topk_hits(scores, cand, truth, 1, "pessimistic")[0] == 0.0
    assert m.topk_hits(scores, cand, truth, 2, "expected")[0] == 1.0
    # three tied, one true, two places: 1 - C(2,2)/C(3,2) = 2/3
    three = np.array([[0.4, 0.4, 0.4]])
    assert m.topk_hits(three, cand, truth, 2)[0] == pytest.approx(2 / 3)
    assert m.topk_hits(three, cand, truth, 2, "pessimistic")[0] == 0.0
    # k larger than the number of candidates: every candidate is in the top k
    assert m.topk_hits(three, cand, truth, 5)[0] == 1.0


def test_set_precision_recall_f1_by_hand():
    predicted = m.threshold_isolated_set(SCORES, CANDIDATES, 0.55)  # 0.5 itself would be isolated (>=)
    np.testing.assert_array_equal(predicted, [[1, 0, 0], [1, 0, 0], [1, 0, 1], [1, 0, 0]])
    result = m.set_precision_recall_f1(predicted, TRUTH, CANDIDATES, TYPES)
    micro = result["micro"]
    assert (micro["tp"], micro["fp"], micro["fn"]) == (2, 3, 2)
    assert micro["precision"] == pytest.approx(2 / 5)
    assert micro["recall"] == pytest.approx(2 / 4)
    assert micro["f1"] == pytest.approx(4 / 9)
    # per case P: 1, 0, 1/2, 0; R: 1, 0, 1/2, 0 (empty truth, non-empty prediction)
    assert result["macro_case"]["precision"] == pytest.approx(0.375)
    assert result["macro_case"]["recall"] == pytest.approx(0.375)
    assert result["macro_case"]["f1"] == pytest.approx(0.375)
    assert result["exact_match"] == pytest.approx(0.25)
    arm = result["by_fault_type"]["arm"]  # model 0: tp in cases 0, 2; fp in 1, 3
    assert (arm["tp"], arm["fp"], arm["fn"]) == (2, 2, 0)
    gripper = result["by_fault_type"]["gripper"]
    assert (gripper["tp"], gripper["fp"], gripper["fn"]) == (0, 0, 2)
    assert math.isnan(gripper["precision"]) and gripper["recall"] == 0.0
    # macro over types: P mean(0.5, 0) [gripper undefined], R mean(1, 0) [camera undefined]
    assert result["macro_type"]["precision"] == pytest.approx(0.25)
    assert result["macro_type"]["recall"] == pytest.approx(0.5)


def test_empty_prediction_and_empty_truth_is_a_perfect_case():
    none = np.zeros((1, 3), dtype=bool)
    per_case = m.set_precision_recall_f1(none, none)["macro_case"]
    assert per_case == {"precision": 1.0, "recall": 1.0, "f1": 1.0}
    missed = m.set_precision_recall_f1(none, np.array([[1, 0, 0]], dtype=bool))
    assert missed["macro_case"]["f1"] == 0.0
    assert math.isnan(missed["micro"]["precision"])


def test_ece_by_hand():
    scores = np.array([[0.15], [0.25], [0.85], [0.95]])
    truth = np.array([[0], [1], [1], [1]], dtype=bool)
    cand = np.ones_like(truth)
    # two bins: [0, .5): conf .2, freq .5; [.5, 1]: conf .9, freq 1 -> .5*.3 + .5*.1
    bins = m.reliability_bins(scores, truth, cand, n_bins=2)
    assert bins["ece"] == pytest.approx(0.2)
    np.testing.assert_allclose(bins["mean_confidence"], [0.2, 0.9])
    np.testing.assert_allclose(bins["fraction_positive"], [0.5, 1.0])
    np.testing.assert_array_equal(bins["count"], [2, 2])
    assert bins["mce"] == pytest.approx(0.3)
    # ten bins, one forecast each: (.15 + .75 + .15 + .05) / 4
    assert m.expected_calibration_error(scores, truth, cand, n_bins=10) == pytest.approx(0.275)
    assert bins["brier"] == pytest.approx((0.15**2 + 0.75**2 + 0.15**2 + 0.05**2) / 4)


def test_probability_one_falls_in_the_last_bin():
    bins = m.reliability_bins(np.array([[1.0, 0.0]]), np.array([[1, 0]], dtype=bool), n_bins=4)
    np.testing.assert_array_equal(bins["count"], [1, 0, 0, 1])
    assert bins["ece"] == 0.0


def test_calibration_rejects_non_probabilities():
    with pytest.raises(ValueError):
        m.reliability_bins(np.array([[2.0]]), np.array([[True]]))
    result = m.evaluate_method(np.array([[3.0, 1.0]]), np.ones((1, 2), bool),
                               np.array([[1, 0]], bool), n_bootstrap=10)
    assert result["calibration"] is None and result["topk"]["top-1"]["accuracy"] == 1.0


def test_nan_candidate_score_is_an_error():
    with pytest.raises(ValueError, match="NaN"):
        m.topk_accuracy(np.array([[NAN, 0.2]]), np.ones((1, 2), bool), np.array([[1, 0]], bool))


def test_masked_scores_mark_non_candidates():
    scores = np.ma.masked_array([[0.2, 0.9]], mask=[[False, True]])
    values, cand = m.prepare_scores(scores)
    np.testing.assert_array_equal(cand, [[True, False]])
    assert math.isnan(values[0, 1])


def test_wilson_interval_known_values():
    lo, hi = m.wilson_interval(8, 10, 0.95)
    assert (round(lo, 3), round(hi, 3)) == (0.490, 0.943)
    z = 1.959963984540054
    p, n = 0.3, 50
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert m.wilson_interval(15, 50) == pytest.approx((centre - half, centre + half))
    assert m.wilson_interval(0, 10)[0] == pytest.approx(0.0, abs=1e-12)
    assert m.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert all(math.isnan(v) for v in m.wilson_interval(0, 0))


def test_bootstrap_is_reproducible_and_brackets_the_estimate():
    rng = np.random.default_rng(1)
    truth = rng.random((60, 4)) < 0.3
    pred = truth ^ (rng.random((60, 4)) < 0.2)
    a = m.bootstrap_f1_interval(pred, truth, n_resamples=200, seed=7)
    b = m.bootstrap_f1_interval(pred, truth, n_resamples=200, seed=7)
    c = m.bootstrap_f1_interval(pred, truth, n_resamples=200, seed=8)
    assert a == b and a != c
    assert a["low"] <= a["estimate"] <= a["high"]
    assert a["estimate"] == pytest.approx(m.set_precision_recall_f1(pred, truth)["micro"]["f1"])
    scores = np.clip(truth * 0.7 + rng.random((60, 4)) * 0.3, 0, 1)
    ece = m.bootstrap_ece_interval(scores, truth, n_resamples=200, seed=3)
    assert ece["estimate"] == pytest.approx(m.expected_calibration_error(scores, truth))
    assert ece["low"] <= ece["estimate"] <= ece["high"]


def test_threshold_curve_ends():
    curve = m.threshold_curve(SCORES, CANDIDATES, TRUTH, thetas=[0.55, 1.0])
    assert curve["accuracy"][0] == pytest.approx(0.25)
    assert curve["f1"][0] == pytest.approx(4 / 9)
    # nothing isolated at theta = 1: only the no-cause case is right
    assert curve["accuracy"][1] == pytest.approx(0.25)
    assert curve["hit_rate"][1] == 0.0 and curve["false_alarm_rate"][1] == 0.0
    assert curve["false_alarm_rate"][0] == 1.0
    assert curve["mean_set_size"][1] == 0.0


def test_a_score_equal_to_theta_is_isolated_everywhere():
    """theta is the paper's ``p >= theta`` (as hhmm_jax.isolation.rank_candidates) in every metric."""
    scores = np.array([[0.5, 0.2], [0.4, 0.1]])
    cand = np.ones((2, 2), bool)
    truth = np.array([[1, 0], [0, 0]], bool)
    np.testing.assert_array_equal(m.threshold_isolated_set(scores, cand, 0.5), [[1, 0], [0, 0]])
    curve = m.threshold_curve(scores, cand, truth, thetas=[0.0, 0.5])
    assert curve["mean_set_size"][0] == 2.0                    # p >= 0: every candidate
    assert curve["hit_rate"][1] == 1.0 and curve["accuracy"][1] == 1.0
    assert m.no_cause_summary(scores, cand, truth, 0.4)["n_false_alarms"] == 1
    conf = m.confusion_matrix(scores, cand, truth, np.array(["arm", "gripper"]), theta=0.5)
    assert conf["matrix"][conf["labels"].index("arm"), conf["labels"].index("arm")] == 1
    probs = np.array([[[0.2], [0.5], [0.9]]])                 # reaches 0.5 exactly at step 1
    np.testing.assert_array_equal(m.first_crossing_step(probs, np.array([[0]]), 0.5), [[1]])
    block = m.evaluate_method(scores, cand, truth, theta=0.5, n_bootstrap=0)
    assert block["threshold_set"]["micro"]["tp"] == 1


def test_order_by_score_sorts_candidates_first_stably():
    order = m.order_by_score(np.array([[0.2, 0.9, 0.2, 0.5]]), np.array([[1, 1, 1, 0]], bool))
    np.testing.assert_array_equal(order, [[1, 0, 2, 3]])


def test_first_crossing_and_delay_by_hand():
    probs = np.zeros((2, 5, 2))
    probs[0, :, 0] = [0.9, 0.1, 0.2, 0.8, 0.95]  # crosses .7 at 0, but onset is 1 -> 3
    probs[0, :, 1] = [0.0, 0.0, 0.0, 0.0, 0.0]  # never
    probs[1, :, 0] = [0.0, 0.6, 0.75, 0.9, 0.9]  # onset 0 -> 2
    onset = np.array([[1, 2], [0, -1]])
    steps = m.first_crossing_step(probs, onset, 0.7)
    np.testing.assert_array_equal(steps, [[3, -1], [2, -1]])
    valid = np.ones((2, 5), bool)
    valid[1, 2] = False
    np.testing.assert_array_equal(m.first_crossing_step(probs, onset, 0.7, valid), [[3, -1], [3, -1]])
    truth = np.array([[1, 1], [1, 0]], bool)
    summary = m.isolation_delay_summary(onset, steps, truth)
    assert (summary["n_faults"], summary["n_isolated"], summary["n_never"]) == (3, 2, 1)
    assert summary["median"] == pytest.approx(2.0)
    assert (summary["q25"], summary["q75"]) == pytest.approx((2.0, 2.0))
    np.testing.assert_array_equal(np.sort(summary["delays"]), [2.0, 2.0])


def test_confusion_matrix_by_hand():
    result = m.confusion_matrix(SCORES, CANDIDATES, TRUTH, TYPES)
    labels = result["labels"]
    assert labels == ["arm", "camera", "gripper", "none"]
    mat = result["matrix"]
    idx = {lab: i for i, lab in enumerate(labels)}
    # case 0 arm->arm; case 1 gripper->arm; case 2: highest true cause is 0 (arm) -> camera;
    # case 3 none->arm
    expected = np.zeros((4, 4), int)
    expected[idx["arm"], idx["arm"]] = 1
    expected[idx["gripper"], idx["arm"]] = 1
    expected[idx["arm"], idx["camera"]] = 1
    expected[idx["none"], idx["arm"]] = 1
    np.testing.assert_array_equal(mat, expected)
    # the row is the type of the *highest-scoring* true cause, not the first one
    two = m.confusion_matrix(np.array([[0.2, 0.6, 0.9]]), np.ones((1, 3), bool),
                             np.array([[1, 1, 0]], bool), TYPES)
    assert two["matrix"][idx["gripper"], idx["camera"]] == 1
    thresholded = m.confusion_matrix(SCORES, CANDIDATES, TRUTH, TYPES, theta=0.65)
    # case 1 (top .6) and case 2 (.8 > .65 stays) -> case 1 predicted none
    assert thresholded["matrix"][idx["gripper"], idx["none"]] == 1
    assert thresholded["matrix"].sum() == 4


def test_by_fault_type_and_no_cause():
    by_type = m.topk_accuracy_by_fault_type(SCORES, CANDIDATES, TRUTH, TYPES, 1)
    assert set(by_type) == {"arm", "gripper", "none"}
    assert by_type["arm"]["n_evaluable"] == 2 and by_type["arm"]["accuracy"] == pytest.approx(0.5)
    assert by_type["gripper"]["n_evaluable"] == 2 and by_type["gripper"]["accuracy"] == 0.0
    assert by_type["none"]["n_cases"] == 1 and by_type["none"]["n_evaluable"] == 0
    assert m.no_cause_summary(SCORES, CANDIDATES, TRUTH, 0.5)["n_false_alarms"] == 1
    assert m.no_cause_summary(SCORES, CANDIDATES, TRUTH, 0.75)["n_false_alarms"] == 0


def test_evaluate_method_is_json_serialisable_and_csv_round_trips(tmp_path):
    onset = np.where(TRUTH, 0, -1)
    iso = np.where(TRUTH, 2, -1)
    result = m.evaluate_method(SCORES, CANDIDATES, TRUTH, fault_type=TYPES, predicted_set=TRUTH,
                               onset_step=onset, isolation_step=iso, n_bootstrap=50, ks=(1, 2), theta=0.55)
    text = json.dumps(m.to_jsonable(result), allow_nan=False)
    back = json.loads(text)
    assert back["topk"]["top-1"]["accuracy"] == pytest.approx(1 / 3)
    assert back["predicted_set"]["micro"]["f1"] == 1.0
    assert back["isolation_delay"]["median"] == 2.0
    assert back["threshold_set"]["by_fault_type"]["gripper"]["precision"] is None
    records = m.case_records(SCORES, CANDIDATES, TRUTH, method="paper", theta=0.55,
                             model_names=["a", "b", "c"], fault_type=TYPES)
    path = m.write_csv(tmp_path / "cases.csv", records)
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 4
    assert rows[2]["isolated"] == "a;c" and rows[2]["true_causes"] == "a;b"
    assert rows[3]["top1_hit"] == "" and rows[0]["top1_hit"] == "1.0"
    assert rows[1]["top_model"] == "a" and rows[1]["method"] == "paper"


def test_to_jsonable_types():
    value = {1: np.float32(0.5), "a": np.array([1.0, np.nan]), "b": (np.int64(3), {2, 1}),
             "c": float("inf"), "d": np.bool_(True)}
    assert m.to_jsonable(value) == {"1": 0.5, "a": [1.0, None], "b": [3, [1, 2]], "c": None, "d": True}
    with pytest.raises(TypeError):
        m.to_jsonable(object())


# ---------------------------------------------------------------- properties


@st.composite
def cases(draw, max_n=12, max_m=5):
    n = draw(st.integers(1, max_n))
    M = draw(st.integers(1, max_m))
    # coarse grid of scores so that ties actually occur
    scores = draw(hnp.arrays(np.float64, (n, M), elements=st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.7, 1.0])))
    cand = draw(hnp.arrays(np.bool_, (n, M)))
    truth = draw(hnp.arrays(np.bool_, (n, M)))
    return scores, cand, truth


SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(cases(), st.integers(1, 4), st.sampled_from(m.TIE_POLICIES))
def test_accuracies_lie_in_unit_interval(data, k, policy):
    scores, cand, truth = data
    result = m.topk_accuracy(scores, cand, truth, k, tie_policy=policy)
    assert result["n_evaluable"] + result["n_no_true_cause"] + result["n_no_candidates"] == result["n_cases"]
    if result["n_evaluable"]:
        assert 0.0 <= result["accuracy"] <= 1.0
        assert result["ci_low"] <= result["accuracy"] <= result["ci_high"] + 1e-12
    curve = m.threshold_curve(scores, cand, truth, thetas=[0.0, 0.5, 1.0])
    for key in ("accuracy", "hit_rate", "precision", "recall", "f1", "false_alarm_rate"):
        finite = curve[key][np.isfinite(curve[key])]
        assert np.all((finite >= 0) & (finite <= 1))


@SETTINGS
@given(cases(), st.integers(1, 4))
def test_tie_policies_are_ordered_and_topk_is_monotone(data, k):
    scores, cand, truth = data
    pess, exp, opt = (m.topk_hits(scores, cand, truth, k, p) for p in ("pessimistic", "expected", "optimistic"))
    assert np.all(pess <= exp + 1e-12) and np.all(exp <= opt + 1e-12)
    assert np.all(m.topk_hits(scores, cand, truth, k) <= m.topk_hits(scores, cand, truth, k + 1) + 1e-12)


@SETTINGS
@given(hnp.arrays(np.bool_, st.tuples(st.integers(1, 10), st.integers(1, 5))))
def test_perfect_scores_give_accuracy_one_and_zero_ece(truth):
    cand = np.ones_like(truth)
    scores = truth.astype(np.float64)
    result = m.topk_accuracy(scores, cand, truth, 1)
    if result["n_evaluable"]:
        assert result["accuracy"] == 1.0
    assert m.expected_calibration_error(scores, truth, cand) == 0.0
    prf = m.set_precision_recall_f1(m.threshold_isolated_set(scores, cand, 0.5), truth, cand)
    assert prf["exact_match"] == 1.0 and prf["macro_case"]["f1"] == 1.0


@SETTINGS
@given(cases(), st.randoms(use_true_random=False))
def test_permuting_cases_changes_no_metric(data, rnd):
    scores, cand, truth = data
    perm = np.array(rnd.sample(range(scores.shape[0]), scores.shape[0]))
    types = np.array(["t%d" % (j % 2) for j in range(scores.shape[1])])

    def summary(s, c, t):
        pred = m.threshold_isolated_set(s, c, 0.4)
        return (
            [m.topk_accuracy(s, c, t, k)["accuracy"] for k in (1, 2)],
            m.set_precision_recall_f1(pred, t, c, types)["micro"],
            m.set_precision_recall_f1(pred, t, c)["macro_case"],
            m.reliability_bins(s, t, c)["ece"],
            m.confusion_matrix(s, c, t, types)["matrix"].tolist(),
        )

    assert _rounded(summary(scores, cand, truth)) == _rounded(summary(scores[perm], cand[perm], truth[perm]))


def _rounded(value):
    """JSON-ready value with floats rounded (sums in another order differ in the last bits)."""
    value = m.to_jsonable(value)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return round(value, 10) if isinstance(value, float) else value


@SETTINGS
@given(cases(), st.randoms(use_true_random=False), st.integers(1, 3))
def test_permuting_models_keeps_expected_topk(data, rnd, k):
    scores, cand, truth = data
    perm = np.array(rnd.sample(range(scores.shape[1]), scores.shape[1]))
    np.testing.assert_allclose(m.topk_hits(scores, cand, truth, k),
                               m.topk_hits(scores[:, perm], cand[:, perm], truth[:, perm], k))


@SETTINGS
@given(st.integers(0, 200), st.integers(1, 200), st.sampled_from([0.8, 0.9, 0.95, 0.99]))
def test_wilson_interval_contains_the_proportion(successes, n, confidence):
    successes = min(successes, n)
    lo, hi = m.wilson_interval(successes, n, confidence)
    assert 0.0 <= lo <= successes / n + 1e-12 <= hi + 2e-12 <= 1.0 + 2e-12
    wider = m.wilson_interval(successes, n, min(confidence + 0.005, 0.995))
    assert wider[0] <= lo + 1e-12 and wider[1] >= hi - 1e-12


# --------------------------------------------------------------------------
# Paired bootstrap of a top-1 difference
# --------------------------------------------------------------------------


def _paired_oracle(x, y, n_resamples, confidence, seed):
    """The percentile bootstrap of mean(x - y), written out in NumPy."""
    d = np.asarray(x, float) - np.asarray(y, float)
    rng = np.random.default_rng(seed)
    reps = np.array([d[rng.integers(0, d.size, size=d.size)].mean() for _ in range(n_resamples)])
    alpha = (1 - confidence) / 2
    return d.mean(), *np.quantile(reps, [alpha, 1 - alpha])


def test_paired_bootstrap_matches_the_numpy_oracle():
    rng = np.random.default_rng(3)
    x, y = rng.random(37) < 0.8, rng.random(37) < 0.6
    got = m.paired_bootstrap(x, y, n_resamples=300, seed=11)
    assert (got["difference"], got["low"], got["high"]) == pytest.approx(_paired_oracle(x, y, 300, 0.95, 11))
    assert got["n_cases"] == 37 and got["n_resamples"] == 300 and got["seed"] == 11
    assert m.paired_bootstrap(x, y, n_resamples=300, seed=11) == got              # seeded


def test_paired_bootstrap_agrees_with_the_normal_approximation():
    """For many cases the percentile interval is close to mean +- z sd(d) / sqrt(n)."""
    rng = np.random.default_rng(0)
    x = (rng.random(2000) < 0.85).astype(float)
    y = np.where(rng.random(2000) < 0.7, x, 1 - x)                      # correlated with x
    got = m.paired_bootstrap(x, y, n_resamples=2000, seed=0)
    d = x - y
    half = 1.959964 * d.std(ddof=1) / math.sqrt(d.size)
    assert got["low"] == pytest.approx(d.mean() - half, abs=0.006)
    assert got["high"] == pytest.approx(d.mean() + half, abs=0.006)


def test_paired_bootstrap_edge_cases():
    same = np.array([1.0, 0.0, 1.0, 0.5])
    got = m.paired_bootstrap(same, same, n_resamples=50)
    assert (got["difference"], got["low"], got["high"]) == (0.0, 0.0, 0.0)
    ones, zeros = np.ones(5), np.zeros(5)
    got = m.paired_bootstrap(ones, zeros, n_resamples=50)
    assert (got["difference"], got["low"], got["high"]) == (1.0, 1.0, 1.0)
    empty = m.paired_bootstrap([], [], n_resamples=50)
    assert all(math.isnan(empty[k]) for k in ("difference", "low", "high")) and empty["n_cases"] == 0
    with pytest.raises(ValueError, match="same cases"):
        m.paired_bootstrap(ones, np.ones(4))
    with pytest.raises(ValueError, match="finite"):
        m.paired_bootstrap([1.0, np.nan], [0.0, 0.0])


def test_paired_top1_difference_uses_the_cases_evaluable_for_both():
    # method B ranks every model; method A only models 0 and 1 (so case 1, whose cause is model 2,
    # is evaluable for B alone and left out)
    truth = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0], [0, 0, 0]], bool)
    cand_a = np.array([[1, 1, 0]] * 4, bool)
    cand_b = np.ones((4, 3), bool)
    scores_a = np.array([[0.9, 0.1, 0], [0.5, 0.4, 0], [0.2, 0.7, 0], [0.3, 0.3, 0]])
    scores_b = np.array([[0.1, 0.8, 0.2], [0.1, 0.1, 0.9], [0.3, 0.9, 0.1], [0.3, 0.3, 0.3]])
    got = m.paired_top1_difference(scores_a, cand_a, scores_b, cand_b, truth, n_resamples=100, seed=1)
    assert got["n_cases"] == 2                                           # cases 0 and 2
    assert (got["top1_a"], got["top1_b"]) == (1.0, 0.5)
    assert got["difference"] == pytest.approx(0.5)
    hits_a, hits_b = np.array([1.0, 1.0]), np.array([0.0, 1.0])
    assert (got["low"], got["high"]) == pytest.approx(_paired_oracle(hits_a, hits_b, 100, 0.95, 1)[1:])


def test_summary_rows_are_the_documented_schema_and_feed_summary_table():
    res = {"exact": m.evaluate_method(SCORES, CANDIDATES, TRUTH, n_bootstrap=10)}
    row, = m.summary_rows(res, {"exact": "exact, EM"})
    assert tuple(row) == m.SUMMARY_FIELDS
    top1 = res["exact"]["topk"]["top-1"]
    assert row["description"] == "exact, EM" and row["cases"] == 3
    assert row["top1"] == top1["accuracy"] and row["top1_ci"] == [top1["ci_low"], top1["ci_high"]]
    assert row["top2"] == res["exact"]["topk"]["top-2"]["accuracy"]
    assert row["f1_micro"] == res["exact"]["threshold_set"]["micro"]["f1"]
    assert row["ece"] == res["exact"]["calibration"]["ece"]
    table, = m.summary_table(res)
    assert (table["n_evaluable"], table["top-1"], table["F1 micro (theta)"], table["ECE"]) == (
        row["cases"], row["top1"], row["f1_micro"], row["ece"])


def test_case_records_name_models_per_case():
    names = np.array([["vision(A)", "gripper", "x"]] * 2 + [["vision(B)", "gripper", "x"]] * 2)
    records = m.case_records(SCORES, CANDIDATES, TRUTH, method="exact", model_names=names,
                             extra={"seed": 7})
    assert records[0]["seed"] == 7 and next(iter(records[0])) == "seed"
    assert records[2]["true_causes"] == "vision(B);gripper" and records[0]["top_model"] == "vision(A)"
    with pytest.raises(ValueError, match="model_names"):
        m.case_records(SCORES, CANDIDATES, TRUTH, method="exact", model_names=["a"])
