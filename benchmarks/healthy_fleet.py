"""Fault-free fleet outcomes of a simulator model variant (the physics check of a speed lever).

Simulates ``--robots`` robots with no faults (random one-object plans, one
chunk) for ``--steps`` observation steps on the model variant ``--variant``
(``SimConfig(variant=...)``, :data:`mjx_env.world.MODEL_VARIANTS`) and prints how many plans ended in success, in
failure, or were still running at the last step, and the steps the finished
plans took. With the pinned model a healthy robot should rarely fail; a lever
that makes grasps fail here changes the physics. To run the simulator's tests
on a variant too::

    HHMM_MJX_VARIANT=iter3 .venv/bin/python -m pytest tests/mjx_env/test_mjx_env.py -p benchmarks.variant_plugin

Example::

    .venv/bin/python benchmarks/healthy_fleet.py --variant iter2 --seed 1 --steps 160
"""

from __future__ import annotations

import argparse


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="base", help="a model variant, mjx_env.world.MODEL_VARIANTS (default base)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--steps", type=int, default=160, help="observation steps per robot (default 160)")
    ap.add_argument("--robots", type=int, default=32)
    a = ap.parse_args(argv)
    import jax
    import numpy as np

    from benchmarks.bench_sim import last_action, plans_finished
    from hhmm_jax.spec import STATUS_CODES
    from mjx_env import env
    from mjx_env.faults import FaultRates
    from mjx_env.fleet import simulate_fleet

    try:
        cfg = env.SimConfig(n_steps=a.steps, variant=a.variant)
    except ValueError as e:
        raise SystemExit(str(e))
    tr = simulate_fleet(jax.random.key(a.seed), cfg, n_robots=a.robots,
                        rates=FaultRates(0.0, 0.0, 0.0, 0.0), chunk_size=a.robots, progress=False)
    last_k, last = last_action(tr.batch)
    done = plans_finished(tr.batch)
    ends = np.take_along_axis(np.asarray(tr.batch.action_end), last_k[:, None], axis=1)[:, 0]
    counts = {name: int(np.sum(done & (last == code)) if name != "running" else np.sum(~done))
              for name, code in STATUS_CODES.items()}
    print(f"variant {a.variant}, seed {a.seed}, {a.robots} healthy robots, {a.steps} steps: "
          f"success {counts['success']}, failure {counts['failure']}, running {counts['running']}")
    print("steps of the finished plans:", sorted(int(x) for x in ends[done]))


if __name__ == "__main__":
    main()
