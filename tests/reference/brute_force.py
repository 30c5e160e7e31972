"""Brute-force enumeration of every hidden path of one model, from the generative model itself.

For a model with active actions ``k_1..k_n`` and active steps ``t_1..t_L``:
``P(u, z, y) = pi_up[u_1] prod A_up[u_j, u_j+1] * prod_actions (pi_low[u_k, z_start]
prod A_low[u_k, z_t, z_t+1]) * prod_t P(y_t | z_t)``. Enumerating all ``u``
(per active action) and ``z`` (per active step) gives exact posteriors.
"""

from __future__ import annotations

import itertools

import numpy as np

from tests.reference.exact import _relations


def model_paths(spec, plan, params, m, upto=None):
    """All (u per active action, z per active step, joint probability) of model ``m``.

    ``upto``: only observations of steps ``<= upto`` count (for filtering).
    """
    p = params
    models, rel = _relations(spec, plan)
    g = models[m].group
    acts = [k for k in range(len(plan.actions)) if rel[k][m]]
    steps = [(k, t) for k in acts for t in range(plan.actions[k].start, plan.actions[k].end)]
    sym = np.asarray(plan.symbols)
    out = []
    for us in itertools.product((0, 1), repeat=len(acts)):
        u_of = dict(zip(acts, us))
        pu = p.pi_up[g][us[0]] if acts else 1.0
        for a, b in zip(us[:-1], us[1:]):
            pu *= p.A_up[g][a][b]
        for zs in itertools.product((0, 1), repeat=len(steps)):
            prob = pu
            for i, ((k, t), z) in enumerate(zip(steps, zs)):
                u = u_of[k]
                if t == plan.actions[k].start:
                    prob *= p.pi_low[g][u][z]
                else:
                    prob *= p.A_low[g][u][zs[i - 1]][z]
                if upto is None or t <= upto:
                    for c in range(spec.n_channels):
                        y = sym[t, m, c]
                        if y >= 0:
                            prob *= p.emission[g][c][z][y]
            out.append((u_of, dict(zip([t for _, t in steps], zs)), prob))
    return acts, steps, out


def brute_force(spec, plan, params):
    """Filtered and smoothed P(u=faulty), P(z=faulty) on active steps, log-lik, MAP path; per model."""
    models, _ = _relations(spec, plan)
    T, M = plan.n_steps, len(models)
    res = {k: np.full((T, M), np.nan) for k in ("f_up", "f_low", "s_up", "s_low")}
    res["loglik"] = np.zeros(M)
    res["map_u"] = np.full((T, M), -1)
    res["map_z"] = np.full((T, M), -1)
    res["map_logp"] = np.zeros(M)
    for m in range(M):
        acts, steps, paths = model_paths(spec, plan, params, m)
        if not acts:
            continue
        Z = sum(pr for _, _, pr in paths)
        res["loglik"][m] = np.log(Z)
        best = max(paths, key=lambda x: x[2])
        res["map_logp"][m] = np.log(best[2])
        step_action = {t: k for k, t in steps}
        for (k, t) in steps:
            res["s_up"][t, m] = sum(pr for u, _, pr in paths if u[k] == 1) / Z
            res["s_low"][t, m] = sum(pr for _, z, pr in paths if z[t] == 1) / Z
            res["map_z"][t, m] = best[1][t]
            _, _, fpaths = model_paths(spec, plan, params, m, upto=t)
            Zt = sum(pr for _, _, pr in fpaths)
            res["f_up"][t, m] = sum(pr for u, _, pr in fpaths if u[k] == 1) / Zt
            res["f_low"][t, m] = sum(pr for _, z, pr in fpaths if z[t] == 1) / Zt
        # upper MAP label extends over passive steps after the first active action
        first = min(t for _, t in steps)
        current = None
        for t in range(first, T):
            if t in step_action:
                current = best[0][step_action[t]]
            res["map_u"][t, m] = current
    return res
