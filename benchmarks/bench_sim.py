"""Benchmark: robot physics steps per second vs fleet size, MJX vs C MuJoCo.

MJX: ``mjx_env.env.rollout`` (controller + sensors + physics, the full fleet
simulator) for ``--steps`` observation steps; reported as physics steps per
second = robots x steps x substeps / run time. Compile time is separate.
C MuJoCo: ``mujoco.rollout`` stepping the same model for the same number of
physics steps with a fixed open-loop drive/grasp control pattern (physics
only, no controller or sensors) on ``--threads`` host threads.

``--variants`` times the same rollout on modified models
(``SimConfig(variant=...)``, :data:`mjx_env.world.MODEL_VARIANTS`; speed levers,
not adopted physics: see benchmarks/LOG.md): ``iter2`` (2 solver iterations, 4
line-search iterations), ``cg`` (the CG solver), ``capsule_fingers``
(finger boxes as capsules: capsule-sphere/capsule-capsule collisions instead
of the convex routines), ``cylinder_foot`` (the pin's box foot as a cylinder),
``lean`` (all of ``iter2``, ``capsule_fingers`` and ``cylinder_foot``),
``iter3`` (3 and 6 iterations), ``ls4`` (4 line-search iterations, solver
iterations unchanged), ``valid`` (``iter3``, ``ls4`` and ``cylinder_foot``: the
levers that kept the simulator's tests and healthy-fleet outcomes, benchmarks/LOG.md);
``a+b`` applies both. C MuJoCo runs for the ``base`` variant only.

Example (CPU, small)::

    .venv/bin/python benchmarks/bench_sim.py --sizes 4 16 --steps 40 --json out.json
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
    ap.add_argument("--variants", nargs="+", default=["base"], help="model variants to time (module docstring)")
    ap.add_argument("--impl", default="jax", choices=("jax", "warp"),
                    help="MJX implementation (SimConfig.impl; 'warp' needs warp-lang)")
    ap.add_argument("--c-max-robots", type=int, default=1 << 30, help="run C MuJoCo only up to this fleet size")
    ap.add_argument("--fleet", type=int, default=0,
                    help="also time a whole plan of a fleet of this many robots (SimConfig defaults, one chunk) "
                         "simulated and turned into traces, cold (with compile) and warm")
    a = ap.parse_args(argv)
    if a.device:
        os.environ["JAX_PLATFORMS"] = a.device
    from mjx_env import env, world

    for variant in a.variants:
        try:
            world.check_variant(variant, "--variants")
        except ValueError as e:
            raise SystemExit(str(e))
    m = world.load_model()
    ix = world.index(m)
    rows = []
    for variant in a.variants:
        cfg = env.SimConfig(n_steps=a.steps, substeps=a.substeps, impl=a.impl, variant=variant)
        rows += _bench_sizes(a, cfg, m, ix, variant)
    print(f"{'variant':>16} {'robots':>7} {'MJX steps/s':>12} {'MJX run s':>10} {'compile s':>10} "
          f"{'C steps/s':>12} {'C threads':>9}")
    for r_ in rows:
        c = f"{r_['c_steps_per_s']:>12.0f} {r_['c_threads']:>9}" if r_.get("c_steps_per_s") else f"{'-':>12} {'-':>9}"
        print(f"{r_['variant']:>16} {r_['robots']:>7} {r_['mjx_steps_per_s']:>12.0f} {r_['mjx_run_s']:>10.2f} "
              f"{r_['mjx_compile_s']:>10.1f} {c}")
    print("device:", rows[0]["device"])
    fleet(a, rows)
    if a.json:
        from hhmm_jax.fileio import atomic_write_text
        atomic_write_text(a.json, json.dumps(rows, indent=2))


def _bench_sizes(a, cfg, m, ix, variant):
    """The MJX rows of one variant (and C MuJoCo's for ``base``) at every ``--sizes`` fleet size."""
    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout as mj_rollout

    from mjx_env import env, faults as F, plans as P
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
        row = dict(variant=variant, impl=a.impl, robots=n, physics_steps=nsteps, mjx_compile_s=first - run, mjx_run_s=run,
                   mjx_steps_per_s=nsteps / run, device=str(jax.devices()[0]))
        print(f"  {variant} ({a.impl}) {n} robots: MJX {nsteps / run:.3g} steps/s (compile {first - run:.1f} s)", flush=True)
        if variant == "base" and n <= a.c_max_robots:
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
            row.update(c_run_s=c_time, c_steps_per_s=nsteps / c_time, c_threads=a.threads)
        rows.append(row)
    return rows


def last_action(batch):
    """``(k, status)``, each ``[B]``: the index of each robot's last executed action and its status."""
    import numpy as np
    am = np.asarray(batch.action_mask)
    k = np.maximum(am.sum(1) - 1, 0)
    return k, np.take_along_axis(np.asarray(batch.action_status), k[:, None], axis=1)[:, 0]


def plans_finished(batch):
    """``[B]`` bool: the robot's last executed action ended (success or failure), not still running."""
    import numpy as np
    from hhmm_jax.spec import STATUS_CODES
    return np.asarray(batch.action_mask).any(1) & (last_action(batch)[1] != STATUS_CODES["running"])


def fleet(a, rows):
    """With ``--fleet N``: time a whole plan of N robots, simulated and turned into traces (cold, warm)."""
    if a.fleet:
        import jax

        from mjx_env import env
        from mjx_env.fleet import simulate_fleet
        fleet_rows = []
        for attempt in ("cold", "warm"):
            t0 = time.perf_counter()
            tr = simulate_fleet(jax.random.key(1), env.SimConfig(impl=a.impl), n_robots=a.fleet, chunk_size=a.fleet,
                                progress=False)
            secs = time.perf_counter() - t0
            T = tr.batch.symbols.shape[1]
            done = plans_finished(tr.batch)
            fleet_rows.append(dict(fleet=a.fleet, attempt=attempt, seconds=secs, obs_steps=T,
                                   physics_steps=a.fleet * T * env.SimConfig().substeps,
                                   plans_finished=int(done.sum())))
            print(f"fleet of {a.fleet} robots, {T} observation steps, whole plan -> traces ({attempt}): {secs:.1f} s; "
                  f"{int(done.sum())} of {a.fleet} plans finished (the others still running at the last step)")
        rows.append({"fleet": fleet_rows})


if __name__ == "__main__":
    main()
