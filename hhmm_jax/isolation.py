"""Failure isolation: the paper's ranked list and a detection-conditioned noisy-OR posterior.

Inputs are per-action fault probabilities ``probs [B, K, M]``,
``probs[b, k, m] = P(u_m,k = faulty | evidence)``, from either mode (paper
mode's ``action_upper_faulty`` or the exact mode's per-action output).

*Ranked list* (the paper's ``isolateModels``): at a failed action ``k*`` the
models related to ``k*`` are the candidates; they are ranked by
``p_i = probs[b, k*, i]`` (descending) and those with ``p_i >= theta`` are
listed. Ties (equal ``p_i``: in float32 every ``P(u) > 1 - 6e-8`` reads as
exactly 1, so strongly suspected models tie at 1.0) are broken by the
log-odds of ``u`` where the caller passes them (``log_odds``, e.g.
:attr:`~hhmm_jax.inference.FilterResult.log_odds_action_end`, which the filter
carries to full precision), then by model index; ``tied_at_top`` counts the
candidates that share the top rank's key.

Probabilities within a few float rounding steps outside ``[0, 1]``
(:data:`PROB_ULPS` ulps of their dtype) are clipped into it; NaN, infinities
and anything further outside are refused with a ``ValueError``.

*Noisy-OR posterior* (METHOD.md "Isolation"): the action's status is evidence
about which related models are faulty::

    P(fail | u)    = 1 - (1 - leak) * prod_i (1 - c_i)^u_i
    P(success | u) =     (1 - leak) * prod_i (1 - c_i)^u_i

over the related models ``i`` (``c_i = params.cause_strength[group_i]``).
With the independent prior ``prod_i p_i^u_i (1 - p_i)^(1 - u_i)`` the joint
posterior over cause subsets ``u`` is computed exactly by enumerating the
``2^R`` subsets of the (at most ``R = r_max``) related models. A ``running``
action carries no status evidence. If the evidence has zero probability
under the prior (e.g. ``leak = 0`` and every ``p_i = 0`` at a failure), the
posterior falls back to the prior and ``evidence_impossible`` is set.

Everything is validated at the boundary (outside ``jit``); the numeric cores
are jitted pure functions.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.inference import resolve_dtype
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import STATUS_CODES

PROB_ULPS = 4
"""Probabilities up to this many ulps (of their dtype's epsilon) outside ``[0, 1]`` are clipped, not refused."""

FAILURE = STATUS_CODES["failure"]
SUCCESS = STATUS_CODES["success"]
SELECTORS = ("first", "last", "every")


# ---- selection of the failed action ----------------------------------------------------------

class ActionSelection(NamedTuple):
    """Which action each plan is isolated at.

    Attributes:
      action_index: ``[B]`` int32 selected action, ``-1`` where none was found.
      found: ``[B]`` bool; False means "no failure" (no failed action matched).
    """

    action_index: Any
    found: Any


def _np_batch(batch: PlanBatch) -> dict:
    if not isinstance(batch, PlanBatch):
        raise TypeError(f"batch: expected a PlanBatch, got {type(batch).__name__}")
    return {k: np.asarray(v) for k, v in batch._asdict().items()}


def select_action(batch: PlanBatch, at="last") -> ActionSelection:
    """The failed action to isolate at, per plan (NumPy, outside ``jit``).

    Args:
      batch: the plans.
      at: ``"first"`` or ``"last"`` failed action of each plan, or an explicit
        action index (an int for every plan or ``[B]`` ints). An explicit index
        must name a real action of each plan (any status); ``found`` is True
        except for padded plans (no actions), which get ``found = False``.
    Returns:
      :class:`ActionSelection`; plans without a failed action get
      ``found = False`` and ``action_index = -1``.
    """
    a = _np_batch(batch)
    B, K = a["action_mask"].shape
    if isinstance(at, str):
        if at not in ("first", "last"):
            raise ValueError(f"at: {at!r} is not one of 'first', 'last' (or an action index); "
                             "'every' is handled by rank_candidates")
        failed = a["action_mask"] & (a["action_status"] == FAILURE)
        found = failed.any(1)
        if at == "first":
            idx = np.argmax(failed, axis=1)
        else:
            idx = K - 1 - np.argmax(failed[:, ::-1], axis=1)
        return ActionSelection(np.where(found, idx, -1).astype(np.int32), found)
    idx = np.asarray(at)
    if idx.dtype.kind not in "iu":
        raise ValueError(f"at: expected 'first', 'last', 'every' or integer action indices, got {at!r}")
    idx = np.broadcast_to(idx, (B,)).astype(np.int64) if idx.ndim == 0 else idx.astype(np.int64)
    if idx.shape != (B,):
        raise ValueError(f"at: {idx.shape[0]} action indices for B={B} plans")
    real_plan = a["action_mask"].any(1)      # padded plans (no actions) are skipped: found = False
    for b in range(B):
        if real_plan[b] and (not (0 <= idx[b] < K) or not a["action_mask"][b, idx[b]]):
            raise ValueError(f"at[{b}]: action index {int(idx[b])} is not an action of plan {b} "
                             f"(it has {int(a['action_mask'][b].sum())} actions)")
    return ActionSelection(np.where(real_plan, idx, -1).astype(np.int32), real_plan)


# ---- ranked list -------------------------------------------------------------------------------

class RankedCandidates(NamedTuple):
    """The paper's ranked candidate list, as arrays.

    Leading shape ``L`` is ``[B]`` for a single selected action per plan and
    ``[B, K]`` for ``at="every"`` (one list per action; rows of actions that
    did not fail have ``found = False`` and no candidates).

    Attributes:
      action_index: ``L`` int32 the action isolated at, ``-1`` where none.
      found: ``L`` bool, a failed (or explicitly selected) action exists.
      probability: ``L + [M]`` ``p_i`` at that action (``0`` for non-candidates).
      candidate: ``L + [M]`` bool, model related to that action.
      rank: ``L + [M]`` int32, ``0`` = most probable candidate; ``-1`` for non-candidates
        (ties: module docstring).
      over_threshold: ``L + [M]`` bool, candidate with ``p_i >= theta``.
      tied_at_top: ``L`` int32, candidates whose ranking key (``p_i``, and the log-odds where given)
        equals the top candidate's (1: no tie; 0: no candidates).
      theta: the threshold used (a Python float).
    """

    action_index: Any
    found: Any
    probability: Any
    candidate: Any
    rank: Any
    over_threshold: Any
    tied_at_top: Any
    theta: float


@jax.jit
def _rank_at(probs, log_odds, related, action_index, theta):
    """Candidates and ranks at ``action_index [B]`` (``-1`` = none): arrays ``[B, M]`` and ties ``[B]``."""
    k = jnp.clip(action_index, 0, None)[:, None, None]
    at = lambda x: jnp.take_along_axis(x, k, axis=1)[:, 0]
    p, lo = at(probs), at(log_odds)
    cand = at(related) & (action_index >= 0)[:, None]
    p = jnp.where(cand, p, 0)
    key_p, key_lo = jnp.where(cand, -p, jnp.inf), jnp.where(cand, -lo, jnp.inf)
    order = jnp.lexsort((key_lo, key_p), axis=1)               # stable: equal keys keep model order
    M = probs.shape[2]
    rows = jnp.arange(order.shape[0])[:, None]
    rank = jnp.zeros_like(order).at[rows, order].set(jnp.broadcast_to(jnp.arange(M), order.shape))
    rank = jnp.where(cand, rank, -1).astype(jnp.int32)
    top = order[:, :1]
    same = (key_p == jnp.take_along_axis(key_p, top, 1)) & (key_lo == jnp.take_along_axis(key_lo, top, 1))
    return p, cand, rank, cand & (p >= theta), (cand & same).sum(1).astype(jnp.int32)


def clip_probabilities(x, name: str, where=None, what: str = "probabilities") -> np.ndarray:
    """``x`` (a float array) clipped to ``[0, 1]`` where it lies within :data:`PROB_ULPS` ulps of it
    (float32 rounding of saturated beliefs, e.g. ``1.0000001``); ``ValueError`` naming ``name`` if
    any entry (of ``where``, a bool mask, if given) is NaN, infinite or further outside."""
    x = np.asarray(x)
    if x.dtype.kind != "f":
        raise ValueError(f"{name}: expected floating-point {what}, got dtype {x.dtype}")
    tol = PROB_ULPS * float(np.finfo(x.dtype).eps)
    vals = x if where is None else x[where]
    if vals.size and not (np.all(np.isfinite(vals)) and vals.min() >= -tol and vals.max() <= 1 + tol):
        bad = vals[~(np.isfinite(vals) & (vals >= -tol) & (vals <= 1 + tol))][0]
        raise ValueError(f"{name}: {what} must be finite and in [0, 1] (up to {PROB_ULPS} ulps of rounding), "
                         f"got {bad!r}; pass P(u = faulty) from the filter or smoother")
    return np.clip(x, 0, 1).astype(x.dtype, copy=False)


def _check_probs(probs, a, name="probs"):
    probs = np.asarray(probs)
    B, K = a["action_mask"].shape
    M = a["model_mask"].shape[1]
    if probs.shape != (B, K, M):
        raise ValueError(f"{name}: shape {probs.shape}, expected [B, K, M] = {(B, K, M)} "
                         "(per-action P(u = faulty))")
    return clip_probabilities(probs, name, a["related"], "probabilities of related models")


def _check_log_odds(log_odds, shape):
    """``[B, K, M]`` float log-odds for tie-breaking (zeros where not given); NaN is refused."""
    if log_odds is None:
        return np.zeros(shape, np.float32)
    lo = np.asarray(log_odds)
    if lo.shape != shape or lo.dtype.kind != "f":
        raise ValueError(f"log_odds: shape {lo.shape}, dtype {lo.dtype}; expected float [B, K, M] = {shape} "
                         "(e.g. FilterResult.log_odds_action_end)")
    if np.isnan(lo).any():
        raise ValueError("log_odds: contains NaN; pass the filter's log_odds_action_end")
    return lo


def _check_theta(theta):
    try:
        theta = float(theta)
    except (TypeError, ValueError):
        raise ValueError(f"theta: expected a number in [0, 1], got {theta!r}") from None
    if not (0.0 <= theta <= 1.0):
        raise ValueError(f"theta: {theta} is outside [0, 1]")
    return theta


def rank_candidates(probs, batch: PlanBatch, at="last", theta: float = 0.5, log_odds=None) -> RankedCandidates:
    """Rank the related models at a failed action by ``P(u = faulty)`` (the paper's list).

    Args:
      probs: ``[B, K, M]`` per-action ``P(u_m,k = faulty | evidence)``.
      batch: the plans (for ``related``, statuses and masks).
      at: ``"first"``, ``"last"``, ``"every"`` failed action, or explicit index(es).
      theta: list threshold in ``[0, 1]`` (``p >= theta`` is over it).
      log_odds: optional ``[B, K, M]`` log-odds of the same beliefs (e.g.
        ``FilterResult.log_odds_action_end``): breaks ties of ``probs`` (the higher first); then
        model index.
    Returns:
      :class:`RankedCandidates` (leading shape ``[B]``, or ``[B, K]`` for ``"every"``).
    """
    a = _np_batch(batch)
    probs = _check_probs(probs, a)
    lo = jnp.asarray(_check_log_odds(log_odds, probs.shape))
    theta = _check_theta(theta)
    related = jnp.asarray(a["related"])
    if isinstance(at, str) and at == "every":
        B, K = a["action_mask"].shape
        failed = a["action_mask"] & (a["action_status"] == FAILURE)
        idx = np.where(failed, np.arange(K)[None, :], -1).astype(np.int32)       # [B, K]
        per_k = [_rank_at(probs, lo, related, jnp.asarray(idx[:, k]), theta) for k in range(K)]
        stacked = [jnp.stack(x, axis=1) for x in zip(*per_k)]
        return RankedCandidates(idx, failed, *stacked, theta=theta)
    sel = select_action(batch, at)
    out = _rank_at(probs, lo, related, jnp.asarray(sel.action_index), theta)
    return RankedCandidates(sel.action_index, sel.found, *out, theta=theta)


# ---- noisy-OR posterior --------------------------------------------------------------------------

class NoisyOrPosterior(NamedTuple):
    """Posterior over cause subsets at one action per plan, given its status.

    Attributes:
      action_index: ``[B]`` int32 the conditioned action, ``-1`` where none.
      found: ``[B]`` bool; False = "no failure" (then nothing is conditioned:
        ``marginal = prior``, empty ``map_set``, ``map_probability = 0``).
      prior: ``[B, M]`` ``p_i`` at that action (``0`` off candidates).
      candidate: ``[B, M]`` bool, related to that action.
      marginal: ``[B, M]`` posterior ``P(u_i = faulty | status, evidence)`` for
        candidates; the prior (unchanged) for other models.
      map_set: ``[B, M]`` bool, the most probable cause set (may be empty).
      map_probability: ``[B]`` its posterior probability.
      evidence_probability: ``[B]`` ``P(status | evidence)`` under the prior.
      evidence_impossible: ``[B]`` bool, the status had probability 0 (posterior = prior).
    """

    action_index: Any
    found: Any
    prior: Any
    candidate: Any
    marginal: Any
    map_set: Any
    map_probability: Any
    evidence_probability: Any
    evidence_impossible: Any


class SubsetPosterior(NamedTuple):
    """Output of :func:`noisy_or_posterior` (``B`` rows, ``M`` models).

    Attributes:
      marginal: ``[B, M]``.
      map_set: ``[B, M]`` bool.
      map_probability: ``[B]``.
      evidence_probability: ``[B]``.
      evidence_impossible: ``[B]`` bool.
    """

    marginal: Any
    map_set: Any
    map_probability: Any
    evidence_probability: Any
    evidence_impossible: Any


def _subset_posterior(prior, candidate, status, strength, leak, r_max: int):
    """Exact enumeration core (jit-able). Shapes as :func:`noisy_or_posterior`."""
    B, M = prior.shape
    dt = prior.dtype
    # [B, R]: the related models first, in model order.
    order = jnp.argsort((~candidate).astype(jnp.int8), axis=1, stable=True)[:, :r_max]
    if r_max > M:   # fewer models than slots: the extra slots are never valid
        order = jnp.concatenate([order, jnp.zeros((B, r_max - M), order.dtype)], axis=1)
    count = candidate.sum(1)
    valid = jnp.arange(r_max)[None, :] < count[:, None]                          # [B, R]
    p_r = jnp.where(valid, jnp.take_along_axis(prior, order, 1), 0)
    c_r = jnp.where(valid, jnp.take_along_axis(strength, order, 1), 0)
    S = 1 << r_max
    bits = ((jnp.arange(S)[:, None] >> jnp.arange(r_max)[None, :]) & 1).astype(bool)   # [S, R]
    prior_s = jnp.prod(jnp.where(bits[None], p_r[:, None, :], 1 - p_r[:, None, :]), axis=-1)  # [B, S]
    survive = jnp.prod(jnp.where(bits[None], 1 - c_r[:, None, :], 1), axis=-1)
    p_success = (1 - leak) * survive
    lik = jnp.where((status == FAILURE)[:, None], 1 - p_success,
                    jnp.where((status == SUCCESS)[:, None], p_success, jnp.ones_like(p_success)))
    joint = prior_s * lik
    z = joint.sum(1)
    impossible = ~(z > 0)
    post = jnp.where(impossible[:, None], prior_s, joint / jnp.where(impossible, 1, z)[:, None])
    marg_r = post @ bits.astype(dt)                                               # [B, R]
    onehot = (order[:, :, None] == jnp.arange(M)[None, None, :]) & valid[:, :, None]   # [B, R, M]
    marg = jnp.where(candidate, jnp.einsum("br,brm->bm", marg_r, onehot.astype(dt)), prior)
    best = jnp.argmax(post, axis=1)
    map_set = jnp.einsum("br,brm->bm", bits[best].astype(dt), onehot.astype(dt)) > 0
    map_prob = jnp.take_along_axis(post, best[:, None], 1)[:, 0]
    # Marginals are sums of subset probabilities and round past 1 in float32 when one cause is near
    # certain: probabilities are clipped to [0, 1], never raised on (issue 16).
    return SubsetPosterior(jnp.clip(marg, 0, 1), map_set, jnp.clip(map_prob, 0, 1), z, impossible)


_subset_posterior_jit = jax.jit(_subset_posterior, static_argnums=(5,))


def _check_strength_leak(params: HHMMParams):
    c = np.asarray(params.cause_strength, np.float64)
    leak = np.asarray(params.leak, np.float64)
    if c.ndim != 1 or np.any(~np.isfinite(c)) or np.any(c < 0) or np.any(c > 1):
        raise ValueError("params.cause_strength: expected [G] probabilities in [0, 1]")
    if leak.shape != () or not np.isfinite(leak) or not (0 <= leak <= 1):
        raise ValueError(f"params.leak: expected a scalar probability in [0, 1], got {leak}")
    return c, leak


def _check_r_max(r_max, counts, where):
    need = int(counts.max()) if counts.size else 0
    if r_max is None:
        r_max = max(need, 1)
    if not isinstance(r_max, (int, np.integer)) or r_max < 1:
        raise ValueError(f"r_max: expected a positive int, got {r_max!r}")
    if r_max > 16:
        raise ValueError(f"r_max: {r_max} related models means 2^{r_max} subsets; at most 16 are supported")
    if need > r_max:
        raise ValueError(f"{where}: an action has {need} related models, more than r_max={r_max}")
    return int(r_max)


def _noisy_or_settings(a: dict, params: HHMMParams, r_max, dtype):
    """Checked ``(cause_strength [G], leak, G, r_max, dtype)`` for conditioning the batch ``a``."""
    c, leak = _check_strength_leak(params)
    G = c.shape[0]
    if np.any(a["model_mask"] & ((a["model_group"] < 0) | (a["model_group"] >= G))):
        raise ValueError(f"batch.model_group: indices outside 0..{G - 1} of params.cause_strength")
    r_max = _check_r_max(r_max, a["related"].sum(2), "batch.related")
    return c, leak, G, r_max, resolve_dtype(dtype)


def noisy_or_posterior(prior, candidate, status, strength, leak, r_max: int | None = None,
                       dtype=None) -> SubsetPosterior:
    """Exact noisy-OR posterior over the cause subsets of one action per row.

    Args:
      prior: ``[B, M]`` independent prior ``p_i = P(u_i = faulty)``.
      candidate: ``[B, M]`` bool, models related to the action.
      status: ``[B]`` int status code (1 failure, 0 success, anything else: no evidence).
      strength: ``[B, M]`` noisy-OR cause strengths ``c_i``.
      leak: scalar leak probability.
      r_max: static bound on candidates per row (default: the largest count).
      dtype: float dtype (default float64 if ``jax_enable_x64`` is on, else float32).
    Returns:
      :class:`SubsetPosterior`.
    """
    prior = np.asarray(prior)
    candidate = np.asarray(candidate, bool)
    status = np.asarray(status)
    if prior.ndim != 2 or candidate.shape != prior.shape:
        raise ValueError(f"prior/candidate: expected matching [B, M] arrays, got {prior.shape} and "
                         f"{candidate.shape}")
    if status.shape != prior.shape[:1]:
        raise ValueError(f"status: shape {status.shape}, expected [B] = {prior.shape[:1]}")
    prior = clip_probabilities(prior, "prior", candidate, "candidate entries").astype(np.float64)
    strength = np.broadcast_to(np.asarray(strength, np.float64), prior.shape)
    vv = strength[candidate]
    if not np.all(np.isfinite(vv)) or np.any(vv < 0) or np.any(vv > 1):
        raise ValueError("strength: candidate entries must be probabilities in [0, 1]")
    leak = float(leak)
    if not (0 <= leak <= 1):
        raise ValueError(f"leak: {leak} is outside [0, 1]")
    r_max = _check_r_max(r_max, candidate.sum(1), "candidate")
    dtype = resolve_dtype(dtype)
    return _subset_posterior_jit(jnp.asarray(prior, dtype), jnp.asarray(candidate),
                                 jnp.asarray(status.astype(np.int32)),
                                 jnp.asarray(strength, dtype), jnp.asarray(leak, dtype), r_max)


def condition_on_action(probs, batch: PlanBatch, params: HHMMParams, at="last",
                        r_max: int | None = None, dtype=None) -> NoisyOrPosterior:
    """Condition the fault beliefs at one action per plan on that action's status.

    Args:
      probs: ``[B, K, M]`` per-action ``P(u_m,k = faulty | evidence)``; the
        prior is ``probs[b, k*, :]``.
      batch: the plans.
      params: for ``cause_strength [G]`` and ``leak``.
      at: ``"first"`` / ``"last"`` failed action, or explicit index(es)
        (then the action's own status is used: success is negative evidence).
      r_max: static bound on related models per action (default: the batch's max).
      dtype: float dtype of the computation.
    Returns:
      :class:`NoisyOrPosterior` (``found = False`` rows: "no failure", nothing conditioned).
    """
    a = _np_batch(batch)
    probs = _check_probs(probs, a)
    c, leak, G, r_max, dtype = _noisy_or_settings(a, params, r_max, dtype)
    sel = select_action(batch, at)
    B = probs.shape[0]
    k = np.clip(sel.action_index, 0, None)
    prior = np.where(sel.found[:, None], probs[np.arange(B), k], 0)
    cand = a["related"][np.arange(B), k] & sel.found[:, None]
    prior = np.where(cand, prior, prior * a["model_mask"])
    status = np.where(sel.found, a["action_status"][np.arange(B), k], -1).astype(np.int32)
    strength = c[np.clip(a["model_group"], 0, G - 1)]
    out = _subset_posterior_jit(jnp.asarray(prior, dtype), jnp.asarray(cand), jnp.asarray(status),
                                jnp.asarray(strength, dtype), jnp.asarray(leak, dtype), r_max)
    map_prob = jnp.where(sel.found, out.map_probability, 0)
    return NoisyOrPosterior(sel.action_index, sel.found, jnp.where(cand, prior, 0), cand, out.marginal,
                            out.map_set & cand, map_prob, out.evidence_probability,
                            out.evidence_impossible & sel.found)


class SequentialPosterior(NamedTuple):
    """Beliefs after conditioning on every finished action's status in order.

    Attributes:
      marginal: ``[B, M]`` beliefs after the plan's last finished action.
      per_action: ``[B, K, M]`` beliefs after action ``k`` (carried over
        actions without status evidence and padding).
      evidence_probability: ``[B, K]`` ``P(status_k | beliefs before k)``; ``1`` where no evidence.
      evidence_impossible: ``[B, K]`` bool, status of probability 0 (beliefs kept).
    """

    marginal: Any
    per_action: Any
    evidence_probability: Any
    evidence_impossible: Any


def _sequential(prior, related, status, finished, strength, leak, r_max: int):
    def body(q, inp):
        rel, st, fin = inp
        cand = rel & fin[:, None]
        out = _subset_posterior(jnp.where(cand, q, 0), cand, jnp.where(fin, st, -1), strength, leak, r_max)
        q_new = jnp.where(cand, out.marginal, q)
        z = jnp.where(fin, out.evidence_probability, 1)
        return q_new, (q_new, z, out.evidence_impossible & fin)

    q, (per, z, imp) = jax.lax.scan(body, prior, (jnp.moveaxis(related, 1, 0), status.T, finished.T))
    return SequentialPosterior(q, jnp.moveaxis(per, 0, 1), z.T, imp.T)


_sequential_jit = jax.jit(_sequential, static_argnums=(6,))


def condition_sequentially(prior, batch: PlanBatch, params: HHMMParams, r_max: int | None = None,
                           dtype=None) -> SequentialPosterior:
    """Condition fault beliefs on the status of every finished action, in plan order.

    Faults are treated as persistent over the plan (one ``u_i`` per model).
    Starting from ``q = prior``, for each finished action ``k`` (status
    success or failure) the exact noisy-OR posterior over the subsets of its
    related models is computed with the independent prior ``q``, and the
    related models' marginals replace ``q`` (assumed-density filtering: the
    joint is projected back onto independent per-model beliefs after every
    action). This is exact for a single action, and for plans whose actions'
    related sets are pairwise disjoint; when models share actions (e.g.
    localization relates to most actions) the correlation an action induces
    between its candidates is discarded, so the result is an approximation of
    the exact posterior ``prior * prod_k P(status_k | u)``.

    Args:
      prior: ``[B, M]`` beliefs before any status evidence, e.g. a mode's
        ``P(u = faulty)`` at the last action.
      batch: the plans; ``running`` actions and padding carry no evidence.
      params: ``cause_strength [G]`` and ``leak``.
      r_max: static bound on related models per action.
      dtype: float dtype.
    Returns:
      :class:`SequentialPosterior`.
    """
    a = _np_batch(batch)
    prior = np.asarray(prior)
    B, M = a["model_mask"].shape
    if prior.shape != (B, M):
        raise ValueError(f"prior: shape {prior.shape}, expected [B, M] = {(B, M)}")
    prior = clip_probabilities(prior, "prior", a["model_mask"], "entries of real models").astype(np.float64)
    c, leak, G, r_max, dtype = _noisy_or_settings(a, params, r_max, dtype)
    status = a["action_status"].astype(np.int32)
    finished = a["action_mask"] & ((status == FAILURE) | (status == SUCCESS))
    strength = c[np.clip(a["model_group"], 0, G - 1)]
    return _sequential_jit(jnp.asarray(np.where(a["model_mask"], prior, 0), dtype),
                           jnp.asarray(a["related"]), jnp.asarray(status), jnp.asarray(finished),
                           jnp.asarray(strength, dtype), jnp.asarray(leak, dtype), r_max)


# ---- records for people --------------------------------------------------------------------------

def isolation_records(ranking: RankedCandidates, plans=None, spec=None, *,
                      names: Sequence[Sequence[str]] | None = None,
                      objects: Sequence[Sequence[str | None]] | None = None,
                      posterior: NoisyOrPosterior | None = None) -> list[list[dict]]:
    """Plain per-plan lists of the candidate causes, most probable first.

    Args:
      ranking: from :func:`rank_candidates`.
      plans, spec: the plans and spec, to name models and their objects; or
      names: ``[B][M_b]`` model display names (e.g. :func:`hhmm_jax.batch.model_names`).
      objects: ``[B][M_b]`` object name of each model or ``None`` (default:
        taken from ``plans`` if given, else ``None``).
      posterior: optional :class:`NoisyOrPosterior` at the same actions; adds
        ``"posterior"`` (its marginal) and ``"in_map_set"`` to each record.
    Returns:
      For each named plan (padded rows of the batch are dropped) a list of
      dicts ``{"action", "model", "object",
      "probability", "rank", "over_threshold"}`` (``rank`` 1 = most
      probable), over candidates only, ordered by action then rank. A plan
      without a failure gets an empty list.
    """
    if names is None:
        if plans is None or spec is None:
            raise ValueError("names: give names=..., or plans and spec to derive them")
        models = [p.models(spec) for p in plans]
        names = [[m.name for m in ms] for ms in models]
        if objects is None:
            objects = [[p.objects[m.object_index][0] if m.object_index >= 0 else None for m in ms]
                       for p, ms in zip(plans, models)]
    idx = np.asarray(ranking.action_index)
    found = np.asarray(ranking.found)
    prob, cand = np.asarray(ranking.probability), np.asarray(ranking.candidate)
    rank, over = np.asarray(ranking.rank), np.asarray(ranking.over_threshold)
    single = idx.ndim == 1
    if single:
        idx, found, prob, cand, rank, over = (x[:, None] for x in (idx, found, prob, cand, rank, over))
    B = len(names)
    if B > idx.shape[0] or found[B:].any():
        raise ValueError(f"names: {len(names)} plans, but the ranking has {idx.shape[0]} rows with "
                         f"{int(found.any(1).sum())} failures (rows past the named plans must be padding)")
    if posterior is not None and not single:
        raise ValueError("posterior: records with a posterior need a single action per plan (not 'every')")
    out = []
    for b in range(B):
        recs = []
        for e in range(idx.shape[1]):
            if not found[b, e]:
                continue
            ms = [m for m in range(cand.shape[2]) if cand[b, e, m]]
            for m in sorted(ms, key=lambda m: rank[b, e, m]):
                if m >= len(names[b]):
                    raise ValueError(f"names[{b}]: {len(names[b])} names, but model {m} is a candidate")
                r = {"action": int(idx[b, e]), "model": names[b][m],
                     "object": None if objects is None else objects[b][m],
                     "probability": float(prob[b, e, m]), "rank": int(rank[b, e, m]) + 1,
                     "over_threshold": bool(over[b, e, m])}
                if posterior is not None:
                    r["posterior"] = float(np.asarray(posterior.marginal)[b, m])
                    r["in_map_set"] = bool(np.asarray(posterior.map_set)[b, m])
                recs.append(r)
        out.append(recs)
    return out


__all__ = ["ActionSelection", "select_action", "RankedCandidates", "rank_candidates", "clip_probabilities", "PROB_ULPS",
           "NoisyOrPosterior",
           "SubsetPosterior", "noisy_or_posterior", "condition_on_action", "SequentialPosterior",
           "condition_sequentially", "isolation_records"]
