"""The command line: the pipeline end to end (tiny, generative source), resume, and bad input."""

import json
import shutil

import pytest

from experiments.cli import build_parser, main

MISSING = "/nonexistent/uci"


def _run(args):
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    rc = _run(["run", "--scale", "tiny", "--source", "model", "--no-scenarios", "--uci-data", MISSING,
               "--out", out])
    assert rc == 0
    return out


def test_pipeline_outputs(tiny_run):
    manifest = json.loads((tiny_run / "manifest.json").read_text())
    assert manifest["complete"] is True
    for name in ("metrics.json", "metrics.csv", "cases.csv", "report.html", "params_em.json",
                 "traces_heldout.npz", "accuracy.png", "threshold.png"):
        assert (tiny_run / name).stat().st_size > 0, name
    metrics = json.loads((tiny_run / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"paper_mode", "exact", "exact_detection", "no_relations",
                                       "symptom_count", "exact_counted"}
    html = (tiny_run / "report.html").read_text()
    assert "Isolation accuracy" in html and "data:image/png;base64," in html
    assert "UCI data not found" in html


def test_same_seed_same_numbers(tiny_run, tmp_path):
    out = tmp_path / "again"
    assert _run(["run", "--scale", "tiny", "--source", "model", "--no-scenarios", "--uci-data", MISSING,
                 "--out", out]) == 0
    a = json.loads((tiny_run / "metrics.json").read_text())["summary"]
    b = json.loads((out / "metrics.json").read_text())["summary"]
    assert a == b


def test_existing_folder_refused_then_resumed(tiny_run, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(tiny_run, out)
    args = ["run", "--scale", "tiny", "--source", "model", "--no-scenarios", "--uci-data", MISSING, "--out", out]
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
    assert _run(["run", "--scale", "tiny", "--source", "model", "--seed", "3", "--no-scenarios",
                 "--uci-data", MISSING, "--out", out, "--resume"]) == 2


def test_learn_isolate_evaluate_subcommands(tiny_run, tmp_path):
    traces = tiny_run / "traces_train.npz"
    params = tmp_path / "p.json"
    assert _run(["learn", "--traces", traces, "--method", "count", "--out", params]) == 0
    assert json.loads(params.read_text())["provenance"]["method"] == "count"
    with pytest.raises(SystemExit, match="exists"):
        _run(["learn", "--traces", traces, "--method", "count", "--out", params])
    iso = tmp_path / "iso.json"
    assert _run(["isolate", "--traces", traces, "--params", params, "--out", iso]) == 0
    doc = json.loads(iso.read_text())
    assert doc["mode"] == "exact" and len(doc["plans"]) >= 1
    assert _run(["isolate", "--traces", traces, "--mode", "paper", "--at", "every", "--out", tmp_path / "i2.json"]) == 0
    held = tiny_run / "traces_heldout.npz"
    assert _run(["evaluate", "--traces", held, "--params", params, "--out", tmp_path / "ev"]) == 0
    assert (tmp_path / "ev" / "metrics.json").exists()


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
