"""The fast filter (hhmm_jax.fast) against the exact reference path, on random inputs."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hhmm_jax.batch import build_batch
from hhmm_jax.fast import ALL_OUTPUTS, choose_engine, filter_fast
from hhmm_jax.inference import filter_exact
from hhmm_jax.spec import paper_spec
from tests.helpers import INTERPRET, many_actions_case, random_params, random_plan, stand_in_h100

SPEC = paper_spec()
SHAPE = (8, 32, 8, 8)
FIELDS = ("p_up", "p_low", "p_up_action_end", "log_likelihood", "model_log_likelihood")


def _case(seed, n=6, zeros=False, missing=0.1):
    rng = np.random.default_rng(seed)
    params = random_params(rng, SPEC, concentration=0.7, structural_zeros=zeros)
    plans = [random_plan(rng, SPEC, max_objects=3, max_actions=8, max_len=4, missing=missing) for _ in range(n)]
    return params, build_batch(plans, SPEC, shape=SHAPE)


def _assert_close(got, ref, fields=FIELDS, atol=2e-6):
    for k in fields:
        a, b = np.asarray(getattr(got, k), np.float64), np.asarray(getattr(ref, k), np.float64)
        assert a.shape == b.shape, k
        np.testing.assert_array_equal(np.isinf(a), np.isinf(b), err_msg=k)
        fin = np.isfinite(b)
        scale = np.maximum(1.0, np.abs(b[fin]))
        np.testing.assert_array_less(np.abs(a[fin] - b[fin]) / scale, atol, err_msg=k)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), zeros=st.booleans(), n=st.integers(1, 8))
def test_scan_matches_exact(seed, zeros, n):
    params, batch = _case(seed, n, zeros)
    ref = filter_exact(params, batch)
    _assert_close(filter_fast(params, batch, engine="xla"), ref)


@pytest.mark.parametrize("kw", [dict(unroll=4), dict(masks="given")])
def test_scan_options(kw):
    params, batch = _case(1, zeros=True)
    _assert_close(filter_fast(params, batch, engine="xla", **kw), filter_exact(params, batch))


@pytest.mark.parametrize("block_plans", [4, 16])
def test_pallas_kernel_interpret(block_plans):
    # the Pallas kernel's body in interpret mode on the CPU (block 16 > B exercises masking of the last block)
    for seed in (2, 3):
        params, batch = _case(seed, n=7, zeros=seed == 3)
        got = filter_fast(params, batch, engine="pallas", interpret=INTERPRET, block_plans=block_plans)
        _assert_close(got, filter_exact(params, batch))


def test_reduced_outputs_and_bf16():
    params, batch = _case(4)
    ref = filter_exact(params, batch)
    for kw in (dict(engine="xla"), dict(engine="pallas", interpret=INTERPRET, block_plans=4)):
        got = filter_fast(params, batch, outputs=("p_up_action_end",), **kw)
        assert got.p_up is None and got.p_low is None and got.log_likelihood is None
        _assert_close(got, ref, ("p_up_action_end",))
    for kw in (dict(engine="xla"), dict(engine="pallas", interpret=INTERPRET)):
        got = filter_fast(params, batch, outputs=("p_up",), out_dtype=jnp.bfloat16, **kw)
        assert got.p_up.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.asarray(got.p_up, np.float32), np.asarray(ref.p_up), atol=4e-3)


def test_fallbacks():
    params, batch = _case(5)
    assert choose_engine(params, batch, "auto")[0] == "xla"          # no GPU here
    assert choose_engine(params, batch, "pallas")[0] == "xla"
    assert choose_engine(params, batch, "auto", dtype=jnp.float64)[0] == "exact"
    got = filter_fast(params, batch, dtype=jnp.float64)
    ref = filter_exact(params, batch, dtype=jnp.float64)
    for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(got, k)), np.asarray(getattr(ref, k)))
    with pytest.raises(ValueError, match="outputs"):
        filter_fast(params, batch, outputs=("nope",))
    assert set(ALL_OUTPUTS) <= set(FIELDS)


def test_many_actions_fall_back_or_use_given_masks():
    params, _, batch = many_actions_case(SPEC)
    assert choose_engine(params, batch)[0] == "exact"
    ref = filter_exact(params, batch)
    _assert_close(filter_fast(params, batch), ref)
    _assert_close(filter_fast(params, batch, masks="given"), ref)


def test_scan_chunks_of_plans():
    from hhmm_jax.batch import take_plans
    params, batch = _case(7, n=8)
    big = take_plans(batch, np.arange(128) % 8)
    ref = filter_exact(params, big)
    for chunk in (64, 100):      # 100 -> the largest divisor of 128 below it, 64
        _assert_close(filter_fast(params, big, engine="xla", chunk_plans=chunk), ref)


def test_pallas_kernel_lowers_to_triton(monkeypatch):
    # No GPU here: lower the kernel for CUDA with a stand-in H100 (compute capability 9.0), which
    # runs the Pallas -> Triton IR lowering (unsupported ops, non-power-of-two shapes fail here).
    # PTX compilation and running need the GPU (benchmarks/bench_inference.py).
    from hhmm_jax.fast import filter_jitted
    stand_in_h100(monkeypatch)
    params, batch = _case(8)
    params = type(params)(*(np.asarray(x, np.float32) for x in params))
    for outputs, od, prefetch, unroll, rcp in ((("p_up",), jnp.bfloat16, False, 1, False),
                                               (ALL_OUTPUTS, jnp.float32, False, 3, True),
                                               (("p_up_action_end",), jnp.float32, True, 2, True)):
        low = filter_jitted.trace(params, batch, "pallas", outputs, jnp.dtype(od), unroll, "derive", 16, 4, False, 0,
                          prefetch, rcp)
        text = low.lower(lowering_platforms=("cuda",)).as_text()
        assert "triton" in text.lower()


@pytest.mark.parametrize("loop", [dict(prefetch=True), dict(unroll=1), dict(unroll=3), dict(unroll=3, prefetch=True)])
@pytest.mark.parametrize("block_plans", [4, 16])
def test_pallas_loop_shape_gives_the_same_results(block_plans, loop):
    # prefetching step t+1's inputs during step t, or one or several steps a loop iteration against the
    # default (PALLAS_UNROLL; 3 does not divide T = 32: a remainder loop), changes when work happens,
    # not the arithmetic
    for seed in (2, 3):
        params, batch = _case(seed, n=7, zeros=seed == 3)
        kw = dict(engine="pallas", interpret=INTERPRET, block_plans=block_plans)
        ref = filter_fast(params, batch, **kw)
        for outputs in (ALL_OUTPUTS, ("p_up_action_end",)):
            got = filter_fast(params, batch, outputs=outputs, **loop, **kw)
            for name in outputs:
                np.testing.assert_array_equal(np.asarray(getattr(got, name)), np.asarray(getattr(ref, name)),
                                              err_msg=name)
        _assert_close(got, filter_exact(params, batch), ("p_up_action_end",))


def test_pallas_action_ending_on_the_last_step():
    # the per-action output of an action ending at step T - 1 is stored after the kernel's time loop
    rng = np.random.default_rng(12)
    params = random_params(rng, SPEC, concentration=0.7)
    plans = [random_plan(rng, SPEC, max_objects=2, max_actions=6, max_len=4) for _ in range(4)]
    T = max(p.n_steps for p in plans)
    batch = build_batch(plans, SPEC, shape=(4, T, 8, 8))
    assert (np.asarray(batch.step_action)[:, -1] >= 0).any()
    ref = filter_exact(params, batch)
    for unroll in (1, 2):
        got = filter_fast(params, batch, engine="pallas", interpret=INTERPRET, block_plans=4, unroll=unroll,
                          outputs=("p_up_action_end",))
        _assert_close(got, ref, ("p_up_action_end",))


def test_pallas_pads_a_partial_last_block():
    # B = 6 with blocks of 4: the kernel runs on 8 padded plans and the outputs are sliced back
    from hhmm_jax.batch import take_plans
    params, batch = _case(9, n=8)
    part = take_plans(batch, np.arange(6))
    got = filter_fast(params, part, engine="pallas", interpret=INTERPRET, block_plans=4)
    _assert_close(got, filter_exact(params, part))
    assert got.p_up.shape[0] == 6


def test_default_unroll_depends_on_the_engine(monkeypatch):
    # unroll=None: the kernel's PALLAS_UNROLL steps an iteration, the scan's 1; an explicit value is kept
    from hhmm_jax import fast
    seen = []
    monkeypatch.setattr(fast, "filter_jitted", lambda *a: seen.append((a[2], a[5])))
    params, batch = _case(1, n=2)
    for kw in (dict(engine="pallas", interpret=INTERPRET), dict(engine="xla"),
               dict(engine="pallas", interpret=INTERPRET, unroll=2)):
        fast.filter_fast(params, batch, **kw)
    assert seen == [("pallas", fast.PALLAS_UNROLL), ("xla", 1), ("pallas", 2)]


def test_unroll_must_be_positive():
    params, batch = _case(1, n=2)
    with pytest.raises(ValueError, match="unroll"):
        filter_fast(params, batch, engine="xla", unroll=0)


def test_benchmark_variant_names():
    # benchmarks/bench_inference.py reads Pallas filter options from the variant's name
    from benchmarks.bench_inference import pallas_variant, variant
    assert pallas_variant("pallas_end_bb32_pf_u2") == ("fast", dict(
        engine="pallas", outputs=("p_up_action_end",), block_plans=32, prefetch=True, unroll=2))
    assert pallas_variant("pallas_end_u2_rcp")[1] == dict(engine="pallas", outputs=("p_up_action_end",), unroll=2,
                                                         fast_reciprocal=True)
    assert pallas_variant("pallas_bb16_w2")[1] == dict(engine="pallas", block_plans=16, num_warps=2)
    assert pallas_variant("pallas_u1_div")[1] == dict(engine="pallas", unroll=1, fast_reciprocal=False)
    assert pallas_variant("pallas_bf16")[1]["out_dtype"] == jnp.bfloat16
    for bad in ("pallas_u", "pallas_fast", "pallas_bbx", "scan_pf", "pallas__end"):
        assert pallas_variant(bad) is None, bad
    assert variant("viterbi_pallas")[0] == "viterbi" and variant("nonsense") is None


def test_kernel_sass_counts_the_longest_loop():
    # benchmarks/kernel_sass.py's loop finder on a hand-made SASS listing: the time loop is the longest
    # backward branch (0x20..0x50: 4 instructions), not the short inner one or the forward branch
    from benchmarks.kernel_sass import loop_instructions
    sass = "\n".join(f"        /*{a:04x}*/                   {op} ;" for a, op in [
        (0x00, "MOV R1, R2"), (0x10, "BRA 0x60"), (0x20, "FMUL R3, R1, R2"), (0x30, "@P0 BRA 0x30"),
        (0x40, "FADD R3, R3, R1"), (0x50, "@P1 BRA 0x20"), (0x60, "EXIT")])
    assert loop_instructions(sass) == 4
    with pytest.raises(RuntimeError, match="no loop"):
        loop_instructions("        /*0000*/                   EXIT ;")


def test_old_engine_spellings_name_the_new_ones():
    # issue 15: one vocabulary, engine="auto" | "xla" | "pallas" and interpret=bool
    from hhmm_jax.fast_viterbi import viterbi_fast
    params, batch = _case(1, n=2)
    cases = [(filter_fast, dict(method="scan"), TypeError, "filter_fast: method='scan' is now engine='xla'"),
             (viterbi_fast, dict(method="exact"), TypeError,
              "viterbi_fast: method='exact' is now filter_exact / viterbi_exact"),
             (filter_fast, dict(method="pallas"), TypeError, "method='pallas' is now engine='pallas'"),
             (filter_fast, dict(engine="scan"), ValueError, "engine='scan' is now engine='xla'"),
             (viterbi_fast, dict(engine="pallas_interpret"), ValueError,
              "engine='pallas_interpret' is now engine='pallas', interpret=True"),
             (filter_fast, dict(engine="exact"), ValueError, "engine='exact' is now filter_exact / viterbi_exact"),
             (filter_fast, dict(interpret=1), ValueError, "interpret: expected True or False, got 1")]
    for fn, kw, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            fn(params, batch, **kw)
