"""Sharding over the plan axis: results on 8 (forced host) devices equal one device's."""

import jax
import numpy as np
import pytest

from hhmm_jax.batch import build_batch
from hhmm_jax.fast import filter_fast
from hhmm_jax.fast_viterbi import viterbi_fast
from hhmm_jax.inference import filter_exact, smooth_exact, viterbi_exact
from hhmm_jax.sharding import (AXIS, batch_mesh, filter_exact_sharded, filter_sharded, pad_batch, process_rows,
                               shard_batch, smooth_sharded, viterbi_exact_sharded, viterbi_sharded)
from hhmm_jax.spec import paper_spec
from tests.helpers import random_params, random_plan

SPEC = paper_spec()


def _case(n=13):
    rng = np.random.default_rng(11)
    params = random_params(rng, SPEC, concentration=0.7)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=6, max_len=4) for _ in range(n)]
    return params, build_batch(plans, SPEC, shape=(n, 32, 8, 8))


def _equal(a, b, B, exact=True):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        if exact:
            np.testing.assert_array_equal(np.asarray(x)[:B], np.asarray(y)[:B])
        else:
            np.testing.assert_allclose(np.asarray(x)[:B], np.asarray(y)[:B], rtol=0, atol=5e-7)


def test_sharded_equals_single_device():
    assert jax.device_count() == 8, "tests/conftest.py forces 8 host devices"
    params, batch = _case()
    mesh = batch_mesh()
    padded = pad_batch(batch, mesh.size)
    assert padded.symbols.shape[0] == 16
    sb = shard_batch(padded, mesh)
    assert sb.symbols.sharding.spec[0] == AXIS and len(sb.symbols.addressable_shards) == 8
    B = 13
    cases = [(filter_sharded(params, sb, mesh, engine="xla"), filter_fast(params, batch, engine="xla")),
             (filter_exact_sharded(params, sb, mesh), filter_exact(params, batch)),
             (smooth_sharded(params, sb, mesh), smooth_exact(params, batch)),
             (viterbi_exact_sharded(params, sb, mesh), viterbi_exact(params, batch)),
             (viterbi_sharded(params, sb, mesh, engine="xla"), viterbi_fast(params, batch, engine="xla"))]
    with pytest.raises(TypeError, match="filter_sharded: method='scan' is now engine='xla'"):
        filter_sharded(params, sb, mesh, method="scan")
    with pytest.raises(ValueError, match="engine='scan' is now engine='xla'"):
        viterbi_sharded(params, sb, mesh, engine="scan")
    for i, (got, ref) in enumerate(cases):
        for leaf in jax.tree_util.tree_leaves(got):
            assert leaf.sharding.spec[0] == AXIS          # results stay sharded over the plans
            assert len({s.device for s in leaf.addressable_shards}) == 8
        # filters and Viterbi are bit-identical; the smoother's fused divisions can differ by
        # one float32 ulp between shard shapes (XLA:CPU vectorises differently for B=2 and B=13)
        _equal(got, ref, B, exact=i != 2)
    np.testing.assert_array_equal(process_rows(cases[0][0].p_up), np.asarray(cases[0][0].p_up))   # one host: all rows


def test_shard_batch_names_the_padding_it_needs():
    params, batch = _case(13)
    with pytest.raises(ValueError, match=r"pad_batch\(batch, 8\)"):
        shard_batch(batch, batch_mesh())
    with pytest.raises(ValueError, match=r"local plans .* pad_batch\(batch, 8\)"):
        shard_batch(batch, batch_mesh(), local=True)


def test_padding_plans_are_inert():
    params, batch = _case(5)
    padded = pad_batch(batch, 8)
    got = filter_fast(params, padded, engine="xla")
    assert np.all(np.asarray(got.p_up)[5:] == 0) and np.all(np.asarray(got.log_likelihood)[5:] == 0)
