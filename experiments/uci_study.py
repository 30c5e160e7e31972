"""The UCI study: repeated grouped cross-validation of our classifier and the baselines on the same folds.

What is run (:func:`run_uci_study`)
-----------------------------------
For each learning problem and each of ``repeats`` repeats ``r`` (fold seed
``seed + r``), :func:`experiments.uci.grouped_stratified_folds` splits the
records into ``n_folds`` folds grouped by trace identity. On every fold, all
methods are fitted on the training traces only and classify the test traces:

- ``hmm_current``: our per-class HMMs with the study's original setting
  (:data:`experiments.uci.CURRENT`: 4 quantile bins of the readings and the
  force and torque magnitudes);
- ``hmm_selected``: our per-class HMMs with the setting (bins, feature set,
  quantile or supervised edges) chosen by :func:`experiments.uci.select_hmm_config`
  on ``n_inner`` grouped folds of the training fold (nested CV: the test fold
  takes no part in the choice);
- the baselines of :mod:`experiments.uci_baselines` (random forest, logistic
  regression, 1-NN, Gaussian HMM, majority class);
- on LP5 only, ``two_stage``: our HMMs (selected setting) classify LP5's
  coarse class (LP5 labels mapped by :func:`experiments.uci.refinement_map`)
  first, then the fine class within it. It uses LP5's records only.

Each repeat classifies every record once; accuracy and macro-F1 are reported
as mean and standard deviation over the repeats, per-class figures as means,
confusion matrices summed. :mod:`experiments.paired_tests` compares our
classifiers with the best baseline (highest mean accuracy, majority excluded)
and with the majority class, repeat by repeat (exact McNemar).

Transfer LP4 -> LP5 (:func:`run_transfer`): every method is trained on all of
LP4's records (coarse labels) and classifies the LP5 records whose traces are
not in LP4, scored against their fine labels mapped to coarse; repeats vary
the seeds only.

What this validates: the engine (spec, batching, MAP EM, exact filtering) as a
per-class HMM classifier of short real force/torque traces. It does not
validate the paper's failure isolation (parallel models, relations, noisy-OR
over action outcomes): each trace here is one plan of one always-active model.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from experiments import uci
from experiments.paired_tests import compare_repeats
from experiments.uci_baselines import BASELINES, BaselineOptions, run_baselines

SUMMARY_SCHEMA, SUMMARY_VERSION = "hhmm_fi.uci", 2

#: method -> description, in table order.
METHODS: Mapping[str, str] = {
    "hmm_current": "ours, current: 4 quantile bins of Fx..Tz, |F|, |T|",
    "hmm_selected": "ours, improved: bins, features and edges chosen by nested CV",
    **{k: v[1] for k, v in BASELINES.items()},
}


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Settings of the study (see the module docstring).

    ``bins``, ``feature_kinds`` and ``thresholds`` span the candidate grid of
    ``hmm_selected``; ``gaussian_states`` is the Gaussian-HMM baseline's state
    count (our engine's chain has 2 upper x 2 lower states by construction).
    """

    seed: int = 0
    n_folds: int = 5
    repeats: int = 10
    bins: tuple[int, ...] = (4, 6, 8)
    feature_kinds: tuple[str, ...] = ("force_torque", "force_torque_diff")
    thresholds: tuple[str, ...] = uci.THRESHOLDS
    n_inner: int = 3
    n_iter: int = 25
    n_restarts: int = 1
    n_estimators: int = 100
    gaussian_states: int = 3
    baselines: tuple[str, ...] = tuple(BASELINES)

    def __post_init__(self):
        for name in ("n_folds", "repeats", "n_inner", "n_iter", "n_restarts", "n_estimators", "gaussian_states"):
            lo = 2 if name in ("n_folds", "n_inner") else 1
            if int(getattr(self, name)) < lo:
                raise ValueError(f"{name}: need >= {lo}, got {getattr(self, name)}")
        uci.candidate_grid(self.bins, self.feature_kinds, self.thresholds)       # validates bins
        bad = [k for k in self.feature_kinds if k not in uci.FEATURE_KINDS]
        bad += [t for t in self.thresholds if t not in uci.THRESHOLDS]
        bad += [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise ValueError(f"StudyConfig: unknown {bad}; features {list(uci.FEATURE_KINDS)}, thresholds "
                             f"{list(uci.THRESHOLDS)}, baselines {list(BASELINES)}")

    @property
    def grid(self) -> list[uci.HMMConfig]:
        return uci.candidate_grid(self.bins, self.feature_kinds, self.thresholds)

    @property
    def baseline_options(self) -> BaselineOptions:
        return BaselineOptions(self.n_estimators, self.gaussian_states)


def _rng(cfg: StudyConfig, repeat: int, salt: str) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, repeat, sum(map(ord, salt))])


def _fit_all(cfg: StudyConfig, tr, ytr, idtr, te, classes, rng, seed, coarse_map=None) -> tuple[dict, dict]:
    """Every method fitted on ``(tr, ytr, idtr)`` only; ``({method: predictions of te}, selection record)``."""
    names = np.asarray(classes, dtype=object)
    ll, _ = uci.hmm_fit_score(tr, ytr, idtr, te, classes, uci.CURRENT, rng, cfg.n_iter, cfg.n_restarts)
    out = {"hmm_current": names[ll.argmax(1)]}
    best, inner = uci.select_hmm_config(tr, ytr, idtr, cfg.grid, classes, cfg.n_inner, seed, rng, cfg.n_iter,
                                        cfg.n_restarts)
    ll, _ = uci.hmm_fit_score(tr, ytr, idtr, te, classes, best, rng, cfg.n_iter, cfg.n_restarts)
    out["hmm_selected"] = names[ll.argmax(1)]
    out.update(run_baselines(tr, ytr, te, cfg.baseline_options, seed, cfg.baselines))
    if coarse_map is not None:
        coarse = sorted(set(coarse_map.values()))
        yc = np.asarray([coarse_map[y] for y in ytr])
        cll, _ = uci.hmm_fit_score(tr, yc, idtr, te, coarse, best, rng, cfg.n_iter, cfg.n_restarts)
        cp = np.asarray(coarse, dtype=object)[cll.argmax(1)]
        allowed = np.asarray([[coarse_map[c] == k for c in classes] for k in cp])
        out["two_stage"] = names[np.where(allowed, ll, -np.inf).argmax(1)]
        out["two_stage_coarse"] = cp
    return out, {"config": best.name, "inner_accuracy": inner}


def run_problem(data: uci.UCIData, cfg: StudyConfig, name: str = "",
                coarse_map: Mapping[str, str] | None = None,
                progress: Callable[[str], None] | None = None) -> dict:
    """All methods on ``cfg.repeats`` x ``cfg.n_folds`` grouped folds of one problem's records.

    Returns ``{"classes", "labels", "predictions": {method: [R][N]}, "folds": [R][F] test indices,
    "selected": [{repeat, fold, config, inner_accuracy}]}``.
    """
    classes = sorted(set(data.labels.tolist()))
    N, R = len(data), cfg.repeats
    preds: dict[str, np.ndarray] = {}
    folds_log, selected = [], []
    for r in range(R):
        t0 = time.time()
        folds = uci.grouped_stratified_folds(data.labels, data.ids, cfg.n_folds, cfg.seed + r)
        folds_log.append([f.tolist() for f in folds])
        rng = _rng(cfg, r, name)
        for f, test in enumerate(folds):
            train = np.setdiff1d(np.arange(N), test)
            got, sel = _fit_all(cfg, data.traces[train], data.labels[train], data.ids[train], data.traces[test],
                                classes, rng, (cfg.seed + r) * 100 + f, coarse_map)
            for m, p in got.items():
                preds.setdefault(m, np.empty((R, N), dtype=object))[r, test] = p
            selected.append({"repeat": r, "fold": f, **sel})
        if progress:
            progress(f"uci {name} repeat {r + 1}/{R}: {time.time() - t0:.1f} s")
    return {"classes": classes, "labels": data.labels.tolist(),
            "predictions": {m: p.tolist() for m, p in preds.items()}, "folds": folds_log, "selected": selected}


def _spread(values) -> dict:
    v = np.asarray(values, np.float64)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "per_repeat": v.tolist()}


def summarise_method(labels: Sequence[str], preds, classes: Sequence[str]) -> dict:
    """Accuracy and macro-F1 over repeats (``preds [R][N]``), the Wilson 95% interval of the mean
    accuracy on ``N`` items, per-class means and the confusion matrix summed over repeats."""
    reps = [uci.classification_report(labels, p, classes) for p in preds]
    n = reps[0]["n"]
    acc = _spread([r["accuracy"] for r in reps])
    per = {c: {k: float(np.mean([r["per_class"][c][k] for r in reps])) for k in ("precision", "recall", "f1")}
           | {"support": reps[0]["per_class"][c]["support"]} for c in classes}
    return {"accuracy": acc, "accuracy_ci95": list(uci.wilson_interval(round(acc["mean"] * n), n)), "n": n,
            "macro_f1": _spread([r["macro_f1"] for r in reps]), "per_class": per, "classes": list(classes),
            "confusion": np.sum([r["confusion"] for r in reps], 0).tolist()}


def _correct(labels, preds) -> np.ndarray:
    return np.asarray(preds, dtype=object) == np.asarray(labels, dtype=object)[None]


def summarise_problem(res: dict, cfg: StudyConfig) -> dict:
    """Per-method summaries, the best baseline, paired tests and the settings nested CV chose."""
    labels, classes, P = res["labels"], res["classes"], res["predictions"]
    methods = {m: summarise_method(labels, P[m], classes) for m in METHODS if m in P}
    rivals = [m for m in cfg.baselines if m != "majority"]
    best = max(rivals, key=lambda m: methods[m]["accuracy"]["mean"]) if rivals else None
    paired = {}
    for ours in ("hmm_selected", "hmm_current"):
        for other in ([best] if best else []) + (["majority"] if "majority" in P else []):
            paired[f"{ours}_vs_{other}"] = compare_repeats(_correct(labels, P[ours]), _correct(labels, P[other]))
    paired["hmm_selected_vs_hmm_current"] = compare_repeats(_correct(labels, P["hmm_selected"]),
                                                            _correct(labels, P["hmm_current"]))
    return {"classes": classes, "n": len(labels), "methods": methods, "best_baseline": best, "paired": paired,
            "selected_configs": dict(Counter(s["config"] for s in res["selected"]).most_common()),
            "fold_sizes": [[len(f) for f in fs] for fs in res["folds"]]}


def summarise_two_stage(res: dict, coarse_map: Mapping[str, str]) -> dict:
    """The two-stage LP5 classifier against flat LP5 (both ours, selected setting, same folds)."""
    labels, classes, P = res["labels"], res["classes"], res["predictions"]
    coarse = sorted(set(coarse_map.values()))
    true_c = [coarse_map[y] for y in labels]
    flat_c = [[coarse_map[y] for y in p] for p in P["hmm_selected"]]
    return {**summarise_method(labels, P["two_stage"], classes),
            "coarse_stage": summarise_method(true_c, P["two_stage_coarse"], coarse),
            "flat_as_coarse": summarise_method(true_c, flat_c, coarse),
            "vs_flat": compare_repeats(_correct(labels, P["two_stage"]), _correct(labels, P["hmm_selected"])),
            "refinement_map": dict(coarse_map)}


def run_transfer(data: uci.UCIData, coarse_map: Mapping[str, str], cfg: StudyConfig,
                 progress: Callable[[str], None] | None = None) -> dict:
    """Train on all LP4 records; test on the LP5 records whose traces are not in LP4 (coarse truth)."""
    lp4, lp5 = data.problem("lp4"), data.problem("lp5")
    keep = ~np.isin(lp5.ids, lp4.ids)
    te, fine = lp5.traces[keep], lp5.labels[keep]
    truth = [coarse_map[y] for y in fine]
    classes = sorted(set(lp4.labels.tolist()))
    preds: dict[str, list] = {}
    selected = []
    for r in range(cfg.repeats):
        got, sel = _fit_all(cfg, lp4.traces, lp4.labels, lp4.ids, te, classes, _rng(cfg, r, "transfer"),
                            cfg.seed + r)
        for m, p in got.items():
            preds.setdefault(m, []).append(list(p))
        selected.append(sel["config"])
    if progress:
        progress(f"uci transfer lp4->lp5: {len(te)} test records")
    methods = {m: summarise_method(truth, preds[m], classes) for m in METHODS if m in preds}
    return {"n_train": len(lp4), "n_test": int(keep.sum()), "test_fine_labels": dict(Counter(fine.tolist())),
            "classes": classes, "methods": methods, "selected_configs": dict(Counter(selected).most_common()),
            "predictions": preds, "truth": truth}


# ---- tables (shared by uci.md and the HTML report) --------------------------------------------------

def _cell(s: dict) -> str:
    return f"{s['mean']:.3f} ± {s['sd']:.3f}"


def accuracy_rows(summary: dict, metric: str = "accuracy") -> list[dict]:
    """One row per problem (and the two-stage / transfer rows): ``metric`` mean ± sd over repeats of
    each method; for accuracy also the Wilson 95% interval of the mean on the problem's records."""
    def cell(s: dict) -> str:
        lo, hi = s["accuracy_ci95"]
        return _cell(s[metric]) + (f" [{lo:.2f}, {hi:.2f}]" if metric == "accuracy" else "")

    rows = []
    for p, e in summary["problems"].items():
        row = {"problem": p.upper(), "traces": e["n"]}
        row.update({m: cell(e["methods"][m]) for m in METHODS if m in e["methods"]})
        row["best baseline"] = e["best_baseline"]
        rows.append(row)
    if "two_stage_lp5" in summary:
        rows.append({"problem": "LP5 two-stage (ours)", "traces": summary["two_stage_lp5"]["n"],
                     "hmm_selected": cell(summary["two_stage_lp5"])})
    if "transfer_lp4_lp5" in summary:
        t = summary["transfer_lp4_lp5"]
        rows.append({"problem": "LP4 -> LP5 transfer", "traces": t["n_test"],
                     **{m: cell(t["methods"][m]) for m in METHODS if m in t["methods"]}})
    return rows


def paired_rows(summary: dict) -> list[dict]:
    """One row per problem and comparison: accuracy difference, wins, significant repeats, median p."""
    rows = []
    for p, e in summary["problems"].items():
        for key, t in e["paired"].items():
            a, b = key.split("_vs_")
            rows.append({"problem": p.upper(), "A": a, "B": b, "A - B (mean ± sd)": f"{t['diff_mean']:+.3f} ± "
                         f"{t['diff_sd']:.3f}", "A wins / ties / losses": f"{t['wins']} / {t['ties']} / {t['losses']}",
                         "A better, p<0.05": t["a_better_p05"], "B better, p<0.05": t["b_better_p05"],
                         "median p": round(t["p_median"], 4)})
    return rows


def per_class_rows(summary: dict) -> list[dict]:
    """Per-class mean recall of ours (current, improved) and the best baseline."""
    rows = []
    for p, e in summary["problems"].items():
        best = e["best_baseline"]
        for c in e["classes"]:
            m = e["methods"]
            rows.append({"problem": p.upper(), "class": c, "support": m["hmm_selected"]["per_class"][c]["support"],
                         "recall, ours current": round(m["hmm_current"]["per_class"][c]["recall"], 3),
                         "recall, ours improved": round(m["hmm_selected"]["per_class"][c]["recall"], 3),
                         "recall, best baseline": round(m[best]["per_class"][c]["recall"], 3) if best else None})
    return rows


def aim_rows(summary: dict) -> list[dict]:
    """Per problem: mean accuracy of ours (improved) minus the best baseline's."""
    rows = []
    for p, e in summary["problems"].items():
        best = e["best_baseline"]
        if best is None:
            continue
        gap = e["methods"]["hmm_selected"]["accuracy"]["mean"] - e["methods"][best]["accuracy"]["mean"]
        rows.append({"problem": p.upper(), "best baseline": best, "ours improved - best": f"{gap:+.3f}",
                     "within 0.02": gap >= -0.02, "ahead": gap > 0})
    return rows


def aim_met(summary: dict) -> bool:
    rows = aim_rows(summary)
    return bool(rows) and all(r["within 0.02"] for r in rows) and sum(r["ahead"] for r in rows) >= 2


def _md_table(rows: list[dict]) -> str:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join("" if r.get(c) is None else str(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def markdown_report(summary: dict) -> str:
    """``uci.md``: the study's tables and what they do and do not show."""
    c = summary["config"]
    head = (f"# UCI robot execution failures: {c['repeats']} x {c['n_folds']} grouped cross-validation\n\n"
            f"Produced by `experiments.uci_study.run_uci_study` (what `hhmm-fi uci --repeats {c['repeats']}` runs; "
            f"seed {c['seed']}, {summary['seconds']:.0f} s wall). {summary['n_records']} "
            f"records, {summary['n_distinct']} distinct traces; folds grouped by trace identity, every method "
            "fitted on the training folds only, all on the same folds in one run. Mean ± standard deviation "
            "over the repeats (each repeat classifies every record once).\n\n"
            + "\n".join(f"- `{m}`: {d}" for m, d in METHODS.items()) + "\n")
    sel = "\n".join(f"- {p.upper()}: " + ", ".join(f"{k} ({v})" for k, v in e["selected_configs"].items())
                    for p, e in summary["problems"].items())
    parts = [head, "## Accuracy (mean ± sd over repeats [Wilson 95% interval of the mean])\n\n" + _md_table(accuracy_rows(summary, "accuracy")),
             "## Macro-F1\n\n" + _md_table(accuracy_rows(summary, "macro_f1")),
             "## Paired tests (exact McNemar per repeat; A - B over repeats)\n\n" + _md_table(paired_rows(summary)),
             "## Per-class recall (mean over repeats)\n\n" + _md_table(per_class_rows(summary)),
             "## Settings chosen by nested CV (per outer fold; features/edges/bins)\n\nCandidates: bins "
             f"{c['bins']} x features {c['feature_kinds']} x edges {c['thresholds']}, fixed before any run; "
             f"chosen in each outer fold by {c['n_inner']}-fold grouped CV on its training traces.\n\n" + sel]
    if "two_stage_lp5" in summary and "lp5" in summary["problems"]:
        t, flat = summary["two_stage_lp5"], summary["problems"]["lp5"]["methods"]["hmm_selected"]
        parts.append(
            "## Two-stage LP5 classifier\n\nOn LP5's folds, ours (improved setting) picks the coarse class "
            "first (LP5's labels mapped to LP4's by the refinement map), then the fine class within it. It "
            "uses LP5's records only: it is not a transfer from LP4. Accuracy "
            f"{_cell(t['accuracy'])} against flat {_cell(flat['accuracy'])}; its coarse stage "
            f"{_cell(t['coarse_stage']['accuracy'])} against flat predictions collapsed to coarse "
            f"{_cell(t['flat_as_coarse']['accuracy'])}; two-stage wins / ties / losses against flat over "
            f"repeats: {t['vs_flat']['wins']} / {t['vs_flat']['ties']} / {t['vs_flat']['losses']}.")
    if "transfer_lp4_lp5" in summary:
        t = summary["transfer_lp4_lp5"]
        parts.append(f"## Transfer LP4 -> LP5\n\nTrained on all {t['n_train']} LP4 records (coarse labels); tested on "
                     f"the {t['n_test']} LP5 records whose traces are not in LP4 ({t['test_fine_labels']}), scored "
                     "against their fine labels mapped to coarse. See the last row of the tables above.")
    parts.append("## Aim: within 0.02 of the best baseline on every problem, ahead on at least two\n\n"
                 + _md_table(aim_rows(summary)) + f"\n\nAim met: {'yes' if aim_met(summary) else 'no'}.")
    parts.append("## What this validates\n\nThe engine (spec, batching, MAP EM, exact filtering) as a per-class "
                 "HMM classifier of short real force/torque traces, compared on identical folds with standard "
                 "classifiers. It does not validate the paper's failure isolation: each trace is one plan of one "
                 "always-active model, so parallel models, the relation table and the noisy-OR over action "
                 "outcomes are not exercised.")
    return "\n\n".join(parts) + "\n"


# ---- the whole study ----------------------------------------------------------------------------------

def run_uci_study(data_dir=None, out_dir="results/uci", seed: int = 0, n_folds: int = 5,
                  problems: Sequence[str] = uci.PROBLEMS, lp4_lp5: bool = True, repeats: int = 10,
                  progress: Callable[[str], None] | None = None, **settings) -> dict:
    """Run the study (module docstring); write ``summary.json``, ``uci.md``, ``per_class.csv``,
    ``predictions.csv`` and ``confusion_<problem>.png`` under ``out_dir``; return the summary.

    ``lp4_lp5`` (loads lp4 and lp5) adds the two-stage LP5 classifier (when lp5 is in ``problems``) and
    the LP4 -> LP5 transfer. ``settings``: further :class:`StudyConfig` fields.
    """
    import jax
    from hhmm_jax.fileio import atomic_write, atomic_write_csv, atomic_write_json
    from hhmm_jax.provenance import environment_info
    jax.config.update("jax_enable_x64", True)
    t0 = time.time()
    cfg = StudyConfig(seed=seed, n_folds=n_folds, repeats=repeats, **settings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    need = list(dict.fromkeys(list(problems) + (["lp4", "lp5"] if lp4_lp5 else [])))
    data = uci.load_uci(data_dir, need)
    cmap = uci.refinement_map(data) if lp4_lp5 else None
    summary = {"schema": SUMMARY_SCHEMA, "schema_version": SUMMARY_VERSION,
               "config": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()},
               "data_dir": str(uci.default_data_dir(data_dir) or ""), "n_records": len(data),
               "n_distinct": int(len(set(data.ids))), "shared_traces": uci.shared_traces(data),
               "methods": dict(METHODS), "problems": {}}
    per_class, pred_rows = [], []
    for p in problems:
        res = run_problem(data.problem(p), cfg, p, cmap if (lp4_lp5 and p == "lp5") else None, progress)
        e = summarise_problem(res, cfg)
        summary["problems"][p] = e
        if "two_stage" in res["predictions"]:
            summary["two_stage_lp5"] = summarise_two_stage(res, cmap)
            uci._plot_confusion(summary["two_stage_lp5"], f"lp5 two-stage (ours), summed over {cfg.repeats} "
                                "repeats", out / "confusion_lp5_two_stage.png")
        best = e["methods"]["hmm_selected"]
        uci._plot_confusion(best, f"{p} ours (improved), summed over {cfg.repeats} repeats\nacc "
                            f"{_cell(best['accuracy'])}", out / f"confusion_{p}.png")
        for m, s in e["methods"].items():
            per_class += [{"problem": p, "method": m, "class": c, **v} for c, v in s["per_class"].items()]
        for r in range(cfg.repeats):
            for i, y in enumerate(res["labels"]):
                pred_rows.append({"problem": p, "repeat": r, "index": i, "label": y,
                                  **{m: res["predictions"][m][r][i] for m in res["predictions"]}})
    if lp4_lp5:
        summary["transfer_lp4_lp5"] = run_transfer(data, cmap, cfg, progress)
    summary["seconds"] = time.time() - t0
    summary["written_by"] = environment_info()
    atomic_write_json(out / "summary.json", summary)
    atomic_write(out / "uci.md", lambda fh: fh.write(markdown_report(summary)), mode="w")
    atomic_write_csv(out / "per_class.csv", per_class, ["problem", "method", "class", "precision", "recall", "f1",
                                                  "support"])
    atomic_write_csv(out / "predictions.csv", pred_rows,
               ["problem", "repeat", "index", "label", *METHODS, "two_stage", "two_stage_coarse"])
    return summary


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description="Per-class HMM failure classification on the UCI Robot Execution "
                                             "Failures data against baselines (repeated grouped CV).")
    ap.add_argument("--uci-data", default=None, help=f"data directory (default: ${uci.DATA_ENV}, else "
                                                     f"<repo>/{uci.DEFAULT_RELATIVE})")
    ap.add_argument("--out", default="results/uci")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--folds", type=int, default=5)
    add_study_options(ap)
    ap.add_argument("--problems", nargs="+", default=list(uci.PROBLEMS), choices=uci.PROBLEMS)
    ap.add_argument("--no-lp4-lp5", action="store_true", help="skip the two-stage LP5 classifier and the LP4 -> LP5 transfer")
    ap.add_argument("--em-iters", type=int, default=25)
    a = ap.parse_args(argv)
    s = run_uci_study(a.uci_data, a.out, a.seed, a.folds, a.problems, not a.no_lp4_lp5,
                      progress=lambda m: print(m, flush=True), n_iter=a.em_iters, **study_settings(a))
    print(markdown_report(s))
    return s


def add_study_options(ap: argparse.ArgumentParser) -> None:
    """``--repeats``, ``--bins``, ``--states`` (shared by ``hhmm-fi uci`` and ``python -m experiments.uci_study``)."""
    ap.add_argument("--repeats", type=int, default=10, help="repeats of the grouped k-fold CV (default 10)")
    ap.add_argument("--bins", type=int, nargs="+", default=[4, 6, 8],
                    help="candidate symbols per channel for our nested-CV selection (default 4 6 8)")
    ap.add_argument("--states", type=int, default=3,
                    help="hidden states of the Gaussian-HMM baseline (ours: 2 x 2 by construction; default 3)")


def study_settings(a: argparse.Namespace) -> dict:
    """The :class:`StudyConfig` fields of :func:`add_study_options`' options."""
    return {"repeats": a.repeats, "bins": tuple(a.bins), "gaussian_states": a.states}


if __name__ == "__main__":
    main()
