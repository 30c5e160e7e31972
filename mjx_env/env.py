"""The environment: ``reset``/``step`` over a state pytree, and a jitted fleet rollout.

One observation step = ``config.substeps`` physics steps (0.01 s each) with
the controller's command held (drive controls are recomputed from the true
heading every physics step: the wheel kinematics). Per step the robot
senses, the controller acts, symbols and ground-truth flags are recorded.
A fleet is ``jax.vmap`` over robots of a ``lax.scan`` over steps; per-robot
gripper faults enter through per-robot copies of ``actuator_ctrlrange`` /
``actuator_forcerange`` (no recompilation).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_env import world
from mjx_env.channels import FAULTS, Readings, record_symbols
from mjx_env.controller import CtlState, act, advance, init_ctl
from mjx_env.faults import Faults
from mjx_env.plans import MOVE_TO_LOC, PICK_UP, PlanArrays
from mjx_env import sensors as S
from mjx_env.sensors import F32


IMPLS = ("jax", "warp")
"""MJX implementations the simulator runs on (:attr:`SimConfig.impl`)."""


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulator configuration (hashable; one compilation per distinct config and shape).

    Attributes:
      n_steps: observation steps simulated per robot (``T``). The default, 240,
        fits a one-object fetch-and-place: the 222 fault-free one-object plans of
        the 768-robot fleet of docs/fleet.md took 111-189 steps (median 150), its
        173 two-object plans 270-384.
      substeps: physics steps per observation step.
      max_plan_actions: plan actions per robot (``Kp``, padding).
      max_exec_actions: executed actions recorded (``K``; retries add actions).
      retries: retries per action type, in ``ACTION_TYPES`` order (paper scenario I: pick_up 2).
      abort_on_failure: stop the plan when an action fails with no retries left.
      thresholds, noise: sensor symbolisation and noise (:mod:`mjx_env.sensors`).
      impl: MJX implementation, ``"jax"`` (the default, runs everywhere) or
        ``"warp"`` (MuJoCo Warp through MJX; needs the ``warp-lang`` package,
        ``pip install mujoco-mjx[warp]``; a speed lever on NVIDIA GPUs, see benchmarks/LOG.md).
      warp_contacts_per_robot, warp_constraints_per_robot: the Warp backend's
        preallocated capacity: ``naconmax`` is the contacts a robot times the
        robots of one rollout (a fleet chunk), ``njmax`` the constraint rows a
        robot. The defaults are about twice what the JAX implementation
        allocates for this model (14 contacts, 59 constraint rows).
      variant: the physics model, ``"base"`` (the MJCF as pinned) or a speed-lever
        variant of :data:`mjx_env.world.MODEL_VARIANTS` (``"iter3"``, ``"valid"``,
        ``"iter2+cylinder_foot"``, ...; benchmarks/LOG.md says which keep the physics).
    """

    n_steps: int = 240
    substeps: int = 10
    max_plan_actions: int = 8
    max_exec_actions: int = 16
    retries: tuple[int, int, int, int] = (0, 0, 2, 0)
    abort_on_failure: bool = True
    thresholds: S.Thresholds = S.Thresholds()
    noise: S.Noise = S.Noise()
    impl: str = "jax"
    warp_contacts_per_robot: int = 28
    warp_constraints_per_robot: int = 128
    variant: str = "base"

    def __post_init__(self):
        if self.impl not in IMPLS:
            raise ValueError(f"SimConfig.impl: one of {IMPLS}, got {self.impl!r}")
        if self.impl == "warp" and importlib.util.find_spec("warp") is None:
            raise ValueError("SimConfig.impl='warp' needs the warp-lang package: pip install 'mujoco-mjx[warp]' "
                             "(warp-lang==1.18.0 for mujoco-mjx 3.17.0), or use impl='jax'")
        world.check_variant(self.variant, "SimConfig.variant")
        for f in ("n_steps", "substeps", "max_plan_actions", "max_exec_actions", "warp_contacts_per_robot",
                  "warp_constraints_per_robot"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"SimConfig.{f}: must be >= 1, got {getattr(self, f)}")
        if len(self.retries) != 4 or any(int(r) < 0 for r in self.retries):
            raise ValueError(f"SimConfig.retries: four non-negative counts (one per action type), got {self.retries}")


class EnvState(NamedTuple):
    data: Any          # mjx.Data
    ctl: CtlState
    prev_pose: Any     # [3] true pose at the previous step (odometry reference)
    odom: Any          # [3] raw odometry pose (what pose_offset compares)
    key: Any
    ext_done: Any      # [] bool: the external agent has acted


class Record(NamedTuple):
    """Per-step record of one robot (``[T, ...]`` after the scan)."""
    exec_idx: Any      # [] int32 executed action, -1 when done
    plan_idx: Any      # [] int32
    atype: Any         # [] int32
    target: Any        # [] int32 slot / zone
    focus: Any         # [] int32 slot a shared model's per-slot channels read: the target object, the held
                       #    object during move_to_loc, -1 none
    finished: Any      # [] bool
    success: Any       # [] bool
    symbols: Any       # [SYMBOL_OFFSETS[-1]] int8: every channel of mjx_env.channels.CHANNELS, per slot where per-slot
    z: Any             # [FAULT_OFFSETS[-1]] bool manifesting, mjx_env.channels.FAULTS layout (vision slots 0-2,
                       #    localization, gripper, external slots 0-2)
    active: Any        # [FAULT_OFFSETS[-1]] bool fault active (onset reached; external: the event's slot), same layout
    pose: Any          # [3] true
    belief: Any        # [3]
    feature: Any       # [3]
    obj_xyz: Any       # [3, 3]
    touch: Any         # [2] true touch (N)


@functools.lru_cache(maxsize=8)
def _model(impl: str = "jax", variant: str = "base"):
    m = world.load_model(variant=variant)
    return m, world.put_model(m, impl=impl), world.index(m)


def _truth(flags: dict):
    """Ground-truth flags by failure type -> one vector in :data:`mjx_env.channels.FAULTS` order."""
    return jnp.concatenate([jnp.reshape(flags[f.failure_type], (-1,)) for f in FAULTS])


def _cast(tree):
    return jax.tree_util.tree_map(
        lambda x: x.astype(F32) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def reset(object_xy, key, data0=None, variant: str = "base") -> EnvState:
    """Initial state of one robot: robot at the origin facing +x, objects at ``object_xy`` [3, 2].

    ``data0``: the ``mjx.Data`` to start from (the Warp backend's fleet-sized
    template); by default a fresh JAX-implementation ``Data`` of the model ``variant``."""
    m, mx, ix = _model("jax", variant)
    d = _cast(mjx.make_data(mx)) if data0 is None else data0
    qpos = d.qpos
    for s in range(3):
        a = ix.obj_q[s]
        qpos = qpos.at[a:a + 7].set(world.object_qpos(object_xy[s], world.OBJECT_REST_Z[s]))
    qpos = qpos.at[ix.lift_q].set(0.3).at[ix.finger_q[0]].set(world.FINGER_OPEN).at[ix.finger_q[1]].set(world.FINGER_OPEN)
    ctrl = d.ctrl.at[ix.ctrl_lift].set(0.3).at[ix.ctrl_finger[0]].set(world.FINGER_OPEN).at[ix.ctrl_finger[1]].set(world.FINGER_OPEN)
    d = d.replace(qpos=qpos, ctrl=ctrl)
    k1, key = jax.random.split(key)
    survey = object_xy.astype(F32) + 0.01 * jax.random.normal(k1, (3, 2), F32)   # depth survey at t=0
    z3 = jnp.zeros(3, F32)
    return EnvState(d, init_ctl(survey), z3, z3, key, jnp.zeros((), bool))


def step(cfg: SimConfig, plan, faults: Faults, state: EnvState, t):
    """One observation step of one robot. ``plan``: a row of :class:`PlanArrays`; ``faults``: a row of Faults."""
    m, mx, ix = _model(cfg.impl, cfg.variant)
    nz, th = cfg.noise, cfg.thresholds
    d, ctl = state.data, state.ctl
    g = jax.random.normal(jax.random.fold_in(state.key, t), (16,), F32)

    # ---- external agent ----------------------------------------------------------------
    # It acts at the onset, or as soon after it as the object is not in the gripper (an agent does
    # not snatch an object out of the closing or holding gripper: that failed put_down, which the
    # relation table does not relate to External, or passed pick_up's check on the touch reading
    # of the step before).
    es = faults.ext_slot
    p0 = jnp.clip(ctl.p, 0, cfg.max_plan_actions - 1)
    grasping = (plan.action_type[p0] == PICK_UP) & (plan.action_target[p0] == es) & (ctl.phase >= 2)
    ev = (t >= faults.ext_onset) & ~state.ext_done & (ctl.held != es) & ~grasping
    ext_done = state.ext_done | ev
    new_xy = jnp.where(faults.ext_remove, jnp.asarray(world.PARK_XY, F32)[es], faults.ext_xy)
    qpos, qvel = d.qpos, d.qvel
    for s in range(3):
        a, v = ix.obj_q[s], ix.obj_v[s]
        hit = ev & (es == s)
        qpos = qpos.at[a:a + 7].set(jnp.where(hit, world.object_qpos(new_xy, world.OBJECT_REST_Z[s]), qpos[a:a + 7]))
        qvel = qvel.at[v:v + 6].set(jnp.where(hit, 0.0, qvel[v:v + 6]))
    d = d.replace(qpos=qpos, qvel=qvel)

    # ---- localisation ---------------------------------------------------------------------
    pose = qpos[ix.base_q:ix.base_q + 3]
    loc_on = t >= faults.loc_onset
    feature = pose + jnp.stack([nz.feature_xy * g[0], nz.feature_xy * g[1], nz.feature_yaw * g[2]])
    delta = jnp.concatenate([S.to_frame(state.prev_pose, pose[:2]), S.wrap(pose[2:] - state.prev_pose[2:])])
    delta = delta + jnp.stack([nz.odom_xy * g[3], nz.odom_xy * g[4], nz.odom_yaw * g[5]])
    delta = delta + jnp.where(loc_on & (faults.loc_mode == 0), faults.loc_drift, 0.0)
    b = ctl.belief
    odom = jnp.concatenate([S.from_frame(b, delta[:2]), b[2:] + delta[2:]])
    odom = odom + jnp.where(ev_jump := (t == faults.loc_onset) & (faults.loc_mode == 1), faults.loc_jump, 0.0)
    fused = odom + 0.5 * jnp.concatenate([feature[:2] - odom[:2], S.wrap(feature[2:] - odom[2:])])
    belief = jnp.where(loc_on, odom, fused)
    belief = belief.at[2].set(S.wrap(belief[2]))
    del ev_jump
    ctl = ctl._replace(belief=belief)

    # ---- perception: the camera sees every object slot in its view --------------------------
    p = jnp.clip(ctl.p, 0, cfg.max_plan_actions - 1)
    atype, target = plan.action_type[p], plan.action_target[p]
    s = jnp.clip(target, 0, 2)
    gs = jax.random.normal(jax.random.fold_in(jax.random.fold_in(state.key, t), 1), (3, 7), F32)
    obj_xyz = jnp.stack([qpos[ix.obj_q[k]:ix.obj_q[k] + 3] for k in range(3)])
    rel = S.to_frame(pose, obj_xyz[:, :2])                                         # [3, 2]
    vis = S.in_view(rel)                                                           # [3]
    vis_on = t >= faults.vis_onset                                                 # [3]
    lateral = jnp.where(vis_on, faults.vis_offset, 0.0)
    det_rel = rel + nz.detect_xy * gs[:, 0:2] + jnp.stack([jnp.zeros(3, F32), lateral], -1)
    size_ratio = (1.0 + nz.size * gs[:, 2]) * jnp.where(vis_on, faults.vis_size, 1.0)
    lowsim = vis_on & faults.vis_lowsim
    score = jnp.where(lowsim, nz.sim_faulty_mean + nz.sim_faulty_std * gs[:, 3], 0.92 + nz.sim * gs[:, 3])
    depth_rel = rel + nz.depth_xy * gs[:, 4:6]
    depth_world = S.from_frame(feature, depth_rel)                                 # [3, 2]
    depth_z = obj_xyz[:, 2] + 0.01 * gs[:, 6]
    touch_true = d.sensordata[jnp.array(ix.touch)]
    grip_on = t >= faults.grip_onset
    touch = touch_true + nz.touch * g[13:15]
    touch = jnp.where(grip_on & (faults.grip_mode == 2), nz.touch * jnp.abs(g[13:15]), touch)
    sense = dict(feature=feature, det_rel=det_rel[s], det_vis=vis[s], depth_rel=depth_rel[s],
                 depth_world=depth_world[s], depth_z=depth_z[s], depth_vis=vis[s], touch=touch,
                 lift_q=qpos[ix.lift_q], recognised=vis[s] & (score[s] >= th.sim_high))
    map_before = ctl.scene_xy                                                      # [3, 2]
    focus = jnp.where(atype != MOVE_TO_LOC, s, ctl.held)

    # ---- controller + observer -------------------------------------------------------------
    running = ~ctl.done
    ctl2, cmd, fin, ok, info = act(ctl, atype, target, sense)
    fin = fin & running
    ctl2 = jax.tree_util.tree_map(lambda a, b_: jnp.where(running, a, b_), ctl2, ctl)
    ctl2 = ctl2._replace(belief=belief)
    v, w, lift, finger = cmd
    v, w = jnp.where(running, v, 0.0), jnp.where(running, w, 0.0)

    # ---- symbols (mjx_env.channels) and ground truth of this step -----------------------------
    # The scene map as the robot holds it when it compares: a held object is believed in the
    # gripper now (the map of the step before lagged a driving robot by ~5 cm: false "uncertain").
    scene_map = jnp.where((jnp.arange(3) == ctl.held)[:, None], ctl2.scene_xy, map_before)
    readings = Readings(score=score, visible=vis, size_ratio=size_ratio, pose_offset=S.pose_offset(odom, feature, th),
                        touch=touch, expect_grip=info["expect_grip"], grip_settling=info["settling"],
                        finger_q=qpos[jnp.array(ix.finger_q)],
                        scene_dist=jnp.linalg.norm(depth_world - scene_map, axis=-1),
                        map_in_view=S.in_view(S.to_frame(feature, scene_map)))
    loc_err = jnp.linalg.norm(belief[:2] - pose[:2]) + 0.3 * jnp.abs(S.wrap(belief[2] - pose[2]))
    ext_happened = ext_done
    ext_here = ext_happened & (jnp.arange(3) == es)
    manifesting = dict(vision=vis_on & vis, localization=loc_on & (loc_err > 0.05),
                       gripper=grip_on & (info["engaged"] | info["expect_grip"]),
                       external=ext_here & (jnp.linalg.norm(map_before - obj_xyz[:, :2], axis=-1) > 0.15))
    fault_on = dict(vision=vis_on, localization=loc_on, gripper=grip_on, external=ext_here)
    rec = Record(jnp.where(running, ctl.e, -1), ctl.p, atype, target, focus, fin, fin & ok,
                 record_symbols(readings, th), _truth(manifesting), _truth(fault_on),
                 pose, belief, feature, obj_xyz, touch_true)

    ctl3 = advance(ctl2, fin, ok, atype, plan.n_actions, jnp.asarray(cfg.retries, jnp.int32),
                   cfg.abort_on_failure, cfg.max_exec_actions)

    # ---- physics ---------------------------------------------------------------------------------
    cr = mx.actuator_ctrlrange
    cannot_close = grip_on & (faults.grip_mode == 0)
    weak = grip_on & (faults.grip_mode == 1)
    lo = jnp.where(cannot_close, faults.grip_gap, 0.0)
    cr = cr.at[ix.ctrl_finger[0], 0].set(lo).at[ix.ctrl_finger[1], 0].set(lo)
    fr = mx.actuator_forcerange
    fmax = jnp.where(weak, faults.grip_force, fr[ix.ctrl_finger[0], 1])
    fr = fr.at[ix.ctrl_finger[0]].set(jnp.stack([-fmax, fmax])).at[ix.ctrl_finger[1]].set(jnp.stack([-fmax, fmax]))
    mr = mx.replace(actuator_ctrlrange=cr, actuator_forcerange=fr)

    def phys(dd, _):
        yaw = dd.qpos[ix.base_q + 2]
        c = dd.ctrl.at[jnp.array(ix.ctrl_drive)].set(world.drive_ctrl(v, w, yaw))
        c = c.at[ix.ctrl_lift].set(lift).at[ix.ctrl_finger[0]].set(finger).at[ix.ctrl_finger[1]].set(finger)
        c = jnp.clip(c, mr.actuator_ctrlrange[:, 0], mr.actuator_ctrlrange[:, 1])
        return mjx.step(mr, dd.replace(ctrl=c)), None

    d, _ = jax.lax.scan(phys, d, None, length=cfg.substeps)
    return EnvState(d, ctl3, pose, odom, state.key, ext_done), rec


def rollout(cfg: SimConfig, plans: PlanArrays, faults: Faults, keys):
    """Simulate a fleet: ``B`` robots for ``cfg.n_steps`` observation steps.

    Args:
      plans: :class:`PlanArrays` with leading axis ``B`` (JAX or NumPy).
      faults: :class:`Faults` with leading axis ``B``.
      keys: ``[B]`` PRNG keys (one per robot).
    Returns:
      :class:`Record` with arrays ``[B, T, ...]``.

    The simulation runs in 32-bit precision even where ``jax_enable_x64`` is on
    (MJX's internals mix dtypes under x64).
    """
    with jax.enable_x64(False):
        _model("jax", cfg.variant), _model(cfg.impl, cfg.variant)   # built outside the trace (lru_cache keys on the argument as passed)
        plans = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32 if np.asarray(x).dtype.kind == "f"
                                                            else (bool if np.asarray(x).dtype == bool else np.int32)), plans)
        faults = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32 if np.asarray(x).dtype.kind == "f"
                                                             else (bool if np.asarray(x).dtype == bool else np.int32)), faults)
        return _rollout(cfg, plans, faults, keys)


@functools.partial(jax.jit, static_argnums=0)
def _rollout(cfg: SimConfig, plans: PlanArrays, faults: Faults, keys):
    plans = _cast(plans)
    faults = _cast(faults)

    data0 = None
    if cfg.impl == "warp":   # Warp preallocates contacts for the whole fleet: one template, batched by vmap
        n_robots = keys.shape[0]
        data0 = mjx.make_data(_model(cfg.impl, cfg.variant)[0], impl="warp", naconmax=n_robots * cfg.warp_contacts_per_robot,
                              njmax=cfg.warp_constraints_per_robot)

    def one(plan, flt, key):
        st = reset(plan.object_xy, key, data0, cfg.variant)
        _, recs = jax.lax.scan(lambda s_, t: step(cfg, plan, flt, s_, t), st,
                               jnp.arange(cfg.n_steps, dtype=jnp.int32))
        return recs

    return jax.vmap(one)(plans, faults, keys)
