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
# # Quickstart: failure isolation for one hand-written plan
#
# A robot sees two objects, a pin `A` and a beach ball `B`. It moves to `B` (success) and tries
# to pick it up (failure). We write the plan and its sensor symbols by hand, run exact inference
# on the parallel two-level HHMMs (one per failure model), and isolate the failure: the paper's
# ranked candidate list, the noisy-OR posterior that also conditions on the detected failure, and
# the most probable cause set. At the end the online filter is stepped one observation at a time,
# as a robot's monitor would run it.
#
# Set `HHMM_FI_NB_SMALL=1` for the small sizes the tests use (here it only shortens the actions).
# Output files (plots) go to a temporary directory. JAX's persistent compilation cache
# (`~/.cache/hhmm-fi/jax`, or `$HHMM_FI_JAX_CACHE`) makes a second run start faster.

# %%
# %matplotlib inline
import os
import tempfile
from pathlib import Path

import numpy as np
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
from IPython.display import display

from hhmm_jax.spec import paper_spec, instantiate_models
from hhmm_jax.batch import Action, Plan, build_batch, model_names
from hhmm_jax.params import default_params
from hhmm_jax.inference import (filter_exact, smooth_exact, viterbi_exact, init_filter_state,
                                filter_update)
from hhmm_jax.paper import paper_posterior
from hhmm_jax.isolation import rank_candidates, condition_on_action, isolation_records
from experiments.cli import enable_compilation_cache
from experiments.plots import plot_posterior_timeline, save_png

SMALL = os.environ.get("HHMM_FI_NB_SMALL", "0") == "1"
STEPS = 4 if SMALL else 8          # observation steps per action
OUT = Path(tempfile.mkdtemp(prefix="hhmm_quickstart_"))
np.set_printoptions(precision=3, suppress=True)
enable_compilation_cache()
print("small:", SMALL, "| steps per action:", STEPS, "| output dir:", OUT)

# %% [markdown]
# ## The specification and the plan's failure models
#
# `paper_spec()` is the paper's four failure types (vision per object, localization, gripper,
# one shared external model) with their sensor channels and the relation table (Table 1).

# %%
spec = paper_spec()
objects = (("A", "pin"), ("B", "beach_ball"))
models = instantiate_models(spec, [c for _, c in objects], [n for n, _ in objects])
for m, mi in enumerate(models):
    ft = spec.failure_types[mi.failure_type]
    chans = ", ".join(f"{ch.name}={list(ch.symbols)}" for ch in ft.channels)
    print(f"model {m}: {mi.name:12s} group={spec.groups[mi.group]:12s} channels: {chans}")
print("relations:", dict(spec.relations))

# %% [markdown]
# ## Symbols, written by hand
#
# `symbols[t, m, c]` is the symbol of channel `c` of model `m` at step `t` (`-1` = missing).
# During `move_to_obj(B)` everything looks nominal except a slightly worse recognition score;
# during `pick_up(B)` the recognition score of `B` is low and its size conflicts with the
# segmentation, while the gripper pressure and the scene look nominal. Vision of `A` is passive
# throughout (no action on `A`), so its symbols are ignored.

# %%
T = 2 * STEPS
M, C = len(models), spec.n_channels
idx = {mi.name: m for m, mi in enumerate(models)}
symbols = np.full((T, M, C), -1, np.int8)
symbols[:, idx["localization"], 0] = 0        # pose_offset: small
symbols[:, idx["gripper"], 0] = 0             # pressure: expected
symbols[:, idx["external"], 0] = 0            # scene: consistent
symbols[:, idx["vision(B)"], :] = 0           # similarity high, size agree
# move_to_obj(B): one medium recognition score near the end
symbols[STEPS - 1, idx["vision(B)"], 0] = 1
# pick_up(B): low similarity and a size conflict on most steps
symbols[STEPS:, idx["vision(B)"], 0] = 2
symbols[STEPS + 1:, idx["vision(B)"], 1] = 1
symbols[STEPS, idx["localization"], 0] = 1    # one medium pose offset

actions = (Action("move_to_obj", "B", 0, STEPS, "success"),
           Action("pick_up", "B", STEPS, 2 * STEPS, "failure"))
plan = Plan(objects=objects, actions=actions, symbols=symbols)
names = model_names([plan], spec)[0]

print("step | " + " | ".join(f"{n:>12s}" for n in names))
for t in range(T):
    row = []
    for m, mi in enumerate(models):
        ft = spec.failure_types[mi.failure_type]
        row.append(",".join(ft.channels[c].symbols[symbols[t, m, c]] if symbols[t, m, c] >= 0 else "-"
                            for c in range(len(ft.channels))))
    print(f"{t:4d} | " + " | ".join(f"{r:>12s}" for r in row))

# %% [markdown]
# ## Build the padded batch
#
# `build_batch` validates the plan and pads it to power-of-two shapes `(B, T, K, M)`; the
# derived masks say which model is related to (active during) which action.

# %%
batch = build_batch([plan], spec)
print("padded shape (B, T, K, M, C):", batch.shape)
print("related [K, M] (rows: actions):")
print(np.asarray(batch.related[0, :len(actions), :M]).astype(int), " columns:", names)

# %% [markdown]
# ## Exact inference: filtered and smoothed beliefs at both levels, Viterbi labels
#
# `p_up` is the model's failure probability `P(u = faulty)`, `p_low` the step-level symptom belief
# `P(z = faulty)`. The hand-set parameters `default_params(spec)` encode the paper's intent.

# %%
params = default_params(spec)
filt = filter_exact(params, batch)
smooth = smooth_exact(params, batch)
vit = viterbi_exact(params, batch)
paper = paper_posterior(params, batch)

def show(title, x):
    x = np.asarray(x)[0, :T, :M]
    print(title)
    print("step " + " ".join(f"{n:>12s}" for n in names))
    for t in range(T):
        print(f"{t:4d} " + " ".join(f"{v:12.3f}" if isinstance(v, float) or x.dtype.kind == "f" else f"{v:12d}"
                                    for v in x[t]))

show("filtered P(u = faulty | y_0..t)", filt.p_up)
show("smoothed P(u = faulty | y)", smooth.p_up)

# %%
show("filtered P(z = faulty | y_0..t)", filt.p_low)
show("smoothed P(z = faulty | y)", smooth.p_low)

# %%
show("Viterbi u labels (-1: no state yet)", vit.u)
show("Viterbi z labels (-1: passive)", vit.z)
print("log-likelihood of the plan:", float(filt.log_likelihood[0]))

# %% [markdown]
# ## Isolation at the failed `pick_up(B)`
#
# The candidates are the models related to the failed action. The paper ranks them by
# `p_i = P(u_i = faulty | evidence)` and lists those over `theta`. Beyond the paper,
# `condition_on_action` conditions on the detection itself (noisy-OR over the related models,
# exact by enumeration) and returns the posterior marginals and the most probable cause set.

# %%
theta = 0.5
probs = np.asarray(smooth.p_up_action)                        # [B, K, M]
ranking = rank_candidates(probs, batch, at="last", theta=theta)
post = condition_on_action(probs, batch, params, at="last")
records = isolation_records(ranking, [plan], spec, posterior=post)[0]

print(f"failed action: {int(ranking.action_index[0])} "
      f"({actions[int(ranking.action_index[0])].type}({actions[int(ranking.action_index[0])].target}))")
header = f"{'rank':>4s} {'model':12s} {'object':6s} {'p_i':>7s} {'>=theta':>7s} {'noisy-OR':>9s} {'in MAP set':>10s}"
print(header)
print("-" * len(header))
for r in records:
    print(f"{r['rank']:4d} {r['model']:12s} {str(r['object'] or '-'):6s} {r['probability']:7.3f} "
          f"{str(r['over_threshold']):>7s} {r['posterior']:9.3f} {str(r['in_map_set']):>10s}")
map_set = [names[m] for m in range(M) if bool(post.map_set[0, m])]
print(f"most probable cause set: {map_set}  (posterior {float(post.map_probability[0]):.3f}); "
      f"P(failure | symbols) under the prior beliefs = {float(post.evidence_probability[0]):.3f}")

# %%
assert records[0]["model"] == "vision(B)", records[0]
assert "vision(A)" not in [r["model"] for r in records]      # not related to pick_up(B)

# %% [markdown]
# ## Posterior against time (Figure-3 style)
#
# Filtered `P(u = faulty)` of each model in exact mode and in the paper's mode (Algorithm 1).

# %%
labels = [f"{a.type}({a.target})" for a in actions]
starts = [a.start for a in actions]
status = ["f" if a.status == "failure" else "s" for a in actions]
for mode, p in (("exact", filt.p_up), ("paper", paper.upper_faulty)):
    fig = plot_posterior_timeline(np.asarray(p)[0, :T, :M], names, starts, labels, status, theta=theta,
                                  title=f"Hand-written plan, {mode} mode")
    display(fig)                                  # experiments.plots returns the figure; saving is ours
    save_png(fig, OUT / f"quickstart_{mode}.png")

# %% [markdown]
# ## The online filter, one observation at a time
#
# A running robot does not have the whole trace: its monitor calls `filter_update` once per
# observation period with that step's symbols and the masks of the running action. The result
# equals the batch filter's.

# %%
state = init_filter_state(params, jnp.asarray(batch.model_group))
step = jax.jit(lambda s, y, a, b: filter_update(params, s, jnp.asarray(batch.model_group), y, a, b))
online_up, online_low = [], []
for t in range(T):
    state, p_up_t, p_low_t = step(state, jnp.asarray(batch.symbols[:, t]), jnp.asarray(batch.active[:, t]),
                                  jnp.asarray(batch.boundary[:, t]))
    online_up.append(np.asarray(p_up_t)[0, :M])
    online_low.append(np.asarray(p_low_t)[0, :M])
    k = int(batch.step_action[0, t])
    live = np.asarray(state.started)[0, :M]                  # models that have had an active step
    top = int(np.argmax(np.where(live, online_up[-1], -1.0)))
    print(f"t={t:2d} {labels[k]:14s} most suspect: {names[top]:12s} P(u=faulty)={online_up[-1][top]:.3f}")
online_up = np.stack(online_up)
err = np.abs(online_up - np.asarray(filt.p_up)[0, :T, :M]).max()
print("max |online - batch filter| =", err)
assert err < 1e-5

# %%
fig, ax = plt.subplots(figsize=(7, 3))
for m, n in enumerate(names):
    ax.step(np.arange(T), np.stack(online_low)[:, m], where="mid", label=n)
ax.axvline(STEPS - 0.5, color="0.4", lw=0.8)
ax.set_xlabel("observation step")
ax.set_ylabel("online P(z = faulty)")
ax.set_title("Step-level symptom beliefs from the online filter")
ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
fig.tight_layout()
plt.show()
