"""Trace files: exact round trip, and clear errors for every kind of broken file."""

import json

import jax
import numpy as np
import pytest

from hhmm_jax.fileio import FileFormatError
from hhmm_jax.params import default_params
from hhmm_jax.sampling import sample
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Traces, load_traces, save_traces


@pytest.fixture(scope="module")
def traces_and_spec():
    spec = paper_spec()
    tr = sample(jax.random.key(0), spec, default_params(spec), 6, max_objects=2)
    B = tr.batch.shape[0]
    extras = {"fault_onset": np.arange(B, dtype=np.int32), "weights": np.linspace(0, 1, B)}
    return Traces(tr.batch, tr.labels, extras), spec


@pytest.fixture
def saved(tmp_path, traces_and_spec):
    tr, spec = traces_and_spec
    path = tmp_path / "traces.npz"
    save_traces(path, tr, spec, provenance={"source": "test", "seed": 0})
    return path


def rewrite(path, mutate):
    """Load the raw archive, let ``mutate`` edit the dict of arrays, write it back."""
    with np.load(path, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    mutate(entries)
    with open(path, "wb") as fh:
        np.savez(fh, **entries)


def edit_meta(entries, **changes):
    meta = json.loads(entries["meta"].tobytes())
    meta.update(changes)
    entries["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)


def test_round_trip_is_exact(saved, traces_and_spec):
    tr, spec = traces_and_spec
    loaded, file_spec, prov = load_traces(saved, spec)
    assert file_spec == spec and prov == {"source": "test", "seed": 0}
    for name in tr.batch._fields:
        a, b = np.asarray(getattr(tr.batch, name)), getattr(loaded.batch, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    for name in tr.labels._fields:
        np.testing.assert_array_equal(np.asarray(getattr(tr.labels, name)), getattr(loaded.labels, name))
        assert getattr(loaded.labels, name).dtype == np.int8
    assert sorted(loaded.extras) == ["fault_onset", "weights"]
    for k, v in tr.extras.items():
        np.testing.assert_array_equal(loaded.extras[k], v)
        assert loaded.extras[k].dtype == v.dtype


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="nope.npz: file not found"):
        load_traces(tmp_path / "nope.npz")


def test_empty_file(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    with pytest.raises(FileFormatError, match="empty.npz: file is empty"):
        load_traces(path)


def test_truncated_file(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match=r"traces.npz: .*truncated or corrupt"):
        load_traces(saved)


@pytest.mark.parametrize("where", [0.1, 0.5, 0.9])
def test_corrupt_bytes(saved, where):
    data = bytearray(saved.read_bytes())
    i = int(len(data) * where)
    data[i:i + 16] = bytes((x ^ 0xA5) for x in data[i:i + 16])
    saved.write_bytes(bytes(data))
    with pytest.raises(FileFormatError, match="traces.npz"):
        load_traces(saved)


def test_not_an_archive(tmp_path):
    path = tmp_path / "text.npz"
    path.write_text("hello, I am not a zip file\n")
    with pytest.raises(FileFormatError, match="text.npz: .*truncated or corrupt"):
        load_traces(path)


def test_wrong_version(saved):
    rewrite(saved, lambda e: edit_meta(e, schema_version=99))
    with pytest.raises(FileFormatError, match="schema_version 99 is not supported"):
        load_traces(saved)


def test_wrong_schema(saved):
    rewrite(saved, lambda e: edit_meta(e, schema="hhmm_jax.params"))
    with pytest.raises(FileFormatError, match="expected a 'hhmm_jax.traces' file"):
        load_traces(saved)


@pytest.mark.parametrize("name", ["batch/active", "labels/u_action", "meta", "extra/weights"])
def test_missing_array(saved, name):
    rewrite(saved, lambda e: e.pop(name))
    with pytest.raises(FileFormatError, match=f"missing array '{name}'"):
        load_traces(saved)


def test_label_shape_mismatch(saved):
    rewrite(saved, lambda e: e.__setitem__("labels/u", e["labels/u"][:, :-1]))
    with pytest.raises(FileFormatError, match=r"labels\.u: shape"):
        load_traces(saved)


def test_batch_shape_mismatch(saved):
    rewrite(saved, lambda e: e.__setitem__("batch/step_mask", e["batch/step_mask"][:-1]))
    with pytest.raises(FileFormatError, match=r"batch\.step_mask: shape"):
        load_traces(saved)


def test_masks_inconsistent_with_spec(saved):
    def flip(e):
        a = e["batch/active"].copy()
        a[0, 0, :] = ~a[0, 0, :]
        e["batch/active"] = a
    rewrite(saved, flip)
    with pytest.raises(FileFormatError, match=r"batch\.active: does not match"):
        load_traces(saved)


def test_symbol_out_of_range_in_file(saved):
    def bad(e):
        s = e["batch/symbols"].copy()
        s[0, 0, 0, 0] = 7
        e["batch/symbols"] = s
    rewrite(saved, bad)
    with pytest.raises(FileFormatError, match=r"batch\.symbols\[0, 0, 0, 0\]: symbol 7 out of range"):
        load_traces(saved)


def test_float_symbols_rejected(saved):
    rewrite(saved, lambda e: e.__setitem__("batch/symbols", e["batch/symbols"].astype(np.float32)))
    with pytest.raises(FileFormatError, match="'batch/symbols' has dtype float32"):
        load_traces(saved)


def test_spec_mismatch(saved):
    with pytest.raises(FileFormatError, match="different specification"):
        load_traces(saved, paper_spec(shared_external=False))


def test_edited_spec_detected(saved):
    def edit(e):
        meta = json.loads(e["meta"].tobytes())
        meta["spec"]["object_classes"].append("cube")
        e["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    rewrite(saved, edit)
    with pytest.raises(FileFormatError, match="spec_fingerprint does not match"):
        load_traces(saved)


def test_save_rejects_inconsistent_traces(tmp_path, traces_and_spec):
    tr, spec = traces_and_spec
    bad = Traces(tr.batch, tr.labels, {"short": np.zeros(1)})
    with pytest.raises(ValueError, match=r"extras\['short'\]: leading axis"):
        save_traces(tmp_path / "x.npz", bad, spec)
    assert not (tmp_path / "x.npz").exists()
