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

from experiments import uci, uci_study
from learning.flat import flat_spec
from tests.reference.flat_em import flat_map_em

DATA = Path(os.environ.get(uci.DATA_ENV) or
            Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "uci-robot-execution-failures")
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
    d = uci.Discretiser(4, "force_torque").fit(tr)
    s = d.transform(tr)
    assert s.shape == (20, 15, 8) and s.min() >= 0 and s.max() <= 3
    # roughly a quarter of the training values per symbol on each channel
    for c in range(8):
        frac = np.bincount(s[..., c].ravel(), minlength=4) / s[..., c].size
        assert np.all(np.abs(frac - 0.25) < 0.06)
    # out-of-range values land in the end bins
    far = d.transform(np.full((1, 15, 6), 10_000))
    assert np.all(far == 3)


def test_derivative_features():
    rng = np.random.default_rng(1)
    tr = rng.integers(-50, 50, size=(3, 15, 6))
    x, names = uci.features(tr, "force_torque_diff")
    assert x.shape == (3, 15, 14) and names[8:] == ("dFx", "dFy", "dFz", "dTx", "dTy", "dTz")
    np.testing.assert_array_equal(x[:, 0, 8:], 0)
    for t in range(1, 15):
        np.testing.assert_array_equal(x[:, t, 8:], tr[:, t] - tr[:, t - 1])
    np.testing.assert_allclose(x[..., 6], np.sqrt((tr[..., :3].astype(float) ** 2).sum(-1)))
    with pytest.raises(ValueError, match="unknown kind"):
        uci.features(tr, "fft")


def test_supervised_edges_separate_classes():
    # class a lives in [0, 10), b in [20, 30), c in [40, 50): two cuts, one in each gap
    rng = np.random.default_rng(2)
    v = np.concatenate([rng.uniform(0, 10, 60), rng.uniform(20, 30, 60), rng.uniform(40, 50, 60)])
    lab = np.repeat(["a", "b", "c"], 60)
    e = uci.supervised_edges(v, lab, 3)
    assert len(e) == 2 and 10 <= e[0] <= 20 and 30 <= e[1] <= 40
    assert len(uci.supervised_edges(v, lab, 8)) <= 7
    # on traces: the symbol tells the class apart where a quantile cut would not
    tr = np.zeros((6, 15, 6))
    tr[:3, :, 0], tr[3:, :, 0] = -5.0, 7.0
    d = uci.Discretiser(2, "components", "supervised").fit(tr, labels=["a"] * 3 + ["b"] * 3)
    s = d.transform(tr)
    assert np.all(s[:3, :, 0] == 0) and np.all(s[3:, :, 0] == 1)
    with pytest.raises(ValueError, match="labels"):
        uci.Discretiser(2, "components", "supervised").fit(tr)
    with pytest.raises(ValueError, match="thresholds"):
        uci.Discretiser(2, "components", "median").fit(tr)


def test_candidate_grid():
    g = uci.candidate_grid((4, 8), ("force_torque",), ("quantile", "supervised"))
    assert [c.name for c in g] == ["force_torque/quantile/4", "force_torque/supervised/4",
                                   "force_torque/quantile/8", "force_torque/supervised/8"]
    assert uci.CURRENT == uci.HMMConfig(4, "force_torque", "quantile")
    with pytest.raises(ValueError, match="bins"):
        uci.candidate_grid((1, 4))


TINY = dict(n_folds=3, repeats=1, bins=(4,), feature_kinds=("force_torque",), n_inner=2, n_iter=2,
            n_estimators=5, gaussian_states=2, baselines=("random_forest", "gaussian_hmm", "majority"))


@needs_data
def test_nested_selection_never_sees_the_test_fold(data, monkeypatch):
    """Every fit (outer, inner selection, baselines, discretisers) of outer fold f excludes fold f's test
    traces; inner validation traces come from the outer training fold only."""
    lp2 = data.problem("lp2")
    calls, fits, base = [], [], []
    real_score, real_fit, real_base = uci.hmm_fit_score, uci.Discretiser.fit, uci_study.run_baselines

    def spy_score(tr, ytr, idtr, te, *a, **k):
        calls.append((frozenset(idtr), frozenset(uci.trace_id(t) for t in te)))
        return real_score(tr, ytr, idtr, te, *a, **k)

    def spy_fit(self, traces, ids=None, labels=None):
        fits.append(frozenset(uci.trace_id(t) for t in traces))
        return real_fit(self, traces, ids, labels)

    def spy_base(tr, ytr, te, *a, **k):
        base.append((frozenset(uci.trace_id(t) for t in tr), frozenset(uci.trace_id(t) for t in te)))
        return real_base(tr, ytr, te, *a, **k)

    monkeypatch.setattr(uci, "hmm_fit_score", spy_score)
    monkeypatch.setattr(uci.Discretiser, "fit", spy_fit)
    monkeypatch.setattr(uci_study, "run_baselines", spy_base)
    cfg = uci_study.StudyConfig(**TINY)
    res = uci_study.run_problem(lp2, cfg, "lp2")
    assert fits == [c[0] for c in calls]                 # each discretiser saw its call's training traces only
    outer = [frozenset(lp2.ids[t]) for t in res["folds"][0]]
    assert len(base) == len(outer) and [b[1] for b in base] == outer
    # calls come fold by fold: current (outer), 2 candidates (quantile, supervised) x 2 inner folds, selected
    per_fold = 1 + len(cfg.grid) * cfg.n_inner + 1
    assert len(calls) == per_fold * len(outer)
    for f, test in enumerate(outer):
        train = frozenset(lp2.ids) - test
        chunk = calls[f * per_fold:(f + 1) * per_fold]
        assert chunk[0][1] == test and chunk[-1][1] == test
        for fit_ids, eval_ids in chunk:
            assert not fit_ids & test and fit_ids <= train
        for fit_ids, eval_ids in chunk[1:-1]:            # inner selection: validation inside the training fold
            assert eval_ids <= train and not fit_ids & eval_ids
        assert base[f][0] == train
    assert {s["config"] for s in res["selected"]} <= {c.name for c in cfg.grid}
    # same seed, same result
    monkeypatch.undo()
    again = uci_study.run_problem(lp2, cfg, "lp2")
    assert again["predictions"] == res["predictions"]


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
    spec = flat_spec(3, ("ch0", "ch1"))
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
    s = uci_study.run_uci_study(DATA, tmp_path, seed=0, n_folds=2, problems=["lp1"], lp4_lp5=False, repeats=2,
                                n_iter=8, bins=(4,), thresholds=("quantile",), n_estimators=5,
                                baselines=("random_forest", "majority"))
    assert s["schema"] == "hhmm_fi.uci" and s["config"]["repeats"] == 2
    e = s["problems"]["lp1"]
    h, b = e["methods"]["hmm_current"], e["methods"]["majority"]
    assert h["n"] == 88 and sum(m["support"] for m in h["per_class"].values()) == 88
    assert np.asarray(h["confusion"]).sum() == 2 * 88            # summed over the repeats
    assert len(h["accuracy"]["per_repeat"]) == 2 and h["accuracy"]["sd"] >= 0
    lo, hi = h["accuracy_ci95"]
    assert 0 <= lo <= h["accuracy"]["mean"] <= hi <= 1
    # measured: ~0.8 vs 0.386 with these settings; the margin is far beyond fold noise
    assert h["accuracy"]["mean"] > b["accuracy"]["mean"] + 0.2
    assert e["best_baseline"] == "random_forest"
    t = e["paired"]["hmm_current_vs_majority"]
    assert t["wins"] == 2 and len(t["per_repeat"]) == 2 and t["per_repeat"][0]["p"] < 0.05
    for f in ("summary.json", "uci.md", "per_class.csv", "predictions.csv", "confusion_lp1.png"):
        assert (tmp_path / f).stat().st_size > 0
    md = (tmp_path / "uci.md").read_text()
    assert "2 x 2 grouped cross-validation" in md and "does not validate the paper's failure isolation" in md
    assert len((tmp_path / "predictions.csv").read_text().splitlines()) == 1 + 2 * 88
    from experiments.report import Table
    from experiments.report_main import _uci_blocks
    tables = [b for b in _uci_blocks(tmp_path.parent, s) if isinstance(b, Table)]
    assert len(tables) == 7 and tables[1].data[0]["hmm_current"].startswith(f"{h['accuracy']['mean']:.3f} ± ")


@needs_data
def test_two_stage_and_transfer_well_formed(tmp_path, data):
    s = uci_study.run_uci_study(DATA, tmp_path, seed=1, n_folds=2, problems=["lp5"], lp4_lp5=True, repeats=1,
                                n_iter=3, bins=(4,), thresholds=("supervised",), n_estimators=5,
                                baselines=("random_forest", "majority"))
    h = s["two_stage_lp5"]
    assert h["n"] == 164 and np.asarray(h["confusion"]).shape == (5, 5)
    assert h["refinement_map"]["bottom_obstruction"] == "obstruction"
    assert 0 <= h["coarse_stage"]["accuracy"]["mean"] <= 1 and "vs_flat" in h
    assert (tmp_path / "confusion_lp5_two_stage.png").is_file()
    t = s["transfer_lp4_lp5"]
    lp4, lp5 = data.problem("lp4"), data.problem("lp5")
    assert t["n_train"] == 117 and t["n_test"] == int((~np.isin(lp5.ids, lp4.ids)).sum()) == 47
    assert t["classes"] == ["collision", "normal", "obstruction"]
    assert sum(t["test_fine_labels"].values()) == t["n_test"]
    assert t["methods"]["hmm_selected"]["n"] == t["n_test"]


def test_learning_em_agrees_with_reference_em():
    """The study's EM (learning.em) and the independent oracle are the same MAP Baum-Welch."""
    import jax.numpy as jnp
    from hhmm_jax.inference import filter_exact
    rng = np.random.default_rng(1)
    sym = rng.integers(0, 3, size=(10, 15, 2))
    sym[:5, :, 1] = 2
    spec = flat_spec(3, ("ch0", "ch1"))
    p0 = uci.init_params(spec, sym, rng)
    batch = uci.make_batch(sym, spec)
    p_fb, ll_fb = flat_map_em(p0, batch, n_iter=6)
    p_le, ll_le = uci._fit_em(p0, batch, spec, 6)
    np.testing.assert_allclose(ll_le[:6], ll_fb, rtol=1e-8)
    lik = [float(np.asarray(filter_exact(p, batch, dtype=jnp.float64).log_likelihood).sum()) for p in (p_fb, p_le)]
    assert lik[0] == pytest.approx(lik[1], rel=1e-8)


@pytest.mark.parametrize("seed, n_bins, integer", [(0, 4, False), (1, 8, False), (2, 6, True), (3, 3, True)])
def test_supervised_edges_match_sklearn_tree(seed, n_bins, integer):
    """Our best-first Gini splits are scikit-learn's max_leaf_nodes tree on one feature (the oracle)."""
    from sklearn.tree import DecisionTreeClassifier
    rng = np.random.default_rng(seed)
    lab = rng.choice(["a", "b", "c", "d"], size=600)
    shift = {"a": 0.0, "b": 1.0, "c": 2.5, "d": 2.7}
    v = rng.normal(size=600) + np.asarray([shift[x] for x in lab])
    v = np.round(v * 5) if integer else v
    tree = DecisionTreeClassifier(max_leaf_nodes=n_bins, min_samples_leaf=600 // 50).fit(v[:, None], lab)
    t = tree.tree_
    want = np.sort(t.threshold[t.children_left >= 0])
    np.testing.assert_allclose(uci.supervised_edges(v, lab, n_bins), want, rtol=1e-6)   # sklearn: float32 X


def test_study_settings_are_validated():
    from experiments.pipeline import RunConfig
    from experiments.uci_study import StudyConfig
    with pytest.raises(ValueError, match="repeats: need >= 1"):
        StudyConfig(repeats=0)
    with pytest.raises(ValueError, match="bins"):
        StudyConfig(bins=(1,))
    with pytest.raises(ValueError, match="unknown.*svm"):
        StudyConfig(baselines=("svm",))
    with pytest.raises(ValueError, match="uci_repeats"):
        RunConfig(uci_repeats=0)


# ---- the files as downloaded, and an installed package (issue 18) -----------------------------------

def test_shipped_checksums_are_the_published_ones():
    sums = uci.read_checksums(Path("/nonexistent-folder"))          # no SHA256SUMS there: the shipped file
    assert sorted(sums) == [f"{p}.data" for p in uci.PROBLEMS] and all(len(h) == 64 for h in sums.values())
    if (DATA / "SHA256SUMS").is_file():
        assert sums == uci.read_checksums(DATA)


@needs_data
def test_a_folder_of_just_the_downloaded_files_is_verified_and_loads(tmp_path):
    d = tmp_path / "download"
    d.mkdir()
    for p in uci.PROBLEMS:
        shutil.copy(DATA / f"{p}.data", d / f"{p}.data")
    assert len(uci.load_uci(d, ["lp1"]).labels) == 88                # verified against the shipped sums
    (d / "lp1.data").write_text((d / "lp1.data").read_text().replace("normal", "nromal", 1))
    with pytest.raises(uci.UCIDataError, match="checksum mismatch.*UCI Machine Learning Repository"):
        uci.load_uci(d, ["lp1"])


def test_an_installed_package_has_no_default_folder(tmp_path, monkeypatch):
    monkeypatch.delenv(uci.DATA_ENV, raising=False)
    monkeypatch.setattr(uci, "REPO_ROOT", tmp_path / "site-packages")      # no pyproject.toml beside it
    assert uci.default_data_dir() is None
    with pytest.raises(uci.UCIDataError, match="no UCI data folder: pass --uci-data DIR"):
        uci.load_uci(None, ["lp1"])
    monkeypatch.setenv(uci.DATA_ENV, str(tmp_path / "mine"))
    assert uci.default_data_dir() == tmp_path / "mine"
