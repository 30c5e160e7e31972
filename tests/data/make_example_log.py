"""Writes ``tests/data/example_log.csv``: plans sampled from the generative model on ``example_spec.toml``.

Run once from the repository root (``python tests/data/make_example_log.py``); the log is
committed and the tests read it as a robot's log. Objects are named after their class
(``cup1``, ``bottle1``, ...), destinations are places in a kitchen, channels with
thresholds get raw readings drawn inside their symbol's bin, and ``truth.<model>``
columns carry the sampled upper states.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from experiments.importer import log_rows, write_log_csv
from experiments.pipeline import model_truth_params
from hhmm_jax.batch import take_plans
from hhmm_jax.sampling import TASK_ACTIONS, sample_traces, structure_from_arrays
from hhmm_jax.spec import ChannelSpec, Spec
from hhmm_jax.spec_file import load_spec_file
from hhmm_jax.traces import Labels, Traces

HERE = Path(__file__).resolve().parent
PLACES = ("table", "shelf", "counter")


def example_traces(spec: Spec, n_plans: int, seed: int):
    """``(traces, objects [B][(name, class)], targets [B][K])``: ``n_plans`` sampled plans, unpadded."""
    rng = np.random.default_rng(seed)
    n_obj = rng.integers(1, 3, n_plans)
    classes = rng.integers(0, len(spec.object_classes), (n_plans, 2))
    task = [spec.action_types.index(a) for a in TASK_ACTIONS]
    act_type = np.full((n_plans, 8), -1)
    act_obj = np.full((n_plans, 8), -1)
    for b in range(n_plans):
        for i, o in enumerate(rng.permutation(n_obj[b])):
            act_type[b, 4 * i:4 * i + 4] = task
            act_obj[b, 4 * i:4 * i + 4] = o
    durations = rng.integers(2, 5, (n_plans, 8))
    structure = structure_from_arrays(spec, classes, n_obj, act_type, act_obj, durations)
    params = model_truth_params(spec)
    params = params._replace(pi_up=np.tile([0.8, 0.2], (len(spec.groups), 1)))   # faults common enough to see
    params = params.astype(np.float32)          # the same draws whether or not jax_enable_x64 is on
    tr = sample_traces(jax.random.PRNGKey(seed), spec, params, structure)
    keep = np.arange(n_plans)
    traces = Traces(take_plans(type(tr.batch)(*map(np.asarray, tr.batch)), keep),
                    Labels(*(np.asarray(x)[keep] for x in tr.labels)), {})
    objects = []
    for b in range(n_plans):
        count: dict[str, int] = {}
        row = []
        for o in range(n_obj[b]):
            cls = spec.object_classes[classes[b, o]]
            count[cls] = count.get(cls, 0) + 1
            row.append((f"{cls}{count[cls]}", cls))
        objects.append(row)
    targets = [[str(rng.choice(PLACES)) for _ in range(8)] for _ in range(n_plans)]
    return traces, objects, targets


def raw_reading(ch: ChannelSpec, symbol: int, rng: np.random.Generator) -> float:
    """A raw value inside the bin of ``symbol`` (inner 80%; open bins half as wide as their neighbour)."""
    t = list(ch.thresholds)
    width = t[1] - t[0] if len(t) > 1 else abs(t[0]) or 1.0
    edges = [t[0] - width / 2] + t + [t[-1] + width / 2]
    b = len(t) - symbol if ch.nominal_high else symbol
    lo, hi = edges[b], edges[b + 1]
    return round(float(rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))), 3)


def main(n_plans: int = 12, seed: int = 3) -> Path:
    spec = load_spec_file(HERE / "example_spec.toml")
    traces, objects, targets = example_traces(spec, n_plans, seed)
    header, rows = log_rows(traces, spec, objects, plan_ids=[f"run{b + 1:02d}" for b in range(n_plans)],
                            targets=targets)
    rng = np.random.default_rng(seed)
    for f in spec.failure_types:
        for ch in f.channels:
            if ch.thresholds is None:
                continue
            for i, col in enumerate(header):
                if col.startswith(f.name) and col.endswith(f".{ch.name}"):
                    for row in rows:
                        if row[i]:
                            row[i] = str(raw_reading(ch, ch.symbols.index(row[i]), rng))
    out = write_log_csv(HERE / "example_log.csv", header, rows)
    failed = int((np.asarray(traces.batch.action_status) == 1).any(1).sum())
    print(f"wrote {out}: {n_plans} plans, {len(rows)} rows, {failed} with a failed action")
    return out


if __name__ == "__main__":
    main()
