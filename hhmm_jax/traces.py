"""Traces: a padded batch of plans with its ground truth, and their file format.

Both the generative sampler (:mod:`hhmm_jax.sampling`) and the simulator
(:mod:`mjx_env`) produce :class:`Traces`.

File format (:func:`save_traces` / :func:`load_traces`): one NumPy ``.npz``
archive (zip, compressed, no pickles), written atomically, holding

- ``batch/<field>`` for every :class:`~hhmm_jax.batch.PlanBatch` field
  (``batch/symbols`` ``[B, T, M, C]`` int8, ``batch/step_mask`` ``[B, T]``
  bool, ..., ``batch/boundary`` ``[B, T, M]`` bool; dtypes as documented
  there);
- ``labels/u``, ``labels/z`` ``[B, T, M]`` and ``labels/u_action``
  ``[B, K, M]``, int8 in ``{-1, 0, 1}`` (see :class:`Labels`);
- ``extra/<name>`` for each entry of ``Traces.extras`` (leading axis ``B``;
  numeric or bool arrays only);
- ``meta``: a ``uint8`` array of UTF-8 JSON::

      {"schema": "hhmm_jax.traces", "schema_version": 1,
       "spec": {...Spec.to_dict()...}, "spec_fingerprint": "...",
       "shape": {"B": B, "T": T, "K": K, "M": M, "C": C},
       "extras": ["<name>", ...], "provenance": {...},
       "written_by": {...hhmm_jax.provenance.environment_info()...}}

On load every array must be present with the documented dtype kind and
shape, the fingerprint must match the stored spec (and the caller's spec if
given), and :func:`~hhmm_jax.batch.validate_batch` must pass (so the derived
masks agree with the spec's relation table). Every problem raises
:class:`~hhmm_jax.fileio.FileFormatError` naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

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
    """

    batch: PlanBatch
    labels: Labels
    extras: dict


# ---- file format ----------------------------------------------------------------------------------

_BATCH_DTYPES = {"symbols": np.int8, "step_mask": np.bool_, "step_action": np.int32,
                 "action_type": np.int32, "action_object": np.int32, "action_start": np.int32,
                 "action_end": np.int32, "action_status": np.int8, "action_mask": np.bool_,
                 "model_mask": np.bool_, "model_type": np.int32, "model_object": np.int32,
                 "model_group": np.int32, "related": np.bool_, "active": np.bool_, "boundary": np.bool_}
_LABEL_DTYPE = np.int8


def _array_entries(traces: Traces) -> dict[str, np.ndarray]:
    out = {}
    for name, value in traces.batch._asdict().items():
        out[f"batch/{name}"] = np.asarray(value).astype(_BATCH_DTYPES[name], copy=False)
    for name, value in traces.labels._asdict().items():
        out[f"labels/{name}"] = np.asarray(value).astype(_LABEL_DTYPE, copy=False)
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

    Returns the path written. ``provenance`` must be JSON-serialisable.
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
    blob = json.dumps(meta, allow_nan=False).encode("utf-8")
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


def load_traces(path: str | Path, spec: Spec | None = None) -> tuple[Traces, Spec, dict]:
    """Read and validate a traces file; if ``spec`` is given it must match the file's.

    Returns:
      ``(traces, spec, provenance)`` with NumPy arrays in the documented dtypes.

    Raises:
      FileFormatError: naming the file and the problem (missing, empty,
        truncated or corrupt, wrong schema or version, missing or misshapen
        array, inconsistent masks, spec mismatch).
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise FileFormatError(f"{path}: file is empty")
    try:
        with np.load(path, allow_pickle=False) as npz:
            entries = {name: npz[name] for name in npz.files}
    except Exception as e:  # noqa: BLE001 -- zip, zlib, header and dtype errors all mean "corrupt"
        raise FileFormatError(f"{path}: not a readable traces archive (truncated or corrupt?): "
                              f"{type(e).__name__}: {e}") from e
    if "meta" not in entries:
        raise FileFormatError(f"{path}: missing array 'meta' (not a {TRACES_SCHEMA!r} file?)")
    try:
        meta = json.loads(entries["meta"].astype(np.uint8).tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise FileFormatError(f"{path}: 'meta' is not valid JSON: {e}") from e
    if not isinstance(meta, dict) or meta.get("schema") != TRACES_SCHEMA:
        found = meta.get("schema") if isinstance(meta, dict) else type(meta).__name__
        raise FileFormatError(f"{path}: expected a {TRACES_SCHEMA!r} file, found schema {found!r}")
    if meta.get("schema_version") != TRACES_VERSION:
        raise FileFormatError(f"{path}: schema_version {meta.get('schema_version')!r} is not supported "
                              f"(this version reads [{TRACES_VERSION}]); re-create the file")
    try:
        file_spec = Spec.from_dict(meta["spec"])
    except (KeyError, ValueError) as e:
        raise FileFormatError(f"{path}: bad 'spec' in metadata: {e}") from e
    if meta.get("spec_fingerprint") != file_spec.fingerprint():
        raise FileFormatError(f"{path}: spec_fingerprint does not match its spec (edited by hand?)")
    if spec is not None and spec.fingerprint() != file_spec.fingerprint():
        raise FileFormatError(f"{path}: traces were made for a different specification "
                              f"(fingerprint {file_spec.fingerprint()} != {spec.fingerprint()})")

    def get(name: str, kind: str, dtype) -> np.ndarray:
        if name not in entries:
            raise FileFormatError(f"{path}: missing array {name!r}")
        a = entries[name]
        if a.dtype.kind not in kind:
            raise FileFormatError(f"{path}: array {name!r} has dtype {a.dtype}, expected {np.dtype(dtype)}")
        return a.astype(dtype, copy=False)

    fields = {f: get(f"batch/{f}", "b" if dt is np.bool_ else "iu", dt) for f, dt in _BATCH_DTYPES.items()}
    if fields["symbols"].ndim != 4 or fields["action_type"].ndim != 2:
        raise FileFormatError(f"{path}: array 'batch/symbols' must be [B, T, M, C] and "
                              f"'batch/action_type' [B, K]; got {fields['symbols'].shape}, "
                              f"{fields['action_type'].shape}")
    batch = PlanBatch(**fields)
    shape = dict(zip("BTKMC", batch.shape))
    if meta.get("shape") not in (None, shape):
        raise FileFormatError(f"{path}: arrays have shape {shape} but the metadata says {meta.get('shape')}")
    labels = Labels(*(get(f"labels/{f}", "iu", _LABEL_DTYPE) for f in Labels._fields))
    try:
        validate_batch(batch, file_spec)
        _check_labels(batch, labels, "traces")
    except ValueError as e:
        raise FileFormatError(f"{path}: {e}") from e
    extras = {}
    for name in meta.get("extras", []):
        a = entries.get(f"extra/{name}")
        if a is None:
            raise FileFormatError(f"{path}: missing array {'extra/' + name!r}")
        if a.ndim == 0 or a.shape[0] != shape["B"]:
            raise FileFormatError(f"{path}: array {'extra/' + name!r} has shape {a.shape}; "
                                  f"its leading axis must be B={shape['B']}")
        extras[name] = a
    provenance = meta.get("provenance", {})
    if not isinstance(provenance, dict):
        raise FileFormatError(f"{path}: 'provenance' must be a JSON object")
    return Traces(batch=batch, labels=labels, extras=extras), file_spec, provenance


__all__ = ["Labels", "Traces", "save_traces", "load_traces", "TRACES_SCHEMA", "TRACES_VERSION"]
