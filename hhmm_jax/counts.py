"""Sufficient statistics of the two-level chain: (expected) counts of every CPT entry, per group.

The E-steps (:mod:`hhmm_jax.estep`, :mod:`hhmm_jax.estep_pallas`) produce
:class:`Counts`; the estimators of :mod:`learning` normalise them into CPTs.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp



class Counts(NamedTuple):
    """(Expected) counts of every CPT entry, per group (a pytree of arrays).

    Attributes:
      pi_up: ``[G, 2]`` upper state at a model's first active action.
      A_up: ``[G, 2, 2]`` upper transitions ``u -> u'`` between active actions.
      pi_low: ``[G, 2, 2]`` ``(u, z)`` at the first step of an active action.
      A_low: ``[G, 2, 2, 2]`` ``(u, z, z')`` inside an action.
      emission: ``[G, C, 2, V]`` ``(channel, z, symbol)`` on active steps with an observed symbol.
    """

    pi_up: Any
    A_up: Any
    pi_low: Any
    A_low: Any
    emission: Any


def pool_by_group(per_model: Counts, model_group: jax.Array, model_mask: jax.Array, n_groups: int) -> Counts:
    """Sum per-model statistics ``[B, M, ...]`` into groups ``[G, ...]`` (segment sums over ``model_group``)."""
    ids = jnp.where(model_mask, model_group, n_groups).reshape(-1)       # padded models -> dropped segment

    def seg(x):
        flat = x.reshape((-1,) + x.shape[2:])
        return jax.ops.segment_sum(flat, ids, num_segments=n_groups + 1)[:n_groups]

    return Counts(*(seg(x) for x in per_model))


__all__ = ["Counts", "pool_by_group"]
