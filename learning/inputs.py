"""Validation of the learners' inputs (host-side, before anything is traced).

Every problem raises ``ValueError`` naming the field: traces from another
specification, labels that contradict the batch's masks, loop settings out
of range.
"""

from __future__ import annotations

import numpy as np

from hhmm_jax.batch import PlanBatch, validate_batch
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Labels


def validated_as(validate, value, spec: Spec, field: str, name: str, what: str) -> None:
    """``validate(value, spec)``, its ``ValueError`` reworded for the caller: a message that starts with
    ``field`` starts with ``name`` instead, and it adds that ``what`` must come from ``spec``."""
    try:
        validate(value, spec)
    except ValueError as e:
        msg = str(e)
        if msg.startswith(field):
            msg = name + msg[len(field):]
        raise ValueError(f"{msg} ({what} must come from the same specification, "
                         f"fingerprint {spec.fingerprint()})") from None


def check_batch(batch: PlanBatch, spec: Spec, name: str = "traces.batch") -> None:
    """The batch must have been made for ``spec`` (channels, groups, relation table)."""
    if not isinstance(batch, PlanBatch):
        raise ValueError(f"{name}: expected a PlanBatch, got {type(batch).__name__}")
    validated_as(validate_batch, batch, spec, "batch.", name + ".", "traces and parameters")


def check_labels(batch: PlanBatch, labels: Labels, name: str = "traces.labels") -> None:
    """Labels must fit the batch: shapes, values in {-1, 0, 1}, and the masks.

    Rules (``-1`` = unknown is always allowed):
      - ``z`` only on active steps;
      - ``u`` only on real steps of real models from their first active action on;
      - ``u`` constant inside an active action (it changes only at boundaries);
      - ``u_action`` only where the model is related to the action.
    """
    B, T, K, M, _ = batch.shape
    arr = {}
    for f, shape in (("u", (B, T, M)), ("z", (B, T, M)), ("u_action", (B, K, M))):
        a = np.asarray(getattr(labels, f))
        if a.shape != shape:
            raise ValueError(f"{name}.{f}: shape {a.shape}, expected {shape} (labels of another batch?)")
        if a.dtype.kind not in "iu" or np.any((a < -1) | (a > 1)):
            raise ValueError(f"{name}.{f}: values must be integers in {{-1, 0, 1}}")
        arr[f] = a.astype(np.int64)
    active = np.asarray(batch.active)
    boundary = np.asarray(batch.boundary)
    started = np.cumsum(boundary, axis=1) > 0
    valid_u = started & np.asarray(batch.step_mask)[:, :, None] & np.asarray(batch.model_mask)[:, None, :]

    def fail(f, where, why):
        b, i, m = (int(x) for x in np.argwhere(where)[0])
        axis = "k" if f == "u_action" else "t"
        raise ValueError(f"{name}.{f}[b={b}, {axis}={i}, m={m}]: {why}")

    bad = (arr["z"] >= 0) & ~active
    if bad.any():
        fail("z", bad, "a z label on a passive or padding step (the model has no lower state there)")
    bad = (arr["u"] >= 0) & ~valid_u
    if bad.any():
        fail("u", bad, "a u label before the model's first active action, on padding or on a padded model")
    inner = active & ~boundary
    prev = np.concatenate([np.full((B, 1, M), -1), arr["u"][:, :-1]], axis=1)
    bad = inner & (arr["u"] >= 0) & (prev >= 0) & (arr["u"] != prev)
    if bad.any():
        fail("u", bad, "u changes inside an action (it may change only at an action's first step)")
    bad = (arr["u_action"] >= 0) & ~np.asarray(batch.related)
    if bad.any():
        fail("u_action", bad, "a label for an action the model is not related to")


def check_loop_settings(tol, max_iter, max_allowed: int = 100_000) -> tuple[float, int]:
    """``tol`` finite in ``[0, 1)``; ``max_iter`` an int in ``[1, max_allowed]``."""
    try:
        tol_f = float(tol)
    except (TypeError, ValueError):
        raise ValueError(f"tol: expected a number, got {tol!r}") from None
    if not np.isfinite(tol_f) or not 0 <= tol_f < 1:
        raise ValueError(f"tol: {tol!r} is out of range; use a relative tolerance in [0, 1), e.g. 1e-6")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)):
        raise ValueError(f"max_iter: expected an int, got {max_iter!r}")
    if not 1 <= int(max_iter) <= max_allowed:
        raise ValueError(f"max_iter: {max_iter} is out of range 1..{max_allowed}")
    return tol_f, int(max_iter)


def checked_fit_inputs(init, batch: PlanBatch, spec: Spec, labels: Labels | None, structure):
    """Validate a fit's inputs; returns the structure mask (default: ``init``'s non-zeros)."""
    from learning.stats import check_params_for, check_structure, structure_mask
    check_params_for(init, spec, "init")
    check_batch(batch, spec, "batch")
    if labels is not None:
        check_labels(batch, labels, "labels")
    structure = structure_mask(init, spec) if structure is None else structure
    check_structure(structure, spec)
    return structure


__all__ = ["check_batch", "check_labels", "check_loop_settings", "checked_fit_inputs"]
