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

Every row must be non-negative and sum to one; :func:`validate_params` says
which row of which group is wrong.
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

    for name in ("pi_up", "A_up", "pi_low", "A_low"):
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


def params_from_dict(doc: Mapping, source: str = "params") -> tuple[HHMMParams, Spec, dict]:
    """Parse and validate a parameter document; returns ``(params, spec, provenance)``."""
    try:
        spec = Spec.from_dict(doc["spec"])
        G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
        gft = spec.group_failure_type()
        out = {k: np.zeros(s) for k, s in (("pi_up", (G, 2)), ("A_up", (G, 2, 2)), ("pi_low", (G, 2, 2)),
                                             ("A_low", (G, 2, 2, 2)), ("emission", (G, C, 2, V)),
                                             ("cause_strength", (G,)))}
        missing = set(spec.groups) - set(doc["groups"])
        if missing:
            raise FileFormatError(f"{source}: groups {sorted(missing)} are missing")
        for g, gname in enumerate(spec.groups):
            gd = doc["groups"][gname]
            for k in ("pi_up", "A_up", "pi_low", "A_low"):
                a = np.asarray(gd[k], np.float64)
                if a.shape != out[k].shape[1:]:
                    raise FileFormatError(f"{source}: groups[{gname!r}].{k} has shape {a.shape}, "
                                          f"expected {out[k].shape[1:]}")
                out[k][g] = a
            ft = spec.failure_types[gft[g]]
            for c, ch in enumerate(ft.channels):
                if ch.name not in gd["emission"]:
                    raise FileFormatError(f"{source}: groups[{gname!r}].emission lacks channel {ch.name!r}")
                a = np.asarray(gd["emission"][ch.name], np.float64)
                if a.shape != (2, ch.n_symbols):
                    raise FileFormatError(f"{source}: groups[{gname!r}].emission[{ch.name!r}] has shape "
                                          f"{a.shape}, expected (2, {ch.n_symbols})")
                out["emission"][g, c, :, :ch.n_symbols] = a
            out["cause_strength"][g] = float(gd.get("cause_strength", 0.8))
        params = HHMMParams(out["pi_up"], out["A_up"], out["pi_low"], out["A_low"], out["emission"],
                            out["cause_strength"], np.asarray(float(doc.get("leak", 0.02))))
    except FileFormatError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise FileFormatError(f"{source}: malformed parameter document ({type(e).__name__}: {e})") from e
    if doc.get("spec_fingerprint") not in (None, spec.fingerprint()):
        raise FileFormatError(f"{source}: spec_fingerprint does not match its spec (edited by hand?)")
    try:
        validate_params(params, spec)
    except ValueError as e:
        raise FileFormatError(f"{source}: {e}") from e
    return params, spec, dict(doc.get("provenance", {}))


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


def replace_group(params: HHMMParams, g: int, **fields) -> HHMMParams:
    """A copy of NumPy ``params`` with group ``g``'s fields replaced (for building test cases)."""
    new = {k: np.array(v, copy=True) for k, v in params._asdict().items()}
    for k, v in fields.items():
        new[k][g] = v
    return HHMMParams(**new)


__all__ = ["HHMMParams", "default_params", "validate_params", "save_params", "load_params",
           "params_to_dict", "params_from_dict", "replace_group", "PARAMS_SCHEMA", "PARAMS_VERSION"]
