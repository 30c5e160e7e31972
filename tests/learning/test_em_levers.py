"""EM levers: centred Dirichlet MAP (brute-force oracle), tying, restarts, semi-supervised labels, noisy-OR."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from experiments import metrics as M
from hhmm_jax.params import default_params
from hhmm_jax.sampling import reference_spec, sample
from hhmm_jax.spec import paper_spec
from learning.counting import estimate_noisy_or, estimate_noisy_or_soft, fit_supervised, label_counts
from learning.em import (DEFAULT_EM_SETTING, EM_SETTINGS, DirichletPrior, em_settings, fit_em, label_fraction,
                         restart_inits)
from learning.flat import flat_batch, flat_params, flat_spec, flat_view
from hhmm_jax.counts import Counts
from hhmm_jax.params import CPT_FIELDS
from learning.stats import pseudo_counts, structure_mask

FLAT = flat_spec(3)
REF = reference_spec()


def _np(tr):
    return tr._replace(batch=type(tr.batch)(*(np.asarray(x) for x in tr.batch)),
                       labels=type(tr.labels)(*(np.asarray(x) for x in tr.labels)))


def _brute_loglik(start, trans, emis, y):
    """log P(y) of a 2-state HMM by enumerating every hidden path (NumPy)."""
    tot = 0.0
    for seq in y:
        p = 0.0
        for z in itertools.product((0, 1), repeat=len(seq)):
            q = start[z[0]] * emis[z[0], seq[0]]
            for t in range(1, len(seq)):
                q *= trans[z[t - 1], z[t]] * emis[z[t], seq[t]]
            p += q
        tot += np.log(p)
    return tot


def _brute_log_posterior(start, trans, emis, y, centre, s):
    """Log-likelihood plus ``sum_rows s m_r log theta_r`` (the Dirichlet(1 + s m) log density, no constant)."""
    c_start, c_trans, c_emis = centre
    lp = (s * c_start * np.log(start)).sum() + (s * c_trans * np.log(trans)).sum() + (s * c_emis * np.log(emis)).sum()
    return _brute_loglik(start, trans, emis, y) + lp


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def test_centred_map_em_is_a_maximum_of_the_brute_force_posterior():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 3, size=(5, 4))
    centre = (np.array([0.8, 0.2]), np.array([[0.9, 0.1], [0.3, 0.7]]), np.array([[0.7, 0.2, 0.1], [0.2, 0.3, 0.5]]))
    s = 6.0
    init = flat_params(*centre)
    res = fit_em(init, flat_batch(y, spec=FLAT), FLAT, tol=0.0, max_iter=400, reorder=False, dtype=jnp.float64,
                 prior=DirichletPrior(strength=s))
    got = flat_view(res.params)
    want_lp = _brute_log_posterior(*got, y, centre, s)
    # the rows the data never reach (u = faulty) and pi_up / A_up add a constant to the reported objective
    const = float(res.final_log_posterior) - want_lp
    np.testing.assert_allclose(float(res.final_log_likelihood), _brute_loglik(*got, y), atol=1e-8)

    def neg(x):
        st, tr, em = _softmax(x[:2]), _softmax(x[2:6].reshape(2, 2)), _softmax(x[6:].reshape(2, 3))
        return -_brute_log_posterior(st, tr, em, y, centre, s)

    x0 = np.concatenate([np.log(got[0]), np.log(got[1]).ravel(), np.log(got[2]).ravel()])
    opt = minimize(neg, x0, method="BFGS", options={"gtol": 1e-9})
    assert -opt.fun <= want_lp + 1e-6            # EM's fixed point: no better posterior nearby
    for a, b in zip(got, (_softmax(opt.x[:2]), _softmax(opt.x[2:6].reshape(2, 2)), _softmax(opt.x[6:].reshape(2, 3)))):
        np.testing.assert_allclose(a, b, atol=1e-4)
    # the constant is the log prior of the fixed rows: pi_up = [1, 0], A_up = I (log 1 = 0) and u = faulty rows
    fixed = s * 0.5 * np.log(0.5) * 2 + s * 0.5 * np.log(0.5) * 4
    np.testing.assert_allclose(const, fixed, atol=1e-8)


def test_centred_prior_closed_form_on_labelled_data():
    """Fully clamped EM and counting both give (n + s m) / (N + s) per row, m the centre's row."""
    tr = _np(sample(jax.random.key(3), REF, default_params(REF), 30))
    hand = default_params(REF)
    centre = hand._replace(pi_up=np.tile([0.6, 0.4], (len(REF.groups), 1)))
    prior = DirichletPrior(strength={"pi_up": 20.0, "emission": 7.0}, centre=centre, flat=0.5)
    n = label_counts(tr, REF, dtype=jnp.float64)
    st = structure_mask(hand, REF)
    sup = fit_supervised(tr, REF, hand, prior=prior).params
    em = fit_em(hand, tr.batch, REF, labels=tr.labels, prior=prior, max_iter=1, tol=0.0, reorder=False,
                dtype=jnp.float64).params
    for f in CPT_FIELDS:
        s = {"pi_up": 20.0, "emission": 7.0}.get(f, 0.0)
        m = np.where(getattr(st, f), getattr(centre, f), 0.0)
        m = m / np.maximum(m.sum(-1, keepdims=True), 1e-300)
        c = np.where(getattr(st, f), np.asarray(getattr(n, f)), 0.0)
        a = np.where(getattr(st, f), s * m + 0.5, 0.0)
        seen = c.sum(-1, keepdims=True) > 0
        want = np.where(seen, (c + a) / np.maximum((c + a).sum(-1, keepdims=True), 1e-300), getattr(hand, f))
        np.testing.assert_allclose(np.asarray(getattr(sup, f)), want, atol=1e-10, err_msg=f)
        np.testing.assert_allclose(np.asarray(getattr(em, f)), want, atol=1e-9, err_msg=f)


def test_flat_number_prior_is_unchanged_and_equals_its_explicit_forms():
    tr = _np(sample(jax.random.key(4), REF, default_params(REF), 12))
    hand = default_params(REF)
    kw = dict(max_iter=4, tol=0.0, dtype=jnp.float64)
    a = fit_em(hand, tr.batch, REF, prior=1.0, **kw).params
    b = fit_em(hand, tr.batch, REF, prior=DirichletPrior(strength=0.0, flat=1.0), **kw).params
    c = fit_em(hand, tr.batch, REF, prior=pseudo_counts(structure_mask(hand, REF), 1.0), **kw).params
    for f in CPT_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(c, f)))


def test_strong_prior_on_one_field_pins_it_to_the_centre():
    tr = _np(sample(jax.random.key(5), REF, default_params(REF), 20))
    init = default_params(REF)._replace(pi_up=np.tile([0.7, 0.3], (len(REF.groups), 1)))
    res = fit_em(init, tr.batch, REF, prior=DirichletPrior({"pi_up": 1e9}), max_iter=5, tol=0.0, reorder=False,
                 dtype=jnp.float64)
    np.testing.assert_allclose(np.asarray(res.params.pi_up), init.pi_up, atol=1e-6)
    assert np.abs(np.asarray(res.params.emission) - init.emission).max() > 1e-3     # the rest still learns


def test_tied_fields_pool_counts_over_groups():
    tr = _np(sample(jax.random.key(6), REF, default_params(REF), 30))
    hand = default_params(REF)
    em = fit_em(hand, tr.batch, REF, labels=tr.labels, tie=("A_low",), max_iter=1, tol=0.0, reorder=False,
                dtype=jnp.float64).params
    n = np.asarray(label_counts(tr, REF, dtype=jnp.float64).A_low).sum(0)
    want = n / n.sum(-1, keepdims=True)
    for g in range(len(REF.groups)):
        np.testing.assert_allclose(np.asarray(em.A_low)[g], want, atol=1e-9)
    # untied fields keep their own rows
    assert np.abs(np.diff(np.asarray(em.pi_up), axis=0)).max() > 1e-6


def test_restarts_pick_the_best_log_posterior_and_are_reproducible():
    tr = _np(sample(jax.random.key(7), REF, default_params(REF), 12))
    hand = default_params(REF)
    kw = dict(max_iter=6, tol=0.0, dtype=jnp.float64, prior=1.0, reorder=False)
    r1 = fit_em(hand, tr.batch, REF, restarts=3, key=jax.random.key(0), **kw)
    r2 = fit_em(hand, tr.batch, REF, restarts=3, key=jax.random.key(0), **kw)
    lp = np.asarray(r1.restart_log_posteriors)
    assert lp.shape == (4,) and float(r1.final_log_posterior) == lp.max()
    np.testing.assert_array_equal(lp, np.asarray(r2.restart_log_posteriors))
    plain = fit_em(hand, tr.batch, REF, **kw)
    np.testing.assert_allclose(lp[0], float(plain.final_log_posterior), rtol=1e-12)
    assert plain.restart_log_posteriors is None
    # the starts differ from init, keep the structure's zeros and are stochastic rows
    init = hand._replace(A_up=np.tile([[1.0, 0.0], [0.02, 0.98]], (len(REF.groups), 1, 1)))
    starts = restart_inits(jax.random.key(1), init, structure_mask(init, REF), 2)
    for s in starts:
        assert np.all(s.A_up[:, 0, 1] == 0) and np.abs(s.emission - init.emission).max() > 1e-3
        for f in CPT_FIELDS:
            rows = np.asarray(getattr(s, f)).sum(-1)
            np.testing.assert_allclose(rows[rows > 0], 1.0, atol=1e-9)


def test_label_fraction_keeps_whole_plans():
    tr = _np(sample(jax.random.key(8), REF, default_params(REF), 50))
    lab, chosen = label_fraction(tr.labels, 0.1, jax.random.key(0))
    assert chosen.sum() == 5
    for f, x in zip(lab._fields, lab):
        full = np.asarray(getattr(tr.labels, f))
        np.testing.assert_array_equal(x[chosen], full[chosen])
        assert np.all(x[~chosen] == -1) and x.dtype == full.dtype
    assert label_fraction(tr.labels, 0.01, jax.random.key(0))[1].sum() == 1     # at least one plan
    assert label_fraction(tr.labels, 0.0, jax.random.key(0))[1].sum() == 0


def test_semi_supervised_em_with_every_plan_labelled_is_counting():
    tr = _np(sample(jax.random.key(9), REF, default_params(REF), 25))
    hand = default_params(REF)
    lab, _ = label_fraction(tr.labels, 1.0, jax.random.key(0))
    em = fit_em(hand, tr.batch, REF, labels=lab, prior=1.0, max_iter=5, tol=0.0, reorder=False,
                dtype=jnp.float64).params
    sup = fit_supervised(tr, REF, hand, prior=1.0).params
    for f in CPT_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(em, f)), np.asarray(getattr(sup, f)), atol=1e-9)


def _brute_noisy_or_step(p, related, finished, fail, group, c, leak, G):
    """One EM step of the soft noisy-OR by enumerating (u, x, leak) for each finished action."""
    num, den, e_leak, n_act = np.zeros(G), np.zeros(G), 0.0, 0
    B, K, M = p.shape
    for b, k in itertools.product(range(B), range(K)):
        if not finished[b, k]:
            continue
        n_act += 1
        idx = [m for m in range(M) if related[b, k, m]]
        post, ea, eu, e0 = 0.0, np.zeros(M), np.zeros(M), 0.0
        for u in itertools.product((0, 1), repeat=len(idx)):
            for x in itertools.product((0, 1), repeat=len(idx)):
                if any(xi and not ui for ui, xi in zip(u, x)):
                    continue
                for x0 in (0, 1):
                    w = leak if x0 else 1 - leak
                    for m, ui, xi in zip(idx, u, x):
                        pm, cm = p[b, k, m], c[group[b, m]]
                        w *= (pm if ui else 1 - pm) * ((cm if xi else 1 - cm) if ui else 1.0)
                    if (x0 or any(x)) != bool(fail[b, k]):
                        continue
                    post += w
                    e0 += w * x0
                    for m, ui, xi in zip(idx, u, x):
                        ea[m] += w * xi
                        eu[m] += w * ui
        if post == 0:
            continue
        e_leak += e0 / post
        for m in idx:
            num[group[b, m]] += ea[m] / post
            den[group[b, m]] += eu[m] / post
    return np.where(den > 0, num / np.where(den > 0, den, 1), c), e_leak / n_act


def test_soft_noisy_or_step_matches_enumeration():
    tr = _np(sample(jax.random.key(10), REF, default_params(REF), 6))
    b = tr.batch
    rng = np.random.default_rng(0)
    p = np.where(b.related, rng.random(b.related.shape), 0.0)
    status = np.where(b.action_mask, (rng.random(b.action_mask.shape) < 0.4).astype(np.int8), -1)
    b = b._replace(action_status=status)
    init = default_params(REF)._replace(cause_strength=np.array([0.7, 0.5, 0.9, 0.3]), leak=np.asarray(0.1))
    c, leak = estimate_noisy_or_soft(b, p, REF, init, n_iter=1)
    finished = np.asarray(b.action_mask) & (status >= 0)
    wc, wl = _brute_noisy_or_step(p, np.asarray(b.related) & np.asarray(b.model_mask)[:, None, :], finished,
                                  status == 1, np.asarray(b.model_group), init.cause_strength, 0.1, len(REF.groups))
    np.testing.assert_allclose(c, wc, atol=1e-10)
    np.testing.assert_allclose(float(leak), wl, atol=1e-12)
    # known states (p in {0, 1}): the supervised estimator takes the same step
    u = np.where(b.related, rng.random(p.shape) < 0.3, -1).astype(np.int8)
    hard = tr._replace(batch=b, labels=tr.labels._replace(u_action=u))
    c, leak = estimate_noisy_or(hard, REF, init, n_iter=1)
    wc, wl = _brute_noisy_or_step((u == 1).astype(float), np.asarray(b.related) & np.asarray(b.model_mask)[:, None, :],
                                  finished, status == 1, np.asarray(b.model_group), init.cause_strength, 0.1,
                                  len(REF.groups))
    np.testing.assert_allclose(c, wc, atol=1e-10)
    np.testing.assert_allclose(float(leak), wl, atol=1e-12)


def test_soft_noisy_or_recovers_strengths_from_uncertain_states():
    """Statuses drawn from the noisy-OR with u ~ Bernoulli(p); the estimator sees p, not u."""
    tr = _np(sample(jax.random.key(11), REF, default_params(REF), 3000))
    b = tr.batch
    rng = np.random.default_rng(1)
    p = np.where(b.related, rng.beta(0.5, 2.0, size=b.related.shape), 0.0)
    u = rng.random(p.shape) < p
    c_true, leak_true = np.array([0.9, 0.6, 0.8, 0.5]), 0.05
    keep = (1 - leak_true) * np.prod(np.where(u & b.related, 1 - c_true[b.model_group][:, None, :], 1), -1)
    status = np.where(b.action_mask, (rng.random(keep.shape) < 1 - keep).astype(np.int8), -1)
    c, leak = estimate_noisy_or_soft(b._replace(action_status=status), p, REF, default_params(REF), n_iter=500)
    np.testing.assert_allclose(c, c_true, atol=0.12)
    assert abs(float(leak) - leak_true) < 0.03


def test_fit_em_noisy_or_learns_strengths():
    tr = _np(sample(jax.random.key(12), REF, default_params(REF), 40))
    hand = default_params(REF)
    res = fit_em(hand, tr.batch, REF, prior=1.0, max_iter=3, noisy_or=True, dtype=jnp.float64)
    assert np.abs(np.asarray(res.params.cause_strength) - hand.cause_strength).max() > 1e-3
    assert np.all((np.asarray(res.params.cause_strength) >= 0) & (np.asarray(res.params.cause_strength) <= 1))


@pytest.mark.parametrize("kw, match", [
    (dict(prior=DirichletPrior(-1.0)), "prior.strength"),
    (dict(prior=DirichletPrior(float("nan"))), "prior.strength"),
    (dict(prior=DirichletPrior({"pi_upp": 1.0})), "unknown field"),
    (dict(prior=DirichletPrior(1.0, flat=-2)), "prior.flat"),
    (dict(prior=DirichletPrior(1.0, centre="hand")), "prior.centre"),
    (dict(prior="strong"), "prior:"),
    (dict(tie=("emission",)), "tie"),
    (dict(tie="A_low"), "tie"),
    (dict(restarts=-1), "restarts"),
    (dict(restarts=2), "key"),
    (dict(restarts=1, key=jax.random.key(0), restart_concentration=0.0), "restart_concentration"),
    (dict(noisy_or="yes"), "noisy_or"),
])
def test_bad_lever_settings_name_the_option(kw, match):
    tr = _np(sample(jax.random.key(13), REF, default_params(REF), 3))
    with pytest.raises(ValueError, match=match):
        fit_em(default_params(REF), tr.batch, REF, max_iter=1, **kw)


def test_bad_centre_and_fraction_name_the_field():
    tr = _np(sample(jax.random.key(14), REF, default_params(REF), 3))
    hand = default_params(REF)
    bad = hand._replace(A_low=hand.A_low[:1])
    with pytest.raises(ValueError, match="prior.centre.A_low"):
        fit_em(hand, tr.batch, REF, max_iter=1, prior=DirichletPrior(1.0, centre=bad))
    zero = hand._replace(pi_up=np.zeros_like(hand.pi_up))
    with pytest.raises(ValueError, match=r"prior.centre.pi_up\[0\]"):
        fit_em(hand, tr.batch, REF, max_iter=1, prior=DirichletPrior(1.0, centre=zero))
    with pytest.raises(ValueError, match="fraction"):
        label_fraction(tr.labels, 1.5, jax.random.key(0))
    with pytest.raises(ValueError, match="tie: A_up has different structural zeros"):
        init = hand._replace(A_up=np.concatenate([[[[1.0, 0.0], [0.02, 0.98]]], hand.A_up[1:]]))
        fit_em(init, tr.batch, REF, max_iter=1, tie=("A_up",))


def test_counts_prior_still_accepted():
    st = structure_mask(default_params(REF), REF)
    a = Counts(*(np.where(s, 2.0, 0.0) for s in st))
    tr = _np(sample(jax.random.key(15), REF, default_params(REF), 3))
    fit_em(default_params(REF), tr.batch, REF, max_iter=1, prior=a)


def test_named_settings():
    assert DEFAULT_EM_SETTING in EM_SETTINGS and em_settings()["prior"] == EM_SETTINGS[DEFAULT_EM_SETTING]["prior"]
    em_settings("flat")["prior"] = 5.0                         # a fresh dict: the table is not changed
    assert EM_SETTINGS["flat"]["prior"] == 1.0
    with pytest.raises(ValueError, match="EM setting 'strong': choose from"):
        em_settings("strong")
    tr = _np(sample(jax.random.key(16), REF, default_params(REF), 6))
    for name in EM_SETTINGS:
        res = fit_em(default_params(REF), tr.batch, REF, max_iter=2, **em_settings(name))
        assert all(np.all(np.isfinite(np.asarray(x))) for x in res.params)


def test_progress_bar_counts_the_iterations_and_changes_nothing(monkeypatch):
    import tqdm.auto

    from learning.em import fit_em
    bars = []

    class Bar:                                     # stands in for tqdm: records what the loop reports
        def __init__(self, total, **kw):
            self.total, self.n, self.postfix, self.closed = total, 0, None, False
            bars.append(self)

        def update(self, n):
            self.n += n

        def set_postfix(self, **kw):
            self.postfix = kw

        def close(self):
            self.closed = True
    monkeypatch.setattr(tqdm.auto, "tqdm", Bar)
    spec = paper_spec()
    init = default_params(spec)
    batch = sample(jax.random.PRNGKey(3), spec, init, 8).batch
    quiet = fit_em(init, batch, spec, max_iter=4, tol=0.0, prior=1.0)
    shown = fit_em(init, batch, spec, max_iter=4, tol=0.0, prior=1.0, progress=True)
    assert len(bars) == 1 and bars[0].closed and bars[0].total == 4 and bars[0].n == int(shown.n_iter) == 4
    assert "log_likelihood" in bars[0].postfix
    for a, b in zip(quiet.params, shown.params):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="progress: expected True or False"):
        fit_em(init, batch, spec, max_iter=2, progress="yes")


def test_progress_without_a_cpu_device_warns_and_fits(monkeypatch):
    # under JAX_PLATFORMS=cuda alone there is no CPU device for the bar's host callback: fit_em raised
    import learning.em as em
    spec = paper_spec()
    init = default_params(spec)
    batch = sample(jax.random.PRNGKey(3), spec, init, 8).batch
    real_devices = jax.devices

    def no_cpu(backend=None):
        if backend == "cpu":
            raise RuntimeError("Unknown backend cpu")
        return real_devices(backend)
    monkeypatch.setattr(jax, "devices", no_cpu)
    assert not em.host_callbacks_available()
    with pytest.warns(UserWarning, match="no progress bar .* JAX_PLATFORMS=cuda,cpu"):
        shown = em.fit_em(init, batch, spec, max_iter=3, tol=0.0, prior=1.0, progress=True)
    monkeypatch.undo()
    quiet = em.fit_em(init, batch, spec, max_iter=3, tol=0.0, prior=1.0)
    np.testing.assert_array_equal(np.asarray(shown.log_likelihood), np.asarray(quiet.log_likelihood))


# ---- benchmarks/em_levers.py: --settings subsets and the pooled ECE ---------------------------------

def _synthetic_scores(rng, n, M_=4):
    """``scores [n, M]`` in [0, 1], ``candidates [n, M]``, ``truth [n, M]`` (one true candidate per case)."""
    cand = rng.random((n, M_)) < 0.7
    cand[:, 0] = True
    truth = np.zeros((n, M_), bool)
    truth[np.arange(n), rng.integers(0, M_, n)] = True
    scores = np.where(cand, rng.random((n, M_)) ** 3, 0.0)
    return scores, cand, truth


def _synthetic_fleet(rng, names, n):
    """A fleet result as ``study_fleet`` returns it, with random per-case figures, for ``names``."""
    def block():
        s, c, t = _synthetic_scores(rng, n)
        return {"hit": (rng.random(n) < 0.9).astype(float), "plan": np.arange(n), "brier": rng.random(n) * 0.2,
                "bins": np.stack(M.reliability_bin_sums(s, t, c))}
    rows = [{"field": "A_up", "group": "gripper", "row": [0], "l1": float(rng.random())}]
    settings = {nm: {"info": {"val_loglik": -float(rng.random() * 100)}, "train_loglik": -1000.0,
                     "p_fault_first": {"gripper": 0.05}, "cause_strength": {}, "leak": 0.01,
                     **{f"{w}_{m}": block() for w in ("heldout", "labelled") for m in ("exact", "exact_detection")}}
                for nm in names}
    return {"seed": 0, "train_plans": n, "settings": settings, "l1_vs_counted": {nm: rows for nm in names}}


def test_pooled_ece_equals_the_ece_of_the_concatenated_pairs():
    from benchmarks import em_levers as L
    from experiments import metrics as M_
    rng = np.random.default_rng(5)
    parts = [_synthetic_scores(rng, n) for n in (7, 40, 3)]          # unequal fleets: a mean of ECEs differs
    fleets = [{"settings": {"s": {"heldout_exact": {"bins": np.stack(M_.reliability_bin_sums(s, t, c))}}}}
              for s, c, t in parts]
    want = M_.expected_calibration_error(np.concatenate([p[0] for p in parts]),
                                         np.concatenate([p[2] for p in parts]), np.concatenate([p[1] for p in parts]))
    assert L.pooled_ece(fleets, "s", "heldout_exact") == pytest.approx(want, abs=1e-12)
    per_fleet_mean = np.mean([M_.expected_calibration_error(s, t, c) for s, c, t in parts])
    assert abs(per_fleet_mean - want) > 1e-3                        # the test tells pooling from averaging


def test_reliability_bin_sums_match_the_bins():
    rng = np.random.default_rng(6)
    s, c, t = _synthetic_scores(rng, 30)
    count, sum_p, sum_y = M.reliability_bin_sums(s, t, c)
    rb = M.reliability_bins(s, t, c)
    np.testing.assert_array_equal(count, rb["count"])
    ne = count > 0
    np.testing.assert_allclose(sum_p[ne] / count[ne], rb["mean_confidence"][ne])
    np.testing.assert_allclose(sum_y[ne] / count[ne], rb["fraction_positive"][ne])
    assert M.ece_from_bin_sums(count, sum_p, sum_y) == pytest.approx(rb["ece"])
    assert np.isnan(M.ece_from_bin_sums(np.zeros(10), np.zeros(10), np.zeros(10)))


def test_select_settings_runs_a_subset_and_names_the_valid_ones():
    from benchmarks import em_levers as L
    sub = L.select_settings("tie_lower_centred_100_noisy_or, em_flat1")
    assert [s.name for s in sub] == ["em_flat1", "tie_lower_centred_100_noisy_or"]        # SETTINGS order
    assert sub[1].kwargs["noisy_or"] is True and sub[1].kwargs["tie"] == L.LOWER
    assert L.select_settings(None) == L.SETTINGS
    assert L._settings_key(sub) != L._settings_key() and L._settings_key(sub) != L._settings_key(sub[:1])
    reworded = L.SETTINGS[:1] + (L.SETTINGS[1]._replace(note="reworded"),) + L.SETTINGS[2:]
    assert L._settings_key(reworded) == L._settings_key()                     # a note does not invalidate the cache
    assert len({s.name for s in L.SETTINGS}) == len(L.SETTINGS)                           # no duplicated names
    with pytest.raises(SystemExit, match="unknown setting.*bogus; valid: em_flat1, em_ml"):
        L.select_settings("em_flat1,bogus")
    with pytest.raises(SystemExit, match="--settings"):
        L.main(["--model-seeds", "0", "--out", "/nonexistent/x", "--settings", "nope"])


def test_summarise_and_markdown_work_on_a_subset():
    from benchmarks import em_levers as L
    rng = np.random.default_rng(7)
    names = ["hand", "counted", "em_from_counted", "tie_lower_centred_100", "semi_10pct_tie_lower_centred_100"]
    fleets = [_synthetic_fleet(rng, names, n) for n in (20, 30)]
    summary = L.summarise(fleets)
    assert list(summary["rows"]) == names
    assert summary["chosen_by_labelled_fleet"] == "tie_lower_centred_100"                 # the only unlabelled one
    row = summary["rows"]["tie_lower_centred_100"]["exact_detection"]
    assert "vs_em_flat1" not in row and row["ece"] == pytest.approx(L.pooled_ece(fleets, "tie_lower_centred_100",
                                                                                 "heldout_exact_detection"))
    md = L.markdown(summary, fleets, ["a", "b"])
    assert "ECE (exact+detection)" in md and f"{row['ece']:.4f}" in md
    assert "**em_flat1**" not in md and "**tie_lower_centred_100**" in md
    assert "| 10 % |" in md and "| 1 % |" not in md and "| 100 % |" not in md
    assert "semi_1pct" not in md
    assert L.compact(fleets[0])["settings"]["hand"]["heldout_exact"]["ece"] == pytest.approx(
        L.pooled_ece(fleets[:1], "hand", "heldout_exact"))
