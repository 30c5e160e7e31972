"""Loading a user's own files safely (issue 14): no wrap-around, no unchecked actions, no zip bombs,
no symbol overflow, no defaulted parameter fields."""

import json
import struct
import tempfile
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from hhmm_jax.batch import Action, Plan, build_batch, derive_masks, validate_batch
from hhmm_jax.fileio import FileFormatError, read_json
from hhmm_jax.params import default_params, load_params, params_from_dict, params_to_dict, save_params
from hhmm_jax.sampling import sample
from hhmm_jax.spec import ACTION_TYPES, MAX_SYMBOLS, OBJECT_ACTIONS, ChannelSpec, FailureTypeSpec, Spec, paper_spec
from hhmm_jax.traces import Labels, Traces, load_traces, save_traces

SPEC = paper_spec()


@pytest.fixture(scope="module")
def traces():
    tr = sample(jax.random.key(3), SPEC, default_params(SPEC), 6, max_objects=2)
    tr = jax.tree.map(np.asarray, tr)
    return Traces(tr.batch, tr.labels, {"onset": np.arange(tr.batch.shape[0], dtype=np.int32)})


@pytest.fixture
def saved(tmp_path, traces):
    return save_traces(tmp_path / "t.npz", traces, SPEC)


def rewrite(path, mutate):
    """Let ``mutate`` edit the archive's dict of arrays (``meta`` as a dict), write it back compressed."""
    with np.load(path, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    entries["meta"] = json.loads(entries["meta"].tobytes())
    mutate(entries)
    entries["meta"] = np.frombuffer(json.dumps(entries["meta"]).encode(), np.uint8)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **entries)


def with_value(entries, name, index, value, dtype=np.int16):
    a = entries[name].astype(dtype)
    a[index] = value
    entries[name] = a


def first_active(traces):
    b, t, m = np.argwhere(traces.batch.active)[0]
    return int(b), int(t), int(m)


def rederive(batch, **fields):
    """``batch`` with ``fields`` replaced and the derived masks recomputed (so only structure checks can object)."""
    b = batch._replace(**fields)
    rel, act, bnd = derive_masks(SPEC, b.step_action, b.step_mask, b.action_type, b.action_object, b.action_start,
                                 b.action_mask, b.model_type, b.model_object, b.model_mask)
    return b._replace(related=rel, active=act, boundary=bnd)


# ---- 3: integers do not wrap ------------------------------------------------------------------------

def test_load_refuses_values_that_wrap(saved, traces):
    b, t, m = first_active(traces)
    cases = [("batch/symbols", (b, t, m, 0), 256), ("labels/u", (b, t, m), 257), ("action_status", (0, 0), 257)]
    for name, index, value in cases:
        name = name if "/" in name else f"batch/{name}"
        path = saved.with_name(f"{name.replace('/', '_')}.npz")
        path.write_bytes(saved.read_bytes())
        rewrite(path, lambda e: with_value(e, name, index, value))
        with pytest.raises(FileFormatError, match=rf"array '{name}': value {value} at .* cannot be stored as int8"):
            load_traces(path)


def test_load_accepts_wider_stored_ints_that_fit(saved, traces):
    rewrite(saved, lambda e: e.__setitem__("batch/symbols", e["batch/symbols"].astype(np.int64)))
    loaded, _, _ = load_traces(saved)
    assert loaded.batch.symbols.dtype == np.int8
    np.testing.assert_array_equal(loaded.batch.symbols, traces.batch.symbols)


def test_save_refuses_values_that_wrap(tmp_path, traces):
    b, t, m = first_active(traces)
    sym = traces.batch.symbols.astype(np.int16)
    sym[b, t, m, 0] = 256
    with pytest.raises(ValueError, match=r"traces\.batch\.symbols: value 256 at .* cannot be stored as int8"):
        save_traces(tmp_path / "x.npz", traces._replace(batch=traces.batch._replace(symbols=sym)), SPEC)
    mask = traces.batch.step_mask.astype(np.int32) * 2
    with pytest.raises(ValueError, match=r"traces\.batch\.step_mask: value 2 .* cannot be stored as bool"):
        save_traces(tmp_path / "x.npz", traces._replace(batch=traces.batch._replace(step_mask=mask)), SPEC)
    u = traces.labels.u.astype(np.int16)
    u[b, t, m] = 257
    with pytest.raises(ValueError, match=r"traces\.labels\.u: value 257"):
        save_traces(tmp_path / "x.npz", traces._replace(labels=traces.labels._replace(u=u)), SPEC)
    assert not (tmp_path / "x.npz").exists()


# ---- 4: actions, statuses and steps agree ----------------------------------------------------------

def small_batch():
    acts = (Action("move_to_obj", "A", 0, 2), Action("pick_up", "A", 2, 5, "failure"), Action("put_down", "A", 5, 6))
    sym = np.zeros((6, 4, 2), np.int8)
    sym[:, 1:, 1] = -1
    return build_batch([Plan((("A", "pin"),), acts, sym)] * 2, SPEC)


def edited(field, index, value):
    batch = small_batch()
    a = np.array(getattr(batch, field))
    a[index] = value
    return rederive(batch, **{field: a})


@pytest.mark.parametrize("field, index, value, message", [
    ("action_end", (1, 0), 3, r"batch\.action_start\[plan 1, action 1\]: 2, but the previous action ends at step 3; "
                              r"actions must tile"),
    ("action_start", (0, 0), 1, r"batch\.action_start\[plan 0, action 0\]: 1, but the previous action ends at step 0"),
    ("action_end", (0, 2), 7, r"batch\.step_mask\[plan 0, step 6\]: False, but the plan's actions cover steps \[0, 7\)"),
    ("action_end", (0, 2), 9, r"batch\.action_end\[plan 0, action 2\]: 9 is past the batch's last step"),
    ("step_action", (1, 2), 0, r"batch\.step_action\[plan 1, step 2\]: 0, but step 2 lies in action 1"),
    ("step_action", (0, 7), 2, r"batch\.step_action\[plan 0, step 7\]: 2 after the plan's last step 5"),
    ("step_mask", (0, 7), True, r"batch\.step_mask\[plan 0, step 7\]: True, but the plan's actions cover steps \[0, 6\)"),
    ("action_status", (0, 1), 5, r"batch\.action_status\[plan 0, action 1\]: 5 is not a status code"),
    ("action_status", (0, 0), 2, r"batch\.action_status\[plan 0, action 0\]: 'running' \(2\) on an action that is not"),
    ("action_status", (1, 3), 0, r"batch\.action_status\[plan 1, action 3\]: 0 on a padding action .* holds -1"),
    ("action_end", (1, 3), 6, r"batch\.action_end\[plan 1, action 3\]: 6 on a padding action"),
    ("action_object", (0, 1), -1, r"batch\.action_object\[plan 0, action 1\]: -1 for a pick_up action"),
    ("action_mask", (0, 1), False, r"batch\.action_type\[plan 0, action 1\]: 2 on a padding action"),
])
def test_validate_batch_checks_action_structure(field, index, value, message):
    validate_batch(small_batch(), SPEC)
    with pytest.raises(ValueError, match=message):
        validate_batch(edited(field, index, value), SPEC)


def test_real_action_after_padding_refused():
    batch = small_batch()
    fields = {f: np.array(getattr(batch, f)) for f in ("action_mask", "action_type", "action_object", "action_start",
                                                       "action_end", "action_status")}
    for f, fill in (("action_mask", False), ("action_type", -1), ("action_object", -1), ("action_start", 0),
                    ("action_end", 0), ("action_status", -1)):
        fields[f][0, 1] = fill
    with pytest.raises(ValueError, match=r"batch\.action_mask\[plan 0, action 2\]: a real action after a padding one"):
        validate_batch(rederive(batch, **fields), SPEC)


def test_running_last_action_and_empty_plans_pass():
    batch = small_batch()
    status = np.array(batch.action_status)
    status[0, 2] = 2
    validate_batch(batch._replace(action_status=status), SPEC)
    acts = (Action("move_to_loc", "dock", 0, 3, "running"),)
    sym = np.zeros((3, 3, 2), np.int8)
    sym[:, :, 1] = -1
    validate_batch(build_batch([Plan((), acts, sym)], SPEC, shape=(4, 8, 4, 4)), SPEC)   # 3 empty padding plans


def test_moved_action_end_in_a_file_is_refused(saved, traces):
    def move(e):
        end = e["batch/action_end"].copy()
        end[0, 0] += 1
        e["batch/action_end"] = end
    rewrite(saved, move)
    with pytest.raises(FileFormatError, match=r"t\.npz: batch\.action_start\[plan 0, action 1\]"):
        load_traces(saved)


# ---- 11: member names and sizes are checked before decompressing -----------------------------------

def count_decompressed(monkeypatch):
    total = [0]
    read = zipfile.ZipExtFile.read

    def counting(self, n=-1):
        out = read(self, n)
        total[0] += len(out)
        return out
    monkeypatch.setattr(zipfile.ZipExtFile, "read", counting)
    return total


def test_unknown_member_refused(saved):
    for name in ("batch/evil", "notes", "extra/unlisted"):
        rewrite(saved, lambda e: e.__setitem__(name, np.zeros(3)))
        with pytest.raises(FileFormatError, match=rf"unexpected member '{name}\.npy'"):
            load_traces(saved)
        rewrite(saved, lambda e: e.pop(name))
    with zipfile.ZipFile(saved, "a") as zf:
        zf.writestr("readme.txt", "hello")
    with pytest.raises(FileFormatError, match=r"unexpected member 'readme\.txt'"):
        load_traces(saved)


@pytest.mark.parametrize("name", ["labels/u", "extra/onset"])
def test_bomb_refused_before_decompressing(saved, traces, monkeypatch, name):
    bomb, B = 64 << 20, traces.batch.shape[0]
    rewrite(saved, lambda e: e.__setitem__(name, np.zeros((B, bomb // B), np.uint8)))
    assert saved.stat().st_size < bomb // 100
    total = count_decompressed(monkeypatch)
    with pytest.raises(FileFormatError, match=rf"member '{name}\.npy' would decompress to \d+ bytes, more than"):
        load_traces(saved)
    assert total[0] < 1 << 20


def test_header_disagreeing_with_meta_refused(saved, traces):
    B, T, K, M, C = traces.batch.shape
    rewrite(saved, lambda e: e.__setitem__("batch/active", np.zeros((B, T, M + 1), bool)))
    with pytest.raises(FileFormatError, match=rf"batch\.active: shape \({B}, {T}, {M + 1}\), expected \({B}, {T}, {M}\)"):
        load_traces(saved)


def test_extra_over_the_per_plan_limit_refused(saved):
    rewrite(saved, lambda e: e.__setitem__("extra/onset", np.zeros((len(e["extra/onset"]), 3 << 18), np.float32)))
    with pytest.raises(FileFormatError, match=r"extra/onset\.npy' would decompress"):
        load_traces(saved)


def forge_size(path, member, size):
    """Overwrite ``member``'s uncompressed size in the zip's central directory (what ``ZipInfo.file_size`` reads)."""
    raw = bytearray(path.read_bytes())
    i = raw.find(b"PK\x01\x02")
    while i >= 0:
        n = struct.unpack_from("<H", raw, i + 28)[0]
        if raw[i + 46:i + 46 + n] == member.encode():
            struct.pack_into("<I", raw, i + 24, size)
            path.write_bytes(bytes(raw))
            return
        i = raw.find(b"PK\x01\x02", i + 4)
    raise AssertionError(f"{member} not in {path}")


def test_directory_size_disagreeing_with_header_refused(saved):
    with zipfile.ZipFile(saved) as zf:
        size = zf.getinfo("batch/step_action.npy").file_size
    forge_size(saved, "batch/step_action.npy", size + 64)
    with pytest.raises(FileFormatError, match=r"member 'batch/step_action\.npy' holds \d+ bytes, but its header declares"):
        load_traces(saved)


def test_bomb_lying_about_its_size_reads_only_the_header(saved, traces, monkeypatch):
    B, T, K, M, C = traces.batch.shape
    wide = (64 << 20) // (B * T)
    rewrite(saved, lambda e: e.__setitem__("labels/u", np.zeros((B, T, wide), np.int8)))      # 64 MiB
    forge_size(saved, "labels/u.npy", 16384)   # within what int64 labels would take: passes the directory check
    total = count_decompressed(monkeypatch)
    with pytest.raises(FileFormatError, match=rf"labels\.u: shape \({B}, {T}, {wide}\), expected \({B}, {T}, {M}\)"):
        load_traces(saved)
    assert total[0] < 1 << 20


def test_missing_or_bad_meta_shape_refused(saved):
    rewrite(saved, lambda e: e["meta"].pop("shape"))
    with pytest.raises(FileFormatError, match=r"metadata 'shape' must be"):
        load_traces(saved)


def test_unknown_meta_keys_are_ignored(saved, traces):
    rewrite(saved, lambda e: e["meta"].update(written_by={"tool": "x"}, some_future_field=[1, 2]))
    loaded, _, _ = load_traces(saved, SPEC)
    np.testing.assert_array_equal(loaded.batch.symbols, traces.batch.symbols)


def test_traces_schema_version_true_refused(saved):
    rewrite(saved, lambda e: e["meta"].__setitem__("schema_version", True))
    with pytest.raises(FileFormatError, match="schema_version True is not supported"):
        load_traces(saved)


# ---- 13: at most 127 symbols a channel; build_batch's output always validates ----------------------

def test_too_many_symbols_refused_by_the_spec():
    chan = ChannelSpec("score", tuple(f"s{i}" for i in range(MAX_SYMBOLS + 1)))
    with pytest.raises(ValueError, match=r"Spec\.failure_types\['sensor'\]\.channels\['score'\]: 128 symbols, but a "
                                         r"channel may have at most 127 .* merge symbols or bin the reading coarser"):
        Spec((FailureTypeSpec("sensor", False, (chan,)),), (("move_to_loc", ("sensor",)),), ("pin",))


@st.composite
def specs_and_plans(draw):
    n_sym = st.one_of(st.integers(2, 4), st.integers(120, 140))
    fts = tuple(FailureTypeSpec(f"f{i}", draw(st.booleans()), tuple(
        ChannelSpec(f"c{j}", tuple(f"v{v}" for v in range(draw(n_sym)))) for j in range(draw(st.integers(1, 2)))),
        group_by_class=draw(st.booleans())) for i in range(draw(st.integers(1, 3))))
    names = [f.name for f in fts]
    relations = tuple((a, tuple(draw(st.lists(st.sampled_from(names), unique=True)))) for a in ACTION_TYPES)
    classes = ("c0", "c1")[:draw(st.integers(1, 2))]
    try:
        spec = Spec(fts, relations, classes, respect_objects=draw(st.booleans()))
    except ValueError:
        assume(False)
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    plans = []
    for _ in range(draw(st.integers(1, 3))):
        objects = tuple((f"o{i}", draw(st.sampled_from(classes))) for i in range(draw(st.integers(0, 2))))
        kinds = [a for a in ACTION_TYPES if objects or a not in OBJECT_ACTIONS]
        acts, t = [], 0
        n_act = draw(st.integers(1, 4))
        for k in range(n_act):
            typ = draw(st.sampled_from(kinds))
            target = draw(st.sampled_from([n for n, _ in objects])) if typ in OBJECT_ACTIONS else "dock"
            status = draw(st.sampled_from(["success", "failure"] + (["running"] if k == n_act - 1 else [])))
            d = draw(st.integers(1, 3))
            acts.append(Action(typ, target, t, t + d, status))
            t += d
        plan = Plan(objects, tuple(acts), np.zeros((0,)))
        models = plan.models(spec)
        nsym = spec.n_symbols_table()[[m.failure_type for m in models]]           # [M, C]
        sym = np.where(nsym > 0, rng.integers(-1, np.maximum(nsym, 1), size=(t,) + nsym.shape), -1)
        plans.append(Plan(objects, tuple(acts), sym))
    return spec, plans


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(specs_and_plans())
def test_build_batch_output_always_validates_and_round_trips(case):
    spec, plans = case
    batch = build_batch(plans, spec)
    validate_batch(batch, spec)
    for b, p in enumerate(plans):
        T, M = p.n_steps, len(p.models(spec))
        want = np.where(np.asarray(batch.active)[b, :T, :M, None], p.symbols, -1)
        np.testing.assert_array_equal(batch.symbols[b, :T, :M], want)
        assert (batch.symbols[b, T:] == -1).all() and (batch.symbols[b, :, M:] == -1).all()
    B, T, K, M, _ = batch.shape
    labels = [np.full((B, T, M), -1, np.int8), np.full((B, T, M), -1, np.int8), np.full((B, K, M), -1, np.int8)]
    with tempfile.TemporaryDirectory() as d:
        path = save_traces(Path(d) / "t.npz", Traces(batch, Labels(*labels), {}), spec)
        loaded, _, _ = load_traces(path, spec)
    for name in batch._fields:
        np.testing.assert_array_equal(getattr(loaded.batch, name), getattr(batch, name), err_msg=name)


# ---- 14: every parameter field is required ---------------------------------------------------------

def params_doc():
    return params_to_dict(default_params(SPEC), SPEC, {"by": "test"})


def without(doc, *keys):
    d = doc
    for k in keys[:-1]:
        d = d[k]
    del d[keys[-1]]
    return doc


@pytest.mark.parametrize("edit, message", [
    (lambda d: without(d, "spec_fingerprint"), r"spec_fingerprint is missing; add the spec's fingerprint"),
    (lambda d: d.update(spec_fingerprint=None), r"spec_fingerprint is missing"),
    (lambda d: without(d, "groups", "gripper", "cause_strength"),
     r"groups\['gripper'\]\.cause_strength is missing; add the noisy-OR strength"),
    (lambda d: without(d, "leak"), r"leak is missing; add the probability that an action fails"),
    (lambda d: without(d, "provenance"), r"provenance is missing"),
    (lambda d: d["groups"]["vision"].update(cause_strength=True), r"groups\['vision'\]\.cause_strength must be a number"),
    (lambda d: d.update(leak="0.02"), r"leak must be a number, got '0.02'"),
    (lambda d: d["groups"]["vision"].update(pi_up=[True, False]), r"groups\['vision'\]\.pi_up must hold numbers only"),
    (lambda d: d["groups"]["vision"].update(pi_up=[0.9, None]), r"groups\['vision'\]\.pi_up must hold numbers only"),
    (lambda d: d.update(schema_version=True), r"expected schema 'hhmm_jax\.params' with schema_version 1"),
    (lambda d: d.update(groups=[1, 2]), r"groups must be a JSON object"),
    (lambda d: d["groups"].update(vision=None), r"groups\.vision is missing"),
])
def test_params_document_requires_every_field(edit, message):
    doc = params_doc()
    edit(doc)
    with pytest.raises(FileFormatError, match=message):
        params_from_dict(doc, "p.json")


def test_params_file_schema_version_true_refused(tmp_path):
    path = save_params(tmp_path / "p.json", default_params(SPEC), SPEC)
    doc = json.loads(path.read_text())
    doc["schema_version"] = True
    path.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="p.json: schema_version True is not supported"):
        load_params(path)
    with pytest.raises(FileFormatError, match="schema_version True is not supported"):
        read_json(path, "hhmm_jax.params", (1,))


def test_params_unknown_top_level_keys_ignored():
    doc = params_doc()
    doc["written_by"] = {"tool": "hhmm-fi", "version": "x"}
    params, spec, prov = params_from_dict(doc)
    assert spec == SPEC and prov == {"by": "test"}
