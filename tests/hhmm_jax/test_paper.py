"""Paper mode (hhmm_jax.paper) against the plain NumPy reference, plus invariances."""

import numpy as np
import jax.numpy as jnp
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.params import HHMMParams, default_params, validate_params
from hhmm_jax.paper import paper_posterior
from hhmm_jax.spec import paper_spec

from tests.reference.paper import path_log_prob, reference_paper

SPEC = paper_spec()
SHAPE = (3, 32, 8, 8)          # one padded shape for the property tests: one compile per dtype
BIG_SHAPE = (4, 64, 16, 16)
CLASSES = SPEC.object_classes
FIELDS = ("lower_faulty", "upper_faulty", "action_upper_faulty", "action_max_lower")


def random_plan(rng, max_actions=6, max_len=4, missing=0.2):
    n_obj = int(rng.integers(1, 3))
    objects = tuple((name, CLASSES[int(rng.integers(len(CLASSES)))]) for name in "AB"[:n_obj])
    actions, t = [], 0
    n_act = int(rng.integers(1, max_actions + 1))
    for k in range(n_act):
        a_type = SPEC.action_types[int(rng.integers(4))]
        target = objects[int(rng.integers(n_obj))][0] if a_type != "move_to_loc" else "dest"
        length = int(rng.integers(1, max_len + 1))
        status = "failure" if rng.random() < 0.3 else "success"
        actions.append(Action(a_type, target, t, t + length, status))
        t += length
    plan = Plan(objects, tuple(actions), np.zeros((0,)))
    models = plan.models(SPEC)
    nsym = SPEC.n_symbols_table()[[mi.failure_type for mi in models]]     # [M, C]
    sym = np.full((t, len(models), SPEC.n_channels), -1, np.int8)
    for m in range(len(models)):
        for c in range(SPEC.n_channels):
            if nsym[m, c]:
                draw = rng.integers(0, nsym[m, c], size=t)
                draw[rng.random(t) < missing] = -1
                sym[:, m, c] = draw
    return Plan(objects, tuple(actions), sym)


def random_params(rng, zero_frac=0.0):
    """Dirichlet rows; with ``zero_frac`` some entries are structural zeros (a row keeps one non-zero)."""
    base = default_params(SPEC)
    G = len(SPEC.groups)

    def row(n):
        r = rng.dirichlet(np.ones(n))
        if zero_frac:
            kill = rng.random(n) < zero_frac
            kill[int(rng.integers(n))] = False
            r = np.where(kill, 0, r)
            r = r / r.sum()
        return r

    pi_up = np.stack([row(2) for _ in range(G)])
    A_up = np.stack([[row(2) for _ in range(2)] for _ in range(G)])
    pi_low = np.stack([[row(2) for _ in range(2)] for _ in range(G)])
    A_low = np.stack([[[row(2) for _ in range(2)] for _ in range(2)] for _ in range(G)])
    em = np.zeros_like(base.emission)
    nsym = SPEC.n_symbols_table()[SPEC.group_failure_type()]
    for g in range(G):
        for c in range(SPEC.n_channels):
            if nsym[g, c]:
                for z in range(2):
                    em[g, c, z, :nsym[g, c]] = row(nsym[g, c])
    p = HHMMParams(pi_up, A_up, pi_low, A_low, em, rng.random(G), np.asarray(0.05))
    validate_params(p, SPEC)
    return p


def check_labels(out, ref, tol):
    """Viterbi labels equal the reference's, or score the same (exact ties, e.g. 0,1,0 vs 0,0,1)."""
    lower, upper = np.asarray(out.lower_labels), np.asarray(out.upper_labels)
    np.testing.assert_array_equal(lower >= 0, ref["lower_labels"] >= 0)
    np.testing.assert_array_equal(upper >= 0, ref["upper_labels"] >= 0)
    for (b, m, k), (ls, lt, ll, s, e) in ref["lower_hmms"].items():
        got, want = list(lower[b, s:e, m]), list(ref["lower_labels"][b, s:e, m])
        if got != want:
            a, r = path_log_prob(ls, lt, ll, got), path_log_prob(ls, lt, ll, want)
            assert np.isfinite(r) and abs(a - r) <= tol * max(1, abs(r)), ((b, m, k), got, want, a, r)
    for (b, m), (ls, lt, ll, ks) in ref["upper_hmms"].items():
        got, want = list(upper[b, ks, m]), list(ref["upper_labels"][b, ks, m])
        if got != want:
            a, r = path_log_prob(ls, lt, ll, got), path_log_prob(ls, lt, ll, want)
            assert np.isfinite(r) and abs(a - r) <= tol * max(1, abs(r)), ((b, m), got, want, a, r)


def compare(out, ref, atol, label_tol=1e-9):
    for f in FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(out, f), np.float64), ref[f], atol=atol, rtol=0,
                                   err_msg=f)
    check_labels(out, ref, label_tol)


def make_case(seed, zero_frac=0.0, n_plans=3):
    rng = np.random.default_rng(seed)
    plans = [random_plan(rng) for _ in range(n_plans)]
    return plans, random_params(rng, zero_frac)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), zeros=st.sampled_from([0.0, 0.0, 0.3]))
def test_matches_reference_float64(seed, zeros):
    plans, params = make_case(seed, zeros)
    batch = build_batch(plans, SPEC, shape=SHAPE)
    out = paper_posterior(params, batch, dtype=jnp.float64)
    compare(out, reference_paper(batch, params), atol=1e-10)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_matches_reference_float32(seed):
    plans, params = make_case(seed)
    batch = build_batch(plans, SPEC, shape=SHAPE)
    out = paper_posterior(params, batch)
    assert out.upper_faulty.dtype == jnp.float32
    compare(out, reference_paper(batch, params), atol=1e-5, label_tol=1e-4)


def test_structural_zeros_never_nan():
    """Evidence of zero likelihood is ignored (documented fallback): finite, in [0, 1]."""
    rng = np.random.default_rng(7)
    plans = [random_plan(rng, missing=0.0) for _ in range(3)]
    params = random_params(rng, zero_frac=0.6)
    # Make the faulty state unable to emit the nominal symbol and ok unable to emit the others.
    em = np.array(params.emission)
    em[:, :, 0, 1:] = 0
    em[:, :, 0, 0] = (em[:, :, 0, 0] > -1)
    em[:, :, 1, 0] = 0
    nsym = SPEC.n_symbols_table()[SPEC.group_failure_type()]
    for g in range(em.shape[0]):
        for c in range(em.shape[1]):
            n = nsym[g, c]
            em[g, c, 0, n:] = 0
            if n:
                em[g, c, 1, 1:n] = 1.0 / (n - 1)
            em[g, c, 1, n:] = 0
    params = params._replace(emission=em,
                             pi_low=np.tile(np.array([[1.0, 0.0], [1.0, 0.0]]), (em.shape[0], 1, 1)))
    batch = build_batch(plans, SPEC, shape=SHAPE)
    ref = reference_paper(batch, params)
    for dt in (jnp.float32, jnp.float64):
        out = paper_posterior(params, batch, dtype=dt)
        for f in FIELDS:
            v = np.asarray(getattr(out, f))
            assert np.all(np.isfinite(v)) and v.min() >= 0 and v.max() <= 1, f
    compare(paper_posterior(params, batch, dtype=jnp.float64), ref, atol=1e-10)


def test_padding_does_not_change_answers():
    plans, params = make_case(11)
    small = paper_posterior(params, build_batch(plans, SPEC, shape=SHAPE), dtype=jnp.float64)
    # Pad plans, steps, actions and models; add a fourth (padded-shape) plan.
    big = paper_posterior(params, build_batch(plans + plans[:1], SPEC, shape=BIG_SHAPE), dtype=jnp.float64)
    B, T, K, M = SHAPE
    for f in small._fields:
        a, b = np.asarray(getattr(small, f)), np.asarray(getattr(big, f))
        if f in ("action_upper_faulty", "action_max_lower", "upper_labels"):
            np.testing.assert_allclose(b[:B, :K, :M], a, atol=1e-12, err_msg=f)
            assert np.all(b[:B, K:] == (-1 if f == "upper_labels" else 0))
        else:
            np.testing.assert_allclose(b[:B, :T, :M], a, atol=1e-12, err_msg=f)
            assert np.all(b[:B, T:] == (-1 if f == "lower_labels" else 0))
        assert np.all(b[:B, ..., M:] == (-1 if f.endswith("labels") else 0))


def test_permuting_plans_permutes_answers():
    plans, params = make_case(5)
    perm = [2, 0, 1]
    out = paper_posterior(params, build_batch(plans, SPEC, shape=SHAPE), dtype=jnp.float64)
    outp = paper_posterior(params, build_batch([plans[i] for i in perm], SPEC, shape=SHAPE),
                           dtype=jnp.float64)
    for f in out._fields:
        np.testing.assert_allclose(np.asarray(getattr(outp, f)), np.asarray(getattr(out, f))[perm[:3]],
                                   atol=1e-12, err_msg=f)


def test_paper_semantics_by_hand():
    """One model, one action of one step, no symbols: values by hand."""
    params = default_params(SPEC)
    plan = Plan((("A", "pin"),), (Action("move_to_loc", "dest", 0, 1, "failure"),),
                np.full((1, 4, SPEC.n_channels), -1, np.int8))
    batch = build_batch([plan], SPEC)
    out = paper_posterior(params, batch, dtype=jnp.float64)
    m = list(m.name for m in plan.models(SPEC)).index("localization")
    g = SPEC.groups.index("localization")
    pred = params.pi_up[g]
    start = pred @ params.pi_low[g]
    mk = start[1]
    post = pred * np.array([1 - mk, mk])
    post = post / post.sum()
    assert np.isclose(out.action_max_lower[0, 0, m], mk)
    assert np.isclose(out.action_upper_faulty[0, 0, m], post[1])
    assert np.isclose(out.upper_faulty[0, 0, m], post[1])
    # The vision model is passive: it stays at pi_up.
    v = 0
    assert np.isclose(out.upper_faulty[0, 0, v], params.pi_up[SPEC.groups.index("vision"), 1])
    assert out.lower_labels[0, 0, v] == -1 and out.upper_labels[0, 0, v] == -1


def test_long_plan_is_stable():
    rng = np.random.default_rng(3)
    T = 100_000
    objects = (("A", "pin"), ("B", "small_ball"))
    types = ["move_to_obj", "pick_up", "move_to_loc", "put_down"]
    actions, t, k = [], 0, 0
    while t < T:
        length = min(int(rng.integers(50, 400)), T - t)
        a = types[k % 4]
        actions.append(Action(a, "A" if (k // 4) % 2 == 0 else "B", t, t + length, "success"))
        t += length
        k += 1
    models = Plan(objects, (), None).models(SPEC)
    nsym = SPEC.n_symbols_table()[[mi.failure_type for mi in models]]
    sym = np.where(nsym[None] > 0, rng.integers(0, 2, size=(T, len(models), SPEC.n_channels)), -1)
    plan = Plan(objects, tuple(actions), sym.astype(np.int8))
    batch = build_batch([plan], SPEC)
    out = paper_posterior(default_params(SPEC), batch)
    for f in FIELDS:
        v = np.asarray(getattr(out, f))
        assert np.all(np.isfinite(v)) and v.min() >= 0 and v.max() <= 1, f
    assert np.asarray(out.lower_labels)[0, :T][np.asarray(batch.active)[0, :T]].min() >= 0


def test_boundary_errors():
    plans, params = make_case(1)
    batch = build_batch(plans, SPEC, shape=SHAPE)
    with pytest.raises(ValueError, match="dtype"):
        paper_posterior(params, batch, dtype=jnp.int32)
    bad = params._replace(emission=np.asarray(params.emission)[:, :1])
    with pytest.raises(ValueError, match="params.emission"):
        paper_posterior(bad, batch)
    with pytest.raises(TypeError, match=r"arguments are \(params, batch\)"):
        paper_posterior(batch, params)                  # the order before issue 15
    with pytest.raises(ValueError, match="batch.model_group"):
        paper_posterior(params._replace(pi_up=np.asarray(params.pi_up)[:1],
                                        emission=np.asarray(params.emission)[:1]), batch)


def test_online_step_form_matches_batch():
    import jax
    from hhmm_jax.chain import gather_model_params
    from hhmm_jax.paper import init_carry, paper_step, step_inputs, StepInput
    plans, params = make_case(21)
    batch = build_batch(plans, SPEC, shape=SHAPE)
    full = paper_posterior(params, batch, dtype=jnp.float64)
    tables = gather_model_params(params, batch.model_group, jnp.float64)
    xs = step_inputs(batch)
    step = jax.jit(paper_step)
    carry = init_carry(tables)
    for t in range(SHAPE[1]):
        carry, out = step(tables, carry, StepInput(*(x[t] for x in xs)))
        np.testing.assert_allclose(np.asarray(out.lower_faulty), np.asarray(full.lower_faulty)[:, t],
                                   atol=1e-12)
        valid = np.asarray(batch.step_mask)[:, t, None] & np.asarray(batch.model_mask)
        np.testing.assert_allclose(np.where(valid, np.asarray(out.upper_faulty), 0),
                                   np.asarray(full.upper_faulty)[:, t], atol=1e-12)
