"""hhmm_jax: batched two-level HHMM failure isolation in JAX.

The public surface is small; everything else lives in its module:

- specification: :class:`Spec`, :func:`paper_spec`, :func:`instantiate_models`
- data: :class:`Plan`, :class:`Action`, :func:`build_batch`, :class:`PlanBatch`, :class:`Traces`
- parameters: :class:`HHMMParams`, :func:`default_params`, :func:`load_params`, :func:`save_params`
- exact inference: :func:`filter_exact`, :func:`smooth_exact`, :func:`viterbi_exact`,
  online :func:`init_filter_state` / :func:`filter_update`
- paper mode: :func:`paper_posterior` (``params, batch``, as the exact functions)
- isolation: :func:`rank_candidates`, :func:`condition_on_action`, :func:`isolation_records`
- sampling: :func:`sample`; state counts (Table 2): :func:`count_states`
"""

from hhmm_jax.batch import Action, Plan, PlanBatch, build_batch, model_names
from hhmm_jax.inference import (FilterResult, SmoothResult, ViterbiResult, filter_exact, filter_update,
                                init_filter_state, smooth_exact, viterbi_exact)
from hhmm_jax.isolation import condition_on_action, isolation_records, rank_candidates
from hhmm_jax.paper import paper_posterior
from hhmm_jax.params import HHMMParams, default_params, load_params, save_params
from hhmm_jax.provenance import package_version as _package_version
from hhmm_jax.sampling import sample
from hhmm_jax.spec import Spec, instantiate_models, paper_spec
from hhmm_jax.state_counts import count_states
from hhmm_jax.traces import Labels, Traces

__version__ = _package_version()

__all__ = ["Action", "Plan", "PlanBatch", "build_batch", "model_names", "FilterResult", "SmoothResult",
           "ViterbiResult", "filter_exact", "filter_update", "init_filter_state", "smooth_exact",
           "viterbi_exact", "HHMMParams", "default_params", "load_params", "save_params", "Spec",
           "instantiate_models", "paper_spec", "Labels", "Traces", "paper_posterior", "rank_candidates",
           "condition_on_action", "isolation_records", "sample", "count_states", "__version__"]
