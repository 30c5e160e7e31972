"""Bad input to the existing core: every error names the field that is wrong."""

import numpy as np
import pytest

from hhmm_jax.batch import Action, Plan, build_batch, validate_plan
from hhmm_jax.fileio import FileFormatError
from hhmm_jax.params import default_params, load_params, save_params, validate_params
from hhmm_jax.spec import paper_spec
from tests.helpers import replace_group

SPEC = paper_spec()
OBJECTS = (("A", "pin"),)
N_MODELS = 4          # vision(A), localization, gripper, external
C = SPEC.n_channels   # 2


def plan(actions=None, symbols=None, objects=OBJECTS):
    if actions is None:
        actions = (Action("move_to_obj", "A", 0, 2), Action("pick_up", "A", 2, 4))
    T = actions[-1].end if actions else 0
    if symbols is None:
        symbols = np.zeros((T, N_MODELS, C), np.int8)
        symbols[:, 1:, 1] = -1            # only vision has a second channel
    return Plan(tuple(objects), tuple(actions), symbols)


def test_good_plan_passes():
    batch = build_batch([plan()], SPEC)
    assert batch.shape[0] == 1


def test_unknown_action_type():
    p = plan((Action("move_to_obj", "A", 0, 2), Action("fly_to", "A", 2, 4)))
    with pytest.raises(ValueError, match=r"actions\[1\]\.type: unknown action type 'fly_to'"):
        build_batch([p], SPEC)


def test_unknown_object_class():
    with pytest.raises(ValueError, match=r"objects\[0\] \('A'\): unknown object class 'cube'"):
        build_batch([plan(objects=(("A", "cube"),))], SPEC)


@pytest.mark.parametrize("first_end, second, match", [
    (2, Action("pick_up", "B", 2, 4), r"actions\[1\]: pick_up\(B\) acts on an object the plan does not have"),
    (3, Action("pick_up", "A", 2, 4), r"actions\[1\]: step range \[2, 4\) overlaps the previous action"),
    (2, Action("pick_up", "A", 3, 4), r"actions\[1\]: step range \[3, 4\) leaves a gap"),
    (2, Action("pick_up", "A", 2, 2), r"actions\[1\]: empty step range"),
], ids=["action_on_missing_object", "overlapping_step_ranges", "gap_between_actions", "empty_step_range"])
def test_second_action_refused(first_end, second, match):
    p = plan((Action("move_to_obj", "A", 0, first_end), second))
    with pytest.raises(ValueError, match=match):
        validate_plan(p, SPEC)


def test_empty_plan_and_no_plans():
    with pytest.raises(ValueError, match=r"plans\[0\]\.actions: the plan is empty"):
        validate_plan(Plan(OBJECTS, (), np.zeros((0, N_MODELS, C), np.int8)), SPEC)
    with pytest.raises(ValueError, match="plans: no plans given"):
        build_batch([], SPEC)


def test_symbol_out_of_range_for_its_channel():
    p = plan()
    sym = np.array(p.symbols)
    sym[1, 0, 1] = 2                      # vision size_conflict has symbols 0..1
    with pytest.raises(ValueError, match=r"symbols\[t=1, model 'vision\(A\)', channel size_conflict\]: symbol 2 "
                                         r"out of range; valid symbols are 0..1"):
        validate_plan(plan(symbols=sym), SPEC)
    sym = np.array(p.symbols)
    sym[0, 2, 0] = -2
    with pytest.raises(ValueError, match=r"model 'gripper', channel pressure\]: symbol -2 out of range"):
        validate_plan(plan(symbols=sym), SPEC)


def test_padding_channel_must_be_missing():
    sym = np.array(plan().symbols)
    sym[0, 1, 1] = 0                      # localization has one channel only
    with pytest.raises(ValueError, match=r"model 'localization', channel 1\]: localization has only 1 channel"):
        validate_plan(plan(symbols=sym), SPEC)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_symbols(bad):
    sym = np.array(plan().symbols, np.float64)
    sym[0, 0, 0] = bad
    with pytest.raises(ValueError, match=r"plans\[0\]\.symbols: contains NaN or inf"):
        validate_plan(plan(symbols=sym), SPEC)


def test_symbols_shape_mismatch():
    with pytest.raises(ValueError, match=r"plans\[0\]\.symbols: shape \(4, 3, 2\), expected \(T=4, M=4, C=2\)"):
        validate_plan(plan(symbols=np.zeros((4, 3, 2), np.int8)), SPEC)


def test_bad_status():
    p = plan((Action("move_to_obj", "A", 0, 2, "broken"), Action("pick_up", "A", 2, 4)))
    with pytest.raises(ValueError, match=r"actions\[0\]\.status: 'broken' is not one of"):
        validate_plan(p, SPEC)


# ---- parameters ------------------------------------------------------------------------------------

def test_default_params_are_valid():
    validate_params(default_params(SPEC), SPEC)


def test_cpt_row_not_summing_to_one():
    p = replace_group(default_params(SPEC), 1, A_up=[[0.9, 0.2], [0.02, 0.98]])
    with pytest.raises(ValueError, match=r"params\.A_up\[group 'localization'\]\[0\]: row sums to 1\.1"):
        validate_params(p, SPEC)


def test_cpt_row_negative():
    p = replace_group(default_params(SPEC), 0, pi_up=[1.2, -0.2])
    with pytest.raises(ValueError, match=r"params\.pi_up: contains negative entries"):
        validate_params(p, SPEC)


def test_emission_row_not_summing_to_one():
    p = default_params(SPEC)
    em = np.array(p.emission)
    em[2, 0, 1, :3] = [0.5, 0.3, 0.1]
    with pytest.raises(ValueError, match=r"params\.emission\[group 'gripper', channel 'pressure', z=1\]"):
        validate_params(p._replace(emission=em), SPEC)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_params(bad):
    p = default_params(SPEC)
    low = np.array(p.A_low)
    low[0, 1, 0, 0] = bad
    with pytest.raises(ValueError, match=r"params\.A_low: contains NaN or inf"):
        validate_params(p._replace(A_low=low), SPEC)


def test_params_shape_mismatch_with_spec():
    p = default_params(SPEC)
    with pytest.raises(ValueError, match=r"params\.emission: shape \(4, 1, 2, 3\) does not match the spec's \(4, 2, 2, 3\)"):
        validate_params(p._replace(emission=p.emission[:, :1]), SPEC)
    other = paper_spec(vision_by_class=True)          # 6 groups instead of 4
    with pytest.raises(ValueError, match=r"params\.pi_up: shape \(4, 2\) does not match"):
        validate_params(p, other)


def test_probability_out_of_range():
    with pytest.raises(ValueError, match=r"params\.cause_strength / params\.leak"):
        validate_params(default_params(SPEC)._replace(leak=np.asarray(1.5)), SPEC)


# ---- parameter files -------------------------------------------------------------------------------

def test_params_file_round_trip_and_missing(tmp_path):
    path = save_params(tmp_path / "p.json", default_params(SPEC), SPEC, {"by": "test"})
    params, spec, prov = load_params(path, SPEC)
    assert spec == SPEC and prov == {"by": "test"}
    with pytest.raises(FileFormatError, match="missing.json: file not found"):
        load_params(tmp_path / "missing.json")


def test_params_file_empty_truncated_corrupt(tmp_path):
    path = save_params(tmp_path / "p.json", default_params(SPEC), SPEC)
    text = path.read_text()
    (tmp_path / "empty.json").write_text("")
    with pytest.raises(FileFormatError, match="empty.json: file is empty"):
        load_params(tmp_path / "empty.json")
    (tmp_path / "cut.json").write_text(text[: len(text) // 2])
    with pytest.raises(FileFormatError, match=r"cut.json: not valid JSON \(truncated or corrupt\?\)"):
        load_params(tmp_path / "cut.json")
    (tmp_path / "bad.json").write_text(text.replace('"pi_up"', '"pi_upp"', 1))
    with pytest.raises(FileFormatError, match=r"bad.json: groups\['vision'\]\.pi_up is missing; add \[P\(u=ok\)"):
        load_params(tmp_path / "bad.json")


def test_params_file_bad_row_and_version(tmp_path):
    import json
    path = save_params(tmp_path / "p.json", default_params(SPEC), SPEC)
    doc = json.loads(path.read_text())
    doc["groups"]["gripper"]["A_up"] = [[0.5, 0.6], [0.02, 0.98]]
    (tmp_path / "row.json").write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match=r"row.json: params\.A_up\[group 'gripper'\]\[0\]: row sums to 1\.1"):
        load_params(tmp_path / "row.json")
    doc = json.loads(path.read_text())
    doc["schema_version"] = 2
    (tmp_path / "v.json").write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="v.json: schema_version 2 is not supported"):
        load_params(tmp_path / "v.json")
    with pytest.raises(FileFormatError, match="different specification"):
        load_params(path, paper_spec(shared_external=False))


@pytest.mark.parametrize("on_device", [False, True])
def test_batch_against_params_checked_where_the_batch_lives(on_device):
    # inference entry points check a built batch against the parameters before running: a symbol or a
    # model group the parameters do not have is named, for NumPy batches and device-resident ones
    # (reduced on the device: no copy of the symbols comes back to the host)
    import jax

    from hhmm_jax.fast import filter_fast
    from hhmm_jax.inference import filter_exact
    params = default_params(SPEC)
    batch = build_batch([plan()], SPEC)
    V = np.shape(params.emission)[-1]
    G = np.shape(params.emission)[0]
    sym = np.array(batch.symbols)
    sym[0, 0, 0, 0] = V
    group = np.array(batch.model_group)
    group[0, 0] = G
    put = jax.device_put if on_device else (lambda x: x)
    for bad, msg in ((batch._replace(symbols=put(sym)), rf"batch\.symbols: symbol {V} but params\.emission has only "
                                                        rf"{V} symbols"),
                     (batch._replace(model_group=put(group)), rf"batch\.model_group: group index {G} but params "
                                                              rf"have {G} groups")):
        for run in (filter_exact, filter_fast):
            with pytest.raises(ValueError, match=msg):
                run(params, bad)
