"""Isolation: ranked lists, the noisy-OR posterior against brute force, records."""

import itertools

import numpy as np
import jax.numpy as jnp
import pytest
from hypothesis import given, settings, strategies as st

from hhmm_jax.batch import Action, Plan, build_batch, model_names
from hhmm_jax.isolation import (condition_on_action, condition_sequentially, isolation_records,
                                noisy_or_posterior, rank_candidates, select_action)
from hhmm_jax.params import default_params
from hhmm_jax.spec import paper_spec

SPEC = paper_spec()


# ---- brute force, written plainly --------------------------------------------------------------

def brute_force(p, cand, c, leak, failed, with_subsets=False):
    """Posterior over all 2^M assignments by Bayes' rule; returns (marginals, map set, map prob, Z)."""
    M = len(p)
    post = {}
    for u in itertools.product([0, 1], repeat=M):
        prior = 1.0
        for i in range(M):
            prior *= p[i] if u[i] else 1 - p[i]
        survive = 1.0
        for i in range(M):
            if cand[i] and u[i]:
                survive *= 1 - c[i]
        p_success = (1 - leak) * survive
        post[u] = prior * ((1 - p_success) if failed else p_success)
    z = sum(post.values())
    post = {u: v / z for u, v in post.items()}
    marg = np.array([sum(v for u, v in post.items() if u[i]) for i in range(M)])
    # MAP over the candidates' subsets (non-candidates marginalised out).
    subsets = {}
    for u, v in post.items():
        key = tuple(u[i] if cand[i] else 0 for i in range(M))
        subsets[key] = subsets.get(key, 0) + v
    best = max(subsets, key=subsets.get)
    if with_subsets:
        return marg, np.array(best, bool), subsets[best], z, subsets
    return marg, np.array(best, bool), subsets[best], z


probs01 = st.floats(0.01, 0.99)
# Leak 0 exactly or a normal float (XLA on CPU flushes subnormals to zero).
leaks = st.one_of(st.just(0.0), st.floats(1e-6, 0.5))


@settings(max_examples=40, deadline=None)
@given(data=st.data(), M=st.integers(1, 4), failed=st.booleans(), leak=leaks)
def test_noisy_or_matches_bayes_over_all_assignments(data, M, failed, leak):
    p = np.array(data.draw(st.lists(probs01, min_size=M, max_size=M)))
    c = np.array(data.draw(st.lists(probs01, min_size=M, max_size=M)))
    cand = np.array(data.draw(st.lists(st.booleans(), min_size=M, max_size=M)))
    out = noisy_or_posterior(p[None], cand[None], np.array([1 if failed else 0]), c[None], leak,
                             r_max=4, dtype=jnp.float64)
    if failed and leak == 0 and not cand.any():
        # A failure with no possible cause: zero evidence, the documented fallback keeps the prior.
        assert bool(out.evidence_impossible[0])
        np.testing.assert_allclose(np.asarray(out.marginal)[0], p, atol=1e-12)
        return
    marg, best, best_p, z, subsets = brute_force(p, cand, c, leak, failed, with_subsets=True)
    np.testing.assert_allclose(np.asarray(out.marginal)[0], marg, atol=1e-10)
    np.testing.assert_allclose(float(out.evidence_probability[0]), z, atol=1e-12)
    np.testing.assert_allclose(float(out.map_probability[0]), best_p, atol=1e-10)
    # The reported MAP set is a best set (ties allowed) and lies within the candidates.
    got = tuple(int(v) for v in np.asarray(out.map_set)[0])
    assert np.all(np.asarray(out.map_set)[0] <= cand)
    np.testing.assert_allclose(subsets[got], best_p, atol=1e-10)
    assert np.all((0 <= np.asarray(out.marginal)) & (np.asarray(out.marginal) <= 1))
    assert not bool(out.evidence_impossible[0])


def test_single_candidate_closed_form():
    p, c, leak = 0.3, 0.8, 0.1
    # failure: P(u=1 | fail) = p (1 - (1-l)(1-c)) / (p (1 - (1-l)(1-c)) + (1-p) l)
    num = p * (1 - (1 - leak) * (1 - c))
    expected = num / (num + (1 - p) * leak)
    out = noisy_or_posterior([[p]], [[True]], [1], [[c]], leak, dtype=jnp.float64)
    assert np.isclose(float(out.marginal[0, 0]), expected, atol=1e-12)
    assert np.isclose(float(out.evidence_probability[0]), num + (1 - p) * leak)
    # success: P(u=1 | ok) = p (1-l)(1-c) / (p (1-l)(1-c) + (1-p)(1-l))
    num_s = p * (1 - leak) * (1 - c)
    expected_s = num_s / (num_s + (1 - p) * (1 - leak))
    out = noisy_or_posterior([[p]], [[True]], [0], [[c]], leak, dtype=jnp.float64)
    assert np.isclose(float(out.marginal[0, 0]), expected_s, atol=1e-12)
    assert expected_s < p < expected


def test_zero_leak_certain_cause():
    out = noisy_or_posterior([[0.2]], [[True]], [1], [[1.0]], 0.0, dtype=jnp.float64)
    assert float(out.marginal[0, 0]) == 1.0
    assert bool(out.map_set[0, 0]) and float(out.map_probability[0]) == 1.0


def test_impossible_evidence_falls_back_to_prior():
    out = noisy_or_posterior([[0.0, 0.0]], [[True, True]], [1], [[0.5, 0.5]], 0.0, dtype=jnp.float64)
    assert bool(out.evidence_impossible[0])
    np.testing.assert_allclose(np.asarray(out.marginal), [[0.0, 0.0]])
    assert np.all(np.isfinite(np.asarray(out.marginal)))


@settings(max_examples=30, deadline=None)
@given(data=st.data(), M=st.integers(1, 4), leak=leaks)
def test_success_lowers_and_failure_raises(data, M, leak):
    p = np.array(data.draw(st.lists(probs01, min_size=M, max_size=M)))
    c = np.array(data.draw(st.lists(probs01, min_size=M, max_size=M)))
    cand = np.ones(M, bool)
    ok = noisy_or_posterior(p[None], cand[None], [0], c[None], leak, r_max=4, dtype=jnp.float64)
    assert np.all(np.asarray(ok.marginal)[0] <= p + 1e-12)
    bad = noisy_or_posterior(p[None], cand[None], [1], c[None], leak, r_max=4, dtype=jnp.float64)
    if leak < 1:
        assert np.all(np.asarray(bad.marginal)[0] >= p - 1e-12)
    none = noisy_or_posterior(p[None], cand[None], [2], c[None], leak, r_max=4, dtype=jnp.float64)
    np.testing.assert_allclose(np.asarray(none.marginal)[0], p, atol=1e-12)


def test_float32_default_close_to_float64():
    rng = np.random.default_rng(0)
    p, c = rng.random((5, 4)), rng.random((5, 4))
    cand = rng.random((5, 4)) < 0.7
    st_ = np.array([1, 0, 1, 0, 1])
    a = noisy_or_posterior(p, cand, st_, c, 0.05, dtype=jnp.float32)
    b = noisy_or_posterior(p, cand, st_, c, 0.05, dtype=jnp.float64)
    assert a.marginal.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(a.marginal), np.asarray(b.marginal), atol=1e-5)


# ---- batches -----------------------------------------------------------------------------------

def two_object_plan(statuses):
    types = [("move_to_obj", "A"), ("pick_up", "A"), ("move_to_loc", "dest"), ("put_down", "A"),
             ("move_to_obj", "B"), ("pick_up", "B")]
    acts = [Action(t, x, 2 * k, 2 * k + 2, s) for k, ((t, x), s) in enumerate(zip(types, statuses))]
    objects = (("A", "pin"), ("B", "beach_ball"))
    M = len(Plan(objects, (), None).models(SPEC))
    return Plan(objects, tuple(acts), np.full((2 * len(acts), M, SPEC.n_channels), -1, np.int8))


@pytest.fixture(scope="module")
def plans_batch():
    plans = [two_object_plan(["success", "failure", "success", "success", "success", "failure"]),
             two_object_plan(["success"] * 6),
             two_object_plan(["failure", "success", "success", "success", "success", "running"])]
    batch = build_batch(plans, SPEC)
    rng = np.random.default_rng(1)
    probs = rng.random(np.asarray(batch.related).shape)
    return plans, batch, probs


def test_select_first_last_index(plans_batch):
    plans, batch, _ = plans_batch
    first, last = select_action(batch, "first"), select_action(batch, "last")
    assert first.action_index.shape == (4,)          # B is padded to 4: plan 3 is padding
    np.testing.assert_array_equal(first.action_index, [1, -1, 0, -1])
    np.testing.assert_array_equal(last.action_index, [5, -1, 0, -1])
    np.testing.assert_array_equal(first.found, [True, False, True, False])
    explicit = select_action(batch, 3)
    np.testing.assert_array_equal(explicit.action_index, [3, 3, 3, -1])
    np.testing.assert_array_equal(explicit.found, [True, True, True, False])
    with pytest.raises(ValueError, match=r"at\[0\]"):
        select_action(batch, 7)
    with pytest.raises(ValueError, match="at"):
        select_action(batch, "middle")


def test_rank_candidates(plans_batch):
    plans, batch, probs = plans_batch
    r = rank_candidates(probs, batch, "last", theta=0.4)
    related = np.asarray(batch.related)
    for b in range(3):
        k = int(r.action_index[b])
        if k < 0:
            assert not r.found[b] and not np.asarray(r.candidate)[b].any()
            assert np.all(np.asarray(r.rank)[b] == -1)
            continue
        cand = np.asarray(r.candidate)[b]
        np.testing.assert_array_equal(cand, related[b, k])
        ranks = np.asarray(r.rank)[b]
        order = np.argsort(ranks[cand])
        ps = probs[b, k][cand][order]
        assert np.all(np.diff(ps) <= 0), "ranks must sort probabilities descending"
        assert sorted(ranks[cand]) == list(range(cand.sum()))
        np.testing.assert_array_equal(np.asarray(r.over_threshold)[b], cand & (probs[b, k] >= 0.4))
    # theta = 0 lists every candidate; theta = 1 lists only certain ones.
    assert np.array_equal(np.asarray(rank_candidates(probs, batch, "last", 0.0).over_threshold),
                          np.asarray(r.candidate))
    assert not np.asarray(rank_candidates(probs, batch, "last", 1.0).over_threshold).any()
    with pytest.raises(ValueError, match="theta"):
        rank_candidates(probs, batch, "last", theta=1.5)
    with pytest.raises(ValueError, match="probs"):
        rank_candidates(probs[:, :2], batch)


def test_rank_every(plans_batch):
    plans, batch, probs = plans_batch
    r = rank_candidates(probs, batch, "every", theta=0.5)
    K = probs.shape[1]
    assert np.asarray(r.rank).shape == probs.shape
    np.testing.assert_array_equal(np.asarray(r.found)[0, :6], [0, 1, 0, 0, 0, 1])
    single = rank_candidates(probs, batch, 1, theta=0.5)
    np.testing.assert_array_equal(np.asarray(r.rank)[0, 1], np.asarray(single.rank)[0])
    assert not np.asarray(r.candidate)[1].any()
    assert np.asarray(r.found).shape == (4, K)   # B padded to 4


def test_condition_on_action_matches_brute_force(plans_batch):
    plans, batch, probs = plans_batch
    params = default_params(SPEC)
    rng = np.random.default_rng(2)
    params = params._replace(cause_strength=rng.random(len(SPEC.groups)), leak=np.asarray(0.07))
    post = condition_on_action(probs, batch, params, "last", dtype=jnp.float64)
    assert not post.found[1] and float(post.map_probability[1]) == 0
    assert not np.asarray(post.map_set)[1].any()
    for b in (0, 2):
        k = int(post.action_index[b])
        cand = np.asarray(batch.related)[b, k]
        c = params.cause_strength[np.asarray(batch.model_group)[b]]
        idx = np.flatnonzero(cand)
        marg, best, best_p, z = brute_force(probs[b, k, idx], np.ones(len(idx), bool), c[idx],
                                            0.07, True)
        np.testing.assert_allclose(np.asarray(post.marginal)[b, idx], marg, atol=1e-10)
        np.testing.assert_allclose(float(post.map_probability[b]), best_p, atol=1e-10)
        np.testing.assert_allclose(float(post.evidence_probability[b]), z, atol=1e-12)
    # explicit index on a successful action: negative evidence.
    ok = condition_on_action(probs, batch, params, 0, dtype=jnp.float64)
    cand = np.asarray(ok.candidate) & (np.asarray(batch.action_status)[:, :1] == 0)
    assert cand.sum() >= 4
    assert np.all(np.asarray(ok.marginal)[cand] <= probs[:, 0][cand] + 1e-12)
    with pytest.raises(ValueError, match="r_max"):
        condition_on_action(probs, batch, params, "last", r_max=2)


def test_sequential_exact_for_one_action_and_disjoint():
    # One action: sequential == single-action posterior.
    plan = Plan((("A", "pin"),), (Action("pick_up", "A", 0, 2, "failure"),),
                np.full((2, 4, SPEC.n_channels), -1, np.int8))
    batch = build_batch([plan], SPEC)
    params = default_params(SPEC)
    rng = np.random.default_rng(4)
    probs = rng.random(np.asarray(batch.related).shape)
    prior = probs[:, 0]
    seq = condition_sequentially(prior, batch, params, dtype=jnp.float64)
    one = condition_on_action(probs, batch, params, 0, dtype=jnp.float64)
    cand = np.asarray(one.candidate)
    np.testing.assert_allclose(np.asarray(seq.marginal)[cand], np.asarray(one.marginal)[cand], atol=1e-12)
    # Disjoint related sets (put_down: gripper; move_to_loc: localization): exact joint by brute force.
    plan = Plan((("A", "pin"),), (Action("put_down", "A", 0, 1, "failure"),
                                  Action("move_to_loc", "d", 1, 2, "success"),
                                  Action("put_down", "A", 2, 3, "failure")),
                np.full((3, 4, SPEC.n_channels), -1, np.int8))
    batch = build_batch([plan], SPEC)
    names = model_names([plan], SPEC)[0]
    prior = np.zeros((1, np.asarray(batch.model_mask).shape[1]))
    prior[0, :4] = [0.1, 0.2, 0.3, 0.4]
    seq = condition_sequentially(prior, batch, params, dtype=jnp.float64)
    c = params.cause_strength[np.asarray(batch.model_group)[0, :4]]
    rel = np.asarray(batch.related)[0, :3, :4]
    status = [1, 0, 1]
    leak = float(params.leak)
    joint = {}
    for u in itertools.product([0, 1], repeat=4):
        w = np.prod([prior[0, i] if u[i] else 1 - prior[0, i] for i in range(4)])
        for k in range(3):
            surv = (1 - leak) * np.prod([1 - c[i] for i in range(4) if rel[k, i] and u[i]])
            w *= (1 - surv) if status[k] else surv
        joint[u] = w
    z = sum(joint.values())
    marg = [sum(v for u, v in joint.items() if u[i]) / z for i in range(4)]
    np.testing.assert_allclose(np.asarray(seq.marginal)[0, :4], marg, atol=1e-12)
    g = names.index("gripper")
    assert seq.per_action[0, 0, g] > prior[0, g]
    assert np.all(np.asarray(seq.evidence_probability)[0, 3:] == 1)


def test_records(plans_batch):
    plans, batch, probs = plans_batch
    r = rank_candidates(probs, batch, "last", theta=0.5)
    post = condition_on_action(probs, batch, default_params(SPEC), "last")
    recs = isolation_records(r, plans, SPEC, posterior=post)
    assert len(recs) == 3 and recs[1] == []
    names = model_names(plans, SPEC)
    for b in (0, 2):
        k = int(r.action_index[b])
        assert [d["rank"] for d in recs[b]] == list(range(1, len(recs[b]) + 1))
        assert all(d["action"] == k for d in recs[b])
        ps = [d["probability"] for d in recs[b]]
        assert ps == sorted(ps, reverse=True)
        for d in recs[b]:
            m = names[b].index(d["model"])
            assert np.isclose(d["probability"], probs[b, k, m])
            assert d["over_threshold"] == (probs[b, k, m] >= 0.5)
            assert 0 <= d["posterior"] <= 1
            if d["model"].startswith("vision"):
                assert d["object"] == d["model"][7]
            else:
                assert d["object"] is None
    # plan 0 fails at pick_up(B): vision(B), localization, gripper, external.
    assert sorted(d["model"] for d in recs[0]) == ["external", "gripper", "localization", "vision(B)"]
    by_names = isolation_records(r, names=names)
    assert [[d["model"] for d in x] for x in by_names] == [[d["model"] for d in x] for x in recs]
    every = isolation_records(rank_candidates(probs, batch, "every"), plans, SPEC)
    assert sorted({d["action"] for d in every[0]}) == [1, 5]
    with pytest.raises(ValueError, match="names"):
        isolation_records(r)


def test_boundary_validation(plans_batch):
    plans, batch, probs = plans_batch
    params = default_params(SPEC)
    with pytest.raises(ValueError, match="probs"):
        rank_candidates(probs * 3, batch)
    with pytest.raises(ValueError, match="theta"):
        rank_candidates(probs, batch, theta=-0.1)
    with pytest.raises(ValueError, match="theta"):
        rank_candidates(probs, batch, theta=float("nan"))
    with pytest.raises(ValueError, match="params.leak"):
        condition_on_action(probs, batch, params._replace(leak=np.asarray(1.5)))
    with pytest.raises(ValueError, match="params.cause_strength"):
        condition_on_action(probs, batch, params._replace(cause_strength=-params.cause_strength))
    with pytest.raises(ValueError, match="prior"):
        condition_sequentially(probs[:, 0, :3], batch, params)
    with pytest.raises(ValueError, match="leak"):
        noisy_or_posterior([[0.5]], [[True]], [1], [[0.5]], 2.0)
    with pytest.raises(ValueError, match="status"):
        noisy_or_posterior([[0.5]], [[True]], [1, 0], [[0.5]], 0.1)
    with pytest.raises(TypeError, match="batch"):
        rank_candidates(probs, dict(batch._asdict()))
