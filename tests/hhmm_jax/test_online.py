"""The online filter, one observation step at a time, equals the offline filter."""

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import build_batch
from hhmm_jax.inference import filter_exact, filter_update, init_filter_state
from hhmm_jax.spec import paper_spec
from tests.helpers import random_params, random_plan

SPEC = paper_spec()


def test_online_equals_offline():
    rng = np.random.default_rng(7)
    params = random_params(rng, SPEC)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=6, max_len=5) for _ in range(6)]
    batch = build_batch(plans, SPEC, shape=(8, 32, 8, 8))
    offline = filter_exact(params, batch, dtype=jnp.float64)
    state = init_filter_state(params, jnp.asarray(batch.model_group), dtype=jnp.float64)
    step = jax.jit(filter_update)
    ups, lows = [], []
    for t in range(batch.symbols.shape[1]):
        state, p_up, p_low = step(params, state, batch.model_group, batch.symbols[:, t],
                                  batch.active[:, t], batch.boundary[:, t])
        ups.append(p_up)
        lows.append(p_low)
    valid = batch.step_mask[:, :, None] & batch.model_mask[:, None, :]
    np.testing.assert_allclose(np.where(valid, np.stack(ups, 1), 0), offline.p_up, atol=1e-12)
    np.testing.assert_allclose(np.where(valid, np.stack(lows, 1), 0), offline.p_low, atol=1e-12)
    ll = np.where(batch.model_mask, np.asarray(state.log_likelihood), 0).sum(-1)
    np.testing.assert_allclose(ll, offline.log_likelihood, atol=1e-10)
