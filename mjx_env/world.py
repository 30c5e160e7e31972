"""The simulated world: MJCF loading and the model's named indices.

The MJCF (``assets/fleet_robot.xml``) holds one robot and one object of each
class (slots: 0 ``pin``, 1 ``beach_ball``, 2 ``small_ball``) plus three
destination zones ``Z1``-``Z3``. A plan uses a subset of the slots; unused
objects are parked far away (:data:`PARK_XY`). Every robot of a fleet has its
own copy of this world (one MJX ``Data`` per robot, ``vmap``-ed).

Simplifications, stated once:
  * the Pioneer-3AT skid-steer base is modelled as planar ``slide x``,
    ``slide y``, ``hinge yaw`` joints driven by velocity actuators; the
    wheel kinematics (unicycle: forward speed along the *true* heading plus a
    yaw rate) are applied when commands are turned into actuator controls
    (:func:`drive_ctrl`). The base has no collision geometry.
  * the gripper is a lift (position-controlled slide) carrying two sliding
    fingers (position actuators with a force limit); holding is friction
    between the fingers and the object, i.e. real contact physics, so a weak
    or not-closing gripper drops or misses the object.
  * only finger-object and object-floor contacts exist (contype/conaffinity).
  * the RGB-D camera and feature-based localisation are simulated at detector
    level (:mod:`mjx_env.sensors`), not by rendering.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np

OBJECT_CLASSES: tuple[str, ...] = ("pin", "beach_ball", "small_ball")
"""Object classes, in world-slot order (one slot per class)."""

OBJECT_RADIUS = np.array([0.03, 0.10, 0.035])
"""Grip radius (m) of each class: pin neck, beach ball, small ball."""

OBJECT_GRASP_HEIGHT = np.array([0.12, 0.10, 0.035])
"""Height (m) of the grasp point above the floor, per class."""

ZONES: tuple[str, ...] = ("Z1", "Z2", "Z3")
"""Destination names for ``move_to_loc``."""

ZONES_XY = np.array([[-1.0, 1.2], [-1.0, -1.2], [0.0, 2.0]])
"""Zone centres (m), as in the MJCF sites."""

PARK_XY = np.array([[30.0, 0.0], [30.0, 3.0], [30.0, 6.0]])
"""Where objects not in the plan (or removed by an external agent) are put."""

GRIP_OFFSET = 0.35
"""Distance (m) from the base centre to the gripper centre, along the heading."""

FINGER_OPEN = 0.15
FINGER_CLOSED = 0.0
LIFT_UP = 0.28
"""Added to the grasp height when carrying: the fingers (bottom 0.07 below the lift) then pass
above every object (the pin's top is at 0.22 m); at 0.15 a carry knocked the other objects over."""

ASSET = "fleet_robot.xml"


def asset_path() -> str:
    return str(Path(__file__).resolve().parent / "assets" / ASSET)


MODEL_VARIANTS: dict[str, str] = {
    "base": "the MJCF as pinned",
    "iter2": "2 solver iterations, 4 line-search iterations",
    "iter3": "3 solver iterations, 6 line-search iterations",
    "ls4": "4 line-search iterations (solver iterations unchanged)",
    "cg": "the CG solver",
    "capsule_fingers": "finger boxes as capsules (capsule collisions instead of the convex routines)",
    "cylinder_foot": "the pin's box foot as a cylinder",
}
"""Physics-model variants (speed levers, benchmarks/LOG.md); ``a+b`` applies both."""

NAMED_VARIANTS: dict[str, str] = {"lean": "iter2+capsule_fingers+cylinder_foot", "valid": "iter3+ls4+cylinder_foot"}
"""Shorthands for combinations of :data:`MODEL_VARIANTS`."""


def variant_parts(variant: str) -> tuple[str, ...]:
    """The :data:`MODEL_VARIANTS` entries of ``variant`` (shorthands expanded), in order."""
    return tuple(NAMED_VARIANTS.get(variant, variant).split("+"))


def check_variant(variant, where: str = "variant") -> None:
    """``ValueError`` naming ``where`` unless ``variant`` is a known variant or ``a+b`` of known ones."""
    if not isinstance(variant, str):
        raise ValueError(f"{where}: a model variant name (str), got {type(variant).__name__}")
    bad = [p for p in variant_parts(variant) if p not in MODEL_VARIANTS]
    if bad:
        raise ValueError(f"{where}: unknown model variant {bad[0]!r} in {variant!r}; known: {list(MODEL_VARIANTS)}, "
                         f"{list(NAMED_VARIANTS)} or several joined by '+'")


def apply_variant(m: mujoco.MjModel, variant: str) -> mujoco.MjModel:
    """Apply the physics ``variant`` (:data:`MODEL_VARIANTS`) to the C model ``m`` in place; returns ``m``."""
    check_variant(variant)
    for part in variant_parts(variant):
        if part == "iter2":
            m.opt.iterations, m.opt.ls_iterations = 2, 4
        elif part == "iter3":
            m.opt.iterations, m.opt.ls_iterations = 3, 6
        elif part == "ls4":
            m.opt.ls_iterations = 4
        elif part == "cg":
            m.opt.solver = mujoco.mjtSolver.mjSOL_CG
        elif part == "capsule_fingers":
            for name in ("finger_l", "finger_r"):
                g = m.geom(name).id
                m.geom_type[g] = mujoco.mjtGeom.mjGEOM_CAPSULE
                m.geom_size[g] = [0.015, 0.055, 0.0]
        elif part == "cylinder_foot":
            g = m.geom("pin_foot").id
            m.geom_type[g] = mujoco.mjtGeom.mjGEOM_CYLINDER
            m.geom_size[g] = [0.04, 0.01, 0.0]
    return m


def load_model(timestep: float | None = None, variant: str = "base") -> mujoco.MjModel:
    """The C MuJoCo model (cached, one per ``(timestep, variant)``; do not modify it). ``timestep``
    overrides the MJCF's 0.01 s; ``variant`` applies a physics variant (:data:`MODEL_VARIANTS`)."""
    return _load_model(None if timestep is None else float(timestep), variant)


@functools.lru_cache(maxsize=8)
def _load_model(timestep: float | None, variant: str) -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_path(asset_path())
    if timestep is not None:
        m.opt.timestep = float(timestep)
    return apply_variant(m, variant)


@dataclasses.dataclass(frozen=True)
class Index:
    """Named addresses into ``qpos``/``qvel``/``ctrl``/``sensordata`` of the model."""

    base_q: int          # qpos of base_x (x, y, yaw follow)
    lift_q: int
    finger_q: tuple[int, int]
    obj_q: tuple[int, ...]    # qpos address of each slot's free joint (x y z qw qx qy qz)
    obj_v: tuple[int, ...]    # qvel address of each slot's free joint
    obj_body: tuple[int, ...]
    touch: tuple[int, int]    # sensordata addresses of the finger touch sensors
    zone_xy: np.ndarray       # [3, 2]
    grip_site: int
    ctrl_drive: tuple[int, int, int]
    ctrl_lift: int
    ctrl_finger: tuple[int, int]


def index(m: mujoco.MjModel) -> Index:
    j = lambda n: int(m.jnt_qposadr[m.joint(n).id])
    jv = lambda n: int(m.jnt_dofadr[m.joint(n).id])
    s = lambda n: int(m.sensor_adr[m.sensor(n).id])
    a = lambda n: int(m.actuator(n).id)
    return Index(
        base_q=j("base_x"), lift_q=j("lift"), finger_q=(j("finger_l"), j("finger_r")),
        obj_q=tuple(j(f"obj_{c}") for c in OBJECT_CLASSES),
        obj_v=tuple(jv(f"obj_{c}") for c in OBJECT_CLASSES),
        obj_body=tuple(int(m.body(f"obj_{c}").id) for c in OBJECT_CLASSES),
        touch=(s("touch_l"), s("touch_r")),
        zone_xy=np.array([m.site_pos[m.site(f"zone_{z}").id][:2] for z in ZONES]),
        grip_site=int(m.site("grip_center").id),
        ctrl_drive=(a("drive_x"), a("drive_y"), a("drive_yaw")), ctrl_lift=a("lift"),
        ctrl_finger=(a("finger_l"), a("finger_r")))


def put_model(m: mujoco.MjModel, dtype=jnp.float32, impl: str = "jax"):
    """The MJX model, with float arrays cast to ``dtype`` (float32 by default,
    even when x64 is enabled, so that GPU and CPU runs agree in precision).
    ``impl="warp"`` gives MJX's Warp implementation (needs ``warp-lang``; its
    arrays are float32 already and are left as MJX made them)."""
    from mujoco import mjx
    import jax
    mx = mjx.put_model(m, impl=impl)
    if impl != "jax":
        return mx
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) else x, mx)


def drive_ctrl(v, omega, yaw):
    """Unicycle wheel kinematics: forward speed ``v`` (m/s) and yaw rate ``omega``
    (rad/s) at true heading ``yaw`` -> the base's three velocity-actuator controls ``[3]``."""
    return jnp.stack([v * jnp.cos(yaw), v * jnp.sin(yaw), omega], axis=-1)


def object_qpos(xy, z, dtype=jnp.float32):
    """Free-joint qpos ``[..., 7]`` of an upright object at ``xy`` ``[..., 2]``, height ``z``."""
    xy = jnp.asarray(xy, dtype)
    z = jnp.broadcast_to(jnp.asarray(z, dtype), xy.shape[:-1])
    quat = jnp.broadcast_to(jnp.array([1.0, 0, 0, 0], dtype), xy.shape[:-1] + (4,))
    return jnp.concatenate([xy, z[..., None], quat], axis=-1)


OBJECT_REST_Z = np.array([0.0, 0.10, 0.035])
"""Free-joint z of each class resting upright on the floor."""
