"""The main job's HTML report: every metric and plot, with short explanations."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from experiments.report import Image, Section, Table, write_html_report

EXPLAIN = {
    "summary": (
        "One evaluation case is one held-out plan at its first failed action. Each method ranks the "
        "failure models related to that action (the candidates) by its belief that the model is faulty. "
        "Top-1 is the fraction of cases whose highest-ranked candidate is a true cause (cases whose "
        "failure had no modelled cause among the candidates are counted separately, not dropped). "
        "Intervals are 95% Wilson intervals from the number of cases. F1 is for the set of candidates "
        "over the threshold against the true set (micro-averaged). ECE is the expected calibration "
        "error of the per-model probabilities (0 = calibrated)."),
    "accuracy": "Top-1/2/3 accuracy per method with 95% intervals; below, top-1 split by the true fault type.",
    "sets": ("Multiple faults: the isolated set is every candidate with probability >= theta (for the "
             "detection-conditioned method also its most probable cause set). Precision, recall and F1 "
             "are micro-averaged over models; the macro figure averages per case."),
    "calibration": ("A calibrated method's points lie on the diagonal: of all models given probability "
                    "about p, a fraction p is truly faulty. The heuristic's scores are not probabilities."),
    "threshold": "Exact-match accuracy of the isolated set as the threshold theta varies (the dotted line is the theta used).",
    "delay": ("Steps from the true fault's onset to the first step at which the method's per-step belief "
              "in the true cause exceeded theta (only faults it did isolate)."),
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


def _img(run: Path, name: str, caption: str = "") -> list:
    p = run / name
    return [Image(p, caption=caption)] if p.exists() else []


def _fmt_ci(lo, hi) -> str:
    return f"[{lo:.2f}, {hi:.2f}]" if lo == lo and hi == hi else "-"


def write_main_report(run: Path, config, learned: dict, evaluation: dict, scen: dict | None,
                      uci: dict | None) -> Path:
    """Write ``run/report.html`` from the run folder's files and the steps' summaries."""
    run = Path(run)
    metrics = json.loads((run / "metrics.json").read_text())
    methods = metrics["methods"]
    sections = []
    cfg = dict(metrics["config"])
    sections.append(Section("Run", "What was run. Re-running with the same configuration gives the same numbers.", [
        Table({**cfg, "held-out plans": metrics["n_heldout"], "evaluation cases": metrics["n_cases"]})]))
    rows = [{"method": r["method"], "what": r["description"], "cases": r["cases"],
             "top-1": r["top1"], "95% CI": _fmt_ci(*r["top1_ci"]), "top-2": r["top2"],
             "F1 (micro)": r["f1_micro"], "ECE": r["ece"]} for r in metrics["summary"]]
    sections.append(Section("Isolation accuracy", EXPLAIN["summary"], [Table(rows)]))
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
            cal_rows.append({"method": name, "ECE": c.get("ece"),
                             "95% CI": _fmt_ci(ci.get("low", float("nan")), ci.get("high", float("nan")))})
    sections.append(Section("Calibration", EXPLAIN["calibration"], _img(run, "reliability.png") + [Table(cal_rows)]))
    sections.append(Section("Accuracy against the threshold", EXPLAIN["threshold"], _img(run, "threshold.png")))
    delay_rows = []
    for name, m in methods.items():
        d = m.get("isolation_delay")
        if d:
            delay_rows.append({"method": name, **{k: v for k, v in d.items() if not isinstance(v, (list, dict))}})
    sections.append(Section("Steps from fault onset to isolation", EXPLAIN["delay"], [Table(delay_rows)]))
    conf_blocks = []
    for name in methods:
        conf_blocks += _img(run, f"confusion_{name}.png")
    sections.append(Section("Confusion matrices", EXPLAIN["confusion"], conf_blocks))
    em = learned.get("em", {})
    sections.append(Section("Learning", EXPLAIN["learning"], [
        Table({"EM iterations": em.get("iterations"), "EM converged": em.get("converged"),
               "final log-likelihood": em.get("final_log_likelihood"),
               "counting: models per group": learned.get("counting", {}).get("models_per_group")}),
        Table({"iteration": list(range(len(em.get("history", [])))), "log-likelihood": em.get("history", [])},
              caption="EM log-likelihood per iteration (never decreases)")]))
    if scen:
        blocks = []
        for r in scen["scenarios"]:
            blocks.append(f"Scenario {r['scenario']}: {r['description']}. Actions: {r['actions']}.")
            blocks += _img(run, scen["figures"][f"{r['scenario']}_paper"], "paper mode, hand-set CPTs")
            blocks += _img(run, scen["figures"][f"{r['scenario']}_exact"], "exact mode, EM-learned CPTs")
        sections.append(Section("The paper's scenarios", EXPLAIN["scenarios"], blocks))
        sections.append(Section("Table 2: states with and without relations", EXPLAIN["table2"],
                                [Table(scen["table2"])] + _img(run, "table2.png")))
    if uci:
        sections.append(Section("Real data: UCI robot execution failures", EXPLAIN["uci"], _uci_blocks(run, uci)))
    files = sorted(p.name for p in run.iterdir() if p.is_file())
    sections.append(Section("Files", "Everything in this run folder (formats in the project README).",
                            [Table({"file": files})]))
    return write_html_report(run / "report.html", "Failure isolation: evaluation report", sections,
                             subtitle="hhmm-fi main job")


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
