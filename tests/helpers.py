"""Random plans and parameters for tests (plain NumPy; shares nothing with the engine's sampler)."""

from __future__ import annotations

import jax
import numpy as np

from hhmm_jax.batch import Action, Plan
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import Spec

# Pallas kernels run in interpret mode on the CPU; on a GPU (JAX_PLATFORMS=cuda pytest ...) the same tests
# run the compiled kernels.
INTERPRET = jax.default_backend() != "gpu"


def random_params(rng: np.random.Generator, spec: Spec, concentration: float = 1.0,
                  structural_zeros: bool = False) -> HHMMParams:
    """Dirichlet-drawn parameters for ``spec``; optionally with some structural zeros."""
    G, C, V = len(spec.groups), spec.n_channels, spec.n_symbols_max
    nsym = spec.n_symbols_table()[spec.group_failure_type()]

    def rows(shape, n):
        return rng.dirichlet(np.full(n, concentration), size=shape)

    pi_up, A_up = rows((G,), 2), rows((G, 2), 2)
    pi_low, A_low = rows((G, 2), 2), rows((G, 2, 2), 2)
    if structural_zeros:
        A_up[:, 1] = [0.0, 1.0]          # faults never heal
        A_low[:, 0, 1] = [1.0, 0.0]      # under u=ok, a symptom never persists
    emission = np.zeros((G, C, 2, V))
    for g in range(G):
        for c in range(C):
            n = nsym[g, c]
            if n:
                emission[g, c, :, :n] = rows((2,), n)
                if structural_zeros and n > 2:
                    emission[g, c, 0, n - 1] = 0.0   # the worst symbol is impossible under z=ok
                    emission[g, c, 0] /= emission[g, c, 0].sum()
    return HHMMParams(pi_up, A_up, pi_low, A_low, emission,
                      rng.uniform(0.2, 0.95, size=G), np.asarray(rng.uniform(0.0, 0.1)))


def random_plan(rng: np.random.Generator, spec: Spec, max_objects: int = 2, max_actions: int = 5,
                max_len: int = 4, missing: float = 0.1, params: HHMMParams | None = None) -> Plan:
    """A random (not necessarily sensible) plan with random symbols; ``-1`` with rate ``missing``."""
    n_obj = int(rng.integers(1, max_objects + 1))
    objects = tuple((f"o{i}", str(rng.choice(spec.object_classes))) for i in range(n_obj))
    n_act = int(rng.integers(1, max_actions + 1))
    actions, t = [], 0
    for k in range(n_act):
        typ = str(rng.choice(spec.action_types))
        target = objects[int(rng.integers(n_obj))][0] if typ != "move_to_loc" else "dest"
        d = int(rng.integers(1, max_len + 1))
        status = str(rng.choice(["success", "failure"]))
        actions.append(Action(typ, target, t, t + d, status))
        t += d
    plan = Plan(objects, tuple(actions), np.zeros((0,)))
    models = plan.models(spec)
    nsym = spec.n_symbols_table()[[m.failure_type for m in models]]
    sym = np.full((t, len(models), spec.n_channels), -1, np.int64)
    for m in range(len(models)):
        for c in range(spec.n_channels):
            if nsym[m, c]:
                draw = rng.integers(0, nsym[m, c], size=t)
                sym[:, m, c] = np.where(rng.random(t) < missing, -1, draw)
    return Plan(objects, tuple(actions), sym)


def without_low_similarity(params: HHMMParams) -> HHMMParams:
    """``params`` with vision similarity symbol 2 ("low") impossible under both lower states (group 0,
    channel 0), renormalised: a plan that shows it has probability 0 (the ``-inf``-not-NaN tests)."""
    em = np.array(params.emission)
    em[0, 0, :, 2] = 0.0
    em[0, 0, :, :2] /= em[0, 0, :, :2].sum(-1, keepdims=True)
    return params._replace(emission=em)


def stand_in_h100(monkeypatch) -> None:
    """Make Pallas' Triton lowering believe it runs on an H100 (compute capability 9.0), so that a
    kernel can be lowered to Triton IR on a machine without a GPU; skips if the private API moved.
    (PTX compilation and running still need the GPU: see benchmarks/bench_inference.py.)"""
    import pytest
    try:
        from jax._src.gpu_info import GpuInfo
        from jax._src.pallas.triton import pallas_call_registration as reg
        reg.gpu_info_lib.get_gpu_info
    except (ImportError, AttributeError) as e:      # private API moved: nothing to check
        pytest.skip(f"Pallas Triton internals not available: {e}")
    monkeypatch.setattr(reg.gpu_info_lib, "get_gpu_info",
                        lambda: GpuInfo(gpu_version=None, arch_name="9.0", compute_capability=90))


def many_actions_case(spec: Spec, seed: int = 6):
    """``(params, plans, batch)``: 3 plans of up to 40 actions padded to K = 64 (past the fast
    paths' 31-action bit mask), for the fallback tests."""
    from hhmm_jax.batch import build_batch
    rng = np.random.default_rng(seed)
    params = random_params(rng, spec)
    plans = [random_plan(rng, spec, max_objects=2, max_actions=40, max_len=2) for _ in range(3)]
    return params, plans, build_batch(plans, spec, shape=(4, 128, 64, 8))


def cycling_plan(rng: np.random.Generator, T: int, n_actions: int, objects=(("A", "pin"),), n_models: int = 4) -> Plan:
    """A long plan: ``n_actions`` equal actions cycling through move_to_obj, pick_up, move_to_loc and
    put_down on the first object, random nominal/slightly-off symbols (0/1) on every model's first
    channel and on the first model's second."""
    bounds = np.linspace(0, T, n_actions + 1).astype(int)
    types = ["move_to_obj", "pick_up", "move_to_loc", "put_down"]
    target = objects[0][0]
    actions = tuple(Action(types[k % 4], "dest" if types[k % 4] == "move_to_loc" else target,
                           int(bounds[k]), int(bounds[k + 1])) for k in range(n_actions))
    sym = rng.integers(0, 2, size=(T, n_models, 2))
    sym[:, len(objects):, 1] = -1
    return Plan(tuple(objects), actions, sym)


def replace_group(params: HHMMParams, g: int, **fields) -> HHMMParams:
    """A copy of NumPy ``params`` with group ``g``'s fields replaced (for building test cases)."""
    new = {k: np.array(v, copy=True) for k, v in params._asdict().items()}
    for k, v in fields.items():
        new[k][g] = v
    return HHMMParams(**new)
