"""The baselines and the headline (issue 16): supervised classifiers on symptom features, tie counting,
``isolate`` led by the failure-conditioned posterior, the true-parameter row and CPT errors of a
model-source run, the paired comparisons in the report."""

import json

import jax
import numpy as np
import pytest

from experiments import methods
from experiments import metrics as M
from experiments import pipeline as P
from experiments.methods import METHODS, Labelled, evaluation_cases, symptom_feature_names, symptom_features
from hhmm_jax.params import HHMMParams, default_params, save_params
from hhmm_jax.sampling import sample
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Traces, save_traces

SPEC = paper_spec()


def _traces(seed, n, params=None):
    tr = sample(jax.random.key(seed), SPEC, P.model_truth_params(SPEC) if params is None else params, n,
                max_objects=2)
    return Traces(type(tr.batch)(*map(np.asarray, tr.batch)), type(tr.labels)(*map(np.asarray, tr.labels)),
                  {k: np.asarray(v) for k, v in tr.extras.items()})


@pytest.fixture(scope="module")
def fleets():
    return _traces(1, 48), _traces(2, 24)


# ---- supervised baselines --------------------------------------------------------------------------

def _loop_features(traces, cases, spec):
    """An independent oracle of symptom_features: plain loops over cases, models, channels and steps."""
    b = traces.batch
    sym, step_action, step_mask = (np.asarray(x) for x in (b.symbols, b.step_action, b.step_mask))
    n_sym = np.asarray(spec.n_symbols_table())
    F, C, A = len(spec.failure_types), spec.n_channels, len(spec.action_types)
    T, M_ = sym.shape[1], sym.shape[2]
    out = np.zeros((len(cases.plan), M_, len(symptom_feature_names(spec))))
    for i, (p, k) in enumerate(zip(cases.plan, cases.action)):
        end = cases.end_step[i]
        a = int(np.asarray(b.action_type)[p, k])
        earlier = [j for j in range(k) if np.asarray(b.action_mask)[p, j]]
        failed = [j for j in earlier if np.asarray(b.action_status)[p, j] == 1]
        for m in range(M_):
            if not cases.model_mask[i, m]:
                out[i, m, -1] = 1.0 / max(cases.candidates[i].sum(), 1)
                out[i, m, 3 * F * C + F:3 * F * C + F + A] = np.eye(A)[a]
                out[i, m, -4:-1] = [0, 0, np.log1p(len(failed))]
                continue
            f = int(cases.model_type[i, m])
            row = []
            for c in range(C):
                during = [sym[p, t, m, c] for t in range(T) if step_mask[p, t] and step_action[p, t] == k
                          and sym[p, t, m, c] >= 0]
                upto = [sym[p, t, m, c] for t in range(end + 1) if sym[p, t, m, c] >= 0]
                row.append((np.mean([s > 0 for s in during]) if during else 0.0,
                            np.mean([s / max(n_sym[f, c] - 1, 1) for s in during]) if during else 0.0,
                            np.mean([s > 0 for s in upto]) if upto else 0.0))
            for w in range(3):
                for c in range(C):
                    out[i, m, w * F * C + f * C + c] = row[c][w]
            base = 3 * F * C
            out[i, m, base + f] = 1
            out[i, m, base + F + a] = 1
            out[i, m, base + F + A + f * A + a] = 1
            rel = [j for j in earlier if np.asarray(b.related)[p, j, m]]
            out[i, m, -4:] = [np.log1p(len([j for j in rel if j not in failed])),
                              np.log1p(len([j for j in rel if j in failed])), np.log1p(len(failed)),
                              1.0 / max(cases.candidates[i].sum(), 1)]
    return out


def test_symptom_features_match_a_loop_oracle(fleets):
    lab, _ = fleets
    cases = evaluation_cases(lab, SPEC)
    got = symptom_features(lab, cases, SPEC)
    assert got.shape == (len(cases.plan), cases.candidates.shape[1], len(symptom_feature_names(SPEC)))
    np.testing.assert_allclose(got, _loop_features(lab, cases, SPEC), atol=1e-12)
    assert got[..., :3 * len(SPEC.failure_types) * SPEC.n_channels][cases.candidates].any()   # symptoms seen


@pytest.mark.parametrize("kind", ["lr", "gb"])
def test_supervised_method_gives_a_direct_sklearn_fits_predictions(fleets, kind):
    from sklearn.ensemble import GradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    lab, held = fleets
    train_cases, cases = evaluation_cases(lab, SPEC), evaluation_cases(held, SPEC)
    X = _loop_features(lab, train_cases, SPEC)[train_cases.candidates]
    y = train_cases.truth[train_cases.candidates]
    assert 0 < y.sum() < y.size
    direct = (make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000, random_state=0)) if kind == "lr"
              else GradientBoostingClassifier(random_state=0)).fit(X, y)
    features = _loop_features(held, cases, SPEC)
    want = direct.predict_proba(features.reshape(-1, features.shape[-1]))[:, 1].reshape(features.shape[:2])
    out = METHODS[f"supervised_{kind}"].apply(held, cases, SPEC, Labelled(lab, "first"))
    np.testing.assert_allclose(out.scores, np.where(cases.candidates, want, 0.0), atol=1e-9)
    assert METHODS[f"supervised_{kind}"].params == "labelled" and out.per_step is None


def test_supervised_method_is_a_constant_without_two_classes(fleets):
    lab, held = fleets
    cases = evaluation_cases(held, SPEC)
    healthy = Traces(lab.batch, lab.labels._replace(u_action=np.zeros_like(lab.labels.u_action)), lab.extras)
    scores = methods.supervised_scores("lr", Labelled(healthy), held, cases, SPEC)
    assert (scores == 0.0).all()                                  # every training row healthy: P = 0
    with pytest.raises(TypeError, match="labelled: a supervised method needs a Labelled fleet"):
        methods.supervised_lr(held, cases, SPEC, default_params(SPEC))


# ---- ties ------------------------------------------------------------------------------------------

def test_ties_at_the_top_are_counted_and_broken_by_the_lower_model_index():
    scores = np.array([[0.5, 0.5, 0.1], [0.2, 0.7, 0.7], [0.9, 0.1, 0.9], [0.3, 0.3, 0.3]])
    cand = np.array([[1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0]], bool)
    truth = np.array([[0, 1, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0]], bool)
    np.testing.assert_array_equal(M.tied_at_top(scores, cand), [True, True, False, False])   # 3: 0.9 vs non-candidate
    assert M.top_tie_summary(scores, cand, truth) == {"n_tied": 2, "n_tied_evaluable": 1}
    np.testing.assert_array_equal(M.top_candidate(scores, cand), [0, 1, 0, 0])                # lower index first
    np.testing.assert_array_equal(M.order_by_score(scores, cand)[1], [1, 2, 0])
    np.testing.assert_allclose(M.topk_hits(scores, cand, truth, 1), [0.5, 0, 1, 1])           # expected credit
    records = M.case_records(scores, cand, truth, method="m", model_names=["a", "b", "c"])
    assert [r["top_model"] for r in records] == ["a", "b", "a", "a"]
    row, = M.summary_rows({"m": M.evaluate_method(scores, cand, truth, n_bootstrap=5)})
    assert row["ties"] == 1 and row["cases"] == 3


# ---- isolate: the posterior leads ------------------------------------------------------------------

def test_isolate_leads_with_the_failure_conditioned_posterior_and_sorts_by_it(tmp_path):
    from experiments.cli import main
    from hhmm_jax.inference import filter_exact
    from hhmm_jax.isolation import condition_on_action
    params = default_params(SPEC)._replace(cause_strength=np.array([0.15, 0.95, 0.4, 0.9]))   # very unequal
    tr = _traces(5, 64, params)
    save_traces(tmp_path / "t.npz", tr, SPEC)
    save_params(tmp_path / "p.json", params, SPEC)
    assert main(["isolate", "--traces", str(tmp_path / "t.npz"), "--params", str(tmp_path / "p.json"),
                 "--out", str(tmp_path / "iso.json")]) == 0
    plans = [p for p in json.loads((tmp_path / "iso.json").read_text())["plans"] if p["causes"]]
    probs = filter_exact(params, tr.batch).p_up_action_end
    cond = condition_on_action(probs, tr.batch, params, at="first")
    post, cand = np.asarray(cond.marginal), np.asarray(cond.candidate)
    names = methods.model_display_names(SPEC, tr.batch)[0]
    reordered = 0
    for p in plans:
        causes = p["causes"]
        assert all(next(iter(c)) == "posterior" for c in causes)
        assert [c["rank"] for c in causes] == list(range(1, len(causes) + 1))
        got = [c["posterior"] for c in causes]
        assert got == sorted(got, reverse=True)
        assert len(causes) == cand[p["plan"]].sum()
        for c in causes:                       # each model's own posterior, and the filter's unconditioned value
            m = names[p["plan"]].index(c["model"])
            assert c["posterior"] == pytest.approx(post[p["plan"], m], rel=1e-5)
            assert c["probability"] == pytest.approx(float(np.asarray(probs)[p["plan"], c["action"], m]), rel=1e-5)
        filtered = [c["probability"] for c in causes]
        reordered += filtered != sorted(filtered, reverse=True)
    assert reordered > 0, "no plan where conditioning on the failure changes the order: the test shows nothing"


# ---- model source: the Bayes ceiling and CPT errors ------------------------------------------------

def test_cpt_l1_errors_by_hand():
    truth = default_params(SPEC)
    em = np.array(truth.emission)
    g, c = 0, 0
    em[g, c, 1, :3] = [0.25, 0.25, 0.5]
    moved = np.abs(em[g, c, 1] - np.asarray(truth.emission)[g, c, 1]).sum()
    params = truth._replace(emission=em, leak=np.asarray(truth.leak) + 0.01)
    err = P.cpt_l1_errors(params, truth, SPEC)
    real_rows = int((np.asarray(truth.emission).sum(-1) > 0).sum())
    assert err["emission"]["rows"] == real_rows and err["emission"]["max"] == pytest.approx(moved)
    assert err["emission"]["mean"] == pytest.approx(moved / real_rows)
    assert err["leak"] == {"rows": 1, "max": pytest.approx(0.02), "mean": pytest.approx(0.02)}
    assert err["A_low"] == {"rows": len(SPEC.groups) * 4, "max": 0.0, "mean": 0.0}
    assert set(err) == set(HHMMParams._fields)


def _tiny(tmp_path, monkeypatch, source):
    monkeypatch.setenv("HHMM_UCI_DATA", str(tmp_path / "no_uci"))
    if source == "mjx":     # stand in for the simulator: the model's sampler, under source "mjx"
        real = P.simulate_traces
        monkeypatch.setattr(P, "simulate_traces", lambda cfg, *a, **k: real(
            P.RunConfig(**{**cfg.__dict__, "source": "model"}), *a, **k))
    out = tmp_path / source
    cfg = P.RunConfig(scale="tiny", source=source, scenarios=False, train=6, heldout=12, labelled=12, max_iter=2)
    P.run_pipeline(cfg, out, log=lambda *a: None)
    return json.loads((out / "metrics.json").read_text()), out


def test_the_truth_row_and_cpt_errors_only_for_the_model_source(tmp_path, monkeypatch):
    doc, out = _tiny(tmp_path, monkeypatch, "model")
    assert [r["method"] for r in doc["summary"]] == list(METHODS)
    assert "exact_truth" in doc["methods"] and any(p["method_b"] == "exact_truth" for p in doc["paired"])
    err, = doc["cpt_error"]
    assert err["seed"] == 0 and set(err) == {"seed", "hand", "em", "counted"}
    from hhmm_jax.params import load_params
    em = load_params(out / "params_em.json", SPEC)[0]
    assert err["em"] == M.to_jsonable(P.cpt_l1_errors(em, P.model_truth_params(SPEC), SPEC))
    page = (out / "report.html").read_text()
    assert "CPT errors against the truth" in page and "Bayes ceiling" in page and "Paired comparisons" in page
    other, _ = _tiny(tmp_path, monkeypatch, "mjx")
    assert "exact_truth" not in other["methods"] and "cpt_error" not in other
    assert all(p["method_b"] != "exact_truth" for p in other["paired"])
    assert "supervised_lr" in other["methods"]


# ---- the report ------------------------------------------------------------------------------------

def _paired(b, diff, lo, hi):
    return {"method_a": methods.MAIN_METHOD, "method_b": b, "cases": 40, "top1_a": 0.8, "top1_b": 0.8 - (diff or 0),
            "difference": diff, "ci": [lo, hi], "confidence": 0.95, "n_resamples": 2000, "seed": 0}


def test_the_report_shows_the_paired_table_with_verdicts_and_the_ece_target(tmp_path):
    from experiments.report_main import ECE_TARGET, _fmt_ci, ece_statement, paired_verdict, write_main_report
    from tests.report_fixtures import LEARNED, write_run_folder
    assert _fmt_ci(None, None) == "-" and _fmt_ci(float("nan"), 1.0) == "-" and _fmt_ci(0.1, 0.25) == "[0.10, 0.25]"
    paired = [_paired("symptom_count", 0.1, 0.02, 0.18), _paired("paper_mode", -0.1, -0.2, -0.01),
              _paired("no_relations", 0.0, -0.05, 0.05), _paired("supervised_lr", None, None, None),
              _paired("exact_counted", -0.02, -0.06, 0.01)]
    assert [paired_verdict(p) for p in paired] == ["HHMM better", "HHMM worse", "no significant difference",
                                                   "no cases", "no significant difference"]
    run = write_run_folder(tmp_path / "run")
    doc = json.loads((run / "metrics.json").read_text())
    doc["methods"][methods.MAIN_METHOD] = doc["methods"]["exact"]
    doc["summary"].append({**doc["summary"][1], "method": methods.MAIN_METHOD, "description": "headline"})
    doc["paired"] = paired
    doc["calibration_maps"] = [{"seed": 7, "intercept": -0.663, "slope": 0.4703, "pairs": 403, "positives": 146,
                                "eps": 1e-12}, {"seed": 11, "intercept": 0.0, "slope": 1.0, "pairs": 0,
                                                "positives": 0, "eps": 1e-12, "skipped": "no labelled fleet"}]
    (run / "metrics.json").write_text(json.dumps(doc))
    page = write_main_report(run, None, LEARNED, {}, None, None).read_text()
    section = page[page.index('id="paired-comparisons"'):]
    section = section[:section.index("</section>")]
    for word in ("HHMM better", "HHMM worse", "no significant difference", "no cases", "reference"):
        assert word in section
    assert "[0.02, 0.18]" in section and "symptom_count" in section
    assert "It beats symptom_count (+0.100 [0.02, 0.18])" in page and "It loses to paper_mode" in page
    ece = doc["methods"]["exact"]["calibration"]["ece"]
    assert f"ECE is {ece:.3f}" in page and ("is met" if ece <= ECE_TARGET else "is not met") in page
    calm = {"methods": {methods.MAIN_METHOD: {"calibration": {"ece": 0.02, "ece_ci": {"low": 0.01, "high": 0.04},
                                                              "n_pairs": 100}}}}
    assert "target ECE <= 0.03 is met by the estimate, though the interval reaches 0.040" in ece_statement(calm)
    assert "ECE is 0.020 [0.010, 0.040]" in ece_statement(calm)
    calibration = page[page.index('id="calibration"'):]
    calibration = calibration[:calibration.index("</section>")]
    assert "Platt map per seed" in calibration and "0.47" in calibration and "no labelled fleet" in calibration
    assert "reached theta" in page


def test_the_report_says_whether_the_cpt_row_targets_are_met():
    from experiments.report_main import cpt_target_statement
    errors = [{"seed": 0, "em": {"emission": {"rows": 4, "mean": 0.01, "max": 0.036}, "leak": {"rows": 1, "mean": 0,
                                                                                                 "max": 0.0}},
               "counted": {"pi_low": {"rows": 8, "mean": 0.005, "max": 0.021}}},
              {"seed": 1, "em": {"A_low": {"rows": 8, "mean": 0.02, "max": 0.041}}, "counted": {}}]
    text = cpt_target_statement(errors)
    assert "counted: worst row 0.0210 (pi_low) against 0.02, not met" in text
    assert "em: worst row 0.0410 (A_low) against 0.04, not met" in text
    assert cpt_target_statement([{"seed": 0, "hand": {"pi_up": {"rows": 2, "mean": 0, "max": 0}}}]) == ""
