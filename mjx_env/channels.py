"""The simulator's sensor channels and fault ground truth: one table read by the environment and the fleet.

The environment (:func:`mjx_env.env.step`) evaluates every :data:`CHANNELS`
entry on the step's :class:`Readings` and stores the result in
``Record.symbols`` (layout: :func:`symbol_columns`); the fleet
(:func:`mjx_env.fleet.records_to_traces`) reads the columns back through
:func:`channel_map`, which checks a :class:`~hhmm_jax.spec.Spec` against the
table (failure types, channel names, symbol names). A new sensor channel is
one new :class:`Channel` entry (and its reading in :class:`Readings`).

A *per-slot* entry is evaluated for each of the world's
:data:`N_SLOTS` object slots (one column each); a model bound to object X
reads X's slot, a shared model the step's *focus* slot (the action's target
object, or the held object during ``move_to_loc``; missing if there is none).
Ground truth (``Record.z`` manifesting, ``Record.active`` fault active) is laid
out the same way, one :class:`FaultTruth` entry per failure type.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp

from mjx_env import sensors as S

N_SLOTS = 3
"""World object slots (:data:`mjx_env.world.OBJECT_CLASSES`)."""


class Readings(NamedTuple):
    """What one robot's detectors read at one step (before symbolisation)."""

    score: Any          # [3] recognition similarity of each slot's object
    visible: Any        # [3] bool: the slot's object is in the camera's view
    size_ratio: Any     # [3] segmented size / class size
    pose_offset: Any    # [] odometry vs. feature pose (m, + weighted yaw)
    touch: Any          # [2] measured finger pressures (N)
    expect_grip: Any    # [] bool: the controller expects to hold an object
    grip_settling: Any  # [] bool: the fingers are closing or opening (pressure missing then)
    finger_q: Any       # [2] finger positions (m from the centre; ~0 closed on nothing)
    scene_dist: Any     # [3] depth-based position vs. the scene map (m)
    map_in_view: Any    # [3] bool: the scene map puts the slot's object in view


@dataclasses.dataclass(frozen=True)
class Channel:
    """One sensor channel of one failure type.

    Attributes:
      failure_type: the failure type whose models observe it (``Spec`` name).
      name: channel name (``ChannelSpec.name``).
      symbols: symbol names, nominal first (``ChannelSpec.symbols``).
      per_slot: evaluated per object slot (``symbol`` returns ``[N_SLOTS]``) or once (``[]``).
      symbol: ``(readings, thresholds) -> int8`` symbols, ``-1`` where missing.
    """

    failure_type: str
    name: str
    symbols: tuple[str, ...]
    per_slot: bool
    symbol: Callable[[Readings, S.Thresholds], Any]


CHANNELS: tuple[Channel, ...] = (
    Channel("vision", "similarity", ("high", "medium", "low"), True,
            lambda r, th: S.similarity_symbol(r.score, r.visible, th)),
    Channel("vision", "size_conflict", ("agree", "conflict"), True,
            lambda r, th: S.size_symbol(r.size_ratio, r.visible, th)),
    Channel("localization", "pose_offset", ("small", "medium", "large"), False,
            lambda r, th: S.pose_symbol(r.pose_offset, th)),
    Channel("gripper", "pressure", ("expected", "weak", "none"), False,
            lambda r, th: S.pressure_symbol(r.touch, r.expect_grip, th, r.grip_settling, r.finger_q)),
    Channel("external", "scene", ("consistent", "uncertain", "inconsistent"), True,
            lambda r, th: S.scene_symbol(r.scene_dist, r.visible, r.map_in_view, th)),
)
"""The simulator's channels (thresholds and noise: :mod:`mjx_env.sensors`)."""


@dataclasses.dataclass(frozen=True)
class FaultTruth:
    """Where a failure type's ground truth lives in ``Record.z`` / ``Record.active``.

    Attributes:
      failure_type: ``Spec`` name.
      per_slot: one flag per object slot (the fault concerns one object) or one per robot.
    """

    failure_type: str
    per_slot: bool


FAULTS: tuple[FaultTruth, ...] = (FaultTruth("vision", True), FaultTruth("localization", False),
                                  FaultTruth("gripper", False), FaultTruth("external", True))
"""The simulator's fault types, in ``Record.z`` / ``Record.active`` order."""


def _offsets(entries) -> tuple[int, ...]:
    out, o = [], 0
    for e in entries:
        out.append(o)
        o += N_SLOTS if e.per_slot else 1
    return tuple(out + [o])


SYMBOL_OFFSETS = _offsets(CHANNELS)
"""Column of each channel's first entry in ``Record.symbols``; the last value is the width."""

FAULT_OFFSETS = _offsets(FAULTS)
"""Column of each fault type's first entry in ``Record.z`` / ``Record.active``; the last is the width."""


def record_symbols(readings: Readings, th: S.Thresholds):
    """``[SYMBOL_OFFSETS[-1]]`` int8: every channel's symbols, in table order (one robot, one step)."""
    return jnp.concatenate([jnp.reshape(c.symbol(readings, th), (-1,)).astype(jnp.int8) for c in CHANNELS])


def fault_index(failure_type: str) -> int:
    """Index of ``failure_type`` in :data:`FAULTS`; ``ValueError`` naming the known ones."""
    names = [f.failure_type for f in FAULTS]
    if failure_type not in names:
        raise ValueError(f"spec: the simulator has no fault injection for failure type {failure_type!r}; "
                         f"it simulates {names}")
    return names.index(failure_type)


def channel_map(spec) -> list[list[int]]:
    """For each failure type of ``spec`` and each of its channels: the index into :data:`CHANNELS`.

    Raises ``ValueError`` naming the failure type or channel the simulator lacks,
    or whose symbols differ from the table's.
    """
    out = []
    for ft in spec.failure_types:
        fault_index(ft.name)
        have = {c.name: i for i, c in enumerate(CHANNELS) if c.failure_type == ft.name}
        row = []
        for ch in ft.channels:
            where = f"spec.failure_types[{ft.name!r}].channels[{ch.name!r}]"
            if ch.name not in have:
                raise ValueError(f"{where}: the simulator has no such sensor channel; "
                                 f"its {ft.name} channels are {list(have)}")
            sim = CHANNELS[have[ch.name]]
            if tuple(ch.symbols) != sim.symbols:
                raise ValueError(f"{where}.symbols: {tuple(ch.symbols)} differ from the simulator's "
                                 f"{sim.symbols} (mjx_env.channels.CHANNELS)")
            row.append(have[ch.name])
        out.append(row)
    return out
