"""The fast Viterbi decoder (hhmm_jax.fast_viterbi) against the exact reference path, on random inputs.

Labels may differ from the reference only between equally probable paths, so every check scores the
returned labels with the independent NumPy scorer of tests/reference/exact.py and compares that to the
reference's best log-probability.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hhmm_jax.batch import Action, Plan, build_batch, take_plans
from hhmm_jax.fast_viterbi import choose_engine, viterbi_fast
from hhmm_jax.inference import viterbi_exact
from hhmm_jax.params import default_params
from hhmm_jax.spec import paper_spec
from tests.helpers import INTERPRET, many_actions_case, random_params, random_plan, stand_in_h100, without_low_similarity
from tests.reference.exact import path_log_prob

SPEC = paper_spec()
SHAPE = (8, 32, 8, 8)
LABELS = ("u", "z", "u_action")
FIELDS = LABELS + ("log_prob",)


def _case(seed, n=6, zeros=False, missing=0.1, shape=SHAPE, **plan_kw):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC, concentration=0.7, structural_zeros=zeros)
    kw = dict(max_objects=3, max_actions=8, max_len=4, missing=missing) | plan_kw
    plans = [random_plan(rng, SPEC, **kw) for _ in range(n)]
    return params, plans, build_batch(plans, SPEC, shape=shape)


def _assert_viterbi(got, ref, params, plans, batch, rtol=2e-5):
    """``got`` has the reference's shapes, dtypes and ``-1`` pattern, and its path is a maximiser."""
    for k in FIELDS:
        a, b = getattr(got, k), getattr(ref, k)
        assert a.shape == b.shape and a.dtype == b.dtype, k
    for k in LABELS:
        np.testing.assert_array_equal(np.asarray(getattr(got, k)) == -1, np.asarray(getattr(ref, k)) == -1,
                                      err_msg=k)
    lp, rlp = np.asarray(got.log_prob, np.float64), np.asarray(ref.log_prob, np.float64)
    assert not np.any(np.isnan(lp))
    np.testing.assert_array_equal(np.isneginf(lp), np.isneginf(rlp))
    fin = np.isfinite(rlp)
    np.testing.assert_allclose(lp[fin], rlp[fin], rtol=rtol, atol=1e-4)
    u, z, ua = (np.asarray(getattr(got, k)) for k in LABELS)
    for b, plan in enumerate(plans):
        T, M = plan.n_steps, len(plan.models(SPEC))
        with np.errstate(divide="ignore"):
            score = path_log_prob(SPEC, plan, params, u[b, :T, :M], z[b, :T, :M]).sum()
        if np.isneginf(rlp[b]):
            assert np.isneginf(score)
        else:
            np.testing.assert_allclose(score, rlp[b], rtol=rtol, atol=1e-4 * max(1, T))
        # passive steps keep the upper label; u_action is u at the action's first step
        ub = u[b, :T, :M]
        carried = (z[b, 1:T, :M] == -1) & (ub[:-1] >= 0)
        np.testing.assert_array_equal(ub[1:][carried], ub[:-1][carried])
        for k, a in enumerate(plan.actions):
            rel = np.asarray(batch.related[b, k, :M])
            np.testing.assert_array_equal(ua[b, k, :M][rel], ub[a.start][rel])


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), zeros=st.booleans(), n=st.integers(1, 8))
def test_scan_matches_exact(seed, zeros, n):
    params, plans, batch = _case(seed, n, zeros)
    ref = viterbi_exact(params, batch)
    _assert_viterbi(viterbi_fast(params, batch, engine="xla"), ref, params, plans, batch)


@pytest.mark.parametrize("block_plans,fused", [(4, True), (16, True), (4, False)])
def test_pallas_kernel_interpret(block_plans, fused):
    # the kernels' bodies in interpret mode on the CPU; B = 6 is not a multiple of the block (4) and
    # smaller than 16, so the plans are padded to a whole last block
    for seed, zeros in ((2, False), (3, True)):
        params, plans, batch = _case(seed, n=6, zeros=zeros)
        for b in (batch, take_plans(batch, np.arange(6))):
            got = viterbi_fast(params, b, engine="pallas", interpret=INTERPRET, block_plans=block_plans, fused=fused)
            _assert_viterbi(got, viterbi_exact(params, b), params, plans, b)


@pytest.mark.parametrize("unroll", [2, 3])
def test_unroll_gives_the_same_paths(unroll):
    # several steps a loop iteration (3 does not divide T: a remainder loop) in both loops of the kernel
    # (fused and split): bit-identical to one step an iteration. The scans: the same labels, log_prob
    # within float32 rounding (XLA fuses an unrolled scan body differently)
    for seed, zeros in ((4, False), (5, True)):
        params, plans, batch = _case(seed, n=6, zeros=zeros)
        for kw in (dict(engine="xla"), dict(engine="pallas", interpret=INTERPRET, block_plans=4),
                   dict(engine="pallas", interpret=INTERPRET, block_plans=4, fused=False)):
            ref, got = viterbi_fast(params, batch, **kw), viterbi_fast(params, batch, unroll=unroll, **kw)
            for k in LABELS:
                np.testing.assert_array_equal(np.asarray(getattr(got, k)), np.asarray(getattr(ref, k)), err_msg=k)
            same = np.testing.assert_array_equal if kw["engine"] == "pallas" else functools.partial(
                np.testing.assert_allclose, rtol=1e-6)
            same(np.asarray(got.log_prob), np.asarray(ref.log_prob))
    with pytest.raises(ValueError, match="unroll"):
        viterbi_fast(params, batch, engine="xla", unroll=0)


def test_structural_zeros_both_engines():
    for seed in (10, 11, 12):
        params, plans, batch = _case(seed, n=8, zeros=True, missing=0.0)
        ref = viterbi_exact(params, batch)
        for kw in (dict(engine="xla"), dict(engine="pallas", interpret=INTERPRET)):
            _assert_viterbi(viterbi_fast(params, batch, **kw), ref, params, plans, batch)


def test_impossible_evidence_gives_minus_inf_not_nan():
    params = default_params(SPEC)
    params = without_low_similarity(params)
    sym = np.zeros((4, 4, 2), int)
    sym[:, 1:, 1] = -1
    bad = sym.copy()
    bad[2, 0, 0] = 2
    act = (Action("move_to_obj", "A", 0, 4),)
    plans = [Plan((("A", "pin"),), act, bad), Plan((("A", "pin"),), act, sym)]
    batch = build_batch(plans, SPEC, shape=SHAPE)
    ref = viterbi_exact(params, batch)
    assert np.isneginf(float(ref.log_prob[0])) and np.isfinite(float(ref.log_prob[1]))
    for kw in (dict(engine="xla"), dict(engine="pallas", interpret=INTERPRET)):
        got = viterbi_fast(params, batch, **kw)
        assert np.isneginf(float(got.log_prob[0]))
        _assert_viterbi(got, ref, params, plans, batch)
        for k in LABELS:
            np.testing.assert_array_equal(np.asarray(getattr(got, k)), np.asarray(getattr(ref, k)), err_msg=k)


def test_long_plans_stay_normalised():
    # T up to 240: the per-step max shift keeps log-delta bounded while log_prob runs to the hundreds
    params, plans, batch = _case(13, n=3, shape=(4, 256, 16, 8), max_actions=12, max_len=20)
    ref = viterbi_exact(params, batch)
    assert float(np.min(np.asarray(ref.log_prob))) < -100
    _assert_viterbi(viterbi_fast(params, batch, engine="xla"), ref, params, plans, batch)


def test_choice_and_fallbacks():
    params, plans, batch = _case(5)
    assert choose_engine(params, batch, "auto")[0] == "xla"          # no GPU here
    assert choose_engine(params, batch, "pallas")[0] == "xla"
    assert choose_engine(params, batch, "auto", dtype=jnp.float64)[0] == "exact"
    with pytest.raises(ValueError, match="engine='exact' is now filter_exact / viterbi_exact"):
        choose_engine(params, batch, "exact")
    with pytest.raises(ValueError, match="engine: 'nope'"):
        choose_engine(params, batch, "nope")
    got = viterbi_fast(params, batch, dtype=jnp.float64)
    ref = viterbi_exact(params, batch, dtype=jnp.float64)
    assert got.log_prob.dtype == jnp.float64
    for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(got, k)), np.asarray(getattr(ref, k)), err_msg=k)
    # default (auto) on the CPU: the scan engine
    _assert_viterbi(viterbi_fast(params, batch), viterbi_exact(params, batch), params, plans, batch)


def test_many_actions_fall_back_to_exact():
    params, _, batch = many_actions_case(SPEC)
    assert choose_engine(params, batch)[0] == "exact"
    ref = viterbi_exact(params, batch)
    for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(viterbi_fast(params, batch), k)),
                                      np.asarray(getattr(ref, k)), err_msg=k)


def test_jit():
    params, plans, batch = _case(7)
    eager = viterbi_fast(params, batch, engine="xla")
    for fn in (lambda p, b: viterbi_fast(p, b, engine="xla"),
               lambda p, b: viterbi_fast(p, b, engine="pallas", interpret=INTERPRET)):
        got = jax.jit(fn)(params, batch)
        for k in FIELDS:
            np.testing.assert_array_equal(np.asarray(getattr(got, k)), np.asarray(getattr(eager, k)), err_msg=k)


def test_pallas_kernel_lowers_to_triton(monkeypatch):
    # No GPU here: lower the kernel for CUDA with a stand-in H100 (compute capability 9.0), which
    # runs the Pallas -> Triton IR lowering. PTX compilation and running need the GPU.
    from hhmm_jax.fast_viterbi import _fast_viterbi
    stand_in_h100(monkeypatch)
    params, _, batch = _case(8)
    params = type(params)(*(np.asarray(x, np.float32) for x in params))
    for fused, unroll in ((True, 1), (False, 1), (True, 3)):
        low = _fast_viterbi.trace(params, take_plans(batch, np.arange(6)), "pallas", 4, 4, False, fused, 0, unroll)
        assert "triton" in low.lower(lowering_platforms=("cuda",)).as_text().lower()


def test_scan_in_chunks_of_plans_equals_one_pass():
    params, plans, batch = _case(11, n=8)
    big = take_plans(batch, np.arange(128) % 8)
    one = viterbi_fast(params, big, engine="xla", chunk_plans=0)
    for chunk in (64, 100):
        got = viterbi_fast(params, big, engine="xla", chunk_plans=chunk)
        for k in FIELDS:
            np.testing.assert_array_equal(np.asarray(getattr(got, k)), np.asarray(getattr(one, k)), err_msg=k)
