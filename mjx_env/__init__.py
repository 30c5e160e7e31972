"""mjx_env: a simulated robot fleet (MuJoCo MJX) executing plans under fault injection.

Modules: :mod:`world` (MJCF, model), :mod:`plans` (plans, validation, scenarios),
:mod:`faults` (fault injection + ground truth), :mod:`sensors` (readings -> symbols),
:mod:`channels` (the channel table shared by the environment and the fleet),
:mod:`controller` (state machine + observer), :mod:`env` (reset/step/rollout),
:mod:`fleet` (chunked, resumable runs -> ``hhmm_jax.traces.Traces``).
"""

from mjx_env.env import SimConfig, rollout
from mjx_env.faults import FaultRates, Faults, no_faults, sample_faults, scenario_faults, set_fault
from mjx_env.fleet import simulate, simulate_fleet
from mjx_env.plans import SimPlan, random_plans, scenario_plan

__all__ = ["SimConfig", "rollout", "FaultRates", "Faults", "no_faults", "sample_faults", "scenario_faults",
           "set_fault", "simulate", "simulate_fleet", "SimPlan", "random_plans", "scenario_plan"]
