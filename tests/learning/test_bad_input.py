"""Clear errors for inputs the learners cannot use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.params import default_params
from hhmm_jax.sampling import reference_spec, sample
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Labels, Traces
from learning.counting import fit_from_counts, fit_supervised
from learning.em import fit_em
from hhmm_jax.counts import Counts
from hhmm_jax.params import CPT_FIELDS
from learning.stats import structure_mask
from tests.helpers import random_params, random_plan

SPEC = reference_spec()
P = default_params(SPEC)


@pytest.fixture(scope="module")
def traces():
    tr = sample(jax.random.key(0), SPEC, P, 8)
    return tr._replace(batch=type(tr.batch)(*(np.asarray(x) for x in tr.batch)),
                       labels=type(tr.labels)(*(np.asarray(x) for x in tr.labels)))


def test_params_from_another_spec(traces):
    other = default_params(paper_spec())
    with pytest.raises(ValueError, match="init.emission"):
        fit_em(other, traces.batch, SPEC)
    with pytest.raises(ValueError, match="batch"):
        fit_em(other, traces.batch, paper_spec())


def _np_traces(tr):
    return tr._replace(batch=type(tr.batch)(*(np.asarray(x) for x in tr.batch)),
                       labels=type(tr.labels)(*(np.asarray(x) for x in tr.labels)))


def test_group_without_data_refused_on_request():
    spec = paper_spec(vision_by_class=True)
    tr = _np_traces(sample(jax.random.key(1), spec, default_params(spec), 2, max_objects=1))
    for prior in (None, 1.0):           # a prior does not fill an empty group, so it does not excuse one
        with pytest.raises(ValueError, match="no observations"):
            fit_supervised(tr, spec, default_params(spec), prior=prior, on_empty="error")
        with pytest.raises(ValueError, match="no observations"):
            fit_em(default_params(spec), tr.batch, spec, prior=prior, on_empty="error")


def _present_but_never_active():
    """A batch whose ``vision(o1)`` model (group vision:beach_ball) exists but is never active."""
    spec = paper_spec(vision_by_class=True)
    rng = np.random.default_rng(3)
    plans = []
    for _ in range(3):
        p = random_plan(rng, spec, max_objects=1)
        acts = tuple(Action(a.type, a.target if a.target == "dest" else "o0", a.start, a.end, a.status)
                     for a in p.actions)
        plan = Plan((("o0", "pin"), ("o1", "beach_ball")), acts, np.zeros((0,)))
        sym = np.full((plan.n_steps, len(plan.models(spec)), spec.n_channels), -1)
        sym[:, 0, 0] = rng.integers(0, 3, plan.n_steps)              # vision(o0) similarity symbols
        plans.append(Plan(plan.objects, acts, sym))
    batch = build_batch(plans, spec)
    g = spec.groups.index("vision:beach_ball")
    assert (batch.model_mask & (batch.model_group == g)).any()       # the model is there ...
    assert not (batch.active & (batch.model_group == g)[:, None, :]).any()   # ... and never active
    return spec, batch, g


def test_on_empty_counts_observations_not_models():
    spec, batch, _ = _present_but_never_active()
    blank = Labels(*(np.full(s, -1, np.int8) for s in (batch.active.shape, batch.active.shape,
                                                        batch.related.shape)))
    with pytest.raises(ValueError, match="vision:beach_ball"):
        fit_em(default_params(spec), batch, spec, on_empty="error")
    with pytest.raises(ValueError, match="vision:beach_ball"):
        fit_supervised(Traces(batch, blank, {}), spec, default_params(spec), on_empty="error")


def test_em_with_prior_keeps_initial_rows_of_a_group_never_active():
    spec, batch, g = _present_but_never_active()
    init = default_params(spec)
    res = fit_em(init, batch, spec, prior=1.0, max_iter=3, dtype=jnp.float64)
    for f in CPT_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(res.params, f))[g], getattr(init, f)[g], err_msg=f)
    seen = spec.groups.index("vision:pin")
    assert not np.allclose(np.asarray(res.params.emission)[seen], init.emission[seen])   # the data moved it


def _oracle_label_counts(tr, spec):
    """Supervised counts by plain loops over plans, models and steps (module doc of learning.counting)."""
    b, lab = tr.batch, tr.labels
    G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
    n = {"pi_up": np.zeros((G, 2)), "A_up": np.zeros((G, 2, 2)), "pi_low": np.zeros((G, 2, 2)),
         "A_low": np.zeros((G, 2, 2, 2)), "emission": np.zeros((G, C, 2, V))}
    B, T, M = b.active.shape
    for i in range(B):
        for m in range(M):
            if not b.model_mask[i, m]:
                continue
            g, first = b.model_group[i, m], True
            for t in range(T):
                u, z = int(lab.u[i, t, m]), int(lab.z[i, t, m])
                up = int(lab.u[i, t - 1, m]) if t else -1
                zp = int(lab.z[i, t - 1, m]) if t else -1
                if b.boundary[i, t, m]:
                    if first and u >= 0:
                        n["pi_up"][g, u] += 1
                    if not first and u >= 0 and up >= 0:
                        n["A_up"][g, up, u] += 1
                    if u >= 0 and z >= 0:
                        n["pi_low"][g, u, z] += 1
                    first = False
                elif b.active[i, t, m] and min(u, z, zp) >= 0:
                    n["A_low"][g, u, zp, z] += 1
                if b.active[i, t, m] and z >= 0:
                    for c in range(C):
                        if b.symbols[i, t, m, c] >= 0:
                            n["emission"][g, c, z, b.symbols[i, t, m, c]] += 1
    return n


def test_counting_with_prior_keeps_initial_rows_without_data_numpy_oracle():
    spec = paper_spec(vision_by_class=True)
    init = random_params(np.random.default_rng(5), spec)
    tr = _np_traces(sample(jax.random.key(1), spec, default_params(spec), 6, max_objects=1))
    counts = _oracle_label_counts(tr, spec)
    empty = np.flatnonzero(counts["pi_low"].sum((1, 2)) == 0)
    assert len(empty) >= 1                                   # seed 1: vision:beach_ball never occurs
    got = fit_supervised(tr, spec, init, prior=1.0).params
    for f in CPT_FIELDS:
        allowed = np.asarray(getattr(init, f)) > 0           # random_params: zeros only off the symbols
        n = np.where(allowed, counts[f], 0.0)
        has_data = n.sum(-1, keepdims=True) > 0
        smoothed = (n + allowed) / np.maximum((n + allowed).sum(-1, keepdims=True), 1)
        want = np.where(has_data, smoothed, getattr(init, f))
        np.testing.assert_allclose(getattr(got, f), want, rtol=1e-12, atol=0, err_msg=f)
        np.testing.assert_array_equal(getattr(got, f)[empty], getattr(init, f)[empty], err_msg=f)


def test_no_plans_refused(traces):
    empty = traces._replace(batch=type(traces.batch)(*(x[:0] for x in traces.batch)),
                            labels=type(traces.labels)(*(x[:0] for x in traces.labels)))
    with pytest.raises(ValueError, match="no plans"):
        fit_em(P, empty.batch, SPEC, prior=1.0)
    with pytest.raises(ValueError, match="no plans"):
        fit_supervised(empty, SPEC, P, prior=1.0)


def test_negative_or_nan_counts():
    s = structure_mask(P, SPEC)
    good = Counts(*(np.ones(np.shape(x)) for x in s))
    with pytest.raises(ValueError, match="counts.A_low"):
        fit_from_counts(good._replace(A_low=-good.A_low), s, P)
    with pytest.raises(ValueError, match="counts.emission"):
        fit_from_counts(good._replace(emission=good.emission * np.nan), s, P)


@pytest.mark.parametrize("tol,max_iter,field", [(-1e-3, 10, "tol"), (float("nan"), 10, "tol"), (1.5, 10, "tol"),
                                                (1e-4, 0, "max_iter"), (1e-4, 2.5, "max_iter")])
def test_loop_settings_out_of_range(traces, tol, max_iter, field):
    with pytest.raises(ValueError, match=field):
        fit_em(P, traces.batch, SPEC, tol=tol, max_iter=max_iter)


def test_labels_contradicting_masks(traces):
    z = traces.labels.z.copy()
    b, t, m = np.argwhere(~traces.batch.active)[0]
    z[b, t, m] = 1
    bad = traces.labels._replace(z=z)
    with pytest.raises(ValueError, match=r"labels.z\[b="):
        fit_em(P, traces.batch, SPEC, labels=bad)
    with pytest.raises(ValueError, match="passive"):
        fit_supervised(traces._replace(labels=bad), SPEC, P)
    with pytest.raises(ValueError, match="labels.u"):
        fit_em(P, traces.batch, SPEC, labels=traces.labels._replace(u=traces.labels.u[:, :-1]))
