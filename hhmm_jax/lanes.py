"""The lanes layout shared by the fast paths (filter, Viterbi, Pallas E-step).

Every model of every plan is a *lane*: a lane array has the plan batch and the
models as its axes (``[B, M]`` in the scans, ``[BB, M]`` in a kernel program),
so no ``[..., 2, 2]`` minor axes appear. Each lane carries its model's
parameters as rows of one packed table (:func:`param_table`, laid out by
:func:`row_layout`; the model mask is the last row), its related actions as
bits of one ``int32`` (:func:`related_bits`, ``K <= 31``), and reads its
``active`` / ``boundary`` masks from ``step_action`` (:func:`step_masks`).

That relies on the batch invariants that :func:`~hhmm_jax.batch.build_batch`
and :func:`~hhmm_jax.batch.validate_batch` guarantee: actions tile the plan's
steps in order (so step ``t`` starts an action iff ``step_action[t] !=
step_action[t-1]``), ``step_action`` is ``-1`` exactly off the plan's steps,
and ``active``/``boundary`` equal :func:`~hhmm_jax.batch.derive_masks`.

Also here: the lanes form of :func:`hhmm_jax.chain.filter_step`
(:func:`lane_filter_step`), the Pallas kernel plumbing (inputs, blocks,
padding, specs, the Triton compiler parameters, reciprocals, unrolled loops)
and the one rule for running the scans over chunks of plans
(:func:`over_plan_chunks`, :func:`default_chunk_plans`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hhmm_jax.batch import PlanBatch
from hhmm_jax.chain import (ChainRows, chain_rows, emission_evidence, emission_pairs, filter_step, kahan_add,
                            start_belief)
from hhmm_jax.params import CPT_FIELDS
from hhmm_jax.params import HHMMParams

MAX_K_BITS = 31
"""The most actions a plan may have for the related-action bit mask (one ``int32`` per lane)."""


# ---- the packed parameter table ---------------------------------------------------------------------

class Block(NamedTuple):
    """One block of rows of the packed table: its first row and the shape its rows reshape to."""

    offset: int
    shape: tuple[int, ...]

    @property
    def width(self) -> int:
        """Rows of the block."""
        return math.prod(self.shape)

    @property
    def stop(self) -> int:
        """One past the block's last row."""
        return self.offset + self.width

    def take(self, x):
        """The block of the last axis of ``x [..., R]`` as ``[..., *shape]``."""
        return x[..., self.offset:self.stop].reshape(x.shape[:-1] + self.shape)

    def nest(self, p):
        """The block's rows of a ``[R, ...]`` stack as nested tuples indexed by the block's axes."""
        def build(base, dims):
            if not dims:
                return p[base]
            step = math.prod(dims[1:])
            return tuple(build(base + i * step, dims[1:]) for i in range(dims[0]))
        return build(self.offset, self.shape)


class RowLayout(NamedTuple):
    """Row offsets and widths of the packed lane table for ``C`` channels of ``V`` symbols.

    Rows: ``pi_up[u]`` (2), ``A_up[u, u']`` (4), ``pi_low[u, z]`` (4), ``A_low[u, z, z']`` (8),
    ``emission[c, z, v]`` (``2 C V``), all row-major, then the model mask (1, lanes only). The
    per-lane statistics of the Pallas E-step use the same rows without the mask.
    """

    pi_up: Block
    A_up: Block
    pi_low: Block
    A_low: Block
    emission: Block
    model_mask: Block

    @property
    def params(self) -> tuple[Block, ...]:
        """The blocks of the CPTs (:data:`hhmm_jax.counts.CPT_FIELDS`), in order."""
        return tuple(self)[:5]

    @property
    def n_transition(self) -> int:
        """Rows before the emissions (the transition CPTs)."""
        return self.emission.offset

    @property
    def n_params(self) -> int:
        """Rows of the parameter table (:func:`param_table`): every CPT, no mask."""
        return self.model_mask.offset

    @property
    def n_rows(self) -> int:
        """Rows of a lane stack (:func:`kernel_inputs`): the table and the model mask."""
        return self.model_mask.stop


def row_layout(C: int, V: int) -> RowLayout:
    """The :class:`RowLayout` of ``C`` channels with ``V`` symbols each."""
    shapes = ((2,), (2, 2), (2, 2), (2, 2, 2), (int(C), 2, int(V)), (1,))
    offsets = np.concatenate([[0], np.cumsum([math.prod(s) for s in shapes])])
    return RowLayout(*(Block(int(o), s) for o, s in zip(offsets, shapes)))


def param_table(params: HHMMParams, dtype) -> tuple[jax.Array, int, int]:
    """``(table [G, R], C, V)``: each group's CPTs as one row vector in :func:`row_layout` order."""
    G, C, _, V = np.shape(params.emission)
    parts = [jnp.reshape(jnp.asarray(getattr(params, k), dtype), (G, -1)) for k in CPT_FIELDS]
    return jnp.concatenate(parts, axis=1), C, V


def unpack_table(table, C: int, V: int) -> dict:
    """The inverse of :func:`param_table`: ``{field: [G, *shape]}`` of a ``[G, R]`` table."""
    layout = row_layout(C, V)
    return {k: b.take(table) for k, b in zip(CPT_FIELDS, layout.params)}


def transition_rows(p):
    """``(pi_up[u], A_up[u][u'], pi_low[u][z], A_low[u][z][z'])`` of a ``[R, ...]`` lane stack (any
    trailing lane shape), as nested tuples of its rows."""
    layout = row_layout(0, 0)                   # the transition rows do not depend on C, V
    return tuple(b.nest(p) for b in layout.params[:4])


def emission_rows(p, C: int, V: int):
    """``E[c][z][v]``: the emission rows of a ``[R, ...]`` lane stack."""
    return row_layout(C, V).emission.nest(p)


def lane_rows(p, C: int, V: int) -> ChainRows:
    """The :class:`~hhmm_jax.chain.ChainRows` of a ``[R, ...]`` lane stack (logs taken here, once a
    kernel program)."""
    return chain_rows(*transition_rows(p), emission_rows(p, C, V))


def related_bits(related) -> jax.Array:
    """``[B, M]`` int32 with bit ``k`` set where model ``m`` is related to action ``k`` (``related [B, K, M]``)."""
    K = related.shape[1]
    w = jnp.left_shift(jnp.int32(1), jnp.arange(K, dtype=jnp.int32))
    return jnp.sum(jnp.where(related, w[None, :, None], 0), axis=1, dtype=jnp.int32)


# ---- one step on lanes --------------------------------------------------------------------------------

def step_masks(sa_t, sa_prev, rel):
    """``(act, bnd, step_ok)`` of one step on lanes, derived from the step actions and related bits.

    ``sa_t``/``sa_prev``: this and the previous step's action (``-1`` off the plan),
    broadcasting to the lanes; ``rel``: the lanes' related-action bits. A lane is
    active where its model is related to the step's action, and at a boundary on
    an active step whose action differs from the previous step's.
    """
    step_ok = sa_t >= 0
    act = (jnp.bitwise_and(jnp.right_shift(rel, jnp.maximum(sa_t, 0)), 1) != 0) & step_ok
    return act, act & (sa_t != sa_prev), step_ok


def lane_masks(started, sa_t, sa_prev, rel, act_given=None, bnd_given=None):
    """``(act, bnd, start, step_ok)`` of one step on lanes: derived by :func:`step_masks`, or the given
    ``act``/``bnd`` (``masks="given"``); ``start`` is the lane's first boundary (``started``: it had one
    before this step)."""
    if act_given is None:
        act, bnd, step_ok = step_masks(sa_t, sa_prev, rel)
    else:
        act, bnd, step_ok = act_given, bnd_given, sa_t >= 0
    return act, bnd, bnd & jnp.logical_not(started), step_ok


def exact_reciprocal(x):
    """``1 / x`` (a division; Triton lowers it to ``div.full.f32``, 2 ulp, with range fix-ups)."""
    return 1.0 / x


def mufu_reciprocal(x):
    """``1 / x`` by the GPU's special-function unit (PTX ``rcp.approx.ftz.f32``, 1 ulp; one
    instruction). For normal ``x`` in a Pallas Triton kernel only (denormal ``x`` flushes to 0)."""
    from jax.experimental.pallas import triton as plgpu
    (r,) = plgpu.elementwise_inline_asm("rcp.approx.ftz.f32 $0, $1;", args=[x], constraints="=r,r", pack=1,
                                        result_shape_dtypes=[jax.ShapeDtypeStruct(x.shape, x.dtype)])
    return r


def kernel_reciprocal(fast_reciprocal: bool, interpret: bool):
    """The reciprocal a Pallas kernel normalises with: :func:`mufu_reciprocal` where asked for on a GPU,
    else :func:`exact_reciprocal` (interpret mode cannot run the PTX instruction)."""
    return mufu_reciprocal if fast_reciprocal and not interpret else exact_reciprocal


def lane_filter_step(bel, ll, comp, started, sa_t, sa_prev, rel, act_given, bnd_given, ys, rows, V, want_ll=True,
                     reciprocal=exact_reciprocal):
    """One filter step on lane arrays of any common shape: the lanes form of
    :func:`hhmm_jax.chain.filter_step` (masks by :func:`lane_masks`, evidence by
    :func:`~hhmm_jax.chain.emission_evidence`).

    ``bel``: the :class:`~hhmm_jax.chain.Belief` carry; ``ll``/``comp``: the compensated
    log-likelihood sum; ``sa_t``/``sa_prev`` broadcast to the lane shape; ``ys``: ``C`` int arrays
    of symbols; ``rows``: :func:`lane_rows`. Returns ``(bel, ll, comp, started, step_ok)``.
    ``want_ll=False``: ``ll`` and ``comp`` are returned unchanged. ``reciprocal``:
    :func:`exact_reciprocal` or :func:`mufu_reciprocal`.
    """
    act, bnd, start, step_ok = lane_masks(started, sa_t, sa_prev, rel, act_given, bnd_given)
    lik, shift = emission_evidence(rows.log_emission, ys, V)
    bel, inc, _ = filter_step(bel, rows, emission_pairs(lik), shift, act, bnd, start, reciprocal)
    if want_ll:
        ll, comp = kahan_add(ll, comp, inc)
    return bel, ll, comp, started | bnd, step_ok


def check_unroll(unroll, allow_none: bool = False) -> None:
    """``ValueError`` naming ``unroll`` unless it is a whole number of steps >= 1 (or ``None``, where
    ``allow_none``: the engine's default)."""
    if unroll is None and allow_none:
        return
    if unroll is None or int(unroll) < 1:
        raise ValueError(f"unroll: {unroll}; use a whole number of time steps >= 1"
                         + (" (or None: the engine's default)" if allow_none else ""))


# ---- chunks of plans (the scans) ------------------------------------------------------------------------

def _divisor_at_most(n: int, cap: int) -> int:
    for d in range(min(n, cap), 0, -1):
        if n % d == 0:
            return d
    return 1


def over_plan_chunks(fn, batch: PlanBatch, chunk: int):
    """``fn(batch)`` run over consecutive chunks of about ``chunk`` plans (a divisor of ``B``, via
    ``lax.map``) and reassembled; ``fn`` returns a pytree of arrays with a leading plan axis. On a
    CPU the carry and per-lane parameters of a chunk stay in cache across the time loop.
    ``chunk`` 0, or no divisor of at least 64: one call."""
    B = batch.symbols.shape[0]
    c = _divisor_at_most(B, chunk) if chunk else B
    if c >= B or c < 64:
        return fn(batch)
    split = lambda x: None if x is None else x.reshape(B // c, c, *x.shape[1:])
    res = jax.lax.map(fn, PlanBatch(*(split(x) for x in batch)))
    return jax.tree_util.tree_map(lambda v: v.reshape(B, *v.shape[2:]), res)


def default_chunk_plans(chunk_plans: int | None) -> int:
    """The ``chunk_plans`` convention of the scan engines: ``-1`` -> 1024 on a CPU, 0 elsewhere."""
    if chunk_plans == -1:
        return 1024 if jax.default_backend() == "cpu" else 0
    return int(chunk_plans or 0)


# ---- Pallas kernel plumbing -----------------------------------------------------------------------------

def pallas_applicable(batch: PlanBatch, params: HHMMParams | None = None) -> tuple[bool, str]:
    """Whether the lane kernels can run this batch on the default backend (and why not)."""
    B, T, K, M, C = batch.shape
    if jax.default_backend() != "gpu":
        return False, f"backend is {jax.default_backend()}, the kernel is for GPUs (Triton)"
    if K > MAX_K_BITS:
        return False, f"K={K} > {MAX_K_BITS} actions (related-action bit mask)"
    if M & (M - 1) or K & (K - 1):
        return False, f"M={M} and K={K} must be powers of two (Triton tensor sizes)"
    try:
        from jax.experimental import pallas  # noqa: F401
    except Exception as e:  # pragma: no cover
        return False, f"Pallas unavailable: {e}"
    return True, ""


def kernel_inputs(params: HHMMParams, batch: PlanBatch):
    """The arrays a lane kernel reads: ``(sym, sa, rel, lane, V)``.

    ``sym [B, T, M]`` (one channel) or ``[B, T, M, C]`` int8 symbols, ``sa [B, T]``
    int32 step actions, ``rel [B, M]`` int32 related-action bits, ``lane [R, B, M]``
    float32 per-lane rows (:func:`row_layout`: the parameter table, then the model
    mask as 0/1 in the last row), ``V`` the symbols per channel.
    """
    B, T, K, M, C = batch.shape
    table, _, V = param_table(params, jnp.float32)
    g = jnp.clip(batch.model_group, 0, None)
    mmf = batch.model_mask.astype(jnp.float32)[..., None]
    lane = jnp.moveaxis(jnp.concatenate([table[g], mmf], axis=-1), -1, 0)   # [R, B, M]
    sym = batch.symbols if C > 1 else batch.symbols[..., 0]                 # [B, T, M(, C)]
    return sym, batch.step_action.astype(jnp.int32), related_bits(batch.related), lane, V


def kernel_lanes(prm_ref, rel_ref, P, C, V):
    """A lane kernel's per-block set-up from its parameter and related-bits blocks (refs in a
    kernel, or the :func:`kernel_inputs` arrays themselves in the scan engine).

    Returns ``(mm, rows, rel, bel0)``: the model mask ``[BB, M]``, the lanes'
    :class:`~hhmm_jax.chain.ChainRows` (:func:`lane_rows`), the related bits and the start
    belief ``pi_up x pi_low`` (:func:`~hhmm_jax.chain.start_belief`), all of lane shape ``[BB, M]``.
    """
    lane = [prm_ref[j] for j in range(P)]                       # each [BB, M]
    rows = lane_rows(lane, C, V)
    return lane[row_layout(C, V).model_mask.offset] > 0.5, rows, rel_ref[...], start_belief(rows)


def fori_unrolled(n: int, body, init, unroll: int = 1):
    """``lax.fori_loop(0, n, body, init)`` with ``unroll`` consecutive ``body(i, carry)`` calls a loop
    iteration (fewer loop-control instructions in a kernel), then a loop over the ``n % unroll`` last
    steps. ``n`` and ``unroll`` are static."""
    if unroll == 1:
        return jax.lax.fori_loop(0, n, body, init)

    def steps(i, carry):
        for j in range(unroll):
            carry = body(i * unroll + j, carry)
        return carry

    carry = jax.lax.fori_loop(0, n // unroll, steps, init)
    return jax.lax.fori_loop(n // unroll * unroll, n, body, carry) if n % unroll else carry


def block_size(block_plans: int, B: int) -> int:
    """Plans per kernel program: ``block_plans`` rounded down to a power of two (Triton), at most ``B``'s."""
    bp = 1 << (max(int(block_plans), 1).bit_length() - 1)
    return int(min(bp, 1 << (max(B, 1) - 1).bit_length()))


def pad_to_blocks(BB: int, sym, sa, rel, lane, *more):
    """Pad the plan axis of a lane kernel's inputs to a multiple of the block ``BB`` (or of a chunk of
    launches): ``(Bp, arrays)``.

    Every kernel runs on whole blocks and the caller slices ``[:B]``: on a GPU a
    partly filled last block (``B`` not a multiple of ``BB``) corrupted outputs of
    *other* blocks. Padded plans have no steps (``step_action = -1``), no related
    actions and no models (lane rows 0). ``more``: ``(array, axis, fill)`` triples
    padded the same way.
    """
    B = sa.shape[0]
    Bp = -(-B // BB) * BB

    def grow(x, axis, fill):
        if Bp == B:
            return x
        return jnp.pad(x, [(0, Bp - B) if a == axis else (0, 0) for a in range(x.ndim)], constant_values=fill)

    return Bp, (grow(sym, 0, -1), grow(sa, 0, -1), grow(rel, 0, 0), grow(lane, 1, 0.0),
                *(grow(x, axis, fill) for x, axis, fill in more))


def kernel_in_specs(BB: int, T: int, M: int, C: int, P: int) -> list:
    """The ``BlockSpec`` of each :func:`kernel_inputs` array (``sym, sa, rel, lane``): one program
    reads a block of ``BB`` plans, all steps and models."""
    from jax.experimental import pallas as pl
    sym_block = (BB, T, M) if C == 1 else (BB, T, M, C)
    sym_map = (lambda i: (i, 0, 0)) if C == 1 else (lambda i: (i, 0, 0, 0))
    return [pl.BlockSpec(sym_block, sym_map), pl.BlockSpec((BB, T), lambda i: (i, 0)),
            pl.BlockSpec((BB, M), lambda i: (i, 0)), pl.BlockSpec((P, BB, M), lambda i: (0, i, 0))]


def symbols_at(sym_ref, t, C):
    """The ``C`` int32 symbol arrays ``[BB, M]`` of step ``t`` from a kernel's symbol block."""
    if C == 1:
        return [sym_ref[:, t, :].astype(jnp.int32)]
    return [sym_ref[:, t, :, c].astype(jnp.int32) for c in range(C)]


def triton_compiler_params(num_warps: int):
    """The Triton ``compiler_params`` of a ``pallas_call`` (``num_warps`` warps a program, one stage),
    under the class name this JAX has."""
    from jax.experimental import pallas as pl
    try:
        from jax.experimental.pallas import triton as plgpu
    except Exception:  # pragma: no cover
        plgpu = None
    for mod, name in ((plgpu, "CompilerParams"), (plgpu, "TritonCompilerParams"), (pl, "GPUCompilerParams")):
        cls = getattr(mod, name, None) if mod is not None else None
        if cls is not None:
            return cls(num_warps=num_warps, num_stages=1)
    raise RuntimeError("no Triton compiler parameters in this JAX")    # pragma: no cover


__all__ = ["MAX_K_BITS", "Block", "RowLayout", "row_layout", "param_table", "unpack_table",
           "transition_rows", "emission_rows", "lane_rows", "related_bits", "step_masks", "lane_masks",
           "exact_reciprocal", "mufu_reciprocal", "kernel_reciprocal", "lane_filter_step", "check_unroll",
           "over_plan_chunks", "default_chunk_plans", "pallas_applicable", "kernel_inputs", "kernel_lanes",
           "fori_unrolled", "block_size", "pad_to_blocks", "kernel_in_specs", "symbols_at",
           "triton_compiler_params"]
