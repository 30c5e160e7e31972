"""The main job's HTML report: every metric and plot, with short explanations."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from experiments import plots
from experiments.methods import MAIN_METHOD, REFERENCE_METHODS
from experiments.report import Gallery, Image, Link, Section, Table, write_html_report
from hhmm_jax.fileio import is_temp_file

EXPLAIN = {
    "summary": (
        "One evaluation case is one held-out plan at its first failed action. Each method ranks the "
        "failure models related to that action (the candidates) by its belief that the model is faulty. "
        "Top-1 is the fraction of cases whose highest-ranked candidate is a true cause (cases whose "
        "failure had no modelled cause among the candidates are counted separately, not dropped). "
        "Intervals are 95% Wilson intervals from the number of cases. F1 is for the set of candidates "
        "over the threshold against the true set (micro-averaged). ECE is the expected calibration "
        "error of the per-model probabilities (0 = calibrated). Ties: a case whose top score is shared by "
        "several candidates gets the expected top-1 hit of a random tie-break; the ties column counts "
        "such cases (where one model must be named, the lower model index comes first)."),
    "paired": ("The headline method against each other method on the same cases: the difference of top-1 "
               "accuracy (positive: the headline method isolates more), with its 95% paired-bootstrap "
               "interval (the same resampled cases for both methods). An interval above 0 is a win, below 0 "
               "a loss, one that contains 0 no significant difference at this size. References see what a "
               "deployed robot cannot (counted CPTs from labels, the true parameters): a ceiling, not a rival."),
    "per_seed": "Each seed's replicate on its own (the tables above pool the cases of all seeds).",
    "cpt_error": ("How far each parameter set is from the parameters that generated the fleet (model source "
                  "only): the L1 distance of each CPT row, a distribution (0 = equal, 2 = disjoint), "
                  "the mean and the largest over a table's rows (pooled over the seeds); the noisy-OR's "
                  "cause strengths and leak as Bernoulli rows. Rows without data keep the hand-set values."),
    "accuracy": "Top-1/2/3 accuracy per method with 95% intervals; below, top-1 split by the true fault type.",
    "sets": ("Multiple faults: the isolated set is every candidate with probability >= theta (for the "
             "detection-conditioned method also its most probable cause set). Precision, recall and F1 "
             "are micro-averaged over models; the macro figure averages per case."),
    "calibration": ("A calibrated method's points lie on the diagonal: of all models given probability "
                    "about p, a fraction p is truly faulty. The heuristic's scores are not probabilities. "
                    "The headline posterior goes through a Platt map, logit p' = a + b logit p, fitted on "
                    "the labelled fleet's failures (b > 0: the ranking is unchanged); a slope b below 1 "
                    "says the model counted its evidence more than once. exact_detection_raw is the "
                    "posterior before the map."),
    "threshold": "Exact-match accuracy of the isolated set as the threshold theta varies (the dotted line is the theta used).",
    "delay": ("Steps from the true fault's onset to the first step at which the method's per-step belief "
              "in the true cause reached theta (only faults it did isolate)."),
    "confusion": "Rows: the true fault type of the case; columns: the fault type of the top-ranked candidate.",
    "learning": ("EM (Baum-Welch on the flattened two-level chain) learned the CPTs from the unlabelled "
                 "training fleet, starting from the hand-set CPTs; supervised counting used the labelled "
                 "fleet (true u and z from the simulator) as a reference for what the model class can do."),
    "scenarios": ("The paper's three scenarios, simulated. Each plot shows P(u = faulty) of every failure "
                  "model against the observation step; the actions are marked with s (success) or f "
                  "(failure), as in the paper's Figure 3."),
    "table2": ("States generated with and without the relation table (Table 1), next to the paper's. "
               "Ours count one upper state per related action and one lower state per active "
               "observation step; the paper does not define its count precisely, and its action "
               "durations (0.33 Hz sampling of a real robot) differ from our simulator's, so the "
               "absolute numbers differ while the gain measures the same saving. Our runs of scenarios I "
               "and II are mostly pick_up attempts, which relate to 4 of the 5 models (move_to_obj to 3), "
               "so the table saves fewer states there than in the paper's runs, which also carried the "
               "other object and put it down (actions related to one model); scenario III, one approach "
               "that fails, relates 3 of 5 models and matches the paper's gain."),
    "uci": ("Real data: force/torque traces of a robot arm after a failure (UCI Robot Execution "
            "Failures). Repeated grouped cross-validation (folds group identical traces, so no test trace "
            "leaks into training); on the same folds, in the same run: our per-class HMMs (the engine's "
            "EM and exact filter on discretised readings) with the original setting and with the setting "
            "chosen by nested CV inside the training folds, against a random forest, logistic regression, "
            "1-NN, a Gaussian HMM and the majority class. Mean ± standard deviation over the repeats; "
            "paired exact McNemar tests per repeat. This validates the engine as a per-class HMM "
            "classifier, not the paper's failure isolation (one always-active model per trace: no "
            "parallel models, relations or noisy-OR). The two-stage LP5 classifier uses LP5's records "
            "only; the LP4 -> LP5 transfer trains on LP4 and tests on the LP5 records not in LP4."),
}


ECE_TARGET = 0.03
"""The headline posterior's calibration target (issue 16): ECE at most this on the fleet."""

ALT = {
    "accuracy.png": "Bar chart: top-1, top-2 and top-3 accuracy of each method, with 95% Wilson intervals.",
    "accuracy_by_fault_type.png": "Bar chart: top-1 accuracy per true fault type, one bar per method.",
    "reliability.png": ("Reliability diagram: observed fraction of faulty models against the predicted "
                        "probability, one line per method, above the number of model-case pairs per bin."),
    "threshold.png": "Line chart: exact-match accuracy of the isolated set against the threshold theta, per method.",
    "table2.png": "Bar chart, log scale: joint hidden states per scenario with and without the relation table.",
}

FILE_NOTES = {
    "report.html": "this report",
    "manifest.json": "the run: configuration, steps, every file written, writer",
    "metrics.json": "every metric of every method, with intervals",
    "metrics.csv": "the headline table",
    "cases.csv": "one row per evaluation case and method: scores, candidates, truth",
    "params_em.json": "CPTs learned by EM (parameter file)",
    "params_counted.json": "CPTs from supervised counting (parameter file)",
    "params_hand.json": "the hand-set CPTs (parameter file)",
    "calibration_em.json": "the Platt map of the EM posterior, fitted on the labelled fleet (calibration file)",
    "traces_train.npz": "unlabelled training fleet (trace file)",
    "traces_labelled.npz": "labelled training fleet (trace file)",
    "traces_heldout.npz": "held-out evaluation fleet (trace file)",
    "uci/summary.json": "the UCI study: every result",
    "uci/per_class.csv": "the UCI study: precision, recall and F1 per class",
    "uci/predictions.csv": "the UCI study: the prediction for every held-out trace",
}


def _img(run: Path, name: str, caption: str = "", alt: str = "") -> list:
    p = run / name
    return [Image(p, caption=caption, alt=alt or ALT.get(name, ""))] if p.exists() else []


def _fmt_ci(lo, hi, digits: int = 2) -> str:
    """``[lo, hi]`` to ``digits`` decimals; ``-`` where the interval is undefined (``None`` or NaN in metrics.json)."""
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]" if _finite(lo) and _finite(hi) else "-"


def paired_verdict(row: dict) -> str:
    """A paired comparison in words: ``HHMM better`` (interval above 0), ``HHMM worse`` (below 0), ``no
    significant difference`` (contains 0), ``no cases`` (no interval)."""
    lo, hi = row.get("ci") or (None, None)
    if not (_finite(lo) and _finite(hi)):
        return "no cases"
    return "HHMM better" if lo > 0 else "HHMM worse" if hi < 0 else "no significant difference"


def _paired_table(paired: list[dict], titles: dict, caption: str, seed=None) -> Table:
    rows = [{**({"seed": seed} if seed is not None else {}), "HHMM (A)": p["method_a"], "against (B)": p["method_b"],
             "B is": titles.get(p["method_b"], p["method_b"]),
             "role": "reference" if p["method_b"] in REFERENCE_METHODS else "baseline",
             "cases": p["cases"], "top-1 A": p["top1_a"], "top-1 B": p["top1_b"], "A - B": p["difference"],
             "95% CI": _fmt_ci(*p["ci"]), "verdict": paired_verdict(p)} for p in paired]
    return Table(rows, caption=caption)


def ece_statement(metrics: dict) -> str:
    """Whether the headline method meets the calibration target :data:`ECE_TARGET`, as measured."""
    calib = (metrics.get("methods", {}).get(MAIN_METHOD) or {}).get("calibration")
    if not calib or not _finite(calib.get("ece")):
        return f"Calibration: the headline method ({MAIN_METHOD}) has no measured ECE in this run."
    ece, ci = calib["ece"], calib.get("ece_ci") or {}
    lo, hi = ci.get("low"), ci.get("high")
    met = ece <= ECE_TARGET
    text = (f"Calibration: the headline posterior's ECE is {ece:.3f} {_fmt_ci(lo, hi, 3)} over "
            f"{calib.get('n_pairs', '?')} candidate probabilities, so the target ECE <= {ECE_TARGET} is "
            f"{'met' if met else 'not met'}")
    if met and _finite(hi) and hi > ECE_TARGET:
        text += f" by the estimate, though the interval reaches {hi:.3f}"
    return text + "."


def calibration_map_rows(maps: list[dict]) -> list[dict]:
    """One row per seed's Platt map (``metrics.json`` ``calibration_maps``)."""
    return [{"seed": m.get("seed"), "intercept a": m["intercept"], "slope b": m["slope"],
             "labelled pairs": m["pairs"], "of them faulty": m["positives"],
             "note": m.get("skipped", "")} for m in maps]


def main_verdict(metrics: dict) -> str:
    """The headline method against each baseline, in words: where it wins, where it does not."""
    titles = {r["method"]: r["description"] for r in metrics.get("summary", [])}
    head = next((r for r in metrics.get("summary", []) if r["method"] == MAIN_METHOD), None)
    if head is None:
        return f"The headline method ({MAIN_METHOD}) did not run."
    text = (f"The headline method, {head['description']} ({MAIN_METHOD}), has top-1 {head['top1']:.2f} "
            f"{_fmt_ci(*head['top1_ci'])}." if _finite(head["top1"]) else
            f"The headline method ({MAIN_METHOD}) has no evaluable case.")
    groups: dict[str, list[str]] = {}
    for p in metrics.get("paired", []):
        if p["method_b"] in REFERENCE_METHODS:
            continue
        groups.setdefault(paired_verdict(p), []).append(
            f"{p['method_b']} ({p['difference']:+.3f} {_fmt_ci(*p['ci'])})" if _finite(p["difference"])
            else p["method_b"])
    words = {"HHMM better": "It beats", "no significant difference": "It is not told apart from",
             "HHMM worse": "It loses to", "no cases": "It could not be compared with"}
    for key, lead in words.items():
        if groups.get(key):
            text += f" {lead} {', '.join(groups[key])}."
    refs = [p for p in metrics.get("paired", []) if p["method_b"] in REFERENCE_METHODS]
    if refs:
        text += " Against the references: " + "; ".join(
            f"{titles.get(p['method_b'], p['method_b'])}: {paired_verdict(p)}"
            + (f" ({p['difference']:+.3f} {_fmt_ci(*p['ci'])})" if _finite(p["difference"]) else "")
            for p in refs) + "."
    if metrics.get("paired"):
        text += " (Top-1 differences, headline minus the other, 95% paired-bootstrap intervals.)"
    return text + " " + ece_statement(metrics)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and x == x


def verdict(metrics: dict) -> str:
    """The report's first paragraph: the best method by top-1 against the paper's, and how sure that is."""
    rows = [r for r in metrics.get("summary", []) if r["method"] not in REFERENCE_METHODS and _finite(r["top1"])]
    n_cases, n_plans = metrics.get("n_cases", 0), metrics.get("n_heldout", 0)
    if not rows:
        return f"Verdict: no evaluation case ({n_cases} cases from {n_plans} held-out plans): nothing to compare."
    best = max(r["top1"] for r in rows)
    leaders = [r for r in rows if r["top1"] >= best - 1e-12]
    lead = leaders[0]
    n_eval = lead["cases"]
    who = lead["description"] + (f" (tied with {len(leaders) - 1} other method{'s' * (len(leaders) > 2)})"
                                 if len(leaders) > 1 else "")
    cases = f"{n_eval} evaluation cases from {n_plans} held-out plans" + (
        f" ({n_cases - n_eval} more had no modelled cause among the candidates)" if n_cases > n_eval else "")
    text = f"Verdict: on {cases}, the best top-1 accuracy is {best:.2f} {_fmt_ci(*lead['top1_ci'])}, by {who}."
    paper = next((r for r in rows if r["method"] == "paper_mode"), None)
    if paper is not None and paper not in leaders:
        lo, hi = lead["top1_ci"]
        plo, phi = paper["top1_ci"]
        overlap = lo <= phi and plo <= hi
        text += (f" The paper's method ({paper['description']}) reaches {paper['top1']:.2f} {_fmt_ci(plo, phi)}; "
                 + ("the 95% intervals overlap, so this run does not tell the two apart."
                    if overlap else "the 95% intervals do not overlap."))
    elif paper is not None:
        text += " The paper's method is among the best."
    if n_eval < 30:
        text += (f" With only {n_eval} cases every interval is wide: more held-out plans (the cpu or gpu scale) "
                 "narrow them.")
    return text


def _headline(metrics: dict) -> Table:
    rows = [{"method": r["method"], "what": r["description"], "cases": r["cases"],
             "top-1": r["top1"], "95% CI": _fmt_ci(*r["top1_ci"]), "top-2": r["top2"],
             "F1 (micro)": r["f1_micro"], "ECE": r["ece"], "ties": r.get("ties")} for r in metrics["summary"]]
    return Table(rows, caption="Isolation accuracy per method (top-1 with its 95% Wilson interval)",
                 anchor="headline")


def _em_blocks(em: dict) -> list:
    history = [float(x) for x in em.get("history", [])]
    blocks: list[Any] = [Table({"EM iterations": em.get("iterations"), "EM converged": em.get("converged"),
                                "final log-likelihood": em.get("final_log_likelihood")})]
    if history:
        fig = plots.plot_em_history(history)
        blocks.append(Image(plots.png_bytes(fig), caption="EM log-likelihood per iteration (never decreases)",
                            alt=f"Line chart: EM log-likelihood of the training traces against the iteration, "
                                f"from {history[0]:.6g} at iteration 0 to {history[-1]:.6g} at {len(history) - 1}."))
    return blocks


def _files_table(run: Path) -> Table:
    """Every file of the run folder (subfolders too), as links relative to the report."""
    rows = []
    for p in sorted(run.rglob("*")):
        rel = p.relative_to(run)
        if not p.is_file() or any(part.startswith(".") for part in rel.parts) or is_temp_file(p):
            continue  # no lock or temporary file
        note = FILE_NOTES.get(rel.as_posix(), "figure in this report" if p.suffix == ".png" else "")
        rows.append({"file": Link(rel.as_posix()), "size": _size(p.stat().st_size), "what": note})
    return Table(rows, caption="Files of this run (links open them; formats in the project README)")


def _size(n: int) -> str:
    if n < 1024:
        return f"{n} B"
    return f"{n / 1024:.1f} KiB" if n < 1024**2 else f"{n / 1024**2:.1f} MiB"


def write_main_report(run: Path, config, learned: dict, evaluation: dict, scen: dict | None,
                      uci: dict | None) -> Path:
    """Write ``run/report.html`` from the run folder's files and the steps' summaries.

    The verdict and the headline table come first; the sections follow in the order a reader digs in.
    """
    run = Path(run)
    metrics = json.loads((run / "metrics.json").read_text())
    methods = metrics["methods"]
    cfg = dict(metrics["config"])
    sections = []
    titles = {r["method"]: r["description"] for r in metrics["summary"]}
    if metrics.get("paired"):
        sections.append(Section("Paired comparisons", EXPLAIN["paired"], [_paired_table(
            metrics["paired"], titles, "Top-1 accuracy of the headline method minus each other's, on the same cases "
            "(95% paired-bootstrap interval)")]))
    if metrics.get("per_seed"):
        sections.append(Section("Per seed", EXPLAIN["per_seed"], _per_seed_blocks(metrics["per_seed"], titles)))
    if metrics.get("cpt_error"):
        sections.append(Section("CPT errors against the truth", EXPLAIN["cpt_error"],
                                [cpt_target_statement(metrics["cpt_error"]), Table(cpt_error_rows(metrics["cpt_error"]),
                                       caption="L1 distance of each CPT row to the generating parameters")]))
    sections.append(Section("Top-k accuracy", EXPLAIN["accuracy"],
                            _img(run, "accuracy.png") + _img(run, "accuracy_by_fault_type.png")))
    set_rows = []
    for name, m in methods.items():
        for kind in ("threshold_set", "predicted_set"):
            if kind in m:
                b = m[kind]
                set_rows.append({"method": name, "set": kind, "precision": b["micro"]["precision"],
                                 "recall": b["micro"]["recall"], "F1 micro": b["micro"]["f1"],
                                 "F1 95% CI": _fmt_ci(b["f1_micro_ci"]["low"], b["f1_micro_ci"]["high"])
                                 if isinstance(b.get("f1_micro_ci"), dict) else "-",
                                 "F1 macro (per case)": b.get("macro_case", {}).get("f1")})
    sections.append(Section("Multiple faults: isolated sets", EXPLAIN["sets"], [Table(set_rows)]))
    cal_rows = []
    for name, m in methods.items():
        c = m.get("calibration")
        if c:
            ci = c.get("ece_ci") or {}
            cal_rows.append({"method": name, "ECE": c.get("ece"), "95% CI": _fmt_ci(ci.get("low"), ci.get("high"), 3),
                             f"ECE <= {ECE_TARGET}": _finite(c.get("ece")) and c["ece"] <= ECE_TARGET})
    sections.append(Section("Calibration", EXPLAIN["calibration"],
                            [ece_statement(metrics)] + _img(run, "reliability.png") + [Table(cal_rows)]
                            + ([Table(calibration_map_rows(metrics["calibration_maps"]),
                                      caption="The headline's Platt map per seed (fitted on the labelled fleet)")]
                               if metrics.get("calibration_maps") else [])))
    sections.append(Section("Accuracy against the threshold", EXPLAIN["threshold"], _img(run, "threshold.png")))
    delay_rows = []
    for name, m in methods.items():
        d = m.get("isolation_delay")
        if d:
            delay_rows.append({"method": name, **{k: v for k, v in d.items() if not isinstance(v, (list, dict))}})
    sections.append(Section("Steps from fault onset to isolation", EXPLAIN["delay"], [Table(delay_rows)]))
    conf_blocks = []
    for name in methods:
        title = titles.get(name, name)
        conf_blocks += _img(run, f"confusion_{name}.png", alt=f"Confusion matrix of {title}: true fault type "
                            "(rows) against the fault type of the top-ranked candidate (columns), with counts.")
    sections.append(Section("Confusion matrices", EXPLAIN["confusion"], [Gallery(conf_blocks)] if conf_blocks else []))
    em = learned.get("em", {})
    sections.append(Section("Learning", EXPLAIN["learning"], _em_blocks(em) + [
        Table({"counting: models per group": learned.get("counting", {}).get("models_per_group")})]))
    if scen:
        blocks = []
        for r in scen["scenarios"]:
            blocks.append(f"Scenario {r['scenario']}: {r['description']}. Actions: {r['actions']}.")
            for mode, caption in (("paper", "paper mode, hand-set CPTs"), ("exact", "exact mode, EM-learned CPTs")):
                blocks += _img(run, scen["figures"][f"{r['scenario']}_{mode}"], caption,
                               alt=f"Scenario {r['scenario']}, {caption}: P(u = faulty) of each failure model "
                                   "against the observation step, actions marked s (success) or f (failure).")
        sections.append(Section("The paper's scenarios", EXPLAIN["scenarios"], blocks))
        sections.append(Section("Table 2: states with and without relations", EXPLAIN["table2"],
                                [Table(scen["table2"])] + _img(run, "table2.png")))
    if uci:
        sections.append(Section("Real data: UCI robot execution failures", EXPLAIN["uci"], _uci_blocks(run, uci)))
    sections.append(Section("Run", "What was run. Re-running with the same configuration gives the same numbers.", [
        Table({**cfg, "held-out plans": metrics["n_heldout"], "evaluation cases": metrics["n_cases"]})]))
    sections.append(Section("Files", "Everything in this run folder (formats in the project README).",
                            [_files_table(run)]))
    subtitle = (f"hhmm-fi main job: scale {cfg.get('scale', '?')}, source {cfg.get('source', '?')}, "
                f"seed {cfg.get('seed', '?')}, theta {cfg.get('theta', '?')}")
    return write_html_report(run / "report.html", "Failure isolation: evaluation report", sections,
                             subtitle=subtitle, lead=[verdict(metrics), main_verdict(metrics), _headline(metrics),
                                                      EXPLAIN["summary"]])


def _per_seed_blocks(per_seed: list[dict], titles: dict) -> list:
    rows = [{"seed": s["seed"], "held-out plans": s["n_heldout"], "method": r["method"], "cases": r["cases"],
             "top-1": r["top1"], "95% CI": _fmt_ci(*r["top1_ci"]), "ECE": r["ece"], "ties": r.get("ties")}
            for s in per_seed for r in s["summary"]]
    paired = [row for s in per_seed for row in _paired_table(s.get("paired", []), titles, "", seed=s["seed"]).data]
    return [Table(rows, caption="Top-1 accuracy (95% Wilson interval) and ECE per seed and method"),
            Table(paired, caption="Paired top-1 differences per seed (95% paired-bootstrap interval)")]


CPT_TARGETS = {"counted": 0.02, "em": 0.04}
"""The largest L1 error of a CPT row against the truth that issue 16 allows, per parameter set (model source)."""


def cpt_target_statement(cpt_error: list[dict]) -> str:
    """Whether each parameter set of :data:`CPT_TARGETS` keeps every CPT row within its target, as measured."""
    parts = []
    for p, target in CPT_TARGETS.items():
        worst = [(v["max"], t) for e in cpt_error for t, v in e.get(p, {}).items() if v.get("rows")]
        if worst:
            err, table = max(worst)
            parts.append(f"{p}: worst row {err:.4f} ({table}) against {target}, "
                         f"{'met' if err <= target else 'not met'}")
    return ("CPT rows against the truth: " + "; ".join(parts) + ".") if parts else ""


def cpt_error_rows(cpt_error: list[dict]) -> list[dict]:
    """One row per parameter set and CPT table: rows, mean and max L1 pooled over the seeds' entries."""
    out = []
    sets = list(dict.fromkeys(k for e in cpt_error for k in e if k != "seed"))
    for p in sets:
        for table in dict.fromkeys(t for e in cpt_error if p in e for t in e[p]):
            got = [e[p][table] for e in cpt_error if p in e and table in e[p]]
            n = sum(g["rows"] for g in got)
            out.append({"parameters": p, "table": table, "rows (all seeds)": n,
                        "mean L1": sum(g["mean"] * g["rows"] for g in got) / n if n else None,
                        "max L1": max(g["max"] for g in got) if got else None})
    return out


def _uci_blocks(run: Path, uci: dict) -> list:
    if "skipped" in uci:
        return [uci["skipped"]]
    from experiments.uci_study import METHODS, accuracy_rows, aim_rows, paired_rows, per_class_rows
    c = uci.get("config", {})
    blocks: list[Any] = [f"{uci.get('n_records')} records, {uci.get('n_distinct')} distinct traces; "
                         f"{c.get('repeats')} x {c.get('n_folds')} grouped folds (the full 10 x 5 table: "
                         "docs/uci.md, from hhmm-fi uci --repeats 10); settings " + json.dumps(c) + ".",
                         Table({"method": list(METHODS), "what": list(METHODS.values())})]
    blocks.append(Table(accuracy_rows(uci, "accuracy"), caption="Accuracy, mean ± sd over repeats [Wilson 95% "
                        "interval of the mean]"))
    blocks.append(Table(accuracy_rows(uci, "macro_f1"), caption="Macro-F1, mean ± sd over repeats"))
    blocks.append(Table(paired_rows(uci), caption="Paired tests: exact McNemar per repeat, A - B over repeats"))
    blocks.append(Table(per_class_rows(uci), caption="Per-class recall, mean over repeats"))
    blocks.append(Table(aim_rows(uci), caption="Ours (improved) against the best baseline: mean accuracy gap"))
    committed = Path(__file__).resolve().parents[1] / "docs" / "uci_summary.json"
    if c.get("repeats", 0) < 10 and committed.is_file():
        full = json.loads(committed.read_text())
        fc = full.get("config", {})
        blocks.append(Table(accuracy_rows(full, "accuracy"), caption=(
            f"The committed {fc.get('repeats')} x {fc.get('n_folds')} result (docs/uci_summary.json, from "
            "hhmm-fi uci --repeats 10; not recomputed in this run): accuracy, mean ± sd [Wilson 95%]")))
    uci_dir = run / "uci"
    if uci_dir.exists():
        for p in sorted(uci_dir.glob("*.png")):
            blocks.append(Image(p, caption=p.stem.replace("_", " ")))
    return blocks
