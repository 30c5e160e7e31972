"""Every error a user can cause is one line ``error: ...`` with exit status 2, never a traceback.

Each case is a command line that must fail before (or instead of) the
expensive work; ``--debug`` shows the traceback.
"""

import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from hhmm_jax.params import default_params, save_params
from hhmm_jax.sampling import reference_spec
from hhmm_jax.traces import Labels, Traces, load_traces, save_traces

REPO = Path(__file__).resolve().parents[2]
SEED_MAX = 2**32 - 1


def _call(argv):
    """``main``'s exit status, argparse's included."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as e:
        return e.code


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Inputs for the bad command lines: good, unlabelled, empty and damaged files, a folder, a file."""
    d = tmp_path_factory.mktemp("inputs")
    f = {"t": d / "t.npz", "p": d / "p.json", "u": d / "u.npz", "z": d / "z.npz", "nf": d / "nf.npz",
         "rand": d / "random.bin", "dir": d / "folder", "full": d / "full", "file": d / "file.txt",
         "other": d / "other_spec.json"}
    assert _call(["simulate", "--source", "model", "--robots", 12, "--out", f["t"]]) == 0
    assert _call(["learn", "--traces", f["t"], "--method", "count", "--out", f["p"]]) == 0
    tr, spec, _ = load_traces(f["t"])
    blank = Labels(*(np.full_like(x, -1) for x in tr.labels))
    save_traces(f["u"], Traces(tr.batch, blank, tr.extras), spec)
    save_traces(f["z"], Traces(type(tr.batch)(*(x[:0] for x in tr.batch)), Labels(*(x[:0] for x in tr.labels)),
                               {k: v[:0] for k, v in tr.extras.items()}), spec)
    ok = np.flatnonzero(~(tr.batch.action_status == 1).any(1))
    assert len(ok) and len(ok) < len(tr.batch.step_mask)
    save_traces(f["nf"], Traces(type(tr.batch)(*(x[ok] for x in tr.batch)), Labels(*(x[ok] for x in tr.labels)),
                                {k: v[ok] for k, v in tr.extras.items()}), spec)
    f["rand"].write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    f["dir"].mkdir()
    f["full"].mkdir()
    (f["full"] / "summary.json").write_text("{}")
    f["file"].write_text("not a folder")
    save_params(f["other"], default_params(reference_spec()), reference_spec())
    return f


# (id, command line with {placeholders}: inputs of `files`, {new} a fresh folder; a substring of the error)
CASES = [
    # output paths: a folder where a file goes, a file where a folder goes, under a file, existing
    ("learn-out-is-folder", "learn --traces {t} --out {dir}", "is a folder"),
    ("learn-out-under-file", "learn --traces {t} --out {file}/p.json", "is a file, not a folder"),
    ("learn-out-exists", "learn --traces {t} --out {p}", "--overwrite"),
    ("simulate-out-is-folder", "simulate --source model --robots 2 --out {dir}", "is a folder"),
    ("simulate-out-under-file", "simulate --source model --out {file}/x/t.npz", "is a file, not a folder"),
    ("simulate-chunk-dir-is-file", "simulate --chunk-dir {file} --out {new}/t.npz", "--chunk-dir"),
    ("isolate-out-is-folder", "isolate --traces {t} --out {dir}", "is a folder"),
    ("isolate-out-under-file", "isolate --traces {t} --out {file}/i.json", "is a file, not a folder"),
    ("evaluate-out-is-file", "evaluate --traces {t} --out {file}", "is a file, not a folder"),
    ("evaluate-out-not-empty", "evaluate --traces {t} --out {full}", "not empty"),
    ("paper-out-is-file", "paper --out {file}", "is a file, not a folder"),
    ("paper-out-under-file", "paper --out {file}/sub", "is a file, not a folder"),
    ("uci-out-not-empty", "uci --data {dir} --out {full}", "not empty"),
    ("run-out-is-file", "run --scale tiny --out {file}", "is a file, not a folder"),
    ("run-out-under-file", "run --scale tiny --out {file}/r", "is a file, not a folder"),
    # input files: random bytes, a folder, missing, another specification, damaged
    ("learn-init-random-bytes", "learn --traces {t} --init {rand} --out {new}/p.json", "--init"),
    ("learn-init-folder", "learn --traces {t} --init {dir} --out {new}/p.json", "is a folder"),
    ("learn-init-missing", "learn --traces {t} --init {new}/none.json --out {new}/p.json", "not found"),
    ("learn-init-other-spec", "learn --traces {t} --init {other} --out {new}/p.json", "different specification"),
    ("isolate-params-random-bytes", "isolate --traces {t} --params {rand}", "--params"),
    ("evaluate-params-folder", "evaluate --traces {t} --params {dir} --out {new}/ev", "is a folder"),
    ("evaluate-counted-missing", "evaluate --traces {t} --counted-params {new}/c.json --out {new}/ev",
     "--counted-params"),
    ("paper-params-random-bytes", "paper --params {rand} --out {new}/paper", "--params"),
    ("learn-traces-random-bytes", "learn --traces {rand} --out {new}/p.json", "not a readable traces"),
    ("learn-traces-folder", "learn --traces {dir} --out {new}/p.json", "is a folder"),
    ("isolate-traces-missing", "isolate --traces {new}/none.npz", "not found"),
    ("learn-traces-are-params", "learn --traces {p} --out {new}/p.json", "not a readable traces"),
    # options out of range
    ("learn-seed-huge", "learn --traces {t} --seed 99999999999999999999 --out {new}/p.json", "seed"),
    ("simulate-seed-negative", "simulate --seed -1 --out {new}/t.npz", "seed"),
    ("evaluate-seed-2**32", f"evaluate --traces {{t}} --seed {SEED_MAX + 1} --out {{new}}/ev", "seed"),
    ("run-seed-not-a-number", "run --seed x --out {new}/r", "seed"),
    ("learn-tol-out-of-range", "learn --traces {t} --tol 2 --out {new}/p.json", "--tol"),
    ("learn-max-iter-zero", "learn --traces {t} --max-iter 0 --out {new}/p.json", "--max-iter"),
    # data that do not suit the command
    ("learn-count-unlabelled", "learn --traces {u} --method count --out {new}/p.json", "ground-truth labels"),
    ("learn-zero-plans", "learn --traces {z} --out {new}/p.json", "no plans"),
    ("learn-gradient-zero-plans", "learn --traces {z} --method gradient --out {new}/p.json", "no plans"),
    ("evaluate-unlabelled", "evaluate --traces {u} --out {new}/ev", "hhmm-fi isolate"),
    ("calibrate-unlabelled", "calibrate --traces {u} --out {new}/c.json", "ground-truth labels"),
    ("calibrate-no-failures", "calibrate --traces {nf} --out {new}/c.json", "no plan has a failed action"),
    ("calibrate-out-exists", "calibrate --traces {t} --out {p}", "--overwrite"),
    ("calibrate-params-random-bytes", "calibrate --traces {t} --params {rand} --out {new}/c.json", "--params"),
    ("isolate-calibration-random-bytes", "isolate --traces {t} --calibration {rand}", "--calibration"),
    ("isolate-calibration-is-params", "isolate --traces {t} --calibration {p}", "'hhmm_fi.calibration' file"),
    ("isolate-calibration-folder", "isolate --traces {t} --calibration {dir}", "is a folder"),
    ("isolate-calibration-paper-mode", "isolate --traces {t} --mode paper --calibration {p}", "--mode exact"),
    ("isolate-calibration-every", "isolate --traces {t} --at every --calibration {p}", "--at first or last"),
    ("evaluate-calibration-missing", "evaluate --traces {t} --calibration {new}/c.json --out {new}/ev",
     "--calibration"),
    ("evaluate-no-failures", "evaluate --traces {nf} --out {new}/ev", "no plan has a failed action"),
    # the UCI data
    ("uci-data-missing", "uci --data {new}/none --out {new}/u", "--data"),
    ("uci-data-is-file", "uci --data {file} --out {new}/u", "--data"),
    ("uci-data-without-files", "uci --data {dir} --out {new}/u", "missing"),
    ("run-uci-data-missing", "run --scale tiny --uci-data {new}/none --out {new}/r", "--uci-data"),
]


def _argv(template, files, new):
    return [w.format(new=new, **{k: str(v) for k, v in files.items()}) for w in template.split()]


def _assert_one_error_line(rc, err, expected):
    assert rc == 2, err
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    assert expected in lines[0], lines[0]


@pytest.mark.parametrize("template,expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_error_line(files, tmp_path, capsys, template, expected):
    rc = _call(_argv(template, files, tmp_path))
    _assert_one_error_line(rc, capsys.readouterr().err, expected)
    assert not (tmp_path / "p.json").exists() and not (tmp_path / "r").exists()   # nothing written


def _raise(code):
    def f(*args, **kwargs):
        raise OSError(code, os.strerror(code))
    return f


@pytest.mark.parametrize("code,expected", [(errno.ENOSPC, "free some disk space"), (errno.EROFS, "read-only"),
                                           (errno.EACCES, "permissions")])
def test_os_errors_while_writing(files, tmp_path, capsys, monkeypatch, code, expected):
    """A full disk, a read-only file system, no permission: the write fails, one line says why."""
    monkeypatch.setattr(os, "fsync", _raise(code))
    rc = _call(["learn", "--traces", files["t"], "--method", "count", "--out", tmp_path / "p.json"])
    _assert_one_error_line(rc, capsys.readouterr().err, expected)
    assert not (tmp_path / "p.json").exists()


def test_read_only_output_folder_checked_first(files, tmp_path, capsys, monkeypatch):
    """A folder we may not write in is refused before the work (os.access stands in: tests run as root)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro else real(p, mode, **kw))
    rc = _call(["learn", "--traces", files["t"], "--out", ro / "p.json"])
    _assert_one_error_line(rc, capsys.readouterr().err, "cannot write in")


def test_debug_shows_the_traceback(files, tmp_path, capsys):
    rc = _call(["--debug", "learn", "--traces", files["t"], "--init", files["rand"], "--out", tmp_path / "p.json"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" in err and "CLIError" in err
    assert err.splitlines()[-1].startswith("error: --init")


@pytest.mark.parametrize("argv,expected", [
    (["learn", "--traces", "{t}", "--seed", "99999999999999999999", "--out", "{new}/p.json"], "seed"),
    (["learn", "--traces", "{t}", "--out", "{dir}"], "is a folder"),
])
def test_end_to_end_exit_status(files, tmp_path, argv, expected):
    """The installed entry point (a real process): status 2, one line on stderr, nothing else."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    args = [w.format(new=tmp_path, **{k: str(v) for k, v in files.items()}) for w in argv]
    r = subprocess.run([sys.executable, "-m", "experiments.cli", *args], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error:") and expected in r.stderr, r.stderr
