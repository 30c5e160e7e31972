"""Plans for the simulator: description, validation, random generation, the paper's scenarios.

A :class:`SimPlan` is what the fleet executes: the plan's objects
(``(name, class)``, at most one per class, since the world has one slot per
class) and actions ``(type, target)``; targets are object names, or a zone
name (:data:`mjx_env.world.ZONES`) for ``move_to_loc``. :func:`plans_to_arrays`
validates plans (raising ``ValueError`` naming the plan, the action and the
field) and packs them into :class:`PlanArrays` before anything is jitted.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np

from hhmm_jax.spec import ACTION_TYPES
from mjx_env import world

MOVE_TO_OBJ, MOVE_TO_LOC, PICK_UP, PUT_DOWN = range(4)
assert ACTION_TYPES == ("move_to_obj", "move_to_loc", "pick_up", "put_down")


@dataclasses.dataclass(frozen=True)
class SimPlan:
    """A plan to execute.

    Attributes:
      objects: ``(name, class)`` per object, classes from :data:`world.OBJECT_CLASSES`.
      actions: ``(type, target)`` per action.
      object_xy: optional ``[O, 2]`` start positions (m) of the objects; ``None``: random.
    """

    objects: tuple[tuple[str, str], ...]
    actions: tuple[tuple[str, str], ...]
    object_xy: tuple[tuple[float, float], ...] | None = None


class PlanArrays(NamedTuple):
    """Packed plans (NumPy), ``B`` robots, ``Kp`` plan actions.

    Attributes:
      action_type: ``[B, Kp]`` int32 index into ``ACTION_TYPES``, -1 padding.
      action_target: ``[B, Kp]`` int32 world slot (object actions) or zone index.
      n_actions: ``[B]`` int32.
      in_plan: ``[B, 3]`` bool, world slot used by the plan.
      object_xy: ``[B, 3, 2]`` float32 start position per slot (parked if unused).
    """

    action_type: np.ndarray
    action_target: np.ndarray
    n_actions: np.ndarray
    in_plan: np.ndarray
    object_xy: np.ndarray


def validate_plan(plan: SimPlan, index: int = 0) -> None:
    """Raise ``ValueError`` naming ``plans[index]``'s bad field; checks the physical sense too."""
    where = f"plans[{index}]"
    if not isinstance(plan, SimPlan):
        raise ValueError(f"{where}: expected a SimPlan, got {type(plan).__name__}")
    names = [n for n, _ in plan.objects]
    if not plan.objects:
        raise ValueError(f"{where}.objects: the plan has no objects")
    if len(set(names)) != len(names):
        raise ValueError(f"{where}.objects: duplicate object names {names}")
    classes = [c for _, c in plan.objects]
    for i, (n, c) in enumerate(plan.objects):
        if c not in world.OBJECT_CLASSES:
            raise ValueError(f"{where}.objects[{i}] ({n!r}): unknown object class {c!r}; "
                             f"known: {list(world.OBJECT_CLASSES)}")
    if len(set(classes)) != len(classes):
        raise ValueError(f"{where}.objects: at most one object per class (the world has one slot per "
                         f"class), got classes {classes}")
    if plan.object_xy is not None and np.shape(plan.object_xy) != (len(names), 2):
        raise ValueError(f"{where}.object_xy: shape {np.shape(plan.object_xy)}, expected ({len(names)}, 2)")
    if not plan.actions:
        raise ValueError(f"{where}.actions: the plan is empty")
    held = None          # object currently held
    at = None            # object the robot is at (after move_to_obj)
    for k, act in enumerate(plan.actions):
        aw = f"{where}.actions[{k}]"
        if not (isinstance(act, (tuple, list)) and len(act) == 2):
            raise ValueError(f"{aw}: expected (type, target), got {act!r}")
        typ, target = act
        if typ not in ACTION_TYPES:
            raise ValueError(f"{aw}.type: unknown action {typ!r}; known: {list(ACTION_TYPES)}")
        if typ == "move_to_loc":
            if target not in world.ZONES:
                raise ValueError(f"{aw}.target: unknown destination {target!r} for move_to_loc; "
                                 f"known zones: {list(world.ZONES)}")
            at = None
            continue
        if target not in names:
            raise ValueError(f"{aw}.target: unknown object {target!r} in {typ}({target}); "
                             f"the plan's objects are {names}")
        if typ == "move_to_obj":
            at = target
        elif typ == "pick_up":
            if held is not None:
                raise ValueError(f"{aw}: impossible plan: pick_up({target}) while holding {held}")
            if at != target:
                raise ValueError(f"{aw}: impossible plan: pick_up({target}) must follow move_to_obj({target})")
            held = target
        elif typ == "put_down":
            if held != target:
                raise ValueError(f"{aw}: impossible plan: put_down({target}) before any pick_up({target})"
                                 if held is None else
                                 f"{aw}: impossible plan: put_down({target}) while holding {held}")
            held = None
            at = None


def random_object_xy(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 2]`` start positions: 1.0-2.2 m ahead of the robot, within +-60 deg, >= 0.5 m apart."""
    out = []
    while len(out) < n:
        r, a = rng.uniform(1.0, 2.2), rng.uniform(-1.0, 1.0)
        p = np.array([r * np.cos(a), r * np.sin(a)])
        if all(np.linalg.norm(p - q) > 0.5 for q in out) and all(np.linalg.norm(p - z) > 0.5 for z in world.ZONES_XY):
            out.append(p)
    return np.array(out).reshape(n, 2)


def plans_to_arrays(plans: Sequence[SimPlan], max_actions: int, seed: int = 0) -> PlanArrays:
    """Validate and pack plans; random start positions come from ``seed`` (per plan index)."""
    if len(plans) == 0:
        raise ValueError("plans: no plans given")
    B = len(plans)
    at = np.full((B, max_actions), -1, np.int32)
    tg = np.full((B, max_actions), -1, np.int32)
    n = np.zeros(B, np.int32)
    in_plan = np.zeros((B, 3), bool)
    xy = np.broadcast_to(world.PARK_XY, (B, 3, 2)).astype(np.float32).copy()
    for b, p in enumerate(plans):
        validate_plan(p, b)
        if len(p.actions) > max_actions:
            raise ValueError(f"plans[{b}].actions: {len(p.actions)} actions, more than "
                             f"config.max_plan_actions={max_actions}")
        slot = {nm: world.OBJECT_CLASSES.index(c) for nm, c in p.objects}
        for k, (typ, target) in enumerate(p.actions):
            at[b, k] = ACTION_TYPES.index(typ)
            tg[b, k] = world.ZONES.index(target) if typ == "move_to_loc" else slot[target]
        n[b] = len(p.actions)
        pos = (np.asarray(p.object_xy, float) if p.object_xy is not None
               else random_object_xy(np.random.default_rng([seed, b]), len(p.objects)))
        for j, (nm, c) in enumerate(p.objects):
            in_plan[b, slot[nm]] = True
            xy[b, slot[nm]] = pos[j]
    return PlanArrays(at, tg, n, in_plan, xy)


def random_plans(rng: np.random.Generator, n: int, min_objects: int = 1, max_objects: int = 2) -> list[SimPlan]:
    """``n`` random fetch-and-place plans: for each of 1..max_objects random objects (distinct
    classes, named A, B, ...) in random order: move_to_obj, pick_up, move_to_loc(random zone), put_down."""
    if not 1 <= min_objects <= max_objects <= len(world.OBJECT_CLASSES):
        raise ValueError(f"min_objects/max_objects: need 1 <= {min_objects} <= {max_objects} <= 3")
    out = []
    for _ in range(n):
        k = int(rng.integers(min_objects, max_objects + 1))
        classes = rng.permutation(len(world.OBJECT_CLASSES))[:k]
        objs = tuple((chr(65 + i), world.OBJECT_CLASSES[c]) for i, c in enumerate(classes))
        acts = []
        zones = rng.permutation(len(world.ZONES))
        for i, (nm, _) in enumerate(objs):
            acts += [("move_to_obj", nm), ("pick_up", nm), ("move_to_loc", world.ZONES[zones[i]]), ("put_down", nm)]
        out.append(SimPlan(objs, tuple(acts)))
    return out


# ---- the paper's three scenarios ----------------------------------------------------------

def scenario_plan(name: str) -> SimPlan:
    """The plan of scenario ``"I"``, ``"II"`` or ``"III"`` (faults: :func:`mjx_env.faults.scenario_faults`).

    I: pin A and beach ball B; B is mis-detected, so pick_up(B) fails and is retried twice.
    II: pin A and small ball B; the gripper cannot close; picking A fails (plan aborts there;
        :data:`SCENARIO_II_BALL` is the companion plan where picking the small ball fails).
    III: pin A and small ball B; a human removes A while the robot approaches it.
    """
    if name == "I":
        return SimPlan((("A", "pin"), ("B", "beach_ball")),
                       (("move_to_obj", "B"), ("pick_up", "B"), ("move_to_loc", "Z1"), ("put_down", "B")),
                       object_xy=((1.6, -0.6), (1.4, 0.4)))
    if name == "II":
        return SimPlan((("A", "pin"), ("B", "small_ball")),
                       (("move_to_obj", "A"), ("pick_up", "A"), ("move_to_loc", "Z1"), ("put_down", "A")),
                       object_xy=((1.4, 0.3), (1.6, -0.6)))
    if name == "II-ball":
        return SimPlan((("A", "pin"), ("B", "small_ball")),
                       (("move_to_obj", "B"), ("pick_up", "B"), ("move_to_loc", "Z2"), ("put_down", "B")),
                       object_xy=((1.4, 0.3), (1.6, -0.6)))
    if name == "III":
        return SimPlan((("A", "pin"), ("B", "small_ball")),
                       (("move_to_obj", "A"), ("pick_up", "A"), ("move_to_loc", "Z1"), ("put_down", "A")),
                       object_xy=((1.8, 0.2), (1.2, -0.8)))
    raise ValueError(f"scenario: unknown scenario {name!r}; known: 'I', 'II', 'II-ball', 'III'")
