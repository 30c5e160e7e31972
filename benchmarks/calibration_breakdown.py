"""Where a method's miscalibration sits: its ECE split by failure type and failed action, on run folders.

For each run folder (one holding ``traces_heldout.npz`` and ``params_<set>.json``, as ``hhmm-fi run``
writes them, or a multi-seed run's ``seed_*`` folders) the held-out failures are isolated again with
``--method`` (default the headline ``exact_detection``) and every (case, candidate) pair becomes a
forecast ``p`` of "this model is faulty" against the truth ``y``, as in the main job's ECE. Reported,
pooled over the folders:

- the reliability bins (count, mean ``p``, fraction faulty, the bin's share ``|sum p - sum y| / N``);
- per (failure type, action type): pairs, mean ``p``, fraction faulty, and the group's share of the
  ECE, ``sum_b |sum_{b, group} p - sum_{b, group} y| / N`` (the shares add up to at least the ECE);
- for the group with the largest share: the true causes of its confidently wrong pairs
  (``p > 0.5``, ``y = 0``) and, where the traces record the simulator's state (``obj_xyz``,
  ``pose``, ``belief``), how far the action's object had moved before the action and during it, and
  the largest localisation error during it.

    PYTHONPATH=. python3 benchmarks/calibration_breakdown.py --runs /path/to/run --out /tmp/calib

writes ``/tmp/calib.json`` and ``/tmp/calib.md``.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from experiments import metrics as M
from experiments.methods import METHODS, Calibrated, evaluation_cases
from hhmm_jax.calibration import load_calibration
from hhmm_jax.fileio import FileFormatError, atomic_write_json, atomic_write_text
from hhmm_jax.params import load_params
from hhmm_jax.traces import load_traces

N_BINS = 10
HHMM_METHODS = sorted(name for name, m in METHODS.items() if m.params != "labelled")
"""The methods that read a parameter file (the supervised ones need the labelled fleet instead)."""


def replicate_folders(run: str | Path) -> list[Path]:
    """The folders of one run that hold held-out traces: the run itself, or its ``seed_*`` folders."""
    run = Path(run)
    if (run / "traces_heldout.npz").exists():
        return [run]
    seeds = sorted(p for p in run.glob("seed_*") if (p / "traces_heldout.npz").exists())
    if not seeds:
        raise FileNotFoundError(f"{run}: no traces_heldout.npz in it or in a seed_* folder (a run folder of "
                                "hhmm-fi run is needed)")
    return seeds


def folder_pairs(folder: Path, method: str, params_name: str) -> dict[str, np.ndarray]:
    """Every (case, candidate) pair of one folder: ``p``, ``y``, failure type and action type names, and for
    each pair its case's true causes, object displacement before / during the action and localisation error
    (NaN where the traces lack the simulator's state)."""
    traces, spec, _ = load_traces(folder / "traces_heldout.npz")
    if params_name == "em_calibrated":   # EM's parameters and the run's Platt map of their posterior
        params = Calibrated(load_params(folder / "params_em.json")[0],
                            load_calibration(folder / "calibration_em.json")[0])
    else:
        params = load_params(folder / f"params_{params_name}.json")[0]
    cases = evaluation_cases(traces, spec)
    out = METHODS[method].apply(traces, cases, spec, params)
    cand = np.asarray(out.candidates)
    truth = np.asarray(cases.truth) & cand
    b, ex = traces.batch, traces.extras or {}
    types = np.array([f.name for f in spec.failure_types])
    actions = np.asarray(b.action_type)[cases.plan, cases.action]
    start = np.asarray(b.action_start)[cases.plan, cases.action]
    end = np.asarray(b.action_end)[cases.plan, cases.action]
    obj = np.asarray(b.action_object)[cases.plan, cases.action]
    n = len(cases.plan)
    before, during, loc = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    if all(k in ex for k in ("obj_xyz", "pose", "belief", "object_slot")):
        obj_xyz, slot = np.asarray(ex["obj_xyz"]), np.asarray(ex["object_slot"])
        belief, pose = np.asarray(ex["belief"]), np.asarray(ex["pose"])
        for i, (p, t0, t1, o) in enumerate(zip(cases.plan, start, end, obj)):
            if o >= 0:
                xy = obj_xyz[p, :, slot[p, o], :2]
                before[i] = np.linalg.norm(xy[t0] - xy[0])
                during[i] = np.max(np.linalg.norm(xy[t0:t1] - xy[t0], axis=-1))
            loc[i] = np.max(np.linalg.norm(belief[p, t0:t1, :2] - pose[p, t0:t1, :2], axis=-1))
    causes = np.array(["+".join(sorted(types[cases.model_type[i][truth[i]]])) or "none" for i in range(n)])
    ci, mi = np.nonzero(cand)
    return {"p": np.asarray(out.scores, np.float64)[ci, mi], "y": truth[ci, mi].astype(np.float64),
            "type": types[np.asarray(cases.model_type)[ci, mi]],
            "action": np.asarray(spec.action_types)[actions[ci]], "causes": causes[ci],
            "moved_before": before[ci], "moved_during": during[ci], "loc_error": loc[ci]}


def bin_sums(p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``count, sum_p, sum_y [B]`` of the pairs ``p``, ``y`` in the main job's bins."""
    return M.reliability_bin_sums(p[:, None], y[:, None].astype(bool), n_bins=N_BINS)


def share(sum_p: np.ndarray, sum_y: np.ndarray, total: int) -> np.ndarray:
    """``[B]`` each bin's ``|sum p - sum y| / total`` (summed over the bins: the ECE when ``total`` is all pairs)."""
    return np.abs(np.asarray(sum_p) - np.asarray(sum_y)) / total


def breakdown(pairs: dict[str, np.ndarray]) -> dict[str, Any]:
    """The report's numbers from pooled pairs (see the module docstring)."""
    p, y = pairs["p"], pairs["y"]
    total = len(p)
    count, sum_p, sum_y = bin_sums(p, y)
    shares = share(sum_p, sum_y, total)
    bins = [{"bin": j, "count": int(count[j]), "mean_p": float(sum_p[j] / count[j]),
             "fraction_faulty": float(sum_y[j] / count[j]), "share": float(shares[j])}
            for j in range(N_BINS) if count[j]]
    groups = []
    for t, a in sorted(set(zip(pairs["type"].tolist(), pairs["action"].tolist()))):
        g = (pairs["type"] == t) & (pairs["action"] == a)
        groups.append({"type": t, "action": a, "pairs": int(g.sum()), "mean_p": float(p[g].mean()),
                       "fraction_faulty": float(y[g].mean()), "share": float(share(*bin_sums(p[g], y[g])[1:], total).sum())})
    worst = max(groups, key=lambda r: r["share"])
    sel = (pairs["type"] == worst["type"]) & (pairs["action"] == worst["action"]) & (p > 0.5) & (y == 0)

    def quantiles(x):
        x = x[np.isfinite(x)]
        return [float(v) for v in np.percentile(x, [10, 50, 90])] if x.size else None

    wrong = {"type": worst["type"], "action": worst["action"], "pairs": int(sel.sum()),
             "true_causes": dict(Counter(pairs["causes"][sel].tolist()).most_common()),
             "moved_before_m_p10_p50_p90": quantiles(pairs["moved_before"][sel]),
             "moved_during_m_p10_p50_p90": quantiles(pairs["moved_during"][sel]),
             "loc_error_m_p10_p50_p90": quantiles(pairs["loc_error"][sel])}
    return {"pairs": total, "ece": M.ece_from_bin_sums(count, sum_p, sum_y), "bins": bins, "groups": groups, "worst_group_wrong": wrong}


def markdown(res: dict[str, Any], runs: list[str], method: str, params_name: str) -> str:
    """The breakdown as a short Markdown report."""
    f = lambda x: "" if x is None else f"{x:.3f}"
    lines = [f"# Calibration breakdown: `{method}`, params `{params_name}`", "",
             f"Runs: {', '.join(runs)}. {res['pairs']} (case, candidate) pairs, ECE {res['ece']:.4f}.", "",
             "| bin | pairs | mean p | fraction faulty | share of ECE |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {b['bin']} | {b['count']} | {f(b['mean_p'])} | {f(b['fraction_faulty'])} | {b['share']:.4f} |"
              for b in res["bins"]]
    lines += ["", "| failure type | action | pairs | mean p | fraction faulty | share of ECE |",
              "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {g['type']} | {g['action']} | {g['pairs']} | {f(g['mean_p'])} | {f(g['fraction_faulty'])} | "
              f"{g['share']:.4f} |" for g in sorted(res["groups"], key=lambda r: -r["share"])]
    w = res["worst_group_wrong"]
    q = lambda v: "n/a (no simulator state in the traces)" if v is None else " / ".join(f"{x:.3f}" for x in v)
    lines += ["", f"Largest share: {w['type']} at {w['action']}. Its {w['pairs']} pairs with p > 0.5 that are not "
              "faulty:", "", f"- true causes of their cases: {w['true_causes']}",
              f"- object moved before the action (m, p10 / p50 / p90): {q(w['moved_before_m_p10_p50_p90'])}",
              f"- object moved during the action (m): {q(w['moved_during_m_p10_p50_p90'])}",
              f"- largest localisation error during the action (m): {q(w['loc_error_m_p10_p50_p90'])}", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="run folders of hhmm-fi run")
    ap.add_argument("--method", default="exact_detection", choices=HHMM_METHODS,
                    help="the isolation method (default exact_detection)")
    ap.add_argument("--params", help="which params_<NAME>.json of the folders (default: the method's own set, "
                    "e.g. em_calibrated for exact_detection: params_em.json and calibration_em.json; hand "
                    "for exact_hand)")
    ap.add_argument("--out", required=True, help="output path without suffix (.json and .md are written)")
    a = ap.parse_args(argv)
    a.params = a.params or METHODS[a.method].params
    try:
        folders = [f for r in a.runs for f in replicate_folders(r)]
        per = [folder_pairs(f, a.method, a.params) for f in folders]
    except (FileNotFoundError, FileFormatError) as e:
        ap.error(str(e))
    pairs = {k: np.concatenate([d[k] for d in per]) for k in per[0]}
    res = breakdown(pairs)
    doc = {"schema": "hhmm-fi.calibration-breakdown", "schema_version": 1, "runs": [str(r) for r in a.runs],
           "method": a.method, "params": a.params, **res}
    out = Path(a.out)
    atomic_write_json(out.with_suffix(".json"), M.to_jsonable(doc))
    text = markdown(res, [str(r) for r in a.runs], a.method, a.params)
    atomic_write_text(out.with_suffix(".md"), text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
