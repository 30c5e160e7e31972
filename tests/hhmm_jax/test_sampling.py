"""Sampling: frequencies match the parameters, labels agree with the masks, keys decide everything."""

import jax
import numpy as np
import pytest

from hhmm_jax.batch import validate_batch
from hhmm_jax.params import default_params, validate_params
from hhmm_jax.sampling import (TASK_ACTIONS, reference_spec, reference_workload, sample,
                               sample_plan_structure, sample_traces)
from hhmm_jax.spec import paper_spec

N_PLANS = 3000


def distinct_params(spec):
    """Parameters that differ per group, so that a group mix-up shows in the frequencies."""
    p = default_params(spec)
    G = len(spec.groups)
    pi_up, A_up, pi_low, A_low = (np.array(x) for x in (p.pi_up, p.A_up, p.pi_low, p.A_low))
    for g in range(G):
        f = 0.2 + 0.12 * g
        pi_up[g] = [1 - f, f]
        A_up[g] = [[0.8 - 0.05 * g, 0.2 + 0.05 * g], [0.3, 0.7]]
        pi_low[g] = [[0.9, 0.1], [0.25 + 0.05 * g, 0.75 - 0.05 * g]]
        A_low[g, 0] = [[0.85, 0.15], [0.5, 0.5]]
        A_low[g, 1] = [[0.6 - 0.05 * g, 0.4 + 0.05 * g], [0.2, 0.8]]
    p = p._replace(pi_up=pi_up, A_up=A_up, pi_low=pi_low, A_low=A_low,
                   cause_strength=np.array([0.6, 0.7, 0.8, 0.9])[:G], leak=np.asarray(0.05))
    validate_params(p, spec)
    return p


@pytest.fixture(scope="module")
def setup():
    spec = paper_spec()
    params = distinct_params(spec)
    traces = sample(jax.random.key(7), spec, params, N_PLANS, max_objects=2, steps_per_action=(2, 5))
    arrays = {k: np.asarray(v) for k, v in traces.batch._asdict().items()}
    labels = {k: np.asarray(v) for k, v in traces.labels._asdict().items()}
    return spec, params, traces, arrays, labels


def assert_rate(hits, n, p, what):
    """|hits/n - p| within 5 binomial standard errors (false alarm ~6e-7 per check)."""
    assert n >= 200, f"{what}: only {n} samples"
    se = np.sqrt(p * (1 - p) / n)
    assert abs(hits / n - p) <= 5 * se + 1e-3, f"{what}: {hits}/{n} = {hits / n:.4f}, expected {p:.4f}"


def test_batch_is_valid(setup):
    spec, _, traces, a, _ = setup
    validate_batch(traces.batch, spec)
    assert a["symbols"].dtype == np.int8
    assert a["action_status"].dtype == np.int8
    assert traces.batch.shape[0] >= N_PLANS


def test_first_active_u_follows_pi_up(setup):
    spec, params, _, a, lab = setup
    for g in range(len(spec.groups)):
        hits = n = 0
        for b, m in zip(*np.nonzero(a["model_mask"] & (a["model_group"] == g) & a["active"].any(1))):
            t0 = np.argmax(a["active"][b, :, m])
            hits += lab["u"][b, t0, m] == 1
            n += 1
        assert_rate(hits, n, params.pi_up[g, 1], f"pi_up group {spec.groups[g]}")


def test_upper_transitions_follow_A_up(setup):
    spec, params, _, a, lab = setup
    counts = np.zeros((len(spec.groups), 2, 2))
    for b, m in zip(*np.nonzero(a["model_mask"])):
        seq = lab["u_action"][b, a["related"][b, :, m], m]
        for prev, nxt in zip(seq[:-1], seq[1:]):
            counts[a["model_group"][b, m], prev, nxt] += 1
    for g in range(len(spec.groups)):
        for u in (0, 1):
            n = counts[g, u].sum()
            if n >= 200:
                assert_rate(counts[g, u, 1], n, params.A_up[g, u, 1], f"A_up[{g}, {u}]")
    assert (counts[:, 0].sum(-1) >= 200).all()


def test_lower_start_and_transitions(setup):
    spec, params, _, a, lab = setup
    G = len(spec.groups)
    start = np.zeros((G, 2, 2))
    trans = np.zeros((G, 2, 2, 2))
    u, z = lab["u"].astype(int), lab["z"].astype(int)
    grp = np.broadcast_to(a["model_group"][:, None, :], u.shape)
    bnd = a["boundary"]
    np.add.at(start, (grp[bnd], u[bnd], z[bnd]), 1)
    inner = a["active"][:, 1:] & ~bnd[:, 1:]       # active, not the first step: the step before is active
    assert a["active"][:, :-1][inner].all()
    np.add.at(trans, (grp[:, 1:][inner], u[:, 1:][inner], z[:, :-1][inner], z[:, 1:][inner]), 1)
    for g in range(G):
        for uu in (0, 1):
            if start[g, uu].sum() >= 200:
                assert_rate(start[g, uu, 1], start[g, uu].sum(), params.pi_low[g, uu, 1], f"pi_low[{g},{uu}]")
            for zz in (0, 1):
                n = trans[g, uu, zz].sum()
                if n >= 200:
                    assert_rate(trans[g, uu, zz, 1], n, params.A_low[g, uu, zz, 1], f"A_low[{g},{uu},{zz}]")
    assert (trans[:, 0, 0].sum(-1) >= 200).all() and (start[:, 1].sum(-1) >= 200).all()


def test_emission_frequencies_given_z(setup):
    spec, params, _, a, lab = setup
    nsym = spec.n_symbols_table()
    checked = 0
    for g in range(len(spec.groups)):
        f = spec.group_failure_type()[g]
        for c in range(len(spec.failure_types[f].channels)):
            for zz in (0, 1):
                sel = (lab["z"] == zz) & (a["model_group"][:, None, :] == g) & a["model_mask"][:, None, :]
                y = a["symbols"][..., c][sel]
                assert (y >= 0).all() and (y < nsym[f, c]).all()
                for v in range(nsym[f, c]):
                    assert_rate((y == v).sum(), y.size, params.emission[g, c, zz, v], f"emission[{g},{c},{zz},{v}]")
                    checked += 1
    assert checked >= 20


def test_status_follows_noisy_or(setup):
    spec, params, _, a, lab = setup
    strength = params.cause_strength[a["model_group"]]               # [B, M]
    faulty = lab["u_action"] == 1                                     # [B, K, M]
    keep = np.where(faulty, 1 - strength[:, None, :], 1.0).prod(-1)  # [B, K]
    p_fail = 1 - (1 - params.leak) * keep
    mask = a["action_mask"]
    status = a["action_status"]
    assert set(np.unique(status[mask])) <= {0, 1} and (status[~mask] == -1).all()
    values = np.round(p_fail[mask], 9)
    fails = status[mask] == 1
    tested = 0
    for p in np.unique(values):
        sel = values == p
        if sel.sum() >= 200:
            assert_rate(fails[sel].sum(), sel.sum(), p, f"P(fail) = {p}")
            tested += 1
    assert tested >= 3   # at least the leak alone and two single-fault strengths


def test_labels_consistent_with_masks(setup):
    spec, _, _, a, lab = setup
    u, z, ua = lab["u"], lab["z"], lab["u_action"]
    active, step_mask, model_mask = a["active"], a["step_mask"], a["model_mask"]
    nsym = spec.n_symbols_table()[np.clip(a["model_type"], 0, None)]          # [B, M, C]
    observed = active[..., None] & (nsym[:, None] > 0)
    assert np.array_equal(a["symbols"] != -1, observed)
    assert np.array_equal(z != -1, active)
    seen = np.cumsum(active, axis=1) > 0                                       # at or after first active step
    assert np.array_equal(u != -1, seen & step_mask[:, :, None] & model_mask[:, None, :])
    # Passive steps after the first active one extend the previous u; inside an action u is constant.
    same_as_before = u[:, 1:] == u[:, :-1]
    keep = ~a["boundary"][:, 1:] & seen[:, :-1] & step_mask[:, 1:, None]
    assert same_as_before[keep].all()
    assert set(np.unique(u)) <= {-1, 0, 1} and set(np.unique(z)) <= {-1, 0, 1}
    start = np.clip(a["action_start"], 0, None)
    u_start = np.take_along_axis(u, start[:, :, None], axis=1)
    assert np.array_equal(ua, np.where(a["related"], u_start, -1))


def test_structure_follows_the_task_template():
    spec = paper_spec()
    s = sample_plan_structure(jax.random.key(3), spec, 200, max_objects=3, steps_per_action=(2, 4))
    validate_batch(s, spec)
    templ = [spec.action_types.index(t) for t in TASK_ACTIONS]
    n_objects_seen = set()
    for b in range(200):
        k_n = s.action_mask[b].sum()
        types, objs = s.action_type[b, :k_n], s.action_object[b, :k_n]
        assert list(types) == [templ[k % 4] for k in range(k_n)]
        dur = s.action_end[b, :k_n] - s.action_start[b, :k_n]
        assert dur.min() >= 2 and dur.max() <= 4
        assert s.step_mask[b].sum() == s.action_end[b, k_n - 1]
        tasks = [objs[k:k + 4] for k in range(0, k_n, 4)]
        owners = [t[0] for t in tasks]
        assert len(set(owners)) == len(owners)                        # each object visited once
        for t in tasks:                                                # move_to_loc has no object
            assert (t[np.arange(len(t)) != 2] == t[0]).all() and (len(t) < 3 or t[2] == -1)
        n_obj = len(owners)
        n_objects_seen.add(n_obj)
        assert s.model_mask[b].sum() == n_obj + 3
        assert (s.symbols[b] == -1).all() and (s.action_status[b, :k_n] == 0).all()
    assert n_objects_seen == {1, 2, 3}


def test_same_key_same_result_and_different_keys_differ():
    spec = paper_spec()
    params = default_params(spec)
    one = sample(jax.random.key(11), spec, params, 64, max_objects=2)
    two = sample(jax.random.key(11), spec, params, 64, max_objects=2)
    other = sample(jax.random.key(12), spec, params, 64, max_objects=2)
    for x, y in zip(jax.tree.leaves(one[:2]), jax.tree.leaves(two[:2])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(one.batch.step_action), np.asarray(other.batch.step_action))
    structure = sample_plan_structure(jax.random.key(5), spec, 64, max_objects=2)
    s1 = sample_traces(jax.random.key(1), spec, params, structure)
    s2 = sample_traces(jax.random.key(2), spec, params, structure)
    assert not np.array_equal(np.asarray(s1.batch.symbols), np.asarray(s2.batch.symbols))
    np.testing.assert_array_equal(np.asarray(s1.batch.active), structure.active)


def test_reference_workload_has_exact_dims():
    batch = reference_workload(jax.random.key(0), 4)
    assert batch.shape == (4, 256, 16, 8, 1)
    assert np.asarray(batch.step_mask).all() and np.asarray(batch.action_mask).all()
    assert np.asarray(batch.model_mask).all()
    validate_batch(batch, reference_spec())
    assert (np.asarray(batch.symbols)[np.asarray(batch.active)] >= 0).all()
    small = reference_workload(jax.random.key(0), 2, T=32, K=8, M=5)
    assert small.shape == (2, 32, 8, 5, 1)


def test_all_symbols_are_the_sensors_on_every_step_and_the_recorded_ones_where_active():
    """extras["all_symbols"] (what the no-relations baseline reads): passive steps are read too.

    Every model is faulty from its first active action on and its faulty lower state emits its
    last symbol, its nominal one symbol 0; so a passive step reads the last symbol after the model's
    first active step (the lower chain goes on, faulty) and 0 before it (nominal)."""
    spec = paper_spec()
    p = default_params(spec)
    G = len(spec.groups)
    em = np.zeros_like(np.asarray(p.emission))
    n_sym = np.zeros(em.shape[:2], int)
    for g in range(G):
        for c in range(em.shape[1]):
            n = int((np.asarray(p.emission)[g, c, 0] > 0).sum())
            n_sym[g, c] = n
            if n:
                em[g, c, 0, 0] = 1.0
                em[g, c, 1, n - 1] = 1.0
    stay = np.array([[1.0, 0.0], [0.0, 1.0]])
    p = p._replace(pi_up=np.tile([0.0, 1.0], (G, 1)), A_up=np.tile(stay, (G, 1, 1)),
                   pi_low=np.tile(stay, (G, 1, 1)), A_low=np.tile(np.stack([stay, [[0.0, 1.0], [0.0, 1.0]]]),
                                                                  (G, 1, 1, 1)), emission=em)
    tr = sample(jax.random.key(4), spec, p, 24, max_objects=2)
    sym, every = np.asarray(tr.batch.symbols), np.asarray(tr.extras["all_symbols"])
    assert every.shape == sym.shape and every.dtype == np.int8
    np.testing.assert_array_equal(every[sym >= 0], sym[sym >= 0])          # the recorded symbols where active
    active = np.asarray(tr.batch.active)
    step_mask = np.asarray(tr.batch.step_mask)
    has = n_sym[np.asarray(tr.batch.model_group)] > 0                         # [B, M, C]
    seen = np.maximum.accumulate(active, axis=1)                              # at or after the first active step
    real = step_mask[:, :, None, None] & np.asarray(tr.batch.model_mask)[:, None, :, None] & has[:, None]
    last = np.broadcast_to((n_sym[np.asarray(tr.batch.model_group)] - 1)[:, None], every.shape)
    passive = real & ~active[..., None]
    assert (passive & seen[..., None]).sum() > 100 and (passive & ~seen[..., None]).sum() > 100
    np.testing.assert_array_equal(every[passive & seen[..., None]], last[passive & seen[..., None]])
    assert (every[passive & ~seen[..., None]] == 0).all()
    assert (every[~real] == -1).all()
