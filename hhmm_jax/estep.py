"""The E-step: forward-backward with expected counts accumulated in the backward carry.

Same recursions as :func:`hhmm_jax.inference.forward_scan` /
:func:`~hhmm_jax.inference.backward_scan` (the per-u-block beliefs and
messages of :mod:`hhmm_jax.chain`: :func:`~hhmm_jax.chain.filter_step`
forward, :func:`~hhmm_jax.chain.smooth_step` backward; passive steps are the
identity, the first boundary restarts from ``pi_up x pi_low``, later
boundaries apply ``A_up`` then ``pi_low``, other active steps ``A_low``), but
laid out *state-major*: every per-model array is ``[..., N]`` with the
``N = B M`` chains last, so each step is a handful of fused elementwise loops
over ``N``. The emission evidence of all steps (log domain, scaled to a
maximum of 1 over ``z``) is computed once before the scans.

Expected counts at step ``t`` (:func:`transition_counts`; ``gamma``, ``w`` and
``P(u_t | y)`` from :class:`~hhmm_jax.chain.Posterior`, ``b_{t-1}``, ``p_{t-1}``
the filtered blocks and ``P(u)`` at ``t - 1``):

- ``A_low[u, z, z'] += b_{t-1}[u, z] A_low[u, z, z'] w_t[u, z']`` on active non-boundary steps;
- ``A_up[u, u'] += P(u_t = u' | y) p_{t-1}[u] A_up[u, u'] / sum_u p_{t-1}[u] A_up[u, u']`` at later boundaries;
- ``pi_low[u, z] += gamma_t[u, z]`` at boundaries; ``pi_up[u] += sum_z gamma_t[u, z]`` at the first one;
- ``emission[c, z, y] += sum_u gamma_t[u, z]`` on active steps where ``y_t[c]`` is observed.

Each is a product of normalised quantities, so no count underflows while ``u``
stays fixed over a long action. ``ev [T, B, M, 2, 2]`` is an optional extra
evidence factor (clamped labels).

:func:`choose_engine` picks this E-step (``engine="xla"``) or the Pallas kernel
of :mod:`hhmm_jax.estep_pallas` (``engine="pallas"``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (Belief, belief_from, chain_rows, end_future, filter_step, gather_model_params, kahan_add,
                            predict, safe_log, smooth_step, start_belief)
from hhmm_jax.counts import Counts, pool_by_group
from hhmm_jax.fast import check_engine
from hhmm_jax.lanes import MAX_K_BITS, pallas_applicable, row_layout
from hhmm_jax.params import HHMMParams
from hhmm_jax.traces import Labels


def _sm(x, N):
    """``[B, M, ...]`` -> ``[..., N]``."""
    return jnp.moveaxis(x.reshape((N,) + x.shape[2:]), 0, -1)


def _inputs(params: HHMMParams, batch: PlanBatch, dtype):
    """``(rows, lik [T, 2, N], shift [T, N], act, bnd, st [T, N], y [T, N, C])`` of a batch, state-major:
    ``lik``/``shift`` are :func:`hhmm_jax.chain.emission_evidence` of every step at once, ``st`` the
    first boundaries (``start`` of :func:`hhmm_jax.lanes.lane_masks`)."""
    B, T, K, M, C = batch.shape
    N = B * M
    mp = gather_model_params(params, batch.model_group, dtype)
    V = mp.emission.shape[-1]
    rows = chain_rows(*(_sm(x, N) for x in mp[:4]), None)
    log_em = safe_log(mp.emission.reshape(N, C, 2, V))
    y = jnp.moveaxis(batch.symbols, 1, 0).reshape(T, N, C).astype(jnp.int32)        # [T, N, C]
    # gather log P(y | z) per channel: flat index into log_em [N, C, 2, V]
    base = ((jnp.arange(N)[:, None] * C + jnp.arange(C)[None, :]) * 2)[None, :, :, None]   # [1, N, C, 1]
    idx = (base + jnp.arange(2)) * V + jnp.clip(y, 0)[..., None]                     # [T, N, C, 2]
    per_c = jnp.take(log_em.reshape(-1), idx, mode="clip")
    le = jnp.moveaxis(jnp.where((y >= 0)[..., None], per_c, 0.0).sum(2), -1, 1)     # [T, 2, N]
    shift = le.max(1)
    lik = jnp.exp(le - jnp.where(shift > -jnp.inf, shift, 0.0)[:, None])           # max over z is 1
    tm = lambda x: jnp.moveaxis(x, 1, 0).reshape(T, N)
    act, bnd = tm(batch.active), tm(batch.boundary)
    st = bnd & ~(jnp.cumsum(bnd, axis=0) > bnd)
    return rows, lik, shift, act, bnd, st, y


def _evidence(lik_t, ev_t):
    """``e[u][z]``: the step's emission ratio ``lik_t [2, n]`` times the clamp factor ``ev_t [2, 2, n]`` (or None)."""
    if ev_t is None:
        return ((lik_t[0], lik_t[1]), (lik_t[0], lik_t[1]))
    return tuple(tuple(lik_t[z] * ev_t[u, z] for z in range(2)) for u in range(2))


def forward(rows, lik, shift, act, bnd, st, ev, dtype):
    """Forward pass. Returns ``(blocks, log_odds, ok, ll)``: the filtered blocks ``b[u][z]`` and log-odds
    of every step (``[T, n]`` arrays), ``ok [T, n]`` (evidence absorbed) and the log-likelihood ``[n]``."""
    n = lik.shape[-1]

    def step(carry, xs):
        bel, ll, comp = carry
        lik_t, shift_t, act_t, bnd_t, st_t = xs[:5]
        e = _evidence(lik_t, xs[5] if ev is not None else None)
        bel, inc, ok = filter_step(bel, rows, e, shift_t, act_t, bnd_t, st_t)
        ll, comp = kahan_add(ll, comp, inc)
        return (bel, ll, comp), (bel.b, bel.d, ok)

    zeros = jnp.zeros((n,), dtype)
    xs = (lik, shift, act, bnd, st) + (() if ev is None else (ev,))
    (_, ll, _), (blocks, d, ok) = jax.lax.scan(step, (start_belief(rows), zeros, zeros), xs)
    return blocks, d, ok, ll


def transition_counts(post, prev: Belief, p_hat, rows, bnd, start, m) -> tuple:
    """The 18 transition statistics of one step (``pi_up[u]``, ``A_up[u][v]``, ``pi_low[u][z]``,
    ``A_low[u][z][w]``, row-major) from its :class:`~hhmm_jax.chain.Posterior`, the belief ``prev``
    at ``t - 1`` and the prediction's ``P(u)`` pair ``p_hat``; 0 where ``m`` is False. Shared by the
    XLA and Pallas E-steps (module docstring)."""
    tiny = jnp.finfo(prev.d.dtype).tiny
    g = post.gamma
    add = lambda mask, x: jnp.where(mask, x, 0.0)
    later = m & bnd & jnp.logical_not(start)
    inside = m & jnp.logical_not(bnd)
    out = [add(m & start, g[u][0] + g[u][1]) for u in range(2)]
    for u in range(2):
        # the lighter branch is where a boundary's whole mass comes from when the heavier cannot reach v
        lighter = prev.d >= 0 if u == 0 else prev.d < 0
        for v in range(2):
            reach = p_hat[v] >= tiny
            cond = jnp.where(reach, prev.p[u] * rows.A_up[u][v] / jnp.where(reach, p_hat[v], 1.0),
                             jnp.where(lighter, 1.0, 0.0))
            out.append(add(later, post.p_u[v] * cond))
    out += [add(m & bnd, g[u][z]) for u in range(2) for z in range(2)]
    out += [add(inside, prev.b[u][z] * rows.A_low[u][z][w] * post.w[u][w])
            for u in range(2) for z in range(2) for w in range(2)]
    return tuple(out)


CHUNK_CHAINS = 256
"""Chains per chunk of the E-step on the CPU (a chunk's forward messages stay in cache); 0 = no chunking.

On a GPU small chunks would serialise the work; see :data:`GPU_CHUNK_CHAINS`."""

GPU_CHUNK_CHAINS = 1 << 17
"""Chains per chunk on an accelerator: large enough to fill the device, small enough that a chunk's
forward messages (blocks and log-odds, ``[T, 5, chunk]`` floats) fit in its memory."""


TRANSITION_BLOCKS = row_layout(0, 0).params[:4]
"""The rows of the 18 transition statistics (the transition rows of :func:`hhmm_jax.lanes.row_layout`)."""
N_TRANSITION = TRANSITION_BLOCKS[-1].stop


def transition_fields(x) -> tuple:
    """``(pi_up [..., 2], A_up, pi_low [..., 2, 2], A_low [..., 2, 2, 2])`` from the 18 statistics of
    :func:`transition_counts` on the last axis of ``x``."""
    return tuple(b.take(x) for b in TRANSITION_BLOCKS)


def _chain_pass(rows, lik, shift, act, bnd, st, ev_t, mask, dtype):
    """Forward-backward over ``n`` chains (last axis): ``(counts (18 arrays [n]), gz [T, 2, n], ll [n])``."""
    blocks, d, ok, ll = forward(rows, lik, shift, act, bnd, st, ev_t, dtype)
    good = mask & jnp.isfinite(ll)
    first = start_belief(rows)
    shifted = lambda f, x: jnp.concatenate([jnp.broadcast_to(f, x.shape[1:])[None], x[:-1]])
    prev_b = jax.tree_util.tree_map(shifted, first.b, blocks)
    prev_d = shifted(first.d, d)

    def step(carry, xs):
        fut, acc = carry
        b_prev, d_prev, lik_t, shift_t, act_t, bnd_t, st_t, ok_t = xs[:8]
        prev = belief_from(b_prev, d_prev)
        pred, p_hat = predict(prev, rows, act_t, bnd_t, st_t)
        post, fut = smooth_step(fut, pred, _evidence(lik_t, xs[8] if ev_t is not None else None), ok_t, rows,
                                act_t, bnd_t, st_t)
        m = ok_t & good
        acc = tuple(a + x for a, x in zip(acc, transition_counts(post, prev, p_hat, rows, bnd_t, st_t, m)))
        gz = jnp.stack([jnp.where(m, post.gamma[0][z] + post.gamma[1][z], 0.0) for z in range(2)])
        return (fut, acc), gz                                                        # [z, n]

    zeros = jnp.zeros_like(ll)
    xs = (prev_b, prev_d, lik, shift, act, bnd, st, ok) + (() if ev_t is None else (ev_t,))
    (_, acc), gz = jax.lax.scan(step, (end_future(zeros), (zeros,) * N_TRANSITION), xs, reverse=True)
    return acc, gz, ll


def _chunked(fn, chunk: int, N: int, args, dtype):
    """Run ``fn`` over chunks of the chain axis (the last axis of every array in ``args``) and reassemble.

    Chains are padded to a multiple of ``chunk`` with masked copies of the last chain. (The scans of
    :mod:`hhmm_jax.lanes` chunk *plans* by a divisor of ``B``, :func:`~hhmm_jax.lanes.over_plan_chunks`;
    here the ``N = B M`` chains of the state-major layout are chunked, so a chunk may split a plan's
    models and needs padding.)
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

    *data, mask = args
    xs = (*jax.tree_util.tree_map(split, tuple(data)), split(mask, is_mask=True))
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
    rows, lik, shift, act, bnd, st, y = _inputs(params, batch, dtype)
    ev_t = _evidence_state_major(ev, T, N)
    mask = batch.model_mask.reshape(N)
    chunk = CHUNK_CHAINS if jax.default_backend() == "cpu" else GPU_CHUNK_CHAINS
    acc, gz, ll = _chunked(_chain_pass, chunk, N, (rows, lik, shift, act, bnd, st, ev_t, mask), dtype)
    per_model = Counts(*transition_fields(jnp.stack(acc, -1).reshape(B, M, N_TRANSITION)), jnp.zeros((B, M, C, 2, 1), dtype))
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
    rows, lik, shift, act, bnd, st, _ = _inputs(params, batch, dtype)
    ev_t = _evidence_state_major(ev, T, N)
    _, _, _, ll = forward(rows, lik, shift, act, bnd, st, ev_t, dtype)
    return jnp.where(batch.model_mask.reshape(N), ll, 0.0).sum()


def choose_engine(batch: PlanBatch, labels: Labels | None, dtype, engine: str = "auto",
                  interpret: bool = False) -> tuple[str, str]:
    """The E-step that will run: ``("xla" | "pallas", reason)``; ``engine`` as :data:`hhmm_jax.fast.ENGINES`.

    ``"pallas"`` needs float32, no labels (the kernel has no evidence input) and ``K <= 31``, and a
    GPU unless ``interpret``; ``"auto"`` falls back to ``"xla"`` where it does not apply, an
    explicit ``"pallas"`` raises a ``ValueError`` saying why.
    """
    check_engine(engine, interpret)
    if engine == "xla":
        return "xla", "asked for"
    if labels is not None:
        why = "labels clamp the evidence (the kernel has no evidence input)"
    elif jnp.dtype(dtype) != jnp.float32:
        why = f"dtype {jnp.dtype(dtype)}: the kernel is float32"
    elif batch.shape[2] > MAX_K_BITS:
        why = f"K={batch.shape[2]} > {MAX_K_BITS} (related-action bit mask)"
    elif interpret and engine == "pallas":
        return "pallas", "asked for (interpret mode)"
    else:
        ok, why = pallas_applicable(batch)
        if ok:
            return "pallas", "GPU" if engine == "auto" else "asked for"
    if engine == "auto":
        return "xla", why
    raise ValueError(f"engine={engine!r} does not apply: {why}; use engine='auto' or 'xla'")


__all__ = ["e_step", "forward", "log_likelihood", "transition_counts", "transition_fields", "choose_engine"]
