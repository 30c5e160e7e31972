"""A plain NumPy reference of the exact mode, written for clarity, with loops.

It shares no code with ``hhmm_jax``: for every plan, model and step it builds
the explicit 4 x 4 transition matrix of the flattened chain (state index
``2 u + z``) and runs textbook scaled forward, backward and Viterbi passes.
"""

from __future__ import annotations

import numpy as np


def _relations(spec, plan):
    """related[k][m] from the spec's relation table, by hand."""
    models = plan.models(spec)
    names = [n for n, _ in plan.objects]
    out = []
    for a in plan.actions:
        row = []
        rel_types = dict(spec.relations).get(a.type, ())
        for mi in models:
            ft = spec.failure_types[mi.failure_type]
            ok = ft.name in rel_types
            if ok and ft.per_object and spec.respect_objects:
                ok = a.target in names and names.index(a.target) == mi.object_index
            row.append(ok)
        out.append(row)
    return models, out


def _step_kinds(spec, plan):
    """kind[t][m] in {'passive', 'start', 'boundary', 'lower'}."""
    models, rel = _relations(spec, plan)
    T = plan.n_steps
    kinds = [["passive"] * len(models) for _ in range(T)]
    for m in range(len(models)):
        started = False
        for k, a in enumerate(plan.actions):
            if not rel[k][m]:
                continue
            for t in range(a.start, a.end):
                if t == a.start:
                    kinds[t][m] = "boundary" if started else "start"
                    started = True
                else:
                    kinds[t][m] = "lower"
    return models, kinds


def _matrices(p, g):
    pi = np.zeros(4)
    for u in range(2):
        for z in range(2):
            pi[2 * u + z] = p.pi_up[g][u] * p.pi_low[g][u][z]
    low = np.zeros((4, 4))
    up = np.zeros((4, 4))
    for u in range(2):
        for z in range(2):
            for u2 in range(2):
                for z2 in range(2):
                    if u2 == u:
                        low[2 * u + z, 2 * u2 + z2] = p.A_low[g][u][z][z2]
                    up[2 * u + z, 2 * u2 + z2] = p.A_up[g][u][u2] * p.pi_low[g][u2][z2]
    start = np.tile(pi, (4, 1))
    return pi, {"passive": np.eye(4), "start": start, "boundary": up, "lower": low}


def _lik(p, g, symbols_t, n_channels):
    out = np.ones(4)
    for s in range(4):
        z = s % 2
        for c in range(n_channels):
            y = symbols_t[c]
            if y >= 0:
                out[s] *= p.emission[g][c][z][y]
    return out


def exact_reference(spec, plan, params):
    """Filtered/smoothed P(u=faulty), P(z=faulty) ``[T, M]``, log-lik ``[M]``, Viterbi labels ``[T, M]``."""
    p = params
    models, kinds = _step_kinds(spec, plan)
    T, M = plan.n_steps, len(models)
    sym = np.asarray(plan.symbols)
    out = {k: np.zeros((T, M)) for k in ("f_up", "f_low", "s_up", "s_low")}
    out["loglik"] = np.zeros(M)
    out["v_u"] = np.full((T, M), -1)
    out["v_z"] = np.full((T, M), -1)
    out["v_logp"] = np.zeros(M)
    for m, mi in enumerate(models):
        pi, mats = _matrices(p, mi.group)
        alpha = np.zeros((T, 4))
        cs = np.ones(T)
        prev = pi.copy()
        for t in range(T):
            kind = kinds[t][m]
            pred = prev @ mats[kind]
            if kind == "passive":
                alpha[t] = pred
            else:
                joint = pred * _lik(p, mi.group, sym[t, m], spec.n_channels)
                cs[t] = joint.sum()
                alpha[t] = joint / cs[t]
            prev = alpha[t]
        beta = np.ones((T, 4))
        for t in range(T - 1, 0, -1):
            kind = kinds[t][m]
            lik = np.ones(4) if kind == "passive" else _lik(p, mi.group, sym[t, m], spec.n_channels)
            beta[t - 1] = mats[kind] @ (lik * beta[t]) / cs[t]
        gamma = alpha * beta
        gamma /= gamma.sum(1, keepdims=True)
        for t in range(T):
            out["f_up"][t, m] = alpha[t, 2] + alpha[t, 3]
            out["f_low"][t, m] = alpha[t, 1] + alpha[t, 3]
            out["s_up"][t, m] = gamma[t, 2] + gamma[t, 3]
            out["s_low"][t, m] = gamma[t, 1] + gamma[t, 3]
        out["loglik"][m] = np.log(cs).sum()
        # Viterbi in log space
        with np.errstate(divide="ignore"):
            logm = {k: np.log(v) for k, v in mats.items()}
            delta = np.zeros(4)   # no state before the first active action
            bps = np.zeros((T, 4), int)
            for t in range(T):
                kind = kinds[t][m]
                cand = delta[:, None] + logm[kind]
                bps[t] = cand.argmax(0)
                delta = cand.max(0)
                if kind != "passive":
                    delta = delta + np.log(_lik(p, mi.group, sym[t, m], spec.n_channels))
        states = np.zeros(T, int)
        states[T - 1] = int(delta.argmax())
        for t in range(T - 1, 0, -1):
            states[t - 1] = bps[t][states[t]]
        started = False
        for t in range(T):
            started = started or kinds[t][m] == "start"
            if started:
                out["v_u"][t, m] = states[t] // 2
            if kinds[t][m] != "passive":
                out["v_z"][t, m] = states[t] % 2
        out["v_logp"][m] = delta.max() if started else 0.0
    return out


def path_log_prob(spec, plan, params, u, z):
    """log P(path, y) of labels ``u, z [T, M]`` (``-1`` where unlabelled), per model ``[M]``."""
    models, kinds = _step_kinds(spec, plan)
    sym = np.asarray(plan.symbols)
    out = np.zeros(len(models))
    for m, mi in enumerate(models):
        pi, mats = _matrices(params, mi.group)
        prev = None
        total = 0.0
        for t in range(plan.n_steps):
            kind = kinds[t][m]
            if kind == "passive":
                continue
            s = 2 * int(u[t, m]) + int(z[t, m])
            p = pi[s] if kind == "start" else mats[kind][prev, s]
            p *= _lik(params, mi.group, sym[t, m], spec.n_channels)[s]
            total += np.log(p) if p > 0 else -np.inf
            prev = s
        out[m] = total
    return out
