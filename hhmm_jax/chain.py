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
structured transitions with a few broadcasts, which XLA fuses. The forward and
backward recursions (:func:`filter_step`, :func:`smooth_step`) hold each
belief per u-block with the log-odds of ``u`` beside it (see the section
"u-block beliefs" below); every filter, smoother and E-step path, reference or
kernel, runs these same functions.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from hhmm_jax.params import CPT_FIELDS, HHMMParams


class ModelParams(NamedTuple):
    """Parameters gathered per model (leading axes ``[B, M]``): the :data:`~hhmm_jax.params.CPT_FIELDS`
    rows of each model's group.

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
    return ModelParams(*(jnp.asarray(getattr(params, k), dtype)[g] for k in CPT_FIELDS))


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


# ---- u-block beliefs: the numerics every filter, smoother and E-step shares ----------------------
#
# The recursions below run on *nested pairs* of arrays of one common lane shape (``[B, M]`` models in
# the reference, ``[N]`` chains in the E-step, a kernel block ``[BB, M]``): ``b[u][z]`` is an array.
# A belief over ``(u, z)`` is held as ``P(z | u, y)`` per u-block (each block sums to one) and the
# log-odds ``d = log P(u = 1 | y) - log P(u = 0 | y)``. Inside an action ``u`` cannot change, so
# normalising the two blocks together lets the less likely block decay geometrically until it
# underflows, after which later evidence cannot bring it back (issue 15); per block, with the
# blocks' relative weight carried in ``d``, neither can. Emission likelihoods are combined over
# channels in the log domain and scaled so that their maximum over ``z`` is 1 (the scale goes to
# the log-likelihood), and log-likelihoods and Viterbi offsets are summed with compensation
# (:func:`kahan_add`), so that float32 stays accurate over long plans.


def safe_log(x):
    """``log x`` with ``-inf`` where ``x <= 0``, and finite gradients everywhere."""
    pos = x > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), -jnp.inf)


def kahan_add(total, comp, x):
    """Compensated summation: ``(total + x, new compensation)``. Start with ``comp = 0``; the
    compensation holds the rounding error of the sum so far (0 once the sum is infinite)."""
    y = x - comp
    t = total + y
    return t, jnp.where(jnp.abs(t) < jnp.inf, (t - total) - y, 0.0)


def divide(x):
    """``1 / x`` (the default reciprocal of the recursions; kernels may pass a faster one)."""
    return 1.0 / x


class ChainRows(NamedTuple):
    """One chain's parameters as nested index structures of lane arrays: ``A_up[u][v]`` is an array
    broadcasting to the lane shape (arrays with the state axes first, or nested tuples of arrays).

    Attributes:
      pi_up ``[u]``, A_up ``[u][v]``, pi_low ``[u][z]``, A_low ``[u][z][w]``: as in :class:`ModelParams`;
      log_A_up ``[u][v]``: ``log A_up`` (``-inf`` at structural zeros);
      start_odds: ``log pi_up[1] - log pi_up[0]``;
      log_emission ``[c][z][v]``: ``log`` of the emission CPTs.
    """

    pi_up: Any
    A_up: Any
    pi_low: Any
    A_low: Any
    log_A_up: Any
    start_odds: Any
    log_emission: Any


def chain_rows(pi_up, A_up, pi_low, A_low, emission) -> ChainRows:
    """:class:`ChainRows` from the five CPTs (each indexable by its state axes first)."""
    logs = lambda x: jax.tree_util.tree_map(safe_log, x)
    return ChainRows(pi_up, A_up, pi_low, A_low, logs(A_up), safe_log(pi_up[1]) - safe_log(pi_up[0]),
                     logs(emission))


def model_rows(mp: ModelParams) -> ChainRows:
    """:class:`ChainRows` of gathered per-model parameters (lane shape ``[B, M]``)."""
    lead = lambda x, k: jnp.moveaxis(x, tuple(range(2, 2 + k)), tuple(range(k)))
    return chain_rows(lead(mp.pi_up, 1), lead(mp.A_up, 2), lead(mp.pi_low, 2), lead(mp.A_low, 3),
                      lead(mp.emission, 3))


def emission_log_likelihood(log_emission, ys, V: int):
    """``(log P(y_t | z = 0), log P(y_t | z = 1))`` on lanes, summed over channels in the log domain.

    ``log_emission[c][z][v]``: lane arrays; ``ys``: the ``C`` channels' int symbol arrays (``-1``
    missing: log factor 0), each in ``[-1, V)`` (:func:`~hhmm_jax.inference.check_compatible` rejects
    larger ones), so the last symbol needs no comparison.
    """
    le = []
    for z in range(2):
        total = None
        for c, y in enumerate(ys):
            row = log_emission[c][z]
            x = row[V - 1]
            for v in range(V - 2, -1, -1):
                x = jnp.where(y == v, row[v], x)
            x = jnp.where(y < 0, 0.0, x)
            total = x if total is None else total + x
        le.append(total)
    return tuple(le)


def emission_evidence(log_emission, ys, V: int):
    """One step's emission evidence: ``((lik0, lik1), shift)`` with ``lik[z] = P(y_t | z) / max_z P(y_t | z)``
    (the larger is exactly 1) and ``shift = log max_z P(y_t | z)`` (``-inf``: impossible under both).

    Channels are combined in the log domain (:func:`emission_log_likelihood`) and only the ratio is
    exponentiated, so products below the smallest float do not read as impossible evidence.
    """
    le = emission_log_likelihood(log_emission, ys, V)
    shift = jnp.maximum(le[0], le[1])
    possible = shift > -jnp.inf
    l0, l1 = jnp.where(possible, le[0], 0.0), jnp.where(possible, le[1], 0.0)
    small = jnp.exp(-jnp.abs(l0 - l1))
    first = l0 >= l1
    return (jnp.where(first, 1.0, small), jnp.where(first, small, 1.0)), shift


def emission_pairs(lik):
    """The evidence factor ``e[u][z] = lik[z]`` of :func:`emission_evidence` as nested pairs."""
    return ((lik[0], lik[1]), (lik[0], lik[1]))


class Belief(NamedTuple):
    """A distribution over ``(u, z)`` held per u-block (lane arrays).

    Attributes:
      b: ``b[u][z] = P(z | u, ...)``, each block summing to one.
      d: log-odds ``log P(u = 1 | ...) - log P(u = 0 | ...)`` (``+-inf`` where one branch is impossible).
      dc: the rounding error of ``d``, summed with compensation over an action (:func:`kahan_add`).
      p: ``(P(u = 0), P(u = 1))`` from ``d``, each to full relative precision (:func:`odds_probs`).
      q: ``exp(-|d|)``, the smaller of the two branch weights relative to the larger.
    """

    b: Any
    d: Any
    dc: Any
    p: Any
    q: Any


def odds_probs(d, reciprocal=divide):
    """``((P(u = 0), P(u = 1)), q)`` from the log-odds ``d``: the larger probability is ``1 / (1 + q)``
    and the smaller ``q / (1 + q)`` with ``q = exp(-|d|)``, so both are accurate, neither exceeds 1,
    and each is one rounded quotient."""
    q = jnp.exp(-jnp.abs(d))
    big = reciprocal(1.0 + q)
    small = q * big
    one = d >= 0
    return (jnp.where(one, small, big), jnp.where(one, big, small)), q


def belief_from(b, d, dc=None, reciprocal=divide) -> Belief:
    """The :class:`Belief` of blocks ``b`` and log-odds ``d`` (compensation ``dc``, default 0)."""
    p, q = odds_probs(d, reciprocal)
    return Belief(b, d, jnp.zeros_like(d) if dc is None else dc, p, q)


def start_belief(rows: ChainRows) -> Belief:
    """``pi_up x pi_low``: the state at a model's first active step (and its report before it)."""
    return belief_from(tuple(tuple(rows.pi_low[u][z] for z in range(2)) for u in range(2)), rows.start_odds)


def mix_odds(d, q, mat, log_mat, transpose: bool = False):
    """Log-odds of a two-state weight vector ``x`` (log-odds ``d``, ``q = exp(-|d|)``) pushed through a
    2 x 2 matrix: ``x @ mat`` (``transpose=False``), or ``mat @ x``.

    With ``s`` the heavier state of ``x`` and ``o`` the other, target ``j`` gets the log weight
    ``max(log(m[s, j] + q m[o, j]), log m[o, j] - |d|)``: the first term to full precision while
    ``q`` is representable, the second when ``q`` underflows and ``m[s, j] = 0`` (e.g. faults that
    never heal), so a branch lighter than the smallest float is not lost at a boundary.
    """
    m = (lambda i, j: mat[j][i]) if transpose else (lambda i, j: mat[i][j])
    lm = (lambda i, j: log_mat[j][i]) if transpose else (lambda i, j: log_mat[i][j])
    one = d >= 0
    ad = jnp.abs(d)
    out = []
    for j in range(2):
        heavy = jnp.where(one, m(1, j), m(0, j))
        light = jnp.where(one, m(0, j), m(1, j))
        log_light = jnp.where(one, lm(0, j), lm(1, j))
        out.append(jnp.maximum(safe_log(heavy + q * light), log_light - ad))
    return out[1] - out[0]


def predict(bel: Belief, rows: ChainRows, act, bnd, start):
    """The prediction into a step: ``(Belief, p_hat)``.

    ``act``/``bnd``/``start``: the step's masks (``start`` implies ``bnd`` implies ``act``). Passive:
    unchanged; inside an action: ``A_low`` per block; boundary: ``u`` through ``A_up`` (log-odds by
    :func:`mix_odds`), ``z`` restarts from ``pi_low``; start: ``pi_up x pi_low``. ``p_hat``: the
    predicted ``P(u)`` pair in the linear domain (``p @ A_up`` at a boundary), for the normaliser.
    """
    b, d, dc, p, q = bel
    A = rows.A_low
    low = tuple(tuple(b[u][0] * A[u][0][w] + b[u][1] * A[u][1][w] for w in range(2)) for u in range(2))
    sel = lambda s, x, lo, keep: jnp.where(start, s, jnp.where(bnd, x, jnp.where(act, lo, keep)))
    b_hat = tuple(tuple(sel(rows.pi_low[u][z], rows.pi_low[u][z], low[u][z], b[u][z]) for z in range(2))
                  for u in range(2))
    d_bnd = mix_odds(d, q, rows.A_up, rows.log_A_up)
    p_bnd = tuple(p[0] * rows.A_up[0][v] + p[1] * rows.A_up[1][v] for v in range(2))
    d_hat = jnp.where(start, rows.start_odds, jnp.where(bnd, d_bnd, d))
    dc_hat = jnp.where(bnd, 0.0, dc)
    p_hat = tuple(sel(rows.pi_up[v], p_bnd[v], p[v], p[v]) for v in range(2))
    # p and q of the prediction are only needed where the belief is kept: absorb recomputes them from d
    return Belief(b_hat, d_hat, dc_hat, p_hat, q), p_hat


def block_normalisers(b, e):
    """``(j, c)``: ``j[u][z] = b[u][z] e[u][z]`` and the block sums ``c[u]``."""
    j = tuple(tuple(b[u][z] * e[u][z] for z in range(2)) for u in range(2))
    return j, tuple(j[u][0] + j[u][1] for u in range(2))


def evidence_ok(p_hat, c, shift, act):
    """``(ok, total)``: whether a step's evidence is absorbed (:func:`absorbs_evidence` of the normaliser
    ``total = sum_u p_hat[u] c[u]``, and the emission is possible), and ``total``."""
    total = p_hat[0] * c[0] + p_hat[1] * c[1]
    return absorbs_evidence(act & (shift > -jnp.inf), total), total


def absorb(pred: Belief, p_hat, e, shift, act, reciprocal=divide):
    """Condition the prediction on a step's evidence: ``(Belief, log_increment, ok)``.

    ``e[u][z]``: evidence factor (at most 1; :func:`emission_pairs`, times clamped labels in EM),
    ``shift``: the log scale taken out of it. Each block is normalised by its own sum ``c[u]``; the
    log-odds move by ``log(c[1] / c[0])`` (a block whose sum is below the smallest normal number is
    impossible: ``d = +-inf``). ``log_increment``: ``log P(y_t | y_<t)`` (``-inf`` for impossible
    evidence on an active step, where the prediction is kept; 0 on passive steps).
    """
    j, c = block_normalisers(pred.b, e)
    ok, total = evidence_ok(p_hat, c, shift, act)
    lr, live, inv = _block_ratio(c[0], c[1], reciprocal)
    b = tuple(tuple(jnp.where(ok & live[u], j[u][z] * inv[u], pred.b[u][z]) for z in range(2)) for u in range(2))
    moved, mc = kahan_add(pred.d, pred.dc, lr)
    new = belief_from(b, jnp.where(ok, moved, pred.d), jnp.where(ok, mc, pred.dc), reciprocal)
    inc = jnp.where(ok, shift + jnp.log(jnp.where(ok, total, 1.0)), jnp.where(act, -jnp.inf, 0.0))
    return new, inc, ok


def filter_step(bel: Belief, rows: ChainRows, e, shift, act, bnd, start, reciprocal=divide):
    """:func:`predict` then :func:`absorb`: ``(Belief, log_increment, ok)``."""
    pred, p_hat = predict(bel, rows, act, bnd, start)
    return absorb(pred, p_hat, e, shift, act, reciprocal)


def marginals(bel: Belief):
    """``(P(u = 1), P(z = 1))`` of a belief, each in ``[0, 1]``."""
    p_low = bel.p[0] * bel.b[0][1] + bel.p[1] * bel.b[1][1]
    return bel.p[1], jnp.minimum(p_low, 1.0)


class Future(NamedTuple):
    """The scaled backward message ``beta_t[u][z] = P(y_>t | u, z)`` per u-block (lane arrays):
    ``beta_t[u][z] ~ exp(h(u)) v[u][z]``.

    Attributes:
      v: ``v[u][z]``, each block scaled on its own.
      h: ``h(1) - h(0)``, the log-odds of the future evidence between the blocks.
      hc: the rounding error of ``h``, summed with compensation over an action.
    """

    v: Any
    h: Any
    hc: Any


def end_future(like) -> Future:
    """The message after the last step: 1 everywhere (``like``: an array of the lane shape and dtype)."""
    one = jnp.ones_like(like)
    return Future(((one, one), (one, one)), jnp.zeros_like(like), jnp.zeros_like(like))


class Posterior(NamedTuple):
    """Smoothed quantities of one step ``t`` (lane arrays).

    Attributes:
      p_u: ``(P(u_t = 0 | y), P(u_t = 1 | y))``.
      gamma: ``gamma[u][z] = P(u_t = u, z_t = z | y)``.
      w: ``w[u][z]``, with ``gamma = b_hat * w`` and ``xi[u][z][z'] = b_{t-1}[u][z] A_low[u][z][z'] w[u][z']``
        the smoothed lower transition into ``t`` inside an action.
    """

    p_u: Any
    gamma: Any
    w: Any


def smooth_step(fut: Future, pred: Belief, e, ok, rows: ChainRows, act, bnd, start, reciprocal=divide):
    """One step ``t`` of the backward pass: ``(Posterior at t, Future at t - 1)``.

    ``pred``: the filter's prediction into ``t`` (:func:`predict` of the belief at ``t - 1``); ``e``
    and ``ok`` as in :func:`absorb` (evidence not absorbed counts as 1). The posterior of ``u`` is
    ``sigmoid(d_hat + h + log(N[1] / N[0]))`` with ``N[u] = sum_z b_hat[u][z] e[u][z] v[u][z]``.
    """
    ee = tuple(tuple(jnp.where(ok, e[u][z], 1.0) * fut.v[u][z] for z in range(2)) for u in range(2))
    _, n = block_normalisers(pred.b, ee)
    lr, live, inv = _block_ratio(n[0], n[1], reciprocal)
    # past and future log-odds, each with its compensation (they may nearly cancel)
    total = (pred.d + fut.h) - jnp.where(jnp.abs(pred.d) < jnp.inf, pred.dc, 0.0) \
        - jnp.where(jnp.abs(fut.h) < jnp.inf, fut.hc, 0.0)
    dd = total + lr
    dd = jnp.where(live[0] | live[1], dd, pred.d)
    dd = jnp.where(dd == dd, dd, pred.d)          # opposite infinities (no possible path): keep the filter's
    p_u, _ = odds_probs(dd, reciprocal)
    s = tuple(jnp.where(live[u], p_u[u] * inv[u], 0.0) for u in range(2))
    w = tuple(tuple(s[u] * ee[u][z] for z in range(2)) for u in range(2))
    gamma = tuple(tuple(pred.b[u][z] * w[u][z] for z in range(2)) for u in range(2))
    return Posterior(p_u, gamma, w), pull_back(fut, ee, rows, act, bnd, start, reciprocal)


def _log_ratio(x0, x1, live0, live1, inv0):
    """``log(x1 / x0)`` of two block sums, ``inv0 = 1 / x0``; ``+inf`` where only ``x1`` is live (at least
    the smallest normal number: a smaller block sum counts as 0), ``-inf`` where only ``x0`` is, 0 where
    neither."""
    both = live0 & live1
    r = safe_log(jnp.where(both, x1 * inv0, 1.0))
    return jnp.where(both, r, jnp.where(live1, jnp.inf, jnp.where(live0, -jnp.inf, 0.0)))


def _block_ratio(x0, x1, reciprocal):
    """``(log(x1 / x0), (live0, live1), (1 / x0, 1 / x1))`` of two block sums (:func:`_log_ratio`)."""
    tiny = jnp.finfo(x0.dtype).tiny
    live = (x0 >= tiny, x1 >= tiny)
    inv = tuple(reciprocal(jnp.where(l, x, 1.0)) for l, x in zip(live, (x0, x1)))
    return _log_ratio(x0, x1, *live, inv[0]), live, inv


def pull_back(fut: Future, ee, rows: ChainRows, act, bnd, start, reciprocal=divide) -> Future:
    """The message at ``t - 1`` from ``ee[u][z] = e_t[u][z] v_t[u][z]`` (evidence times the message at
    ``t``), through step ``t``'s transition (the transpose of :func:`predict`)."""
    A = rows.A_low
    low = tuple(tuple(A[u][z][0] * ee[u][0] + A[u][z][1] * ee[u][1] for z in range(2)) for u in range(2))
    lr, _, inv = _block_ratio(low[0][0] + low[0][1], low[1][0] + low[1][1], reciprocal)
    v_low = tuple(tuple(low[u][z] * inv[u] for z in range(2)) for u in range(2))
    h_low, hc_low = kahan_add(fut.h, fut.hc, lr)
    h_low = jnp.where(h_low == h_low, h_low, fut.h)                # opposite infinities: keep h
    g = tuple(rows.pi_low[v][0] * ee[v][0] + rows.pi_low[v][1] * ee[v][1] for v in range(2))
    omega = fut.h + _block_ratio(g[0], g[1], reciprocal)[0]
    omega = jnp.where(omega == omega, omega, fut.h)
    h_bnd = mix_odds(omega, jnp.exp(-jnp.abs(omega)), rows.A_up, rows.log_A_up, transpose=True)
    one = jnp.ones_like(fut.h)
    v = tuple(tuple(jnp.where(bnd, one, jnp.where(act, v_low[u][z], fut.v[u][z])) for z in range(2))
              for u in range(2))
    h = jnp.where(start, 0.0, jnp.where(bnd, h_bnd, jnp.where(act, h_low, fut.h)))
    return Future(v, h, jnp.where(bnd, 0.0, jnp.where(act, hc_low, fut.hc)))
