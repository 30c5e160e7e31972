"""Label switching: put ``ok``/``faulty`` back in their places after unsupervised fitting.

The likelihood is invariant under swapping the two lower states of a group
(everywhere: ``pi_low[:, z]``, ``A_low[:, z, z']``, ``emission[:, z]``) and
under swapping its two upper states (``pi_up[u]``, ``A_up[u, u']``,
``pi_low[u]``, ``A_low[u]``). The rule, per group:

1. lower: ``z = faulty`` is the state under which the nominal symbol
   (symbol 0) is *less* likely, averaged over the group's channels; if
   ``z = 1`` has the larger mean ``P(y = 0 | z)``, swap the lower states;
2. upper (after 1): ``u = faulty`` is the state with the larger symptom rate
   ``r(u) = (pi_low[u, 1] + s_u) / 2``, ``s_u`` the stationary ``P(z = 1)`` of
   ``A_low[u]``; if ``r(0) > r(1)``, swap the upper states.

A swap is applied only if the group's structure mask is invariant under it
(otherwise the structural zeros already anchor the labels, e.g. the flat
special case's ``pi_up = [1, 0]``).
"""

from __future__ import annotations

import numpy as np

from hhmm_jax.counts import Counts
from hhmm_jax.params import CPT_FIELDS, HHMMParams


def _swap_low(d):
    return {"pi_up": d["pi_up"], "A_up": d["A_up"], "pi_low": d["pi_low"][..., ::-1],
            "A_low": d["A_low"][..., ::-1, ::-1], "emission": d["emission"][:, ::-1]}


def _swap_up(d):
    return {"pi_up": d["pi_up"][::-1], "A_up": d["A_up"][::-1, ::-1], "pi_low": d["pi_low"][::-1],
            "A_low": d["A_low"][::-1], "emission": d["emission"]}


def _invariant(mask_g: dict, swap) -> bool:
    return all(np.array_equal(mask_g[k], v) for k, v in swap(mask_g).items())


def _stationary_faulty(A):
    a, b = A[0, 1], A[1, 0]          # P(0 -> 1), P(1 -> 0)
    return a / (a + b) if a + b > 0 else 0.5


def canonical_order(params: HHMMParams, structure: Counts | None = None) -> HHMMParams:
    """``params`` with each group's states re-ordered by the module's rule (same array type and dtype)."""
    keys = CPT_FIELDS
    arr = {k: np.array(getattr(params, k)) for k in keys}
    mask = {k: (np.asarray(getattr(structure, k)) if structure is not None else np.ones(arr[k].shape, bool))
            for k in keys}
    G = arr["pi_up"].shape[0]
    for g in range(G):
        d = {k: arr[k][g] for k in keys}
        m = {k: mask[k][g] for k in keys}
        em = d["emission"]                                      # [C, 2, V]
        has = em.sum(-1).min(-1) > 0                            # channels that exist
        if has.any() and em[has, 1, 0].mean() > em[has, 0, 0].mean() and _invariant(m, _swap_low):
            d = _swap_low(d)
        r = [(d["pi_low"][u, 1] + _stationary_faulty(d["A_low"][u])) / 2 for u in (0, 1)]
        if r[0] > r[1] and _invariant(m, _swap_up):
            d = _swap_up(d)
        for k in keys:
            arr[k][g] = d[k]
    out = {k: arr[k] if isinstance(getattr(params, k), np.ndarray) else _like(getattr(params, k), arr[k])
           for k in keys}
    return params._replace(**out)


def _like(ref, value):
    import jax.numpy as jnp
    return jnp.asarray(value, dtype=jnp.asarray(ref).dtype)


__all__ = ["canonical_order"]
