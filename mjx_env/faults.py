"""Fault injection: per-robot fault parameters with ground truth (a pytree of arrays).

Every robot carries a :class:`Faults` record; ``onset`` fields are observation
steps (:data:`NEVER` = no fault). Faults persist from their onset on. They act
through per-robot Model fields (``actuator_ctrlrange``, ``actuator_forcerange``;
swapped in at the onset inside the jitted step, no recompilation), through
the robot's own estimator and detectors, or through an external agent that
edits the world state:

* vision(X) (per world slot): from onset, recognition of X is wrong: the
  detection lands beside X (lateral offset ``vis_offset``, so grasps aim at the
  wrong point and, where the recognition stays confident, the approach too),
  the segmented size is scaled by ``vis_size`` (1 =
  unaffected) and, if ``vis_lowsim``, the similarity score drops.
* localization: mode 0 *drift* (odometry gains a bias ``loc_drift`` [dx, dy,
  dyaw per step, body frame]), mode 1 *jump* (odometry jumps by
  ``loc_jump`` once at onset); either way the robot stops trusting
  feature-based corrections, so odometry and feature pose disagree.
* gripper: mode 0 *cannot close* (finger ctrlrange lower bound raised to
  ``grip_gap``), mode 1 *weak* (finger forcerange reduced to ``grip_force`` N,
  too weak to carry any object), mode 2 *pressure feedback lost* (touch readings
  read zero plus noise).
* external: at ``ext_onset`` an agent moves object slot ``ext_slot`` to
  ``ext_xy`` or, if ``ext_remove``, removes it from the scene; if the robot
  holds that object then, the agent waits until it is put down (the step it
  acts at is ``extras["ext_event"]`` of the fleet's traces).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from mjx_env import world

NEVER = 1 << 30

VIS_OFFSET_BEYOND_EDGE = (0.20, 0.28)
"""A vision fault's detection lands this far (m, uniform) beyond X's edge, sideways, so that the
grasp misses X cleanly. Closing fingers (open to +-0.15 m, 2 cm thick) sweep an object within
reach to the centre and grasp it anyway: at 0.05-0.09 m beyond the edge a small ball was always
grasped, a pin mostly (C MuJoCo); at 0.12 m a small ball was caught on a retry, and at 0.14-0.16 m
the finger's outside pushed it aside during the creep, leaving gripper (pressure) and external
(scene) symptoms, at 0.18 m it still brushed it at times; from 0.20 m on the grasp missed without
touching it (MJX)."""


@dataclasses.dataclass(frozen=True)
class FaultRates:
    """Probability that a robot gets each fault (independently), and the onset window.

    Attributes:
      vision: per plan object.
      localization, gripper, external: per robot.
      onset_max: onsets are uniform in ``[0, onset_max)`` observation steps.
    """

    vision: float = 0.15
    localization: float = 0.15
    gripper: float = 0.15
    external: float = 0.15
    onset_max: int = 80

    def __post_init__(self):
        for f in ("vision", "localization", "gripper", "external"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float, np.floating)) and 0.0 <= float(v) <= 1.0):
                raise ValueError(f"FaultRates.{f}: a rate must be in [0, 1], got {v!r}")
        if int(self.onset_max) < 1:
            raise ValueError(f"FaultRates.onset_max: must be >= 1, got {self.onset_max}")


class Faults(NamedTuple):
    """Per-robot faults (NumPy or JAX arrays), leading axis ``B``."""

    vis_onset: Any      # [B, 3] int32
    vis_offset: Any     # [B, 3] float32, signed lateral offset (m)
    vis_size: Any       # [B, 3] float32 size factor
    vis_lowsim: Any     # [B, 3] bool
    loc_onset: Any      # [B] int32
    loc_mode: Any       # [B] int32 0 drift, 1 jump
    loc_drift: Any      # [B, 3] float32 per observation step
    loc_jump: Any       # [B, 3] float32
    grip_onset: Any     # [B] int32
    grip_mode: Any      # [B] int32 0 cannot close, 1 weak, 2 feedback lost
    grip_gap: Any       # [B] float32 (m)
    grip_force: Any     # [B] float32 (N)
    ext_onset: Any      # [B] int32
    ext_slot: Any       # [B] int32
    ext_remove: Any     # [B] bool
    ext_xy: Any         # [B, 2] float32


def no_faults(B: int) -> Faults:
    """A fleet of ``B`` healthy robots."""
    i = lambda *s: np.full(s, NEVER, np.int32)
    f = lambda v, *s: np.full(s, v, np.float32)
    return Faults(i(B, 3), f(0, B, 3), f(1, B, 3), np.zeros((B, 3), bool),
                  i(B), np.zeros(B, np.int32), f(0, B, 3), f(0, B, 3),
                  i(B), np.zeros(B, np.int32), f(0, B), f(15, B),
                  i(B), np.zeros(B, np.int32), np.zeros(B, bool), f(0, B, 2))


def sample_faults(rng: np.random.Generator, in_plan: np.ndarray, object_xy: np.ndarray,
                  rates: FaultRates) -> Faults:
    """Random faults for robots whose plans use slots ``in_plan`` ``[B, 3]``.

    None, one or several faults per robot, independently with ``rates``.
    """
    B = in_plan.shape[0]
    fl = no_faults(B)._asdict()
    on = lambda *s: rng.integers(0, rates.onset_max, s).astype(np.int32)
    has = rng.random((B, 3)) < rates.vision
    has &= in_plan
    fl["vis_onset"] = np.where(has, on(B, 3), NEVER).astype(np.int32)
    side = rng.choice([-1.0, 1.0], (B, 3))
    fl["vis_offset"] = (side * (world.OBJECT_RADIUS[None] + rng.uniform(*VIS_OFFSET_BEYOND_EDGE, (B, 3)))).astype(np.float32)
    fl["vis_size"] = np.where(rng.random((B, 3)) < 0.7, rng.choice([0.5, 1.8], (B, 3)), 1.0).astype(np.float32)
    fl["vis_lowsim"] = rng.random((B, 3)) < 0.75
    has = rng.random(B) < rates.localization
    fl["loc_onset"] = np.where(has, on(B), NEVER).astype(np.int32)
    fl["loc_mode"] = rng.integers(0, 2, B).astype(np.int32)
    drift = rng.uniform(0.006, 0.015, B) * rng.choice([-1, 1], B)
    fl["loc_drift"] = np.stack([np.zeros(B), drift, 0.3 * drift], -1).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, B)
    mag = rng.uniform(0.25, 0.5, B)
    fl["loc_jump"] = np.stack([mag * np.cos(ang), mag * np.sin(ang), rng.uniform(-0.2, 0.2, B)], -1).astype(np.float32)
    has = rng.random(B) < rates.gripper
    fl["grip_onset"] = np.where(has, on(B), NEVER).astype(np.int32)
    fl["grip_mode"] = rng.integers(0, 3, B).astype(np.int32)
    fl["grip_gap"] = rng.uniform(0.05, 0.08, B).astype(np.float32)
    fl["grip_force"] = rng.uniform(0.15, 0.3, B).astype(np.float32)
    has = rng.random(B) < rates.external
    fl["ext_onset"] = np.where(has, on(B), NEVER).astype(np.int32)
    slots = np.array([rng.choice(np.flatnonzero(p)) if p.any() else 0 for p in in_plan], np.int32)
    fl["ext_slot"] = slots
    fl["ext_remove"] = rng.random(B) < 0.5
    ang = rng.uniform(0, 2 * np.pi, B)
    d = rng.uniform(0.6, 1.2, B)
    fl["ext_xy"] = (object_xy[np.arange(B), slots] + np.stack([d * np.cos(ang), d * np.sin(ang)], -1)).astype(np.float32)
    return Faults(**fl)


def set_fault(faults: Faults, robot: int, **fields) -> Faults:
    """A copy of ``faults`` with robot ``robot``'s fields replaced, e.g.
    ``set_fault(f, 2, grip_onset=0, grip_mode=0, grip_gap=0.07)``; per-slot fields take
    ``(slot, value)`` pairs, e.g. ``vis_onset=(1, 0)``."""
    d = {k: np.array(v) for k, v in faults._asdict().items()}
    for k, v in fields.items():
        if k not in d:
            raise ValueError(f"set_fault: unknown field {k!r}; known: {list(d)}")
        if d[k].ndim == 2 and d[k].shape[1] == 3 and k.startswith("vis"):
            slot, val = v
            d[k][robot, slot] = val
        else:
            d[k][robot] = v
    return Faults(**d)


def scenario_faults(name: str, faults: Faults, robot: int) -> Faults:
    """Install the paper's scenario ``name`` fault on robot ``robot`` (plans from
    :func:`mjx_env.plans.scenario_plan`)."""
    slot = world.OBJECT_CLASSES.index
    if name == "I":      # vision fault on the beach ball from the start
        return set_fault(faults, robot, vis_onset=(slot("beach_ball"), 0), vis_offset=(slot("beach_ball"), 0.17),
                         vis_size=(slot("beach_ball"), 1.8), vis_lowsim=(slot("beach_ball"), True))
    if name in ("II", "II-ball"):   # the gripper cannot close
        return set_fault(faults, robot, grip_onset=0, grip_mode=0, grip_gap=0.07)
    if name == "III":    # a human removes the pin while the robot approaches it
        return set_fault(faults, robot, ext_onset=12, ext_slot=slot("pin"), ext_remove=True)
    raise ValueError(f"scenario: unknown scenario {name!r}")
