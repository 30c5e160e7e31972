"""The robot's executive: one state machine per robot over the plan (pure JAX, one robot).

The controller sees only the robot's *believed* pose (odometry, corrected by
feature-based localisation while that works) and *perceived* object
positions, so faults mislead it. Per observation step it maps the current
action and phase to commands ``(v, omega, lift, finger)``; the observer part
decides each action's outcome from what the robot senses:

* move_to_obj(X): drive to a stand-off pose facing X's mapped position,
  refined by confident recognitions of X near it (so a wrong but confident
  recognition, a vision fault, misleads the approach); success iff it arrived
  (believed) and the depth camera puts X in the grasp window (within 8 cm
  laterally, 10 cm in range).
* pick_up(X): lower and open while locating the grasp point (the mean of the
  recognition's detections), creep until the (believed) gripper centre is
  within 1 cm of it, close, lift; success iff both finger pressures exceed 1 N.
* move_to_loc(Z): drive the gripper over zone Z; success iff it arrived
  (believed) and the feature pose agrees (gripper within 0.2 m of Z).
* put_down(X): lower until the depth camera sees X on the floor (the last
  5 cm slowly), open, back off; success iff the depth camera sees X on the
  floor within 0.3 m of the place (the last zone).

Failures are retried ``retries[type]`` times (a new executed action each);
when retries are exhausted the plan aborts (``abort_on_failure``) or moves on.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from mjx_env import world
from mjx_env.plans import MOVE_TO_LOC, MOVE_TO_OBJ, PICK_UP, PUT_DOWN
from mjx_env.sensors import F32, wrap

STANDOFF = 0.20
LIFT_TRAVEL = 0.32   # empty gripper while driving: fingers 3 cm above the tallest object
LIFT_RATE = 0.06
"""Most the lift command leads the lift's position (m, per observation step): the lift's stiff
position servo accelerated a held object by hundreds of m/s^2 on a step command, more than the
grip's friction carries (a 0.28 m step dropped every object; 0.15 m was marginal)."""
# Phase durations (observation steps) per action type; 0 = not a phase.
#                 p0  p1  p2  p3  p4
# The drive timeouts fit the longest healthy drive (about 3.8 m after turning round: ~10 s);
# at 70 and 80 steps, 7 of 256 robots of a fault-free fleet timed out on a long drive.
PHASES = jnp.array([[150, 0, 0, 0, 0],     # move_to_obj: drive (timeout)
                    [150, 0, 0, 0, 0],     # move_to_loc: drive (timeout)
                    [5, 40, 8, 8, 1],      # pick_up: lower+open (+ locate), creep (timeout), close, lift, check
                    [12, 6, 8, 1, 0]],     # put_down: lower (the last cm slowly), open, back off, check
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


RECOGNITION_GATE = 0.5
"""A recognition of X refines move_to_obj's goal only within this distance (m) of X's mapped
position: beyond a vision fault's largest offset (0.38 m), short of an external agent's
smallest move (0.6 m)."""
RECOGNITION_GAIN = 0.15
"""Weight of each confident recognition in move_to_obj's goal (an exponential filter): a
persistent wrong recognition moves the goal (91 % of its offset in 15 steps), a single outlier
of a low-similarity fault (at 0.3 one moved the goal 6 cm and failed the approach) does not."""

CREEP_TOL = 0.01
"""Arrival tolerance (m) of the pick-up creep: the gripper centre must end within ~1 cm (plus
the believed pose's error) of the grasp point. The fingers reach 6 cm along the heading; the
drives' 3 cm tolerance stopped the creep short and let a small ball squirt out at the tips."""


def goto(belief, goal, dist_des, vmax, tol=0.03, tol_yaw=0.06):
    """Go-to-point for a unicycle: ``(v, omega, arrived)``; arrived within ``tol`` (m) of the
    distance ``dist_des`` and ``tol_yaw`` (rad) of facing the goal."""
    d = goal - belief[:2]
    dist = jnp.linalg.norm(d)
    err = wrap(jnp.arctan2(d[1], d[0]) - belief[2])
    omega = jnp.clip(2.5 * err, -1.5, 1.5)
    v = jnp.clip(3.0 * (dist - dist_des), -vmax, vmax) * jnp.clip(jnp.cos(err), 0.0, 1.0) ** 4
    arrived = (jnp.abs(dist - dist_des) < tol) & (jnp.abs(err) < tol_yaw)
    return v, omega, arrived


def act(ctl: CtlState, atype, target, sense: dict):
    """One observation step of the current action.

    Args:
      ctl: controller state; ``atype``/``target``: current plan action.
      sense: what the robot senses this step: ``feature`` [3], ``det_rel`` [2]
        (recognition, base frame), ``det_vis`` [], ``depth_rel`` [2] (base frame),
        ``depth_world`` [2] (feature frame), ``depth_z`` [], ``depth_vis`` [], ``touch`` [2] (measured, N),
        ``lift_q`` [] (the lift's position, m), ``recognised`` [] (X recognised with ``high`` similarity).

    Returns:
      ``(ctl, cmd, finished, success, info)``: updated state (phase/timer/map;
      the pointer is advanced by :func:`advance`), ``cmd`` = (v, omega, lift,
      finger) and diagnostics ``info`` (``expect_grip``, ``settling``: the fingers are closing or
      opening, ``engaged``).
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

    # where the recognition puts X (world frame, through the feature pose)
    seen = feat[:2] + jnp.stack([jnp.cos(feat[2]) * sense["det_rel"][0] - jnp.sin(feat[2]) * sense["det_rel"][1],
                                 jnp.sin(feat[2]) * sense["det_rel"][0] + jnp.cos(feat[2]) * sense["det_rel"][1]])

    # -- move_to_obj -------------------------------------------------------------------
    # The goal starts at X's mapped position and is refined by confident recognitions of X
    # that lie near it (a data-association gate: an object moved by >= 0.6 m is not re-found).
    dd = world.GRIP_OFFSET + STANDOFF + r
    goal0 = jnp.where(first, ctl.scene_xy[s], ctl.grasp_xy[s])
    assoc = sense["recognised"] & (jnp.linalg.norm(seen - ctl.scene_xy[s]) < RECOGNITION_GATE)
    goal0 = jnp.where(assoc, goal0 + RECOGNITION_GAIN * (seen - goal0), goal0)
    v0, w0, arr0 = goto(b, goal0, dd, 0.5)
    dr = sense["depth_rel"]
    window = sense["depth_vis"] & (jnp.abs(dr[1]) < 0.08) & (jnp.abs(dr[0] - dd) < 0.10)
    mo = dict(cmd=(v0, w0, travel_lift, travel_finger), fin=arr0 | (tm + 1 >= PHASES[0, 0]),
              ok=arr0 & window, next_phase=False)

    # -- move_to_loc -------------------------------------------------------------------
    v1, w1, arr1 = goto(b, zone, world.GRIP_OFFSET, 0.5)
    ml = dict(cmd=(v1, w1, travel_lift, travel_finger), fin=arr1 | (tm + 1 >= PHASES[1, 0]),
              ok=arr1 & (jnp.linalg.norm(feat_grip - zone) < 0.2), next_phase=False)

    # -- pick_up -------------------------------------------------------------------------
    # the grasp point: the mean of the recognition's detections over the first phase
    mean = jnp.where(first, seen, ctl.grasp_xy[s] + (seen - ctl.grasp_xy[s]) / (tm + 1.0))
    gxy = jnp.where((ph == 0) & sense["det_vis"], mean, ctl.grasp_xy[s])
    v2, w2, arr2 = goto(b, gxy, world.GRIP_OFFSET, 0.2, CREEP_TOL, 0.04)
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
    rest = jnp.asarray(world.OBJECT_REST_Z, F32)[s]
    # lower until the depth camera sees X on the floor (a held object may have crept down in the
    # grip; pressing it into the floor with the stiff lift flung it away on release)
    grounded = sense["depth_vis"] & (sense["depth_z"] < rest + 0.015)
    near = sense["depth_vis"] & (sense["depth_z"] < rest + 0.05)
    lower = jnp.where(grounded, sense["lift_q"],
                      jnp.where(near, jnp.maximum(h + 0.01, sense["lift_q"] - 0.01), h + 0.01))
    dlift = jnp.where(ph >= 2, LIFT_TRAVEL, lower)
    dfing = jnp.where(ph >= 1, world.FINGER_OPEN, world.FINGER_CLOSED)
    on_floor = sense["depth_vis"] & (jnp.linalg.norm(sense["depth_world"] - place) < 0.3) & (sense["depth_z"] < rest + 0.05)
    pd = dict(cmd=(dv, 0.0 * dv, dlift, dfing), fin=ph == 3, ok=on_floor, next_phase=False)

    branches = [mo, ml, pu, pd]
    sel = lambda key: jnp.select([atype == i for i in range(4)], [br[key] for br in branches], False)
    cmd = tuple(jnp.select([atype == i for i in range(4)], [jnp.asarray(br["cmd"][j], F32) for br in branches], 0.0)
                for j in range(4))
    lift_q = sense["lift_q"]
    cmd = (cmd[0], cmd[1], lift_q + jnp.clip(cmd[2] - lift_q, -LIFT_RATE, LIFT_RATE), cmd[3])
    fin, ok, nxt = sel("fin"), sel("ok"), sel("next_phase")
    dur = PHASES[jnp.clip(atype, 0, 3), jnp.clip(ph, 0, 4)]
    step_phase = (tm + 1 >= dur) | nxt
    phase = jnp.where(step_phase, ph + 1, ph)
    timer = jnp.where(step_phase, 0, tm + 1)

    is_obj = atype != MOVE_TO_LOC
    grasp_xy = ctl.grasp_xy.at[s].set(jnp.select([atype == PICK_UP, atype == MOVE_TO_OBJ], [gxy, goal0],
                                                 ctl.grasp_xy[s]))
    held = jnp.where((atype == PICK_UP) & fin, jnp.where(ok, s, -1), ctl.held)
    held = jnp.where((atype == PUT_DOWN) & fin, -1, held)
    scene = ctl.scene_xy
    gripping = holding & ~((atype == PUT_DOWN) & (ph >= 1))      # released once put_down opens the fingers
    scene = jnp.where(gripping, scene.at[jnp.clip(ctl.held, 0, 2)].set(feat_grip), scene)
    scene = jnp.where((atype == PUT_DOWN) & fin & ok, scene.at[s].set(sense["depth_world"]), scene)
    dest = jnp.where((atype == MOVE_TO_LOC) & fin, target, ctl.dest)
    place_xy = jnp.where(atype == PUT_DOWN, place, ctl.place_xy)

    expect_grip = (((atype == PICK_UP) & ((ph >= 3) | ((ph == 2) & (tm >= 4))))
                   | gripping)
    settling = ((atype == PICK_UP) & (ph == 2) & (tm < 4)) | ((atype == PUT_DOWN) & (ph == 1) & (tm < 2))
    engaged = cmd[3] < 0.5 * world.FINGER_OPEN
    ctl = ctl._replace(phase=phase, timer=timer, grasp_xy=grasp_xy, held=held, scene_xy=scene,
                       dest=dest, place_xy=place_xy)
    del is_obj
    return ctl, cmd, fin, ok, dict(expect_grip=expect_grip, settling=settling, engaged=engaged)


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
