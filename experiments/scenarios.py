"""The paper's scenarios I-III, simulated, with Figure-3-like plots, and Table 2.

Each scenario runs in the MJX fleet (one robot each, all in one batch so one
compilation serves them all). For each, the posterior ``P(u = faulty)`` of
every failure model is plotted against the observation step with the
actions and their outcomes (``s``/``f``) marked: once in paper mode with the
hand-set CPTs (as the paper did) and once in exact mode with the learned
CPTs. Table 2 counts the states generated with and without the relation
table for the same traces, beside the paper's figures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments import plots
from hhmm_jax.inference import filter_exact
from hhmm_jax.paper import paper_posterior
from hhmm_jax.params import HHMMParams, default_params
from hhmm_jax.spec import Spec, instantiate_models
from hhmm_jax.state_counts import count_states
from hhmm_jax.traces import Traces

SCENARIOS = ("I", "II", "II-ball", "III")
"""Scenario names (II is split in two plans, the pin and the small ball, as the robot tried both)."""

PAPER_TABLE2 = {"I": (242, 146), "II": (258, 173), "III": (153, 91)}
"""The paper's Table 2: states without / with relations."""

DESCRIPTIONS = {
    "I": "vision fault on the beach ball B: pick_up(B) fails and is retried twice",
    "II": "the gripper cannot close: picking the pin A fails",
    "II-ball": "the gripper cannot close: picking the small ball B fails",
    "III": "a human removes the pin A while the robot approaches it",
}


def simulate_scenarios(spec: Spec, seed: int = 0) -> Traces:
    """The scenarios' traces from the MJX fleet (plan ``i`` is ``SCENARIOS[i]``)."""
    from mjx_env.env import SimConfig
    from mjx_env.faults import no_faults, scenario_faults
    from mjx_env.fleet import simulate
    from mjx_env.plans import scenario_plan
    plans = [scenario_plan(n) for n in SCENARIOS]
    faults = no_faults(len(plans))
    for i, n in enumerate(SCENARIOS):
        faults = scenario_faults(n, faults, i)
    return simulate(jax.random.PRNGKey(seed), plans, faults, SimConfig(), spec, seed)


def _action_labels(spec: Spec, traces: Traces, b: int, object_names: list[str]):
    batch = traces.batch
    n = int(np.asarray(batch.action_mask[b]).sum())
    labels, starts, status = [], [], []
    for k in range(n):
        typ = spec.action_types[int(batch.action_type[b, k])]
        obj = int(batch.action_object[b, k])
        arg = object_names[obj] if obj >= 0 else "dest"
        labels.append(f"{typ}({arg})")
        starts.append(int(batch.action_start[b, k]))
        status.append("f" if int(batch.action_status[b, k]) == 1 else "s")
    return labels, starts, status


def reproduce_paper(out_dir: str | Path, spec: Spec, learned: HHMMParams, seed: int = 0,
                    source: str = "mjx", traces: Traces | None = None) -> dict[str, Any]:
    """Simulate the scenarios, plot them, count their states. Returns a JSON-able summary."""
    from mjx_env.plans import scenario_plan
    out_dir = Path(out_dir)
    if traces is None:
        traces = simulate_scenarios(spec, seed)
    hand = default_params(spec)
    paper = paper_posterior(hand, traces.batch)
    exact = filter_exact(learned, traces.batch)
    counts = count_states(traces.batch, spec)
    rows, figures = [], {}
    for b, name in enumerate(SCENARIOS):
        n_models = int(np.asarray(traces.batch.model_mask[b]).sum())
        plan = scenario_plan(name)
        models = instantiate_models(spec, [c for _, c in plan.objects], [n for n, _ in plan.objects])
        names = [m.name for m in models][:n_models]
        T = int(np.asarray(traces.batch.step_mask[b]).sum())
        labels, starts, status = _action_labels(spec, traces, b, [n for n, _ in plan.objects])
        for mode, probs in (("paper", np.asarray(paper.upper_faulty)), ("exact", np.asarray(exact.p_up))):
            path = out_dir / f"scenario_{name}_{mode}.png"
            plots.save_png(plots.plot_posterior_timeline(
                probs[b, :T, :n_models], names, starts, labels, status,
                title=f"Scenario {name} ({mode} mode): {DESCRIPTIONS[name]}"), path)
            figures[f"{name}_{mode}"] = path.name
        rows.append({"scenario": name, "description": DESCRIPTIONS[name], "steps": T,
                     "actions": " ".join(f"{a}:{s}" for a, s in zip(labels, status)),
                     "states_without": int(counts.without_relations[b]), "states_with": int(counts.with_relations[b]),
                     "final_paper": dict(zip(names, np.round(np.asarray(paper.upper_faulty)[b, T - 1, :n_models], 3).tolist())),
                     "final_exact": dict(zip(names, np.round(np.asarray(exact.p_up)[b, T - 1, :n_models], 3).tolist()))})
    table2 = _table2(counts, rows)
    plots.save_png(plots.plot_state_counts([r["scenario"] for r in table2], [r["ours_with"] for r in table2],
                                           [r["ours_without"] for r in table2]), out_dir / "table2.png")
    return {"scenarios": rows, "table2": table2, "figures": figures}


def _table2(counts, rows) -> list[dict]:
    per_plan_with, per_plan_without = counts.with_relations, counts.without_relations
    ours = {name: (int(per_plan_without[i]), int(per_plan_with[i])) for i, name in enumerate(SCENARIOS)}
    # Scenario II in the paper is one run over both objects: add the two plans.
    merged = {"I": ours["I"], "II": tuple(a + b for a, b in zip(ours["II"], ours["II-ball"])), "III": ours["III"]}
    table = []
    for name, (paper_without, paper_with) in PAPER_TABLE2.items():
        w_o, w = merged[name]
        table.append({"scenario": name, "paper_without": paper_without, "paper_with": paper_with,
                      "paper_gain": round(1 - paper_with / paper_without, 4),
                      "ours_without": w_o, "ours_with": w, "ours_gain": round(1 - w / w_o, 4) if w_o else None})
    return table
