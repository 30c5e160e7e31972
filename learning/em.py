"""EM (Baum-Welch) on the flattened two-level chain of every failure model.

E-step (:func:`expected_counts`): forward-backward with the expected counts
accumulated in the backward carry, in the engine: :mod:`hhmm_jax.estep` (XLA,
every case) or :mod:`hhmm_jax.estep_pallas` (the Pallas kernel), chosen by
:func:`hhmm_jax.estep.choose_engine` from ``engine=`` and ``interpret=``; those
modules give the recursions and the counts. Per-model statistics ``[B, M, ...]``
are pooled by group. A model whose evidence is impossible under the current
parameters (log-likelihood ``-inf``) contributes no counts.

M-step: :func:`learning.stats.normalise` with the structure mask and the
optional Dirichlet pseudo-counts (then EM climbs the log *posterior*; the
reported history is always the log-likelihood). The pseudo-counts are flat
(``prior=<number>``), per entry (``prior=Counts``), or centred on given
parameters with a strength per row (``prior=DirichletPrior(strength, centre)``,
MAP ``theta = (n + s m) / (N + s)``, see :class:`learning.stats.DirichletPrior`).
``tie`` pools chosen fields' counts over the groups before the M-step. Rows without expected counts
(a group with no active step in the data) keep their current value, hence
the initial one, even with a prior, so the log-likelihood never decreases
(for ML) and no NaN appears. A batch without plans is refused.

Semi-supervised: where a label is known (``labels.u`` / ``labels.z`` >= 0 on
an active step) the evidence of that step is multiplied by the indicator of
the labelled state (:func:`clamp_from_labels`); the statuses are not used as
evidence by EM (the noisy-OR parameters are estimated separately, see
:func:`learning.counting.estimate_noisy_or`, or after EM from the statuses
and the smoothed beliefs with ``noisy_or=True``, :func:`fit_noisy_or`).

Restarts (``restarts=R``, ``key``): EM from ``init`` and from ``R`` random
starts around it (:func:`restart_inits`); the fit of highest log posterior wins.

The loop (:func:`fit_em`) is one ``jax.lax.while_loop`` inside one ``jit``:
it stops when the relative log-likelihood change ``|l_k - l_{k-1}| / |l_{k-1}|``
falls below ``tol`` or after ``max_iter`` iterations. A second call with the
same shapes, dtypes and ``max_iter`` reuses the compiled loop.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.counts import Counts
from hhmm_jax.params import CPT_FIELDS
from hhmm_jax.estep import choose_engine, e_step, log_likelihood
from hhmm_jax.estep_pallas import e_step_pallas
from hhmm_jax.inference import resolve_dtype
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Labels
from learning.inputs import check_batch, check_labels, check_loop_settings, checked_fit_inputs
from learning.order import canonical_order
from learning.stats import (DirichletPrior, check_group_coverage, check_has_plans, check_params_for, check_tie,
                            log_prior, normalise, observations_per_group, resolve_prior, structure_mask, tie_groups)

TRACE_COUNT = {"fit_em": 0, "expected_counts": 0}
"""How often the jitted functions were traced (a test checks that a second call does not retrace)."""


class EMResult(NamedTuple):
    """Result of :func:`fit_em`.

    Attributes:
      params: the fitted parameters (JAX arrays in the fit's dtype).
      log_likelihood: ``[max_iter]`` log-likelihood of the parameters before
        each M-step (entry ``i`` belongs to iteration ``i``); NaN past ``n_iter``.
      n_iter: ``[]`` int, iterations run (M-steps applied).
      converged: ``[]`` bool, the tolerance was met before ``max_iter``.
      final_log_likelihood: ``[]`` log-likelihood of the returned ``params``.
      final_log_posterior: ``[]`` ``final_log_likelihood`` plus the log prior
        density (:func:`learning.stats.log_prior`, up to a constant; equal
        without a prior): the objective restarts compare.
      restart_log_posteriors: ``[R + 1]`` ``final_log_posterior`` of every start
        (entry 0: ``init`` itself) with ``restarts = R``; None without restarts.
    """

    params: HHMMParams
    log_likelihood: jax.Array
    n_iter: jax.Array
    converged: jax.Array
    final_log_likelihood: jax.Array
    final_log_posterior: Any = None
    restart_log_posteriors: Any = None


def clamp_from_labels(batch: PlanBatch, labels: Labels, dtype=jnp.float32) -> jax.Array:
    """``[B, T, M, 2, 2]`` evidence indicator: 1 on states ``(u, z)`` consistent with the known labels.

    A ``-1`` label leaves its level unconstrained; passive steps are all ones.
    Check the labels first with :func:`learning.inputs.check_labels`.
    """
    u = jnp.asarray(labels.u).astype(jnp.int32)[..., None, None]
    z = jnp.asarray(labels.z).astype(jnp.int32)[..., None, None]
    uu = jnp.arange(2)[:, None]
    zz = jnp.arange(2)[None, :]
    ok = ((u < 0) | (u == uu)) & ((z < 0) | (z == zz))
    passive = ~jnp.asarray(batch.active)[..., None, None]
    return (ok | passive).astype(dtype)


def _e_step(params, batch, clamp, n_groups, dtype, engine="xla", interpret=False):
    if engine == "xla":
        return e_step(params, batch, None if clamp is None else jnp.asarray(clamp, dtype), n_groups, dtype)
    return e_step_pallas(params, batch, n_groups, interpret=interpret)


def _log_likelihood(params, batch, clamp, dtype, engine, interpret=False):
    if engine == "xla":
        return log_likelihood(params, batch, None if clamp is None else jnp.asarray(clamp, dtype), dtype)
    from hhmm_jax.fast import filter_fast
    res = filter_fast(params, batch, outputs=("log_likelihood",), engine="pallas", interpret=interpret)
    return res.log_likelihood.sum()


@functools.partial(jax.jit, static_argnames=("n_groups", "dtype", "engine", "interpret"))
def _expected_counts_jit(params, batch, clamp, n_groups, dtype, engine, interpret=False):
    TRACE_COUNT["expected_counts"] += 1
    params = HHMMParams(*(jnp.asarray(x, dtype) for x in params))
    return _e_step(params, batch, clamp, n_groups, dtype, engine, interpret)


def expected_counts(params: HHMMParams, batch: PlanBatch, spec: Spec, labels: Labels | None = None,
                    dtype=None, validate: bool = True, engine: str = "auto",
                    interpret: bool = False) -> tuple[Counts, jax.Array]:
    """One E-step: expected :class:`~hhmm_jax.counts.Counts` ``[G, ...]`` and the log-likelihood ``[]`` (jitted).

    ``engine``, ``interpret``: as :func:`fit_em` (:func:`hhmm_jax.estep.choose_engine`).
    """
    dtype = resolve_dtype(dtype)
    if validate:
        check_params_for(params, spec)
        check_batch(batch, spec, "batch")
        if labels is not None:
            check_labels(batch, labels, "labels")
    engine, _ = choose_engine(batch, labels, dtype, engine, interpret)
    clamp = None if labels is None else clamp_from_labels(batch, labels, dtype)
    return _expected_counts_jit(params, batch, clamp, len(spec.groups), dtype, engine, interpret)


_PROGRESS: dict = {"bar": None}
"""The host-side progress bar of the running fit (see ``fit_em(progress=True)``), fed by the compiled loop."""


def _tick(ll) -> None:
    """One EM iteration done (a ``jax.debug.callback`` from the compiled loop): advance the bar."""
    bar = _PROGRESS["bar"]
    if bar is not None:
        bar.set_postfix(log_likelihood=f"{float(ll):.6g}", refresh=False)
        bar.update(1)


@functools.partial(jax.jit, static_argnames=("n_groups", "max_iter", "dtype", "engine", "tie", "progress",
                                             "interpret"))
def _fit_em_jit(params0, batch, clamp, structure, prior, tol, n_groups, max_iter, dtype, engine, tie=(),
                progress=False, interpret=False):
    TRACE_COUNT["fit_em"] += 1
    params0 = HHMMParams(*(jnp.asarray(x, dtype) for x in params0))
    tol = jnp.asarray(tol, dtype)

    def cond(state):
        _, it, _, done = state
        return (it < max_iter) & ~done

    def body(state):
        p, it, hist, _ = state
        counts, ll = _e_step(p, batch, clamp, n_groups, dtype, engine, interpret)
        new = normalise(tie_groups(counts, tie), structure, p, prior)
        prev = hist[jnp.maximum(it - 1, 0)]
        rel = jnp.abs(ll - prev) / jnp.maximum(jnp.abs(prev), jnp.finfo(dtype).tiny)
        done = (it > 0) & jnp.isfinite(ll) & jnp.isfinite(prev) & (rel < tol)
        if progress:
            jax.debug.callback(_tick, ll)
        return new, it + 1, hist.at[it].set(ll), done

    hist0 = jnp.full((max_iter,), jnp.nan, dtype)
    params, n_iter, hist, done = jax.lax.while_loop(cond, body, (params0, jnp.asarray(0), hist0,
                                                                 jnp.asarray(False)))
    final_ll = _log_likelihood(params, batch, clamp, dtype, engine, interpret)
    return EMResult(params, hist, n_iter, done, final_ll, final_ll + log_prior(params, prior))


def fit_em(init: HHMMParams, batch: PlanBatch, spec: Spec, *, labels: Labels | None = None,
           tol: float = 1e-6, max_iter: int = 100, prior: float | Counts | DirichletPrior | None = None,
           structure: Counts | None = None, on_empty: str = "keep", reorder: bool = True,
           dtype=None, engine: str = "auto", interpret: bool = False, tie: tuple[str, ...] = (),
           restarts: int = 0, key: jax.Array | None = None, restart_concentration: float = 30.0,
           noisy_or: bool = False, progress: bool = False) -> EMResult:
    """Fit the CPTs by EM from ``init`` (unsupervised, or semi-supervised with ``labels``).

    Args:
      init: starting parameters; their zeros are the structural zeros unless
        ``structure`` is given; ``cause_strength`` / ``leak`` are kept unless ``noisy_or``.
      batch: the observations ``[B, T, K, M, C]``.
      spec: their specification (the batch and ``init`` are checked against it).
      labels: optional known labels (``-1`` = unknown); the evidence is
        clamped where they are given (module docstring); :func:`label_fraction`
        keeps the labels of a random fraction of the plans.
      tol: relative log-likelihood change that stops the loop, in ``[0, 1)``
        (0 runs ``max_iter`` iterations unless the change is exactly 0).
      max_iter: the most iterations (static: it sizes the history).
      prior: ``None`` (ML); a number or :class:`Counts`: flat / per-entry
        Dirichlet pseudo-counts (MAP under ``Dirichlet(1 + a)``); or a
        :class:`~learning.stats.DirichletPrior` centred on given parameters
        (``centre=None``: ``init``) with a pseudo-count total per row. EM then
        climbs the log posterior.
      structure: bool masks of allowed entries (default: ``init > 0``).
      on_empty: a group without observations (no active step) keeps its
        initial CPTs (``"keep"``) or is refused (``"error"``).
      reorder: apply :func:`learning.order.canonical_order` to the result (label switching).
      dtype: float32 or float64 (default float64 if x64 is enabled).
      engine: the E-step (:data:`hhmm_jax.fast.ENGINES`, :func:`hhmm_jax.estep.choose_engine`):
        ``"auto"`` runs the Pallas kernel on a GPU for float32 fits without labels, else the
        XLA E-step; if the kernel fails (compilation or run), ``"auto"`` warns and reruns
        with the XLA E-step. ``"xla"`` or ``"pallas"``: that E-step.
      interpret: with ``engine="pallas"``, run the kernel in Pallas' interpreter (any backend).
      tie: fields of :data:`~learning.stats.TIEABLE` whose expected counts are
        pooled over all groups, so every group shares one row set (and one prior row).
      restarts: ``R`` >= 0 extra starts drawn around ``init``
        (:func:`restart_inits`); the fit of best ``final_log_posterior`` over
        ``init`` and the ``R`` draws is returned. Needs ``key``.
      key: PRNG key of the restarts.
      restart_concentration: ``kappa`` > 0 of the restarts' ``Dirichlet(kappa m)``
        draws around each row ``m`` of ``init`` (small: far from ``init``).
      noisy_or: also estimate ``cause_strength`` / ``leak`` from the action
        statuses with the fitted CPTs' smoothed beliefs (:func:`fit_noisy_or`).
      progress: show a tqdm bar of the iterations (with the log-likelihood), one per start;
        the compiled loop reports each iteration through ``jax.debug.callback``.
    Returns:
      :class:`EMResult`.
    """
    restarts = _check_restarts(restarts, key, restart_concentration)
    if not isinstance(noisy_or, bool):
        raise ValueError(f"noisy_or: expected True or False, got {noisy_or!r}")
    if not isinstance(progress, bool):
        raise ValueError(f"progress: expected True or False, got {progress!r}")
    kw = dict(labels=labels, tol=tol, max_iter=max_iter, prior=prior, structure=structure, on_empty=on_empty,
              dtype=dtype, tie=tie, interpret=interpret)
    prepared = prepare_em(init, batch, spec, engine=engine, **kw)
    starts = [None] + (restart_inits(key, init, prepared.structure, restarts, restart_concentration)
                       if restarts else [])
    try:
        fits = [run_prepared(prepared if s is None else prepared._replace(init=s), progress) for s in starts]
    except Exception as e:  # noqa: BLE001 -- only the automatic choice of the kernel falls back
        if engine != "auto" or prepared.engine == "xla":
            raise
        warnings.warn(f"fit_em: the Pallas E-step failed ({type(e).__name__}: {str(e)[:300]}); running the "
                      f"XLA E-step instead (pass engine='xla' to skip the kernel, engine='pallas' to see the "
                      f"error)", RuntimeWarning, stacklevel=2)
        prepared = prepare_em(init, batch, spec, engine="xla", **kw)
        fits = [run_prepared(prepared if s is None else prepared._replace(init=s), progress) for s in starts]
    res = fits[0]
    if restarts:
        lp = np.array([float(f.final_log_posterior) for f in fits])
        best = int(np.argmax(np.where(np.isfinite(lp), lp, -np.inf)))
        res = fits[best]._replace(restart_log_posteriors=jnp.asarray(lp))
    if reorder:
        res = res._replace(params=canonical_order(res.params, prepared.structure))
    if noisy_or:
        c, leak = fit_noisy_or(res.params, batch, spec, labels)
        res = res._replace(params=res.params._replace(cause_strength=jnp.asarray(c, res.params.pi_up.dtype),
                                                      leak=jnp.asarray(leak, res.params.pi_up.dtype)))
    return res


def _check_restarts(restarts, key, concentration) -> int:
    if isinstance(restarts, bool) or not isinstance(restarts, (int, np.integer)) or restarts < 0:
        raise ValueError(f"restarts: {restarts!r} must be an int >= 0")
    if restarts and key is None:
        raise ValueError("restarts: random starts need key=jax.random.key(seed)")
    try:
        kappa = float(concentration)
    except (TypeError, ValueError):
        raise ValueError(f"restart_concentration: expected a number, got {concentration!r}") from None
    if not math.isfinite(kappa) or kappa <= 0:
        raise ValueError(f"restart_concentration: {concentration!r} must be finite and > 0")
    return int(restarts)


def restart_inits(key: jax.Array, init: HHMMParams, structure: Counts, n: int,
                  concentration: float = 30.0) -> list[HHMMParams]:
    """``n`` random starts: each CPT row drawn from ``Dirichlet(kappa m + 0.01)`` around ``init``'s row ``m``.

    Entries the structure rules out stay 0; ``cause_strength`` / ``leak`` are
    ``init``'s. The same key gives the same starts (host NumPy float64).
    """
    from hhmm_jax.sampling import host_rng      # NumPy draws: no compilation of a gamma sampler
    rng = host_rng(key)
    out = []
    for _ in range(n):
        fields = {}
        for f in CPT_FIELDS:
            s = np.asarray(getattr(structure, f), bool)
            m = np.where(s, np.asarray(getattr(init, f), np.float64), 0.0)
            m = m / np.where(m.sum(-1, keepdims=True) > 0, m.sum(-1, keepdims=True), 1.0)
            alpha = np.where(s, concentration * m + 0.01, 1.0)
            g = np.where(s, np.maximum(rng.gamma(alpha), 1e-12), 0.0)
            tot = g.sum(-1, keepdims=True)
            ref = np.asarray(getattr(init, f))
            fields[f] = np.where(tot > 0, g / np.where(tot > 0, tot, 1.0), ref).astype(ref.dtype)
        out.append(HHMMParams(**fields, cause_strength=np.asarray(init.cause_strength),
                              leak=np.asarray(init.leak)))
    return out


def label_fraction(labels: Labels, fraction: float, key: jax.Array) -> tuple[Labels, np.ndarray]:
    """Keep the labels of a random ``fraction`` of the labelled plans, ``-1`` elsewhere (semi-supervised EM).

    Of the ``n`` plans with any known label (padding plans have none),
    ``ceil(fraction n)`` are drawn without replacement with ``key``.
    Returns ``(labels, chosen [B] bool)``.
    """
    try:
        f = float(fraction)
    except (TypeError, ValueError):
        raise ValueError(f"fraction: expected a number, got {fraction!r}") from None
    if not 0.0 <= f <= 1.0:
        raise ValueError(f"fraction: {fraction!r} is outside [0, 1]")
    B = int(np.shape(labels.u)[0])
    known = np.flatnonzero((np.asarray(labels.u) >= 0).reshape(B, -1).any(1)
                           | (np.asarray(labels.z) >= 0).reshape(B, -1).any(1)
                           | (np.asarray(labels.u_action) >= 0).reshape(B, -1).any(1))
    n = min(len(known), math.ceil(f * len(known) - 1e-9))
    chosen = np.zeros(B, bool)
    chosen[known[np.asarray(jax.random.permutation(key, len(known)))[:n]]] = True
    keep = lambda x: np.where(chosen.reshape((B,) + (1,) * (np.ndim(x) - 1)), np.asarray(x), -1).astype(
        np.asarray(x).dtype)
    return Labels(*(keep(x) for x in labels)), chosen


def fit_noisy_or(params: HHMMParams, batch: PlanBatch, spec: Spec,
                 labels: Labels | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noisy-OR ``(cause_strength [G], leak [])`` from the action statuses, the upper states unobserved.

    The beliefs ``P(u_{m,k} = faulty | symbols)`` come from
    :func:`~hhmm_jax.inference.smooth_exact` under ``params`` (where
    ``labels.u_action`` is known it replaces them), then
    :func:`learning.counting.estimate_noisy_or_soft` starts from ``params``' own values.
    """
    from hhmm_jax.inference import smooth_exact
    from learning.counting import estimate_noisy_or_soft
    p = np.asarray(smooth_exact(params, batch, dtype=jnp.asarray(params.pi_up).dtype).p_up_action, np.float64)
    if labels is not None:
        ua = np.asarray(labels.u_action)
        p = np.where(ua >= 0, (ua == 1).astype(np.float64), p)
    return estimate_noisy_or_soft(batch, np.clip(p, 0.0, 1.0), spec, params)


EM_SETTINGS: dict[str, dict] = {
    "flat": {"prior": 1.0},
    "centred": {"prior": DirichletPrior(strength=100.0, flat=1.0)},
    "centred_tied": {"prior": DirichletPrior(strength=100.0, flat=1.0), "tie": ("pi_low", "A_low")},
    "centred10_tied_noisy_or": {"prior": DirichletPrior(strength=10.0, flat=1.0), "tie": ("pi_low", "A_low"),
                                "noisy_or": True},
}
"""Named :func:`fit_em` settings (keyword arguments; a centre of ``None`` is the fit's ``init``):

- ``"flat"``: one pseudo-count on every entry (the main job before issue 16);
- ``"centred"``: a Dirichlet prior centred on ``init`` with 100 pseudo-counts per row (+1 flat);
- ``"centred_tied"``: that prior, and ``pi_low`` / ``A_low`` shared by all groups;
- ``"centred10_tied_noisy_or"``: a weaker centred prior (10 per row), the same sharing, and the
  noisy-OR's cause strengths and leak learned from the action outcomes (``noisy_or=True``): on the
  verdict fleets better calibrated and slightly less accurate than ``"centred_tied"``
  (``benchmarks/results/em_levers_fleet_strengths.md``).

``benchmarks/em_levers.py`` chose :data:`DEFAULT_EM_SETTING` on training data
only (the labelled fleet's top-1 and a held-back quarter of the training
plans' log-likelihood); its results are in ``benchmarks/results/em_levers_cpu.md``."""

DEFAULT_EM_SETTING = "centred_tied"
"""The setting the main job should use (see :data:`EM_SETTINGS`)."""


def em_settings(name: str = DEFAULT_EM_SETTING) -> dict:
    """The :func:`fit_em` keyword arguments of a named setting of :data:`EM_SETTINGS` (a fresh dict)."""
    if name not in EM_SETTINGS:
        raise ValueError(f"EM setting {name!r}: choose from {sorted(EM_SETTINGS)}")
    return dict(EM_SETTINGS[name])


class PreparedEM(NamedTuple):
    """A validated EM problem on the device, ready for :func:`run_prepared` (see :func:`prepare_em`)."""

    init: HHMMParams
    batch: PlanBatch
    clamp: jax.Array | None
    structure: Counts
    prior: Counts | None
    tol: float
    n_groups: int
    max_iter: int
    dtype: object
    engine: str
    tie: tuple[str, ...] = ()
    interpret: bool = False


def prepare_em(init: HHMMParams, batch: PlanBatch, spec: Spec, *, labels: Labels | None = None,
               tol: float = 1e-6, max_iter: int = 100, prior: float | Counts | DirichletPrior | None = None,
               structure: Counts | None = None, on_empty: str = "keep", dtype=None, engine: str = "auto",
               validate: bool = True, tie: tuple[str, ...] = (), interpret: bool = False) -> PreparedEM:
    """The host-side half of :func:`fit_em` (same arguments): checks, masks, engine choice, device transfer.

    ``validate=False`` skips the checks of the batch, labels and ``init``
    against ``spec`` (for benchmarks on batches known to be valid); the
    loop settings, group coverage and engine are always checked. The Pallas
    engine does not read the ``[B, T, M]`` masks, so they are not sent to the device.
    A tied field's pseudo-counts are the mean over groups (one row's prior).
    """
    tol, max_iter = check_loop_settings(tol, max_iter)
    dtype = resolve_dtype(dtype)
    if validate:
        structure = checked_fit_inputs(init, batch, spec, labels, structure)
    elif structure is None:
        structure = structure_mask(init, spec)
    tie = check_tie(tie, structure)
    engine, _ = choose_engine(batch, labels, dtype, engine, interpret)
    a = resolve_prior(prior, structure, init)
    a = None if a is None else tie_groups(a, tie, xp=np, mean=True)
    check_has_plans(batch)
    check_group_coverage(spec, observations_per_group(batch, len(spec.groups)), on_empty)
    clamp = None if labels is None else clamp_from_labels(batch, labels, dtype)
    structure = Counts(*(jnp.asarray(s) for s in structure))
    a = None if a is None else Counts(*(jnp.asarray(x, dtype) for x in a))
    if engine != "xla":
        batch = batch._replace(active=None, boundary=None, step_mask=None)
    batch = PlanBatch(*(None if x is None else jnp.asarray(x) for x in batch))
    return PreparedEM(init, batch, clamp, structure, a, tol, len(spec.groups), max_iter, dtype, engine, tie,
                      interpret)


def host_callbacks_available() -> bool:
    """Whether JAX has a CPU device for host callbacks (``JAX_PLATFORMS=cuda`` alone has none)."""
    try:
        return bool(jax.devices("cpu"))
    except RuntimeError:
        return False


def run_prepared(p: PreparedEM, progress: bool = False) -> EMResult:
    """Run the compiled EM loop on a :class:`PreparedEM` (no reordering; see :func:`fit_em`);
    ``progress``: a tqdm bar of the iterations (skipped with one warning where JAX has no CPU
    device to run its host callback on)."""
    if progress and not host_callbacks_available():
        warnings.warn("fit_em: no progress bar (JAX has no CPU device for its host callback; add cpu to "
                      "JAX_PLATFORMS, e.g. JAX_PLATFORMS=cuda,cpu)", stacklevel=3)
        progress = False
    if not progress:
        return _fit_em_jit(p.init, p.batch, p.clamp, p.structure, p.prior, p.tol, p.n_groups, p.max_iter,
                           p.dtype, p.engine, p.tie, interpret=p.interpret)
    from tqdm.auto import tqdm
    _PROGRESS["bar"] = bar = tqdm(total=p.max_iter, desc="EM", unit="iter")
    try:
        res = _fit_em_jit(p.init, p.batch, p.clamp, p.structure, p.prior, p.tol, p.n_groups, p.max_iter,
                          p.dtype, p.engine, p.tie, progress=True, interpret=p.interpret)
        jax.block_until_ready(res.n_iter)
        jax.effects_barrier()                  # every iteration's callback has run
    finally:
        bar.close()
        _PROGRESS["bar"] = None
    return res


__all__ = ["EMResult", "fit_em", "prepare_em", "run_prepared", "PreparedEM", "expected_counts", "clamp_from_labels",
           "TRACE_COUNT", "DirichletPrior", "restart_inits", "label_fraction",
           "fit_noisy_or", "EM_SETTINGS", "DEFAULT_EM_SETTING", "em_settings"]
