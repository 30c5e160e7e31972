"""Saving learned parameters in the engine's file format, with provenance.

The file is :func:`hhmm_jax.params.save_params`'s JSON document; its
``provenance`` object records how the parameters were learned::

    {"method": "em" | "count" | "gradient" | ...,
     "data": "<free text: which traces, how many plans>",
     "seed": <int or null>, "iterations": <int or null>,
     "final_log_likelihood": <float or null>, "learning": "learning package", ...extra}

:func:`experiments.pipeline.learn` (the main job and ``hhmm-fi learn``) writes
every learned file through :func:`save_learned`, with ``method`` one of
``em``, ``count``, ``gradient`` and its settings as extra keys (``prior``,
``tol``, ``max_iter``, ``converged``; ``models_per_group``; ``epochs``,
``best_epoch``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hhmm_jax.params import CPT_FIELDS, HHMMParams, load_params, save_params
from hhmm_jax.spec import Spec


def learned_provenance(method: str, data: str, seed: int | None = None, iterations: int | None = None,
                       final_log_likelihood: float | None = None, extra: Mapping[str, Any] | None = None) -> dict:
    """The provenance dict (JSON-safe; a non-finite log-likelihood is stored as null)."""
    if not isinstance(method, str) or not method:
        raise ValueError("provenance.method: give a non-empty string, e.g. 'em'")
    ll = None if final_log_likelihood is None else float(final_log_likelihood)
    if ll is not None and not math.isfinite(ll):
        ll = None
    out = {"method": method, "data": str(data), "seed": None if seed is None else int(seed),
           "iterations": None if iterations is None else int(iterations), "final_log_likelihood": ll,
           "learning": "learning package"}
    for k, v in dict(extra or {}).items():
        out[str(k)] = v.item() if isinstance(v, np.generic) else v
    return out


def save_learned(path: str | Path, params: HHMMParams, spec: Spec, *, method: str, data: str,
                 seed: int | None = None, iterations: int | None = None,
                 final_log_likelihood: float | None = None, extra: Mapping[str, Any] | None = None) -> Path:
    """Validate and write ``params`` (NumPy float64 copy) with :func:`learned_provenance`."""
    p = HHMMParams(*(np.asarray(x, np.float64) for x in params))
    # rows computed in float32 may sum to 1 +- 1e-7: renormalise the CPT rows exactly
    fixed = {}
    for f in CPT_FIELDS:
        a = getattr(p, f)
        s = a.sum(-1, keepdims=True)
        fixed[f] = np.where(s > 0, a / np.where(s > 0, s, 1), a)
    p = p._replace(**fixed)
    prov = learned_provenance(method, data, seed, iterations, final_log_likelihood, extra)
    return save_params(path, p, spec, prov)


def load_learned(path: str | Path, spec: Spec | None = None) -> tuple[HHMMParams, Spec, dict]:
    """:func:`hhmm_jax.params.load_params` (re-exported for symmetry)."""
    return load_params(path, spec)


__all__ = ["save_learned", "load_learned", "learned_provenance"]
