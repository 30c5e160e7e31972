"""The UCI Robot Execution Failures study: loader, grouped CV, leakage, end to end.

The data are found through ``$HHMM_UCI_DATA`` or ``<repo>/../shared/data/
uci-robot-execution-failures``; every test that needs them skips with a
message when they are absent.
"""

import hashlib
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments import uci
from tests.reference_flat_em import flat_map_em

DATA = Path(os.environ.get(uci.DATA_ENV) or
            Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "uci-robot-execution-failures")
needs_data = pytest.mark.skipif(not (DATA / "lp1.data").is_file(),
                                reason=f"UCI data not found at {DATA} (set ${uci.DATA_ENV} to its directory)")


@pytest.fixture(scope="module")
def data():
    if not (DATA / "lp1.data").is_file():
        pytest.skip(f"UCI data not found at {DATA} (set ${uci.DATA_ENV})")
    return uci.load_uci(DATA)


def _copy(tmp_path) -> Path:
    d = tmp_path / "uci"
    shutil.copytree(DATA, d)
    for f in d.iterdir():
        f.chmod(0o644)
    return d


def _rewrite(d: Path, name: str, text: str, fix_sums: bool) -> None:
    (d / name).write_text(text)
    if fix_sums:
        lines = []
        for line in (d / "SHA256SUMS").read_text().splitlines():
            h, f = line.split()
            if f == name:
                h = hashlib.sha256((d / name).read_bytes()).hexdigest()
            lines.append(f"{h}  {f}")
        (d / "SHA256SUMS").write_text("\n".join(lines) + "\n")


# ---- loader ---------------------------------------------------------------------------------------

@needs_data
def test_loader_counts(data):
    assert data.traces.shape == (463, 15, 6) and data.traces.dtype.kind == "i"
    assert {p: int((data.source == p).sum()) for p in uci.PROBLEMS} == {
        "lp1": 88, "lp2": 47, "lp3": 47, "lp4": 117, "lp5": 164}
    assert len(set(data.ids)) == 251
    ids = {p: set(data.problem(p).ids) for p in uci.PROBLEMS}
    assert len(ids["lp2"] & ids["lp3"]) == 46
    assert len(ids["lp4"] & ids["lp5"]) == 116
    # identical readings <=> identical id
    for i in range(0, 463, 37):
        same = np.flatnonzero(data.ids == data.ids[i])
        assert all(np.array_equal(data.traces[j], data.traces[i]) for j in same)
    assert sorted(set(data.problem("lp4").labels)) == ["collision", "normal", "obstruction"]


@needs_data
def test_refinement_map(data):
    assert uci.refinement_map(data) == {
        "normal": "normal", "collision_in_tool": "collision", "collision_in_part": "collision",
        "bottom_collision": "collision", "bottom_obstruction": "obstruction"}


def test_missing_directory_is_a_clear_error(tmp_path):
    with pytest.raises(uci.UCIDataError, match="not found.*--uci-data"):
        uci.load_uci(tmp_path / "nowhere")


@needs_data
def test_checksum_mismatch_raises(tmp_path):
    d = _copy(tmp_path)
    text = (d / "lp3.data").read_text()
    _rewrite(d, "lp3.data", text.replace("\t-1", "\t-2", 1), fix_sums=False)
    with pytest.raises(uci.UCIDataError, match=r"lp3\.data: checksum mismatch"):
        uci.load_uci(d)
    uci.load_uci(d, verify=False)          # the edit itself is well-formed


@needs_data
@pytest.mark.parametrize("edit, message", [
    (lambda lines: lines[:3] + lines[4:], "has 14 sample lines, expected 15"),
    (lambda lines: lines[:2] + [lines[2] + "\t7"] + lines[3:], "expected 6 integers"),
    (lambda lines: lines[:2] + [lines[2].replace("-1", "x", 1)] + lines[3:], "non-integer reading"),
])
def test_malformed_record_raises(tmp_path, edit, message):
    d = _copy(tmp_path)
    lines = (d / "lp1.data").read_text().split("\n")
    _rewrite(d, "lp1.data", "\n".join(edit(lines)), fix_sums=True)
    with pytest.raises(uci.UCIDataError, match=r"lp1\.data:\d+: .*" + message):
        uci.load_uci(d)


def test_parse_records_rejects_samples_before_label():
    with pytest.raises(uci.UCIDataError, match="before any label"):
        uci.parse_records("\t1\t2\t3\t4\t5\t6\n")


# ---- grouped CV ---------------------------------------------------------------------------------------

@needs_data
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_grouped_folds_never_split_identical_traces(data, seed):
    # the whole data set: 463 records, 251 groups, heavy duplication across files
    folds = uci.grouped_stratified_folds(data.labels, data.ids, 5, seed)
    assert sorted(np.concatenate(folds).tolist()) == list(range(463))
    for test in folds:
        train = np.setdiff1d(np.arange(463), test)
        assert not set(data.ids[test]) & set(data.ids[train])
    # LP5 alone has within-file duplicates
    lp5 = data.problem("lp5")
    for test in uci.grouped_stratified_folds(lp5.labels, lp5.ids, 5, seed):
        train = np.setdiff1d(np.arange(len(lp5)), test)
        assert not set(lp5.ids[test]) & set(lp5.ids[train])
        # stratified: every class with >= 5 items appears in every test fold
        assert set(lp5.labels[test]) == set(lp5.labels)


def test_grouped_folds_synthetic():
    rng = np.random.default_rng(0)
    groups = rng.integers(0, 30, size=200).astype(str)
    labels = np.asarray([f"c{int(g) % 3}" for g in groups])
    folds = uci.grouped_stratified_folds(labels, groups, 4, 3)
    owner = {}
    for f, test in enumerate(folds):
        for g in groups[test]:
            assert owner.setdefault(g, f) == f
    with pytest.raises(ValueError, match="n_folds"):
        uci.grouped_stratified_folds(labels, groups, 31, 0)


# ---- discretiser -----------------------------------------------------------------------------------------

def test_discretiser_symbols_and_quantiles():
    rng = np.random.default_rng(0)
    tr = rng.integers(-50, 50, size=(20, 15, 6))
    d = uci.QuantileDiscretiser(4, "force_torque").fit(tr)
    s = d.transform(tr)
    assert s.shape == (20, 15, 8) and s.min() >= 0 and s.max() <= 3
    # roughly a quarter of the training values per symbol on each channel
    for c in range(8):
        frac = np.bincount(s[..., c].ravel(), minlength=4) / s[..., c].size
        assert np.all(np.abs(frac - 0.25) < 0.06)
    # out-of-range values land in the end bins
    far = d.transform(np.full((1, 15, 6), 10_000))
    assert np.all(far == 3)


@needs_data
def test_discretiser_fitted_on_training_fold_only(data, monkeypatch):
    lp1 = data.problem("lp1")
    seen = []
    real_fit = uci.QuantileDiscretiser.fit

    def spy(self, traces, ids=None):
        seen.append(np.asarray(traces).copy())
        return real_fit(self, traces, ids)

    monkeypatch.setattr(uci.QuantileDiscretiser, "fit", spy)
    cfg = uci.StudyConfig(seed=0, n_folds=3, n_iter=2)
    res = uci.run_problem(lp1, cfg)
    assert len(seen) == 3
    for fold, traces in zip(res["folds"], seen):
        test = np.asarray(fold["test"])
        fit_ids = {uci.trace_id(t) for t in traces}
        assert not fit_ids & set(lp1.ids[test])
        assert set(fold["discretiser_fitted_ids"]) == fit_ids == set(fold["train_ids"])
        train = np.setdiff1d(np.arange(len(lp1)), test)
        ref = uci.QuantileDiscretiser(cfg.n_bins, cfg.features).fit(lp1.traces[train])
        for e, r in zip(fold["edges"], ref.edges):
            np.testing.assert_array_equal(e, r)


# ---- metrics -----------------------------------------------------------------------------------------------

def test_wilson_and_report():
    lo, hi = uci.wilson_interval(8, 10)
    assert abs(lo - 0.4902) < 1e-3 and abs(hi - 0.9433) < 1e-3
    assert uci.wilson_interval(0, 0) == (0.0, 1.0)
    rep = uci.classification_report(["a", "a", "b", "c"], ["a", "b", "b", "b"], ["a", "b", "c"])
    assert rep["confusion"] == [[1, 1, 0], [0, 1, 0], [0, 1, 0]]
    assert rep["per_class"]["a"] == {"precision": 1.0, "recall": 0.5, "f1": pytest.approx(2 / 3), "support": 2}
    assert rep["per_class"]["b"]["precision"] == pytest.approx(1 / 3)
    assert rep["per_class"]["c"]["f1"] == 0.0 and rep["accuracy"] == 0.5


# ---- EM and scoring -------------------------------------------------------------------------------------------

def test_reference_em_likelihood_matches_engine_and_improves():
    # the oracle itself: its log-likelihood trace agrees with the engine's filter, and it climbs
    import jax.numpy as jnp
    from hhmm_jax.inference import filter_exact
    rng = np.random.default_rng(0)
    sym = rng.integers(0, 3, size=(12, 15, 2))
    sym[:6, :, 0] = 0                                   # some structure to learn
    spec = uci.flat_spec(2, 3)
    p0 = uci.init_params(spec, sym, rng)
    batch = uci.make_batch(sym, spec)
    p, ll = flat_map_em(p0, batch, n_iter=15)
    ref0 = float(np.asarray(filter_exact(p0, batch, dtype=jnp.float64).log_likelihood).sum())
    assert ll[0] == pytest.approx(ref0, abs=1e-8)
    ref1 = float(np.asarray(filter_exact(p, batch, dtype=jnp.float64).log_likelihood).sum())
    assert np.isfinite(ll).all() and ll[-1] > ll[0] + 1.0 and ref1 > ll[0]
    for a in (p.pi_up, p.pi_low, p.A_low, p.emission[0, :, :, :3]):
        np.testing.assert_allclose(np.asarray(a).sum(-1), 1.0, atol=1e-9)


@needs_data
def test_end_to_end_lp1_beats_majority(tmp_path):
    s = uci.run_uci_study(DATA, tmp_path, seed=0, n_folds=2, problems=["lp1"], hierarchical=False,
                          n_iter=8)
    e = s["problems"]["lp1"]
    h, b = e["hmm"], e["majority_baseline"]
    assert h["n"] == 88 and sum(m["support"] for m in h["per_class"].values()) == 88
    assert np.asarray(h["confusion"]).sum() == 88 and np.trace(h["confusion"]) == h["correct"]
    lo, hi = h["accuracy_ci95"]
    assert 0 <= lo <= h["accuracy"] <= hi <= 1
    # measured: ~0.8 vs 0.386 with these settings; the margin is far beyond fold noise
    assert h["accuracy"] > b["accuracy"] + 0.2
    for f in ("summary.json", "per_class.csv", "predictions.csv", "confusion_lp1.png"):
        assert (tmp_path / f).stat().st_size > 0


@needs_data
def test_hierarchical_lp4_lp5_well_formed(tmp_path):
    s = uci.run_uci_study(DATA, tmp_path, seed=1, n_folds=3, problems=["lp5"], hierarchical=True,
                          n_iter=5)
    h = s["problems"]["lp5"]["hierarchical_lp4_lp5"]
    assert h["n"] == 164 and np.asarray(h["confusion"]).shape == (5, 5)
    assert h["refinement_map"]["bottom_obstruction"] == "obstruction"
    assert 0 <= h["coarse_stage"]["accuracy"] <= 1
    assert (tmp_path / "confusion_lp4_lp5_hier.png").is_file()


def test_learning_em_agrees_with_reference_em():
    """The study's EM (learning.em) and the independent oracle are the same MAP Baum-Welch."""
    import jax.numpy as jnp
    from hhmm_jax.inference import filter_exact
    rng = np.random.default_rng(1)
    sym = rng.integers(0, 3, size=(10, 15, 2))
    sym[:5, :, 1] = 2
    spec = uci.flat_spec(2, 3)
    p0 = uci.init_params(spec, sym, rng)
    batch = uci.make_batch(sym, spec)
    p_fb, ll_fb = flat_map_em(p0, batch, n_iter=6)
    p_le, ll_le = uci._fit_em(p0, batch, spec, 6)
    np.testing.assert_allclose(ll_le[:6], ll_fb, rtol=1e-8)
    lik = [float(np.asarray(filter_exact(p, batch, dtype=jnp.float64).log_likelihood).sum()) for p in (p_fb, p_le)]
    assert lik[0] == pytest.approx(lik[1], rel=1e-8)
