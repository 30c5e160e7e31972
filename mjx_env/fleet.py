"""Fleet runs -> hhmm_jax traces: chunked, resumable, reproducible.

:func:`simulate` runs one batch of given plans and faults and converts the
per-step records into :class:`hhmm_jax.traces.Traces` (a padded
:class:`~hhmm_jax.batch.PlanBatch` plus :class:`~hhmm_jax.traces.Labels`).
:func:`simulate_fleet` draws random plans and faults for ``n_robots``
robots and runs them in chunks of a fixed size (one compilation), writing
each finished chunk atomically (``chunk_00000.npz``, the hhmm_jax traces
format, see :mod:`hhmm_jax.traces`) so that an interrupted run resumes from
the last finished chunk. Same key, same traces.

Ground truth (per model, on the batch's padded axes):
  * ``u_action[k, m]`` = 1 iff model ``m``'s fault is active (onset reached)
    at the last step of executed action ``k``; faults persist, so this is
    "active at any time during the action". For the shared External model:
    any external event so far. ``-1`` where ``m`` is not related to ``k``.
  * ``u[t, m]``: ``u_action`` of the action running at ``t`` on active steps;
    on passive steps the last value is extended; ``-1`` before the model's
    first active action and on padding.
  * ``z[t, m]`` (active steps only) = 1 iff the fault is active *and
    manifesting* at ``t``: vision(X): X is in the camera's view; localization:
    the believed pose is off by > 5 cm (+0.3 x yaw error); gripper: the gripper
    is engaged (fingers commanded closed, or a grip expected); external: the
    moved/removed object is the action's target and the robot's scene map of it
    is > 15 cm off the truth.

Extras (leading axis ``B``): the :class:`~mjx_env.faults.Faults` fields,
``object_slot`` ``[B, 3]`` (world slot of each plan object, -1 padding),
``ext_event`` ``[B]`` (the step the external agent acted at, ``NEVER`` if not), the
true ``pose``/``belief``/``obj_xyz``/``touch`` per step, and ``all_symbols``
``[B, T, M, C]`` int8: every model's symbols at every step, passive steps
included (what the sensors read whether or not the model is related to the
running action; the no-relations baseline reads these).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from hhmm_jax.batch import Action, Plan, build_batch, take_plans
from hhmm_jax.spec import Spec, instantiate_models, paper_spec
from hhmm_jax.traces import Labels, Traces, load_traces, save_traces
from hhmm_jax.fileio import FileFormatError
from hhmm_jax.provenance import package_version
from mjx_env import world
from mjx_env.channels import CHANNELS, FAULT_OFFSETS, FAULTS, N_SLOTS, SYMBOL_OFFSETS, channel_map, fault_index
from mjx_env.env import SimConfig, rollout
from mjx_env.faults import NEVER, FaultRates, Faults, sample_faults
from mjx_env.plans import SimPlan, plans_to_arrays, random_plans

STATUS = {True: "success", False: "failure"}


def _n_models(spec: Spec) -> int:
    return len(instantiate_models(spec, list(world.OBJECT_CLASSES)))


def _pick(table, offset: int, per_slot: bool, slot, missing: int):
    """Column ``offset`` of ``table`` ``[T, W]`` (a per-robot entry), or for a per-slot entry
    column ``offset + slot`` with ``slot`` ``[T]`` (``missing`` where ``slot`` < 0) -> ``[T]``."""
    if not per_slot:
        return table[:, offset]
    slot = np.broadcast_to(slot, table.shape[:1])
    v = table[np.arange(table.shape[0]), offset + np.clip(slot, 0, None)]
    return np.where(slot >= 0, v, missing)


def records_to_traces(rec, plans: Sequence[SimPlan], faults: Faults, cfg: SimConfig, spec: Spec) -> Traces:
    """Convert per-step records (``Record`` of ``[B, T, ...]`` arrays) into Traces.

    Every model's symbols come from the channel table (:mod:`mjx_env.channels`,
    checked against ``spec``) at every step, also where the model is passive:
    they are kept as ``extras["all_symbols"]`` ``[B, T, M, C]`` int8, and the
    batch's ``symbols`` are these on the models' active steps (``-1`` elsewhere).
    """
    cmap = channel_map(spec)
    fidx = [fault_index(n) for n in spec.failure_type_names]
    rec = {k: np.asarray(v) for k, v in rec._asdict().items()}
    B, T = rec["exec_idx"].shape
    K, M, C = cfg.max_exec_actions, _n_models(spec), spec.n_channels
    hplans, zs, uacts = [], [], []
    all_symbols = np.full((B, T, M, C), -1, np.int8)
    for b, sp in enumerate(plans):
        ex = rec["exec_idx"][b]
        slot_of = [world.OBJECT_CLASSES.index(c) for _, c in sp.objects]
        objnames = [n for n, _ in sp.objects]
        models = instantiate_models(spec, [c for _, c in sp.objects], objnames)
        n_exec = int(ex.max()) + 1 if (ex >= 0).any() else 0
        if n_exec == 0:
            raise RuntimeError(f"robot {b}: executed no action")
        acts = []
        for k in range(n_exec):
            ts = np.flatnonzero(ex == k)
            t0, t1 = int(ts[0]), int(ts[-1])
            at, tg = int(rec["atype"][b, t0]), int(rec["target"][b, t0])
            typ = spec.action_types[at]
            target = world.ZONES[tg] if typ == "move_to_loc" else objnames[slot_of.index(tg)]
            status = STATUS[bool(rec["success"][b, t1])] if rec["finished"][b, t1] else "running"
            acts.append((typ, target, t0, t1 + 1, status))
        Tp = acts[-1][3]
        syms, zrec, focus = rec["symbols"][b, :Tp], rec["z"][b, :Tp], rec["focus"][b, :Tp]
        ends = rec["active"][b, [a[3] - 1 for a in acts]]                     # [K_b, FAULT_OFFSETS[-1]]
        sym = np.full((Tp, len(models), C), -1, np.int8)
        z = np.zeros((Tp, len(models)), np.int8)
        ua = np.zeros((len(acts), len(models)), np.int8)
        for m, mi in enumerate(models):
            own = slot_of[mi.object_index] if mi.object_index >= 0 else -1
            slot = own if own >= 0 else focus
            for c, j in enumerate(cmap[mi.failure_type]):
                sym[:, m, c] = _pick(syms, SYMBOL_OFFSETS[j], CHANNELS[j].per_slot, slot, -1)
            f = fidx[mi.failure_type]
            off, per_slot = FAULT_OFFSETS[f], FAULTS[f].per_slot
            z[:, m] = _pick(zrec, off, per_slot, slot, 0)
            ua[:, m] = (ends[:, off + own] if own >= 0 else ends[:, off:off + N_SLOTS].any(1)) if per_slot \
                else ends[:, off]
        all_symbols[b, :Tp, :len(models)] = sym
        hplans.append(Plan(tuple(sp.objects), tuple(Action(*a) for a in acts), sym))
        zs.append(z)
        uacts.append(ua)
    batch = build_batch(hplans, spec, shape=(B, T, K, M))
    related, active = np.asarray(batch.related), np.asarray(batch.active)
    u_action = np.full((B, K, M), -1, np.int8)
    zl = np.full((B, T, M), -1, np.int8)
    for b in range(B):
        ka, ma = uacts[b].shape
        u_action[b, :ka, :ma] = uacts[b]
        zl[b, :zs[b].shape[0], :ma] = zs[b]
    u_action = np.where(related, u_action, -1).astype(np.int8)
    zl = np.where(active, zl, -1).astype(np.int8)
    sa = np.clip(np.asarray(batch.step_action), 0, None)
    u_step = np.where(active, np.take_along_axis(u_action, sa[:, :, None], axis=1), -1)
    u = np.full((B, T, M), -1, np.int8)
    last = np.full((B, M), -1, np.int8)
    smask = np.asarray(batch.step_mask)
    for t in range(T):
        last = np.where(active[:, t], u_step[:, t], last)
        u[:, t] = np.where(smask[:, t][:, None] & np.asarray(batch.model_mask), last, -1)
    O = 3
    obj_slot = np.full((B, O), -1, np.int32)
    for b, sp in enumerate(plans):
        for j, (_, c) in enumerate(sp.objects):
            obj_slot[b, j] = world.OBJECT_CLASSES.index(c)
    extras = {k: np.asarray(v) for k, v in faults._asdict().items()}
    ext_off = FAULT_OFFSETS[fault_index("external")]
    ext_cols = rec["active"][:, :, ext_off:ext_off + N_SLOTS].any(-1)                       # [B, T]
    ext_event = np.where(ext_cols.any(1), ext_cols.argmax(1), NEVER).astype(np.int32)
    extras.update(all_symbols=all_symbols, ext_event=ext_event, object_slot=obj_slot, pose=rec["pose"].astype(np.float32),
                  belief=rec["belief"].astype(np.float32), obj_xyz=rec["obj_xyz"].astype(np.float32),
                  touch=rec["touch"].astype(np.float32))
    return Traces(batch, Labels(u, zl, u_action), extras)


def simulate(key, plans: Sequence[SimPlan], faults: Faults, config: SimConfig = SimConfig(),
             spec: Spec | None = None, seed: int = 0) -> Traces:
    """Run the given plans (one robot each) with the given faults; returns Traces.

    Validation (plans, shapes) happens here, before anything is jitted.
    ``seed`` draws start positions of plans without ``object_xy``.
    """
    spec = spec or paper_spec()
    pa = plans_to_arrays(plans, config.max_plan_actions, seed)
    B = len(plans)
    for name, v in faults._asdict().items():
        if np.shape(v)[0] != B:
            raise ValueError(f"faults.{name}: leading axis {np.shape(v)[0]} != number of plans {B}")
    keys = jax.random.split(key, B)
    rec = rollout(config, pa, faults, keys)
    return records_to_traces(jax.device_get(rec), plans, faults, config, spec)


def concat_traces(parts: Sequence[Traces]) -> Traces:
    """Concatenate Traces of equal padded shape along the plan axis."""
    cat = lambda xs: np.concatenate([np.asarray(x) for x in xs], axis=0)
    batch = type(parts[0].batch)(*(cat([p.batch[i] for p in parts]) for i in range(len(parts[0].batch))))
    labels = Labels(*(cat([p.labels[i] for p in parts]) for i in range(3)))
    extras = {k: cat([p.extras[k] for p in parts]) for k in parts[0].extras}
    return Traces(batch, labels, extras)


def _chunk_inputs(key, i: int, size: int, rates: FaultRates, min_objects: int, max_objects: int, cfg: SimConfig):
    k = jax.random.fold_in(key, i)
    seed = int(np.asarray(jax.random.randint(k, (), 0, 2 ** 31 - 1)))
    rng = np.random.default_rng(seed)
    plans = random_plans(rng, size, min_objects, max_objects)
    pa = plans_to_arrays(plans, cfg.max_plan_actions, seed)
    faults = sample_faults(rng, pa.in_plan, pa.object_xy, rates)
    plans = [SimPlan(p.objects, p.actions, tuple(map(tuple, pa.object_xy[b][[world.OBJECT_CLASSES.index(c) for _, c in p.objects]].tolist())))
             for b, p in enumerate(plans)]
    return k, plans, faults, seed


def _key_doc(key) -> dict:
    """A PRNG key (typed or raw ``uint32``) as JSON: its implementation and its data."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        impl, data = str(jax.random.key_impl(key)), jax.random.key_data(key)
    else:
        impl, data = str(jax.config.jax_default_prng_impl), key     # a raw key: the default implementation
    return {"impl": impl, "data": np.asarray(data).ravel().tolist()}


SOURCE_ROOT = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=None)
def simulator_source_hash(root: Path = SOURCE_ROOT) -> str:
    """SHA-256 (hex) of the simulator's sources: every ``*.py`` file of ``root`` (the ``mjx_env``
    package) and every file under ``root/assets``, by relative path and bytes, in path order."""
    files = sorted([*root.glob("*.py"), *(f for f in (root / "assets").rglob("*") if f.is_file())])
    h = hashlib.sha256()
    for f in files:
        data = f.read_bytes()
        h.update(f"{f.relative_to(root).as_posix()}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def chunk_key(key, i: int, chunk_size: int, config: SimConfig, rates: FaultRates, spec: Spec,
              min_objects: int, max_objects: int) -> dict:
    """Everything that determines chunk ``i`` of :func:`simulate_fleet`, as a JSON-normal dict:
    the inputs and the simulator's own sources (:func:`simulator_source_hash`).

    A cached chunk is reused only if its stored key equals this one.
    """
    doc = {"simulator": "mjx_env", "simulator_sources": simulator_source_hash(),
           "hhmm_fi": package_version(), "key": _key_doc(key), "chunk": int(i),
           "chunk_size": int(chunk_size), "config": repr(config), "rates": dataclasses.asdict(rates),
           "spec_fingerprint": spec.fingerprint(), "objects": [int(min_objects), int(max_objects)]}
    return json.loads(json.dumps(doc, allow_nan=False))


def _cached_chunk(path: Path, spec: Spec, want: dict) -> Traces | None:
    """The chunk stored at ``path`` if it is valid and was made with key ``want``, else ``None``."""
    if not path.exists():
        return None
    try:
        tr, _, prov = load_traces(path, spec)
    except FileFormatError:
        return None         # damaged or foreign chunk: recompute it
    return tr if prov.get("chunk_key") == want else None


def simulate_fleet(key, config: SimConfig = SimConfig(), n_robots: int = 16, rates: FaultRates = FaultRates(),
                   spec: Spec | None = None, chunk_size: int = 16, out_dir: str | os.PathLike | None = None,
                   min_objects: int = 1, max_objects: int = 1, progress: bool = True) -> Traces:
    """Random plans under random faults for ``n_robots`` robots -> Traces.

    Args:
      key: PRNG key; chunk ``i`` uses ``fold_in(key, i)`` (same key, same traces).
      config: simulator configuration (``n_steps`` must fit the plans: a healthy one-object
        fetch-and-place takes 111-189 observation steps, more after retries; the default is 240).
      n_robots: fleet size; run in chunks of ``chunk_size`` robots (one compiled shape;
        the last chunk is filled up and trimmed).
      rates: fault rates (validated in ``FaultRates``).
      out_dir: if given, each finished chunk is written atomically to
        ``out_dir/chunk_%05d.npz`` with its :func:`chunk_key`; an existing valid chunk
        is reused (resume) only if its key is the same, else it is recomputed.
      min_objects, max_objects: objects per random plan (1..3).
      progress: show a tqdm bar over chunks.
    """
    spec = spec or paper_spec()
    if not isinstance(rates, FaultRates):
        raise ValueError(f"rates: expected FaultRates, got {type(rates).__name__}")
    if int(n_robots) < 1 or int(chunk_size) < 1:
        raise ValueError(f"n_robots/chunk_size: must be >= 1, got {n_robots}/{chunk_size}")
    if 4 * max_objects > config.max_plan_actions:
        raise ValueError(f"max_objects: {max_objects} objects need {4 * max_objects} plan actions, "
                         f"config.max_plan_actions={config.max_plan_actions}")
    n_chunks = -(-int(n_robots) // int(chunk_size))
    out = Path(out_dir) if out_dir is not None else None
    parts = []
    it = range(n_chunks)
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc="mjx fleet", unit="chunk")
    for i in it:
        path = out / f"chunk_{i:05d}.npz" if out is not None else None
        want = chunk_key(key, i, chunk_size, config, rates, spec, min_objects, max_objects)
        tr = _cached_chunk(path, spec, want) if path is not None else None
        if tr is not None and tr.batch.shape[0] == chunk_size:
            parts.append(tr)
            continue
        k, plans, faults, seed = _chunk_inputs(key, i, chunk_size, rates, min_objects, max_objects, config)
        tr = simulate(k, plans, faults, config, spec, seed)
        if path is not None:
            save_traces(path, tr, spec, provenance={"config": repr(config), "chunk": i, "seed": seed,
                                                    "simulator": "mjx_env", "chunk_key": want})
        parts.append(tr)
    full = concat_traces(parts)
    if n_chunks * chunk_size != n_robots:
        idx = np.arange(n_robots)
        full = Traces(take_plans(full.batch, idx), Labels(*(x[idx] for x in full.labels)),
                      {k: v[idx] for k, v in full.extras.items()})
    return full
