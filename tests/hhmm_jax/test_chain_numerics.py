"""Numerics of the chain (issues 14-16): long actions, long plans, tiny emissions, probabilities <= 1,
saturated beliefs in isolation, and bad parameters at the engine's entry points.

Oracles: the log-domain NumPy reference (tests/reference/logdomain.py), brute force, and the engine's
float64 path where the reference would take too long (T = 1e5; that path agrees with the references
on the other cases here).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hhmm_jax
from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.estep import e_step
from hhmm_jax.estep_pallas import e_step_pallas
from hhmm_jax.fast import filter_fast
from hhmm_jax.fast_viterbi import viterbi_fast
from hhmm_jax.inference import filter_exact, filter_update, init_filter_state, smooth_exact, viterbi_exact
from hhmm_jax.isolation import condition_on_action, noisy_or_posterior, rank_candidates
from hhmm_jax.paper import paper_posterior
from hhmm_jax.params import HHMMParams, default_params
from hhmm_jax.sampling import sample
from hhmm_jax.sharding import batch_mesh, filter_exact_sharded
from hhmm_jax.spec import paper_spec
from tests.helpers import INTERPRET, cycling_plan
from tests.reference.logdomain import log_domain_reference

SPEC = paper_spec()
PARAMS = default_params(SPEC)
G = len(SPEC.groups)
F32, F64 = jnp.float32, jnp.float64
LOC = 1          # models of a one-object plan: vision(A), localization, gripper, external
SMALL = (2, 256, 2, 4)   # one padded shape for the short cases: they share compilations


def _np(x):
    return np.asarray(x, np.float64)


def _as(params, dtype):
    return HHMMParams(*(jnp.asarray(x, dtype) for x in params))


def _f32_params(params):
    """``params`` rounded to float32, as float64 (so a float64 reference sees the float32 engine's numbers)."""
    return HHMMParams(*(np.asarray(np.asarray(x, np.float32), np.float64) for x in params))


# ---- one long action: n nominal steps, then n strong symptoms ------------------------------------------

def _long_action(n):
    T = 2 * n
    sym = np.full((T, 4, 2), -1, np.int8)
    sym[:n, LOC, 0] = 0            # pose_offset nominal
    sym[n:, LOC, 0] = 2            # pose_offset large
    return Plan((("A", "pin"),), (Action("move_to_loc", "dest", 0, T, "failure"),), sym)


@functools.lru_cache(maxsize=None)
def _long_action_reference(n):
    return log_domain_reference(SPEC, _long_action(n), PARAMS)


# float32 normalised jointly lost u = faulty from n = 400, float64 from n = 3500 (issue 15)
LONG_CASES = [(400, F32), pytest.param(3500, F32, marks=pytest.mark.slow), (3500, F64)]
TOL = {F32: dict(p=2e-4, ll=2e-6), F64: dict(p=1e-9, ll=1e-11)}


def _check_filtered(p_up, ll, ref, dtype, T, m=LOC):
    tol = TOL[dtype]
    p_up = _np(p_up)[0, :T, m]
    assert np.all((p_up >= 0) & (p_up <= 1))
    np.testing.assert_allclose(p_up, ref["f_up"][:, m], atol=tol["p"])
    np.testing.assert_allclose(float(ll), ref["loglik"].sum(), rtol=tol["ll"])


@pytest.mark.parametrize("n,dtype", LONG_CASES)
def test_long_action_keeps_the_unlikely_branch_reference_paths(n, dtype):
    plan = _long_action(n)
    T = plan.n_steps
    batch = build_batch([plan], SPEC)
    ref = _long_action_reference(n)
    params = PARAMS
    f = filter_exact(params, batch, dtype=dtype)
    assert float(f.p_up[0, T - 1, LOC]) > 0.999
    _check_filtered(f.p_up, f.log_likelihood[0], ref, dtype, T)
    np.testing.assert_allclose(_np(f.p_low)[0, :T, LOC], ref["f_low"][:, LOC], atol=TOL[dtype]["p"])
    s = smooth_exact(params, batch, dtype=dtype)
    for got, key in ((s.p_up, "s_up"), (s.p_low, "s_low")):
        got = _np(got)[0, :T, LOC]
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, ref[key][:, LOC], atol=TOL[dtype]["p"])
    # the E-step: same likelihood, and its emission counts are the smoothed P(z) summed per symbol
    counts, ll = e_step(_as(params, dtype), batch, None, G, dtype)
    np.testing.assert_allclose(float(ll), ref["loglik"].sum(), rtol=TOL[dtype]["ll"])
    g = int(batch.model_group[0, LOC])
    pz1 = ref["s_low"][:, LOC]
    want = np.array([[np.sum(1 - pz1[:n]), 0, np.sum(1 - pz1[n:])], [np.sum(pz1[:n]), 0, np.sum(pz1[n:])]])
    # each count sums up to T smoothed P(z), each within TOL["p"] of the reference: so within T * TOL["p"]
    # (float32 on an H100 came to 395.02 against 395.08 at n = 400: 1.5e-4 a step, inside the per-step bound)
    np.testing.assert_allclose(_np(counts.emission)[g, 0], want, rtol=0, atol=T * TOL[dtype]["p"])
    assert all(np.all(np.isfinite(_np(c))) for c in counts)


@pytest.mark.parametrize("n", [400, 3500])
def test_long_action_keeps_the_unlikely_branch_fast_paths(n):
    # the scan engine at both lengths, the kernels (interpret mode) at the shorter
    plan = _long_action(n)
    T = plan.n_steps
    batch = build_batch([plan], SPEC)
    ref = _long_action_reference(n)
    for kw in (dict(engine="xla"),) + ((dict(engine="pallas", interpret=INTERPRET, block_plans=1),) if n == 400 else ()):
        f = filter_fast(PARAMS, batch, **kw)
        _check_filtered(f.p_up, f.log_likelihood[0], ref, F32, T)
    if n == 400:
        counts, ll = e_step_pallas(_as(PARAMS, F32), batch, G, interpret=INTERPRET, block_plans=1)
        np.testing.assert_allclose(float(ll), ref["loglik"].sum(), rtol=TOL[F32]["ll"])
        ref_counts, _ = e_step(_as(PARAMS, F64), batch, None, G, F64)
        for a, b in zip(counts, ref_counts):      # sums of at most T smoothed probabilities (see above)
            np.testing.assert_allclose(_np(a), _np(b), rtol=0, atol=T * TOL[F32]["p"])


def test_online_filter_keeps_the_unlikely_branch():
    n = 400
    batch = build_batch([_long_action(n)], SPEC)
    ref = _long_action_reference(n)
    state = init_filter_state(PARAMS, jnp.asarray(batch.model_group))
    step = jax.jit(filter_update)
    ups = []
    for t in range(2 * n):
        state, p_up, _ = step(PARAMS, state, batch.model_group, batch.symbols[:, t], batch.active[:, t],
                              batch.boundary[:, t])
        ups.append(np.asarray(p_up)[0, LOC])
    np.testing.assert_allclose(ups, ref["f_up"][:, LOC], atol=TOL[F32]["p"])
    np.testing.assert_allclose(float(state.log_likelihood[0, LOC]), ref["loglik"][LOC], rtol=TOL[F32]["ll"])


# ---- a long plan: float32 log-likelihoods summed with compensation -----------------------------------

@functools.lru_cache(maxsize=None)
def _long_plan():
    """One plan of T = 1e5 steps in 31 actions (the fast paths' related-action bit mask) with random
    symbols, and the float64 results on its float32-rounded parameters."""
    T = 100_000
    batch = build_batch([cycling_plan(np.random.default_rng(1), T, 31)], SPEC, shape=(1, T, 32, 4))
    params = _f32_params(PARAMS)
    return batch, filter_exact(params, batch, dtype=F64), viterbi_exact(params, batch, dtype=F64)


def _close_sum(got, want, rel=2e-7):
    """A float32 sum of 1e5 terms within a couple of ulps of the float64 one (step-by-step float32
    summation was off by several nats, relative ~1e-5; issue 15)."""
    assert abs(float(got) - float(want)) < rel * abs(float(want)), (float(got), float(want))


def test_long_plan_log_likelihood_float32():
    batch, f64, v64 = _long_plan()
    for f in (filter_exact(PARAMS, batch), filter_fast(PARAMS, batch, engine="xla")):
        _close_sum(f.log_likelihood[0], f64.log_likelihood[0])
        np.testing.assert_allclose(_np(f.p_up), _np(f64.p_up), atol=2e-5)
    _close_sum(smooth_exact(PARAMS, batch).log_likelihood[0], f64.log_likelihood[0])
    for v in (viterbi_exact(PARAMS, batch), viterbi_fast(PARAMS, batch, engine="xla")):
        _close_sum(v.log_prob[0], v64.log_prob[0])


@pytest.mark.slow
def test_long_plan_log_likelihood_float32_kernels():
    batch, f64, v64 = _long_plan()
    f = filter_fast(PARAMS, batch, engine="pallas", interpret=INTERPRET, block_plans=1, outputs=("log_likelihood",))
    _close_sum(f.log_likelihood[0], f64.log_likelihood[0])
    _, ll = e_step_pallas(_as(PARAMS, F32), batch, G, interpret=INTERPRET, block_plans=1)
    _close_sum(ll, f64.log_likelihood[0])
    _, ll = e_step(_as(PARAMS, F32), batch, None, G, F32)
    _close_sum(ll, f64.log_likelihood[0])
    _close_sum(viterbi_fast(PARAMS, batch, engine="pallas", interpret=INTERPRET, block_plans=1).log_prob[0],
               v64.log_prob[0])


# ---- emission products below the smallest float --------------------------------------------------------

def _tiny_emission_case(dtype):
    """Vision's two channels both show symbols of probability ~1e-20 (float32) or ~1e-160 (float64) under
    both z states, ten times likelier under z = faulty: products below the dtype's smallest normal number."""
    small = 1e-20 if dtype == F32 else 1e-160
    em = np.array(PARAMS.emission)
    g = 0                                                     # vision
    em[g, 0, 0, :3] = [1 - 2 * small, small, small]           # similarity
    em[g, 0, 1, :3] = [1 - 11 * small, small, 10 * small]
    em[g, 1, 0, :2] = [1 - small, small]                      # size_conflict
    em[g, 1, 1, :2] = [1 - 10 * small, 10 * small]
    params = PARAMS._replace(emission=em)
    sym = np.full((3, 4, 2), -1, np.int8)
    sym[:, 0] = [[0, 0], [2, 1], [0, 0]]
    return params, Plan((("A", "pin"),), (Action("move_to_obj", "A", 0, 3, "failure"),), sym)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_tiny_emission_products_are_evidence_not_impossible(dtype):
    # the product of the channels underflowed to 0 under both z: log-likelihood -inf, P(z) wrong (issue 15)
    params, plan = _tiny_emission_case(dtype)
    batch = build_batch([plan], SPEC, shape=SMALL)
    ref = log_domain_reference(SPEC, plan, params)
    T, M = 3, 4
    atol = 1e-5 if dtype == F32 else 1e-10
    paths = [filter_exact(params, batch, dtype=dtype)]
    if dtype == F32:
        paths += [filter_fast(params, batch, engine="xla"),
                  filter_fast(params, batch, engine="pallas", interpret=INTERPRET, block_plans=1)]
    for f in paths:
        np.testing.assert_allclose(_np(f.model_log_likelihood)[0, :M], ref["loglik"], rtol=1e-6, atol=atol)
        for key, got in (("f_low", f.p_low), ("f_up", f.p_up)):
            np.testing.assert_allclose(_np(got)[0, :T, 0], ref[key][:, 0], atol=atol, err_msg=key)
    assert float(paths[0].p_low[0, 1, 0]) > 0.5           # the rare symbols point at z = faulty
    s = smooth_exact(params, batch, dtype=dtype)
    np.testing.assert_allclose(_np(s.p_low)[0, :T, 0], ref["s_low"][:, 0], atol=atol)
    for v in [viterbi_exact(params, batch, dtype=dtype)] + ([viterbi_fast(params, batch, engine="xla")]
                                                             if dtype == F32 else []):
        np.testing.assert_allclose(float(v.log_prob[0]), ref["v_logp"].sum(), rtol=1e-6)
    _, ll = e_step(_as(params, dtype), batch, None, G, dtype)
    np.testing.assert_allclose(float(ll), ref["loglik"].sum(), rtol=1e-6)


# ---- probabilities never exceed 1 ---------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _default_plans():
    tr = sample(jax.random.key(0), SPEC, PARAMS, 256, min_objects=2, max_objects=2, steps_per_action=(20, 60),
                truncate_prob=0.0)
    return type(tr.batch)(*(None if x is None else np.asarray(x) for x in tr.batch))


def _in_unit_interval(*xs):
    for x in xs:
        x = np.asarray(x)
        assert x.dtype == np.float32
        assert np.all((x >= 0) & (x <= 1)), (int((x > 1).sum()), float(x.max()))


@pytest.mark.slow
def test_probabilities_never_exceed_one_float32():
    # P(u = faulty) was two rounded quotients and exceeded 1 by an ulp on hundreds of entries (issue 15)
    batch = _default_plans()
    f = filter_exact(PARAMS, batch)
    s = smooth_exact(PARAMS, batch)
    g = filter_fast(PARAMS, batch, engine="xla")
    _in_unit_interval(f.p_up, f.p_low, f.p_up_action_end, s.p_up, s.p_low, s.p_up_action, g.p_up, g.p_low,
                      g.p_up_action_end)
    assert float(np.asarray(f.p_up).max()) == 1.0          # the plans do saturate
    few = type(batch)(*(None if x is None else x[:32] for x in batch))
    p = filter_fast(PARAMS, few, engine="pallas", interpret=INTERPRET, block_plans=8)
    _in_unit_interval(p.p_up, p.p_low, p.p_up_action_end)
    # seed-47 style (issue 16): the filter's beliefs go straight into conditioning
    post = condition_on_action(f.p_up_action_end, batch, PARAMS, at="first")
    assert np.all(np.isfinite(np.asarray(post.marginal)))


# ---- saturated beliefs in isolation --------------------------------------------------------------------

def _two_failures():
    """Two plans of one pick_up(A) each with every related model showing strong symptoms."""
    sym = np.full((200, 4, 2), -1, np.int8)
    sym[:, :, 0] = 2
    sym[:, 0, 1] = 1
    plan = Plan((("A", "pin"),), (Action("pick_up", "A", 0, 200, "failure"),), sym)
    return build_batch([plan, plan], SPEC, shape=SMALL)


def test_condition_on_action_clips_rounding_and_refuses_invalid():
    batch = _two_failures()
    probs = np.zeros(np.shape(batch.related), np.float32)
    probs[np.asarray(batch.related)] = 0.5
    over = np.nextafter(np.float32(1), np.float32(2))          # 1.0000001: what filter_exact once returned
    probs[0, 0, :] = np.where(np.asarray(batch.related)[0, 0], over, 0)
    probs[1, 0, 1] = -np.float32(1e-8)
    post = condition_on_action(probs, batch, PARAMS, at=0)
    want = condition_on_action(np.clip(probs, 0, 1), batch, PARAMS, at=0)
    for a, b in zip(post, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ranked = rank_candidates(probs, batch, at=0)
    assert float(np.asarray(ranked.probability).max()) == 1.0
    for bad in (np.nan, 1.1, -0.01):
        p = probs.copy()
        p[0, 0, 1] = bad
        with pytest.raises(ValueError, match=r"probs: probabilities of related models must be finite and in \[0, 1\]"):
            condition_on_action(p, batch, PARAMS, at=0)
        with pytest.raises(ValueError, match="probs"):
            rank_candidates(p, batch, at=0)
    noisy_or_posterior([[over]], [[True]], [1], [[0.5]], 0.1)
    with pytest.raises(ValueError, match="prior"):
        noisy_or_posterior([[1.1]], [[True]], [1], [[0.5]], 0.1)


def test_ties_at_one_are_broken_by_log_odds_then_model_index_and_counted():
    batch = _two_failures()
    f = filter_exact(PARAMS, batch)
    f64 = filter_exact(PARAMS, batch, dtype=F64)
    rel = np.asarray(batch.related)[0, 0]
    p = np.asarray(f.p_up_action_end)[0, 0]
    assert np.sum(rel & (p == 1.0)) >= 2                       # float32 saturates: a false tie at 1.0
    plain = rank_candidates(f.p_up_action_end, batch, at=0)
    tied = int(np.asarray(plain.tied_at_top)[0])
    assert tied == np.sum(rel & (p == 1.0))
    top = np.flatnonzero(rel & (p == 1.0))
    np.testing.assert_array_equal(np.asarray(plain.rank)[0, top], np.arange(tied))   # ties: model index
    by_odds = rank_candidates(f.p_up_action_end, batch, at=0, log_odds=f.log_odds_action_end)
    assert int(np.asarray(by_odds.tied_at_top)[0]) == 1
    # the order the log-odds give is the float64 order (whose probabilities still differ below 1)
    lo64 = np.asarray(f64.log_odds_action_end)[0, 0]
    want = np.argsort(np.where(rel, -lo64, np.inf), kind="stable")[:rel.sum()]
    np.testing.assert_array_equal(np.argsort(np.where(rel, np.asarray(by_odds.rank)[0], 99))[:rel.sum()], want)
    np.testing.assert_allclose(np.asarray(f.log_odds_action_end)[0, 0][rel], lo64[rel], rtol=1e-5)
    none = rank_candidates(f.p_up_action_end, batch._replace(action_status=np.zeros_like(batch.action_status)))
    assert int(np.asarray(none.tied_at_top)[0]) == 0


# ---- bad parameters and options at the entry points (issue 14 item 5) ------------------------------------

def _entry_points():
    batch = build_batch([_long_action(3)], SPEC, shape=SMALL)
    state = init_filter_state(PARAMS, jnp.asarray(batch.model_group))
    return batch, {
        "filter_exact": lambda p: filter_exact(p, batch),
        "smooth_exact": lambda p: smooth_exact(p, batch),
        "viterbi_exact": lambda p: viterbi_exact(p, batch),
        "filter_fast": lambda p: filter_fast(p, batch, engine="xla"),
        "viterbi_fast": lambda p: viterbi_fast(p, batch, engine="xla"),
        "paper_posterior": lambda p: paper_posterior(p, batch),
        "init_filter_state": lambda p: init_filter_state(p, jnp.asarray(batch.model_group)),
        "filter_update": lambda p: filter_update(p, state, batch.model_group, batch.symbols[:, 0],
                                                 batch.active[:, 0], batch.boundary[:, 0]),
        "filter_exact_sharded": lambda p: filter_exact_sharded(p, batch, batch_mesh(jax.devices()[:2])),
    }


def _broken(field, index, value, device=False):
    x = np.array(getattr(PARAMS, field), np.float64)
    x[index] = value
    p = PARAMS._replace(**{field: x})
    return _as(p, F32) if device else p


BAD = [("A_up", (2, 1, 0), np.nan, r"params\.A_up\[group 2\]\[1\]: row .* NaN or inf; use finite"),
       ("A_low", (1, 0, 1, 1), -0.1, r"params\.A_low\[group 1\]\[0\]\[1\]: row .* negative entries"),
       ("pi_up", (0, 1), 0.5, r"params\.pi_up\[group 0\]: row .* sums to 1\.4, not 1; normalise the row"),
       ("emission", (3, 0, 1, 0), 0.3, r"params\.emission\[group 3\]\[0\]\[1\]: row .* sums to 1\.2")]


@pytest.mark.parametrize("field,index,value,match", BAD)
def test_bad_parameter_values_are_refused_at_every_entry_point(field, index, value, match):
    _, entries = _entry_points()
    for device in (False, True):
        bad = _broken(field, index, value, device)
        for name, call in entries.items():
            with pytest.raises(ValueError, match=match):
                call(bad)


def test_checks_skip_traced_values_and_pass_good_ones():
    batch, entries = _entry_points()
    for call in entries.values():
        call(PARAMS)
        call(_as(PARAMS, F32))
    # under jit (internal callers, sharding) the values are tracers: no check, no error
    jitted = jax.jit(lambda p: filter_exact(p, batch).p_up)
    assert np.all(np.isfinite(np.asarray(jitted(_as(PARAMS, F32)))))
    jax.jit(lambda p: filter_fast(p, batch, engine="xla").p_up)(_as(PARAMS, F32))


def test_bad_method_and_out_dtype():
    batch, _ = _entry_points()
    with pytest.raises(ValueError, match=r"engine: 'bogus'; use one of 'auto', 'xla', 'pallas'"):
        filter_fast(PARAMS, batch, engine="bogus")
    with pytest.raises(ValueError, match="engine: 'bogus'"):
        viterbi_fast(PARAMS, batch, engine="bogus")
    for dt in (jnp.int8, "bogus", np.float64):
        with pytest.raises(ValueError, match="out_dtype: .* use jnp.float32 or jnp.bfloat16"):
            filter_fast(PARAMS, batch, engine="xla", out_dtype=dt)
    assert filter_fast(PARAMS, batch, engine="xla", out_dtype=jnp.bfloat16).p_up.dtype == jnp.bfloat16


def test_package_exports_what_its_docstring_lists():
    import re
    listed = set(re.findall(r":(?:func|class):`(\w+)`", hhmm_jax.__doc__))
    assert {"paper_posterior", "rank_candidates", "condition_on_action", "isolation_records", "sample",
            "count_states"} <= listed
    for name in listed:
        assert name in hhmm_jax.__all__ and hasattr(hhmm_jax, name), name


def test_noisy_or_marginals_never_leave_the_unit_interval_float32():
    """The failure-conditioned marginals are sums of subset probabilities: with one near-certain cause
    (a plan of the MJX fleet under its EM CPTs, seed 0) they summed to 1.0000001 in float32, and the
    metrics then refused the headline method's calibration."""
    import jax.numpy as jnp

    from hhmm_jax.isolation import noisy_or_posterior
    prior = np.array([[1.0, 8.0413469e-05, 1.8974493e-04, 1.3462026e-04, 0, 0]], np.float32)
    cand = np.array([[True, True, True, True, False, False]])
    post = noisy_or_posterior(prior, cand, np.array([1]), np.full((1, 6), 0.80000001), 0.019999999552965164,
                              r_max=16, dtype=jnp.float32)
    m = np.asarray(post.marginal)
    assert m.min() >= 0.0 and m.max() <= 1.0 and float(np.asarray(post.map_probability).max()) <= 1.0
    assert m[0, 0] == np.float32(1.0)
