# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The paper's scenarios in the MJX fleet
#
# The three scenarios of Altan & Sariel-Talay are simulated in the MuJoCo MJX fleet, one robot
# each, in one batch (one compilation; on a CPU it takes a minute or two):
#
# - **I**: a vision fault on the beach ball `B`: `pick_up(B)` fails and is retried twice;
# - **II**: the gripper cannot close: picking the pin `A` fails (and, in the companion plan
#   *II-ball*, picking the small ball `B`);
# - **III**: a human removes the pin `A` while the robot approaches it.
#
# For each we plot `P(u = faulty)` of every failure model against the observation step
# (Figure 3 of the paper), once in **paper mode** (Algorithm 1, hand-set CPTs, as the paper did)
# and once in **exact mode** (learned CPTs), and count the joint hidden states with and without
# the relation table (Table 2), beside the paper's figures.
#
# Learned CPTs: if `HHMM_FI_LEARNED` names a parameter file (e.g. a pipeline run's EM result),
# it is used; otherwise a quick EM fit on traces sampled from the generative source's parameters
# is made here (few plans; fewer with `HHMM_FI_NB_SMALL=1`). All files go to a temporary directory.
# JAX's persistent compilation cache (`~/.cache/hhmm-fi/jax`, or `$HHMM_FI_JAX_CACHE`) makes a second
# run skip the fleet rollout's compilation.

# %%
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import jax
from IPython.display import Image, display

from hhmm_jax.spec import paper_spec
from hhmm_jax.params import HHMMParams, default_params, load_params
from hhmm_jax.sampling import sample
from hhmm_jax.state_counts import count_states, format_table
from learning.em import fit_em
from experiments.cli import enable_compilation_cache
from experiments.pipeline import model_truth_params
from experiments.scenarios import SCENARIOS, reproduce_paper, simulate_scenarios

SMALL = os.environ.get("HHMM_FI_NB_SMALL", "0") == "1"
N_LEARN = 64 if SMALL else 384        # sampled plans for the quick EM fit
EM_ITERS = 8 if SMALL else 40
SEED = 0
OUT = Path(tempfile.mkdtemp(prefix="hhmm_scenarios_"))
enable_compilation_cache()
spec = paper_spec()
print(f"small={SMALL}; output dir {OUT}")

# %% [markdown]
# ## Learned CPTs for exact mode

# %%
learned_file = os.environ.get("HHMM_FI_LEARNED")
if learned_file:
    learned, _, provenance = load_params(learned_file, spec)
    print("loaded", learned_file, provenance)
else:
    tr = sample(jax.random.PRNGKey(SEED + 1), spec, model_truth_params(spec), N_LEARN, max_objects=2)
    res = fit_em(default_params(spec), tr.batch, spec, max_iter=EM_ITERS, tol=1e-5, prior=1.0)
    learned = HHMMParams(*(np.asarray(x, np.float64) for x in res.params))
    print(f"EM on {N_LEARN} sampled plans: {int(res.n_iter)} iterations, "
          f"final log-likelihood {float(res.final_log_likelihood):.1f}")

# %% [markdown]
# ## Simulating the scenarios
#
# `simulate_scenarios` runs the four plans (`I`, `II`, `II-ball`, `III`) with the scenario faults
# installed. The first call compiles the fleet rollout.

# %%
t0 = time.perf_counter()
traces = simulate_scenarios(spec, seed=SEED)
print(f"simulated {len(SCENARIOS)} robots in {time.perf_counter() - t0:.1f} s; "
      f"batch shape (B, T, K, M, C) = {traces.batch.shape}")
b = traces.batch
for i, name in enumerate(SCENARIOS):
    n_act = int(np.asarray(b.action_mask[i]).sum())
    acts = [f"{spec.action_types[int(b.action_type[i, k])]}:{'f' if int(b.action_status[i, k]) == 1 else 's'}"
            for k in range(n_act)]
    print(f"{name:8s} steps={int(np.asarray(b.step_mask[i]).sum()):4d}  {' '.join(acts)}")

# %% [markdown]
# ## Figure-3-like plots and Table 2
#
# `reproduce_paper` takes the traces, runs paper mode with the hand-set CPTs and exact filtering
# with the learned ones, writes one plot per scenario and mode, and counts the states.

# %%
summary = reproduce_paper(OUT, spec, learned, seed=SEED, traces=traces)
fmt = lambda d: ", ".join(f"{k}={v:.3f}" for k, v in d.items())
for row in summary["scenarios"]:
    print(f"Scenario {row['scenario']}: {row['description']}")
    print("   actions:", row["actions"])
    print("   final P(u = faulty), paper mode:", fmt(row["final_paper"]))
    print("   final P(u = faulty), exact mode:", fmt(row["final_exact"]))

# %%
for name in SCENARIOS:
    for mode in ("paper", "exact"):
        display(Image(filename=str(OUT / summary["figures"][f"{name}_{mode}"])))

# %% [markdown]
# ### Table 2: joint hidden states with and without the relation table
#
# Scenario II of the paper is one run over both objects, so our two plans `II` and `II-ball` are
# added. Absolute counts depend on the plans' lengths in steps (the simulator's, not the
# paper's robot's); the *gain* from the relation table is what compares.

# %%
cols = ("scenario", "paper_without", "paper_with", "paper_gain", "ours_without", "ours_with", "ours_gain")
print(" ".join(f"{c:>13s}" for c in cols))
for r in summary["table2"]:
    print(" ".join(f"{r[c]:>13.3f}" if isinstance(r[c], float) else f"{str(r[c]):>13s}" for c in cols))
display(Image(filename=str(OUT / "table2.png")))

# %%
counts = count_states(traces.batch, spec)
print(format_table(counts, list(SCENARIOS)))
assert all(r["ours_with"] <= r["ours_without"] for r in summary["table2"])
print("files written:", sorted(p.name for p in OUT.iterdir()))
