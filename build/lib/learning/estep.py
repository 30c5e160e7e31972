"""The E-step: forward-backward with expected counts accumulated in the backward carry.

Same recursions as :func:`hhmm_jax.inference.forward_scan` /
:func:`~hhmm_jax.inference.backward_scan` (normalised ``alpha_t``, scaled
``beta_t`` with ``sum alpha_t beta_t = 1``; passive steps are the identity,
the first boundary restarts from ``pi_up x pi_low``, later boundaries apply
``A_up`` then ``pi_low``, other active steps ``A_low``), but laid out
*state-major*: every per-model array is ``[..., N]`` with the ``N = B M``
chains last and the tiny state axes first, so each step is a handful of
fused elementwise loops over ``N`` (no batched 2x2 matrix products). The
emission likelihoods of all steps are computed once before the scans.

Expected counts (``w_t = beta_t lik_t ev_t / c_t``):

- ``A_low[u, z, z'] += alpha_{t-1}[u, z] A_low[u, z, z'] w_t[u, z']`` on active non-boundary steps;
- ``A_up[u, u'] += (sum_z alpha_{t-1}[u, z]) A_up[u, u'] sum_z' pi_low[u', z'] w_t[u', z']`` at later boundaries;
- ``pi_low[u, z] += gamma_t[u, z]`` at boundaries; ``pi_up[u] += sum_z gamma_t[u, z]`` at the first one;
- ``emission[c, z, y] += sum_u gamma_t[u, z]`` on active steps where ``y_t[c]`` is observed.

``ev [T, B, M, 2, 2]`` is an optional extra evidence factor (clamped labels).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import absorbs_evidence, gather_model_params
from hhmm_jax.params import HHMMParams
from learning.stats import Counts, pool_by_group


def _s2(x, axis):
    """Sum over a size-2 axis as one add of two slices (XLA CPU fuses this; a reduce it does not)."""
    return jax.lax.index_in_dim(x, 0, axis, False) + jax.lax.index_in_dim(x, 1, axis, False)


def _sm(x, N):
    """``[B, M, ...]`` -> ``[..., N]``."""
    return jnp.moveaxis(x.reshape((N,) + x.shape[2:]), 0, -1)


def _inputs(params: HHMMParams, batch: PlanBatch, dtype):
    B, T, K, M, C = batch.shape
    N = B * M
    mp = gather_model_params(params, batch.model_group, dtype)
    V = mp.emission.shape[-1]
    pi_up, A_up, pi_low, A_low = (_sm(x, N) for x in mp[:4])
    em = mp.emission.reshape(N, C, 2, V)
    y = jnp.moveaxis(batch.symbols, 1, 0).reshape(T, N, C).astype(jnp.int32)        # [T, N, C]
    # gather P(y | z) per channel: flat index into em [N, C, 2, V]
    base = ((jnp.arange(N)[:, None] * C + jnp.arange(C)[None, :]) * 2)[None, :, :, None]   # [1, N, C, 1]
    idx = (base + jnp.arange(2)) * V + jnp.clip(y, 0)[..., None]                     # [T, N, C, 2]
    per_c = jnp.take(em.reshape(-1), idx, mode="clip")
    per_c = jnp.where((y >= 0)[..., None], per_c, 1.0)
    lik = jnp.moveaxis(per_c.prod(2), -1, 1)                                         # [T, 2, N]
    tm = lambda x: jnp.moveaxis(x, 1, 0).reshape(T, N)
    act, bnd = tm(batch.active), tm(batch.boundary)
    st = bnd & ~(jnp.cumsum(bnd, axis=0) > bnd)
    return (pi_up, A_up, pi_low, A_low), lik, act, bnd, st, y


def _predict(alpha, P, act, bnd, st):
    pi_up, A_up, pi_low, A_low = P
    lower = _s2(alpha[:, :, None, :] * A_low, 1)                                    # [u, z', N]
    up = _s2(_s2(alpha, 1)[:, None, :] * A_up, 0)                                    # [u', N]
    upper = up[:, None, :] * pi_low
    start = pi_up[:, None, :] * pi_low
    return jnp.where(st, start, jnp.where(bnd, upper, jnp.where(act, lower, alpha)))


def forward(P, lik, act, bnd, st, ev, dtype):
    """Normalised forward pass. Returns ``(alphas [T, 2, 2, N], c [T, N], ok [T, N], ll [N])``."""
    pi_up, A_up, pi_low, A_low = P
    N = lik.shape[-1]

    def step(carry, xs):
        alpha, ll = carry
        if ev is None:
            lik_t, act_t, bnd_t, st_t = xs
            e = lik_t[None]
        else:
            lik_t, act_t, bnd_t, st_t, ev_t = xs
            e = lik_t[None] * ev_t
        pred = _predict(alpha, P, act_t, bnd_t, st_t)
        joint = pred * e
        c = _s2(_s2(joint, 0), 0)
        ok = absorbs_evidence(act_t, c)
        cs = jnp.where(ok, c, 1.0)
        new = jnp.where(ok, joint / cs, pred)
        ll = ll + jnp.where(ok, jnp.log(cs), jnp.where(act_t, -jnp.inf, 0.0))
        return (new, ll), (new, cs, ok)

    init = (pi_up[:, None, :] * pi_low, jnp.zeros((N,), dtype))
    xs = (lik, act, bnd, st) + (() if ev is None else (ev,))
    (_, ll), (alphas, c, ok) = jax.lax.scan(step, init, xs)
    return alphas, c, ok, ll


CHUNK_CHAINS = 256
"""Chains per chunk of the E-step on the CPU (a chunk's forward messages stay in cache); 0 = no chunking.

On a GPU small chunks would serialise the work; see :data:`GPU_CHUNK_CHAINS`."""

GPU_CHUNK_CHAINS = 1 << 17
"""Chains per chunk on an accelerator: large enough to fill the device, small enough that a chunk's
forward messages (``[T, 2, 2, chunk]``, 512 MiB at T = 256 in float32) fit. Without chunks the
E-step over 1e6 plans x 8 models at T = 256 asked for a 61 GiB buffer and ran out of memory on an
H200. (Chosen, not yet measured on a GPU.)"""


def _chain_pass(P, lik, act, bnd, st, ev_t, mask, dtype):
    """Forward-backward over ``n`` chains (last axis): ``(counts [..., n], gz [T, 2, n], ll [n])``."""
    pi_up, A_up, pi_low, A_low = P
    N = lik.shape[-1]
    alphas, c, ok, ll = forward(P, lik, act, bnd, st, ev_t, dtype)
    good = mask & jnp.isfinite(ll)
    alpha_prev = jnp.concatenate([(pi_up[:, None, :] * pi_low)[None], alphas[:-1]], axis=0)

    def step(carry, xs):
        beta, acc = carry
        if ev_t is None:
            lik_t, act_t, bnd_t, st_t, c_t, ok_t, a_t, ap_t = xs
            e = lik_t[None]
        else:
            lik_t, act_t, bnd_t, st_t, c_t, ok_t, a_t, ap_t, evt = xs
            e = lik_t[None] * evt
        w = jnp.where(ok_t, beta * e / c_t, beta)
        gamma = a_t * beta
        m = ok_t & good
        xi_low = ap_t[:, :, None, :] * A_low * w[:, None, :, :]                      # [u, z, z', N]
        per_u = _s2(pi_low * w, 1)                                                  # [u', N]
        xi_up = _s2(ap_t, 1)[:, None, :] * A_up * per_u[None]                          # [u, u', N]
        acc = Counts(
            pi_up=acc.pi_up + jnp.where(m & st_t, _s2(gamma, 1), 0.0),
            A_up=acc.A_up + jnp.where(m & bnd_t & ~st_t, xi_up, 0.0),
            pi_low=acc.pi_low + jnp.where(m & bnd_t, gamma, 0.0),
            A_low=acc.A_low + jnp.where(m & ~bnd_t, xi_low, 0.0),
            emission=acc.emission)
        lower_b = _s2(A_low * w[:, None, :, :], 2)                                  # [u, z, N]
        upper_b = _s2(A_up * per_u[None], 1)[:, None, :]                            # [u, 1, N]
        restart = _s2(pi_up * per_u, 0)                                             # [N]
        beta_prev = jnp.where(st_t, restart, jnp.where(bnd_t, upper_b, jnp.where(act_t, lower_b, w)))
        return (beta_prev, acc), jnp.where(m, _s2(gamma, 0), 0.0)                     # [z, N]

    zeros = Counts(jnp.zeros((2, N), dtype), jnp.zeros((2, 2, N), dtype), jnp.zeros((2, 2, N), dtype),
                   jnp.zeros((2, 2, 2, N), dtype), None)
    xs = (lik, act, bnd, st, c, ok, alphas, alpha_prev) + (() if ev_t is None else (ev_t,))
    (_, acc), gz = jax.lax.scan(step, (jnp.ones((2, 2, N), dtype), zeros), xs, reverse=True)
    return acc, gz, ll


def _chunked(fn, chunk: int, N: int, args, dtype):
    """Run ``fn`` over chunks of the chain axis (the last axis of every array in ``args``) and reassemble.

    Chains are padded to a multiple of ``chunk`` with masked copies of the last chain.
    """
    if chunk <= 0 or N <= chunk:
        return fn(*args, dtype)
    n_chunks = -(-N // chunk)
    pad = n_chunks * chunk - N

    def split(x, is_mask=False):
        if x is None:
            return None
        if pad:
            widths = [(0, 0)] * (x.ndim - 1) + [(0, pad)]
            x = jnp.pad(x, widths, mode="constant" if is_mask else "edge")
        return jnp.moveaxis(x.reshape(x.shape[:-1] + (n_chunks, chunk)), -2, 0)

    P, lik, act, bnd, st, ev_t, mask = args
    xs = (tuple(split(p) for p in P), split(lik), split(act), split(bnd), split(st), split(ev_t),
          split(mask, is_mask=True))
    out = jax.lax.map(lambda a: fn(*a, dtype), xs)

    def join(x):
        x = jnp.moveaxis(x, 0, -2)
        return x.reshape(x.shape[:-2] + (n_chunks * chunk,))[..., :N]

    return jax.tree_util.tree_map(join, out)


def _evidence_state_major(ev, T: int, N: int):
    """``ev [B, T, M, 2, 2]`` (or None) -> ``[T, 2, 2, N]``, the layout of the scans."""
    return None if ev is None else jnp.moveaxis(jnp.moveaxis(ev, 1, 0).reshape(T, N, 2, 2), 1, -1)


def e_step(params: HHMMParams, batch: PlanBatch, ev, n_groups: int, dtype):
    """Expected :class:`Counts` ``[G, ...]`` and the log-likelihood ``[]`` of the batch (jit-able).

    ``ev``: None or ``[B, T, M, 2, 2]`` evidence factor. Models whose
    log-likelihood is ``-inf`` contribute no counts.
    """
    B, T, K, M, C = batch.shape
    N = B * M
    P, lik, act, bnd, st, y = _inputs(params, batch, dtype)
    ev_t = _evidence_state_major(ev, T, N)
    mask = batch.model_mask.reshape(N)
    chunk = CHUNK_CHAINS if jax.default_backend() == "cpu" else GPU_CHUNK_CHAINS
    acc, gz, ll = _chunked(_chain_pass, chunk, N, (P, lik, act, bnd, st, ev_t, mask), dtype)
    per_model = Counts(*(jnp.moveaxis(x, -1, 0).reshape((B, M) + x.shape[:-1]) for x in acc[:4]),
                       jnp.zeros((B, M, C, 2, 1), dtype))
    counts = pool_by_group(per_model, batch.model_group, batch.model_mask, n_groups)
    # emission counts pooled straight into groups by one matrix product over (t, n)
    V = params.emission.shape[-1]
    gid = jnp.where(mask, batch.model_group.reshape(N), n_groups)
    g1h = (gid[:, None] == jnp.arange(n_groups)).astype(dtype)                       # [N, G]
    lhs = (gz[:, :, :, None] * g1h[None, None]).transpose(1, 3, 0, 2).reshape(2 * n_groups, T * N)
    onehot = (y[..., None] == jnp.arange(V)).astype(dtype).reshape(T * N, C * V)     # -1 -> zero row
    em = (lhs @ onehot).reshape(2, n_groups, C, V).transpose(1, 2, 0, 3)             # [G, C, 2, V]
    counts = counts._replace(emission=em)
    return counts, jnp.where(mask, ll, 0.0).sum()


def log_likelihood(params: HHMMParams, batch: PlanBatch, ev, dtype) -> jax.Array:
    """``[]`` total log-likelihood (forward pass only; jit-able)."""
    B, T, K, M, C = batch.shape
    N = B * M
    P, lik, act, bnd, st, _ = _inputs(params, batch, dtype)
    ev_t = _evidence_state_major(ev, T, N)
    _, _, _, ll = forward(P, lik, act, bnd, st, ev_t, dtype)
    return jnp.where(batch.model_mask.reshape(N), ll, 0.0).sum()


__all__ = ["e_step", "forward", "log_likelihood"]
