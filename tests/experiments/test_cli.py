"""The command line: the pipeline end to end (tiny, generative source), resume, and bad input."""

import json
import shutil

import numpy as np
import pytest

from experiments.cli import build_parser, main
from hhmm_jax.params import default_params, load_params, save_params
from hhmm_jax.sampling import sample
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Labels, Traces, load_traces, save_traces

MISSING = "/nonexistent/uci"
TINY = ["run", "--scale", "tiny", "--source", "model", "--no-scenarios"]


def _run(args):
    return main([str(a) for a in args])


@pytest.fixture(autouse=True)
def _no_default_uci_data(monkeypatch):
    """The default UCI folder is missing (the run skips the study); an explicit missing one is an error."""
    monkeypatch.setenv("HHMM_UCI_DATA", MISSING)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HHMM_UCI_DATA", MISSING)
        assert _run(TINY + ["--out", out]) == 0
    return out


def test_pipeline_outputs(tiny_run):
    manifest = json.loads((tiny_run / "manifest.json").read_text())
    assert manifest["complete"] is True
    for name in ("metrics.json", "metrics.csv", "cases.csv", "report.html", "params_em.json",
                 "calibration_em.json", "traces_heldout.npz", "accuracy.png", "threshold.png"):
        assert (tiny_run / name).stat().st_size > 0, name
    metrics = json.loads((tiny_run / "metrics.json").read_text())
    from experiments.methods import METHODS
    assert list(metrics["methods"]) == list(METHODS)               # the model source: every method, the truth too
    html = (tiny_run / "report.html").read_text()
    assert "Isolation accuracy" in html and "data:image/png;base64," in html
    assert "UCI data: not found at" in html
    assert "CPT rows against the truth: counted: worst row" in html      # the model source: the CPT targets


def test_same_seed_same_numbers(tiny_run, tmp_path, monkeypatch):
    out = tmp_path / "again"
    monkeypatch.setenv("HHMM_UCI_DATA", str(tmp_path))          # a UCI folder exists; --no-uci skips the study anyway
    assert _run(TINY + ["--no-uci", "--out", out]) == 0
    a = json.loads((tiny_run / "metrics.json").read_text())["summary"]
    b = json.loads((out / "metrics.json").read_text())["summary"]
    assert a == b
    uci = json.loads((out / "manifest.json").read_text())["steps"]["uci"]["result"]
    assert "--no-uci" in uci["skipped"]


def test_no_uci_with_uci_data_is_one_line_error(tmp_path, capsys):
    assert _run(TINY + ["--no-uci", "--uci-data", tmp_path, "--out", tmp_path / "r"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --uci-data and --no-uci: give one of them"]
    from experiments.pipeline import RunConfig
    with pytest.raises(ValueError, match="uci: 1 is not True or False"):
        RunConfig(uci=1)
    with pytest.raises(ValueError, match="uci_data: given with uci=False"):
        RunConfig(uci=False, uci_data=str(tmp_path))


def test_existing_folder_refused_then_resumed(tiny_run, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(tiny_run, out)
    args = TINY + ["--out", out]
    assert _run(args) == 2                                   # exists: refused
    # an interrupted run: the last steps never finished
    manifest = json.loads((out / "manifest.json").read_text())
    for step in ("evaluate", "uci", "report"):
        manifest["steps"].pop(step)
    manifest["complete"] = False
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "report.html").unlink()
    assert _run(args + ["--resume"]) == 0
    assert json.loads((out / "manifest.json").read_text())["complete"] is True
    assert (out / "report.html").exists()
    # another configuration in the same folder is refused
    assert _run(TINY + ["--seed", "3", "--out", out, "--resume"]) == 2


def test_learn_isolate_evaluate_subcommands(tiny_run, tmp_path, capsys):
    traces = tiny_run / "traces_train.npz"
    params = tmp_path / "p.json"
    assert _run(["learn", "--traces", traces, "--method", "count", "--out", params]) == 0
    assert json.loads(params.read_text())["provenance"]["method"] == "count"
    assert _run(["learn", "--traces", traces, "--method", "count", "--out", params]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    iso = tmp_path / "iso.json"
    assert _run(["isolate", "--traces", traces, "--params", params, "--out", iso]) == 0
    doc = json.loads(iso.read_text())
    assert doc["mode"] == "exact" and len(doc["plans"]) >= 1
    assert _run(["isolate", "--traces", traces, "--mode", "paper", "--at", "every", "--out", tmp_path / "i2.json"]) == 0
    held = tiny_run / "traces_heldout.npz"
    assert _run(["evaluate", "--traces", held, "--params", params, "--out", tmp_path / "ev"]) == 0
    assert (tmp_path / "ev" / "metrics.json").exists()


def test_calibrate_then_isolate_and_evaluate_through_the_map(tiny_run, tmp_path, capsys):
    """The run's map is the one `calibrate` fits on the labelled fleet; the map moves posteriors, never the order."""
    from hhmm_jax.calibration import load_calibration
    cal = tmp_path / "cal.json"
    assert _run(["calibrate", "--traces", tiny_run / "traces_labelled.npz", "--params", tiny_run / "params_em.json",
                 "--out", cal]) == 0
    assert "labelled candidates" in capsys.readouterr().out
    mine, run_map = load_calibration(cal)[0], load_calibration(tiny_run / "calibration_em.json")[0]
    assert mine == run_map and mine.pairs > 0 and mine.slope > 0
    held = tiny_run / "traces_heldout.npz"
    raw, mapped = tmp_path / "raw.json", tmp_path / "mapped.json"
    assert _run(["isolate", "--traces", held, "--params", tiny_run / "params_em.json", "--out", raw]) == 0
    assert _run(["isolate", "--traces", held, "--params", tiny_run / "params_em.json", "--calibration", cal,
                 "--out", mapped]) == 0
    a, b = json.loads(raw.read_text()), json.loads(mapped.read_text())
    assert b["calibration"]["slope"] == mine.slope and "calibration" not in a
    from hhmm_jax.calibration import apply_platt
    for pa, pb in zip(a["plans"], b["plans"]):
        assert [c["model"] for c in pa["causes"]] == [c["model"] for c in pb["causes"]]       # same order
        for ca, cb in zip(pa["causes"], pb["causes"]):
            assert cb["posterior_raw"] == ca["posterior"]
            assert cb["posterior"] == pytest.approx(float(apply_platt(mine, ca["posterior"])))
    ev = tmp_path / "ev"
    assert _run(["evaluate", "--traces", held, "--params", tiny_run / "params_em.json", "--calibration", cal,
                 "--out", ev]) == 0
    rows = {r["method"]: r for r in json.loads((ev / "metrics.json").read_text())["summary"]}
    assert rows["exact_detection"]["top1"] == rows["exact_detection_raw"]["top1"]
    assert rows["exact_detection"]["ece"] != rows["exact_detection_raw"]["ece"]
    run_rows = {r["method"]: r for r in json.loads((tiny_run / "metrics.json").read_text())["summary"]}
    assert rows["exact_detection"]["ece"] == pytest.approx(run_rows["exact_detection"]["ece"])


@pytest.mark.parametrize("damage", ["missing", "empty", "truncated", "wrong_version"])
def test_bad_files_give_clear_errors(tiny_run, tmp_path, damage, capsys):
    src = tiny_run / "traces_train.npz"
    bad = tmp_path / "bad.npz"
    if damage == "empty":
        bad.write_bytes(b"")
    elif damage == "truncated":
        bad.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    elif damage == "wrong_version":
        bad_params = tmp_path / "bad.json"
        doc = json.loads((tiny_run / "params_em.json").read_text())
        doc["schema_version"] = 99
        bad_params.write_text(json.dumps(doc))
        assert _run(["isolate", "--traces", src, "--params", bad_params]) == 2
        assert "schema_version" in capsys.readouterr().err
        return
    assert _run(["learn", "--traces", bad, "--out", tmp_path / "p.json"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err


@pytest.mark.parametrize("argv", [["run", "--scale", "huge"], ["run", "--theta", "1.5"],
                                  ["simulate", "--robots", "0", "--out", "x.npz"], ["bench", "inference"],
                                  ["simulate", "--impl", "cuda", "--out", "x.npz"],
                                  ["isolate", "--traces", "t.npz", "--mode", "fast"]])
def test_bad_options_are_rejected(argv):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2


def test_every_subcommand_has_help(capsys):
    for cmd in ("run", "simulate", "learn", "isolate", "evaluate", "paper", "uci"):
        with pytest.raises(SystemExit) as e:
            build_parser().parse_args([cmd, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "--" in out and "usage" in out


def test_simulate_warp_without_warp_lang_is_a_clear_error(tmp_path, capsys, monkeypatch):
    import importlib.util
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    assert _run(["simulate", "--impl", "warp", "--robots", "2", "--out", tmp_path / "t.npz"]) == 2
    assert "needs the warp-lang package" in capsys.readouterr().err
    assert not (tmp_path / "t.npz").exists()


def _np_traces(tr):
    return Traces(type(tr.batch)(*map(np.asarray, tr.batch)), Labels(*map(np.asarray, tr.labels)),
                  {k: np.asarray(v) for k, v in tr.extras.items()})


@pytest.fixture(scope="module")
def small_traces(tmp_path_factory):
    path = tmp_path_factory.mktemp("small") / "t.npz"
    assert _run(["simulate", "--source", "model", "--robots", 12, "--out", path]) == 0
    return path


@pytest.mark.parametrize("method", ["em", "count", "gradient"])
def test_learn_each_method_from_the_command_line(small_traces, tmp_path, method, capsys):
    out = tmp_path / "p.json"
    capsys.readouterr()
    assert _run(["learn", "--traces", small_traces, "--method", method, "--max-iter", 2, "--tol", 0, "--out",
                 out]) == 0
    said = capsys.readouterr().out
    if method == "em":      # what happened, not just "wrote": 2 iterations at tol 0 is the iteration cap
        assert "2 iterations, NOT converged: stopped at --max-iter 2, final log-likelihood -" in said, said
    params, spec, prov = load_params(out)
    assert prov["method"] == method and prov["data"] == str(small_traces)
    if method == "gradient":
        assert prov["epochs"] == 2
    else:
        assert not np.allclose(params.emission, default_params(spec).emission)      # the data moved it


def test_learn_warns_and_keeps_the_initial_cpts_of_unobserved_groups(tmp_path, capsys):
    import jax

    from hhmm_jax.params import CPT_FIELDS
    spec = paper_spec(vision_by_class=True)
    traces = tmp_path / "t.npz"
    save_traces(traces, _np_traces(sample(jax.random.key(1), spec, default_params(spec), 6, max_objects=1)), spec)
    g = spec.groups.index("vision:beach_ball")                  # seed 1: no beach ball in any plan
    init = default_params(spec)
    init = init._replace(pi_up=np.tile([0.8, 0.2], (len(spec.groups), 1)))
    save_params(tmp_path / "init.json", init, spec)
    for method, setting in (("count", "flat"), ("em", "flat"), ("em", "centred_tied")):
        out = tmp_path / f"{method}_{setting}.json"
        assert _run(["learn", "--traces", traces, "--init", tmp_path / "init.json", "--method", method,
                     "--em-setting", setting, "--max-iter", 3, "--out", out]) == 0
        warnings = [x for x in capsys.readouterr().err.splitlines() if x.startswith("warning:")]
        assert len(warnings) == 1 and "vision:beach_ball" in warnings[0] and "--init" in warnings[0], warnings
        tied = ("pi_low", "A_low") if setting == "centred_tied" else ()
        assert ("shared with the other groups" in warnings[0]) == bool(tied)
        learned = load_params(out)[0]
        for f in CPT_FIELDS:
            if f in tied:       # one row for all groups: the unobserved group's equals an observed one's
                np.testing.assert_allclose(getattr(learned, f)[g], getattr(learned, f)[spec.groups.index("gripper")])
            else:
                np.testing.assert_array_equal(getattr(learned, f)[g], getattr(init, f)[g], err_msg=f"{method} {f}")


def test_evaluate_refuses_unlabelled_traces(tiny_run, tmp_path, capsys):
    tr, spec, _ = load_traces(tiny_run / "traces_heldout.npz")
    unlabelled = tmp_path / "u.npz"
    save_traces(unlabelled, Traces(tr.batch, Labels(*(np.full_like(x, -1) for x in tr.labels)), tr.extras), spec)
    assert _run(["evaluate", "--traces", unlabelled, "--out", tmp_path / "ev"]) == 2
    err = capsys.readouterr().err
    assert "needs ground-truth labels" in err and "hhmm-fi isolate" in err and err.count("\n") == 1
    assert not (tmp_path / "ev").exists()


def test_evaluate_shows_counted_cpts_only_from_counted_params(tiny_run, tmp_path):
    held = tiny_run / "traces_heldout.npz"
    assert _run(["evaluate", "--traces", held, "--params", tiny_run / "params_em.json", "--out", tmp_path / "a"]) == 0
    plain = json.loads((tmp_path / "a" / "metrics.json").read_text())["methods"]
    assert "exact_counted" not in plain and "exact" in plain
    assert _run(["evaluate", "--traces", held, "--params", tiny_run / "params_em.json", "--counted-params",
                 tiny_run / "params_counted.json", "--out", tmp_path / "b"]) == 0
    both = json.loads((tmp_path / "b" / "metrics.json").read_text())["methods"]
    run = json.loads((tiny_run / "metrics.json").read_text())["methods"]
    assert both["exact_counted"]["topk"] == run["exact_counted"]["topk"]       # the run's own reference row
    assert both["exact"]["topk"] == run["exact"]["topk"]


def test_uci_refuses_existing_outputs_and_missing_data(tmp_path, capsys):
    out = tmp_path / "u"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    assert _run(["uci", "--data", tmp_path, "--out", out]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == "{}"
    assert _run(["uci", "--data", tmp_path / "none", "--out", tmp_path / "v"]) == 2
    err = capsys.readouterr().err
    assert f"--data {tmp_path / 'none'}: no such folder" in err and "--uci-data" not in err
    assert _run(["uci", "--out", tmp_path / "w"]) == 2                         # default folder missing too
    assert "pass --data DIR or set $HHMM_UCI_DATA" in capsys.readouterr().err


def test_run_with_a_missing_uci_data_folder_is_an_error(tmp_path, capsys):
    from experiments.pipeline import RunConfig, run_pipeline
    from experiments.uci import UCIDataError
    assert _run(TINY + ["--uci-data", MISSING, "--out", tmp_path / "r"]) == 2
    assert f"--uci-data {MISSING}: no such folder" in capsys.readouterr().err
    with pytest.raises(UCIDataError, match="uci_data"):
        run_pipeline(RunConfig(scale="tiny", source="model", uci_data=MISSING, scenarios=False), tmp_path / "r")
    assert not (tmp_path / "r").exists()                                     # refused before any work


def test_metrics_json_has_the_documented_summary_and_paired_schema(tiny_run):
    from experiments.methods import MAIN_METHOD, METHODS
    from experiments.metrics import SUMMARY_FIELDS
    doc = json.loads((tiny_run / "metrics.json").read_text())
    assert [r["method"] for r in doc["summary"]] == list(METHODS)
    assert all(tuple(r) == SUMMARY_FIELDS for r in doc["summary"])
    assert [(p["method_a"], p["method_b"]) for p in doc["paired"]] == [(MAIN_METHOD, n) for n in METHODS
                                                                       if n != MAIN_METHOD]
    for p in doc["paired"]:
        assert set(p) == {"method_a", "method_b", "cases", "top1_a", "top1_b", "difference", "ci", "confidence",
                          "n_resamples", "seed"}
        assert p["n_resamples"] == 2000 and p["confidence"] == 0.95 and len(p["ci"]) == 2
    cases = (tiny_run / "cases.csv").read_text().splitlines()
    assert any("vision(" in line or "gripper" in line for line in cases[1:])     # models by display name


def test_run_pools_seeds_with_sizes_and_learning_settings_from_the_command_line(tmp_path):
    from experiments.metrics import SUMMARY_FIELDS
    out = tmp_path / "seeds"
    assert _run(TINY + ["--seeds", "1,2", "--train", 4, "--heldout", 6, "--labelled", 4, "--max-iter", 2,
                        "--prior", 0.5, "--out", out]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["seeds"] == [1, 2] and [s["seed"] for s in doc["per_seed"]] == [1, 2]
    assert doc["n_cases"] == sum(s["n_cases"] for s in doc["per_seed"]) and doc["n_heldout"] == 12
    for s in doc["per_seed"]:
        assert all(tuple(r) == SUMMARY_FIELDS for r in s["summary"]) and s["paired"]
    for i, row in enumerate(doc["summary"]):                       # pooled: the seeds' cases together
        assert row["cases"] == sum(s["summary"][i]["cases"] for s in doc["per_seed"])
    for seed in (1, 2):
        tr, _, prov = load_traces(out / f"seed_{seed}" / "traces_heldout.npz")
        assert tr.batch.symbols.shape[0] >= 6 and np.asarray(tr.batch.action_mask).any(1).sum() == 6
        assert prov["seed"] == seed
        assert np.asarray(load_traces(out / f"seed_{seed}" / "traces_train.npz")[0].batch.action_mask).any(1).sum() == 4
        _, _, em = load_params(out / f"seed_{seed}" / "params_em.json")
        assert (em["prior"], em["max_iter"], em["seed"]) == (0.5, 2, seed) and em["iterations"] <= 2
    header = (out / "cases.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "seed"
    a = load_traces(out / "seed_1" / "traces_heldout.npz")[0].batch.symbols
    b = load_traces(out / "seed_2" / "traces_heldout.npz")[0].batch.symbols
    assert a.shape != b.shape or not np.array_equal(a, b)          # distinct replicates


@pytest.mark.parametrize("extra, says", [
    (["--seeds", "1,1"], "repeats a seed"), (["--seed", "1", "--seeds", "1,2"], "--seed and --seeds"),
    (["--prior", "-1"], "--prior"), (["--prior", "inf"], "--prior"), (["--train", "0"], "--train"),
    (["--tol", "1"], "--tol"), (["--max-iter", "0"], "--max-iter"), (["--seeds", "1,x"], "--seeds"),
    (["--traces", "t.npz", "--heldout", "4"], "--heldout does not go with --traces"),
])
def test_run_refuses_bad_sizes_seeds_and_learning_settings(tmp_path, capsys, extra, says):
    try:
        code = _run(TINY + extra + ["--out", tmp_path / "r"])
    except SystemExit as e:                                         # argparse: exit 2, one line
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert says in err and err.startswith("error:") and err.count("\n") == 1
    assert not (tmp_path / "r").exists()
