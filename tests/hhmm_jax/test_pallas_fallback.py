"""Issue 18: when the Pallas kernel is unavailable (its lowering missing or failing), the automatically chosen
engine falls back to the XLA scan with a one-line warning and the same results; an explicit "pallas" raises."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

from hhmm_jax import fast, fast_viterbi
from hhmm_jax.params import default_params
from hhmm_jax.sampling import reference_spec, reference_workload

SPEC = reference_spec()
PARAMS = default_params(SPEC)
BATCH = reference_workload(jax.random.PRNGKey(0), 8, T=32, K=4, M=8, params=PARAMS)


@pytest.fixture
def no_pallas(monkeypatch):
    """A machine where 'auto' picks the kernel (as on a GPU) but the kernel cannot be built."""
    def broken(*a, **kw):
        raise NotImplementedError("Triton lowering removed from this JAX")
    for module in (fast, fast_viterbi):
        real = module.choose_engine
        monkeypatch.setattr(module, "choose_engine", lambda params, batch, engine="auto", *a, _real=real, **kw:
                            ("pallas", "GPU") if engine == "auto" else _real(params, batch, engine, *a, **kw))
    monkeypatch.setattr(fast, "_pallas_impl", broken)
    monkeypatch.setattr(fast_viterbi, "_pallas_impl", broken)
    fast.filter_jitted.clear_cache()
    fast_viterbi._fast_viterbi.clear_cache()
    yield
    fast.filter_jitted.clear_cache()
    fast_viterbi._fast_viterbi.clear_cache()


def test_filter_fast_falls_back_to_the_scan_with_one_warning(no_pallas):
    with pytest.warns(RuntimeWarning, match="filter_fast: the Pallas kernel is unavailable here") as got:
        res = fast.filter_fast(PARAMS, BATCH)
    assert len(got) == 1 and "\n" not in str(got[0].message)
    ref = fast.filter_fast(PARAMS, BATCH, engine="xla")
    np.testing.assert_array_equal(np.asarray(res.p_up), np.asarray(ref.p_up))
    np.testing.assert_array_equal(np.asarray(res.p_up_action_end), np.asarray(ref.p_up_action_end))


def test_viterbi_fast_falls_back_to_the_scan_with_one_warning(no_pallas):
    with pytest.warns(RuntimeWarning, match="viterbi_fast: the Pallas kernel is unavailable here"):
        res = fast_viterbi.viterbi_fast(PARAMS, BATCH)
    ref = fast_viterbi.viterbi_fast(PARAMS, BATCH, engine="xla")
    np.testing.assert_array_equal(np.asarray(res.u), np.asarray(ref.u))
    np.testing.assert_array_equal(np.asarray(res.log_prob), np.asarray(ref.log_prob))


def test_an_explicit_pallas_request_still_raises(no_pallas):
    with warnings.catch_warnings():
        warnings.simplefilter("error")                       # no silent fallback either
        with pytest.raises(NotImplementedError, match="Triton lowering removed"):
            fast.with_scan_fallback("filter_fast", "pallas", "pallas", lambda engine: fast._pallas_impl())
