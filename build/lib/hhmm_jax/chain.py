"""The flattened two-level chain: per-model parameters and its structured operators.

Each failure model is one 4-state chain over ``s = (u, z)`` (state index
``2 u + z``, held as a ``[..., 2, 2]`` array indexed ``[u, z]``) whose
transition into step ``t`` depends on the step's kind:

- passive step: identity (the last state's interval is extended);
- first step of the model's first active action ("start"): ``pi_up[u'] pi_low[u', z']``,
  independent of the previous state;
- first step of a later active action ("boundary"): ``A_up[u, u'] pi_low[u', z']``;
- any other active step: ``A_low[u, z, z']`` (block diagonal, ``u`` kept).

Nothing here builds a ``[4, 4]`` matrix: the operators below apply these
structured transitions with a few broadcasts, which XLA fuses.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hhmm_jax.params import HHMMParams


class ModelParams(NamedTuple):
    """Parameters gathered per model (leading axes ``[B, M]``).

    Attributes:
      pi_up: ``[B, M, 2]``; A_up: ``[B, M, 2, 2]``; pi_low: ``[B, M, 2, 2]``;
      A_low: ``[B, M, 2, 2, 2]``; emission: ``[B, M, C, 2, V]``.
    """

    pi_up: jax.Array
    A_up: jax.Array
    pi_low: jax.Array
    A_low: jax.Array
    emission: jax.Array


def gather_model_params(params: HHMMParams, model_group: jax.Array, dtype) -> ModelParams:
    """Each model's rows of the group table, cast to ``dtype``. ``model_group``: ``[B, M]``."""
    g = jnp.clip(model_group, 0, None)
    return ModelParams(*(jnp.asarray(getattr(params, k), dtype)[g]
                         for k in ("pi_up", "A_up", "pi_low", "A_low", "emission")))


def emission_likelihood(emission: jax.Array, symbols_t: jax.Array) -> jax.Array:
    """``P(y_t | z)`` per model: ``[B, M, 2]`` from ``emission [B, M, C, 2, V]`` and ``symbols_t [B, M, C]``.

    Channels are independent given ``z``; a missing symbol (``-1``) contributes 1.
    """
    V = emission.shape[-1]
    y = symbols_t.astype(jnp.int32)
    onehot = (y[..., None] == jnp.arange(V)).astype(emission.dtype)          # [B, M, C, V]
    per_channel = jnp.einsum("bmczv,bmcv->bmcz", emission, onehot)            # [B, M, C, 2]
    per_channel = jnp.where((y >= 0)[..., None], per_channel, 1.0)
    return jnp.prod(per_channel, axis=-2)


def absorbs_evidence(active: jax.Array, c: jax.Array) -> jax.Array:
    """Whether a step's evidence is absorbed (bool, ``c``'s shape): the model is active and the
    normaliser ``c`` is finite and at least the dtype's smallest normal number. Smaller normalisers
    count as zero (an impossible observation: the prediction is kept), as on backends that flush
    denormals (XLA's CPU backend); in float32 their reciprocal would overflow or be flushed itself.
    Shared by every filter and E-step path, references and kernels."""
    return active & (c >= jnp.finfo(c.dtype).tiny) & (c < jnp.inf)


def start_state(mp: ModelParams) -> jax.Array:
    """``P(u, z)`` at the first step of a model's first active action: ``[B, M, 2, 2]``."""
    return mp.pi_up[..., :, None] * mp.pi_low


def predict(alpha: jax.Array, mp: ModelParams, active: jax.Array, boundary: jax.Array,
            start: jax.Array) -> jax.Array:
    """Push a distribution ``alpha [B, M, 2, 2]`` through the transition into a step.

    ``active``, ``boundary``, ``start``: ``[B, M]`` bool (``start`` implies
    ``boundary`` implies ``active``).
    """
    lower = jnp.einsum("bmuz,bmuzw->bmuw", alpha, mp.A_low)
    p_u = alpha.sum(-1)
    upper = jnp.einsum("bmu,bmuv->bmv", p_u, mp.A_up)[..., :, None] * mp.pi_low
    out = jnp.where(active[..., None, None], lower, alpha)
    out = jnp.where(boundary[..., None, None], upper, out)
    return jnp.where(start[..., None, None], start_state(mp), out)


def pull_back(w: jax.Array, mp: ModelParams, active: jax.Array, boundary: jax.Array,
              start: jax.Array) -> jax.Array:
    """The transpose of :func:`predict`: ``beta_{t-1}[s] = sum_{s'} T_t[s, s'] w[s']``.

    ``w [B, M, 2, 2]`` is the weight of each state at step ``t``; returns the
    weight of each state at ``t - 1``.
    """
    lower = jnp.einsum("bmuzw,bmuw->bmuz", mp.A_low, w)
    per_u = (mp.pi_low * w).sum(-1)                                     # [B, M, 2] over u'
    upper = jnp.einsum("bmuv,bmv->bmu", mp.A_up, per_u)[..., None] * jnp.ones_like(w)
    restart = (mp.pi_up * per_u).sum(-1)[..., None, None] * jnp.ones_like(w)
    out = jnp.where(active[..., None, None], lower, w)
    out = jnp.where(boundary[..., None, None], upper, out)
    return jnp.where(start[..., None, None], restart, out)


def max_predict(delta: jax.Array, log_mp: ModelParams, active: jax.Array, boundary: jax.Array,
                start: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Max-product version of :func:`predict` in log space.

    Args:
      delta: ``[B, M, 2, 2]`` best log-score of each state at ``t - 1``.
      log_mp: log-parameters.
    Returns:
      ``(delta_pred [B, M, 2, 2], backpointer [B, M, 2, 2])``: the best score
      of reaching each state at ``t``, and the flat index ``2 u + z`` of its
      best predecessor.
    """
    # inside an action: u kept, z -> z'
    cand = delta[..., :, :, None] + log_mp.A_low                         # [B, M, u, z, z']
    low_val = cand.max(-2)
    low_bp = 2 * jnp.arange(2)[:, None] + cand.argmax(-2)               # [u, z']
    # at a boundary: best (u, z) for each u'
    best_z = delta.argmax(-1)                                            # [B, M, u]
    best_over_z = delta.max(-1)                                          # [B, M, u]
    cand_u = best_over_z[..., :, None] + log_mp.A_up                     # [B, M, u, u']
    arg_u = cand_u.argmax(-2)                                            # [B, M, u']
    up_val = cand_u.max(-2)[..., :, None] + log_mp.pi_low                # [B, M, u', z']
    up_prev = 2 * arg_u + jnp.take_along_axis(best_z, arg_u, axis=-1)    # [B, M, u']
    up_bp = jnp.broadcast_to(up_prev[..., :, None], delta.shape)
    start_val = log_mp.pi_up[..., :, None] + log_mp.pi_low
    ident_bp = jnp.broadcast_to(jnp.arange(4).reshape(2, 2), delta.shape)
    a, b, s = active[..., None, None], boundary[..., None, None], start[..., None, None]
    val = jnp.where(s, start_val, jnp.where(b, up_val, jnp.where(a, low_val, delta)))
    bp = jnp.where(s, ident_bp, jnp.where(b, up_bp, jnp.where(a, low_bp, ident_bp)))
    return val, bp.astype(jnp.int8)


def log_params(mp: ModelParams) -> ModelParams:
    """Elementwise log (structural zeros become ``-inf``)."""
    with jax.numpy_dtype_promotion("standard"):
        return ModelParams(*(jnp.log(x) for x in mp))
