"""The specification of a failure-isolation problem, as data.

A :class:`Spec` says which failure types exist, which sensor channels each
one observes, which action types can cause which failure types (the paper's
Table 1 by default), which failure types are bound to an object, and how
models share parameters (parameter groups). Nothing here is a JAX array: a
spec is static, hashable configuration. :func:`instantiate_models` turns a
plan's object set into its failure models.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Mapping, Sequence

import numpy as np

ACTION_TYPES: tuple[str, ...] = ("move_to_obj", "move_to_loc", "pick_up", "put_down")
"""The four action types of the paper, in their index order."""

OBJECT_ACTIONS: frozenset[str] = frozenset({"move_to_obj", "pick_up", "put_down"})
"""Action types whose argument is an object (``move_to_loc`` takes a destination)."""

PAPER_RELATIONS: Mapping[str, tuple[str, ...]] = {
    "move_to_obj": ("vision", "external", "localization"),
    "move_to_loc": ("localization",),
    "pick_up": ("external", "gripper", "vision", "localization"),
    "put_down": ("gripper",),
}
"""Table 1 of the paper: the failure types each action type relates to."""

STATUS_CODES: Mapping[str, int] = {"success": 0, "failure": 1, "running": 2}
"""Action status encoding in batches (``-1`` marks padding)."""

OK, FAULTY = 0, 1
"""Hidden-state indices at both levels."""

MAX_SYMBOLS = 127
"""The most symbols a channel may have: batches and trace files store symbols as int8 (``-1`` missing)."""


@dataclasses.dataclass(frozen=True)
class ChannelSpec:
    """One categorical sensor channel of a failure type.

    Attributes:
      name: channel name, e.g. ``"similarity"``.
      symbols: the symbol names; symbol ``v`` is ``symbols[v]``. The first
        symbol is the "nominal" reading by convention. At most
        :data:`MAX_SYMBOLS` (127): batches store symbols as int8.
      thresholds: optional cut points that turn a raw reading into a symbol
        (``n_symbols - 1`` of them, finite, strictly increasing; see
        :meth:`discretise`); ``None`` for categorical channels.
      nominal_high: with thresholds: large readings are nominal (symbol 0 is
        the highest bin), else small ones are.
    """

    name: str
    symbols: tuple[str, ...]
    thresholds: tuple[float, ...] | None = None
    nominal_high: bool = False

    def __post_init__(self):
        if self.thresholds is None:
            return
        t = np.asarray(self.thresholds, float)
        if len(t) != len(self.symbols) - 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError(f"ChannelSpec({self.name!r}).thresholds: need {len(self.symbols) - 1} finite, "
                             f"strictly increasing cut points for {len(self.symbols)} symbols, "
                             f"got {list(self.thresholds)}")

    def discretise(self, value: float) -> int:
        """The symbol of a finite raw reading (needs ``thresholds``).

        The cut points ``t`` split the line into bins ``(-inf, t0), [t0, t1), ...,
        [t_last, inf)`` (a reading on a cut point belongs to the bin above it).
        Symbol ``i`` is bin ``i`` counted from below, or from above if
        ``nominal_high``.
        """
        b = int(np.searchsorted(np.asarray(self.thresholds, float), float(value), side="right"))
        return len(self.thresholds) - b if self.nominal_high else b

    @property
    def n_symbols(self) -> int:
        return len(self.symbols)


@dataclasses.dataclass(frozen=True)
class FailureTypeSpec:
    """A failure type: its channels and whether it is bound to one object.

    Attributes:
      name: e.g. ``"vision"``.
      per_object: one model per object of the plan (``Vision(X)``) if True,
        else one shared model per plan.
      channels: the independent sensor channels the model observes.
      group_by_class: if True and ``per_object``, models of objects of
        different classes use different parameter groups (``vision:pin``);
        otherwise all models of this type share one group.
    """

    name: str
    per_object: bool
    channels: tuple[ChannelSpec, ...]
    group_by_class: bool = False


@dataclasses.dataclass(frozen=True)
class ModelInstance:
    """One failure model of one plan.

    Attributes:
      name: display name, e.g. ``"vision(A)"`` or ``"gripper"``.
      failure_type: index into ``Spec.failure_types``.
      object_index: index into the plan's objects, or ``-1`` if unbound.
      group: index into ``Spec.groups``.
    """

    name: str
    failure_type: int
    object_index: int
    group: int


@dataclasses.dataclass(frozen=True)
class Spec:
    """Static description of the failure models and their relations.

    Attributes:
      failure_types: the failure types, in model order.
      relations: ``(action_type, (failure_type, ...))`` pairs; an action type
        absent here relates to nothing.
      object_classes: the object classes a plan's objects may have.
      action_types: the known action types (index order of batches).
      respect_objects: if True (the paper), a model bound to object X relates
        only to actions on X; if False it relates to every action of a related
        type (used by the "without relations" baseline).
      object_actions: the action types whose argument is an object; ``None``
        means those of :data:`OBJECT_ACTIONS` among ``action_types``.
    """

    failure_types: tuple[FailureTypeSpec, ...]
    relations: tuple[tuple[str, tuple[str, ...]], ...]
    object_classes: tuple[str, ...]
    action_types: tuple[str, ...] = ACTION_TYPES
    respect_objects: bool = True
    object_actions: tuple[str, ...] | None = None

    def __post_init__(self):
        names = [f.name for f in self.failure_types]
        if len(set(names)) != len(names):
            raise ValueError(f"Spec.failure_types: duplicate names in {names}")
        if not self.failure_types:
            raise ValueError("Spec.failure_types: at least one failure type is needed")
        for f in self.failure_types:
            if not f.channels:
                raise ValueError(f"Spec.failure_types[{f.name!r}].channels: give at least one channel")
            for c in f.channels:
                if c.n_symbols < 2:
                    raise ValueError(
                        f"Spec.failure_types[{f.name!r}].channels[{c.name!r}]: "
                        f"a channel needs at least 2 symbols, got {c.n_symbols}")
                if c.n_symbols > MAX_SYMBOLS:
                    raise ValueError(
                        f"Spec.failure_types[{f.name!r}].channels[{c.name!r}]: {c.n_symbols} symbols, but a "
                        f"channel may have at most {MAX_SYMBOLS} (symbols are stored as int8); merge symbols "
                        "or bin the reading coarser")
        for action, related in self.relations:
            if action not in self.action_types:
                raise ValueError(
                    f"Spec.relations: unknown action type {action!r}; "
                    f"known: {list(self.action_types)}")
            for r in related:
                if r not in names:
                    raise ValueError(
                        f"Spec.relations[{action!r}]: unknown failure type {r!r}; known: {names}")
        if len(set(self.object_classes)) != len(self.object_classes):
            raise ValueError(f"Spec.object_classes: duplicates in {self.object_classes}")
        for a in self.object_actions or ():
            if a not in self.action_types:
                raise ValueError(f"Spec.object_actions: unknown action type {a!r}; "
                                 f"known: {list(self.action_types)}")

    # ---- derived, static tables -------------------------------------------------
    @property
    def failure_type_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.failure_types)

    @property
    def n_channels(self) -> int:
        """``C``: the largest channel count over failure types (batches pad to it)."""
        return max(len(f.channels) for f in self.failure_types)

    @property
    def n_symbols_max(self) -> int:
        """``V``: the largest symbol count over all channels."""
        return max(c.n_symbols for f in self.failure_types for c in f.channels)

    @property
    def groups(self) -> tuple[str, ...]:
        """Parameter-group names: one per failure type, or per (type, class)."""
        out = []
        for f in self.failure_types:
            if f.per_object and f.group_by_class:
                out.extend(f"{f.name}:{c}" for c in self.object_classes)
            else:
                out.append(f.name)
        return tuple(out)

    def group_failure_type(self) -> np.ndarray:
        """``[G]`` int: the failure-type index of each parameter group."""
        out = []
        for i, f in enumerate(self.failure_types):
            n = len(self.object_classes) if (f.per_object and f.group_by_class) else 1
            out.extend([i] * n)
        return np.asarray(out, np.int32)

    def n_symbols_table(self) -> np.ndarray:
        """``[F, C]`` int: symbols per channel of each failure type (0 = no channel)."""
        table = np.zeros((len(self.failure_types), self.n_channels), np.int32)
        for i, f in enumerate(self.failure_types):
            for c, ch in enumerate(f.channels):
                table[i, c] = ch.n_symbols
        return table

    def relation_matrix(self) -> np.ndarray:
        """``[A, F]`` bool: ``True`` where action type ``a`` relates to failure type ``f``."""
        rel = np.zeros((len(self.action_types), len(self.failure_types)), bool)
        names = self.failure_type_names
        for action, related in self.relations:
            for r in related:
                rel[self.action_types.index(action), names.index(r)] = True
        return rel

    def object_bound(self) -> np.ndarray:
        """``[F]`` bool: failure types with one model per object."""
        return np.asarray([f.per_object for f in self.failure_types], bool)

    def action_takes_object(self) -> np.ndarray:
        """``[A]`` bool: action types whose argument is an object."""
        takes = OBJECT_ACTIONS if self.object_actions is None else self.object_actions
        return np.asarray([a in takes for a in self.action_types], bool)

    def without_relations(self) -> "Spec":
        """The same spec with every action related to every failure type.

        This is the paper's "w/o relations" baseline: every model is active
        during every action (object-bound models still only on their object's
        actions would be a relation too, so they become always related).
        """
        every = tuple((a, self.failure_type_names) for a in self.action_types)
        return dataclasses.replace(self, relations=every, respect_objects=False)

    # ---- serialisation --------------------------------------------------------------
    def to_dict(self) -> dict:
        """A JSON-able dict; the optional ``thresholds`` and ``object_actions`` appear only when set."""
        def channel(c: ChannelSpec) -> dict:
            d = {"name": c.name, "symbols": list(c.symbols)}
            if c.thresholds is not None:
                d["thresholds"] = list(c.thresholds)
                d["nominal"] = "high" if c.nominal_high else "low"
            return d
        out = {
            "failure_types": [
                {"name": f.name, "per_object": f.per_object, "group_by_class": f.group_by_class,
                 "channels": [channel(c) for c in f.channels]}
                for f in self.failure_types],
            "relations": {a: list(r) for a, r in self.relations},
            "object_classes": list(self.object_classes),
            "action_types": list(self.action_types),
            "respect_objects": self.respect_objects,
        }
        if self.object_actions is not None:
            out["object_actions"] = list(self.object_actions)
        return out

    @classmethod
    def from_dict(cls, d: Mapping) -> "Spec":
        try:
            fts = tuple(
                FailureTypeSpec(
                    name=str(f["name"]), per_object=bool(f["per_object"]),
                    group_by_class=bool(f.get("group_by_class", False)),
                    channels=tuple(ChannelSpec(str(c["name"]), tuple(map(str, c["symbols"])),
                                               None if c.get("thresholds") is None
                                               else tuple(map(float, c["thresholds"])),
                                               c.get("nominal") == "high")
                                   for c in f["channels"]))
                for f in d["failure_types"])
            return cls(
                failure_types=fts,
                relations=tuple((str(a), tuple(map(str, r))) for a, r in d["relations"].items()),
                object_classes=tuple(map(str, d["object_classes"])),
                action_types=tuple(map(str, d.get("action_types", ACTION_TYPES))),
                respect_objects=bool(d.get("respect_objects", True)),
                object_actions=None if d.get("object_actions") is None
                else tuple(map(str, d["object_actions"])))
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"spec: malformed specification ({type(e).__name__}: {e}); "
                             "expected keys failure_types, relations, object_classes") from e

    def fingerprint(self) -> str:
        """A short stable hash: traces and parameters record it to detect mismatches."""
        import hashlib
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def paper_spec(shared_external: bool = True, vision_by_class: bool = False) -> Spec:
    """The paper's four failure types with this project's default sensor channels.

    Channels (symbol 0 is the nominal reading):
      vision: ``similarity`` (recognition score: high / medium / low) and
        ``size_conflict`` (recognition vs. segmentation size: agree / conflict).
      localization: ``pose_offset`` (odometry vs. feature pose: small / medium / large).
      gripper: ``pressure`` (finger pressure vs. expectation: expected / weak / none).
      external: ``scene`` (object where believed: consistent / uncertain / inconsistent).

    Args:
      shared_external: one External model per plan (the paper) if True, else one per object.
      vision_by_class: give each object class its own vision parameter group.
    """
    return Spec(
        failure_types=(
            FailureTypeSpec("vision", True, (
                ChannelSpec("similarity", ("high", "medium", "low")),
                ChannelSpec("size_conflict", ("agree", "conflict"))), group_by_class=vision_by_class),
            FailureTypeSpec("localization", False, (
                ChannelSpec("pose_offset", ("small", "medium", "large")),)),
            FailureTypeSpec("gripper", False, (
                ChannelSpec("pressure", ("expected", "weak", "none")),)),
            FailureTypeSpec("external", not shared_external, (
                ChannelSpec("scene", ("consistent", "uncertain", "inconsistent")),)),
        ),
        relations=tuple(PAPER_RELATIONS.items()),
        object_classes=("pin", "beach_ball", "small_ball"),
    )


def instantiate_models(spec: Spec, object_classes: Sequence[str],
                       object_names: Sequence[str] | None = None) -> tuple[ModelInstance, ...]:
    """The failure models of a plan with the given objects, in model order.

    Order: failure types in spec order; an object-bound type contributes one
    model per object, in object order. Two objects with the paper's spec give
    ``vision(A), vision(B), localization, gripper, external``.

    Args:
      spec: the specification.
      object_classes: class of each object of the plan (``[O]``).
      object_names: display names (default ``A, B, C, ...``).
    """
    if object_names is None:
        object_names = [default_object_name(i) for i in range(len(object_classes))]
    if len(object_names) != len(object_classes):
        raise ValueError(f"objects: {len(object_names)} names for {len(object_classes)} classes")
    for i, c in enumerate(object_classes):
        if c not in spec.object_classes:
            raise ValueError(f"objects[{i}] ({object_names[i]!r}): unknown object class {c!r}; "
                             f"known classes: {list(spec.object_classes)}")
    groups = spec.groups
    out = []
    for fi, f in enumerate(spec.failure_types):
        if f.per_object:
            for oi, (name, cls) in enumerate(zip(object_names, object_classes)):
                g = groups.index(f"{f.name}:{cls}" if f.group_by_class else f.name)
                out.append(ModelInstance(f"{f.name}({name})", fi, oi, g))
        else:
            out.append(ModelInstance(f.name, fi, -1, groups.index(f.name)))
    return tuple(out)


def default_object_name(i: int) -> str:
    """``A, B, ..., Z``, then ``O26, O27, ...``: the display name of object ``i`` of a plan."""
    letters = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
    return letters[i] if i < 26 else f"O{i}"
