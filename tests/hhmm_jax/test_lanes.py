"""The lanes layout (hhmm_jax.lanes): the packed table's row layout, pack -> unpack, and the lane steps
against the reference operators of hhmm_jax.chain in the [B, M] layout, on seeded random inputs."""

import jax.numpy as jnp
import numpy as np
import pytest

from hhmm_jax.chain import (belief_from, emission_likelihood, filter_step, gather_model_params, log_params,
                            max_predict, model_rows)
from hhmm_jax.params import CPT_FIELDS
from hhmm_jax.fast_viterbi import lane_log_rows, lane_max_step
from hhmm_jax.lanes import (emission_rows, lane_filter_step, lane_rows, param_table, related_bits, row_layout,
                            transition_rows, unpack_table)
from hhmm_jax.params import HHMMParams

G, C, V, B, K, M = 3, 2, 3, 4, 5, 4


def _params(rng, G=G, C=C, V=V) -> HHMMParams:
    """Random CPTs without zeros (every symbol possible), as float32."""
    rows = lambda *shape: rng.dirichlet(np.ones(shape[-1]), size=shape[:-1]).astype(np.float32)
    return HHMMParams(rows(G, 2), rows(G, 2, 2), rows(G, 2, 2), rows(G, 2, 2, 2), rows(G, C, 2, V),
                      np.full(G, 0.9, np.float32), np.float32(0.01))


def _lane_stack(params):
    """``[R, B, M]`` lane rows of random model groups, and the groups ``[B, M]``."""
    table, _, _ = param_table(params, jnp.float32)
    group = np.random.default_rng(1).integers(0, G, size=(B, M))
    return jnp.moveaxis(table[group], -1, 0), jnp.asarray(group)


def _step_inputs(rng):
    """Random step actions, related actions (ground truth of the masks), symbols and the started flag."""
    sa_t = rng.integers(-1, K, size=B)
    sa_prev = np.where(rng.random(B) < 0.5, sa_t, rng.integers(-1, K, size=B))
    related = rng.random((B, K, M)) < 0.6
    sym = rng.integers(-1, V, size=(B, M, C))
    started = rng.random((B, M)) < 0.5
    act = np.where(sa_t[:, None] >= 0, related[np.arange(B), np.maximum(sa_t, 0)], False)    # [B, M]
    bnd = act & (sa_t != sa_prev)[:, None]
    return sa_t, sa_prev, related, sym, started, act, bnd, bnd & ~started


@pytest.mark.parametrize("C_, V_", [(1, 2), (2, 3), (3, 5)])
def test_row_layout_covers_the_table(C_, V_):
    layout = row_layout(C_, V_)
    blocks = tuple(layout)
    assert blocks[0].offset == 0
    for a, b in zip(blocks, blocks[1:]):
        assert b.offset == a.stop                            # no gap, no overlap
    widths = [b.width for b in layout.params]
    assert widths == [2, 4, 4, 8, 2 * C_ * V_]
    assert layout.emission.shape == (C_, 2, V_)
    assert layout.n_transition == 18 and layout.n_params == 18 + 2 * C_ * V_
    assert layout.model_mask.width == 1 and layout.n_rows == layout.n_params + 1
    params = _params(np.random.default_rng(C_), C=C_, V=V_)
    table, c, v = param_table(params, jnp.float32)
    assert (c, v) == (C_, V_) and table.shape == (G, layout.n_params)


def test_pack_unpack_round_trips():
    params = _params(np.random.default_rng(0))
    table, c, v = param_table(params, jnp.float32)
    back = unpack_table(table, c, v)
    for f in CPT_FIELDS:
        np.testing.assert_array_equal(np.asarray(back[f]), np.asarray(getattr(params, f)), err_msg=f)
    # the nested lane rows index the same entries
    pi_up, A_up, pi_low, A_low = transition_rows(table.T)
    E = emission_rows(table.T, c, v)
    for g in range(G):
        for u in range(2):
            assert pi_up[u][g] == params.pi_up[g, u]
            for z in range(2):
                assert A_up[u][z][g] == params.A_up[g, u, z] and pi_low[u][z][g] == params.pi_low[g, u, z]
                for w in range(2):
                    assert A_low[u][z][w][g] == params.A_low[g, u, z, w]
        for ch in range(C):
            for z in range(2):
                for s in range(V):
                    assert E[ch][z][s][g] == params.emission[g, ch, z, s]


@pytest.mark.parametrize("seed", range(6))
def test_lane_filter_step_equals_the_reference_filter_step(seed):
    rng = np.random.default_rng(seed)
    params = _params(rng)
    lane, group = _lane_stack(params)
    sa_t, sa_prev, related, sym, started, act, bnd, start = _step_inputs(rng)
    blocks = rng.dirichlet(np.ones(2), size=(2, B, M)).astype(np.float32)          # [u, B, M, z]
    b = tuple(tuple(jnp.asarray(blocks[u, ..., z]) for z in range(2)) for u in range(2))
    d = jnp.asarray(rng.normal(0, 3, (B, M)).astype(np.float32))

    zeros = jnp.zeros((B, M), jnp.float32)
    got, ll, _, now, step_ok = lane_filter_step(
        belief_from(b, d), zeros, zeros, jnp.asarray(started), jnp.asarray(sa_t)[:, None],
        jnp.asarray(sa_prev)[:, None], related_bits(jnp.asarray(related)), None, None,
        [jnp.asarray(sym[..., c]) for c in range(C)], lane_rows(lane, C, V), V)

    # reference: the [B, M] rows of gathered parameters, the linear-domain emission likelihood
    mp = gather_model_params(params, group, jnp.float32)
    lik = emission_likelihood(mp.emission, jnp.asarray(sym))                          # [B, M, 2]
    top = lik.max(-1)
    r = (lik[..., 0] / top, lik[..., 1] / top)
    ref, inc, _ = filter_step(belief_from(b, d), model_rows(mp), (r, r), jnp.log(top), jnp.asarray(act),
                              jnp.asarray(bnd), jnp.asarray(start))
    np.testing.assert_array_equal(np.asarray(now), started | bnd)
    np.testing.assert_array_equal(np.asarray(step_ok), (sa_t >= 0)[:, None])             # broadcasts to the lanes
    for u in range(2):
        for z in range(2):
            np.testing.assert_allclose(np.asarray(got.b[u][z]), np.asarray(ref.b[u][z]), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(got.d), np.asarray(ref.d), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ll), np.asarray(inc), rtol=1e-5, atol=1e-5)
    passive = ~act
    np.testing.assert_array_equal(np.asarray(got.d)[passive], np.asarray(d)[passive])   # passive: identity


@pytest.mark.parametrize("seed", range(6))
def test_lane_max_step_equals_the_reference_max_predict(seed):
    rng = np.random.default_rng(100 + seed)
    params = _params(rng)
    lane, group = _lane_stack(params)
    sa_t, sa_prev, related, sym, started, act, bnd, start = _step_inputs(rng)
    delta = rng.normal(0, 2, (B, M, 2, 2)).astype(np.float32)

    zeros = jnp.zeros((B, M), jnp.float32)
    lprm, LE = lane_log_rows(lane, C, V)
    d, offset, _, now, packed = lane_max_step(
        tuple(jnp.asarray(delta[..., s // 2, s % 2]) for s in range(4)), zeros, zeros, jnp.asarray(started),
        jnp.asarray(sa_t)[:, None], jnp.asarray(sa_prev)[:, None], related_bits(jnp.asarray(related)),
        [jnp.asarray(sym[..., c]) for c in range(C)], lprm, LE, V)

    mp = gather_model_params(params, group, jnp.float32)
    val, bp = max_predict(jnp.asarray(delta), log_params(mp), jnp.asarray(act), jnp.asarray(bnd),
                          jnp.asarray(start))
    ll = np.log(np.asarray(emission_likelihood(mp.emission, jnp.asarray(sym))))        # [B, M, z]
    new = np.where(act[..., None, None], np.asarray(val) + ll[..., None, :], np.asarray(val))
    shift = np.where(act, new.reshape(B, M, 4).max(-1), 0.0)
    np.testing.assert_allclose(np.asarray(offset), shift, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(now), started | bnd)
    for s in range(4):
        u, z = divmod(s, 2)
        np.testing.assert_allclose(np.asarray(d[s]), new[..., u, z] - shift, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal((np.asarray(packed) >> (2 * s)) & 3, np.asarray(bp)[..., u, z])
