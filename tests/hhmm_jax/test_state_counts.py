"""State counts (the paper's Table 2): hand-computed plans and a plain-Python brute force."""

import jax
import numpy as np
import pytest

from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.sampling import sample_plan_structure
from hhmm_jax.spec import paper_spec
from hhmm_jax.state_counts import count_states, format_table


def make_plan(spec, objects, actions):
    """``actions``: (type, target, duration, status); symbols all missing."""
    acts, t = [], 0
    for typ, target, dur in actions:
        acts.append(Action(typ, target, t, t + dur))
        t += dur
    n_models = len(Plan(tuple(objects), tuple(acts), None).models(spec))
    return Plan(tuple(objects), tuple(acts), np.full((t, n_models, spec.n_channels), -1, np.int8))


ONE_OBJECT = [("move_to_obj", "A", 2), ("pick_up", "A", 3), ("move_to_loc", "L", 1), ("put_down", "A", 2)]


def test_hand_computed_single_object():
    spec = paper_spec()
    c = count_states(build_batch([make_plan(spec, [("A", "pin")], ONE_OBJECT)], spec), spec)
    # Models: vision(A), localization, gripper, external.
    # related models per action: 3, 4, 1, 1; steps: 2, 3, 1, 2.
    assert c.upper_with[0] == 3 + 4 + 1 + 1
    assert c.lower_with[0] == 3 * 2 + 4 * 3 + 1 * 1 + 1 * 2
    assert c.upper_without[0] == 4 * 4 and c.lower_without[0] == 4 * 8
    assert c.with_relations[0] == 30 and c.without_relations[0] == 48
    assert c.gain[0] == pytest.approx(1 - 30 / 48)
    # vision(A): 2 actions, 5 steps; localization: 3 actions, 6 steps; gripper: 2, 5; external: 2, 5.
    assert list(c.per_model_with[0, :4]) == [2 + 5, 3 + 6, 2 + 5, 2 + 5]
    # Padded batch rows (build_batch pads B to a power of two) count nothing and have gain 0.
    c2 = count_states(build_batch([make_plan(spec, [("A", "pin")], ONE_OBJECT)] * 3, spec), spec)
    assert c2.gain[3] == 0 and c2.without_relations[3] == 0
    assert c2.total_with == 90 and c2.total_without == 144


def test_hand_computed_two_objects():
    spec = paper_spec()
    acts = [("move_to_obj", "A", 1), ("pick_up", "A", 1), ("move_to_obj", "B", 1)]
    c = count_states(build_batch([make_plan(spec, [("A", "pin"), ("B", "small_ball")], acts)], spec), spec)
    # Models: vision(A), vision(B), localization, gripper, external: 5 models.
    # move_to_obj(A): vision(A), ext, loc = 3; pick_up(A): vision(A), ext, gripper, loc = 4;
    # move_to_obj(B): vision(B), ext, loc = 3. One step each: lower = upper.
    assert c.with_relations[0] == 2 * (3 + 4 + 3)
    assert c.without_relations[0] == 5 * 3 + 5 * 3


def brute_force(spec, plan):
    """Plain Python: walk the plan's actions, Table 1 and the model list."""
    rel = dict(spec.relations)
    models = []                                            # (failure type name, bound object or None)
    for f in spec.failure_types:
        if f.per_object:
            models += [(f.name, name) for name, _ in plan.objects]
        else:
            models.append((f.name, None))
    with_r = without_r = 0
    for a in plan.actions:
        steps = a.end - a.start
        for ftype, obj in models:
            if ftype in rel.get(a.type, ()) and (obj is None or obj == a.target):
                with_r += 1 + steps                       # one upper state, one lower state per step
            without_r += 1 + steps
    return with_r, without_r


@pytest.mark.parametrize("shared_external", [True, False])
def test_matches_brute_force_on_random_plans(shared_external):
    spec = paper_spec(shared_external=shared_external)
    rng = np.random.default_rng(0)
    plans = []
    for _ in range(25):
        n_obj = rng.integers(1, 4)
        objects = [(n, spec.object_classes[rng.integers(3)]) for n in "ABC"[:n_obj]]
        actions = []
        for _ in range(rng.integers(1, 10)):
            typ = spec.action_types[rng.integers(4)]
            target = "L" if typ == "move_to_loc" else objects[rng.integers(n_obj)][0]
            actions.append((typ, target, int(rng.integers(1, 5))))
        plans.append(make_plan(spec, objects, actions))
    c = count_states(build_batch(plans, spec), spec)
    for b, plan in enumerate(plans):
        w, wo = brute_force(spec, plan)
        assert (c.with_relations[b], c.without_relations[b]) == (w, wo), b
        assert c.gain[b] == pytest.approx(1 - w / wo)
    assert c.total_with == sum(brute_force(spec, p)[0] for p in plans)


def test_gain_in_unit_interval_on_sampled_plans():
    spec = paper_spec()
    s = sample_plan_structure(jax.random.key(0), spec, 100, max_objects=3)
    c = count_states(s, spec)
    real = np.asarray(s.action_mask).any(1)
    assert (c.gain[real] > 0).all() and (c.gain[real] < 1).all()
    assert (c.with_relations <= c.without_relations).all()
    assert 0 < c.total_gain < 1
    assert c.total_gain == pytest.approx(1 - c.with_relations.sum() / c.without_relations.sum())
    # More objects, more vision models passive most of the time: the gain grows.
    s1 = sample_plan_structure(jax.random.key(1), spec, 100, max_objects=1)
    s4 = sample_plan_structure(jax.random.key(1), spec, 100, min_objects=4, max_objects=4)
    assert count_states(s4, spec).total_gain > count_states(s1, spec).total_gain
    text = format_table(c)
    assert text.splitlines()[-1].startswith("total")
