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
# # Learning the CPTs
#
# We pick "true" parameters, draw labelled traces from the exact generative model
# (`hhmm_jax.sampling.sample`), and learn the CPTs back in two ways:
#
# 1. **supervised counting** (`learning.counting.fit_supervised`): the hidden `u`, `z` are known;
# 2. **EM** (`learning.em.fit_em`) on the symbols alone, started from the hand-set parameters
#    (`default_params`), with its log-likelihood history.
#
# Then we compare each learned CPT with the truth and save the EM result with its provenance in
# the engine's parameter file format (to a temporary directory), and load it back.
#
# `HHMM_FI_NB_SMALL=1` (the tests) uses few plans and iterations. JAX's persistent compilation
# cache (`~/.cache/hhmm-fi/jax`, or `$HHMM_FI_JAX_CACHE`) makes a second run start faster.

# %%
# %matplotlib inline
import os
import tempfile
from pathlib import Path

import numpy as np
import jax
import matplotlib.pyplot as plt

from hhmm_jax.spec import paper_spec
from hhmm_jax.params import CPT_FIELDS, HHMMParams, default_params, validate_params
from hhmm_jax.sampling import sample
from hhmm_jax.inference import filter_exact
from learning.counting import fit_supervised
from learning.em import fit_em
from learning.stats import structure_mask
from learning.io import save_learned, load_learned
from experiments.cli import enable_compilation_cache

SMALL = os.environ.get("HHMM_FI_NB_SMALL", "0") == "1"
N_PLANS = 96 if SMALL else 768
EM_ITERS = 12 if SMALL else 60
SEED = 0
OUT = Path(tempfile.mkdtemp(prefix="hhmm_learning_"))
np.set_printoptions(precision=3, suppress=True)
enable_compilation_cache()
print(f"small={SMALL}: {N_PLANS} plans, at most {EM_ITERS} EM iterations; output dir {OUT}")

# %% [markdown]
# ## True parameters
#
# The truth differs from the hand-set start: sharper symptoms (faulty steps put more mass on the
# worst symbol), stickier lower level and more frequent faults, so that learning has something to
# find. Structural zeros (symbols a channel lacks) are kept.

# %%
spec = paper_spec()
hand = default_params(spec)
G = len(spec.groups)

em = np.array(hand.emission)
worst = np.zeros_like(em[:, :, 1])
for g in range(G):
    for c in range(em.shape[1]):
        n = int((em[g, c, 0] > 0).sum())
        if n:
            worst[g, c, n - 1] = 1.0
em[:, :, 1] = 0.4 * em[:, :, 1] + 0.6 * worst
em[:, :, 0] = 0.7 * em[:, :, 0] + 0.3 * (np.arange(em.shape[-1]) == 0) * (em[:, :, 0].sum(-1, keepdims=True) > 0)
pi_up = np.array(hand.pi_up)
pi_up[:, 1] = np.minimum(0.3, 2.5 * pi_up[:, 1])
pi_up[:, 0] = 1 - pi_up[:, 1]
A_low = np.array(hand.A_low)
A_low[:, 1] = [[0.6, 0.4], [0.05, 0.95]]
truth = hand._replace(pi_up=pi_up, A_low=A_low, emission=em)
validate_params(truth, spec)
for g, name in enumerate(spec.groups):
    print(f"{name:12s} P(u faulty at start): hand {hand.pi_up[g, 1]:.3f}  truth {truth.pi_up[g, 1]:.3f}")

# %% [markdown]
# ## Sampling labelled traces
#
# `sample` draws random plans (1-2 objects, the fetch-and-place task per object, random action
# durations), then the hidden states, symbols and action statuses.

# %%
key = jax.random.PRNGKey(SEED)
traces = sample(key, spec, truth, N_PLANS, max_objects=2, steps_per_action=(3, 8))
b = traces.batch
print("batch shape (B, T, K, M, C):", b.shape)
u_act = np.asarray(traces.labels.u_action)
rel = np.asarray(b.related)
print("real plans:", int(np.asarray(b.step_mask).any(1).sum()),
      "| observed steps:", int(np.asarray(b.step_mask).sum()),
      "| failed actions:", int((np.asarray(b.action_status) == 1).sum()),
      "| faulty (model, action) pairs:", int((u_act[rel] == 1).sum()), "of", int(rel.sum()))

# %% [markdown]
# ## Supervised counting
#
# With the true labels the counts are sufficient statistics; a Dirichlet pseudo-count of 1 keeps
# rarely visited rows away from 0/1.

# %%
sup = fit_supervised(traces, spec, hand, prior=1.0)
print("models per group in the data:", dict(zip(spec.groups, map(int, sup.n_models))))

# %% [markdown]
# ## EM from the hand-set start
#
# EM only sees the symbols. Entry `i` of the history is the log-likelihood of the parameters before
# M-step `i`; it must not decrease.

# %%
res = fit_em(hand, traces.batch, spec, max_iter=EM_ITERS, tol=1e-6, prior=1.0)
n_iter = int(res.n_iter)
hist = np.asarray(res.log_likelihood)[:n_iter]
print(f"EM: {n_iter} iterations, converged={bool(res.converged)}, "
      f"final log-likelihood {float(res.final_log_likelihood):.2f}")
ll_truth = float(np.asarray(filter_exact(truth, traces.batch).log_likelihood).sum())
ll_hand = float(np.asarray(filter_exact(hand, traces.batch).log_likelihood).sum())
print(f"log-likelihood of the truth {ll_truth:.2f}, of the hand-set start {ll_hand:.2f}")
assert np.all(np.diff(hist) >= -1e-3 * np.abs(hist[1:])), "EM log-likelihood decreased"

fig, ax = plt.subplots(figsize=(6, 3.2))
ax.plot(np.arange(n_iter), hist, marker="o", ms=3, label="EM")
ax.axhline(ll_truth, color="0.3", ls="--", lw=1, label="true parameters")
ax.set_xlabel("EM iteration")
ax.set_ylabel("log-likelihood of the traces")
ax.set_title("EM log-likelihood history")
ax.legend()
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Error of the learned CPTs against the truth
#
# Mean absolute error over the allowed entries of each CPT (all groups pooled). EM's upper level
# is only weakly identifiable from the symbols (the action statuses are not used), so its
# upper-level errors are expected to be larger than the counted ones.

# %%
mask = structure_mask(hand, spec)
fields = CPT_FIELDS
learned = {"hand-set start": hand, "supervised counts": sup.params,
           "EM": HHMMParams(*(np.asarray(x, np.float64) for x in res.params))}

def mae(p, field):
    m = np.asarray(getattr(mask, field))
    return float(np.abs(np.asarray(getattr(p, field)) - np.asarray(getattr(truth, field)))[m].mean())

errors = {name: {f: mae(p, f) for f in fields} for name, p in learned.items()}
print(f"{'parameters':18s} " + " ".join(f"{f:>9s}" for f in fields))
for name, row in errors.items():
    print(f"{name:18s} " + " ".join(f"{row[f]:9.4f}" for f in fields))
assert errors["supervised counts"]["emission"] < errors["hand-set start"]["emission"]

# %%
g = spec.groups.index("vision")
c = 0
ch = spec.failure_types[spec.group_failure_type()[g]].channels[c]
fig, axes = plt.subplots(1, 2, figsize=(8, 3), sharey=True)
xs = np.arange(ch.n_symbols)
for z, ax in enumerate(axes):
    for j, (name, p) in enumerate([("truth", truth)] + list(learned.items())):
        ax.bar(xs + 0.2 * j - 0.3, np.asarray(p.emission)[g, c, z, :ch.n_symbols], width=0.2, label=name)
    ax.set_xticks(xs, labels=ch.symbols)
    ax.set_title(f"vision/{ch.name} given z = {'ok' if z == 0 else 'faulty'}")
axes[0].set_ylabel("probability")
axes[1].legend(fontsize=7)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Saving the learned parameters with provenance, and loading them back

# %%
path = save_learned(OUT / "em_params.json", res.params, spec, method="em",
                    data=f"{N_PLANS} plans sampled from the notebook's true parameters (seed {SEED})",
                    seed=SEED, iterations=n_iter, final_log_likelihood=float(res.final_log_likelihood),
                    extra={"notebook": "learning_cpts", "start": "default_params"})
loaded, loaded_spec, provenance = load_learned(path, spec)
print("wrote", path, f"({path.stat().st_size} bytes)")
for k, v in provenance.items():
    print(f"  {k}: {v}")
assert loaded_spec.fingerprint() == spec.fingerprint()
for f in fields:
    assert np.allclose(np.asarray(getattr(loaded, f)), np.asarray(getattr(res.params, f)), atol=1e-5), f
print("round trip OK")
