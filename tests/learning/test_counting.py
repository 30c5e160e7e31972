"""Supervised counting: recovery, structural zeros, empty groups, noisy-OR, save/load with provenance."""

import jax
import numpy as np

from hhmm_jax.params import default_params, load_params
from hhmm_jax.sampling import reference_spec, sample
from learning.counting import estimate_noisy_or, fit_supervised
from learning.io import save_learned
from hhmm_jax.params import CPT_FIELDS

SPEC = reference_spec()
TRUE = default_params(SPEC)


def _np_traces(tr):
    return tr._replace(batch=type(tr.batch)(*(np.asarray(x) for x in tr.batch)),
                       labels=type(tr.labels)(*(np.asarray(x) for x in tr.labels)))


def _err(p):
    return {f: float(np.abs(np.asarray(getattr(p, f)) - getattr(TRUE, f)).sum(-1).max()) for f in CPT_FIELDS}


def test_counting_recovers_parameters_as_data_grows():
    """Max row L1 error per CPT. Measured (keys 100/1000/10000):
    pi_up .14/.05/.007, A_up .11/.05/.015, pi_low .16/.10/.04, A_low .20/.11/.04, emission .13/.03/.02.
    Asserted bounds (margins ~2x): 10^2 < 0.4, 10^3 < 0.2, 10^4 < 0.08, and shrinking."""
    bounds = {100: 0.4, 1000: 0.2, 10000: 0.08}
    worst = []
    for n, bound in bounds.items():
        tr = _np_traces(sample(jax.random.key(n), SPEC, TRUE, n))
        e = _err(fit_supervised(tr, SPEC, TRUE).params)
        assert max(e.values()) < bound, (n, e)
        worst.append(max(e.values()))
    assert worst[0] > worst[1] > worst[2]


def test_map_never_fills_structural_zero_and_empty_rows_keep_prior():
    init = TRUE._replace(A_up=np.array([[[0.97, 0.03], [0.0, 1.0]]] * 4))   # faults never heal
    tr = _np_traces(sample(jax.random.key(3), SPEC, init, 50))
    fit = fit_supervised(tr, SPEC, init, prior=5.0)
    assert np.all(fit.params.A_up[:, 1, 0] == 0)
    assert np.all(fit.params.emission[np.asarray(init.emission) == 0] == 0)
    # no data at all (labels unknown): every row keeps the prior's mean, no NaN
    blank = tr._replace(labels=type(tr.labels)(*(np.full_like(x, -1) for x in tr.labels)))
    ml = fit_supervised(blank, SPEC, init).params
    for f in CPT_FIELDS:
        np.testing.assert_array_equal(getattr(ml, f), getattr(init, f))
    assert all(np.all(np.isfinite(x)) for x in ml)


def test_noisy_or_estimator():
    tr = _np_traces(sample(jax.random.key(7), SPEC, TRUE, 3000))
    rng = np.random.default_rng(0)
    c_true, leak_true = np.array([0.9, 0.6, 0.8, 0.5]), 0.05
    b = tr.batch
    cause = (tr.labels.u_action == 1) & b.related
    keep = (1 - leak_true) * np.prod(np.where(cause, 1 - c_true[b.model_group][:, None, :], 1), -1)
    status = np.where(b.action_mask, (rng.random(keep.shape) < 1 - keep).astype(np.int8), -1)
    tr = tr._replace(batch=b._replace(action_status=status))
    c, leak = estimate_noisy_or(tr, SPEC, TRUE, n_iter=500)
    np.testing.assert_allclose(c, c_true, atol=0.12)
    assert abs(float(leak) - leak_true) < 0.02


def test_save_load_with_provenance(tmp_path):
    tr = _np_traces(sample(jax.random.key(2), SPEC, TRUE, 40))
    fit = fit_supervised(tr, SPEC, TRUE, prior=1.0)
    path = save_learned(tmp_path / "p.json", fit.params, SPEC, method="supervised", data="40 sampled plans",
                        seed=2, iterations=1, final_log_likelihood=-12.5)
    params, spec, prov = load_params(path, SPEC)
    assert prov["method"] == "supervised" and prov["seed"] == 2 and prov["final_log_likelihood"] == -12.5
    np.testing.assert_allclose(params.emission, fit.params.emission, atol=1e-12)
