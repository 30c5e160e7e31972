"""Sufficient statistics of the two-level chain and their normalisation into CPTs.

Every estimator of this package (supervised counting, EM, and the checks of
the gradient fit) produces or consumes :class:`~hhmm_jax.counts.Counts`:
(expected) counts of each CPT entry, pooled over the models of a parameter group. :func:`normalise`
turns counts into :class:`~hhmm_jax.params.HHMMParams` row by row:

    theta[row, j] = (n[row, j] + a[row, j]) / sum_j' (n[row, j'] + a[row, j'])

over the entries ``j`` the *structure* allows (``structure[row, j]`` True),
and 0 elsewhere. ``a`` are Dirichlet pseudo-counts (the MAP estimate under a
``Dirichlet(1 + a)`` prior; ``a = 0`` is maximum likelihood). A row without
data (its counts sum to 0 over the allowed entries) keeps its ``fallback``
row (the caller's initial or prior parameters) whatever the pseudo-counts:
they smooth the rows the data reach and never replace an initial row by the
flat prior mean, and an empty group never yields NaN. Pseudo-counts never
fill a structural zero: they are masked by the structure.

A :class:`DirichletPrior` centres the pseudo-counts on given parameters (by
default the fit's initial ones) with a strength, the pseudo-count total of
each row; :func:`resolve_prior` turns every accepted ``prior`` argument into
pseudo-counts. :func:`tie_groups` pools chosen fields over groups (one shared
row set).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.counts import Counts
from hhmm_jax.params import CPT_FIELDS, HHMMParams, validate_params
from hhmm_jax.spec import Spec
from learning.inputs import validated_as

def structure_mask(params: HHMMParams, spec: Spec | None = None) -> Counts:
    """The structure of ``params``: True where an entry may be non-zero.

    Entries that are 0 in ``params`` (structural zeros, symbols past a
    channel's count, channels a failure type lacks) stay 0 under every
    estimator given this mask. With ``spec``, entries the spec rules out
    (padding symbols and channels) are False even if ``params`` has them.
    """
    mask = Counts(*(np.asarray(getattr(params, f)) > 0 for f in CPT_FIELDS))
    if spec is not None:
        mask = mask._replace(emission=mask.emission & emission_support(spec))
    return mask


def full_structure(spec: Spec) -> Counts:
    """The structure allowing every entry the spec defines (no structural zeros)."""
    G = len(spec.groups)
    return Counts(np.ones((G, 2), bool), np.ones((G, 2, 2), bool), np.ones((G, 2, 2), bool),
                  np.ones((G, 2, 2, 2), bool), emission_support(spec))


def emission_support(spec: Spec) -> np.ndarray:
    """``[G, C, 2, V]`` bool: symbols that exist for each group's channels."""
    nsym = spec.n_symbols_table()[spec.group_failure_type()]                 # [G, C]
    V = spec.n_symbols_max
    sup = np.arange(V)[None, None, :] < nsym[:, :, None]                     # [G, C, V]
    return np.broadcast_to(sup[:, :, None, :], sup.shape[:2] + (2, V)).copy()


def pseudo_counts(structure: Counts, concentration: float | Counts = 1.0) -> Counts:
    """Dirichlet pseudo-counts ``a`` (MAP under ``Dirichlet(1 + a)``), zero off the structure.

    Args:
      structure: from :func:`structure_mask`.
      concentration: a non-negative scalar for every allowed entry, or a
        :class:`Counts` of per-entry pseudo-counts.
    """
    if isinstance(concentration, Counts):
        check_counts(concentration, "prior")
        return Counts(*(np.where(s, np.asarray(a, np.float64), 0.0) for s, a in zip(structure, concentration)))
    a = float(concentration)
    if not np.isfinite(a) or a < 0:
        raise ValueError(f"prior: pseudo-count {concentration!r} must be finite and >= 0")
    return Counts(*(np.where(s, a, 0.0) for s in structure))


class DirichletPrior(NamedTuple):
    """A Dirichlet prior on every CPT row, centred on given parameters.

    A row ``r`` of field ``f`` with centre ``m_r`` (the centre's row, renormalised
    over the entries the structure allows) gets the pseudo-counts
    ``a_r = s_f m_r + flat``. The M-step is then the MAP estimate under
    ``Dirichlet(1 + a_r)``, which is also the posterior mean under ``Dirichlet(a_r)``:

        theta_r = (n_r + s_f m_r + flat) / (N_r + s_f + flat * J_r)

    (``n_r`` the expected counts, ``N_r`` their sum, ``J_r`` the allowed entries).
    ``s_f`` is the weight of the centre in counts: the row stays near ``m_r``
    while ``N_r << s_f`` and follows the data once ``N_r >> s_f``.

    Attributes:
      strength: ``s`` >= 0, the pseudo-count total per row: one number for every
        field, or a mapping ``{field: s}`` over :data:`CPT_FIELDS` (fields not named get 0).
      centre: the parameters the prior is centred on; ``None``: the fit's initial parameters.
      flat: an extra pseudo-count on every allowed entry (what ``prior=<float>`` means), >= 0.
    """

    strength: float | Mapping[str, float] = 1.0
    centre: HHMMParams | None = None
    flat: float = 0.0


def _nonneg(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {x!r}") from None
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{name}: {x!r} must be finite and >= 0")
    return v


def prior_strengths(strength) -> dict[str, float]:
    """``{field: s}`` for every CPT field from a number or a mapping (validated, see :class:`DirichletPrior`)."""
    if isinstance(strength, Mapping):
        bad = sorted(set(strength) - set(CPT_FIELDS))
        if bad:
            raise ValueError(f"prior.strength: unknown field(s) {bad}; use {list(CPT_FIELDS)}")
        return {f: _nonneg(strength.get(f, 0.0), f"prior.strength[{f!r}]") for f in CPT_FIELDS}
    s = _nonneg(strength, "prior.strength")
    return {f: s for f in CPT_FIELDS}


def centred_pseudo_counts(structure: Counts, prior: DirichletPrior, default_centre: HHMMParams) -> Counts:
    """Pseudo-counts ``s_f m_r + flat`` of a :class:`DirichletPrior` (host NumPy, zero off the structure).

    Raises ``ValueError`` if the centre puts no mass on a row's allowed entries.
    """
    strengths = prior_strengths(prior.strength)
    flat = _nonneg(prior.flat, "prior.flat")
    centre = default_centre if prior.centre is None else prior.centre
    if not isinstance(centre, HHMMParams):
        raise ValueError(f"prior.centre: expected HHMMParams or None, got {type(centre).__name__}")
    out = []
    for f, s in zip(CPT_FIELDS, structure):
        s = np.asarray(s, bool)
        m = np.asarray(getattr(centre, f), np.float64)
        if m.shape != s.shape:
            raise ValueError(f"prior.centre.{f}: shape {m.shape}, expected {s.shape}")
        if not np.all(np.isfinite(m)) or np.any(m < 0):
            raise ValueError(f"prior.centre.{f}: entries must be finite and >= 0")
        m = np.where(s, m, 0.0)
        tot = m.sum(-1, keepdims=True)
        empty = s.any(-1, keepdims=True) & (tot <= 0)
        if strengths[f] > 0 and empty.any():
            idx = tuple(int(i) for i in np.argwhere(empty[..., 0])[0])
            raise ValueError(f"prior.centre.{f}{list(idx)}: no mass on the entries the structure allows; "
                             "centre the prior on parameters with the same structure")
        m = m / np.where(tot > 0, tot, 1.0)
        out.append(np.where(s, strengths[f] * m + flat, 0.0))
    return Counts(*out)


def resolve_prior(prior, structure: Counts, default_centre: HHMMParams) -> Counts | None:
    """The pseudo-counts of a fit's ``prior`` argument (host NumPy), or ``None`` for maximum likelihood.

    ``prior``: ``None`` (ML); a number (flat pseudo-count on every allowed
    entry, :func:`pseudo_counts`); a :class:`Counts` of per-entry pseudo-counts;
    or a :class:`DirichletPrior` (centred; its ``centre=None`` is ``default_centre``).
    """
    if prior is None:
        return None
    if isinstance(prior, DirichletPrior):
        return centred_pseudo_counts(structure, prior, default_centre)
    if isinstance(prior, (Counts, int, float, np.integer, np.floating)) and not isinstance(prior, bool):
        return pseudo_counts(structure, prior)
    raise ValueError(f"prior: expected None, a number, Counts or DirichletPrior, got {type(prior).__name__}")


def log_prior(params: HHMMParams, prior: Counts | None, xp=jnp):
    """``sum a log theta`` over every CPT entry with a pseudo-count ``a > 0``: the log density of the
    ``Dirichlet(1 + a)`` prior up to its normalising constant (0 without a prior); jit-able."""
    if prior is None:
        return xp.asarray(0.0)
    tot = 0.0
    for f, a in zip(CPT_FIELDS, prior):
        th = xp.asarray(getattr(params, f))
        a = xp.asarray(a, th.dtype)
        tot = tot + xp.where(a > 0, a * xp.log(xp.where(a > 0, th, 1.0)), 0.0).sum()
    return tot


TIEABLE: tuple[str, ...] = ("pi_up", "A_up", "pi_low", "A_low")
"""Fields that :func:`tie_groups` can share across groups (emissions differ in their channels)."""


def check_tie(tie, structure: Counts) -> tuple[str, ...]:
    """Validate a ``tie`` argument: a tuple of :data:`TIEABLE` fields with one structure across groups."""
    if isinstance(tie, str) or not all(isinstance(f, str) for f in tie):
        raise ValueError(f"tie: expected a tuple of field names from {list(TIEABLE)}, got {tie!r}")
    tie = tuple(dict.fromkeys(tie))
    bad = [f for f in tie if f not in TIEABLE]
    if bad:
        raise ValueError(f"tie: {bad} cannot be tied; choose from {list(TIEABLE)}")
    for f in tie:
        s = np.asarray(getattr(structure, f))
        if not (s == s[:1]).all():
            raise ValueError(f"tie: {f} has different structural zeros in different groups; tie only fields "
                             "whose structure every group shares")
    return tie


def tie_groups(counts: Counts, tie: tuple[str, ...], xp=jnp, mean: bool = False) -> Counts:
    """Counts with each ``tie`` field pooled over the group axis and shared by every group (jit-able).

    ``mean=True`` averages instead of summing (for pseudo-counts, so that a tied row keeps one row's prior).
    """
    if not tie:
        return counts
    out = {}
    for f in tie:
        c = xp.asarray(getattr(counts, f))
        pooled = c.mean(0, keepdims=True) if mean else c.sum(0, keepdims=True)
        out[f] = xp.broadcast_to(pooled, c.shape)
    return counts._replace(**out)


def check_counts(counts: Counts, name: str = "counts") -> None:
    """Raise ``ValueError`` naming the field if concrete counts are negative or not finite."""
    for f, c in zip(CPT_FIELDS, counts):
        if isinstance(c, jax.core.Tracer):
            continue
        a = np.asarray(c, np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}.{f}: contains NaN or inf")
        if np.any(a < 0):
            raise ValueError(f"{name}.{f}: contains negative entries (min {a.min():.3g}); counts are >= 0")


def check_structure(structure: Counts, spec: Spec) -> None:
    """Shapes of a structure mask against the spec."""
    G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
    shapes = {"pi_up": (G, 2), "A_up": (G, 2, 2), "pi_low": (G, 2, 2), "A_low": (G, 2, 2, 2),
              "emission": (G, C, 2, V)}
    for f, s in zip(CPT_FIELDS, structure):
        if np.shape(s) != shapes[f]:
            raise ValueError(f"structure.{f}: shape {np.shape(s)} does not match the spec's {shapes[f]}")


def normalise(counts: Counts, structure: Counts, fallback: HHMMParams, prior: Counts | None = None,
              xp=jnp) -> HHMMParams:
    """Counts to CPTs (see the module docstring); jit-able.

    Args:
      counts: ``[G, ...]`` non-negative counts.
      structure: bool masks of the same shapes.
      fallback: parameters whose rows are kept where a row has no data
        (even with a prior); also supplies ``cause_strength`` and ``leak``.
      prior: pseudo-counts (same shapes) or None.
      xp: ``jax.numpy`` (default, jit-able) or ``numpy``.
    Returns:
      :class:`HHMMParams` in the counts' dtype.
    """
    out = {}
    for f, n, s in zip(CPT_FIELDS, counts, structure):
        n = xp.where(s, n, 0)
        seen = n.sum(-1, keepdims=True) > 0                 # the data reach this row
        if prior is not None:
            n = n + xp.where(s, xp.asarray(getattr(prior, f), n.dtype), 0)
        tot = n.sum(-1, keepdims=True)
        fb = xp.asarray(getattr(fallback, f), n.dtype)
        out[f] = xp.where(seen, n / xp.where(tot > 0, tot, 1), fb)
    dt = out["pi_up"].dtype
    return HHMMParams(**out, cause_strength=xp.asarray(fallback.cause_strength, dt),
                      leak=xp.asarray(fallback.leak, dt))


def empty_groups(per_group: np.ndarray) -> list[int]:
    """Indices of the groups whose count is 0 (``per_group [G]``: models or observations)."""
    return [int(g) for g in np.flatnonzero(np.asarray(per_group) == 0)]


def models_per_group(model_group, model_mask, n_groups: int) -> np.ndarray:
    """``[G]`` number of real models of each group in a batch (host NumPy)."""
    mg = np.asarray(model_group)[np.asarray(model_mask)]
    return np.bincount(mg.astype(np.int64), minlength=n_groups)[:n_groups]


def observations_per_group(batch, n_groups: int, labels=None) -> np.ndarray:
    """``[G]`` active steps of real models of each group in a batch (host NumPy).

    With ``labels``, only the steps with a known ``u`` or ``z`` label count
    (what supervised counting can use). A group with 0 keeps its initial CPTs.
    """
    seen = np.asarray(batch.active) & np.asarray(batch.model_mask)[:, None, :]          # [B, T, M]
    if labels is not None:
        seen = seen & ((np.asarray(labels.u) >= 0) | (np.asarray(labels.z) >= 0))
    groups = np.broadcast_to(np.asarray(batch.model_group)[:, None, :], seen.shape)[seen]
    return np.bincount(groups.astype(np.int64), minlength=n_groups)[:n_groups]


def check_has_plans(batch, name: str = "batch") -> None:
    """Raise ``ValueError`` if the batch holds no plan with a real step (nothing to learn from)."""
    if not np.asarray(batch.step_mask).any():
        raise ValueError(f"{name}: no plans (B={np.shape(batch.step_mask)[0]} and no real step); there is "
                         "nothing to learn from; give traces with at least one plan")


def check_params_for(params: HHMMParams, spec: Spec, name: str = "params") -> None:
    """Validate ``params`` against ``spec`` with a message that names ``name``."""
    validated_as(validate_params, params, spec, "params", name, "parameters and data")


def check_group_coverage(spec: Spec, n_observations: np.ndarray, on_empty: str) -> None:
    """Raise if a group has no observations (:func:`observations_per_group`) while ``on_empty == "error"``.

    With ``"keep"`` such a group keeps its initial CPTs (a prior does not change them, see :func:`normalise`).
    """
    if on_empty not in ("keep", "error"):
        raise ValueError(f"on_empty: {on_empty!r} is not 'keep' or 'error'")
    if on_empty == "keep":
        return
    empty = empty_groups(n_observations)
    if empty:
        names = [spec.groups[g] for g in empty]
        raise ValueError(f"groups {names}: no observations (no active step of a model of the group; "
                         "on_empty='error'); give more traces, or on_empty='keep' to keep their initial "
                         "parameters")


__all__ = ["DirichletPrior", "prior_strengths", "centred_pseudo_counts", "resolve_prior",
           "log_prior", "TIEABLE", "check_tie", "tie_groups", "structure_mask", "full_structure", "emission_support", "pseudo_counts",
           "check_counts", "check_structure", "normalise", "models_per_group",
           "observations_per_group", "check_has_plans", "check_params_for", "check_group_coverage"]
