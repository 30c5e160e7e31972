"""How many logical HHMM states a batch of plans generates, with and without relations.

This is the paper's memory analysis (Table 2). Definitions (per plan ``b``):

- **With relations** (the spec's relation table, Algorithm 2): a model ``m``
  generates one *upper* state for each action ``k`` it is related to
  (``related[b, k, m]``) and one *lower* state for each observation step on
  which it is active (``active[b, t, m]``). A passive model generates nothing
  (its last state is extended). So
  ``with = sum_m (#{k : related[k, m]} + #{t : active[t, m]})``.
- **Without relations** (:meth:`Spec.without_relations`): every model of
  the plan is related to every action, object-bound models included, so
  ``without = M_b * (K_b + T_b)`` with ``M_b`` models, ``K_b`` actions and
  ``T_b`` steps.
- **Gain** ``= 1 - with / without``: the fraction of states the relation
  table saves. Plans with no actions (padding rows) have ``without = 0``;
  their gain is defined as ``0``. The batch total gain is
  ``1 - sum(with) / sum(without)`` (a step-weighted average, as the paper's
  "overall" figure), not the mean of per-plan gains.

The counts are computed from the batch structure alone (step ranges, action
types and objects, models), recomputing the masks with
:func:`~hhmm_jax.batch.derive_masks` under both specs, so they do not rely on
the batch's stored masks.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hhmm_jax.batch import PlanBatch, derive_masks
from hhmm_jax.spec import Spec


class StateCounts(NamedTuple):
    """Logical state counts of a batch (NumPy).

    Attributes:
      upper_with, lower_with: ``[B]`` int64 upper / lower states with relations.
      upper_without, lower_without: ``[B]`` int64 the same without relations.
      with_relations, without_relations: ``[B]`` int64 totals (upper + lower).
      gain: ``[B]`` float64 ``1 - with / without`` (0 for empty plans).
      per_model_with: ``[B, M]`` int64 states of each model with relations.
      total_with, total_without: ``int`` sums over the batch.
      total_gain: ``float`` ``1 - total_with / total_without``.
    """

    upper_with: np.ndarray
    lower_with: np.ndarray
    upper_without: np.ndarray
    lower_without: np.ndarray
    with_relations: np.ndarray
    without_relations: np.ndarray
    gain: np.ndarray
    per_model_with: np.ndarray
    total_with: int
    total_without: int
    total_gain: float


def _masks(spec: Spec, batch: PlanBatch):
    a = {k: np.asarray(v) for k, v in batch._asdict().items()}
    related, active, _ = derive_masks(spec, a["step_action"], a["step_mask"], a["action_type"],
                                      a["action_object"], a["action_start"], a["action_mask"],
                                      a["model_type"], a["model_object"], a["model_mask"])
    return related, active


def count_states(batch: PlanBatch, spec: Spec) -> StateCounts:
    """State counts of every plan of ``batch`` with ``spec``'s relations and without (see module doc).

    Args:
      batch: a :class:`PlanBatch` ``(B, T, K, M, C)`` (NumPy or JAX arrays).
      spec: the specification whose relation table is evaluated.
    """
    related, active = _masks(spec, batch)
    related_all, active_all = _masks(spec.without_relations(), batch)
    upper_per_model = related.sum(1).astype(np.int64)          # [B, M]
    lower_per_model = active.sum(1).astype(np.int64)           # [B, M]
    upper_with = upper_per_model.sum(1)
    lower_with = lower_per_model.sum(1)
    upper_without = related_all.sum((1, 2)).astype(np.int64)
    lower_without = active_all.sum((1, 2)).astype(np.int64)
    with_r = upper_with + lower_with
    without_r = upper_without + lower_without
    gain = np.where(without_r > 0, 1.0 - with_r / np.maximum(without_r, 1), 0.0)
    total_with, total_without = int(with_r.sum()), int(without_r.sum())
    total_gain = 1.0 - total_with / total_without if total_without > 0 else 0.0
    return StateCounts(upper_with, lower_with, upper_without, lower_without, with_r, without_r, gain,
                       upper_per_model + lower_per_model, total_with, total_without, float(total_gain))


def format_table(counts: StateCounts, names: list[str] | None = None) -> str:
    """A text table in the layout of the paper's Table 2 (one row per plan, then the total)."""
    B = len(counts.with_relations)
    names = names or [f"plan {b}" for b in range(B)]
    rows = [f"{'Scenario':<16}{'# w/o relations':>18}{'# w/ relations':>16}{'Gain':>9}"]
    for b in range(B):
        if counts.without_relations[b] == 0:
            continue
        rows.append(f"{names[b]:<16}{counts.without_relations[b]:>18d}{counts.with_relations[b]:>16d}"
                    f"{100 * counts.gain[b]:>8.2f}%")
    rows.append(f"{'total':<16}{counts.total_without:>18d}{counts.total_with:>16d}"
                f"{100 * counts.total_gain:>8.2f}%")
    return "\n".join(rows)


__all__ = ["StateCounts", "count_states", "format_table"]
