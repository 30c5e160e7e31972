"""Safe with a user's own data (issue 14): run folders, locks, chunk keys, atomic writes, provenance."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments.runfolder import RunFolder, RunFolderError
from hhmm_jax import fileio
from hhmm_jax.fileio import atomic_write, atomic_write_json

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT_VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
CFG = {"seed": 0}


def _python(script: str, *args, **kw) -> subprocess.Popen:
    """A child Python running ``script`` from the repository root (CPU JAX)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(script), *map(str, args)], env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _write_text(path, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text.encode()))


def _fake_run(path, config=CFG, **kw) -> RunFolder:
    """A finished run of two fake steps: a top-level JSON and a file in a subfolder."""
    run = RunFolder(path, config, **kw)
    run.step("one", lambda: str(atomic_write_json(run.file("result.json"), {"x": 1})), log=lambda _: None)
    run.step("two", lambda: str(_write_text(run.file("chunks/part_0.txt"), "p")), log=lambda _: None)
    run.finish()
    return run


def _tree(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}


# ---- 1. --overwrite deletes only what a run wrote --------------------------------------------------

@pytest.mark.parametrize("flag", ["overwrite", "resume"])
def test_a_folder_that_is_not_a_run_folder_is_never_touched(tmp_path, flag):
    p = tmp_path / "P"
    p.mkdir()
    (p / "thesis.tex").write_text("x")
    with pytest.raises(RunFolderError, match=r"P: not a run folder .*thesis\.tex.*new or empty --out"):
        RunFolder(p, CFG, **{flag: True})
    assert _tree(p) == {"thesis.tex"} and (p / "thesis.tex").read_text() == "x"     # not even a .lock


@pytest.mark.parametrize("content", [".x.tex.abcdefgh.tmp", "empty_subfolder/"])
def test_hidden_or_temp_like_files_and_empty_folders_count_as_content(tmp_path, content):
    p = tmp_path / "P"
    p.mkdir()
    if content.endswith("/"):
        (p / content).mkdir()
    else:
        (p / content).write_text("mine")
    with pytest.raises(RunFolderError, match="not a run folder"):
        RunFolder(p, CFG, overwrite=True)
    assert _tree(p) == {content.rstrip("/")}


def test_overwrite_of_the_working_directory_is_refused(tmp_path, monkeypatch):
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RunFolderError, match="not a run folder"):
        RunFolder(".", CFG, overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_overwrite_removes_the_runs_files_and_refuses_if_others_are_there(tmp_path):
    d = tmp_path / "D"
    _fake_run(d)
    manifest = json.loads((d / "manifest.json").read_text())
    assert manifest["files"] == ["chunks/part_0.txt", "result.json"]
    (d / "chunks" / "mine.txt").write_text("mine")
    before = _tree(d)
    with pytest.raises(RunFolderError, match=r"D: holds files the run did not write \(chunks/mine\.txt\)"):
        RunFolder(d, {"seed": 1}, overwrite=True)
    assert _tree(d) == before                                 # nothing deleted
    (d / "chunks" / "mine.txt").unlink()
    (d / "my_empty_folder").mkdir()
    run = RunFolder(d, {"seed": 1}, overwrite=True)
    assert _tree(d) == {".lock", "manifest.json", "my_empty_folder"}   # the run's files and folder are gone
    assert run.manifest["files"] == [] and run.manifest["steps"] == {} and run.manifest["config"] == {"seed": 1}
    run.close()


def test_overwrite_refuses_a_manifest_without_a_file_list(tmp_path):
    d = tmp_path / "D"
    _fake_run(d)
    m = json.loads((d / "manifest.json").read_text())
    del m["files"]                                            # as an older version wrote it
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(RunFolderError, match="does not list the files"):
        RunFolder(d, CFG, overwrite=True)
    assert (d / "result.json").exists()


def test_a_manifest_listing_paths_outside_the_folder_deletes_nothing_there(tmp_path):
    d, outside = tmp_path / "D", tmp_path / "keep.txt"
    outside.write_text("mine")
    _fake_run(d)
    m = json.loads((d / "manifest.json").read_text())
    m["files"] += ["../keep.txt", str(outside)]
    (d / "manifest.json").write_text(json.dumps(m))
    RunFolder(d, CFG, overwrite=True).close()
    assert outside.read_text() == "mine"


def test_a_killed_runs_files_are_listed_and_its_lock_is_gone(tmp_path):
    """A run killed mid-step: its file is in the manifest before it landed, and its lock died with it."""
    d = tmp_path / "D"
    child = _python("""
        import sys
        from experiments.runfolder import RunFolder
        from hhmm_jax.fileio import atomic_write
        run = RunFolder(sys.argv[1], {"seed": 0})
        atomic_write(run.file("chunks/part_0.txt"), lambda fh: fh.write(b"p"))
        print("holding", flush=True)
        sys.stdin.readline()
    """, d)
    try:
        assert child.stdout.readline().strip() == "holding", child.stderr.read()
        with pytest.raises(RunFolderError, match=r"another run is writing .*D"):
            RunFolder(d, CFG, resume=True)                    # 2. a second writer is refused at once
    finally:
        child.kill()
        child.wait()
    assert json.loads((d / "manifest.json").read_text())["files"] == ["chunks/part_0.txt"]
    RunFolder(d, CFG, overwrite=True).close()                # the dead run's lock does not block
    assert _tree(d) == {".lock", "manifest.json"}


# ---- 2. one writer per run folder, chunks keyed by all their inputs ------------------------------

def test_a_second_writer_in_the_same_process_is_refused_until_the_first_finishes(tmp_path):
    d = tmp_path / "D"
    first = RunFolder(d, CFG)
    _write_text(first.file("a.txt"), "a")
    for kw in ({"overwrite": True}, {"resume": True}):
        with pytest.raises(RunFolderError, match="another run is writing"):
            RunFolder(d, CFG, **kw)
    assert (d / "a.txt").read_text() == "a"
    first.finish()
    RunFolder(d, CFG, resume=True).close()


def test_a_failed_open_releases_the_lock(tmp_path):
    d = tmp_path / "D"
    _fake_run(d)
    with pytest.raises(RunFolderError, match="another configuration"):
        RunFolder(d, {"seed": 5}, resume=True)
    RunFolder(d, CFG, resume=True).close()


@pytest.fixture(scope="module")
def fleet_stub():
    """``mjx_env.fleet`` with a stand-in for the MJX rollout: traces tagged with the chunk's seed."""
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import sample
    from hhmm_jax.spec import paper_spec
    from hhmm_jax.traces import Traces
    from mjx_env import fleet
    spec = paper_spec()
    base = sample(jax.random.key(0), spec, default_params(spec), 4, max_objects=1)
    base = Traces(type(base.batch)(*map(np.asarray, base.batch)), type(base.labels)(*map(np.asarray, base.labels)), {})
    calls = []

    def fake_simulate(k, plans, faults, config, spec, seed):
        calls.append(seed)
        return Traces(base.batch, base.labels, {"seed": np.full(len(plans), seed, np.int64)})
    return fleet, fake_simulate, calls


def test_a_cached_chunk_is_reused_only_for_the_same_key(tmp_path, monkeypatch, fleet_stub):
    from hhmm_jax.spec import paper_spec
    from hhmm_jax.traces import load_traces
    from mjx_env.env import SimConfig
    from mjx_env.faults import FaultRates
    fleet, fake, calls = fleet_stub
    monkeypatch.setattr(fleet, "simulate", fake)
    calls.clear()

    def run(seed, out=tmp_path, **kw):
        kw = {"n_robots": 8, "chunk_size": 4, "progress": False, **kw}
        return fleet.simulate_fleet(jax.random.PRNGKey(seed), out_dir=out, **kw).extras["seed"]

    a = run(0)
    assert len(calls) == 2
    np.testing.assert_array_equal(run(0), a)                  # same key: both chunks reused
    assert len(calls) == 2
    b = run(1)                                                # another seed: recomputed, not seed 0's fleet
    assert len(calls) == 4 and not np.array_equal(a, b)
    np.testing.assert_array_equal(b, run(1, out=None))
    _, _, prov = load_traces(tmp_path / "chunk_00000.npz")
    assert prov["seed"] == int(b[0])
    assert prov["chunk_key"] == fleet.chunk_key(jax.random.PRNGKey(1), 0, 4, SimConfig(), FaultRates(),
                                                paper_spec(), 1, 1)
    for change in ({"rates": FaultRates(vision=0.5)}, {"max_objects": 2}, {"config": SimConfig(n_steps=400)}):
        n = len(calls)
        run(1, **change)
        assert len(calls) == n + 2, change                    # a different input never reuses a chunk


def test_chunk_key_names_every_input():
    from hhmm_jax.spec import paper_spec
    from mjx_env import fleet
    from mjx_env.env import SimConfig
    from mjx_env.faults import FaultRates
    args = (jax.random.PRNGKey(3), 2, 16, SimConfig(), FaultRates(), paper_spec(), 1, 2)
    key = fleet.chunk_key(*args)
    assert json.loads(json.dumps(key)) == key
    assert fleet.chunk_key(jax.random.key(3), *args[1:])["key"] == key["key"]    # typed or raw: same key data
    for i, other in enumerate((jax.random.PRNGKey(4), 3, 8, SimConfig(n_steps=400), FaultRates(gripper=0.5))):
        assert fleet.chunk_key(*args[:i], other, *args[i + 1:]) != key, i


def test_a_changed_simulator_source_recomputes_a_cached_chunk(tmp_path, monkeypatch, fleet_stub):
    fleet, fake, calls = fleet_stub
    monkeypatch.setattr(fleet, "simulate", fake)
    calls.clear()

    def run():
        fleet.simulate_fleet(jax.random.PRNGKey(0), n_robots=4, chunk_size=4, out_dir=tmp_path, progress=False)
        return len(calls)

    assert run() == 1 and run() == 1                          # same sources: reused
    monkeypatch.setattr(fleet, "simulator_source_hash", lambda: "0" * 64)
    assert run() == 2                                         # an edited simulator: recomputed


def test_the_simulator_source_hash_covers_its_python_files_and_assets(tmp_path):
    from mjx_env import fleet
    (tmp_path / "assets").mkdir()
    (tmp_path / "env.py").write_text("x = 1\n")
    (tmp_path / "assets" / "robot.xml").write_text("<mujoco/>")
    (tmp_path / "notes.txt").write_text("not a source")
    h = fleet.simulator_source_hash.__wrapped__
    base = h(tmp_path)
    assert base == h(tmp_path) and len(base) == 64
    (tmp_path / "notes.txt").write_text("still not a source")
    assert h(tmp_path) == base
    for edit in (tmp_path / "env.py", tmp_path / "assets" / "robot.xml"):
        old = edit.read_text()
        edit.write_text(old + " ")
        assert h(tmp_path) != base, edit.name
        edit.write_text(old)
    assert fleet.simulator_source_hash() == h(fleet.SOURCE_ROOT)


def test_a_run_folder_of_mjx_fleets_is_keyed_by_the_simulator_sources(monkeypatch):
    from experiments import pipeline
    from mjx_env import fleet
    cfg = pipeline.RunConfig(scale="tiny")
    key = pipeline.folder_config(cfg, imported=False)
    assert key == {**cfg.to_dict(), "simulator_sources": fleet.simulator_source_hash()}
    monkeypatch.setattr(fleet, "simulator_source_hash", lambda: "0" * 64)
    assert pipeline.folder_config(cfg, imported=False) != key
    assert pipeline.folder_config(cfg, imported=True) == cfg.to_dict()       # imported traces: no simulator
    model = dataclasses.replace(cfg, source="model")
    assert pipeline.folder_config(model, imported=False) == model.to_dict()


# ---- 12. every write is atomic, respects the umask, and leaves no temp file ----------------------

FULL_DISK = """
    import json, resource, signal, sys
    from pathlib import Path
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)        # a too-large write fails with EFBIG instead
    from experiments import metrics, plots, report
    from hhmm_jax import fileio
    d = Path(sys.argv[1])
    writers = {
        "metrics.csv": lambda p: metrics.write_csv(p, [{"a": "x" * 100, "b": i} for i in range(200)]),
        "report.html": lambda p: report.write_html_report(p, "t", [report.Section("h", "y" * 20000, [])]),
        "threshold.png": lambda p: plots.save_png(plots.plot_threshold_curves([0.1, 0.5, 0.9], {"m": [0.2, 0.5, 0.7]}), p),
        "per_class.csv": lambda p: fileio.atomic_write_csv(p, [{"a": "z" * 100}] * 200, ["a"]),
        "summary.json": lambda p: fileio.atomic_write_text(p, json.dumps({"a": "w" * 20000})),
    }
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, hard))  # the "disk" is full after 4 KiB
    failed = {}
    for name, write in writers.items():
        try:
            write(d / name)
            failed[name] = False
        except OSError:
            failed[name] = True
        except Exception as e:
            failed[name] = repr(e)
    print(json.dumps(failed))
"""


def test_a_full_disk_leaves_the_old_file_whole_and_no_temp_file(tmp_path):
    names = ["metrics.csv", "report.html", "threshold.png", "per_class.csv", "summary.json"]
    for n in names:
        (tmp_path / n).write_text("old\n")
    child = _python(FULL_DISK, tmp_path)
    out, err = child.communicate(timeout=120)
    assert child.returncode == 0, err
    for n in names:
        assert (tmp_path / n).read_text() == "old\n", n        # never truncated or half-written
    assert _tree(tmp_path) == set(names)                       # no temp file left behind
    assert json.loads(out.strip().splitlines()[-1]) == {n: True for n in names}   # and the writer said so


UCI_DATA = Path(os.environ.get("HHMM_UCI_DATA") or ROOT / ".." / "shared" / "data" / "uci-robot-execution-failures")


@pytest.mark.skipif(not (UCI_DATA / "lp1.data").is_file(), reason=f"UCI data not found at {UCI_DATA}")
def test_the_uci_study_writes_through_the_atomic_helpers(tmp_path, monkeypatch):
    from experiments import uci_study
    from hhmm_jax import provenance
    written, real = [], fileio.atomic_write
    monkeypatch.setattr(fileio, "atomic_write", lambda path, *a, **kw: written.append(Path(path).name)
                        or real(path, *a, **kw))
    uci_study.run_uci_study(UCI_DATA, tmp_path, seed=0, n_folds=2, problems=["lp1"], lp4_lp5=False, repeats=1,
                            n_iter=2, bins=(4,), thresholds=("quantile",), n_estimators=5,
                            baselines=("random_forest", "majority"))
    assert set(written) == {p.name for p in tmp_path.iterdir()} >= {"summary.json", "uci.md", "per_class.csv",
                                                                  "predictions.csv", "confusion_lp1.png"}
    assert json.loads((tmp_path / "summary.json").read_text())["written_by"] == provenance.environment_info()


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_written_files_follow_the_umask(tmp_path, umask):
    from experiments import metrics, plots, report
    old = os.umask(umask)
    try:
        paths = [atomic_write_json(tmp_path / "a.json", {}), _write_text(tmp_path / "b.txt", "b"),
                 metrics.write_csv(tmp_path / "c.csv", [{"a": 1}]),
                 report.write_html_report(tmp_path / "d.html", "t", []),
                 plots.save_png(plots.plot_threshold_curves([0.2, 0.5], {"m": [0.4, 0.5]}), tmp_path / "e.png")]
    finally:
        os.umask(old)
    for p in paths:
        assert (p.stat().st_mode & 0o777) == 0o666 & ~umask, p


def test_reading_the_umask_leaves_it_unchanged():
    old = os.umask(0o027)
    try:
        assert fileio.current_umask() == 0o027 and fileio.current_umask() == 0o027
        assert os.umask(0o027) == 0o027
    finally:
        os.umask(old)


def test_opening_a_run_folder_removes_stale_temp_files_only(tmp_path):
    d = tmp_path / "D"
    _fake_run(d)
    stale = [d / ".metrics.csv.k3_x9a0b.tmp", d / "chunks" / ".chunk_00000.npz.abcdefgh.tmp"]
    for p in stale:
        p.write_text("half")
    m = json.loads((d / "manifest.json").read_text())
    m["files"].append("notes.tmp")                            # (listed, so the folder stays usable)
    (d / "manifest.json").write_text(json.dumps(m))
    (d / "notes.tmp").write_text("not ours by name")
    RunFolder(d, CFG, resume=True).close()
    assert not any(p.exists() for p in stale)
    assert (d / "notes.tmp").exists() and (d / "result.json").exists()


def test_the_reports_file_list_has_no_temp_or_lock_file(tmp_path):
    from experiments.report_main import write_main_report
    d = tmp_path / "D"
    run = RunFolder(d, CFG)
    atomic_write_json(run.file("metrics.json"), {"config": {}, "n_heldout": 0, "n_cases": 0, "methods": {},
                                                 "summary": []})
    (d / ".cases.csv.abcd1234.tmp").write_text("half")
    html = write_main_report(d, None, {}, {}, None, None).read_text()
    files = html[html.index('id="files"'):]
    assert "metrics.json" in files and ".tmp" not in files and ".lock" not in files
    run.close()


# ---- 16. every file says who wrote it -------------------------------------------------------------

def test_environment_info_names_the_versions_and_the_device():
    import hhmm_jax
    from hhmm_jax import provenance
    info = provenance.environment_info()
    assert set(info) == {"hhmm_fi", "jax", "jaxlib", "mujoco", "mujoco_mjx", "numpy", "python", "device"}
    assert info["hhmm_fi"] == hhmm_jax.__version__ == PYPROJECT_VERSION
    assert info["jax"] == jax.__version__ and info["numpy"] == np.__version__
    assert info["device"].startswith(f"{jax.default_backend()}: {jax.devices()[0].device_kind}")
    assert f"hhmm-fi {PYPROJECT_VERSION}" in provenance.environment_line()


def test_the_version_falls_back_to_the_source_tree(monkeypatch):
    from hhmm_jax import provenance
    monkeypatch.setattr(provenance, "_installed", lambda name: None)
    provenance.package_version.cache_clear()
    try:
        assert provenance.package_version() == PYPROJECT_VERSION
    finally:
        provenance.package_version.cache_clear()


def test_hhmm_fi_version_flag(capsys):
    from experiments.cli import main
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"hhmm-fi {PYPROJECT_VERSION}"


def test_importing_hhmm_jax_and_reading_versions_does_not_load_mujoco():
    child = _python("""
        import sys
        import hhmm_jax
        from hhmm_jax.provenance import environment_info
        environment_info()
        print(hhmm_jax.__version__, "mujoco" in sys.modules)
    """)
    out, err = child.communicate(timeout=120)
    assert out.split() == [PYPROJECT_VERSION, "False"], err


def test_params_traces_manifest_report_and_png_record_the_writer(tmp_path):
    from PIL import Image

    from experiments import plots, report
    from hhmm_jax import provenance
    from hhmm_jax.params import default_params, load_params, save_params
    from hhmm_jax.sampling import sample
    from hhmm_jax.spec import paper_spec
    from hhmm_jax.traces import load_traces, save_traces
    info = provenance.environment_info()
    spec = paper_spec()
    save_params(tmp_path / "p.json", default_params(spec), spec, provenance={"method": "test"})
    assert json.loads((tmp_path / "p.json").read_text())["written_by"] == info
    assert load_params(tmp_path / "p.json", spec)[2] == {"method": "test"}        # the loader ignores it
    tr = sample(jax.random.key(1), spec, default_params(spec), 2, max_objects=1)
    save_traces(tmp_path / "t.npz", tr, spec, provenance={"seed": 1})
    with np.load(tmp_path / "t.npz") as z:
        assert json.loads(z["meta"].tobytes().decode())["written_by"] == info
    assert load_traces(tmp_path / "t.npz", spec)[2] == {"seed": 1}
    _fake_run(tmp_path / "run")
    assert json.loads((tmp_path / "run" / "manifest.json").read_text())["written_by"] == info
    html = report.write_html_report(tmp_path / "r.html", "t", [], footer="mine").read_text()
    assert "<p>mine</p>" in html and f"Written by {provenance.environment_line()}." in html
    png = plots.save_png(plots.plot_threshold_curves([0.2, 0.5], {"m": [0.4, 0.5]}), tmp_path / "f.png")
    assert Image.open(png).text["Software"] == provenance.environment_line()


def test_isolate_json_records_the_writer(tmp_path):
    from experiments.cli import main
    from hhmm_jax import provenance
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import sample
    from hhmm_jax.spec import paper_spec
    from hhmm_jax.traces import save_traces
    spec = paper_spec()
    save_traces(tmp_path / "t.npz", sample(jax.random.key(2), spec, default_params(spec), 3, max_objects=1), spec)
    assert main(["isolate", "--traces", str(tmp_path / "t.npz"), "--out", str(tmp_path / "iso.json")]) == 0
    assert json.loads((tmp_path / "iso.json").read_text())["written_by"] == provenance.environment_info()


def test_a_tiny_run_lists_every_file_it_wrote_and_can_be_replaced(tmp_path, monkeypatch):
    """End to end (generative source, ~10 s): every pipeline write is recorded, so --overwrite works."""
    from experiments.cli import main
    from hhmm_jax import provenance
    out = tmp_path / "r"
    monkeypatch.setenv("HHMM_UCI_DATA", str(tmp_path / "no-uci-data"))   # the default folder, missing: skipped
    args = ["run", "--scale", "tiny", "--source", "model", "--no-scenarios", "--out", str(out)]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and set(manifest["files"]) == _tree(out) - {".lock", "manifest.json"}
    assert json.loads((out / "metrics.json").read_text())["written_by"] == provenance.environment_info()
    assert not [p for p in _tree(out) if p.endswith(".tmp")]
    RunFolder(out, {"another": "run"}, overwrite=True).close()    # what `run --overwrite` does first
    assert _tree(out) == {".lock", "manifest.json"}
