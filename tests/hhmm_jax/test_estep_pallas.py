"""The Pallas E-step kernel (hhmm_jax.estep_pallas, interpret mode on the CPU) against the XLA E-step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hhmm_jax.batch import build_batch
from hhmm_jax.params import HHMMParams
from hhmm_jax.spec import paper_spec
from hhmm_jax.estep import choose_engine, e_step
from hhmm_jax.estep_pallas import e_step_pallas
from learning.em import expected_counts, fit_em
from tests.helpers import INTERPRET, random_params, random_plan, stand_in_h100

SPEC = paper_spec()
G = len(SPEC.groups)


def _case(seed, n=7, zeros=False):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC, concentration=0.7, structural_zeros=zeros)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=8, max_len=4, missing=0.1) for _ in range(n)]
    return params, build_batch(plans, SPEC, shape=(8, 32, 8, 8))


def _as(params, dtype):
    return HHMMParams(*(jnp.asarray(x, dtype) for x in params))


def _assert_counts_close(got, ref, atol=2e-5):
    for name, a, b in zip(ref._fields, got, ref):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        assert a.shape == b.shape, name
        assert np.all(np.isfinite(a)), name
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=atol, err_msg=name)


@pytest.mark.parametrize("seed,zeros,kw", [(0, False, dict(block_plans=4)), (1, True, dict(block_plans=16)),
                                           (2, False, dict(block_plans=2, chunk_plans=3)),
                                           (5, True, dict(block_plans=4, unroll=3, fast_reciprocal=True)),
                                           (6, False, dict(block_plans=4, unroll=2, fast_reciprocal=True))])
def test_kernel_matches_xla_e_step(seed, zeros, kw):
    # block 16 > B masks the last block; chunk_plans=3 pads 7 plans to 9 with empty ones
    params, batch = _case(seed, zeros=zeros)
    ref, ll_ref = e_step(_as(params, jnp.float64), batch, None, G, jnp.float64)
    got, ll = e_step_pallas(_as(params, jnp.float32), batch, G, interpret=INTERPRET, **kw)
    _assert_counts_close(got, ref)
    np.testing.assert_allclose(float(ll), float(ll_ref), rtol=1e-6)


def test_loop_shape_gives_the_same_counts():
    # several steps a loop iteration (3 does not divide T: a remainder loop) changes when work happens,
    # not the arithmetic; the one-reciprocal backward step is checked against float64 above. In interpret
    # mode XLA's CPU code for exp may differ by an ulp between the main and the remainder loop (vector
    # widths), so counts agree to float32 rounding rather than to the bit.
    params, batch = _case(7, zeros=True)
    p32 = _as(params, jnp.float32)
    for fast in (False, True):
        ref, ll_ref = e_step_pallas(p32, batch, G, interpret=INTERPRET, block_plans=4, fast_reciprocal=fast)
        got, ll = e_step_pallas(p32, batch, G, interpret=INTERPRET, block_plans=4, fast_reciprocal=fast, unroll=3)
        for name, a, b in zip(ref._fields, got, ref):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=3e-7, atol=0, err_msg=name)
        np.testing.assert_allclose(float(ll), float(ll_ref), rtol=3e-7)
    with pytest.raises(ValueError, match="unroll"):
        e_step_pallas(p32, batch, G, interpret=INTERPRET, unroll=0)


@pytest.mark.parametrize("fast_reciprocal", [False, True])
def test_impossible_models_give_no_counts_and_no_nan(fast_reciprocal):
    params, batch = _case(3)
    # symbol 0 of channel 0 impossible for group 0 in both states
    em = np.asarray(params.emission).copy()
    em[0, 0, :, 0] = 0.0
    em[0, 0] /= em[0, 0].sum(-1, keepdims=True)
    params = params._replace(emission=em)
    sym = np.asarray(batch.symbols).copy()
    hit = (np.asarray(batch.model_group) == 0)[:, None, :] & np.asarray(batch.active)
    assert hit.any()
    sym[..., 0] = np.where(hit, 0, sym[..., 0])
    batch = batch._replace(symbols=sym)
    ref, ll_ref = e_step(_as(params, jnp.float64), batch, None, G, jnp.float64)
    got, ll = e_step_pallas(_as(params, jnp.float32), batch, G, interpret=INTERPRET, block_plans=4,
                            fast_reciprocal=fast_reciprocal)
    assert float(ll) == float(ll_ref) == -np.inf
    _assert_counts_close(got, ref)


def test_em_with_the_kernel_matches_xla_em():
    params, batch = _case(4, zeros=True)
    from hhmm_jax.sampling import sample_traces
    batch = sample_traces(jax.random.key(4), SPEC, params, batch).batch
    batch = type(batch)(*(np.asarray(x) for x in batch))
    init = random_params(np.random.default_rng(40), SPEC, concentration=2.0)
    kw = dict(tol=0.0, max_iter=3, reorder=False, dtype=jnp.float32)
    a = fit_em(init, batch, SPEC, engine="xla", **kw)
    b = fit_em(init, batch, SPEC, engine="pallas", interpret=INTERPRET, **kw)
    np.testing.assert_allclose(np.asarray(b.log_likelihood), np.asarray(a.log_likelihood), rtol=2e-6)
    np.testing.assert_allclose(float(b.final_log_likelihood), float(a.final_log_likelihood), rtol=2e-6)
    for name, x, y in zip(a.params._fields, b.params, a.params):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=5e-5, err_msg=name)
    counts, ll = expected_counts(init, batch, SPEC, dtype=jnp.float32, engine="pallas", interpret=INTERPRET)
    ref, ll_ref = expected_counts(init, batch, SPEC, dtype=jnp.float64, engine="xla")
    _assert_counts_close(counts, ref)


def test_engine_choice():
    params, batch = _case(5)
    on_gpu = not INTERPRET
    assert choose_engine(batch, None, jnp.float32, "auto")[0] == ("pallas" if on_gpu else "xla")
    assert choose_engine(batch, None, jnp.float32, "pallas", interpret=True)[0] == "pallas"
    if not on_gpu:
        with pytest.raises(ValueError, match="engine='pallas' does not apply"):
            choose_engine(batch, None, jnp.float32, "pallas")
    with pytest.raises(ValueError, match="dtype float64"):
        choose_engine(batch, None, jnp.float64, "pallas", interpret=True)
    with pytest.raises(ValueError, match="engine: 'nope'"):
        choose_engine(batch, None, jnp.float32, "nope")
    # the old spellings name the new ones
    with pytest.raises(ValueError, match="engine='pallas_interpret' is now engine='pallas', interpret=True"):
        choose_engine(batch, None, jnp.float32, "pallas_interpret")
    with pytest.raises(ValueError, match="engine='pallas_interpret' is now engine='pallas', interpret=True"):
        fit_em(params, batch, SPEC, engine="pallas_interpret", max_iter=1)
    with pytest.raises(ValueError, match="interpret: expected True or False"):
        expected_counts(params, batch, SPEC, engine="pallas", interpret="yes")
    from hhmm_jax.traces import Labels
    B, T, K, M, C = batch.shape
    labels = Labels(np.full((B, T, M), -1, np.int8), np.full((B, T, M), -1, np.int8), np.full((B, K, M), -1, np.int8))
    engine, why = choose_engine(batch, labels, jnp.float32, "auto")
    assert engine == "xla" and "labels" in why


def test_kernel_lowers_to_triton(monkeypatch):
    # as tests/hhmm_jax/test_fast.py: lower for CUDA with a stand-in H100, which runs the Pallas -> Triton lowering
    stand_in_h100(monkeypatch)
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import reference_spec, reference_workload
    params, batch = _case(6)                                       # two channels, chunked
    ref_batch = reference_workload(jax.random.key(0), 8, T=32, K=8, M=8)     # one channel (the benchmark's)
    for (p, b, g), kw in (((params, batch, G), {}),
                          ((default_params(reference_spec()), ref_batch, len(reference_spec().groups)), {}),
                          ((params, batch, G), dict(unroll=3, fast_reciprocal=True))):   # inline rcp.approx
        fn = jax.jit(lambda p, b, g=g, kw=kw: e_step_pallas(p, b, g, chunk_plans=4, **kw))
        text = fn.trace(_as(p, jnp.float32), b).lower(lowering_platforms=("cuda",)).as_text()
        assert "triton" in text.lower()


def test_kernel_pads_a_partial_last_block():
    from hhmm_jax.batch import take_plans
    params, batch = _case(7)
    part = take_plans(batch, np.arange(6))
    ref, ll_ref = e_step(_as(params, jnp.float64), part, None, G, jnp.float64)
    got, ll = e_step_pallas(_as(params, jnp.float32), part, G, interpret=INTERPRET, block_plans=4)
    _assert_counts_close(got, ref)
    np.testing.assert_allclose(float(ll), float(ll_ref), rtol=1e-6)


def test_kernel_on_long_plans_of_the_benchmark_workload():
    # T = 256, K = 16, M = 8, one channel: float32 counts stay within ~1e-6 relative of float64
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import reference_spec, reference_workload
    spec = reference_spec()
    g = len(spec.groups)
    params = default_params(spec)
    batch = reference_workload(jax.random.key(3), 4, T=256, K=16, M=8)
    ref, ll_ref = e_step(_as(params, jnp.float64), batch, None, g, jnp.float64)
    got, ll = e_step_pallas(_as(params, jnp.float32), batch, g, interpret=INTERPRET, block_plans=4)
    for name, a, b in zip(ref._fields, got, ref):
        a, b = np.asarray(a, np.float64), np.asarray(b)
        np.testing.assert_array_less(np.abs(a - b) / np.maximum(1.0, np.abs(b)), 1e-5, err_msg=name)
    np.testing.assert_allclose(float(ll), float(ll_ref), rtol=1e-6)


def test_auto_falls_back_to_xla_with_a_warning_if_the_kernel_fails(monkeypatch):
    import learning.em as em
    params, batch = _case(8)
    real_choose = em.choose_engine
    monkeypatch.setattr(em, "choose_engine", lambda b, l, d, engine="auto", interpret=False: (
        ("pallas", "stand-in GPU") if engine == "auto" else real_choose(b, l, d, engine, interpret)))

    def broken(*a, **k):
        raise RuntimeError("stand-in Triton compile failure")

    monkeypatch.setattr(em, "e_step_pallas", broken)
    kw = dict(tol=0.0, max_iter=2, reorder=False, dtype=jnp.float32)
    with pytest.warns(RuntimeWarning, match="stand-in Triton compile failure"):
        got = fit_em(params, batch, SPEC, engine="auto", interpret=True, **kw)
    ref = fit_em(params, batch, SPEC, engine="xla", **kw)
    np.testing.assert_array_equal(np.asarray(got.log_likelihood), np.asarray(ref.log_likelihood))
    with pytest.raises(RuntimeError, match="stand-in"):          # asked for explicitly: no fallback
        fit_em(params, batch, SPEC, engine="pallas", interpret=True, **kw)


def test_the_engine_imports_nothing_from_the_estimators():
    # issue 15: the E-steps live in hhmm_jax, which imports nothing from learning, experiments or mjx_env
    import os
    import pkgutil
    import subprocess
    import sys

    import hhmm_jax
    mods = [f"hhmm_jax.{m.name}" for m in pkgutil.iter_modules(hhmm_jax.__path__)]
    code = (f"import sys\nfor m in {mods!r}: __import__(m)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('learning', 'experiments', 'mjx_env'))\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, env={"JAX_PLATFORMS": "cpu", **os.environ})
