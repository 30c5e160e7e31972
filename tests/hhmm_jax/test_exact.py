"""Exact inference against independent oracles: brute force, a NumPy reference, hmmlearn."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.inference import filter_exact, smooth_exact, viterbi_exact
from hhmm_jax.params import HHMMParams, default_params
from hhmm_jax.spec import ChannelSpec, FailureTypeSpec, Spec, paper_spec
from tests.reference.brute_force import brute_force
from tests.helpers import cycling_plan, random_params, random_plan, without_low_similarity
from tests.reference.exact import exact_reference, path_log_prob

SPEC = paper_spec()
SHAPE = (8, 32, 8, 8)   # one padded shape for the property tests: compiles once


def _np(x):
    return np.asarray(x, np.float64)


def test_brute_force_tiny_plans():
    rng = np.random.default_rng(0)
    for trial in range(6):
        params = random_params(rng, SPEC)
        plan = random_plan(rng, SPEC, max_objects=2, max_actions=3, max_len=2, missing=0.2)
        batch = build_batch([plan], SPEC, shape=SHAPE)
        f = filter_exact(params, batch, dtype=jnp.float64)
        s = smooth_exact(params, batch, dtype=jnp.float64)
        v = viterbi_exact(params, batch, dtype=jnp.float64)
        bf = brute_force(SPEC, plan, params)
        T, M = plan.n_steps, len(plan.models(SPEC))
        act = np.asarray(batch.active[0, :T, :M])
        for key, got in (("f_up", f.p_up), ("f_low", f.p_low), ("s_up", s.p_up), ("s_low", s.p_low)):
            np.testing.assert_allclose(_np(got)[0, :T, :M][act], bf[key][act], atol=1e-10, err_msg=key)
        np.testing.assert_allclose(_np(f.model_log_likelihood)[0, :M], bf["loglik"], atol=1e-10)
        np.testing.assert_allclose(float(f.log_likelihood[0]), bf["loglik"].sum(), atol=1e-10)
        np.testing.assert_array_equal(np.asarray(v.z)[0, :T, :M], bf["map_z"])
        np.testing.assert_array_equal(np.asarray(v.u)[0, :T, :M], bf["map_u"])
        np.testing.assert_allclose(float(v.log_prob[0]), bf["map_logp"].sum(), atol=1e-10)


def _compare_to_reference(plans, params, dtype, atol):
    batch = build_batch(plans, SPEC, shape=SHAPE)
    f = filter_exact(params, batch, dtype=dtype)
    s = smooth_exact(params, batch, dtype=dtype)
    v = viterbi_exact(params, batch, dtype=dtype)
    for b, plan in enumerate(plans):
        ref = exact_reference(SPEC, plan, params)
        T, M = plan.n_steps, len(plan.models(SPEC))
        for key, got in (("f_up", f.p_up), ("f_low", f.p_low), ("s_up", s.p_up), ("s_low", s.p_low)):
            np.testing.assert_allclose(_np(got)[b, :T, :M], ref[key], atol=atol, err_msg=key)
        np.testing.assert_allclose(_np(f.model_log_likelihood)[b, :M], ref["loglik"],
                                   atol=atol * max(1, T), rtol=atol)
        # the labels are a maximiser (ties between equally probable paths are allowed)
        vu, vz = np.asarray(v.u)[b, :T, :M], np.asarray(v.z)[b, :T, :M]
        with np.errstate(divide="ignore"):
            np.testing.assert_allclose(path_log_prob(SPEC, plan, params, vu, vz), ref["v_logp"],
                                       atol=atol * max(1, T), rtol=atol)
        same_u = np.array_equal(vu, ref["v_u"]) and np.array_equal(vz, ref["v_z"])
        assert same_u or dtype == jnp.float32 or np.isclose(
            path_log_prob(SPEC, plan, params, ref["v_u"], ref["v_z"]).sum(), float(v.log_prob[b]))
        np.testing.assert_allclose(float(v.log_prob[b]), ref["v_logp"].sum(), atol=atol * max(1, T), rtol=atol)
        # per-action outputs are the per-step outputs at the action's end / start
        for k, a in enumerate(plan.actions):
            np.testing.assert_allclose(_np(f.p_up_action_end)[b, k, :M], ref["f_up"][a.end - 1], atol=atol)
            np.testing.assert_allclose(_np(s.p_up_action)[b, k, :M], ref["s_up"][a.start], atol=atol)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), zeros=st.booleans(), n=st.integers(1, 8))
def test_matches_numpy_reference_float64(seed, zeros, n):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC, concentration=0.7, structural_zeros=zeros)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=8, max_len=4) for _ in range(n)]
    _compare_to_reference(plans, params, jnp.float64, 1e-10)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8))
def test_matches_numpy_reference_float32(seed, n):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC, concentration=1.5)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=8, max_len=4) for _ in range(n)]
    _compare_to_reference(plans, params, jnp.float32, 1e-5)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_padding_and_permutation_invariance(seed):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=6, max_len=4) for _ in range(5)]
    small = build_batch(plans, SPEC, shape=SHAPE)
    big = build_batch(plans, SPEC, shape=(16, 64, 16, 8))
    perm = rng.permutation(len(plans))
    permuted = build_batch([plans[i] for i in perm], SPEC, shape=SHAPE)
    for fn in (filter_exact, smooth_exact, viterbi_exact):
        a, b, c = (fn(params, x, dtype=jnp.float64) for x in (small, big, permuted))
        for field, x, y, z in zip(a._fields, a, b, c):
            x, y, z = np.asarray(x), np.asarray(y), np.asarray(z)
            n = len(plans)
            if x.ndim == 1:
                np.testing.assert_allclose(x[:n], y[:n], atol=1e-10, err_msg=field)
                np.testing.assert_allclose(x[perm], z[:n], atol=1e-10, err_msg=field)
            else:
                T, K = SHAPE[1], SHAPE[2]
                sl = (slice(0, n), slice(0, T if x.shape[1] == T else K))
                np.testing.assert_allclose(x[sl], y[sl], atol=1e-10, err_msg=field)
                np.testing.assert_allclose(x[perm][:, :x.shape[1]], z[:n], atol=1e-10, err_msg=field)


def test_long_plan_is_stable_float32():
    params = default_params(SPEC)
    T = 100_000
    n_act = 1000
    plan = cycling_plan(np.random.default_rng(1), T, n_act, (("A", "pin"), ("B", "small_ball")), n_models=5)
    batch = build_batch([plan], SPEC, shape=(1, T, n_act, 8))
    f = filter_exact(params, batch)
    s = smooth_exact(params, batch)
    v = viterbi_exact(params, batch)
    for x in (f.p_up, f.p_low, s.p_up, s.p_low):
        x = np.asarray(x)
        assert np.all(np.isfinite(x)) and x.min() >= 0 and x.max() <= 1 + 1e-6
    assert np.isfinite(float(f.log_likelihood[0])) and float(f.log_likelihood[0]) < 0
    assert np.isfinite(float(v.log_prob[0]))
    # float32 log-likelihood agrees with float64 to float32 accumulation accuracy
    f64 = filter_exact(params, batch, dtype=jnp.float64)
    assert abs(float(f.log_likelihood[0]) - float(f64.log_likelihood[0])) < 1e-4 * abs(float(f64.log_likelihood[0]))
    np.testing.assert_allclose(np.asarray(f.p_up), np.asarray(f64.p_up), atol=1e-4)


def test_impossible_evidence_gives_minus_inf_not_nan():
    params = default_params(SPEC)
    params = without_low_similarity(params)
    sym = np.zeros((4, 4, 2), int)
    sym[:, 1:, 1] = -1
    sym[2, 0, 0] = 2
    plan = Plan((("A", "pin"),), (Action("move_to_obj", "A", 0, 4),), sym)
    batch = build_batch([plan], SPEC, shape=SHAPE)
    f = filter_exact(params, batch, dtype=jnp.float64)
    s = smooth_exact(params, batch, dtype=jnp.float64)
    assert np.isneginf(float(f.log_likelihood[0]))
    for x in (f.p_up, f.p_low, s.p_up, s.p_low):
        assert not np.any(np.isnan(np.asarray(x)))


def test_float64_needs_x64(monkeypatch):
    import hhmm_jax.inference as inference
    monkeypatch.setattr(inference, "_x64_enabled", lambda: False)
    batch = build_batch([random_plan(np.random.default_rng(0), SPEC)], SPEC, shape=SHAPE)
    with pytest.raises(ValueError, match="jax_enable_x64"):
        filter_exact(default_params(SPEC), batch, dtype=jnp.float64)


# ---- the flat special case against hmmlearn -----------------------------------------------------

FLAT = Spec(failure_types=(FailureTypeSpec("sensor", False, (ChannelSpec("y", ("a", "b", "c")),)),),
            relations=(("move_to_loc", ("sensor",)),), object_classes=("pin",))


def _flat_case(rng, n_states_low_only=True):
    """A 2-state HMM embedded as one always-active model with one long action.

    With one action there is no boundary after the start, so the chain is the
    block for ``u``; making ``pi_up = [1, 0]`` reduces it to a 2-state HMM over
    ``z`` with start ``pi_low[0]``, transition ``A_low[0]`` and emissions.
    """
    start = rng.dirichlet([1, 1])
    trans = rng.dirichlet([1, 1], size=2)
    emis = rng.dirichlet([1, 1, 1], size=2)
    params = HHMMParams(np.array([[1.0, 0.0]]), np.array([[[1.0, 0.0], [0.0, 1.0]]]),
                        np.array([[start, [0.5, 0.5]]]), np.array([[trans, [[0.5, 0.5], [0.5, 0.5]]]]),
                        emis[None, None], np.array([0.5]), np.asarray(0.0))
    return start, trans, emis, params


def test_flat_case_matches_hmmlearn():
    hmm = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(3)
    for trial in range(3):
        start, trans, emis, params = _flat_case(rng)
        T = 40
        y = rng.integers(0, 3, size=T)
        plan = Plan((), (Action("move_to_loc", "dest", 0, T),), y[:, None, None])
        batch = build_batch([plan], FLAT, shape=(1, 64, 4, 4))
        model = hmm.CategoricalHMM(n_components=2, n_features=3)
        model.startprob_, model.transmat_, model.emissionprob_ = start, trans, emis
        X = y[:, None]
        f = filter_exact(params, batch, dtype=jnp.float64)
        s = smooth_exact(params, batch, dtype=jnp.float64)
        v = viterbi_exact(params, batch, dtype=jnp.float64)
        np.testing.assert_allclose(float(f.log_likelihood[0]), model.score(X), atol=1e-10)
        np.testing.assert_allclose(np.asarray(s.p_low)[0, :T, 0], model.predict_proba(X)[:, 1], atol=1e-10)
        logp, path = model.decode(X, algorithm="viterbi")
        np.testing.assert_allclose(float(v.log_prob[0]), logp, atol=1e-10)
        # our path scores as hmmlearn's (paths that swap "1 0" for "0 1" between equal symbols tie)
        zs = np.asarray(v.z)[0, :T, :1]
        with np.errstate(divide="ignore"):
            ours = path_log_prob(FLAT, plan, params, np.zeros_like(zs), zs)[0]
            theirs = path_log_prob(FLAT, plan, params, np.zeros_like(zs), path[:, None])[0]
        np.testing.assert_allclose([ours, theirs], [logp, logp], atol=1e-10)
        assert np.mean(zs[:, 0] == path) > 0.8
