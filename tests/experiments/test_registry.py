"""The method registry (experiments.methods.METHODS), the run configuration's learning settings and
sizes, the one learn function, model display names and pooling of replicates."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from experiments import methods
from experiments import metrics as M
from experiments import pipeline as P
from experiments.methods import (
    METHODS,
    Method,
    MethodOutput,
    evaluation_cases,
    model_display_names,
)
from hhmm_jax.batch import model_names
from hhmm_jax.inference import filter_exact
from hhmm_jax.isolation import rank_candidates
from hhmm_jax.params import default_params, load_params
from hhmm_jax.sampling import sample
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Traces

SPEC = paper_spec()


def _traces(seed=0, n=16):
    tr = sample(jax.random.key(seed), SPEC, P.model_truth_params(SPEC), n, max_objects=2)
    return Traces(type(tr.batch)(*map(np.asarray, tr.batch)), type(tr.labels)(*map(np.asarray, tr.labels)),
                  {k: np.asarray(v) for k, v in tr.extras.items()})


@pytest.fixture(scope="module")
def held():
    tr = _traces(0)
    cases = evaluation_cases(tr, SPEC)
    assert len(cases.plan) >= 3
    return tr, cases


# ---- the registry ---------------------------------------------------------------------------------

def test_registry_holds_every_method_once_with_its_parameter_set_title_and_rule():
    assert list(METHODS) == ["exact_detection", "exact_detection_raw", "exact", "exact_hand", "paper_mode",
                             "no_relations", "symptom_count", "supervised_lr", "supervised_gb", "exact_counted",
                             "exact_truth"]
    for name, m in METHODS.items():
        assert m.name == name and m.title and m.params in methods.PARAMETER_SETS
    assert METHODS["no_relations"].candidates == "all" and METHODS["exact"].candidates == "related"
    for ref, params in (("exact_hand", "hand"), ("exact_counted", "counted"), ("exact_truth", "truth")):
        assert METHODS[ref].run is METHODS["exact_detection_raw"].run and METHODS[ref].params == params  # same posterior
    assert methods.MAIN_METHOD == "exact_detection" and METHODS["exact_detection"].params == "em_calibrated"
    assert METHODS["exact_detection_raw"].params == "em"
    assert set(methods.REFERENCE_METHODS) == {"exact_counted", "exact_truth"}


def test_a_method_is_refused_with_an_unknown_parameter_set_or_rule():
    with pytest.raises(ValueError, match="params: 'learned'"):
        Method("m", methods.exact_mode, "learned", "t")
    with pytest.raises(ValueError, match="candidates: 'some'"):
        Method("m", methods.exact_mode, "em", "t", candidates="some")


def _top_related_first(traces, cases, spec, params):
    """A toy method: the first related model gets 1, the others 0."""
    first = np.cumsum(cases.candidates, axis=1) == 1
    return MethodOutput(np.where(first & cases.candidates, 1.0, 0.0), None, None, None)


def test_a_new_method_is_one_registry_entry(monkeypatch, held):
    """Registering a method is enough: evaluation, summary, paired rows and case records pick it up."""
    tr, cases = held
    monkeypatch.setitem(METHODS, "first_related", Method("first_related", _top_related_first, "hand",
                                                         "the first related model"))
    params = {"hand": default_params(SPEC), "em": default_params(SPEC)}
    ev, records = P.evaluate(tr, cases, SPEC, params, 0.5, seed=0)
    assert list(ev.methods)[-1] == "first_related" and "exact_counted" not in ev.methods   # no counted params
    row = next(r for r in ev.summary if r["method"] == "first_related")
    assert row["description"] == "the first related model"
    assert any(p["method_b"] == "first_related" for p in ev.paired)
    assert {r["method"] for r in records} == set(ev.methods)


def test_the_candidate_rule_decides_what_a_method_ranks(held):
    tr, cases = held
    hand = default_params(SPEC)
    related = Method("r", methods.exact_mode, "hand", "t").apply(tr, cases, SPEC, hand)
    every = Method("a", methods.exact_mode, "hand", "t", candidates="all").apply(tr, cases, SPEC, hand)
    own = Method("c", methods.exact_mode, "hand", "t",
                 candidates=lambda c: c.candidates & (np.cumsum(c.candidates, 1) == 1)).apply(tr, cases, SPEC, hand)
    np.testing.assert_array_equal(related.candidates, cases.candidates)
    np.testing.assert_array_equal(every.candidates, cases.model_mask)
    assert (own.candidates.sum(1) == 1).all()
    assert (related.scores[~cases.candidates] == 0).all() and (every.scores[cases.model_mask] > 0).all()
    np.testing.assert_array_equal(np.where(cases.candidates, every.scores, 0), related.scores)


def test_without_relations_evaluated_as_before_on_all_models(held):
    """The registry's 'all' rule replaces the old name special case (truth not cut to the related set)."""
    tr, cases = held
    params = {"hand": default_params(SPEC), "em": default_params(SPEC)}
    ev, _ = P.evaluate(tr, cases, SPEC, params, 0.5, seed=0)
    raw = methods.without_relations(tr, cases, SPEC, params["em"])
    scores = np.where(cases.model_mask, raw.scores, 0.0)               # what the old code passed
    old = M.evaluate_method(scores, cases.model_mask, cases.truth, theta=0.5, n_bootstrap=500, seed=0,
                            fault_type=P._fault_types(cases, SPEC), onset_step=P._true_onsets(cases),
                            isolation_step=M.first_crossing_step(raw.per_step, P._true_onsets(cases), 0.5))
    assert M.to_jsonable(ev.methods["no_relations"]) == M.to_jsonable(old)


# ---- theta: p >= theta everywhere ----------------------------------------------------------------

def test_the_isolated_set_is_the_engines_over_threshold_list_also_at_p_equal_theta(held):
    tr, cases = held
    params = default_params(SPEC)
    out = METHODS["exact"].apply(tr, cases, SPEC, params)
    theta = float(out.scores[0][cases.candidates[0]].max())          # a probability the list holds exactly
    ranking = rank_candidates(filter_exact(params, tr.batch).p_up_action_end, tr.batch, at="first", theta=theta)
    engine = np.asarray(ranking.over_threshold)[cases.plan] & cases.candidates
    ours = M.threshold_isolated_set(out.scores, out.candidates, theta)
    assert ours[0].any()                                              # the case at p == theta is isolated
    np.testing.assert_array_equal(ours, engine)
    records = M.case_records(out.scores, out.candidates, cases.truth, method="exact", theta=theta,
                             model_names=cases.names)
    assert records[0]["isolated"] != ""


# ---- run configuration ----------------------------------------------------------------------------

@pytest.mark.parametrize("kw, field", [
    ({"prior": -1.0}, "prior"), ({"prior": float("nan")}, "prior"), ({"prior": True}, "prior"),
    ({"tol": 1.0}, "tol"), ({"tol": -0.1}, "tol"), ({"max_iter": 0}, "max_iter"), ({"max_iter": 2.5}, "max_iter"),
    ({"train": 0}, "train"), ({"heldout": -3}, "heldout"), ({"labelled": True}, "labelled"),
    ({"seeds": ()}, "seeds"), ({"seeds": [1, 2]}, "seeds"), ({"seeds": (1, 1)}, "seeds"),
    ({"seeds": (-1, 2), "seed": -1}, "seeds"), ({"seeds": (4, 5)}, "seed"),
    ({"traces": "t.npz", "train": 4}, "train"), ({"traces": "t.npz", "seeds": (0, 1)}, "seeds"),
])
def test_run_config_refuses_bad_learning_settings_and_sizes_naming_the_field(kw, field):
    with pytest.raises(ValueError) as e:
        P.RunConfig(**kw)
    msg = str(e.value)
    assert msg.startswith(f"{field}: ") and "\n" not in msg


def test_run_config_sizes_override_the_preset_and_seeds_are_replicates():
    assert P.RunConfig(scale="tiny").sizes == P.SCALES["tiny"]
    cfg = P.RunConfig(scale="tiny", train=5, heldout=6, labelled=7, max_iter=9, seeds=(3, 1), seed=3)
    assert cfg.sizes == (5, 6, 7, P.SCALES["tiny"][3], 9)
    assert cfg.replicates == (3, 1) and P.RunConfig(seed=4).replicates == (4,)
    assert json.loads(json.dumps(cfg.to_dict()))["seeds"] == [3, 1]


# ---- learning: one function, saved through learning.io ----------------------------------------------

def test_learn_saves_through_save_learned_with_its_settings(tmp_path):
    tr = _traces(1, 12)
    init = default_params(SPEC)
    out = tmp_path / "em.json"
    params, info = P.learn("em", tr, SPEC, init, prior=2.0, tol=0.0, max_iter=2, seed=5, out=out, data="t.npz")
    loaded, _, prov = load_params(out, SPEC)
    assert prov["learning"] == "learning package"                    # learning.io's provenance
    assert (prov["method"], prov["data"], prov["seed"], prov["prior"], prov["tol"]) == ("em", "t.npz", 5, 2.0, 0.0)
    assert prov["iterations"] == info["iterations"] == 2 and len(info["history"]) == 2
    np.testing.assert_allclose(loaded.emission, params.emission, atol=1e-6)
    counted = {a: P.learn("count", tr, SPEC, init, prior=a)[0] for a in (0.0, 1.0)}
    assert not np.allclose(counted[0.0].emission, counted[1.0].emission)   # the prior is used, not a literal
    with pytest.raises(ValueError, match="method: 'bayes'"):
        P.learn("bayes", tr, SPEC, init)


def test_learn_from_the_command_line_passes_the_prior(tmp_path):
    from experiments.cli import main
    from hhmm_jax.traces import save_traces
    path = tmp_path / "t.npz"
    save_traces(path, _traces(2, 10), SPEC)
    got = {}
    for prior in ("0", "5"):
        out = tmp_path / f"c{prior}.json"
        assert main(["learn", "--traces", str(path), "--method", "count", "--prior", prior, "--out", str(out)]) == 0
        got[prior], _, prov = load_params(out, SPEC)
        assert prov["prior"] == float(prior)
    assert not np.allclose(got["0"].A_low, got["5"].A_low)


# ---- model display names --------------------------------------------------------------------------

def test_model_display_names_match_the_specs_and_use_object_names(held):
    from hhmm_jax.batch import Action, Plan, build_batch
    objs = [(("cup", "pin"), ("jar", "small_ball")), (("box", "beach_ball"),)]
    plans = [Plan(o, (Action("move_to_obj", o[0][0], 0, 2),), np.full((2, len(o) + 3, SPEC.n_channels), -1, np.int8))
             for o in objs]
    batch = build_batch(plans, SPEC, shape=(2, 4, 2, 6))
    named, objects = model_display_names(SPEC, batch, [[n for n, _ in o] for o in objs])
    expected = model_names(plans, SPEC)                                 # the spec's names for these objects
    assert [n[:len(e)] for n, e in zip(named, expected)] == expected
    assert named[1][len(expected[1]):] == ["", ""] and objects[0][:3] == ["cup", "jar", ""]   # padding; unbound
    default, _ = model_display_names(SPEC, batch)
    assert default[0][:2] == ["vision(A)", "vision(B)"] and default[1][0] == "vision(A)"
    _, cases = held
    assert cases.names.shape == cases.candidates.shape
    assert set(cases.names[cases.model_mask].tolist()) <= {"vision(A)", "vision(B)", "localization", "gripper",
                                                           "external"}


# ---- pooling replicates ---------------------------------------------------------------------------

def test_pooled_cases_give_the_metrics_of_the_concatenated_cases():
    params = {"hand": default_params(SPEC), "em": default_params(SPEC)}
    parts = []
    for seed, n_obj in ((0, 2), (3, 1)):                                 # different model counts M
        tr = sample(jax.random.key(seed), SPEC, P.model_truth_params(SPEC), 10, max_objects=n_obj)
        tr = Traces(type(tr.batch)(*map(np.asarray, tr.batch)), type(tr.labels)(*map(np.asarray, tr.labels)), {})
        cases = evaluation_cases(tr, SPEC)
        parts.append((cases, P.run_methods(tr, cases, SPEC, params, 0.5)))
    widths = [c.candidates.shape[1] for c, _ in parts]
    cases, results = P.pool_cases(parts)
    assert cases.candidates.shape == (sum(len(c.plan) for c, _ in parts), max(widths))
    assert len(set(widths)) == 2, "the two replicates should differ in M to test the padding"
    for name, r in results.items():
        hits = np.concatenate([M.topk_hits(p[1][name].scores, p[1][name].candidates, p[0].truth, 1) for p in parts])
        ok = np.concatenate([M.evaluable_cases(p[1][name].candidates, p[0].truth) for p in parts])
        pooled = M.topk_accuracy(r.scores, r.candidates, cases.truth & r.candidates)
        assert pooled["accuracy"] == pytest.approx(hits[ok].mean()) and pooled["n_evaluable"] == ok.sum()
    assert (cases.names[~cases.model_mask] == "").all()
    one = P.pool_cases(parts[:1])
    for a, b in zip(one[0], parts[0][0]):
        np.testing.assert_array_equal(a, b)
    assert dataclasses.is_dataclass(METHODS["exact"])


def test_em_setting_is_validated_and_reaches_fit_em(monkeypatch):
    import learning.em as em
    from experiments import pipeline
    with pytest.raises(ValueError, match="em_setting: 'sharp' is not one of"):
        pipeline.RunConfig(em_setting="sharp")
    seen = {}
    real = em.fit_em

    def spy(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)
    monkeypatch.setattr(em, "fit_em", spy)
    import jax
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import sample
    from hhmm_jax.spec import paper_spec
    spec = paper_spec()
    tr = sample(jax.random.PRNGKey(0), spec, default_params(spec), 6)
    _, info = pipeline.learn("em", tr, spec, default_params(spec), prior=2.0, max_iter=2)
    assert info["em_setting"] == "centred_tied" and seen["tie"] == ("pi_low", "A_low")
    assert seen["prior"] == em.DirichletPrior(strength=100.0, flat=2.0)
    seen.clear()
    _, info = pipeline.learn("em", tr, spec, default_params(spec), prior=2.0, max_iter=2, em_setting="flat")
    assert info["em_setting"] == "flat" and seen["prior"] == 2.0 and "tie" not in seen


def test_the_cli_offers_exactly_the_named_em_settings():
    from experiments.cli import build_parser
    from learning.em import EM_SETTINGS
    import argparse
    subs = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    seen = 0
    for name, parser in subs.items():
        for a in parser._actions:
            if a.dest == "em_setting":
                assert sorted(a.choices) == sorted(EM_SETTINGS), name
                seen += 1
    assert seen >= 2                                                      # run and learn


def test_the_noisy_or_setting_learns_cause_strengths_through_learn():
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import sample
    from hhmm_jax.spec import paper_spec
    spec = paper_spec()
    hand = default_params(spec)
    tr = sample(jax.random.PRNGKey(3), spec, hand, 40)
    kept, _ = P.learn("em", tr, spec, hand, max_iter=2, progress=False)
    learned, info = P.learn("em", tr, spec, hand, max_iter=2, progress=False,
                                   em_setting="centred10_tied_noisy_or")
    assert info["em_setting"] == "centred10_tied_noisy_or"
    np.testing.assert_array_equal(kept.cause_strength, np.asarray(hand.cause_strength, np.float64))
    assert not np.allclose(learned.cause_strength, kept.cause_strength)
    assert np.all((learned.cause_strength >= 0) & (learned.cause_strength <= 1)) and 0 <= learned.leak <= 1
