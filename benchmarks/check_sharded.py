"""The sharded entry points on this machine's devices against the unsharded ones (issue 6).

For the reference workload: :func:`hhmm_jax.sharding.filter_sharded` (per-step p_up) and
:func:`~hhmm_jax.sharding.viterbi_sharded` over a mesh of all local devices, against
:func:`~hhmm_jax.fast.filter_fast` and :func:`~hhmm_jax.fast_viterbi.viterbi_fast` on the whole batch
on one device: the largest difference, and the seconds of each (median of ``--repeat`` runs, side by
side in one process). On a GPU this runs the Pallas kernels inside ``shard_map``.

    python benchmarks/check_sharded.py --plans 100000 --out sharded.json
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
import numpy as np  # noqa: E402

from benchmarks.bench_inference import make_workload, slim  # noqa: E402
from hhmm_jax.fast import choose_engine, filter_fast  # noqa: E402
from hhmm_jax.fast_viterbi import viterbi_fast  # noqa: E402
from hhmm_jax.fileio import atomic_write_json  # noqa: E402
from hhmm_jax.params import default_params  # noqa: E402
from hhmm_jax.sharding import batch_mesh, filter_sharded, pad_batch, shard_batch, viterbi_sharded  # noqa: E402


def _median_s(fn, repeat):
    jax.block_until_ready(fn())    # compile and warm up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plans", type=float, default=1e5, help="B, plans of the reference workload")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", help="JSON file for the rows")
    args = ap.parse_args(argv)
    mesh = batch_mesh(jax.local_devices())
    spec, full = make_workload(int(args.plans))
    full = pad_batch(full, mesh.size)
    params = default_params(spec)
    fast_batch = slim(full)
    one, full_one = (jax.device_put(b, jax.local_devices()[0]) for b in (fast_batch, full))
    sharded, full_sharded = shard_batch(fast_batch, mesh), shard_batch(full, mesh)
    rows = []
    for name, direct, split in (    # the timed calls include the entry points' checks of batch against params
            ("filter p_up", lambda: filter_fast(params, one, outputs=("p_up",)).p_up,
             lambda: filter_sharded(params, sharded, mesh, outputs=("p_up",)).p_up),
            ("viterbi log_prob", lambda: viterbi_fast(params, full_one).log_prob,
             lambda: viterbi_sharded(params, full_sharded, mesh).log_prob)):
        a, b = np.asarray(direct(), np.float64), np.asarray(split(), np.float64)
        fin = np.isfinite(a)
        row = dict(check=name, B=int(full.symbols.shape[0]), devices=mesh.size,
                   device=str(jax.devices()[0].device_kind), engine=choose_engine(params, one)[0],
                   same_infinities=bool(np.array_equal(np.isinf(a), np.isinf(b))),
                   max_abs_diff=float(np.max(np.abs(a - b)[fin], initial=0.0)),
                   max_rel_diff=float(np.max((np.abs(a - b) / np.maximum(1.0, np.abs(a)))[fin], initial=0.0)),
                   direct_s=_median_s(direct, args.repeat), sharded_s=_median_s(split, args.repeat))
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        atomic_write_json(args.out, {"schema": "check_sharded", "schema_version": 1, "jax": jax.__version__,
                                     "rows": rows})
    # float32 rounding only: shards of other sizes may be vectorised differently (log_prob sums T terms)
    bad = [r["check"] for r in rows if not r["same_infinities"] or r["max_rel_diff"] > 1e-6]
    if bad:
        raise SystemExit(f"sharded results differ from one device's beyond float32 rounding: {bad}")


if __name__ == "__main__":
    main()
