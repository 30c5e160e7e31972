"""The flat special case: a plain 2-state categorical HMM as a batch of the general engine.

One failure type with one channel, one always-related action spanning each
sequence, and ``pi_up = [1, 0]``: the chain stays in ``u = ok`` and its lower
level is an HMM over ``z`` with start ``pi_low[0]``, transition ``A_low[0]``
and emission ``emission[0, 0]``. Used to compare with hmmlearn and dynamax
(no dedicated code path: the general E-step runs on this batch).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from hhmm_jax.batch import PlanBatch, derive_masks
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import ChannelSpec, FailureTypeSpec, Spec


def flat_spec(n_symbols: int = 3, channels: Sequence[str] = ("y",)) -> Spec:
    """One failure type ``sensor`` related to ``move_to_loc``, with one channel of ``n_symbols`` symbols
    per name in ``channels`` (default: one channel ``y``)."""
    names = tuple(f"s{i}" for i in range(n_symbols))
    chans = tuple(ChannelSpec(str(c), names) for c in channels)
    return Spec(failure_types=(FailureTypeSpec("sensor", False, chans),),
                relations=(("move_to_loc", ("sensor",)),), object_classes=("pin",))


def flat_batch(y, lengths=None, spec: Spec | None = None) -> PlanBatch:
    """A :class:`PlanBatch` ``(B=N, T, K=1, M=1, C=1)`` from sequences ``y [N, T]`` (int; ``lengths [N]``)."""
    y = np.asarray(y)
    N, T = y.shape
    spec = flat_spec(max(2, int(y.max()) + 1)) if spec is None else spec
    lengths = np.full(N, T) if lengths is None else np.asarray(lengths)
    if np.any(lengths < 1) or np.any(lengths > T):
        raise ValueError(f"lengths: each must be in 1..{T}")
    step_mask = np.arange(T)[None, :] < lengths[:, None]
    step_action = np.where(step_mask, 0, -1).astype(np.int32)
    a_type = np.full((N, 1), spec.action_types.index("move_to_loc"), np.int32)
    a_obj = np.full((N, 1), -1, np.int32)
    a_start = np.zeros((N, 1), np.int32)
    a_end = lengths[:, None].astype(np.int32)
    a_status = np.zeros((N, 1), np.int8)
    a_mask = np.ones((N, 1), bool)
    m_mask = np.ones((N, 1), bool)
    m_type = np.zeros((N, 1), np.int32)
    m_obj = np.full((N, 1), -1, np.int32)
    m_group = np.zeros((N, 1), np.int32)
    related, active, boundary = derive_masks(spec, step_action, step_mask, a_type, a_obj, a_start, a_mask,
                                             m_type, m_obj, m_mask)
    symbols = np.where(active[..., None], y[:, :, None, None], -1).astype(np.int8)
    return PlanBatch(symbols, step_mask, step_action, a_type, a_obj, a_start, a_end, a_status, a_mask,
                     m_mask, m_type, m_obj, m_group, related, active, boundary)


def flat_params(start, trans, emis) -> HHMMParams:
    """Embed a 2-state HMM (``start [2]``, ``trans [2, 2]``, ``emis [2, V]``) as :class:`HHMMParams` (G=1)."""
    start, trans, emis = (np.asarray(x, np.float64) for x in (start, trans, emis))
    half = np.full((2, 2), 0.5)
    return HHMMParams(np.array([[1.0, 0.0]]), np.eye(2)[None], np.stack([start, [0.5, 0.5]])[None],
                      np.stack([trans, half])[None], emis[None, None], np.array([0.5]), np.asarray(0.0))


def flat_view(params: HHMMParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(start [2], trans [2, 2], emis [2, V])`` of the embedded HMM."""
    return (np.asarray(params.pi_low)[0, 0], np.asarray(params.A_low)[0, 0], np.asarray(params.emission)[0, 0])


__all__ = ["flat_spec", "flat_batch", "flat_params", "flat_view"]
