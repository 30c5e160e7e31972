"""pytest plugin: run the simulator's tests on the physics variant named by ``$HHMM_MJX_VARIANT``
(:data:`mjx_env.world.MODEL_VARIANTS`, see :mod:`benchmarks.healthy_fleet`)::

    HHMM_MJX_VARIANT=iter3 .venv/bin/python -m pytest tests/mjx_env/test_mjx_env.py -p benchmarks.variant_plugin

It makes ``variant`` default to that variant in every ``SimConfig`` built
after it loads (a subclass replaces ``mjx_env.env.SimConfig``); code that
names a variant explicitly, and C MuJoCo's own model in
``test_mjx_matches_c_mujoco``, are unaffected.
"""

import dataclasses
import os

from mjx_env import env, world

VARIANT = os.environ.get("HHMM_MJX_VARIANT", "base")
world.check_variant(VARIANT, "$HHMM_MJX_VARIANT")


@dataclasses.dataclass(frozen=True)
class VariantSimConfig(env.SimConfig):
    """``SimConfig`` whose ``variant`` defaults to ``$HHMM_MJX_VARIANT``."""

    variant: str = VARIANT


env.SimConfig = VariantSimConfig
