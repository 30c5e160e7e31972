"""Gradient fitting: likelihood through the softmax parameterisation, and discriminative isolation training."""

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.params import default_params
from hhmm_jax.spec import ChannelSpec, FailureTypeSpec, Spec
from hhmm_jax.traces import Labels
from learning.em import fit_em
from learning.flat import flat_batch, flat_params, flat_spec
from learning.gradient import fit_gradient, isolation_accuracy, plan_log_likelihood

TWO = Spec(failure_types=(FailureTypeSpec("a", False, (ChannelSpec("y", ("n", "s", "x")),)),
                          FailureTypeSpec("b", False, (ChannelSpec("y", ("n", "s", "x")),))),
           relations=(("move_to_loc", ("a", "b")),), object_classes=("pin",))


def test_likelihood_gradient_improves_and_keeps_zeros():
    rng = np.random.default_rng(0)
    spec = flat_spec(3)
    y = rng.integers(0, 3, size=(64, 16))
    y[:32, :8] = 0
    init = flat_params([0.5, 0.5], [[0.6, 0.4], [0.4, 0.6]], [[0.5, 0.3, 0.2], [0.2, 0.3, 0.5]])
    batch = flat_batch(y, spec=spec)
    res = fit_gradient(init, batch, spec, jax.random.key(0), batch_size=16, max_epochs=15, patience=3,
                       learning_rate=0.1, dtype=jnp.float64)
    jb = type(batch)(*(jnp.asarray(x) for x in batch))
    before = float(plan_log_likelihood(type(init)(*(jnp.asarray(x) for x in init)), jb, jnp.float64).sum())
    after = float(plan_log_likelihood(res.params, jb, jnp.float64).sum())
    assert after > before
    assert float(res.params.pi_up[0, 1]) == 0.0 and float(res.params.A_up[0, 0, 1]) == 0.0
    assert len(res.val_loss) == res.n_epochs


def _isolation_data(rng, n):
    """One action related to models a and b; exactly one is faulty and the action fails.

    Misspecification the HHMM cannot express: in half of the plans, sensor a is *stuck* and reads
    "x" on most steps while a is fine. A likelihood fit explains those plans as a-faults, so it
    blames a; the discriminative objective learns that "x" from a is weak evidence.
    """
    plans, u_act = [], []
    T = 10
    for _ in range(n):
        fa = rng.random() < 0.5
        stuck = rng.random() < 0.5
        sym = np.zeros((T, 2, 1), int)
        for m, faulty in ((0, fa), (1, not fa)):
            if faulty:
                p = [0.3, 0.5, 0.2]
            elif m == 0 and stuck:
                p = [0.25, 0.05, 0.7]
            else:
                p = [0.9, 0.05, 0.05]
            sym[:, m, 0] = rng.choice(3, size=T, p=p)
        plans.append(Plan((), (Action("move_to_loc", "dest", 0, T, "failure"),), sym))
        u_act.append([int(fa), int(not fa)])
    batch = build_batch(plans, TWO)
    B, Tb, K, M, C = batch.shape
    ua = np.full((B, K, M), -1, np.int8)
    ua[:n, 0, :2] = np.asarray(u_act)
    labels = Labels(np.full((B, Tb, M), -1, np.int8), np.full((B, Tb, M), -1, np.int8), ua)
    return batch, labels


def test_discriminative_training_improves_isolation():
    rng = np.random.default_rng(1)
    train, train_l = _isolation_data(rng, 256)
    test, test_l = _isolation_data(rng, 256)
    init = default_params(TWO)
    ml = fit_em(init, train, TWO, max_iter=50, tol=1e-7, dtype=jnp.float64).params
    acc_ml, n = isolation_accuracy(ml, test, test_l)
    disc = fit_gradient(ml, train, TWO, jax.random.key(0), objective="isolation", labels=train_l,
                        batch_size=64, max_epochs=40, patience=8, learning_rate=0.05, dtype=jnp.float64)
    acc_disc, _ = isolation_accuracy(disc.params, test, test_l)
    assert n == 256
    assert acc_disc > acc_ml + 0.05, (acc_ml, acc_disc)
