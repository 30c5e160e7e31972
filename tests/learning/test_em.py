"""EM: hmmlearn agreement on the flat case, monotone log-likelihood, one compilation, masks and zeros."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hhmm_jax.batch import build_batch
from hhmm_jax.inference import filter_exact, smooth_exact
from hhmm_jax.params import CPT_FIELDS, default_params
from hhmm_jax.sampling import reference_spec, sample
from hhmm_jax.spec import paper_spec
from learning.counting import label_counts
from learning.em import TRACE_COUNT, expected_counts, fit_em
from learning.flat import flat_batch, flat_params, flat_spec, flat_view
from tests.helpers import random_params, random_plan

SPEC = flat_spec(3)


def _flat_data(rng, N=20, T=30):
    lengths = rng.integers(5, T + 1, size=N)
    y = rng.integers(0, 3, size=(N, T))
    start, trans, emis = rng.dirichlet([1, 1]), rng.dirichlet([1, 1], size=2), rng.dirichlet([1, 1, 1], size=2)
    return y, lengths, (start, trans, emis)


def test_flat_em_matches_hmmlearn_iteration_by_iteration():
    hmm = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(0)
    y, lengths, (start, trans, emis) = _flat_data(rng)
    X = np.concatenate([y[i, :lengths[i]] for i in range(len(y))])[:, None]
    batch = flat_batch(y, lengths, SPEC)
    ours = flat_params(start, trans, emis)
    ref = hmm.CategoricalHMM(n_components=2, n_features=3, init_params="", params="ste", n_iter=1, tol=0.0)
    ref.startprob_, ref.transmat_, ref.emissionprob_ = start, trans, emis
    for it in range(6):
        res = fit_em(ours, batch, SPEC, tol=0.0, max_iter=1, reorder=False, dtype=jnp.float64)
        ref.fit(X, lengths)
        np.testing.assert_allclose(float(res.log_likelihood[0]), ref.monitor_.history[-1], rtol=0, atol=1e-6)
        ours = type(ours)(*(np.asarray(x) for x in res.params))
        for a, b in zip(flat_view(ours), (ref.startprob_, ref.transmat_, ref.emissionprob_)):
            np.testing.assert_allclose(a, b, atol=1e-6)
    # the whole trajectory in one compiled loop
    ours0 = flat_params(start, trans, emis)
    res = fit_em(ours0, batch, SPEC, tol=0.0, max_iter=6, reorder=False, dtype=jnp.float64)
    np.testing.assert_allclose(flat_view(res.params)[1], ref.transmat_, atol=1e-6)


def _random_case(seed, zeros):
    rng = np.random.default_rng(seed)
    spec = paper_spec()
    params = random_params(rng, spec, structural_zeros=zeros)
    plans = [random_plan(rng, spec, max_actions=4, max_len=4, missing=0.1) for _ in range(6)]
    batch = build_batch(plans, spec, shape=(8, 16, 4, 8))
    if zeros:   # data must be possible under the structure: resample symbols from the model
        from hhmm_jax.sampling import sample_traces
        batch = sample_traces(jax.random.key(seed), spec, params, batch).batch
        batch = type(batch)(*(np.asarray(x) for x in batch))
    return spec, params, batch


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), zeros=st.booleans())
def test_log_likelihood_never_decreases(seed, zeros):
    spec, params, batch = _random_case(seed, zeros)
    res = fit_em(params, batch, spec, tol=0.0, max_iter=8, reorder=False, dtype=jnp.float64)
    h = np.asarray(res.log_likelihood)
    assert np.all(np.isfinite(h))
    assert np.all(np.diff(h) >= -1e-8 * np.abs(h[:-1])), h
    assert float(res.final_log_likelihood) >= h[-1] - 1e-8 * abs(h[-1])
    # structural zeros survive
    for f in CPT_FIELDS:
        assert np.all(np.asarray(getattr(res.params, f))[np.asarray(getattr(params, f)) == 0] == 0)
        assert np.all(np.isfinite(np.asarray(getattr(res.params, f))))


def test_e_step_agrees_with_engine_smoother():
    spec, params, batch = _random_case(5, False)
    counts, ll = expected_counts(params, batch, spec, dtype=jnp.float64)
    f = filter_exact(params, batch, dtype=jnp.float64)
    np.testing.assert_allclose(float(ll), float(np.asarray(f.log_likelihood).sum()), rtol=1e-12)
    s = smooth_exact(params, batch, dtype=jnp.float64)
    # expected number of faulty-z steps per group = sum of smoothed P(z = faulty) on active steps
    pz = np.where(np.asarray(batch.active), np.asarray(s.p_low), 0.0)
    g = np.asarray(batch.model_group)
    for gi in range(len(spec.groups)):
        sel = (g == gi) & np.asarray(batch.model_mask)
        want = pz.transpose(0, 2, 1)[sel].sum()
        got = np.asarray(counts.pi_low)[gi, :, 1].sum() + np.asarray(counts.A_low)[gi, :, :, 1].sum()
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_fully_clamped_e_step_equals_label_counts():
    spec = reference_spec()
    tr = sample(jax.random.key(1), spec, default_params(spec), 16)
    tr = tr._replace(batch=type(tr.batch)(*(np.asarray(x) for x in tr.batch)),
                     labels=type(tr.labels)(*(np.asarray(x) for x in tr.labels)))
    counts, _ = expected_counts(default_params(spec), tr.batch, spec, labels=tr.labels, dtype=jnp.float64)
    want = label_counts(tr, spec, dtype=jnp.float64)
    for a, b in zip(counts, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)


def test_second_call_does_not_recompile():
    rng = np.random.default_rng(1)
    y1, l1, (s, t, e) = _flat_data(rng)
    y2, l2, _ = _flat_data(rng)
    p = flat_params(s, t, e)
    fit_em(p, flat_batch(y1, l1, SPEC), SPEC, tol=1e-6, max_iter=7, dtype=jnp.float64)
    n = TRACE_COUNT["fit_em"]
    r = fit_em(p, flat_batch(y2, l2, SPEC), SPEC, tol=1e-3, max_iter=7, dtype=jnp.float64)
    assert TRACE_COUNT["fit_em"] == n
    assert 1 <= int(r.n_iter) <= 7
    assert np.all(np.isnan(np.asarray(r.log_likelihood)[int(r.n_iter):]))


def test_convergence_stops_early():
    rng = np.random.default_rng(2)
    y, l, (s, t, e) = _flat_data(rng, N=30)
    r = fit_em(flat_params(s, t, e), flat_batch(y, l, SPEC), SPEC, tol=1e-4, max_iter=500, dtype=jnp.float64)
    h = np.asarray(r.log_likelihood)[:int(r.n_iter)]
    assert bool(r.converged) and int(r.n_iter) < 500
    assert abs(h[-1] - h[-2]) / abs(h[-2]) < 1e-4


def test_empty_group_keeps_prior_and_no_nan():
    spec = paper_spec(vision_by_class=True)
    params = default_params(spec)
    rng = np.random.default_rng(3)
    plans = []
    for _ in range(4):
        p = random_plan(rng, spec, max_objects=1)
        plans.append(p.__class__((("o0", "pin"),), p.actions, p.symbols))
    batch = build_batch(plans, spec)
    res = fit_em(params, batch, spec, max_iter=5, dtype=jnp.float64)
    groups = spec.groups
    for name in ("vision:beach_ball", "vision:small_ball"):
        g = groups.index(name)
        for f in CPT_FIELDS:
            np.testing.assert_array_equal(np.asarray(getattr(res.params, f))[g], getattr(params, f)[g])
    assert all(np.all(np.isfinite(np.asarray(x))) for x in res.params)


def test_flat_em_recovers_parameters_as_data_grows():
    """L1 error per row of the recovered HMM (EM from a fixed start; faulty = more symptomatic).

    Measured (seed 0, T=32): max row L1 error ~0.09 at 10^2 sequences and ~0.03 at 10^3;
    asserted with margins: < 0.25 and < 0.08, and shrinking.
    """
    rng = np.random.default_rng(0)
    start, trans = np.array([0.7, 0.3]), np.array([[0.9, 0.1], [0.2, 0.8]])
    emis = np.array([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6]])
    errs = []
    for N in (100, 1000):
        T = 32
        z = np.zeros((N, T), int)
        z[:, 0] = rng.random(N) < start[1]
        for t in range(1, T):
            z[:, t] = rng.random(N) < trans[z[:, t - 1], 1]
        y = (rng.random((N, T))[..., None] > np.cumsum(emis, 1)[z][..., :-1]).sum(-1)
        init = flat_params([0.5, 0.5], [[0.6, 0.4], [0.4, 0.6]], [[0.5, 0.3, 0.2], [0.2, 0.3, 0.5]])
        res = fit_em(init, flat_batch(y, spec=SPEC), SPEC, tol=1e-9, max_iter=300, dtype=jnp.float64)
        s, tr, em = flat_view(res.params)
        errs.append(max(np.abs(tr - trans).sum(-1).max(), np.abs(em - emis).sum(-1).max()))
    assert errs[0] < 0.25 and errs[1] < 0.08 and errs[1] < errs[0], errs


def test_chunked_e_step_equals_one_pass(monkeypatch):
    """The E-step over chunks of chains (padding the last chunk) gives the same counts as one pass."""
    import jax.numpy as jnp
    import numpy as np

    import hhmm_jax.estep as estep
    from hhmm_jax.batch import build_batch
    from hhmm_jax.spec import paper_spec
    from tests.helpers import random_params, random_plan

    spec = paper_spec()
    rng = np.random.default_rng(11)
    params = random_params(rng, spec)
    batch = build_batch([random_plan(rng, spec, max_objects=3, max_actions=6) for _ in range(5)], spec,
                        shape=(5, 32, 8, 8))
    monkeypatch.setattr(estep, "CHUNK_CHAINS", 0)
    whole, ll_whole = estep.e_step(params, batch, None, len(spec.groups), jnp.float64)
    monkeypatch.setattr(estep, "CHUNK_CHAINS", 7)            # 40 chains -> 6 chunks, 2 padded chains
    parts, ll_parts = estep.e_step(params, batch, None, len(spec.groups), jnp.float64)
    np.testing.assert_allclose(float(ll_parts), float(ll_whole), rtol=1e-12)
    for a, b in zip(whole, parts):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-12)
