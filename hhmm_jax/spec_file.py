"""A specification written by a person: a TOML or JSON file read into a :class:`~hhmm_jax.spec.Spec`.

The file says which objects a robot handles, which action types it runs
(and whether each takes an object), which failure types exist and what
sensor channels each observes, and which failure types each action type
relates to (the paper's Table 1). TOML and JSON hold the same document;
the order of tables is kept (it is the order of action types, failure
types and channels in batches). Example (TOML)::

    format = "hhmm_fi.spec"          # optional; if given, exactly this
    version = 1                      # optional; if given, 1
    object_classes = ["cup", "bottle"]

    [actions.move_to_obj]            # one table per action type, in index order
    object = true                    # its argument is an object (default false)
    relates_to = ["vision", "external", "localization"]

    [actions.move_to_loc]
    relates_to = ["localization"]    # argument: a location name

    [failure_types.vision]
    per_object = true                # one model per object: vision(cup1), ... (default false)
    group_by_class = false           # separate parameters per object class (default false)

    [failure_types.vision.channels.similarity]
    thresholds = [0.5, 0.8]          # raw scores: bins (-inf,0.5) [0.5,0.8) [0.8,inf)
    nominal = "high"                 # large readings are nominal (default "low")
    symbols = ["high", "medium", "low"]   # optional with thresholds; symbol 0 = nominal

    [failure_types.vision.channels.size_conflict]
    symbols = ["agree", "conflict"]  # a categorical channel: the log holds these names

Keys per level (anything else is an error naming the key):

- top level: ``object_classes`` (list of names, may be empty), ``actions``,
  ``failure_types`` (required); ``format``, ``version``, ``respect_objects``
  (bool, default true).
- ``actions.<name>``: ``relates_to`` (list of failure types, required),
  ``object`` (bool, default false).
- ``failure_types.<name>``: ``channels`` (required, at least one),
  ``per_object``, ``group_by_class`` (bool, default false).
- ``failure_types.<name>.channels.<name>``: ``symbols`` (at least 2 names,
  symbol 0 the nominal reading) and/or ``thresholds`` (strictly increasing
  numbers; ``n`` cut points give ``n + 1`` symbols; a reading on a cut
  point belongs to the bin above it), ``nominal`` (``"low"`` or ``"high"``,
  which end of the thresholds is symbol 0). Without ``symbols`` the bins are
  named by their bounds (``"<0.05"``, ``"0.05-0.15"``, ``">=0.15"``).

Names of object classes, action types, failure types and channels are
letters, digits, ``_`` and ``-`` (they become log column names such as
``vision(cup1).similarity``). The thresholds are part of the spec (and its
fingerprint): parameters learned on readings cut one way are not applied to
readings cut another way.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any, Mapping

from hhmm_jax.fileio import FileFormatError
from hhmm_jax.spec import ChannelSpec, FailureTypeSpec, Spec

SPEC_FILE_FORMAT = "hhmm_fi.spec"
SPEC_FILE_VERSION = 1

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


class _Bad(Exception):
    """A problem at a key of the document (turned into FileFormatError naming the file)."""


def _check_keys(d: Any, where: str, required: tuple[str, ...], optional: tuple[str, ...]) -> Mapping:
    if not isinstance(d, Mapping):
        raise _Bad(f"{where}: expected a table, got {type(d).__name__}")
    for k in required:
        if k not in d:
            raise _Bad(f"{where}: missing key {k!r}")
    for k in d:
        if k not in required + optional:
            raise _Bad(f"{where}: unknown key {k!r}; known keys: {list(required + optional)}")
    return d


def _name(x: Any, where: str) -> str:
    if not isinstance(x, str) or not _NAME.match(x):
        raise _Bad(f"{where}: {x!r} is not a valid name (letters, digits, '_' or '-', not starting with a digit)")
    return x


def _bool(d: Mapping, key: str, where: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise _Bad(f"{where}.{key}: expected true or false, got {v!r}")
    return v


def _str_list(x: Any, where: str) -> list[str]:
    if not isinstance(x, list) or not all(isinstance(s, str) and s for s in x):
        raise _Bad(f"{where}: expected a list of non-empty strings, got {x!r}")
    if len(set(x)) != len(x):
        raise _Bad(f"{where}: duplicate entries in {x}")
    return x


def _bin_names(t: list[float], nominal_high: bool) -> tuple[str, ...]:
    names = [f"<{t[0]:g}"] + [f"{a:g}-{b:g}" for a, b in zip(t, t[1:])] + [f">={t[-1]:g}"]
    return tuple(reversed(names)) if nominal_high else tuple(names)


def _channel(name: str, d: Any, where: str) -> ChannelSpec:
    d = _check_keys(d, where, (), ("symbols", "thresholds", "nominal"))
    if "symbols" not in d and "thresholds" not in d:
        raise _Bad(f"{where}: give 'symbols' (a categorical channel) or 'thresholds' (raw numeric readings)")
    symbols = _str_list(d["symbols"], f"{where}.symbols") if "symbols" in d else None
    if "thresholds" not in d:
        if "nominal" in d:
            raise _Bad(f"{where}.nominal: only meaningful with 'thresholds'")
        if len(symbols) < 2:
            raise _Bad(f"{where}.symbols: a channel needs at least 2 symbols, got {symbols}")
        return ChannelSpec(name, tuple(symbols))
    t = d["thresholds"]
    if (not isinstance(t, list) or not t
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in t)):
        raise _Bad(f"{where}.thresholds: expected a non-empty list of finite numbers, got {t!r}")
    t = [float(x) for x in t]
    if any(b <= a for a, b in zip(t, t[1:])):
        raise _Bad(f"{where}.thresholds: must be strictly increasing, got {t}; "
                   "use nominal = \"high\" when large readings are the nominal ones")
    nominal = d.get("nominal", "low")
    if nominal not in ("low", "high"):
        raise _Bad(f"{where}.nominal: expected \"low\" or \"high\", got {nominal!r}")
    if symbols is None:
        symbols = _bin_names(t, nominal == "high")
    elif len(symbols) != len(t) + 1:
        raise _Bad(f"{where}: {len(t)} thresholds make {len(t) + 1} symbols, but 'symbols' lists {len(symbols)}")
    return ChannelSpec(name, tuple(symbols), tuple(t), nominal == "high")


def spec_from_document(doc: Any) -> Spec:
    """A :class:`Spec` from a parsed spec document (format: module docstring).

    Raises:
      ValueError: naming the key and what is wrong.
    """
    try:
        return _spec(doc)
    except _Bad as e:
        raise ValueError(str(e)) from None


def _spec(doc: Any) -> Spec:
    doc = _check_keys(doc, "top level", ("actions", "failure_types"),
                      ("format", "version", "object_classes", "respect_objects"))
    if doc.get("format", SPEC_FILE_FORMAT) != SPEC_FILE_FORMAT:
        raise _Bad(f"format: expected {SPEC_FILE_FORMAT!r}, got {doc['format']!r}")
    if doc.get("version", SPEC_FILE_VERSION) != SPEC_FILE_VERSION:
        raise _Bad(f"version: {doc['version']!r} is not supported (this version reads {SPEC_FILE_VERSION})")
    classes = _str_list(doc.get("object_classes", []), "object_classes")
    for i, c in enumerate(classes):
        _name(c, f"object_classes[{i}]")
    fts = doc["failure_types"]
    if not isinstance(fts, Mapping) or not fts:
        raise _Bad("failure_types: define at least one failure type (a table per type)")
    failure_types = []
    for fname, f in fts.items():
        where = f"failure_types.{_name(fname, 'failure_types')}"
        f = _check_keys(f, where, ("channels",), ("per_object", "group_by_class"))
        per_object = _bool(f, "per_object", where, False)
        by_class = _bool(f, "group_by_class", where, False)
        if by_class and not per_object:
            raise _Bad(f"{where}.group_by_class: needs per_object = true (parameters per object class)")
        chans = f["channels"]
        if not isinstance(chans, Mapping) or not chans:
            raise _Bad(f"{where}.channels: give at least one channel table")
        channels = tuple(_channel(_name(cn, f"{where}.channels"), c, f"{where}.channels.{cn}")
                         for cn, c in chans.items())
        failure_types.append(FailureTypeSpec(fname, per_object, channels, group_by_class=by_class))
    if any(f.per_object for f in failure_types) and not classes:
        raise _Bad("object_classes: object-bound failure types need at least one object class")
    acts = doc["actions"]
    if not isinstance(acts, Mapping) or not acts:
        raise _Bad("actions: define at least one action type (a table per type)")
    names = [f.name for f in failure_types]
    relations, object_actions = [], []
    for aname, a in acts.items():
        where = f"actions.{_name(aname, 'actions')}"
        a = _check_keys(a, where, ("relates_to",), ("object",))
        related = _str_list(a["relates_to"], f"{where}.relates_to")
        for r in related:
            if r not in names:
                raise _Bad(f"{where}.relates_to: unknown failure type {r!r}; known: {names}")
        relations.append((aname, tuple(related)))
        if _bool(a, "object", where, False):
            object_actions.append(aname)
    if object_actions and not classes:
        raise _Bad(f"object_classes: actions {object_actions} take an object, so give at least one object class")
    return Spec(failure_types=tuple(failure_types), relations=tuple(relations), object_classes=tuple(classes),
                action_types=tuple(acts), respect_objects=_bool(doc, "respect_objects", "top level", True),
                object_actions=tuple(object_actions))


def load_spec_file(path: str | Path) -> Spec:
    """Read a spec file (``.toml`` or ``.json``; format: module docstring) into a :class:`Spec`.

    Raises:
      FileFormatError: naming the file, the key and the fix.
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: file not found")
    text = path.read_text(encoding="utf-8")
    if not text.strip():
        raise FileFormatError(f"{path}: file is empty")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            doc = tomllib.loads(text)
        elif suffix == ".json":
            doc = json.loads(text)
        else:
            raise FileFormatError(f"{path}: a spec file ends in .toml or .json, not {suffix or 'nothing'!r}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise FileFormatError(f"{path}: not valid {suffix[1:].upper()}: {e}") from e
    try:
        return spec_from_document(doc)
    except ValueError as e:
        raise FileFormatError(f"{path}: {e}") from e


__all__ = ["load_spec_file", "spec_from_document", "SPEC_FILE_FORMAT", "SPEC_FILE_VERSION"]
