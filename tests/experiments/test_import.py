"""Robot logs in: spec files, hhmm-fi import (CSV and Parquet), and the README's walkthrough end to end."""

import importlib.util
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from experiments.importer import (LogError, channel_symbol, import_log, log_rows, read_table, split_traces,
                                  write_log_csv)
from hhmm_jax.fileio import FileFormatError
from hhmm_jax.spec import ChannelSpec, Spec, paper_spec
from hhmm_jax.spec_file import load_spec_file, spec_from_document
from hhmm_jax.traces import load_traces, save_traces

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
SPEC = DATA / "example_spec.toml"
LOG = DATA / "example_log.csv"


def _generator():
    spec = importlib.util.spec_from_file_location("make_example_log", DATA / "make_example_log.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _readme_commands() -> list[list[str]]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Your own robot logs", 1)[1].split("\n## ", 1)[0]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    return [shlex.split(line)[1:] for line in block.splitlines() if line.startswith(".venv/bin/hhmm-fi ")]


# ---- the README walkthrough ---------------------------------------------------------------------

def test_readme_walkthrough_runs(tmp_path, monkeypatch, capsys):
    """import -> learn -> isolate -> evaluate -> run --traces, exactly as the README says."""
    (tmp_path / "tests").symlink_to(ROOT / "tests")
    monkeypatch.chdir(tmp_path)
    commands = _readme_commands()
    assert [c[0] for c in commands] == ["import", "learn", "isolate", "evaluate", "run"]
    for argv in commands:
        assert main(argv) == 0, argv
    out = capsys.readouterr().out
    assert "wrote mine.npz: 12 plans (8 with a failed action), 195 steps, labelled" in out
    iso = json.loads((tmp_path / "mine_isolated.json").read_text())
    # every plan of the log once, by its id, and no padding rows posing as plans
    assert [p["id"] for p in iso["plans"]] == [f"run{i:02d}" for i in range(1, 13)]
    models = {c["model"] for p in iso["plans"] for c in p["causes"]}
    assert "vision(cup1)" in models and not any("(A)" in m or "(B)" in m for m in models)
    run02 = iso["plans"][1]
    assert run02["causes"][0]["model"] == "vision(cup1)" and run02["causes"][0]["object"] == "cup1"
    ev = json.loads((tmp_path / "mine_eval" / "metrics.json").read_text())
    assert {r["method"] for r in ev["summary"]} >= {"paper_mode", "exact", "symptom_count"}
    run = tmp_path / "runs" / "mine"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["config"]["traces"] == "mine.npz"
    assert "exact_counted" not in metrics["methods"]          # logs carry no z labels: counting is skipped
    assert metrics["n_heldout"] == 6 and metrics["n_cases"] >= 1
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["complete"] and "paper_scenarios" not in manifest["steps"]
    assert "skipped" in manifest["steps"]["learn"]["result"]["counting"]
    cal = manifest["steps"]["calibrate"]["result"]        # the u labels of the training part, EM's own plans
    assert ("in-sample" in cal["note"] and cal["pairs"] > 0) if "skipped" not in cal else cal["pairs"] == 0
    assert metrics["calibration_maps"][0]["slope"] == cal["slope"]
    held, _, prov = load_traces(run / "traces_heldout.npz")
    assert len(prov["plan_ids"]) == 6 and held.object_names is not None
    assert "Isolation accuracy" in (run / "report.html").read_text()


def test_isolate_skips_padded_plans(tmp_path, capsys):
    """A sampled fleet of 5 is padded to 8 plans; isolate lists 5 (it listed 8, three of them empty)."""
    traces = tmp_path / "t.npz"
    assert main(["simulate", "--source", "model", "--robots", "5", "--out", str(traces)]) == 0
    assert load_traces(traces)[0].batch.symbols.shape[0] == 8
    iso = tmp_path / "i.json"
    assert main(["isolate", "--traces", str(traces), "--out", str(iso)]) == 0
    plans = json.loads(iso.read_text())["plans"]
    assert [p["plan"] for p in plans] == [0, 1, 2, 3, 4]
    assert all("id" not in p for p in plans)


# ---- round trips -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sampled():
    """The example log's source: 12 plans from the generative model, with their objects and places."""
    spec = load_spec_file(SPEC)
    traces, objects, targets = _generator().example_traces(spec, 12, 3)
    return spec, traces, objects, targets


def _assert_same(a, b):
    for f in a.batch._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a.batch, f)), np.asarray(getattr(b.batch, f)), err_msg=f)
    for f in ("u", "u_action"):
        np.testing.assert_array_equal(np.asarray(getattr(a.labels, f)), np.asarray(getattr(b.labels, f)), err_msg=f)


def test_example_log_is_the_sampled_plans(sampled):
    """Raw readings cut by the spec's thresholds give back the sampled symbols; truth columns the sampled u."""
    spec, traces, objects, _ = sampled
    imp = import_log(read_table(LOG), spec)
    _assert_same(imp.traces, traces)
    assert imp.labelled and imp.ignored_columns == []
    assert imp.traces.object_names == tuple(tuple(n for n, _ in o) for o in objects)
    assert imp.plan_ids == [f"run{i:02d}" for i in range(1, 13)]


def test_symbol_names_round_trip(sampled, tmp_path):
    """traces -> log with symbol names -> import: the same batch and labels; the file keeps the names."""
    spec, traces, objects, targets = sampled
    header, rows = log_rows(traces, spec, objects, targets=targets)
    path = write_log_csv(tmp_path / "names.csv", header, rows)
    imp = import_log(read_table(path), spec)
    _assert_same(imp.traces, traces)
    out = save_traces(tmp_path / "t.npz", imp.traces, spec)
    back, _, _ = load_traces(out)
    assert back.object_names == imp.traces.object_names
    _assert_same(back, traces)


def test_parquet_log_reads_like_csv(sampled, tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq
    spec = sampled[0]
    table = read_table(LOG)
    numeric = {c for c in table.header if c.endswith((".similarity", ".pose_offset")) or c == "step"}
    cols = {}
    for i, c in enumerate(table.header):
        vals = [r[i] for r in table.rows]
        cols[c] = [float(v) if v else None for v in vals] if c in numeric else [v or None for v in vals]
    pq.write_table(pa.table(cols), tmp_path / "log.parquet")
    _assert_same(import_log(read_table(tmp_path / "log.parquet"), spec).traces, import_log(table, spec).traces)
    cols["action"][2] = "fly"
    pq.write_table(pa.table(cols), tmp_path / "bad.parquet")
    with pytest.raises(LogError, match=r"bad.parquet: row 3, column 'action': unknown action type 'fly'"):
        import_log(read_table(tmp_path / "bad.parquet"), spec)


def test_split_is_deterministic_and_stratified(sampled):
    traces = sampled[1]
    train, held = split_traces(traces, seed=0)
    assert np.array_equal(np.sort(np.r_[train, held]), np.arange(12))
    again = split_traces(traces, seed=0)
    assert np.array_equal(again[0], train) and np.array_equal(again[1], held)
    failed = (np.asarray(traces.batch.action_status) == 1).any(1)
    assert failed[held].sum() == 4 and failed[train].sum() == 4


# ---- a small hand-made log: symbols checked by hand ---------------------------------------------

HEADER = ("plan,step,action,target,status,objects,vision(cup1).similarity,vision(cup1).size_conflict,"
          "localization.pose_offset,gripper.pressure,external.scene,"
          "truth.vision(cup1),truth.localization,truth.gripper,truth.external")
ROWS = [
    "a,0,move_to_obj,cup1,,cup1:cup,0.9,agree,0.01,,consistent,0,0,,0",               # line 2
    "a,1,move_to_obj,cup1,success,,0.8,agree,0.05,,consistent,0,0,,0",               # line 3
    "a,2,pick_up,cup1,,,0.5,conflict,0.15,weak,uncertain,1,0,0,0",                   # line 4
    "a,3,pick_up,cup1,failure,,0.49,1,,expected,,1,0,0,0",                           # line 5
    "b,7,move_to_loc,table,running,cup1:cup,,,0.2,,,,1,,",                           # line 6
    "b,8,move_to_loc,table,success,,,,0.1,none,,,1,,",                               # line 7
]


def _write(tmp_path, rows=ROWS, header=HEADER, name="log.csv"):
    p = tmp_path / name
    p.write_text("\n".join([header, *rows]) + "\n")
    return p


def test_hand_made_log_symbols(tmp_path):
    spec = load_spec_file(SPEC)
    imp = import_log(read_table(_write(tmp_path)), spec)
    b = imp.traces.batch
    sym = np.asarray(b.symbols)
    # models: vision(cup1), localization, gripper, external; similarity: >= 0.8 high, >= 0.5 medium, else low
    np.testing.assert_array_equal(sym[0, :4, 0, 0], [0, 0, 1, 2])
    np.testing.assert_array_equal(sym[0, :4, 0, 1], [0, 0, 1, 1])            # agree, agree, conflict, index 1
    np.testing.assert_array_equal(sym[0, :4, 1, 0], [0, 1, 2, -1])           # 0.01 small, 0.05 medium, 0.15 large
    np.testing.assert_array_equal(sym[0, :4, 2, 0], [-1, -1, 1, 0])          # gripper passive during move_to_obj
    np.testing.assert_array_equal(sym[0, :4, 3, 0], [0, 0, 1, -1])
    np.testing.assert_array_equal(sym[1, :2, 1, 0], [2, 1])
    assert (sym[1, :2, [0, 2, 3]] == -1).all()                               # passive during move_to_loc: ignored
    np.testing.assert_array_equal(np.asarray(b.action_status)[:, :2], [[0, 1], [0, -1]])
    np.testing.assert_array_equal(np.asarray(b.action_end)[1, :1], [2])     # running, then success: one action
    assert b.symbols.shape[0] == 2                                           # no padded plans
    ua = np.asarray(imp.traces.labels.u_action)
    assert ua[0, 1, 0] == 1 and ua[0, 0, 0] == 0 and ua[0, 1, 2] == 0 and ua[1, 0, 1] == 1
    assert imp.traces.object_names == (("cup1",), ("cup1",))


def test_unlabelled_log_and_ignored_columns(tmp_path, capsys):
    keep = [i for i, c in enumerate(HEADER.split(",")) if not c.startswith("truth.")]
    cut = lambda line: ",".join(line.split(",")[i] for i in keep)
    log = _write(tmp_path, [cut(r) + ",x" for r in ROWS], cut(HEADER) + ",notes")
    out = tmp_path / "t.npz"
    assert main(["import", "--spec", str(SPEC), "--log", str(log), "--out", str(out)]) == 0
    assert "unlabelled; ignored columns: ['notes']" in capsys.readouterr().out
    tr = load_traces(out)[0]
    assert (np.asarray(tr.labels.u) == -1).all() and (np.asarray(tr.labels.u_action) == -1).all()
    capsys.readouterr()
    assert main(["evaluate", "--traces", str(out), "--out", str(tmp_path / "ev")]) == 2
    assert "ground-truth labels" in capsys.readouterr().err
    assert main(["import", "--spec", str(SPEC), "--log", str(log), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def _edit(rows, line, column, value):
    i = HEADER.split(",").index(column)
    cells = rows[line - 2].split(",")
    cells[i] = value
    return rows[:line - 2] + [",".join(cells)] + rows[line - 1:]


BAD_LOGS = {
    # name: (rows, header, expected pieces of the one-line message)
    "unknown action": (_edit(ROWS, 4, "action", "pick_it"), HEADER, ["line 4", "column 'action'", "pick_it"]),
    "unknown object": (_edit(ROWS, 3, "target", "cup9"), HEADER, ["line 3", "column 'target'", "cup9"]),
    "bad status": (_edit(ROWS, 7, "status", "ok"), HEADER,
                   ["line 7, column 'status': 'ok' is not a status; use success, failure, running"]),
    "no status on last row": (_edit(ROWS, 3, "status", ""), HEADER, ["line 3", "column 'status'", "no status"]),
    "running before the end": (_edit(ROWS, 3, "status", "running"), HEADER,
                               ["line 3", "column 'status'", "only a plan's last action"]),
    "non-numeric reading": (_edit(ROWS, 2, "vision(cup1).similarity", "abc"), HEADER,
                            ["line 2", "column 'vision(cup1).similarity'", "not a finite number"]),
    "symbol out of range": (_edit(ROWS, 4, "gripper.pressure", "7"), HEADER,
                            ["line 4", "column 'gripper.pressure'", "out of range", "0..2"]),
    "unknown symbol": (_edit(ROWS, 4, "external.scene", "weird"), HEADER,
                       ["line 4", "column 'external.scene'", "weird", "consistent"]),
    "bad truth": (_edit(ROWS, 5, "truth.gripper", "2"), HEADER, ["line 5", "column 'truth.gripper'"]),
    "missing column": ([",".join(r.split(",")[:9] + r.split(",")[10:]) for r in ROWS],
                       ",".join(HEADER.split(",")[:9] + HEADER.split(",")[10:]),
                       ["missing column 'gripper.pressure'", "plan 'a'", "line 2"]),
    "missing required column": ([",".join(r.split(",")[1:]) for r in ROWS], HEADER.split(",", 1)[1],
                                ["missing column 'plan'"]),
    "gap in steps": (ROWS[:2] + ROWS[3:], HEADER,
                     ["line 4", "column 'step'", "step 3 follows step 1", "step 2 is missing"]),
    "duplicate step": (ROWS[:2] + [ROWS[1]] + ROWS[2:], HEADER, ["line 4", "column 'step'", "step 1 follows step 1"]),
    "interleaved plans": (ROWS[:4] + ROWS[4:5] + [ROWS[3].replace("a,3", "a,4")], HEADER,
                          ["line 7", "column 'plan'", "plan 'a' appears again", "line 2"]),
    "unknown class": (_edit(ROWS, 2, "objects", "cup1:mug"), HEADER, ["line 2", "column 'objects'", "'mug'"]),
    "bad objects cell": (_edit(ROWS, 2, "objects", "cup1=cup"), HEADER, ["line 2", "column 'objects'", "name:class"]),
    "objects differ": (_edit(ROWS, 3, "objects", "cup2:cup"), HEADER, ["line 3", "column 'objects'", "differs"]),
    "reading of another plan's object": (
        ROWS, HEADER.replace("external.scene", "vision(cup2).similarity"),
        ["line 2", "column 'vision(cup2).similarity'", "has no object 'cup2'"]),
    "unknown failure type": (ROWS, HEADER.replace("external.scene", "vison.scene"),
                             ["column 'vison.scene'", "unknown failure type 'vison'"]),
    "unknown channel": (ROWS, HEADER.replace("external.scene", "external.sceen"),
                        ["column 'external.sceen'", "no channel 'sceen'"]),
    "object missing on bound type": (ROWS, HEADER.replace("vision(cup1).size_conflict", "vision.size_conflict"),
                                     ["column 'vision.size_conflict'", "bound to an object"]),
    "wrong cell count": (ROWS[:1] + [ROWS[1] + ",x"] + ROWS[2:], HEADER, ["line 3", "16 cells", "15 columns"]),
    "non-integer step": (_edit(ROWS, 3, "step", "1.5"), HEADER, ["line 3", "column 'step'", "not an integer"]),
    "empty plan id": (_edit(ROWS, 3, "plan", ""), HEADER, ["line 3", "column 'plan'", "empty plan id"]),
    "header only": ([], HEADER, ["no data rows"]),
}


@pytest.mark.parametrize("case", sorted(BAD_LOGS))
def test_malformed_logs_give_one_line_errors(tmp_path, capsys, case):
    rows, header, pieces = BAD_LOGS[case]
    log = _write(tmp_path, rows, header)
    out = tmp_path / "t.npz"
    assert main(["import", "--spec", str(SPEC), "--log", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {log}: ") and "\n" not in err, err
    for piece in pieces:
        assert piece in err, (piece, err)
    assert not out.exists()


@pytest.mark.parametrize("content, piece", [(b"", "file is empty"), (b"\xff\xfe\x00bad", "not UTF-8")])
def test_unreadable_logs(tmp_path, content, piece):
    p = tmp_path / "log.csv"
    p.write_bytes(content)
    with pytest.raises(LogError, match=piece):
        read_table(p)


def test_unknown_log_suffix(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("plan\n")
    with pytest.raises(LogError, match="unknown log format '.txt'"):
        read_table(p)


def test_object_names_must_fit_the_plans(tmp_path):
    spec = load_spec_file(SPEC)
    tr = import_log(read_table(_write(tmp_path)), spec).traces
    for bad in ((("cup1",),), ((), ("cup1",)), (("cup1",), (3,))):
        with pytest.raises(ValueError, match="traces.object_names"):
            save_traces(tmp_path / "t.npz", tr._replace(object_names=bad), spec)


def test_parquet_without_pyarrow_is_a_clear_error(tmp_path, monkeypatch):
    import builtins
    real_import = builtins.__import__

    def no_arrow(name, *args, **kwargs):
        if name.startswith("pyarrow"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)
    monkeypatch.setattr(builtins, "__import__", no_arrow)
    p = tmp_path / "log.parquet"
    p.write_bytes(b"PAR1")
    with pytest.raises(LogError, match=r"pip install 'hhmm-fi\[parquet\]'"):
        read_table(p)


# ---- spec files ------------------------------------------------------------------------------------

def test_spec_file_toml_and_json_agree(tmp_path):
    import tomllib
    spec = load_spec_file(SPEC)
    doc = tomllib.loads(SPEC.read_text())
    (tmp_path / "s.json").write_text(json.dumps(doc))
    assert load_spec_file(tmp_path / "s.json") == spec
    assert Spec.from_dict(spec.to_dict()) == spec
    assert spec.action_types == ("move_to_obj", "move_to_loc", "pick_up", "put_down")
    assert [f.name for f in spec.failure_types] == ["vision", "localization", "gripper", "external"]
    sim = spec.failure_types[0].channels[0]
    assert sim.thresholds == (0.5, 0.8) and sim.nominal_high and sim.symbols == ("high", "medium", "low")
    assert spec.relation_matrix().tolist() == paper_spec().relation_matrix().tolist()
    assert spec.action_takes_object().tolist() == [True, False, True, True]


def test_paper_spec_fingerprint_unchanged():
    """Spec gained optional fields; files written before carry these fingerprints and must still load."""
    assert paper_spec().fingerprint() == "5f10a209a9e6e16f"
    assert paper_spec(vision_by_class=True).fingerprint() == "5738a91103355c94"


def _brute_symbol(thresholds, nominal_high, x):
    edges = [-np.inf, *thresholds, np.inf]
    b = next(i for i in range(len(edges) - 1) if edges[i] <= x < edges[i + 1])
    return len(thresholds) - b if nominal_high else b


@pytest.mark.parametrize("nominal_high", [False, True])
def test_discretise_matches_the_bins(nominal_high):
    ch = ChannelSpec("c", ("a", "b", "c", "d"), (-1.0, 0.0, 2.5), nominal_high)
    for x in (-5, -1.0000001, -1, -0.5, 0, 1e-9, 2.4999, 2.5, 3, 1e9):
        assert ch.discretise(x) == _brute_symbol(ch.thresholds, nominal_high, x), x
        assert channel_symbol(ch, str(x)) == ch.discretise(x)
    assert channel_symbol(ch, "c") == 2 and channel_symbol(ch, "") == -1 and channel_symbol(ch, None) == -1
    assert channel_symbol(ch, float("nan")) == -1
    for bad in ("inf", "nan", "x"):
        with pytest.raises(ValueError, match="not a finite number"):
            channel_symbol(ch, bad)


def test_custom_object_action(tmp_path):
    """An action type of your own that takes an object: its rows need a declared object and relate to it."""
    spec = spec_from_document({
        "object_classes": ["cup"],
        "actions": {"pour": {"object": True, "relates_to": ["vision", "gripper"]},
                    "wait": {"relates_to": []}},
        "failure_types": {"vision": {"per_object": True, "channels": {"seen": {"symbols": ["yes", "no"]}}},
                          "gripper": {"channels": {"tilt": {"thresholds": [10.0]}}}}})
    assert spec.failure_types[1].channels[0].symbols == ("<10", ">=10")
    log = _write(tmp_path, ["p,pour,c1,,c1:cup,yes,3", "p,pour,c1,failure,,no,12", "p,wait,,success,,no,40"],
                 "plan,action,target,status,objects,vision(c1).seen,gripper.tilt")
    b = import_log(read_table(log), spec).traces.batch
    np.testing.assert_array_equal(np.asarray(b.action_object)[0, :2], [0, -1])
    np.testing.assert_array_equal(np.asarray(b.symbols)[0, :3, :2, 0], [[0, 0], [1, 1], [-1, -1]])
    bad = _write(tmp_path, ["p,pour,c2,success,c1:cup,yes,3"],
                 "plan,action,target,status,objects,vision(c1).seen,gripper.tilt")
    with pytest.raises(LogError, match="column 'target'"):
        import_log(read_table(bad), spec)


BAD_SPECS = [
    ({"actions": {}, "failure_types": {}, "colour": 1}, "unknown key 'colour'"),
    ({"failure_types": {"g": {"channels": {"c": {"symbols": ["a", "b"]}}}}}, "missing key 'actions'"),
    ({"actions": {"a": {"relates_to": ["x"]}}, "failure_types": {"g": {"channels": {"c": {"symbols": ["a", "b"]}}}}},
     "actions.a.relates_to: unknown failure type 'x'"),
    ({"actions": {"a": {"relates_to": []}}, "failure_types": {"g": {"channels": {"c": {"thresholds": [2, 1]}}}}},
     "failure_types.g.channels.c.thresholds: must be strictly increasing"),
    ({"actions": {"a": {"relates_to": []}},
      "failure_types": {"g": {"channels": {"c": {"thresholds": [1], "symbols": ["a", "b", "c"]}}}}},
     "1 thresholds make 2 symbols, but 'symbols' lists 3"),
    ({"actions": {"a": {"relates_to": []}}, "failure_types": {"g": {"channels": {}}}},
     "failure_types.g.channels: give at least one channel"),
    ({"actions": {"a": {"relates_to": []}}, "failure_types": {"g": {"channels": {"c": {"symbols": ["a"]}}}}},
     "at least 2 symbols"),
    ({"actions": {"a": {"relates_to": [], "object": True}},
      "failure_types": {"g": {"channels": {"c": {"symbols": ["a", "b"]}}}}}, "object_classes"),
    ({"actions": {"a": {"relates_to": []}},
      "failure_types": {"g": {"per_object": "yes", "channels": {"c": {"symbols": ["a", "b"]}}}}},
     "failure_types.g.per_object: expected true or false"),
    ({"actions": {"a.b": {"relates_to": []}}, "failure_types": {"g": {"channels": {"c": {"symbols": ["a", "b"]}}}}},
     "not a valid name"),
]


@pytest.mark.parametrize("doc, piece", BAD_SPECS)
def test_bad_spec_files_name_the_key(tmp_path, doc, piece):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError) as e:
        load_spec_file(p)
    assert str(e.value).startswith(f"{p}: ") and piece in str(e.value)


def test_bad_spec_file_syntax(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("object_classes = [\n")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        load_spec_file(p)
    with pytest.raises(FileFormatError, match="ends in .toml or .json"):
        load_spec_file(LOG)


# ---- run --traces: the split and its refusals ---------------------------------------------------

def test_run_traces_parts_and_refusals(tmp_path, capsys):
    from experiments.importer import imported_parts
    spec = load_spec_file(SPEC)
    imp = import_log(read_table(LOG), spec)
    path = save_traces(tmp_path / "all.npz", imp.traces, spec, provenance={"plan_ids": imp.plan_ids})
    got_spec, parts = imported_parts(str(path), None, seed=0)
    assert got_spec == spec and [len(parts[w][1]) for w in ("train", "heldout")] == [6, 6]
    train, held = split_traces(imp.traces, seed=0)
    assert parts["heldout"][1] == [imp.plan_ids[i] for i in held]
    assert parts["heldout"][0].object_names == tuple(imp.traces.object_names[i] for i in held)
    # a separate held-out file: all of --traces trains
    _, parts = imported_parts(str(path), str(path), seed=0)
    assert [len(parts[w][1]) for w in ("train", "heldout")] == [12, 12]
    # unlabelled held-out plans cannot be evaluated: refused before a run folder exists
    bare = imp.traces._replace(labels=type(imp.traces.labels)(*(np.full_like(x, -1) for x in imp.traces.labels)))
    unlabelled = save_traces(tmp_path / "bare.npz", bare, spec)
    with pytest.raises(FileFormatError, match="no ground truth"):
        imported_parts(str(unlabelled), None, seed=0)
    assert main(["run", "--traces", str(unlabelled), "--out", str(tmp_path / "run")]) == 2
    assert "no ground truth" in capsys.readouterr().err and not (tmp_path / "run").exists()
    capsys.readouterr()
    assert main(["run", "--heldout-traces", str(path), "--out", str(tmp_path / "run")]) == 2
    assert "needs --traces" in capsys.readouterr().err


def test_import_has_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["import", "--help"])
    assert e.value.code == 0 and "--spec" in capsys.readouterr().out
