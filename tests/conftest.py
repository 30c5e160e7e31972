"""Test-suite set-up: JAX on the CPU, a persistent compilation cache, float64 available."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")

import jax  # noqa: E402

_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "jax"
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# float64 is opt-in per call (dtype=jnp.float64); enabling x64 makes it possible.
jax.config.update("jax_enable_x64", True)
