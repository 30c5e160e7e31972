"""EM (Baum-Welch) on the flattened two-level chain of every failure model.

E-step (:func:`expected_counts`, implemented in :mod:`learning.estep`): the
engine's normalised forward recursion gives filtered ``alpha_t`` and
normalisers ``c_t``; a reverse scan then runs the scaled backward recursion
(``beta_t`` with ``sum alpha_t beta_t = 1``, as
:func:`~hhmm_jax.inference.backward_scan`) and accumulates the expected counts
in its carry, so no ``[T, B, M, 2, 2, 2]`` array is built. (The recursions are
re-laid out state-major for speed; tests check them against
:func:`~hhmm_jax.inference.filter_exact` / :func:`~hhmm_jax.inference.smooth_exact`.) With
``w_t = beta_t * lik_t / c_t`` (``lik_t [z']`` the emission likelihood):

- lower ``xi[u, z, z'] = alpha_{t-1}[u, z] A_low[u, z, z'] w_t[u, z']`` on
  active non-boundary steps;
- upper ``xi[u, u'] = (sum_z alpha_{t-1}[u, z]) A_up[u, u'] sum_z' pi_low[u', z'] w_t[u', z']``
  at boundary steps after the first;
- ``pi_low[u, z]`` from ``gamma_t = alpha_t beta_t`` at boundary steps,
  ``pi_up[u]`` from ``gamma_t`` summed over ``z`` at the first boundary step;
- ``emission[c, z, y]`` from ``gamma_t`` summed over ``u`` on active steps where ``y_t[c]`` is observed.

Per-model statistics ``[B, M, ...]`` are pooled by group with segment sums
over ``model_group``. A model whose evidence is impossible under the current
parameters (log-likelihood ``-inf``) contributes no counts.

M-step: :func:`learning.stats.normalise` with the structure mask and the
optional Dirichlet pseudo-counts (then EM climbs the log *posterior*; the
reported history is always the log-likelihood). Rows without expected counts
(a group with no active step in the data) keep their current value, hence
the initial one, even with a prior, so the log-likelihood never decreases
(for ML) and no NaN appears. A batch without plans is refused.

Semi-supervised: where a label is known (``labels.u`` / ``labels.z`` >= 0 on
an active step) the evidence of that step is multiplied by the indicator of
the labelled state (:func:`clamp_from_labels`); the statuses are not used as
evidence by EM (the noisy-OR parameters are estimated separately, see
:func:`learning.counting.estimate_noisy_or`).

The loop (:func:`fit_em`) is one ``jax.lax.while_loop`` inside one ``jit``:
it stops when the relative log-likelihood change ``|l_k - l_{k-1}| / |l_{k-1}|``
falls below ``tol`` or after ``max_iter`` iterations. A second call with the
same shapes, dtypes and ``max_iter`` reuses the compiled loop.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp

from hhmm_jax.batch import PlanBatch
from hhmm_jax.inference import resolve_dtype
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec
from hhmm_jax.traces import Labels
from learning.estep import e_step, log_likelihood
from learning.estep_pallas import e_step_pallas
from learning.inputs import check_batch, check_labels, check_loop_settings, checked_fit_inputs
from learning.order import canonical_order
from learning.stats import (Counts, check_group_coverage, check_has_plans, check_params_for, normalise,
                            observations_per_group, pseudo_counts, structure_mask)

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
    """

    params: HHMMParams
    log_likelihood: jax.Array
    n_iter: jax.Array
    converged: jax.Array
    final_log_likelihood: jax.Array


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


ENGINES = ("auto", "xla", "pallas", "pallas_interpret")
"""E-step engines: ``"xla"`` (:mod:`learning.estep`, every case), ``"pallas"`` (the GPU
kernel of :mod:`learning.estep_pallas`), ``"pallas_interpret"`` (that kernel in Pallas'
interpreter, for tests on a CPU), ``"auto"`` (Pallas where it applies, else XLA)."""


def choose_engine(batch: PlanBatch, labels: Labels | None, dtype, engine: str = "auto") -> tuple[str, str]:
    """The E-step engine that will run: ``("xla" | "pallas" | "pallas_interpret", reason)``."""
    from hhmm_jax.fast import MAX_K_BITS, pallas_applicable
    if engine not in ENGINES:
        raise ValueError(f"engine: {engine!r}; choose from {ENGINES}")
    if engine == "xla":
        return "xla", "asked for"
    if labels is not None:
        why = "labels clamp the evidence (the kernel has no evidence input)"
    elif jnp.dtype(dtype) != jnp.float32:
        why = f"dtype {jnp.dtype(dtype)}: the kernel is float32"
    elif batch.shape[2] > MAX_K_BITS:
        why = f"K={batch.shape[2]} > {MAX_K_BITS} (related-action bit mask)"
    elif engine == "pallas_interpret":
        return engine, "asked for"
    else:
        ok, why = pallas_applicable(batch)
        if ok:
            return "pallas", "GPU" if engine == "auto" else "asked for"
    if engine == "auto":
        return "xla", why
    raise ValueError(f"engine={engine!r} does not apply: {why}; use engine='auto' or 'xla'")


def _e_step(params, batch, clamp, n_groups, dtype, engine="xla"):
    if engine == "xla":
        return e_step(params, batch, None if clamp is None else jnp.asarray(clamp, dtype), n_groups, dtype)
    return e_step_pallas(params, batch, n_groups, interpret=engine == "pallas_interpret")


def _log_likelihood(params, batch, clamp, dtype, engine):
    if engine == "xla":
        return log_likelihood(params, batch, None if clamp is None else jnp.asarray(clamp, dtype), dtype)
    from hhmm_jax.fast import filter_fast
    res = filter_fast(params, batch, outputs=("log_likelihood",), method="pallas",
                      interpret=engine == "pallas_interpret")
    return res.log_likelihood.sum()


@functools.partial(jax.jit, static_argnames=("n_groups", "dtype", "engine"))
def _expected_counts_jit(params, batch, clamp, n_groups, dtype, engine):
    TRACE_COUNT["expected_counts"] += 1
    params = HHMMParams(*(jnp.asarray(x, dtype) for x in params))
    return _e_step(params, batch, clamp, n_groups, dtype, engine)


def expected_counts(params: HHMMParams, batch: PlanBatch, spec: Spec, labels: Labels | None = None,
                    dtype=None, validate: bool = True, engine: str = "auto") -> tuple[Counts, jax.Array]:
    """One E-step: expected :class:`Counts` ``[G, ...]`` and the log-likelihood ``[]`` (jitted).

    ``engine``: see :data:`ENGINES` and :func:`choose_engine`.
    """
    dtype = resolve_dtype(dtype)
    if validate:
        check_params_for(params, spec)
        check_batch(batch, spec, "batch")
        if labels is not None:
            check_labels(batch, labels, "labels")
    engine, _ = choose_engine(batch, labels, dtype, engine)
    clamp = None if labels is None else clamp_from_labels(batch, labels, dtype)
    return _expected_counts_jit(params, batch, clamp, len(spec.groups), dtype, engine)


@functools.partial(jax.jit, static_argnames=("n_groups", "max_iter", "dtype", "engine"))
def _fit_em_jit(params0, batch, clamp, structure, prior, tol, n_groups, max_iter, dtype, engine):
    TRACE_COUNT["fit_em"] += 1
    params0 = HHMMParams(*(jnp.asarray(x, dtype) for x in params0))
    tol = jnp.asarray(tol, dtype)

    def cond(state):
        _, it, _, done = state
        return (it < max_iter) & ~done

    def body(state):
        p, it, hist, _ = state
        counts, ll = _e_step(p, batch, clamp, n_groups, dtype, engine)
        new = normalise(counts, structure, p, prior)
        prev = hist[jnp.maximum(it - 1, 0)]
        rel = jnp.abs(ll - prev) / jnp.maximum(jnp.abs(prev), jnp.finfo(dtype).tiny)
        done = (it > 0) & jnp.isfinite(ll) & jnp.isfinite(prev) & (rel < tol)
        return new, it + 1, hist.at[it].set(ll), done

    hist0 = jnp.full((max_iter,), jnp.nan, dtype)
    params, n_iter, hist, done = jax.lax.while_loop(cond, body, (params0, jnp.asarray(0), hist0,
                                                                 jnp.asarray(False)))
    final_ll = _log_likelihood(params, batch, clamp, dtype, engine)
    return EMResult(params, hist, n_iter, done, final_ll)


def fit_em(init: HHMMParams, batch: PlanBatch, spec: Spec, *, labels: Labels | None = None,
           tol: float = 1e-6, max_iter: int = 100, prior: float | Counts | None = None,
           structure: Counts | None = None, on_empty: str = "keep", reorder: bool = True,
           dtype=None, engine: str = "auto") -> EMResult:
    """Fit the CPTs by EM from ``init`` (unsupervised, or semi-supervised with ``labels``).

    Args:
      init: starting parameters; their zeros are the structural zeros unless
        ``structure`` is given; ``cause_strength`` / ``leak`` are kept.
      batch: the observations ``[B, T, K, M, C]``.
      spec: their specification (the batch and ``init`` are checked against it).
      labels: optional known labels (``-1`` = unknown); the evidence is
        clamped where they are given (module docstring).
      tol: relative log-likelihood change that stops the loop, in ``[0, 1)``
        (0 runs ``max_iter`` iterations unless the change is exactly 0).
      max_iter: the most iterations (static: it sizes the history).
      prior: Dirichlet pseudo-counts (scalar or :class:`Counts`), or None (ML).
      structure: bool masks of allowed entries (default: ``init > 0``).
      on_empty: a group without observations (no active step) keeps its
        initial CPTs (``"keep"``) or is refused (``"error"``).
      reorder: apply :func:`learning.order.canonical_order` to the result (label switching).
      dtype: float32 or float64 (default float64 if x64 is enabled).
      engine: the E-step (:data:`ENGINES`): ``"auto"`` runs the Pallas kernel on a
        GPU for float32 fits without labels, else the XLA E-step; if the kernel
        fails (compilation or run), ``"auto"`` warns and reruns with the XLA E-step.
    Returns:
      :class:`EMResult`.
    """
    kw = dict(labels=labels, tol=tol, max_iter=max_iter, prior=prior, structure=structure, on_empty=on_empty,
              dtype=dtype)
    prepared = prepare_em(init, batch, spec, engine=engine, **kw)
    try:
        res = run_prepared(prepared)
    except Exception as e:  # noqa: BLE001 -- only the automatic choice of the kernel falls back
        if engine != "auto" or prepared.engine == "xla":
            raise
        warnings.warn(f"fit_em: the Pallas E-step failed ({type(e).__name__}: {str(e)[:300]}); running the "
                      f"XLA E-step instead (pass engine='xla' to skip the kernel, engine='pallas' to see the "
                      f"error)", RuntimeWarning, stacklevel=2)
        prepared = prepare_em(init, batch, spec, engine="xla", **kw)
        res = run_prepared(prepared)
    if reorder:
        res = res._replace(params=canonical_order(res.params, prepared.structure))
    return res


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


def prepare_em(init: HHMMParams, batch: PlanBatch, spec: Spec, *, labels: Labels | None = None,
               tol: float = 1e-6, max_iter: int = 100, prior: float | Counts | None = None,
               structure: Counts | None = None, on_empty: str = "keep", dtype=None, engine: str = "auto",
               validate: bool = True) -> PreparedEM:
    """The host-side half of :func:`fit_em` (same arguments): checks, masks, engine choice, device transfer.

    ``validate=False`` skips the checks of the batch, labels and ``init``
    against ``spec`` (for benchmarks on batches known to be valid); the
    loop settings, group coverage and engine are always checked. The Pallas
    engine does not read the ``[B, T, M]`` masks, so they are not sent to the device.
    """
    tol, max_iter = check_loop_settings(tol, max_iter)
    dtype = resolve_dtype(dtype)
    if validate:
        structure = checked_fit_inputs(init, batch, spec, labels, structure)
    elif structure is None:
        structure = structure_mask(init, spec)
    engine, _ = choose_engine(batch, labels, dtype, engine)
    a = None if prior is None else pseudo_counts(structure, prior)
    check_has_plans(batch)
    check_group_coverage(spec, observations_per_group(batch, len(spec.groups)), on_empty)
    clamp = None if labels is None else clamp_from_labels(batch, labels, dtype)
    structure = Counts(*(jnp.asarray(s) for s in structure))
    a = None if a is None else Counts(*(jnp.asarray(x, dtype) for x in a))
    if engine != "xla":
        batch = batch._replace(active=None, boundary=None, step_mask=None)
    batch = PlanBatch(*(None if x is None else jnp.asarray(x) for x in batch))
    return PreparedEM(init, batch, clamp, structure, a, tol, len(spec.groups), max_iter, dtype, engine)


def run_prepared(p: PreparedEM) -> EMResult:
    """Run the compiled EM loop on a :class:`PreparedEM` (no reordering; see :func:`fit_em`)."""
    return _fit_em_jit(p.init, p.batch, p.clamp, p.structure, p.prior, p.tol, p.n_groups, p.max_iter, p.dtype,
                       p.engine)


__all__ = ["EMResult", "fit_em", "prepare_em", "run_prepared", "PreparedEM", "expected_counts", "clamp_from_labels",
           "choose_engine", "ENGINES", "TRACE_COUNT"]
