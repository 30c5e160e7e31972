"""The robot's executive: one state machine per robot over the plan (pure JAX, one robot).

The controller sees only the robot's *believed* pose (odometry, corrected by
feature-based localisation while that works) and *perceived* object
positions, so faults mislead it. Per observation step it maps the current
action and phase to commands ``(v, omega, lift, finger)``; the observer part
decides each action's outcome from what the robot senses:

* move_to_obj(X): drive to a stand-off pose facing X's mapped position;
  success iff it arrived (believed) and the depth camera puts X in the
  grasp window (within 8 cm laterally, 10 cm in range).
* pick_up(X): refresh the grasp point from the recognition detection, lower,
  open, creep until the (believed) gripper centre is at the grasp point, close,
  lift; success iff both finger pressures exceed 1 N.
* move_to_loc(Z): drive the gripper over zone Z; success iff it arrived
  (believed) and the feature pose agrees (gripper within 0.2 m of Z).
* put_down(X): lower, open, back off; success iff the depth camera sees X on
  the floor within 0.3 m of the place (the last zone).

Failures are retried ``retries[type]`` times (a new executed action each);
when retries are exhausted the plan aborts (``abort_on_failure``) or moves on.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from mjx_env import world
from mjx_env.plans import MOVE_TO_LOC, PICK_UP, PUT_DOWN
from mjx_env.sensors import F32, wrap

STANDOFF = 0.20
LIFT_TRAVEL = 0.30
# Phase durations (observation steps) per action type; 0 = not a phase.
#                 p0  p1  p2  p3  p4
PHASES = jnp.array([[70, 0, 0, 0, 0],      # move_to_obj: drive (timeout)
                    [80, 0, 0, 0, 0],      # move_to_loc: drive (timeout)
                    [5, 30, 8, 8, 1],      # pick_up: lower+open, creep (timeout), close, lift, check
                    [8, 6, 8, 1, 0]],      # put_down: lower, open, back off, check
                   jnp.int32)
LAST_PHASE = jnp.array([0, 0, 4, 3], jnp.int32)


class CtlState(NamedTuple):
    p: Any          # [] int32 plan action pointer
    e: Any          # [] int32 executed-action index
    attempt: Any    # [] int32 retries used on the current plan action
    phase: Any      # [] int32
    timer: Any      # [] int32 steps spent in the phase
    done: Any       # [] bool, plan finished or aborted
    belief: Any     # [3] believed pose (x, y, yaw)
    scene_xy: Any   # [3, 2] believed object positions (scene map)
    grasp_xy: Any   # [3, 2] grasp points from recognition
    dest: Any       # [] int32 last zone, -1 none
    held: Any       # [] int32 slot believed held, -1 none
    place_xy: Any   # [2] where put_down should leave the object


def init_ctl(scene_xy) -> CtlState:
    z = jnp.zeros((), jnp.int32)
    return CtlState(z, z, z, z, z, jnp.zeros((), bool), jnp.zeros(3, F32), scene_xy.astype(F32),
                    scene_xy.astype(F32), z - 1, z - 1, jnp.zeros(2, F32))


def goto(belief, goal, dist_des, vmax):
    """Go-to-point for a unicycle: ``(v, omega, arrived)``."""
    d = goal - belief[:2]
    dist = jnp.linalg.norm(d)
    err = wrap(jnp.arctan2(d[1], d[0]) - belief[2])
    omega = jnp.clip(2.5 * err, -1.5, 1.5)
    v = jnp.clip(3.0 * (dist - dist_des), -vmax, vmax) * jnp.clip(jnp.cos(err), 0.0, 1.0) ** 4
    arrived = (jnp.abs(dist - dist_des) < 0.03) & (jnp.abs(err) < 0.06)
    return v, omega, arrived


def act(ctl: CtlState, atype, target, sense: dict):
    """One observation step of the current action.

    Args:
      ctl: controller state; ``atype``/``target``: current plan action.
      sense: what the robot senses this step: ``feature`` [3], ``det_rel`` [2]
        (recognition, base frame), ``det_vis`` [], ``depth_rel`` [2] (base frame),
        ``depth_world`` [2] (feature frame), ``depth_z`` [], ``depth_vis`` [], ``touch`` [2] (measured, N).

    Returns:
      ``(ctl, cmd, finished, success, info)``: updated state (phase/timer/map;
      the pointer is advanced by :func:`advance`), ``cmd`` = (v, omega, lift,
      finger) and diagnostics ``info`` (``expect_grip``, ``engaged``).
    """
    s = jnp.clip(target, 0, 2)
    r = jnp.asarray(world.OBJECT_RADIUS, F32)[s]
    h = jnp.asarray(world.OBJECT_GRASP_HEIGHT, F32)[s]
    zone = jnp.asarray(world.ZONES_XY, F32)[jnp.clip(target, 0, 2)]
    b = ctl.belief
    feat = sense["feature"]
    feat_grip = feat[:2] + world.GRIP_OFFSET * jnp.stack([jnp.cos(feat[2]), jnp.sin(feat[2])])
    holding = ctl.held >= 0
    hh = jnp.asarray(world.OBJECT_GRASP_HEIGHT, F32)[jnp.clip(ctl.held, 0, 2)]
    travel_lift = jnp.where(holding, hh + world.LIFT_UP, LIFT_TRAVEL)
    travel_finger = jnp.where(holding, world.FINGER_CLOSED, world.FINGER_OPEN)
    ph, tm = ctl.phase, ctl.timer
    first = (ph == 0) & (tm == 0)

    # -- move_to_obj -------------------------------------------------------------------
    dd = world.GRIP_OFFSET + STANDOFF + r
    v0, w0, arr0 = goto(b, ctl.scene_xy[s], dd, 0.5)
    dr = sense["depth_rel"]
    window = sense["depth_vis"] & (jnp.abs(dr[1]) < 0.08) & (jnp.abs(dr[0] - dd) < 0.10)
    mo = dict(cmd=(v0, w0, travel_lift, travel_finger), fin=arr0 | (tm + 1 >= PHASES[0, 0]),
              ok=arr0 & window, next_phase=False)

    # -- move_to_loc -------------------------------------------------------------------
    v1, w1, arr1 = goto(b, zone, world.GRIP_OFFSET, 0.5)
    ml = dict(cmd=(v1, w1, travel_lift, travel_finger), fin=arr1 | (tm + 1 >= PHASES[1, 0]),
              ok=arr1 & (jnp.linalg.norm(feat_grip - zone) < 0.2), next_phase=False)

    # -- pick_up -------------------------------------------------------------------------
    seen = feat[:2] + jnp.stack([jnp.cos(feat[2]) * sense["det_rel"][0] - jnp.sin(feat[2]) * sense["det_rel"][1],
                                 jnp.sin(feat[2]) * sense["det_rel"][0] + jnp.cos(feat[2]) * sense["det_rel"][1]])
    gxy = jnp.where(first & sense["det_vis"], seen, ctl.grasp_xy[s])
    v2, w2, arr2 = goto(b, gxy, world.GRIP_OFFSET, 0.2)
    d_g = gxy - b[:2]
    w_align = jnp.clip(2.5 * wrap(jnp.arctan2(d_g[1], d_g[0]) - b[2]), -1.0, 1.0)
    pv = jnp.select([ph == 1], [v2], 0.0)
    pw = jnp.select([ph == 0, ph == 1], [w_align, w2], 0.0)
    plift = jnp.where(ph >= 3, h + world.LIFT_UP, h)
    pfing = jnp.where(ph >= 2, world.FINGER_CLOSED, world.FINGER_OPEN)
    pu = dict(cmd=(pv, pw, plift, pfing), fin=ph == 4, ok=jnp.min(sense["touch"]) > 1.0,
              next_phase=(ph == 1) & arr2)

    # -- put_down ------------------------------------------------------------------------
    place = jnp.where(first, jnp.where(ctl.dest >= 0, jnp.asarray(world.ZONES_XY, F32)[jnp.clip(ctl.dest, 0, 2)],
                                       feat_grip), ctl.place_xy)
    dv = jnp.where(ph == 2, -0.2, 0.0)
    dlift = jnp.where(ph >= 2, LIFT_TRAVEL, h + 0.01)
    dfing = jnp.where(ph >= 1, world.FINGER_OPEN, world.FINGER_CLOSED)
    rest = jnp.asarray(world.OBJECT_REST_Z, F32)[s]
    on_floor = sense["depth_vis"] & (jnp.linalg.norm(sense["depth_world"] - place) < 0.3) & (sense["depth_z"] < rest + 0.05)
    pd = dict(cmd=(dv, 0.0 * dv, dlift, dfing), fin=ph == 3, ok=on_floor, next_phase=False)

    branches = [mo, ml, pu, pd]
    sel = lambda key: jnp.select([atype == i for i in range(4)], [br[key] for br in branches], False)
    cmd = tuple(jnp.select([atype == i for i in range(4)], [jnp.asarray(br["cmd"][j], F32) for br in branches], 0.0)
                for j in range(4))
    fin, ok, nxt = sel("fin"), sel("ok"), sel("next_phase")
    dur = PHASES[jnp.clip(atype, 0, 3), jnp.clip(ph, 0, 4)]
    step_phase = (tm + 1 >= dur) | nxt
    phase = jnp.where(step_phase, ph + 1, ph)
    timer = jnp.where(step_phase, 0, tm + 1)

    is_obj = atype != MOVE_TO_LOC
    grasp_xy = ctl.grasp_xy.at[s].set(jnp.where((atype == PICK_UP), gxy, ctl.grasp_xy[s]))
    held = jnp.where((atype == PICK_UP) & fin, jnp.where(ok, s, -1), ctl.held)
    held = jnp.where((atype == PUT_DOWN) & fin, -1, held)
    scene = ctl.scene_xy
    scene = jnp.where(holding, scene.at[jnp.clip(ctl.held, 0, 2)].set(feat_grip), scene)
    scene = jnp.where((atype == PUT_DOWN) & fin & ok, scene.at[s].set(sense["depth_world"]), scene)
    dest = jnp.where((atype == MOVE_TO_LOC) & fin, target, ctl.dest)
    place_xy = jnp.where(atype == PUT_DOWN, place, ctl.place_xy)

    expect_grip = (((atype == PICK_UP) & ((ph >= 3) | ((ph == 2) & (tm >= 4))))
                   | (holding & ~((atype == PUT_DOWN) & (ph >= 1))))
    engaged = cmd[3] < 0.5 * world.FINGER_OPEN
    ctl = ctl._replace(phase=phase, timer=timer, grasp_xy=grasp_xy, held=held, scene_xy=scene,
                       dest=dest, place_xy=place_xy)
    del is_obj
    return ctl, cmd, fin, ok, dict(expect_grip=expect_grip, engaged=engaged)


def advance(ctl: CtlState, fin, ok, atype, n_actions, retries, abort_on_failure: bool, max_exec: int):
    """After a finished action: next plan action, a retry, or abort. ``retries``: [4] int32."""
    retry = fin & ~ok & (ctl.attempt < retries[jnp.clip(atype, 0, 3)])
    move_on = fin & (ok | (~retry & (not abort_on_failure)))
    abort = fin & ~ok & ~retry & abort_on_failure
    p = jnp.where(move_on, ctl.p + 1, ctl.p)
    e = jnp.where(fin, ctl.e + 1, ctl.e)
    done = ctl.done | abort | (p >= n_actions) | (e >= max_exec)
    return ctl._replace(p=p, e=e, attempt=jnp.where(retry, ctl.attempt + 1, jnp.where(fin, 0, ctl.attempt)),
                        phase=jnp.where(fin, 0, ctl.phase), timer=jnp.where(fin, 0, ctl.timer), done=done)
