"""Clear errors for inputs the learners cannot use."""

import jax
import numpy as np
import pytest

from hhmm_jax.params import default_params
from hhmm_jax.sampling import reference_spec, sample
from hhmm_jax.spec import paper_spec
from learning.counting import fit_from_counts, fit_supervised
from learning.em import fit_em
from learning.stats import Counts, structure_mask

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


def test_group_without_data_or_prior(traces):
    spec = paper_spec(vision_by_class=True)
    tr = sample(jax.random.key(1), spec, default_params(spec), 2, max_objects=1)
    tr = tr._replace(batch=type(tr.batch)(*(np.asarray(x) for x in tr.batch)),
                     labels=type(tr.labels)(*(np.asarray(x) for x in tr.labels)))
    with pytest.raises(ValueError, match="no data and no prior"):
        fit_supervised(tr, spec, default_params(spec), on_empty="error")
    with pytest.raises(ValueError, match="no data and no prior"):
        fit_em(default_params(spec), tr.batch, spec, on_empty="error")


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
