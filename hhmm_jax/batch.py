"""Ragged plans in, padded batches out.

A :class:`Plan` is what a person writes or a simulator records: objects,
actions with their step ranges and statuses, and per-step symbols for each
of the plan's failure models. :func:`build_batch` validates plans (outside
``jit``) and pads them into a :class:`PlanBatch`, a pytree of arrays that
``jit``, ``vmap`` and ``jax.sharding`` accept. Shapes are bucketed to powers
of two so that a new batch reuses the compiled function.

Axes: ``B`` plans, ``T`` observation steps, ``K`` actions, ``M`` models,
``C`` channels. Padding: symbols ``-1`` (missing), indices ``-1``, masks False.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Sequence

import numpy as np

from hhmm_jax.spec import STATUS_CODES, ModelInstance, Spec, instantiate_models


@dataclasses.dataclass(frozen=True)
class Action:
    """One action of a plan.

    Attributes:
      type: an action type of the spec, e.g. ``"pick_up"``.
      target: an object name for object actions, a destination name for ``move_to_loc``.
      start, end: the observation steps ``[start, end)`` the action ran over.
      status: ``"success"``, ``"failure"`` or ``"running"`` (not finished yet).
    """

    type: str
    target: str
    start: int
    end: int
    status: str = "success"


@dataclasses.dataclass(frozen=True)
class Plan:
    """A plan with its observations.

    Attributes:
      objects: ``(name, class)`` of each object.
      actions: the actions in execution order; their step ranges tile ``[0, T)``.
      symbols: ``[T, M, C]`` int; ``symbols[t, m, c]`` is the symbol of channel
        ``c`` of model ``m`` (order of :func:`Plan.models`) at step ``t``;
        ``-1`` = missing. Entries of passive models are ignored.
    """

    objects: tuple[tuple[str, str], ...]
    actions: tuple[Action, ...]
    symbols: Any

    def models(self, spec: Spec) -> tuple[ModelInstance, ...]:
        return instantiate_models(spec, [c for _, c in self.objects], [n for n, _ in self.objects])

    @property
    def n_steps(self) -> int:
        return self.actions[-1].end if self.actions else 0


class PlanBatch(NamedTuple):
    """A padded batch of plans (all arrays; a pytree).

    Attributes:
      symbols: ``[B, T, M, C]`` int8 symbols, ``-1`` missing or padding.
      step_mask: ``[B, T]`` bool, True on the plan's steps.
      step_action: ``[B, T]`` int32 index of the action running at each step, ``-1`` on padding.
      action_type: ``[B, K]`` int32 index into ``Spec.action_types``, ``-1`` on padding.
      action_object: ``[B, K]`` int32 object index of object actions, else ``-1``.
      action_start: ``[B, K]`` int32 first step of each action.
      action_end: ``[B, K]`` int32 one past its last step.
      action_status: ``[B, K]`` int8 (``STATUS_CODES``), ``-1`` on padding.
      action_mask: ``[B, K]`` bool.
      model_mask: ``[B, M]`` bool.
      model_type: ``[B, M]`` int32 index into ``Spec.failure_types``.
      model_object: ``[B, M]`` int32 object index of object-bound models, else ``-1``.
      model_group: ``[B, M]`` int32 index into ``Spec.groups``.
      related: ``[B, K, M]`` bool, model ``m`` is related to (active during) action ``k``.
      active: ``[B, T, M]`` bool, model ``m`` is active at step ``t``.
      boundary: ``[B, T, M]`` bool, ``t`` is the first step of an action on which ``m`` is active.
    """

    symbols: Any
    step_mask: Any
    step_action: Any
    action_type: Any
    action_object: Any
    action_start: Any
    action_end: Any
    action_status: Any
    action_mask: Any
    model_mask: Any
    model_type: Any
    model_object: Any
    model_group: Any
    related: Any
    active: Any
    boundary: Any

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        """``(B, T, K, M, C)``."""
        B, T, M, C = self.symbols.shape
        return B, T, self.action_type.shape[1], M, C


def bucket(n: int, minimum: int = 1) -> int:
    """The smallest power of two ``>= max(n, minimum)``."""
    n = max(int(n), int(minimum), 1)
    return 1 << (n - 1).bit_length()


def derive_masks(spec: Spec, step_action, step_mask, action_type, action_object, action_start,
                 action_mask, model_type, model_object, model_mask, xp=np):
    """Derived masks from the plan structure (NumPy, or ``jax.numpy`` inside ``jit``).

    Returns:
      related ``[B, K, M]``, active ``[B, T, M]``, boundary ``[B, T, M]`` (bool).
    """
    rel = xp.asarray(spec.relation_matrix())          # [A, F]
    bound = xp.asarray(spec.object_bound())            # [F]
    at = xp.clip(action_type, 0, None)
    mt = xp.clip(model_type, 0, None)
    type_rel = rel[at[:, :, None], mt[:, None, :]]     # [B, K, M]
    same_obj = action_object[:, :, None] == model_object[:, None, :]
    if spec.respect_objects:
        obj_ok = ~bound[mt][:, None, :] | same_obj
    else:
        obj_ok = xp.ones_like(same_obj)
    related = type_rel & obj_ok & action_mask[:, :, None] & model_mask[:, None, :]
    sa = xp.clip(step_action, 0, None)
    active = xp.take_along_axis(related, sa[:, :, None], axis=1) & step_mask[:, :, None]
    T = step_action.shape[1]
    start_of_step = xp.take_along_axis(action_start, sa, axis=1)
    first_step = (xp.arange(T)[None, :] == start_of_step) & step_mask
    boundary = active & first_step[:, :, None]
    return related, active, boundary


# ---- validation ----------------------------------------------------------------------------------

def validate_plan(plan: Plan, spec: Spec, index: int = 0) -> tuple[ModelInstance, ...]:
    """Check one plan; raise ``ValueError`` naming the plan, field and fix. Returns its models."""
    where = f"plans[{index}]"
    names = [n for n, _ in plan.objects]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}.objects: duplicate object names {names}")
    for i, (n, c) in enumerate(plan.objects):
        if c not in spec.object_classes:
            raise ValueError(f"{where}.objects[{i}] ({n!r}): unknown object class {c!r}; "
                             f"known classes: {list(spec.object_classes)}")
    if len(plan.actions) == 0:
        raise ValueError(f"{where}.actions: the plan is empty; give at least one action")
    expected_start = 0
    takes_obj = spec.action_takes_object()
    for k, a in enumerate(plan.actions):
        aw = f"{where}.actions[{k}]"
        if a.type not in spec.action_types:
            raise ValueError(f"{aw}.type: unknown action type {a.type!r}; known: {list(spec.action_types)}")
        if takes_obj[spec.action_types.index(a.type)] and a.target not in names:
            raise ValueError(f"{aw}: {a.type}({a.target}) acts on an object the plan does not have; "
                             f"the plan's objects are {names}")
        if a.status not in STATUS_CODES:
            raise ValueError(f"{aw}.status: {a.status!r} is not one of {list(STATUS_CODES)}")
        if a.status == "running" and k != len(plan.actions) - 1:
            raise ValueError(f"{aw}.status: only the last action can be 'running'")
        if int(a.start) != expected_start:
            kind = "overlaps the previous action" if a.start < expected_start else "leaves a gap after the previous action"
            raise ValueError(f"{aw}: step range [{a.start}, {a.end}) {kind}; it must start at step "
                             f"{expected_start} (ranges tile [0, T) in order)")
        if int(a.end) <= int(a.start):
            raise ValueError(f"{aw}: empty step range [{a.start}, {a.end}); every action needs >= 1 step")
        expected_start = int(a.end)
    models = plan.models(spec)
    sym = np.asarray(plan.symbols)
    T, M, C = plan.n_steps, len(models), spec.n_channels
    if sym.shape != (T, M, C):
        raise ValueError(f"{where}.symbols: shape {sym.shape}, expected (T={T}, M={M}, C={C}) for models "
                         f"{[m.name for m in models]}")
    if sym.dtype.kind == "f":
        if not np.all(np.isfinite(sym)):
            raise ValueError(f"{where}.symbols: contains NaN or inf; use -1 for a missing symbol")
        if np.any(sym != np.round(sym)):
            raise ValueError(f"{where}.symbols: non-integer symbols; symbols are category indices")
    elif sym.dtype.kind not in "iu":
        raise ValueError(f"{where}.symbols: dtype {sym.dtype} is not an integer type")
    sym = sym.astype(np.int64)
    nsym = spec.n_symbols_table()[[m.failure_type for m in models]]   # [M, C]
    bad = (sym < -1) | (sym >= nsym[None])
    if bad.any():
        t, m, c = (int(i) for i in np.argwhere(bad)[0])
        ft = spec.failure_types[models[m].failure_type]
        if c >= len(ft.channels):
            raise ValueError(f"{where}.symbols[t={t}, model {models[m].name!r}, channel {c}]: {ft.name} has only "
                             f"{len(ft.channels)} channel(s); padding channels must hold -1, got {sym[t, m, c]}")
        ch = ft.channels[c].name
        raise ValueError(f"{where}.symbols[t={t}, model {models[m].name!r}, channel {ch}]: symbol {sym[t, m, c]} "
                         f"out of range; valid symbols are 0..{nsym[m, c] - 1} (or -1 for missing)")
    return models


def validate_batch(batch: PlanBatch, spec: Spec) -> None:
    """Consistency checks of a batch from any source (file, simulator) against a spec.

    Shapes; indices inside the spec; padding holding :func:`build_batch`'s fill values; each plan's
    actions tiling ``[0, T_plan)`` in order with ``step_action``/``step_mask`` agreeing, statuses known
    (``running`` only last); symbols in range; the derived masks equal to :func:`derive_masks`.
    Raises ``ValueError`` naming the field, the plan and the fix.
    """
    B, T, K, M, C = batch.shape
    if C != spec.n_channels:
        raise ValueError(f"batch.symbols: {C} channels, but the spec has C={spec.n_channels}")
    arr = {k: np.asarray(v) for k, v in batch._asdict().items()}
    shapes = {"step_mask": (B, T), "step_action": (B, T), "action_type": (B, K), "action_object": (B, K),
              "action_start": (B, K), "action_end": (B, K), "action_status": (B, K), "action_mask": (B, K),
              "model_mask": (B, M), "model_type": (B, M), "model_object": (B, M), "model_group": (B, M),
              "related": (B, K, M), "active": (B, T, M), "boundary": (B, T, M)}
    for k, s in shapes.items():
        if arr[k].shape != s:
            raise ValueError(f"batch.{k}: shape {arr[k].shape}, expected {s}")
    if np.any(arr["model_mask"] & ((arr["model_group"] < 0) | (arr["model_group"] >= len(spec.groups)))):
        raise ValueError(f"batch.model_group: indices outside 0..{len(spec.groups) - 1}")
    if np.any(arr["model_mask"] & ((arr["model_type"] < 0) | (arr["model_type"] >= len(spec.failure_types)))):
        raise ValueError("batch.model_type: indices outside the spec's failure types")
    if np.any(arr["action_mask"] & ((arr["action_type"] < 0) | (arr["action_type"] >= len(spec.action_types)))):
        raise ValueError("batch.action_type: indices outside the spec's action types")
    _check_padding(arr)
    _check_actions(arr, spec)
    _check_steps(arr)
    nsym = spec.n_symbols_table()[np.clip(arr["model_type"], 0, None)]   # [B, M, C]
    sym = arr["symbols"].astype(np.int64)
    bad = (sym < -1) | (sym >= nsym[:, None])
    if bad.any():
        b, t, m, c = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"batch.symbols[{b}, {t}, {m}, {c}]: symbol {sym[b, t, m, c]} out of range "
                         f"0..{nsym[b, m, c] - 1} (or -1)")
    related, active, boundary = derive_masks(
        spec, arr["step_action"], arr["step_mask"], arr["action_type"], arr["action_object"],
        arr["action_start"], arr["action_mask"], arr["model_type"], arr["model_object"], arr["model_mask"])
    for k, v in (("related", related), ("active", active), ("boundary", boundary)):
        if not np.array_equal(v, arr[k]):
            raise ValueError(f"batch.{k}: does not match the mask derived from the plan structure and spec "
                             "(traces made with another relation table?)")


def _raise_first(bad, message) -> None:
    """``ValueError(message(*index))`` for the first True entry of ``bad`` (``[B, ...]`` bool), if any."""
    if bad.any():
        raise ValueError(message(*(int(i) for i in np.argwhere(bad)[0])))


def _check_padding(arr: dict) -> None:
    """Padding actions and models hold the fill values of :func:`build_batch`."""
    am, mm = arr["action_mask"].astype(bool), arr["model_mask"].astype(bool)
    for field, mask, fill in (("action_type", am, -1), ("action_object", am, -1), ("action_start", am, 0),
                              ("action_end", am, 0), ("action_status", am, -1), ("model_type", mm, -1),
                              ("model_object", mm, -1)):
        a = arr[field]
        axis = "action" if mask is am else "model"
        _raise_first(~mask & (a != fill), lambda b, i, f=field, a=a, x=axis, v=fill: (
            f"batch.{f}[plan {b}, {x} {i}]: {a[b, i]} on a padding {x} ({x}_mask False); padding holds {v}"))
    _raise_first(am & ~np.cumprod(am, axis=1).astype(bool), lambda b, k: (
        f"batch.action_mask[plan {b}, action {k}]: a real action after a padding one; a plan's real actions "
        "come first (action_mask True), padding after them"))


def _check_actions(arr: dict, spec: Spec) -> None:
    """Real actions tile ``[0, T_plan)`` in order; object indices and statuses fit their action."""
    am = arr["action_mask"].astype(bool)
    start, end = arr["action_start"].astype(np.int64), arr["action_end"].astype(np.int64)
    prev_end = np.concatenate([np.zeros_like(end[:, :1]), end[:, :-1]], axis=1)
    T = arr["step_mask"].shape[1]
    _raise_first(am & (start != prev_end), lambda b, k: (
        f"batch.action_start[plan {b}, action {k}]: {start[b, k]}, but the previous action ends at step "
        f"{prev_end[b, k]}; actions must tile [0, T_plan) in order (the first starts at 0, "
        "action_start[k+1] == action_end[k])"))
    _raise_first(am & (end <= start), lambda b, k: (
        f"batch.action_end[plan {b}, action {k}]: {end[b, k]} <= action_start {start[b, k]}; every action "
        "needs at least one step (action_start < action_end)"))
    _raise_first(am & (end > T), lambda b, k: (
        f"batch.action_end[plan {b}, action {k}]: {end[b, k]} is past the batch's last step; "
        f"action_end must be <= T={T}"))
    takes_obj = spec.action_takes_object()[np.clip(arr["action_type"], 0, None)]
    obj = arr["action_object"]
    _raise_first(am & (takes_obj != (obj >= 0)), lambda b, k: (
        f"batch.action_object[plan {b}, action {k}]: {obj[b, k]} for a "
        f"{spec.action_types[arr['action_type'][b, k]]} action; object actions need an object index >= 0, "
        "the others -1"))
    status = arr["action_status"]
    codes = sorted(STATUS_CODES.values())
    _raise_first(am & ~np.isin(status, codes), lambda b, k: (
        f"batch.action_status[plan {b}, action {k}]: {status[b, k]} is not a status code; use one of "
        f"{dict(STATUS_CODES)}"))
    last = np.arange(am.shape[1])[None, :] == am.sum(1, keepdims=True) - 1
    _raise_first(am & (status == STATUS_CODES["running"]) & ~last, lambda b, k: (
        f"batch.action_status[plan {b}, action {k}]: 'running' ({STATUS_CODES['running']}) on an action "
        "that is not the plan's last; only the last action can still be running"))


def _check_steps(arr: dict) -> None:
    """``step_mask`` is True exactly on ``[0, T_plan)`` and ``step_action[t] == k`` exactly on action ``k``'s
    steps (``-1`` off the plan); call after :func:`_check_actions`."""
    am, sa, smask = arr["action_mask"].astype(bool), arr["step_action"], arr["step_mask"]
    B, K = am.shape
    T = smask.shape[1]
    n_act = am.sum(1)
    if K:
        k = np.clip(sa, 0, K - 1)
        start_at = np.take_along_axis(arr["action_start"], k, axis=1)
        end_at = np.take_along_axis(arr["action_end"], k, axis=1)
        t_plan = np.where(n_act > 0, arr["action_end"][np.arange(B), np.maximum(n_act - 1, 0)], 0)
    else:
        start_at = end_at = np.zeros_like(sa)
        t_plan = np.zeros(B, np.int64)
    t = np.arange(T)[None, :]
    in_plan = t < t_plan[:, None]
    _raise_first(smask != in_plan, lambda b, t: (
        f"batch.step_mask[plan {b}, step {t}]: {bool(smask[b, t])}, but the plan's actions cover steps "
        f"[0, {t_plan[b]}); step_mask must be True exactly there"))
    inside = (sa >= 0) & (sa < n_act[:, None]) & (start_at <= t) & (t < end_at)

    def message(b, t):
        if not in_plan[b, t]:
            return (f"batch.step_action[plan {b}, step {t}]: {sa[b, t]} after the plan's last step "
                    f"{t_plan[b] - 1}; step_action is -1 off the plan's steps")
        k = int(np.searchsorted(arr["action_end"][b, :n_act[b]], t, side="right"))
        return (f"batch.step_action[plan {b}, step {t}]: {sa[b, t]}, but step {t} lies in action {k}; "
                "step_action[t] must be k exactly on [action_start[k], action_end[k])")

    _raise_first(np.where(in_plan, ~inside, sa != -1), message)


# ---- building --------------------------------------------------------------------------------------

def resolve_shape(need: tuple[int, int, int, int], shape: tuple[int, int, int, int] | None):
    """The padded ``(B, T, K, M)``: ``shape`` checked against what the plans ``need``, or buckets of ``need``."""
    if shape is None:
        shape = (bucket(need[0]), bucket(need[1], 8), bucket(need[2], 4), bucket(need[3], 4))
    for axis, have, want in zip("BTKM", need, shape):
        if have > want:
            raise ValueError(f"shape: {axis}={want} is smaller than the plans need ({have})")
    return tuple(int(x) for x in shape)


def build_batch(plans: Sequence[Plan], spec: Spec,
                shape: tuple[int, int, int, int] | None = None) -> PlanBatch:
    """Validate ragged plans and pad them into a :class:`PlanBatch` (NumPy arrays).

    Args:
      plans: the plans.
      spec: the specification the plans' models come from.
      shape: ``(B, T, K, M)`` to pad to; default: each the next power of two
        of the largest plan (``B`` of the plan count), so that batches of
        similar size share one compiled function.
    """
    if len(plans) == 0:
        raise ValueError("plans: no plans given; pass at least one Plan")
    models = [validate_plan(p, spec, i) for i, p in enumerate(plans)]
    need = (len(plans), max(p.n_steps for p in plans), max(len(p.actions) for p in plans),
            max(len(m) for m in models))
    B, T, K, M = resolve_shape(need, shape)
    C = spec.n_channels
    symbols = np.full((B, T, M, C), -1, np.int8)
    step_mask = np.zeros((B, T), bool)
    step_action = np.full((B, T), -1, np.int32)
    a_type = np.full((B, K), -1, np.int32)
    a_obj = np.full((B, K), -1, np.int32)
    a_start = np.zeros((B, K), np.int32)
    a_end = np.zeros((B, K), np.int32)
    a_status = np.full((B, K), -1, np.int8)
    a_mask = np.zeros((B, K), bool)
    m_mask = np.zeros((B, M), bool)
    m_type = np.full((B, M), -1, np.int32)
    m_obj = np.full((B, M), -1, np.int32)
    m_group = np.zeros((B, M), np.int32)
    takes_obj = spec.action_takes_object()
    for b, (plan, mods) in enumerate(zip(plans, models)):
        names = [n for n, _ in plan.objects]
        Tp = plan.n_steps
        symbols[b, :Tp, :len(mods)] = np.asarray(plan.symbols)
        step_mask[b, :Tp] = True
        for k, a in enumerate(plan.actions):
            ti = spec.action_types.index(a.type)
            a_type[b, k] = ti
            a_obj[b, k] = names.index(a.target) if takes_obj[ti] else -1
            a_start[b, k], a_end[b, k] = a.start, a.end
            a_status[b, k] = STATUS_CODES[a.status]
            a_mask[b, k] = True
            step_action[b, a.start:a.end] = k
        for m, mi in enumerate(mods):
            m_mask[b, m] = True
            m_type[b, m], m_obj[b, m], m_group[b, m] = mi.failure_type, mi.object_index, mi.group
    related, active, boundary = derive_masks(spec, step_action, step_mask, a_type, a_obj, a_start,
                                             a_mask, m_type, m_obj, m_mask)
    # Symbols of passive models carry no evidence: blank them so every consumer agrees.
    symbols = np.where(active[..., None], symbols, np.int8(-1))
    return PlanBatch(symbols, step_mask, step_action, a_type, a_obj, a_start, a_end, a_status, a_mask,
                     m_mask, m_type, m_obj, m_group, related, active, boundary)


def model_names(plans: Sequence[Plan], spec: Spec) -> list[list[str]]:
    """Display names of each plan's models, in batch model order."""
    return [[m.name for m in p.models(spec)] for p in plans]


def take_plans(batch: PlanBatch, index) -> PlanBatch:
    """The sub-batch of plans ``index`` (an index array or slice), every field sliced on axis 0."""
    return PlanBatch(*(x[index] for x in batch))
