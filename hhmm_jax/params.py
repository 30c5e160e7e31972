"""Parameters of the failure models: CPTs and transitions per parameter group.

All arrays have a leading group axis ``G`` (``Spec.groups``); a model uses the
row of its group. State index 0 is ``ok`` and 1 is ``faulty`` at both levels.

File format (JSON, ``schema = "hhmm_jax.params"``, ``schema_version = 1``)::

    {"schema": "hhmm_jax.params", "schema_version": 1,
     "spec": {...Spec.to_dict()...}, "spec_fingerprint": "…",
     "groups": {"<group>": {
         "pi_up": [P(u=ok), P(u=faulty)],             # first active action
         "A_up": [[ok->ok, ok->faulty], [faulty->ok, faulty->faulty]],
         "pi_low": [[P(z|u=ok)], [P(z|u=faulty)]],      # first step of an action
         "A_low": [[[z->z' | u=ok]], [[z->z' | u=faulty]]],
         "emission": {"<channel>": [[P(y|z=ok)], [P(y|z=faulty)]]},
         "cause_strength": c}},                         # noisy-OR strength
     "leak": l, "provenance": {...},
     "written_by": {...hhmm_jax.provenance.environment_info()...}}   # ignored on load

Every field is required (none is defaulted) and numbers must be JSON numbers;
keys not listed here are ignored. Every row must be non-negative and sum to
one; :func:`validate_params` says which row of which group is wrong.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from hhmm_jax.fileio import FileFormatError, atomic_write_json, read_json
from hhmm_jax.provenance import environment_info
from hhmm_jax.spec import Spec

PARAMS_SCHEMA = "hhmm_jax.params"
PARAMS_VERSION = 1


class HHMMParams(NamedTuple):
    """Parameters for all groups (a pytree of arrays).

    Attributes:
      pi_up: ``[G, 2]`` upper state at a model's first active action.
      A_up: ``[G, 2, 2]`` upper transition between consecutive active actions.
      pi_low: ``[G, 2, 2]`` lower state at an action's first step, given ``u``.
      A_low: ``[G, 2, 2, 2]`` lower transition ``[u, z, z']`` inside an action.
      emission: ``[G, C, 2, V]`` symbol CPT per channel given ``z``; entries
        past a channel's symbol count, and channels a type lacks, are zero.
      cause_strength: ``[G]`` noisy-OR probability that a fault of this
        group makes a related action fail.
      leak: ``[]`` probability that an action fails with no modelled fault.
    """

    pi_up: Any
    A_up: Any
    pi_low: Any
    A_low: Any
    emission: Any
    cause_strength: Any
    leak: Any

    def astype(self, dtype) -> "HHMMParams":
        import jax.numpy as jnp
        return HHMMParams(*(jnp.asarray(x, dtype) for x in self))


CPT_FIELDS: tuple[str, ...] = HHMMParams._fields[:5]
"""The fields of :class:`HHMMParams` that are probability tables over their last axis (rows sum to one):
``("pi_up", "A_up", "pi_low", "A_low", "emission")``. The first four are the state tables."""


# ---- defaults ------------------------------------------------------------------------------

_DEFAULT_EMISSION = {
    # P(symbol | z=ok), P(symbol | z=faulty); symbol 0 is nominal.
    ("vision", "similarity"): ([0.85, 0.12, 0.03], [0.15, 0.35, 0.50]),
    ("vision", "size_conflict"): ([0.92, 0.08], [0.35, 0.65]),
    ("localization", "pose_offset"): ([0.88, 0.10, 0.02], [0.15, 0.35, 0.50]),
    ("gripper", "pressure"): ([0.90, 0.08, 0.02], [0.10, 0.30, 0.60]),
    ("external", "scene"): ([0.90, 0.08, 0.02], [0.10, 0.30, 0.60]),
}

_DEFAULT_PRIOR_FAULT = {"vision": 0.10, "localization": 0.08, "gripper": 0.05, "external": 0.08}


def default_params(spec: Spec) -> HHMMParams:
    """Hand-set parameters encoding the paper's intent (a NumPy float64 pytree).

    Faults are rare a priori and persist across actions (``A_up`` keeps
    ``faulty`` with 0.98); inside an action the lower level is sticky; failure
    symbols are rarer under ``z = ok`` than under ``z = faulty``. For types or
    channels other than the paper's, a generic "nominal symbol dominates under
    ok, spreads under faulty" CPT is used.
    """
    G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
    gft = spec.group_failure_type()
    pi_up = np.zeros((G, 2))
    A_up = np.zeros((G, 2, 2))
    pi_low = np.zeros((G, 2, 2))
    A_low = np.zeros((G, 2, 2, 2))
    emission = np.zeros((G, C, 2, V))
    for g in range(G):
        ft = spec.failure_types[gft[g]]
        p = _DEFAULT_PRIOR_FAULT.get(ft.name, 0.05)
        pi_up[g] = [1 - p, p]
        A_up[g] = [[0.97, 0.03], [0.02, 0.98]]
        pi_low[g] = [[0.95, 0.05], [0.30, 0.70]]
        A_low[g, 0] = [[0.95, 0.05], [0.40, 0.60]]
        A_low[g, 1] = [[0.75, 0.25], [0.10, 0.90]]
        for c, ch in enumerate(ft.channels):
            n = ch.n_symbols
            if (ft.name, ch.name) in _DEFAULT_EMISSION and len(_DEFAULT_EMISSION[ft.name, ch.name][0]) == n:
                ok, bad = _DEFAULT_EMISSION[ft.name, ch.name]
            else:
                ok = np.r_[0.85, np.full(n - 1, 0.15 / (n - 1))]
                bad = np.r_[0.2, np.full(n - 1, 0.8 / (n - 1))]
            emission[g, c, 0, :n] = ok
            emission[g, c, 1, :n] = bad
    return HHMMParams(pi_up, A_up, pi_low, A_low, emission,
                      cause_strength=np.full(G, 0.8), leak=np.asarray(0.02))


# ---- validation ------------------------------------------------------------------------------

def validate_params(params: HHMMParams, spec: Spec, atol: float = 1e-5) -> None:
    """Check shapes, finiteness and stochastic rows; raise ``ValueError`` naming the bad entry."""
    G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
    expected = {"pi_up": (G, 2), "A_up": (G, 2, 2), "pi_low": (G, 2, 2), "A_low": (G, 2, 2, 2),
                "emission": (G, C, 2, V), "cause_strength": (G,), "leak": ()}
    arrays = {}
    for name, shape in expected.items():
        a = np.asarray(getattr(params, name), dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"params.{name}: shape {a.shape} does not match the spec's {shape} "
                             f"(G={G} groups {list(spec.groups)}, C={C} channels, V={V} symbols)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"params.{name}: contains NaN or inf")
        if np.any(a < 0):
            raise ValueError(f"params.{name}: contains negative entries (min {a.min():.3g})")
        arrays[name] = a
    if np.any(arrays["cause_strength"] > 1) or arrays["leak"] > 1:
        raise ValueError("params.cause_strength / params.leak: probabilities must lie in [0, 1]")
    groups = spec.groups
    gft = spec.group_failure_type()
    nsym = spec.n_symbols_table()

    def check_rows(name, rows, where):
        s = rows.sum(-1)
        bad = np.argwhere(np.abs(s - 1) > atol)
        if bad.size:
            idx = tuple(int(i) for i in bad[0])
            raise ValueError(f"params.{name}{where(idx)}: row sums to {s[idx]:.6g}, not 1; "
                             "normalise the row (each CPT row is a probability distribution)")

    for name in CPT_FIELDS[:4]:
        check_rows(name, arrays[name], lambda idx, n=name: f"[group {groups[idx[0]]!r}]{list(idx[1:])}")
    em = arrays["emission"]
    for g in range(G):
        ft = spec.failure_types[gft[g]]
        for c in range(C):
            n = nsym[gft[g], c]
            if n == 0:
                continue
            ch = ft.channels[c].name
            if np.any(em[g, c, :, n:] != 0):
                raise ValueError(f"params.emission[group {groups[g]!r}, channel {ch!r}]: "
                                 f"non-zero probability for symbols >= {n}, which the channel lacks")
            check_rows("emission", em[g, c, :, :n],
                       lambda idx, g=g, ch=ch: f"[group {groups[g]!r}, channel {ch!r}, z={idx[0]}]")


# ---- file format -------------------------------------------------------------------------------

def params_to_dict(params: HHMMParams, spec: Spec, provenance: Mapping | None = None) -> dict:
    """The JSON document of :func:`save_params` (documented in the module docstring)."""
    validate_params(params, spec)
    p = HHMMParams(*(np.asarray(x, np.float64) for x in params))
    gft = spec.group_failure_type()
    groups = {}
    for g, gname in enumerate(spec.groups):
        ft = spec.failure_types[gft[g]]
        groups[gname] = {
            "pi_up": p.pi_up[g].tolist(), "A_up": p.A_up[g].tolist(),
            "pi_low": p.pi_low[g].tolist(), "A_low": p.A_low[g].tolist(),
            "emission": {ch.name: p.emission[g, c, :, :ch.n_symbols].tolist()
                         for c, ch in enumerate(ft.channels)},
            "cause_strength": float(p.cause_strength[g]),
        }
    return {"schema": PARAMS_SCHEMA, "schema_version": PARAMS_VERSION,
            "spec": spec.to_dict(), "spec_fingerprint": spec.fingerprint(),
            "groups": groups, "leak": float(p.leak), "provenance": dict(provenance or {})}


_FIELD_FIX = {
    "spec": "add the specification (Spec.to_dict()) the parameters were made for",
    "spec_fingerprint": "add the spec's fingerprint (Spec.fingerprint(); save_params writes it)",
    "groups": "add one entry per parameter group of the spec",
    "pi_up": "add [P(u=ok), P(u=faulty)]", "A_up": "add the 2x2 upper transition",
    "pi_low": "add [[P(z|u=ok)], [P(z|u=faulty)]]", "A_low": "add the 2x2x2 lower transition [u][z][z']",
    "emission": "add {channel: [[P(y|z=ok)], [P(y|z=faulty)]]}",
    "cause_strength": "add the noisy-OR strength of this group, a probability in [0, 1] (defaults use 0.8)",
    "leak": "add the probability that an action fails with no modelled fault, in [0, 1] (defaults use 0.02)",
    "provenance": "add an object saying where the parameters come from ({} if unknown)",
}


def _required(doc, key: str, where: str, source: str):
    """``doc[key]``; ``FileFormatError`` naming ``where + key`` and the fix if it is absent or null."""
    if not isinstance(doc, Mapping):
        raise FileFormatError(f"{source}: {where.rstrip('.') or 'the document'} must be a JSON object, "
                              f"got {type(doc).__name__}")
    if doc.get(key) is None:
        raise FileFormatError(f"{source}: {where}{key} is missing; "
                              f"{_FIELD_FIX.get(key, 'add it (format: hhmm_jax/params.py)')}")
    return doc[key]


def _number(x, name: str, source: str) -> float:
    """``x`` as a float; ``FileFormatError`` naming ``name`` unless it is a JSON number (not a bool)."""
    if type(x) is bool or not isinstance(x, (int, float)):
        raise FileFormatError(f"{source}: {name} must be a number, got {x!r}")
    return float(x)


def _table(x, name: str, shape: tuple, source: str) -> np.ndarray:
    """``x`` as a float64 array of ``shape``; ``FileFormatError`` naming ``name`` for non-numbers or a bad shape."""
    try:
        a = np.asarray(x)
    except ValueError as e:
        raise FileFormatError(f"{source}: {name} is not a rectangular table of numbers ({e})") from e
    if a.dtype.kind not in "iuf":
        raise FileFormatError(f"{source}: {name} must hold numbers only (no true/false/null/strings), "
                              f"got {a.dtype} entries")
    if a.shape != shape:
        raise FileFormatError(f"{source}: {name} has shape {a.shape}, expected {shape}")
    return a.astype(np.float64)


def params_from_dict(doc: Mapping, source: str = "params") -> tuple[HHMMParams, Spec, dict]:
    """Parse and validate a parameter document; returns ``(params, spec, provenance)``.

    Every field of the format is required (none is defaulted); errors name the field and the fix.
    Keys the format does not have are ignored.
    """
    version = doc.get("schema_version") if isinstance(doc, Mapping) else None
    if not isinstance(doc, Mapping) or doc.get("schema") != PARAMS_SCHEMA or type(version) is not int \
            or version != PARAMS_VERSION:
        found = (doc.get("schema"), version) if isinstance(doc, Mapping) else type(doc).__name__
        raise FileFormatError(f"{source}: expected schema {PARAMS_SCHEMA!r} with schema_version {PARAMS_VERSION}, "
                              f"found {found!r}; re-create the file with save_params")
    try:
        spec = Spec.from_dict(_required(doc, "spec", "", source))
    except FileFormatError:
        raise
    except ValueError as e:
        raise FileFormatError(f"{source}: {e}") from e
    fingerprint = _required(doc, "spec_fingerprint", "", source)
    if fingerprint != spec.fingerprint():
        raise FileFormatError(f"{source}: spec_fingerprint does not match its spec (edited by hand?)")
    G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
    gft = spec.group_failure_type()
    out = {k: np.zeros(s) for k, s in (("pi_up", (G, 2)), ("A_up", (G, 2, 2)), ("pi_low", (G, 2, 2)),
                                         ("A_low", (G, 2, 2, 2)), ("emission", (G, C, 2, V)), ("cause_strength", (G,)))}
    groups = _required(doc, "groups", "", source)
    missing = set(spec.groups) - set(groups) if isinstance(groups, Mapping) else ()
    if missing:
        raise FileFormatError(f"{source}: groups {sorted(missing)} are missing")
    for g, gname in enumerate(spec.groups):
        gd = _required(groups, gname, "groups.", source)
        where = f"groups[{gname!r}]."
        for k in CPT_FIELDS[:4]:
            out[k][g] = _table(_required(gd, k, where, source), where + k, out[k].shape[1:], source)
        em = _required(gd, "emission", where, source)
        for c, ch in enumerate(spec.failure_types[gft[g]].channels):
            if not isinstance(em, Mapping) or ch.name not in em:
                raise FileFormatError(f"{source}: {where}emission lacks channel {ch.name!r}")
            out["emission"][g, c, :, :ch.n_symbols] = _table(em[ch.name], f"{where}emission[{ch.name!r}]",
                                                             (2, ch.n_symbols), source)
        out["cause_strength"][g] = _number(_required(gd, "cause_strength", where, source), where + "cause_strength",
                                           source)
    leak = _number(_required(doc, "leak", "", source), "leak", source)
    provenance = _required(doc, "provenance", "", source)
    if not isinstance(provenance, Mapping):
        raise FileFormatError(f"{source}: provenance must be a JSON object, got {type(provenance).__name__}")
    params = HHMMParams(out["pi_up"], out["A_up"], out["pi_low"], out["A_low"], out["emission"],
                        out["cause_strength"], np.asarray(leak))
    try:
        validate_params(params, spec)
    except ValueError as e:
        raise FileFormatError(f"{source}: {e}") from e
    return params, spec, dict(provenance)


def save_params(path: str | Path, params: HHMMParams, spec: Spec, provenance: Mapping | None = None) -> Path:
    """Validate and write parameters atomically (see module docstring for the format)."""
    return atomic_write_json(path, {**params_to_dict(params, spec, provenance), "written_by": environment_info()})


def load_params(path: str | Path, spec: Spec | None = None) -> tuple[HHMMParams, Spec, dict]:
    """Read and validate a parameter file; if ``spec`` is given it must match the file's.

    Returns ``(params, spec, provenance)`` with NumPy float64 arrays.
    """
    doc = read_json(path, PARAMS_SCHEMA, (PARAMS_VERSION,))
    params, file_spec, prov = params_from_dict(doc, source=str(path))
    if spec is not None and spec.fingerprint() != file_spec.fingerprint():
        raise FileFormatError(f"{path}: parameters were made for a different specification "
                              f"(fingerprint {file_spec.fingerprint()} != {spec.fingerprint()})")
    return params, file_spec, prov


__all__ = ["HHMMParams", "CPT_FIELDS", "default_params", "validate_params", "save_params", "load_params",
           "params_to_dict", "params_from_dict", "PARAMS_SCHEMA", "PARAMS_VERSION"]
