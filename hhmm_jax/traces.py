"""Traces: a padded batch of plans with its ground truth, and their file format.

Both the generative sampler (:mod:`hhmm_jax.sampling`) and the simulator
(:mod:`mjx_env`) produce :class:`Traces`.

File format (:func:`save_traces` / :func:`load_traces`): one NumPy ``.npz``
archive (zip, compressed, no pickles), written atomically, holding

- ``batch/<field>`` for every :class:`~hhmm_jax.batch.PlanBatch` field
  (``batch/symbols`` ``[B, T, M, C]`` int8, so a channel has at most
  :data:`~hhmm_jax.spec.MAX_SYMBOLS` = 127 symbols, ``batch/step_mask``
  ``[B, T]`` bool, ..., ``batch/boundary`` ``[B, T, M]`` bool; dtypes as
  documented there);
- ``labels/u``, ``labels/z`` ``[B, T, M]`` and ``labels/u_action``
  ``[B, K, M]``, int8 in ``{-1, 0, 1}`` (see :class:`Labels`);
- ``extra/<name>`` for each entry of ``Traces.extras`` (leading axis ``B``;
  numeric or bool arrays only);
- ``meta``: a ``uint8`` array of UTF-8 JSON::

      {"schema": "hhmm_jax.traces", "schema_version": 1,
       "spec": {...Spec.to_dict()...}, "spec_fingerprint": "...",
       "shape": {"B": B, "T": T, "K": K, "M": M, "C": C},
       "extras": ["<name>", ...], "provenance": {...},
       "object_names": [["cup1", "bottle1"], ...],   # optional, one list per plan
       "written_by": {...hhmm_jax.provenance.environment_info()...}}

  ``object_names`` (imported logs) gives each plan's objects their display
  names, in object-index order; without it objects are named ``A, B, ...``.

On load, before anything but ``meta`` (at most 16 MiB) is decompressed, the
archive may hold only these members (``<name>.npy`` each; extras only those
``meta`` lists), and each member's size in the zip directory and its ``.npy``
header (dtype kind, shape) must agree with ``meta["shape"]`` (extras: leading
axis ``B``, at most 1 MiB + 4 KiB * T bytes a plan). Then every array must be
present, each value must fit the documented dtype (a stored int16 symbol of
256 is refused, not wrapped to 0), the fingerprint must match the stored
spec (and the caller's spec if given), and
:func:`~hhmm_jax.batch.validate_batch` must pass (actions tile each plan's
steps, statuses are known, the derived masks agree with the spec's relation
table). Every problem raises :class:`~hhmm_jax.fileio.FileFormatError`
naming the file. Metadata keys other than these are ignored.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np
from numpy.lib import format as npy_format

from hhmm_jax.batch import PlanBatch, validate_batch
from hhmm_jax.fileio import FileFormatError, atomic_write
from hhmm_jax.provenance import environment_info
from hhmm_jax.spec import Spec

TRACES_SCHEMA = "hhmm_jax.traces"
TRACES_VERSION = 1


class Labels(NamedTuple):
    """Ground-truth hidden states of every model (a pytree of arrays).

    Attributes:
      u: ``[B, T, M]`` int8 upper state (0 ok, 1 faulty) at each step; on a
        passive step the model's last state is extended; ``-1`` before the
        model's first active action, on padding and for padded models.
      z: ``[B, T, M]`` int8 lower state on active steps, ``-1`` elsewhere.
      u_action: ``[B, K, M]`` int8 upper state during each action the model
        is related to, ``-1`` elsewhere.
    """

    u: Any
    z: Any
    u_action: Any


class Traces(NamedTuple):
    """A batch, its labels, and optional per-plan extras from the source.

    Attributes:
      batch: the observations (:class:`PlanBatch`).
      labels: the hidden truth (:class:`Labels`).
      extras: a dict of NumPy arrays with leading axis ``B`` (e.g. fault
        onset steps from the simulator); may be empty.
      object_names: ``[B][O_b]`` display names of each plan's objects, or
        ``None`` for the default ``A, B, ...``.
    """

    batch: PlanBatch
    labels: Labels
    extras: dict
    object_names: tuple | None = None


# ---- file format ----------------------------------------------------------------------------------

_BATCH_DTYPES = {"symbols": np.int8, "step_mask": np.bool_, "step_action": np.int32,
                 "action_type": np.int32, "action_object": np.int32, "action_start": np.int32,
                 "action_end": np.int32, "action_status": np.int8, "action_mask": np.bool_,
                 "model_mask": np.bool_, "model_type": np.int32, "model_object": np.int32,
                 "model_group": np.int32, "related": np.bool_, "active": np.bool_, "boundary": np.bool_}
_BATCH_AXES = {"symbols": "BTMC", "step_mask": "BT", "step_action": "BT", "action_type": "BK",
               "action_object": "BK", "action_start": "BK", "action_end": "BK", "action_status": "BK",
               "action_mask": "BK", "model_mask": "BM", "model_type": "BM", "model_object": "BM",
               "model_group": "BM", "related": "BKM", "active": "BTM", "boundary": "BTM"}
_LABEL_DTYPE = np.int8
_LABEL_AXES = {"u": "BTM", "z": "BTM", "u_action": "BKM"}

_MAX_META_BYTES = 16 << 20
"""The largest ``meta`` member a reader accepts."""
_HEADER_SLACK = 16 << 10
"""Room for a member's ``.npy`` header on top of its data bytes."""
_EXTRA_BYTES_PER_PLAN = (1 << 20, 4 << 10)
"""An extra array may hold at most ``a + b * T`` bytes per plan (``(a, b)``)."""


def _unrepresentable(a: np.ndarray, dtype) -> str | None:
    """Why ``a`` does not survive a cast to ``dtype`` (its first value that would wrap or change), or None."""
    dtype = np.dtype(dtype)
    if a.dtype == dtype or a.size == 0:
        return None
    with np.errstate(invalid="ignore"):
        bad = a.astype(dtype) != a
    if not bad.any():
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    limits = "0 or 1" if dtype.kind == "b" else f"integers {np.iinfo(dtype).min}..{np.iinfo(dtype).max}"
    return f"value {a[idx]} at {list(idx)} cannot be stored as {dtype} ({limits}) without changing it"


def _exact_cast(value, dtype, where: str) -> np.ndarray:
    """``value`` as a ``dtype`` array; ``ValueError`` naming ``where`` if a value would wrap or change."""
    a = np.asarray(value)
    problem = _unrepresentable(a, dtype)
    if problem:
        raise ValueError(f"{where}: {problem}; fix the values (see the field's documented range)")
    return a.astype(dtype, copy=False)


def _array_entries(traces: Traces) -> dict[str, np.ndarray]:
    out = {}
    for name, value in traces.batch._asdict().items():
        out[f"batch/{name}"] = _exact_cast(value, _BATCH_DTYPES[name], f"traces.batch.{name}")
    for name, value in traces.labels._asdict().items():
        out[f"labels/{name}"] = _exact_cast(value, _LABEL_DTYPE, f"traces.labels.{name}")
    B = out["batch/symbols"].shape[0]
    for name, value in (traces.extras or {}).items():
        a = np.asarray(value)
        if a.dtype.kind not in "biuf":
            raise ValueError(f"traces.extras[{name!r}]: dtype {a.dtype} is not numeric or bool")
        if a.ndim == 0 or a.shape[0] != B:
            raise ValueError(f"traces.extras[{name!r}]: leading axis must be B={B}, got shape {a.shape}")
        out[f"extra/{name}"] = a
    return out


def save_traces(path: str | Path, traces: Traces, spec: Spec, provenance: Mapping | None = None) -> Path:
    """Validate ``traces`` against ``spec`` and write them atomically (format: module docstring).

    Returns the path written. ``provenance`` must be JSON-serialisable. Raises ``ValueError`` naming
    the array where a value does not fit its documented dtype (nothing wraps around).
    """
    arrays = _array_entries(traces)
    batch = PlanBatch(*(arrays[f"batch/{f}"] for f in PlanBatch._fields))
    validate_batch(batch, spec)
    _check_labels(batch, Labels(*(arrays[f"labels/{f}"] for f in Labels._fields)), "traces")
    B, T, K, M, C = batch.shape
    meta = {"schema": TRACES_SCHEMA, "schema_version": TRACES_VERSION,
            "spec": spec.to_dict(), "spec_fingerprint": spec.fingerprint(),
            "shape": {"B": B, "T": T, "K": K, "M": M, "C": C},
            "extras": sorted(traces.extras or {}), "provenance": dict(provenance or {}),
            "written_by": environment_info()}
    if traces.object_names is not None:
        meta["object_names"] = _check_object_names(traces.object_names, batch, "traces.object_names")
    blob = json.dumps(meta, allow_nan=False).encode("utf-8")
    if len(blob) > _MAX_META_BYTES:
        raise ValueError(f"provenance: the metadata would take {len(blob)} bytes, more than the "
                         f"{_MAX_META_BYTES} a reader accepts; keep provenance small")
    arrays["meta"] = np.frombuffer(blob, np.uint8)
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def _check_labels(batch: PlanBatch, labels: Labels, where: str) -> None:
    B, T, K, M, _ = batch.shape
    for name, shape in (("u", (B, T, M)), ("z", (B, T, M)), ("u_action", (B, K, M))):
        a = np.asarray(getattr(labels, name))
        if a.shape != shape:
            raise ValueError(f"{where}.labels.{name}: shape {a.shape}, expected {shape}")
        if np.any((a < -1) | (a > 1)):
            raise ValueError(f"{where}.labels.{name}: values outside {{-1, 0, 1}}")


def _check_object_names(names, batch: PlanBatch, where: str) -> list[list[str]]:
    """``[B][O_b]`` strings, at least as many per plan as the objects its actions and models use."""
    B = batch.shape[0]
    if not isinstance(names, (list, tuple)) or len(names) != B:
        raise ValueError(f"{where}: expected one list of names per plan (B={B})")
    used = np.maximum(np.asarray(batch.model_object).max(1, initial=-1),
                      np.asarray(batch.action_object).max(1, initial=-1)) + 1
    out = []
    for b, row in enumerate(names):
        if not isinstance(row, (list, tuple)) or not all(isinstance(n, str) for n in row) or len(row) < used[b]:
            raise ValueError(f"{where}[{b}]: expected a list of at least {used[b]} object names, got {row!r}")
        out.append(list(row))
    return out


def _read_npy(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, name: str, kinds: str, expect: str,
              max_bytes: int, shape_problem) -> np.ndarray:
    """Member ``name`` of the archive, checked before its data is decompressed.

    The zip directory's uncompressed size must be at most ``max_bytes`` of data plus a header; the
    ``.npy`` header's dtype kind must be in ``kinds`` (else the error says ``expect``ed), its shape
    accepted by ``shape_problem(shape) -> str | None``, and the size exactly header plus data.
    """
    if info.file_size > max_bytes + _HEADER_SLACK:
        raise FileFormatError(f"{path}: member {info.filename!r} would decompress to {info.file_size} bytes, "
                              f"more than the metadata's shape allows ({max_bytes} data bytes); a corrupt or "
                              "hostile file: re-create it with save_traces")
    with zf.open(info) as fh:
        version = npy_format.read_magic(fh)
        if version not in ((1, 0), (2, 0)):
            raise FileFormatError(f"{path}: array {name!r}: unsupported .npy format version {version}")
        read_header = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
        shape, fortran, dtype = read_header(fh)
        if dtype.hasobject or dtype.kind not in kinds:
            raise FileFormatError(f"{path}: array {name!r} has dtype {dtype}, expected {expect}")
        problem = shape_problem(shape)
        if problem:
            raise FileFormatError(f"{path}: {problem}")
        n_bytes = math.prod(shape) * dtype.itemsize
        if n_bytes > max_bytes:
            raise FileFormatError(f"{path}: array {name!r} of shape {shape} {dtype} takes {n_bytes} bytes, more "
                                  f"than the {max_bytes} allowed; keep it smaller")
        if info.file_size != fh.tell() + n_bytes:
            raise FileFormatError(f"{path}: member {info.filename!r} holds {info.file_size} bytes, but its "
                                  f"header declares {shape} {dtype}; a corrupt or hostile file: re-create it")
        data = bytearray(n_bytes)
        if fh.readinto(data) != n_bytes:
            raise FileFormatError(f"{path}: array {name!r} is truncated")
    a = np.frombuffer(data, dtype)
    return a.reshape(shape[::-1]).T if fortran else a.reshape(shape)


def _members(zf: zipfile.ZipFile, path: Path) -> dict[str, zipfile.ZipInfo]:
    """The archive's members by array name (``"batch/symbols"`` for ``batch/symbols.npy``); unknown names refused."""
    known = {"meta"} | {f"batch/{f}" for f in PlanBatch._fields} | {f"labels/{f}" for f in Labels._fields}
    out = {}
    for info in zf.infolist():
        name = info.filename[:-4] if info.filename.endswith(".npy") else None
        if name is None or not (name in known or (name.startswith("extra/") and len(name) > 6)):
            raise FileFormatError(f"{path}: unexpected member {info.filename!r}; a traces archive holds only "
                                  "meta.npy, batch/<field>.npy, labels/<field>.npy and extra/<name>.npy")
        if name in out:
            raise FileFormatError(f"{path}: member {info.filename!r} appears twice; re-create the file")
        out[name] = info
    return out


def _read_meta(zf: zipfile.ZipFile, members: dict, path: Path) -> tuple[dict, Spec, dict]:
    """``(meta, spec, shape)`` of the archive, checked: schema, version, spec and fingerprint, shape, extras."""
    if "meta" not in members:
        raise FileFormatError(f"{path}: missing array 'meta' (not a {TRACES_SCHEMA!r} file?)")
    raw = _read_npy(zf, members["meta"], path, "meta", "u", "uint8", _MAX_META_BYTES,
                    lambda s: None if len(s) == 1 else f"array 'meta': shape {s}, expected 1-D UTF-8 bytes")
    if raw.dtype.itemsize != 1:
        raise FileFormatError(f"{path}: array 'meta' has dtype {raw.dtype}, expected uint8")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise FileFormatError(f"{path}: 'meta' is not valid JSON: {e}") from e
    if not isinstance(meta, dict) or meta.get("schema") != TRACES_SCHEMA:
        found = meta.get("schema") if isinstance(meta, dict) else type(meta).__name__
        raise FileFormatError(f"{path}: expected a {TRACES_SCHEMA!r} file, found schema {found!r}")
    version = meta.get("schema_version")
    if type(version) is not int or version != TRACES_VERSION:
        raise FileFormatError(f"{path}: schema_version {version!r} is not supported "
                              f"(this version reads [{TRACES_VERSION}]); re-create the file")
    try:
        file_spec = Spec.from_dict(meta["spec"])
    except (KeyError, ValueError) as e:
        raise FileFormatError(f"{path}: bad 'spec' in metadata: {e}") from e
    if meta.get("spec_fingerprint") != file_spec.fingerprint():
        raise FileFormatError(f"{path}: spec_fingerprint does not match its spec (edited by hand?)")
    shape = meta.get("shape")
    if (not isinstance(shape, dict) or sorted(shape) != sorted("BTKMC")
            or any(type(v) is not int or v < 0 for v in shape.values())):
        raise FileFormatError(f"{path}: metadata 'shape' must be {{\"B\": B, \"T\": T, \"K\": K, \"M\": M, "
                              f"\"C\": C}} (counts >= 0), got {shape!r}; re-create the file with save_traces")
    extras = meta.get("extras", [])
    if not isinstance(extras, list) or any(not isinstance(n, str) for n in extras) or len(set(extras)) != len(extras):
        raise FileFormatError(f"{path}: metadata 'extras' must be a list of distinct array names, got {extras!r}")
    for name in members:
        if name.startswith("extra/") and name[6:] not in extras:
            raise FileFormatError(f"{path}: unexpected member {name + '.npy'!r} (not listed in the metadata's "
                                  "'extras'); remove it or re-create the file with save_traces")
    return meta, file_spec, shape


def _read_arrays(zf: zipfile.ZipFile, members: dict, path: Path, shape: dict, extras: list) -> dict:
    """Every batch, label and extra array, each checked against ``shape`` before it is decompressed."""
    def exact(name, axes):
        want = tuple(shape[a] for a in axes)
        return lambda s: None if s == want else f"{name.replace('/', '.')}: shape {s}, expected {want}"

    def get(name, *how):
        if name not in members:
            raise FileFormatError(f"{path}: missing array {name!r}")
        return _read_npy(zf, members[name], path, name, *how)

    out = {}
    tables = [(f"batch/{f}", _BATCH_AXES[f], dt) for f, dt in _BATCH_DTYPES.items()]
    tables += [(f"labels/{f}", axes, _LABEL_DTYPE) for f, axes in _LABEL_AXES.items()]
    for name, axes, dt in tables:
        boolean = dt is np.bool_   # bool arrays stay bool; integer ones may be stored as any integer type (<= 8 bytes)
        size = math.prod(shape[a] for a in axes) * (1 if boolean else 8)
        out[name] = get(name, "b" if boolean else "iu", str(np.dtype(dt)), size, exact(name, axes))
    B, T = shape["B"], shape["T"]
    per_plan = _EXTRA_BYTES_PER_PLAN[0] + _EXTRA_BYTES_PER_PLAN[1] * T
    for e in extras:
        name = f"extra/{e}"
        out[name] = get(name, "biuf", "a numeric or bool dtype", B * per_plan, lambda s, n=name: (
            None if len(s) and s[0] == B else f"array {n!r} has shape {s}; its leading axis must be B={B}"))
    return out


def load_traces(path: str | Path, spec: Spec | None = None) -> tuple[Traces, Spec, dict]:
    """Read and validate a traces file; if ``spec`` is given it must match the file's.

    Member names and sizes are checked against the metadata before any array is decompressed.

    Returns:
      ``(traces, spec, provenance)`` with NumPy arrays in the documented dtypes.

    Raises:
      FileFormatError: naming the file and the problem (missing, empty,
        truncated or corrupt, unknown member, member larger than the metadata
        allows, wrong schema or version, missing or misshapen array, a value
        its dtype cannot hold, inconsistent masks or actions, spec mismatch).
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise FileFormatError(f"{path}: file is empty")
    try:
        with zipfile.ZipFile(path) as zf:
            members = _members(zf, path)
            meta, file_spec, shape = _read_meta(zf, members, path)
            entries = _read_arrays(zf, members, path, shape, meta.get("extras", []))
    except FileFormatError:
        raise
    except Exception as e:  # noqa: BLE001 -- zip, zlib, header and dtype errors all mean "corrupt"
        raise FileFormatError(f"{path}: not a readable traces archive (truncated or corrupt?): "
                              f"{type(e).__name__}: {e}") from e
    if spec is not None and spec.fingerprint() != file_spec.fingerprint():
        raise FileFormatError(f"{path}: traces were made for a different specification "
                              f"(fingerprint {file_spec.fingerprint()} != {spec.fingerprint()})")

    def get(name: str, dtype) -> np.ndarray:
        problem = _unrepresentable(entries[name], dtype)
        if problem:
            raise FileFormatError(f"{path}: array {name!r}: {problem}; the file was edited or written by "
                                  "another tool: re-create it with save_traces")
        return entries[name].astype(dtype, copy=False)

    batch = PlanBatch(**{f: get(f"batch/{f}", dt) for f, dt in _BATCH_DTYPES.items()})
    labels = Labels(*(get(f"labels/{f}", _LABEL_DTYPE) for f in Labels._fields))
    try:
        validate_batch(batch, file_spec)
        _check_labels(batch, labels, "traces")
    except ValueError as e:
        raise FileFormatError(f"{path}: {e}") from e
    extras = {name: entries[f"extra/{name}"] for name in meta.get("extras", [])}
    provenance = meta.get("provenance", {})
    if not isinstance(provenance, dict):
        raise FileFormatError(f"{path}: 'provenance' must be a JSON object")
    try:
        names = meta.get("object_names")
        names = None if names is None else tuple(map(tuple, _check_object_names(names, batch, "object_names")))
    except ValueError as e:
        raise FileFormatError(f"{path}: {e}") from e
    return Traces(batch=batch, labels=labels, extras=extras, object_names=names), file_spec, provenance


__all__ = ["Labels", "Traces", "save_traces", "load_traces", "TRACES_SCHEMA", "TRACES_VERSION"]
