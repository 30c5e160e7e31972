"""The Mosaic GPU filter kernel (hhmm_jax.fast_mosaic) against filter_exact (float64) and the scan engine.

Off the GPU the kernel runs in Mosaic GPU interpret mode (tests.helpers.INTERPRET); on a GPU
(``JAX_PLATFORMS=cuda pytest tests/hhmm_jax/test_fast_mosaic.py``) the same tests run the compiled kernel.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from hhmm_jax.batch import build_batch
from hhmm_jax.fast import ALL_OUTPUTS, filter_fast
from hhmm_jax.fast_mosaic import _mosaic, filter_mosaic, mosaic_applicable, mosaic_block
from hhmm_jax.inference import filter_exact
from hhmm_jax.spec import paper_spec
from tests.helpers import INTERPRET, many_actions_case, random_params, random_plan, without_low_similarity
from tests.hhmm_jax.test_fast import _assert_close

SPEC = paper_spec()


def _case(seed, n=19, shape=(19, 32, 8, 8), zeros=False, max_len=4, max_objects=3):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC, concentration=0.7, structural_zeros=zeros)
    plans = [random_plan(rng, SPEC, max_objects=max_objects, max_actions=8, max_len=max_len) for _ in range(n)]
    return params, build_batch(plans, SPEC, shape=shape)


def test_block_fills_warpgroups():
    assert mosaic_block(16, 8) == 16 and mosaic_block(1, 8) == 16 and mosaic_block(17, 8) == 32
    assert mosaic_block(16, 4) == 32 and mosaic_block(16, 6) == 64 and mosaic_block(3, 128) == 3


@pytest.mark.parametrize("seed,zeros", [(2, False), (3, True)])
def test_matches_exact_and_scan(seed, zeros):
    # 19 plans in blocks of 16: the second block is partly padding (pad_to_blocks), two channels per model
    params, batch = _case(seed, zeros=zeros)
    got = filter_mosaic(params, batch, interpret=INTERPRET)
    _assert_close(got, filter_exact(params, batch))
    _assert_close(got, filter_fast(params, batch, engine="xla"), atol=1e-6)


def test_long_plan_odd_unroll_and_four_models():
    # plans of up to 64 steps, 3 steps a loop iteration (21 iterations and a tail of 1); M = 4: 32 plans a block
    params, batch = _case(4, n=5, shape=(5, 64, 8, 4), max_len=8, max_objects=1)
    assert int(np.max(np.sum(np.asarray(batch.step_action) >= 0, axis=1))) > 8
    _assert_close(filter_mosaic(params, batch, unroll=3, interpret=INTERPRET), filter_exact(params, batch))


def test_reduced_outputs_and_bf16():
    params, batch = _case(5)
    ref = filter_exact(params, batch)
    got = filter_mosaic(params, batch, outputs=("p_up_action_end",), interpret=INTERPRET)
    assert got.p_up is None and got.p_low is None and got.log_likelihood is None
    _assert_close(got, ref, ("p_up_action_end",))
    got = filter_mosaic(params, batch, outputs=("p_up", "log_likelihood"), out_dtype=jnp.bfloat16,
                        interpret=INTERPRET)
    assert got.p_up.dtype == jnp.bfloat16 and got.p_low is None and got.log_likelihood.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got.p_up, np.float32), np.asarray(ref.p_up), atol=4e-3)
    _assert_close(got, ref, ("log_likelihood", "model_log_likelihood"))


def test_impossible_evidence_gives_minus_inf_not_nan():
    rng = np.random.default_rng(7)
    params = without_low_similarity(random_params(rng, SPEC))
    plans = [random_plan(rng, SPEC, max_objects=2, max_actions=6, max_len=4, missing=0.0) for _ in range(6)]
    batch = build_batch(plans, SPEC, shape=(19, 32, 8, 8))
    ref = filter_exact(params, batch)
    assert np.isneginf(np.asarray(ref.log_likelihood)).any()
    _assert_close(filter_mosaic(params, batch, interpret=INTERPRET), ref)


def test_bad_arguments_are_named():
    params, batch = _case(8)
    for kw, field in ((dict(outputs=("nope",)), "outputs"), (dict(out_dtype=jnp.float16), "out_dtype"),
                      (dict(unroll=0), "unroll"), (dict(block_plans=0), "block_plans")):
        with pytest.raises(ValueError, match=field):
            filter_mosaic(params, batch, interpret=True, **kw)
    params, _, many = many_actions_case(SPEC)
    with pytest.raises(ValueError, match="K=64"):
        filter_mosaic(params, many, interpret=True)


@pytest.mark.skipif(not INTERPRET, reason="the compiled kernel runs on this GPU")
def test_compiled_kernel_off_hopper_is_a_clear_error():
    ok, why = mosaic_applicable()
    assert not ok and "not a GPU" in why
    params, batch = _case(9)
    with pytest.raises(RuntimeError, match="filter_mosaic: .*interpret=True.*filter_fast"):
        filter_mosaic(params, batch)


def test_only_hopper_or_newer_gpus_run_the_compiled_kernel():
    from types import SimpleNamespace as Dev
    assert mosaic_applicable(Dev(platform="gpu", compute_capability="9.0", device_kind="NVIDIA H100 80GB HBM3"))[0]
    ok, why = mosaic_applicable(Dev(platform="gpu", compute_capability="8.0", device_kind="NVIDIA A100"))
    assert not ok and "8.0" in why and "Hopper" in why
    ok, why = mosaic_applicable(Dev(platform="gpu", compute_capability=None, device_kind="AMD MI300X"))
    assert not ok and "sm_90" in why


def test_kernel_lowers_to_mosaic_gpu():
    # No GPU needed: lower the compiled (not interpreted) kernel for CUDA, which runs Pallas' Mosaic GPU
    # lowering (unsupported primitives and register-layout mismatches fail here). PTX compilation and
    # running need the GPU (tools/gpu_session.sh mosaic).
    params, batch = _case(10, n=3)
    params = type(params)(*(np.asarray(x, np.float32) for x in params))
    for outputs, od, unroll, rcp in ((ALL_OUTPUTS, jnp.float32, 4, True), (("p_up",), jnp.bfloat16, 3, False),
                                     (("p_up_action_end",), jnp.float32, 1, True)):
        low = _mosaic.trace(params, batch, outputs, jnp.dtype(od), 16, unroll, False, rcp)
        text = low.lower(lowering_platforms=("cuda",)).as_text()
        assert "mosaic_gpu" in text and ("rcp.approx.ftz.f32" in text) == rcp


def test_benchmark_mosaic_variant_names():
    # benchmarks/bench_inference.py times the Mosaic kernel beside the Triton one under pallas_mosaic* names
    from benchmarks.bench_inference import pallas_variant
    assert pallas_variant("pallas_mosaic") == ("mosaic", {})
    assert pallas_variant("pallas_mosaic_end_bb32_u2") == ("mosaic", dict(outputs=("p_up_action_end",),
                                                                          block_plans=32, unroll=2))
    assert pallas_variant("pallas_mosaic_bf16")[1] == dict(out_dtype=jnp.bfloat16)
    assert pallas_variant("pallas_mosaic_div")[1] == dict(fast_reciprocal=False)
    for bad in ("pallas_mosaic_w8", "pallas_mosaic_pf", "pallas_mosaic_x"):
        assert pallas_variant(bad) is None, bad
    assert pallas_variant("pallas_end") == ("fast", dict(engine="pallas", outputs=("p_up_action_end",)))
