"""A small run folder for the report's tests: real metrics and plots of synthetic scores, no simulation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from experiments import metrics as M
from experiments import plots
from experiments.methods import METHODS as REGISTRY

METHODS = ("paper_mode", "exact", "exact_counted")
LEARNED = {"em": {"iterations": 4, "converged": True, "final_log_likelihood": -101.5,
                  "history": [-180.0, -120.0, -104.0, -101.5]},
           "counting": {"models_per_group": {"vision": 3, "gripper": 2}}}


def write_run_folder(folder: Path, seed: int = 0) -> Path:
    """``folder`` with metrics.json, the evaluation plots, a uci/ subfolder and a file whose name
    needs quoting in a link; returns ``folder``."""
    rng = np.random.default_rng(seed)
    n, m = 40, 4
    candidates = rng.random((n, m)) < 0.8
    truth = (rng.random((n, m)) < 0.3) & candidates
    fault_type = np.array(["vision", "gripper", "localization", "vision"])
    sharpness = {"paper_mode": 0.2, "exact": 0.6, "exact_counted": 0.7}
    methods = {name: M.evaluate_method(np.clip(truth * s + rng.random((n, m)) * (1 - s), 0, 1), candidates, truth,
                                       fault_type=fault_type, n_bootstrap=20, seed=seed)
               for name, s in sharpness.items()}
    folder.mkdir(parents=True, exist_ok=True)
    metrics = {"config": {"seed": seed, "scale": "test", "source": "synthetic", "theta": 0.5},
               "n_cases": n, "n_heldout": n, "methods": methods, "summary": M.summary_rows(methods, {n: REGISTRY[n].title for n in methods})}
    (folder / "metrics.json").write_text(json.dumps(M.to_jsonable(metrics)))
    bars = M.accuracy_bar_arrays(methods, ("top-1", "top-2"))
    plots.save_png(plots.plot_accuracy_bars(bars["values"], bars["ci_low"], bars["ci_high"], bars["group_labels"],
                                            bars["series_labels"]), folder / "accuracy.png")
    curve = methods["exact"]["threshold_curve"]
    plots.save_png(plots.plot_threshold_curves(curve["thetas"], {k: v["threshold_curve"]["accuracy"]
                                                                 for k, v in methods.items()}, marked_theta=0.5),
                   folder / "threshold.png")
    plots.save_png(plots.plot_reliability_diagram({k: v["calibration"] for k, v in methods.items()}),
                   folder / "reliability.png")
    for name, res in methods.items():
        c = res["confusion"]
        plots.save_png(plots.plot_confusion_matrix(c["matrix"], c["labels"]), folder / f"confusion_{name}.png")
    (folder / "uci").mkdir(exist_ok=True)
    (folder / "uci" / "summary.json").write_text("{}")
    (folder / "notes & more.txt").write_text("a file whose name needs quoting in a link")
    return folder
