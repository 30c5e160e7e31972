"""pytest plugin: run the simulator on the :mod:`benchmarks.bench_sim` model variant named by
``$HHMM_MJX_VARIANT`` (see :mod:`benchmarks.healthy_fleet`)::

    HHMM_MJX_VARIANT=iter3 .venv/bin/python -m pytest tests/test_mjx_env.py -p benchmarks.variant_plugin
"""

import os

from benchmarks.bench_sim import _use_variant
from mjx_env import env, world

_use_variant(world, env, world.load_model, os.environ.get("HHMM_MJX_VARIANT", "base"))
