"""benchmarks/calibration_breakdown.py: the ECE split by failure type and action, against a plain loop."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from benchmarks import calibration_breakdown as CB
from hhmm_jax.calibration import PlattMap, apply_platt, save_calibration
from hhmm_jax.params import default_params, save_params
from hhmm_jax.sampling import sample
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import save_traces

SPEC = paper_spec()
MAP = PlattMap(-0.5, 0.5, 10, 3)


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A two-seed run folder of model-sampled held-out plans with the hand-set CPTs as ``params_em.json``
    and a Platt map :data:`MAP` as ``calibration_em.json``."""
    root = tmp_path_factory.mktemp("calib") / "run"
    params = default_params(SPEC)
    for seed in (3, 4):
        folder = root / f"seed_{seed}"
        folder.mkdir(parents=True)
        tr = sample(jax.random.PRNGKey(seed), SPEC, params, 60)
        save_traces(folder / "traces_heldout.npz", tr, SPEC)
        for name in ("em", "hand"):
            save_params(folder / f"params_{name}.json", params, SPEC)
        save_calibration(folder / "calibration_em.json", MAP)
    return root


def _loop_ece(p, y, n_bins=10):
    """ECE by a plain loop: bins [j/B, (j+1)/B), the last closed."""
    total = 0.0
    for j in range(n_bins):
        lo, hi = j / n_bins, (j + 1) / n_bins
        inside = [(pi, yi) for pi, yi in zip(p, y) if lo <= pi < hi or (j == n_bins - 1 and pi == 1.0)]
        if inside:
            total += abs(sum(pi for pi, _ in inside) - sum(yi for _, yi in inside))
    return total / len(p)


def test_breakdown_matches_a_plain_loop_and_its_shares_add_up(run_folder):
    folders = CB.replicate_folders(run_folder)
    assert [f.name for f in folders] == ["seed_3", "seed_4"]
    per = [CB.folder_pairs(f, "exact_detection_raw", "em") for f in folders]
    pairs = {k: np.concatenate([d[k] for d in per]) for k in per[0]}
    res = CB.breakdown(pairs)
    assert res["pairs"] == len(pairs["p"]) > 0
    assert res["ece"] == pytest.approx(_loop_ece(pairs["p"].tolist(), pairs["y"].tolist()), abs=1e-12)
    assert sum(b["share"] for b in res["bins"]) == pytest.approx(res["ece"], abs=1e-12)
    assert sum(g["pairs"] for g in res["groups"]) == res["pairs"]
    assert sum(g["share"] for g in res["groups"]) >= res["ece"] - 1e-12      # |a + b| <= |a| + |b| per bin
    w = res["worst_group_wrong"]
    assert w["pairs"] == sum(w["true_causes"].values())
    assert w["moved_during_m_p10_p50_p90"] is None                          # model traces: no simulator state


def test_the_command_writes_json_and_markdown(run_folder, tmp_path, capsys):
    assert CB.main(["--runs", str(run_folder), "--out", str(tmp_path / "c")]) == 0
    doc = json.loads((tmp_path / "c.json").read_text())
    assert doc["schema_version"] == 1 and doc["params"] == "em_calibrated" and doc["method"] == "exact_detection"
    assert "share of ECE" in (tmp_path / "c.md").read_text() and "Largest share" in capsys.readouterr().out
    assert CB.main(["--runs", str(run_folder), "--method", "exact_hand", "--out", str(tmp_path / "h")]) == 0
    assert json.loads((tmp_path / "h.json").read_text())["params"] == "hand"


def test_the_headline_pairs_are_the_raw_pairs_through_the_folders_map(run_folder):
    folder = CB.replicate_folders(run_folder)[0]
    raw = CB.folder_pairs(folder, "exact_detection_raw", "em")
    mapped = CB.folder_pairs(folder, "exact_detection", "em_calibrated")
    np.testing.assert_allclose(mapped["p"], apply_platt(MAP, raw["p"]), rtol=1e-12)
    np.testing.assert_array_equal(mapped["y"], raw["y"])


def test_a_folder_without_traces_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit):
        CB.main(["--runs", str(tmp_path), "--out", str(tmp_path / "x")])
    assert "no traces_heldout.npz" in capsys.readouterr().err


def test_a_missing_parameter_file_is_a_one_line_error(run_folder, tmp_path, capsys):
    with pytest.raises(SystemExit):
        CB.main(["--runs", str(run_folder), "--method", "exact_counted", "--out", str(tmp_path / "x")])
    assert "params_counted.json: file not found" in capsys.readouterr().err
