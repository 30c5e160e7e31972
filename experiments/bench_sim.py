"""Benchmark: robot physics steps per second vs fleet size, MJX vs C MuJoCo.

MJX: ``mjx_env.env.rollout`` (controller + sensors + physics, the full fleet
simulator) for ``--steps`` observation steps; reported as physics steps per
second = robots x steps x substeps / run time. Compile time is separate.
C MuJoCo: ``mujoco.rollout`` stepping the same model with the same per-robot
control sequences (recorded from... a fixed open-loop drive/grasp control
pattern, same length) on ``--threads`` host threads.

Example (CPU, small)::

    .venv/bin/python experiments/bench_sim.py --sizes 4 16 --steps 40 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--steps", type=int, default=40, help="observation steps per robot")
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--device", default=None, help="JAX platform: cpu, gpu (default: JAX's default)")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--json", default=None, help="write results here")
    ap.add_argument("--fleet", type=int, default=0,
                    help="also time a whole plan of a fleet of this many robots (SimConfig defaults, one chunk) "
                         "simulated and turned into traces, cold (with compile) and warm")
    a = ap.parse_args(argv)
    if a.device:
        os.environ["JAX_PLATFORMS"] = a.device
    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout as mj_rollout

    from mjx_env import env, faults as F, plans as P, world

    cfg = env.SimConfig(n_steps=a.steps, substeps=a.substeps)
    m = world.load_model()
    ix = world.index(m)
    rows = []
    for n in a.sizes:
        rng = np.random.default_rng(0)
        ps = P.random_plans(rng, n, 1, 1)
        pa = P.plans_to_arrays(ps, cfg.max_plan_actions)
        fl = F.sample_faults(rng, pa.in_plan, pa.object_xy, F.FaultRates())
        keys = jax.random.split(jax.random.key(0), n)
        t0 = time.perf_counter()
        jax.block_until_ready(env.rollout(cfg, pa, fl, keys))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(env.rollout(cfg, pa, fl, keys))
        run = time.perf_counter() - t0
        nsteps = n * a.steps * a.substeps
        # C MuJoCo: same model, an open-loop control pattern of the same length, per robot
        T = a.steps * a.substeps
        ctrl = np.zeros((n, T, m.nu))
        ctrl[:, :, ix.ctrl_drive[0]] = 0.3
        ctrl[:, :, ix.ctrl_drive[2]] = rng.uniform(-0.5, 0.5, (n, 1))
        ctrl[:, :, ix.ctrl_lift] = 0.3
        ctrl[:, :, list(ix.ctrl_finger)] = 0.15
        d = mujoco.MjData(m)
        state0 = np.zeros((n, mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
        mujoco.mj_getState(m, d, state0[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        state0[:] = state0[0]
        datas = [mujoco.MjData(m) for _ in range(a.threads)]
        with mj_rollout.Rollout(nthread=a.threads) as r:
            t0 = time.perf_counter()
            r.rollout([m] * n, datas, state0, ctrl)
            c_time = time.perf_counter() - t0
        rows.append(dict(robots=n, physics_steps=nsteps, mjx_compile_s=first - run, mjx_run_s=run,
                         mjx_steps_per_s=nsteps / run, c_run_s=c_time, c_steps_per_s=nsteps / c_time,
                         c_threads=a.threads, device=str(jax.devices()[0])))
    print(f"{'robots':>7} {'MJX steps/s':>12} {'MJX run s':>10} {'compile s':>10} {'C steps/s':>12} {'C threads':>9}")
    for r_ in rows:
        print(f"{r_['robots']:>7} {r_['mjx_steps_per_s']:>12.0f} {r_['mjx_run_s']:>10.2f} {r_['mjx_compile_s']:>10.1f} "
              f"{r_['c_steps_per_s']:>12.0f} {r_['c_threads']:>9}")
    print("device:", rows[0]["device"])
    if a.fleet:
        from mjx_env.fleet import simulate_fleet
        fleet_rows = []
        for attempt in ("cold", "warm"):
            t0 = time.perf_counter()
            tr = simulate_fleet(jax.random.key(1), env.SimConfig(), n_robots=a.fleet, chunk_size=a.fleet,
                                progress=False)
            secs = time.perf_counter() - t0
            T = tr.batch.symbols.shape[1]
            fleet_rows.append(dict(fleet=a.fleet, attempt=attempt, seconds=secs, obs_steps=T,
                                   physics_steps=a.fleet * T * env.SimConfig().substeps))
            print(f"fleet of {a.fleet} robots, {T} observation steps, whole plan -> traces ({attempt}): {secs:.1f} s")
        rows.append({"fleet": fleet_rows})
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
