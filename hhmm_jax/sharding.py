"""Splitting a plan batch over devices (issue 6).

Plans are independent, so inference shards trivially over the plan axis
``B``: a 1-D :class:`jax.sharding.Mesh` with axis ``"batch"`` over the
devices, every batch field placed with ``NamedSharding(mesh,
PartitionSpec("batch"))`` (parameters replicated), and the per-plan function
run on each shard through :func:`jax.shard_map` (which also lets the Pallas
kernel of :mod:`hhmm_jax.fast` run per device). Results come back sharded the
same way over ``"batch"``; no communication happens except the final
gather if the caller asks for NumPy arrays.

Several hosts: call ``jax.distributed.initialize()`` (with
``coordinator_address``, ``num_processes`` and ``process_id``, or from the
cluster's environment, e.g. SLURM) on every host before anything else, then
:func:`batch_mesh` spans ``jax.devices()``, i.e. all devices of all hosts.
Each host builds the global batch from its own plans with
:func:`shard_batch` ``(..., local=True)``: it passes only its local slice of
plans (``B / process_count`` of them, in process order) and
``jax.make_array_from_process_local_data`` assembles the global sharded
arrays. Results are global arrays; each host reads its own plans with
:func:`process_rows` (from ``x.addressable_shards``).

``B`` must be a multiple of the device count; :func:`pad_batch` pads with
empty plans (all masks False, which every function treats as padding).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from hhmm_jax.batch import PlanBatch
from hhmm_jax.fast import check_engine, rejects_method
from hhmm_jax.inference import check_param_values, filter_exact, smooth_exact, viterbi_exact
from hhmm_jax.params import HHMMParams

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all devices of all processes)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), (AXIS,))


def pad_batch(batch: PlanBatch, multiple: int) -> PlanBatch:
    """Pad the plan axis to a multiple of ``multiple`` with empty plans (NumPy batches)."""
    B = batch.symbols.shape[0]
    extra = (-B) % multiple
    if extra == 0:
        return batch
    fill = {"symbols": -1, "step_action": -1, "action_type": -1, "action_object": -1, "action_status": -1,
            "model_type": -1, "model_object": -1}
    out = []
    for name, x in batch._asdict().items():
        if x is None:
            out.append(None)
            continue
        x = np.asarray(x)
        pad = np.full((extra,) + x.shape[1:], fill.get(name, 0), x.dtype)
        out.append(np.concatenate([x, pad], axis=0))
    return PlanBatch(*out)


def shard_batch(batch: PlanBatch, mesh: Mesh | None = None, local: bool = False) -> PlanBatch:
    """Place every field of ``batch`` sharded over the plan axis of ``mesh``.

    ``local=True``: ``batch`` holds this process's plans only (multi-host; see the module docstring).
    """
    mesh = batch_mesh() if mesh is None else mesh
    sh = NamedSharding(mesh, P(AXIS))
    B = np.shape(batch.symbols)[0]
    if local:
        mine = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
        if mine == 0 or B % mine:
            raise ValueError(f"batch: {B} local plans do not split over this process's {mine} devices of the "
                             f"mesh; pad each process's plans with pad_batch(batch, {max(mine, 1)})")
    else:
        _check_splits(B, mesh.size)

    def put(x):
        if x is None:
            return None
        if local:
            return jax.make_array_from_process_local_data(sh, np.asarray(x))
        return jax.device_put(x, sh)

    return PlanBatch(*(put(x) for x in batch))


def _check_splits(B: int, n: int) -> None:
    """``ValueError`` naming the padding unless ``B`` plans split evenly over ``n`` devices."""
    if B % n:
        raise ValueError(f"batch: B={B} plans do not split over {n} devices; pad with pad_batch(batch, {n})")


def process_rows(x: jax.Array) -> np.ndarray:
    """This process's plans of a result sharded over the plan axis, in plan order (``[B_local, ...]``).

    On one host these are all ``B`` plans; with several, the rows this host passed to
    :func:`shard_batch` ``(..., local=True)``. Replicated copies of a shard are read once.
    """
    rows = {}
    for s in x.addressable_shards:
        start = (s.index[0].start or 0) if s.index else 0
        rows.setdefault(start, np.asarray(s.data))
    return np.concatenate([rows[k] for k in sorted(rows)], axis=0)


def sharded(fn, mesh: Mesh | None = None):
    """Wrap ``fn(params, batch) -> pytree`` (per-plan independent) to run per shard of the plan axis.

    The returned function takes parameters (replicated) and a batch whose
    every field is sharded (or shardable) over ``"batch"``, and returns
    ``fn``'s outputs sharded over ``"batch"`` on their leading axis.
    """
    mesh = batch_mesh() if mesh is None else mesh

    @jax.jit
    def run(params, batch):
        _check_splits(batch.symbols.shape[0], mesh.size)
        in_specs = (jax.tree_util.tree_map(lambda _: P(), params),
                    jax.tree_util.tree_map(lambda _: P(AXIS), batch))
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=P(AXIS), check_vma=False)(params, batch)

    return run


@functools.lru_cache(maxsize=None)
def _cached(name, mesh, kwargs):
    kw = dict(kwargs)
    if name == "filter_fast":
        from hhmm_jax.fast import filter_fast
        fn = lambda p, b: filter_fast(p, b, **kw)
    elif name == "viterbi_fast":
        from hhmm_jax.fast_viterbi import viterbi_fast
        fn = lambda p, b: viterbi_fast(p, b, **kw)
    else:
        base = {"filter_exact": filter_exact, "smooth_exact": smooth_exact, "viterbi_exact": viterbi_exact}[name]
        fn = lambda p, b: base(p, b, **kw)
    return sharded(fn, mesh)


def _call(name, params: HHMMParams, batch: PlanBatch, mesh, **kwargs):
    mesh = batch_mesh() if mesh is None else mesh
    check_param_values(params)                    # inside shard_map the values are traced, so check here
    params = HHMMParams(*(jnp.asarray(x) for x in params))
    return _cached(name, mesh, tuple(sorted(kwargs.items())))(params, batch)


@rejects_method
def filter_sharded(params: HHMMParams, batch: PlanBatch, mesh: Mesh | None = None, *, engine: str = "auto",
                   interpret: bool = False, **kwargs):
    """:func:`hhmm_jax.fast.filter_fast` per shard (``engine``, ``interpret`` and ``kwargs`` go to it);
    results sharded over ``"batch"``."""
    check_engine(engine, interpret)
    return _call("filter_fast", params, batch, mesh, engine=engine, interpret=interpret, **kwargs)


def filter_exact_sharded(params: HHMMParams, batch: PlanBatch, mesh: Mesh | None = None, **kwargs):
    """:func:`hhmm_jax.inference.filter_exact` per shard."""
    return _call("filter_exact", params, batch, mesh, **kwargs)


def smooth_sharded(params: HHMMParams, batch: PlanBatch, mesh: Mesh | None = None, **kwargs):
    """:func:`hhmm_jax.inference.smooth_exact` per shard."""
    return _call("smooth_exact", params, batch, mesh, **kwargs)


@rejects_method
def viterbi_sharded(params: HHMMParams, batch: PlanBatch, mesh: Mesh | None = None, *, engine: str = "auto",
                    interpret: bool = False, **kwargs):
    """:func:`hhmm_jax.fast_viterbi.viterbi_fast` per shard (``engine``, ``interpret`` and ``kwargs`` go to it)."""
    check_engine(engine, interpret)
    return _call("viterbi_fast", params, batch, mesh, engine=engine, interpret=interpret, **kwargs)


def viterbi_exact_sharded(params: HHMMParams, batch: PlanBatch, mesh: Mesh | None = None, **kwargs):
    """:func:`hhmm_jax.inference.viterbi_exact` per shard."""
    return _call("viterbi_exact", params, batch, mesh, **kwargs)


__all__ = ["AXIS", "batch_mesh", "pad_batch", "shard_batch", "process_rows", "sharded",
           "filter_sharded", "filter_exact_sharded", "smooth_sharded", "viterbi_sharded", "viterbi_exact_sharded"]
