"""benchmarks/fault_table.py: the failure/symptom/uncaused tables on hand-made traces (counted by hand)."""

import json

import numpy as np

from benchmarks import fault_table as FT
from hhmm_jax.batch import Action, Plan, build_batch
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Labels, Traces

SPEC = paper_spec()
NEVER = FT.NEVER


def _traces():
    """Three one-object plans (models: vision(A), localization, gripper, external; C = 2):

    0: pin, vision fault from step 1; move_to_obj [0, 2) ok, pick_up [2, 4) fails (caused).
    1: beach ball, no fault; move_to_obj [0, 2) ok, pick_up [2, 4) fails (uncaused, no fault active).
    2: small ball, gripper fault from 0; move_to_obj [0, 3) fails (uncaused, only an unrelated fault).
    """
    T, M, C = 4, 4, 2
    plans, syms = [], []
    for i, (cls, acts) in enumerate([
            ("pin", [("move_to_obj", 0, 2, "success"), ("pick_up", 2, 4, "failure")]),
            ("beach_ball", [("move_to_obj", 0, 2, "success"), ("pick_up", 2, 4, "failure")]),
            ("small_ball", [("move_to_obj", 0, 3, "failure")])]):
        n = acts[-1][2]
        s = np.zeros((n, M, C), np.int8)
        s[:, 1:, 1] = -1                       # one-channel models
        if i == 0:
            s[:, 0, 0] = [0, 2, 2, 1]          # similarity abnormal once the fault is on
        if i == 2:
            s[:, 3, 0] = [0, 0, 2]             # an external symptom with no external fault
        plans.append(Plan((("A", cls),), tuple(Action(a, "A", t0, t1, st) for a, t0, t1, st in acts), s))
        syms.append(s)
    batch = build_batch(plans, SPEC, shape=(3, T, 2, M))
    all_sym = np.full((3, T, M, C), -1, np.int8)
    for b, s in enumerate(syms):
        all_sym[b, :len(s)] = s
    u_action = np.where(np.asarray(batch.related), 0, -1).astype(np.int8)
    u_action[0, :, 0] = 1                      # vision(A) of plan 0, both actions
    u_action[2, 0, 2] = -1                     # the gripper is unrelated to move_to_obj anyway
    z = np.zeros((3, T, M), np.int8)
    extras = dict(object_slot=np.array([[0], [1], [2]]),
                  vis_onset=np.array([[1, NEVER, NEVER], [NEVER] * 3, [NEVER] * 3]),
                  loc_onset=np.full(3, NEVER), grip_onset=np.array([NEVER, NEVER, 0]),
                  ext_onset=np.full(3, NEVER), ext_slot=np.array([0, 1, 2]), all_symbols=all_sym)
    return Traces(batch, Labels(z, z, u_action), extras)


def test_fault_table_counts():
    t = FT.analyse(_traces(), SPEC)
    v = t["failure"]["vision"]
    assert v["pick_up"] == dict(n_with=1, fail_with=1, p_with=1.0, n_only=1, fail_only=1, p_only=1.0,
                                n_without=1, fail_without=1, p_without=1.0)
    assert v["move_to_obj"] == dict(n_with=1, fail_with=0, p_with=0.0, n_only=1, fail_only=0, p_only=0.0,
                                    n_without=2, fail_without=1, p_without=0.5)
    g = t["failure"]["gripper"]["move_to_obj"]
    assert (g["n_with"], g["fail_with"], g["n_without"], g["fail_without"]) == (1, 1, 2, 0)
    assert (g["n_only"], g["fail_only"]) == (1, 1)
    assert t["failure"]["gripper"]["put_down"]["p_with"] is None
    assert t["no_fault_active"]["pick_up"] == dict(n=1, fail=1, p=1.0)
    assert t["no_fault_active"]["move_to_obj"] == dict(n=1, fail=0, p=0.0)
    sim = t["symptoms"]["vision"]["similarity"]
    assert (sim["move_to_obj"]["n_with"], sim["move_to_obj"]["abnormal_with"]) == (1, 1.0)     # plan 0, step 1
    assert (sim["move_to_obj"]["n_without"], sim["move_to_obj"]["abnormal_without"]) == (6, 0.0)  # 1 + 2 + 3 steps
    assert (sim["pick_up"]["n_with"], sim["pick_up"]["abnormal_with"]) == (2, 1.0)
    assert (sim["move_to_obj"]["n_no_fault"], sim["move_to_obj"]["abnormal_no_fault"]) == (3, 0.0)  # 0: step 0; 1: 2
    scene = t["symptoms"]["external"]["scene"]["move_to_obj"]
    assert scene["n_with"] == 0 and scene["abnormal_without"] == 1 / 7
    u = t["uncaused"]["first_failure"]
    assert u["all"] == dict(failures=3, uncaused=2, share=2 / 3, no_fault_active=1, only_unrelated=1,
                            uncaused_with_abnormal_related_symbols=1, caused_on_own_object=1)
    assert u["pick_up"]["uncaused"] == 1 and u["move_to_obj"]["only_unrelated"] == 1
    assert t["uncaused"]["every_failure"]["all"]["failures"] == 3
    assert (t["plans"], t["plans_with_failure"], t["actions"], t["failed_actions"]) == (3, 3, 5, 3)


def test_fault_table_report_is_json_and_markdown():
    doc = dict(schema=FT.SCHEMA, schema_version=FT.VERSION, command="x", seed=0, robots=3, config="c",
               rates="r", max_objects=1, table=FT.analyse(_traces(), SPEC))
    json.dumps(doc, allow_nan=False)
    md = FT.markdown(doc)
    assert "| vision | **R** 0.00 (1) / 0.50 (2)" in md                     # move_to_obj column first
    assert "| all | 3 | 2 | 0.67 | 1 | 1 | 1 | 1 |" in md
