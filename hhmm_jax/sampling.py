"""Drawing plans and traces from the generative (exact) model.

Two stages, both driven by explicit PRNG keys (same key, same result):

1. :func:`sample_plan_structure` draws the *structure* of plans on the host
   (NumPy, vectorised over plans): a random object set (``1..max_objects``
   objects of random classes), for each object in random order the task
   ``move_to_obj(X), pick_up(X), move_to_loc(dest), put_down(X)`` (the last
   task may be cut short), and a random duration per action. It returns a
   :class:`~hhmm_jax.batch.PlanBatch` skeleton: masks and indices filled,
   symbols ``-1``, statuses ``success``.
2. :func:`sample_traces` fills a skeleton from the exact generative model of
   ``METHOD.md`` in JAX (``jit``; ``lax.scan`` over steps, ``vmap`` over
   plans; each step needs only the previous ``(u, z)`` of every model):

   - ``u`` at a model's first active action ``~ pi_up[g]``; at the first
     step of each later active action ``u' ~ A_up[g, u]``;
   - ``z`` at the first step of an active action ``~ pi_low[g, u]``, then
     ``z' ~ A_low[g, u, z]`` inside the action;
   - passive steps: nothing is drawn, ``u`` is extended, ``z = -1``;
   - ``y[c] ~ emission[g, c, z]`` on active steps for each channel the
     model's failure type has; ``-1`` elsewhere (passive, padding, padded
     channel);
   - what the sensors read on every real step, passive ones too
     (``extras["all_symbols"]``, as the MJX simulator records them): on
     active steps the symbols above; on passive steps ``z`` continues its
     chain (``A_low[g, u]``, from the last lower state, nominal before the
     model's first active action) and emits as on active steps. These draws
     use the step's own random numbers, so the recorded symbols do not
     depend on them;
   - action status (``0`` success, ``1`` failure) ``~ Bernoulli(1 - (1 -
     leak) * prod_{m related} (1 - cause_strength[g_m]) ** u_m)``.

Randomness layout (what makes results reproducible and independent of how
many plans are in a batch): plan ``b`` uses ``fold_in(key_states, b)``, and
step ``t`` of it ``fold_in(that, t)``; statuses use ``fold_in(key_status, b)``.

:func:`sample` chains both stages; :func:`reference_workload` builds the
fixed-size batch that benchmarks use.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch, derive_masks, resolve_shape
from hhmm_jax.params import HHMMParams, default_params
from hhmm_jax.spec import PAPER_RELATIONS, STATUS_CODES, ChannelSpec, FailureTypeSpec, Spec
from hhmm_jax.traces import Labels, Traces

TASK_ACTIONS: tuple[str, ...] = ("move_to_obj", "pick_up", "move_to_loc", "put_down")
"""The per-object task of a sampled plan, in execution order."""


# ---- host-side structure ---------------------------------------------------------------------------

def host_rng(key) -> np.random.Generator:
    """A NumPy generator seeded from a JAX key (typed or raw ``uint32[2]``)."""
    key = jnp.asarray(key) if not hasattr(key, "dtype") else key
    data = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())




def _model_table(spec: Spec, object_class: np.ndarray, n_objects: np.ndarray):
    """Failure models of each plan, in :func:`~hhmm_jax.spec.instantiate_models` order.

    Args:
      object_class: ``[B, O]`` int class index of each object slot.
      n_objects: ``[B]`` int, objects actually in each plan (slots ``< n``).

    Returns:
      ``model_type, model_object, model_group`` (``[B, Mmax]`` int32, padded
      with ``-1, -1, 0``) and ``model_mask`` ``[B, Mmax]`` bool, where ``Mmax``
      is the model count for ``O`` objects.
    """
    B, O = object_class.shape
    groups = spec.groups
    types, objs, valid, grp = [], [], [], []
    for fi, f in enumerate(spec.failure_types):
        if f.per_object:
            for o in range(O):
                types.append(np.full(B, fi))
                objs.append(np.full(B, o))
                valid.append(o < n_objects)
                if f.group_by_class:
                    table = np.asarray([groups.index(f"{f.name}:{c}") for c in spec.object_classes])
                    grp.append(table[object_class[:, o]])
                else:
                    grp.append(np.full(B, groups.index(f.name)))
        else:
            types.append(np.full(B, fi))
            objs.append(np.full(B, -1))
            valid.append(np.ones(B, bool))
            grp.append(np.full(B, groups.index(f.name)))
    types, objs, valid, grp = (np.stack(x, 1) for x in (types, objs, valid, grp))
    order = np.argsort(~valid, axis=1, kind="stable")          # valid slots first, order kept
    take = lambda a: np.take_along_axis(a, order, 1)
    valid = take(valid)
    model_type = np.where(valid, take(types), -1).astype(np.int32)
    model_object = np.where(valid, take(objs), -1).astype(np.int32)
    model_group = np.where(valid, take(grp), 0).astype(np.int32)
    return model_type, model_object, model_group, valid


def structure_from_arrays(spec: Spec, object_class, n_objects, action_type, action_object,
                          durations, shape: tuple[int, int, int, int] | None = None) -> PlanBatch:
    """A :class:`PlanBatch` skeleton from plan structure given as arrays (NumPy).

    Args:
      spec: the specification.
      object_class: ``[B, O]`` int index into ``spec.object_classes`` per object slot.
      n_objects: ``[B]`` int, the plan's objects are slots ``0..n-1``.
      action_type: ``[B, K0]`` int index into ``spec.action_types``, ``-1`` after the last action.
      action_object: ``[B, K0]`` int object slot of object actions (ignored otherwise).
      durations: ``[B, K0]`` int ``>= 1`` steps of each action (ignored on padding).
      shape: ``(B, T, K, M)`` to pad to; default: powers of two as in
        :func:`~hhmm_jax.batch.build_batch` (``T >= 8``, ``K >= 4``, ``M >= 4``).

    Returns:
      The skeleton: symbols ``-1``, statuses ``success`` (``0``) on real actions,
      every mask derived by :func:`~hhmm_jax.batch.derive_masks`.
    """
    object_class = np.asarray(object_class, np.int64)
    n_objects = np.asarray(n_objects, np.int64)
    action_type = np.asarray(action_type, np.int64)
    B0 = action_type.shape[0]
    action_mask0 = action_type >= 0
    takes_obj = spec.action_takes_object()
    a_obj0 = np.where(action_mask0 & takes_obj[np.clip(action_type, 0, None)],
                      np.asarray(action_object, np.int64), -1)
    dur = np.where(action_mask0, np.asarray(durations, np.int64), 0)
    if np.any(action_mask0 & (dur < 1)):
        raise ValueError("durations: every action needs at least one step")
    if np.any(action_mask0 & (a_obj0 >= n_objects[:, None])):
        raise ValueError("action_object: an action acts on an object slot the plan does not have")
    end0 = np.cumsum(dur, axis=1)
    start0 = end0 - dur
    n_steps = end0[:, -1] if end0.shape[1] else np.zeros(B0, np.int64)
    m_type0, m_obj0, m_group0, m_mask0 = _model_table(spec, object_class, n_objects)
    need = (B0, int(n_steps.max(initial=0)), int(action_mask0.sum(1).max(initial=0)),
            int(m_mask0.sum(1).max(initial=0)))
    B, T, K, M = resolve_shape(need, shape)
    C = spec.n_channels

    def pad(a, n_cols, fill, dtype, n_rows=B):
        out = np.full((n_rows, n_cols), fill, dtype)
        w = min(n_cols, a.shape[1])
        out[:a.shape[0], :w] = a[:, :w]
        return out

    action_mask = pad(action_mask0, K, False, bool)
    a_type = pad(np.where(action_mask0, action_type, -1), K, -1, np.int32)
    a_obj = pad(a_obj0, K, -1, np.int32)
    a_start = pad(np.where(action_mask0, start0, 0), K, 0, np.int32)
    a_end = pad(np.where(action_mask0, end0, 0), K, 0, np.int32)
    a_status = np.where(action_mask, np.int8(STATUS_CODES["success"]), np.int8(-1)).astype(np.int8)
    steps = np.arange(T)
    step_mask = np.zeros((B, T), bool)
    step_mask[:B0] = steps[None, :] < n_steps[:, None]
    # The action running at step t is the number of actions that ended at or before t.
    ended = (a_end[:, :, None] <= steps[None, None, :]) & action_mask[:, :, None]
    step_action = np.where(step_mask, ended.sum(1), -1).astype(np.int32)
    m_mask = pad(m_mask0, M, False, bool)
    m_type = pad(m_type0, M, -1, np.int32)
    m_obj = pad(m_obj0, M, -1, np.int32)
    m_group = pad(m_group0, M, 0, np.int32)
    related, active, boundary = derive_masks(spec, step_action, step_mask, a_type, a_obj, a_start,
                                             action_mask, m_type, m_obj, m_mask)
    symbols = np.full((B, T, M, C), -1, np.int8)
    return PlanBatch(symbols, step_mask, step_action, a_type, a_obj, a_start, a_end, a_status,
                     action_mask, m_mask, m_type, m_obj, m_group, related, active, boundary)


def sample_plan_structure(key, spec: Spec, n_plans: int, *, max_objects: int = 2, min_objects: int = 1,
                          steps_per_action: tuple[int, int] = (2, 6), truncate_prob: float = 0.25,
                          shape: tuple[int, int, int, int] | None = None) -> PlanBatch:
    """Random plans over random object sets (host-side NumPy, vectorised over plans).

    Each plan has ``n ~ Uniform{min_objects..max_objects}`` objects with
    classes uniform over ``spec.object_classes``. The objects are visited in
    a random order; each contributes the task :data:`TASK_ACTIONS`. With
    probability ``truncate_prob`` the plan stops early: the last task keeps
    ``1..3`` of its 4 actions (uniform). Durations are uniform on
    ``steps_per_action = (lo, hi)`` inclusive.

    Args:
      key: a JAX PRNG key (seeds a NumPy generator; same key, same plans).
      spec: the specification (its action types must include :data:`TASK_ACTIONS`).
      n_plans: ``B0``, the number of plans.
      shape: ``(B, T, K, M)`` padding; default powers of two.

    Returns:
      A :class:`PlanBatch` skeleton (NumPy): symbols ``-1``, statuses ``success``.
    """
    if not 1 <= min_objects <= max_objects:
        raise ValueError(f"min_objects/max_objects: need 1 <= {min_objects} <= {max_objects}")
    lo, hi = (int(s) for s in steps_per_action)
    if not 1 <= lo <= hi:
        raise ValueError(f"steps_per_action: need 1 <= lo <= hi, got {steps_per_action}")
    missing = [a for a in TASK_ACTIONS if a not in spec.action_types]
    if missing:
        raise ValueError(f"spec.action_types: lacks {missing}, which sampled plans use")
    rng = host_rng(key)
    B0, O = int(n_plans), int(max_objects)
    n_obj = rng.integers(min_objects, max_objects + 1, size=B0)
    object_class = rng.integers(0, len(spec.object_classes), size=(B0, O))
    # Random visiting order of the existing objects: sort random keys, absent slots last.
    order_key = np.where(np.arange(O)[None, :] < n_obj[:, None], rng.random((B0, O)), 2.0)
    visit = np.argsort(order_key, axis=1)                               # [B0, O]
    task_types = np.asarray([spec.action_types.index(a) for a in TASK_ACTIONS])
    K0 = 4 * O
    k = np.arange(K0)
    act_type = np.broadcast_to(task_types[k % 4], (B0, K0))
    act_obj = visit[:, k // 4]
    truncate = rng.random(B0) < truncate_prob
    drop = np.where(truncate, rng.integers(1, 4, size=B0), 0)          # actions removed from the end
    n_actions = 4 * n_obj - drop
    act_type = np.where(k[None, :] < n_actions[:, None], act_type, -1)
    durations = rng.integers(lo, hi + 1, size=(B0, K0))
    return structure_from_arrays(spec, object_class, n_obj, act_type, act_obj, durations, shape)


# ---- the generative model in JAX ------------------------------------------------------------------

def _sample_one_plan(key_plan, params: HHMMParams, n_symbols, active, boundary, step_mask, group):
    """Hidden states and symbols of one plan.

    Args:
      key_plan: PRNG key of the plan.
      params: parameters (``[G, ...]`` arrays).
      n_symbols: ``[M, C]`` int symbols of each model's channels (0 = no channel).
      active, boundary: ``[T, M]`` bool.
      step_mask: ``[T]`` bool.
      group: ``[M]`` int parameter group of each model.

    Returns:
      ``u, z`` ``[T, M]`` int8, ``symbols`` ``[T, M, C]`` int8 (see :class:`Labels`) and
      ``all_symbols`` ``[T, M, C]`` int8: the sensors' readings on every real step, passive ones too.
    """
    T, M = active.shape
    C = n_symbols.shape[1]
    p_first = params.pi_up[group, 1]                            # [M]   P(u faulty) at first active action
    p_up = params.A_up[group, :, 1]                             # [M, 2] P(u' faulty | u)
    p_start = params.pi_low[group, :, 1]                        # [M, 2] P(z faulty | u) at action start
    p_low = params.A_low[group, :, :, 1]                        # [M, 2, 2] P(z' faulty | u, z)
    emission_cdf = jnp.cumsum(params.emission[group], axis=-1)  # [M, C, 2, V]
    has_channel = n_symbols > 0                                 # [M, C]
    models = jnp.arange(M)

    def step(carry, xs):
        u_prev, z_prev, z_seen = carry                          # [M] int32, -1 = none yet
        t, act, bnd = xs
        draws = jax.random.uniform(jax.random.fold_in(key_plan, t), (M, 2 + C),
                                   dtype=emission_cdf.dtype)
        p_u = jnp.where(u_prev < 0, p_first, p_up[models, jnp.clip(u_prev, 0)])
        u = jnp.where(bnd, (draws[:, 0] < p_u).astype(jnp.int32), u_prev)
        uc = jnp.clip(u, 0)
        p_z = jnp.where(bnd, p_start[models, uc], p_low[models, uc, jnp.clip(z_prev, 0)])
        z_new = (draws[:, 1] < p_z).astype(jnp.int32)
        z = jnp.where(act, z_new, -1)
        # passive steps: the lower chain goes on from the last lower state (seen by all_symbols only)
        z_passive = (draws[:, 1] < p_low[models, uc, jnp.clip(z_seen, 0)]).astype(jnp.int32)
        z_sensed = jnp.where(act, z_new, z_passive)
        cdf = emission_cdf[models, :, z_sensed]                 # [M, C, V]
        y = jnp.sum(draws[:, 2:, None] >= cdf[:, :, :-1], axis=-1)
        y_all = jnp.where(has_channel, jnp.minimum(y, n_symbols - 1), -1)   # guard against cdf rounding
        y = jnp.where(act[:, None], y_all, -1)
        return (u, jnp.where(act, z_new, z_prev), z_sensed), (u, z, y, y_all)

    init = (jnp.full((M,), -1, jnp.int32),) * 3
    _, (u, z, y, y_all) = jax.lax.scan(step, init, (jnp.arange(T), active, boundary))
    u = jnp.where(step_mask[:, None], u, -1)
    y_all = jnp.where(step_mask[:, None, None], y_all, -1)
    return u.astype(jnp.int8), z.astype(jnp.int8), y.astype(jnp.int8), y_all.astype(jnp.int8)


def _sample_traces_impl(key, params: HHMMParams, structure: PlanBatch, spec: Spec):
    B, T, K, M, C = structure.shape
    key_states, key_status = jax.random.split(key)
    plan_ids = jnp.arange(B)
    keys_states = jax.vmap(lambda b: jax.random.fold_in(key_states, b))(plan_ids)
    keys_status = jax.vmap(lambda b: jax.random.fold_in(key_status, b))(plan_ids)
    nsym_table = jnp.asarray(spec.n_symbols_table())                      # [F, C]
    model_type = jnp.asarray(structure.model_type)
    model_mask = jnp.asarray(structure.model_mask)
    n_symbols = jnp.where(model_mask[..., None], nsym_table[jnp.clip(model_type, 0)], 0)   # [B, M, C]
    group = jnp.asarray(structure.model_group)
    active = jnp.asarray(structure.active)
    boundary = jnp.asarray(structure.boundary)
    step_mask = jnp.asarray(structure.step_mask)
    u, z, symbols, all_symbols = jax.vmap(_sample_one_plan, in_axes=(0, None, 0, 0, 0, 0, 0))(
        keys_states, params, n_symbols, active, boundary, step_mask, group)

    # Upper state during each related action: u at the action's first step.
    related = jnp.asarray(structure.related)
    action_mask = jnp.asarray(structure.action_mask)
    start = jnp.clip(jnp.asarray(structure.action_start), 0, T - 1)
    u_at_start = jnp.take_along_axis(u, start[:, :, None], axis=1)           # [B, K, M]
    u_action = jnp.where(related, u_at_start, jnp.int8(-1)).astype(jnp.int8)

    # Noisy-OR status over the related models.
    strength = params.cause_strength[group]                                  # [B, M]
    faulty = (u_action == 1)
    log_keep = jnp.sum(jnp.where(faulty, jnp.log1p(-strength)[:, None, :], 0.0), axis=-1)  # [B, K]
    p_fail = 1.0 - (1.0 - params.leak) * jnp.exp(log_keep)
    draws = jax.vmap(lambda k: jax.random.uniform(k, (K,), dtype=p_fail.dtype))(keys_status)
    status = jnp.where(action_mask, (draws < p_fail).astype(jnp.int8), jnp.int8(-1))

    batch = PlanBatch(*(jnp.asarray(x) for x in structure))
    batch = batch._replace(symbols=symbols, action_status=status)
    return batch, Labels(u=u, z=z, u_action=u_action), all_symbols


_sample_traces_jit = jax.jit(_sample_traces_impl, static_argnames=("spec",))


def sample_traces(key, spec: Spec, params: HHMMParams, structure: PlanBatch) -> Traces:
    """Fill a plan-structure batch with hidden states, symbols and statuses (JAX, jitted).

    Args:
      key: a JAX PRNG key.
      spec: the specification (static).
      params: parameters; arrays ``[G, ...]`` (NumPy or JAX; computed in their float dtype).
      structure: a :class:`PlanBatch` ``(B, T, K, M, C)`` whose masks and indices
        are used; its symbols and statuses are ignored.

    Returns:
      :class:`Traces` of JAX arrays: the batch with ``symbols [B, T, M, C]``
      int8 and ``action_status [B, K]`` int8 (0 success, 1 failure, -1 padding)
      drawn; :class:`Labels` ``u, z [B, T, M]`` and ``u_action [B, K, M]``
      int8; ``extras["all_symbols"] [B, T, M, C]`` int8: the sensors' readings on every real step,
      passive steps too (equal to ``symbols`` on active steps; ``-1`` on padding and padded channels).
    """
    params = HHMMParams(*(jnp.asarray(x) for x in params))
    if not jnp.issubdtype(params.pi_up.dtype, jnp.floating):
        params = params.astype(jnp.float32)
    batch, labels, all_symbols = _sample_traces_jit(key, params, structure, spec)
    return Traces(batch=batch, labels=labels, extras={"all_symbols": all_symbols})


def sample(key, spec: Spec, params: HHMMParams, n_plans: int, **structure_kwargs) -> Traces:
    """Plans and traces in one call: :func:`sample_plan_structure` then :func:`sample_traces`.

    ``structure_kwargs`` go to :func:`sample_plan_structure` (``max_objects``,
    ``steps_per_action``, ``shape``, ...). The two stages use independent
    sub-keys of ``key``.
    """
    key_structure, key_traces = jax.random.split(key)
    structure = sample_plan_structure(key_structure, spec, n_plans, **structure_kwargs)
    return sample_traces(key_traces, spec, params, structure)


# ---- the benchmark workload ------------------------------------------------------------------------

def reference_spec() -> Spec:
    """The benchmark spec: the paper's failure types with one 3-symbol channel each.

    A plan with ``n`` objects has ``n + 3`` models (one vision model per object, shared
    localization, gripper and external); :func:`reference_workload` picks ``n = M - 3``.
    """
    one = lambda name: (ChannelSpec(name, ("nominal", "suspect", "alarm")),)
    return Spec(
        failure_types=(FailureTypeSpec("vision", True, one("vision")),
                       FailureTypeSpec("localization", False, one("localization")),
                       FailureTypeSpec("gripper", False, one("gripper")),
                       FailureTypeSpec("external", False, one("external"))),
        relations=tuple(PAPER_RELATIONS.items()),
        object_classes=("pin", "beach_ball", "small_ball"))


def reference_workload(key, B: int, T: int = 256, K: int = 16, M: int = 8,
                       params: HHMMParams | None = None) -> PlanBatch:
    """A batch of exactly ``(B, T, K, M, C=1)`` for benchmarks, on :func:`reference_spec`.

    Every plan has ``M - 3`` objects (so all ``M`` model slots are real),
    exactly ``K`` actions (the per-object tasks of :data:`TASK_ACTIONS` in a
    random object order, cycling if ``K > 4 (M - 3)``) and exactly ``T``
    steps (each action gets ``T // (2K)`` steps plus a multinomial share of
    the rest). Symbols, statuses and hidden states come from
    :func:`sample_traces` with ``params`` (default: :func:`default_params`).
    Use :func:`reference_spec` as the spec for inference on it.
    """
    key_structure, key_traces = jax.random.split(key)
    spec = reference_spec()
    structure = reference_structure(host_rng(key_structure), B, T, K, M)
    if params is None:
        params = default_params(spec)
    return sample_traces(key_traces, spec, params, structure).batch


def reference_structure(rng: np.random.Generator, B: int, T: int = 256, K: int = 16, M: int = 8) -> PlanBatch:
    """The plan structures of :func:`reference_workload` (no symbols), drawn with NumPy's ``rng``:
    ``M - 3`` objects of random classes, the :data:`TASK_ACTIONS` in a random object order, cycling,
    and ``T // (2K)`` steps an action plus a multinomial share of the rest."""
    if M < 4:
        raise ValueError(f"M: the reference spec needs M >= 4 (>= 1 object + 3 shared models), got {M}")
    if T < K:
        raise ValueError(f"T: need at least one step per action (T={T} < K={K})")
    spec = reference_spec()
    n_obj = M - 3
    object_class = rng.integers(0, len(spec.object_classes), size=(B, n_obj))
    visit = np.argsort(rng.random((B, n_obj)), axis=1)
    k = np.arange(K)
    task_types = np.asarray([spec.action_types.index(a) for a in TASK_ACTIONS])
    act_type = np.broadcast_to(task_types[k % 4], (B, K))
    act_obj = visit[:, (k // 4) % n_obj]
    base = max(1, T // (2 * K))
    durations = base + rng.multinomial(T - base * K, np.full(K, 1.0 / K), size=B)
    return structure_from_arrays(spec, object_class, np.full(B, n_obj), act_type, act_obj,
                                 durations, shape=(B, T, K, M))


__all__ = ["TASK_ACTIONS", "host_rng", "sample_plan_structure", "structure_from_arrays", "sample_traces", "sample",
           "reference_spec", "reference_structure", "reference_workload"]
