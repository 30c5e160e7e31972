"""Seconds per E-step of the Pallas E-step kernel (``hhmm_jax.estep_pallas``) by loop option.

The reference workload of ``bench_inference.py`` (T = 256, K = 16, M = 8, default parameters);
variants named ``uN`` (N time steps a loop iteration) + ``_div`` / ``_rcp`` (the normaliser by
division, or by the GPU's reciprocal instruction, one a step). Each variant is compiled, run once,
then timed ``--repeat`` times (median); its counts are compared with the first variant's (largest
relative difference), all in one process on one device.

    python benchmarks/bench_estep.py --plans 1e6 --variants u1_div,u2_rcp,u4_rcp --out estep.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.bench_inference import make_workload  # noqa: E402
from hhmm_jax.batch import PlanBatch  # noqa: E402
from hhmm_jax.estep_pallas import e_step_pallas  # noqa: E402
from hhmm_jax.fileio import atomic_write_json  # noqa: E402
from hhmm_jax.params import HHMMParams, default_params  # noqa: E402


def parse_variant(name: str) -> dict:
    """``{"unroll": N, "fast_reciprocal": bool}`` of a name ``uN_div`` or ``uN_rcp``."""
    parts = name.split("_")
    if len(parts) != 2 or parts[0][:1] != "u" or not parts[0][1:].isdigit() or parts[1] not in ("div", "rcp"):
        raise SystemExit(f"--variants: {name!r}; use uN_div or uN_rcp (N >= 1 steps a loop iteration)")
    return dict(unroll=int(parts[0][1:]), fast_reciprocal=parts[1] == "rcp")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plans", type=float, default=1e5)
    ap.add_argument("--variants", default="u1_div,u1_rcp,u2_rcp,u4_rcp")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out")
    ap.add_argument("--interpret", action="store_true", help="Pallas interpret mode (a check on a CPU, not a timing)")
    args = ap.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    options = [parse_variant(v) for v in variants]
    spec, batch = make_workload(int(args.plans))
    params = HHMMParams(*(jnp.asarray(x, jnp.float32) for x in default_params(spec)))
    batch = PlanBatch(*(None if x is None else jax.device_put(x) for x in
                        batch._replace(active=None, boundary=None, step_mask=None)))
    G = len(spec.groups)
    rows, first = [], None
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}, B = {int(args.plans)}", flush=True)
    for name, kw in zip(variants, options):
        fn = jax.jit(lambda p, b, kw=kw: e_step_pallas(p, b, G, interpret=args.interpret, **kw))
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(params, batch))
        first_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, batch))
            times.append(time.perf_counter() - t0)
        flat = np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree_util.tree_leaves(out)])
        if first is None:
            first = flat
        diff = float(np.max(np.abs(flat - first) / np.maximum(1.0, np.abs(first))))
        row = dict(variant=name, **kw, B=int(args.plans), first_call_s=first_s, median_s=statistics.median(times),
                   plans_per_s=args.plans / statistics.median(times), max_rel_diff_vs_first=diff,
                   device=jax.devices()[0].device_kind)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        atomic_write_json(args.out, {"schema": "bench_estep", "schema_version": 1, "jax": jax.__version__,
                                     "argv": sys.argv, "rows": rows})


if __name__ == "__main__":
    main()
