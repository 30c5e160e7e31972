"""A log-domain NumPy reference of the exact mode, for plans too long for brute force.

It shares no code with ``hhmm_jax``: the flattened chain's explicit 4 x 4
transition matrices (state index ``2 u + z``, from :mod:`tests.reference.exact`)
run textbook forward, backward and Viterbi passes on log-probabilities in
float64 (``logaddexp`` over states), so nothing underflows at any plan length
or evidence strength; emissions are summed over channels as logs.
"""

from __future__ import annotations

import numpy as np

from tests.reference.exact import _matrices, _step_kinds


def _log(x):
    with np.errstate(divide="ignore"):
        return np.log(np.asarray(x, np.float64))


def _lse(x, axis=None):
    """log-sum-exp (``-inf`` for all ``-inf``)."""
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.squeeze(m, axis=axis) + np.log(np.sum(np.exp(x - m), axis=axis))


def _log_lik(p, g, symbols_t, n_channels):
    """``log P(y_t | s)`` for the 4 states (sum over observed channels of log emissions)."""
    out = np.zeros(4)
    for s in range(4):
        for c in range(n_channels):
            y = symbols_t[c]
            if y >= 0:
                out[s] += _log(p.emission[g][c][s % 2][y])
    return out


def log_domain_reference(spec, plan, params):
    """Per model: filtered/smoothed ``P(u = 1)``, ``P(z = 1)`` ``[T, M]``, ``loglik [M]``, the Viterbi
    log-probability ``v_logp [M]``, and ``s_pair`` (smoothed ``P(s_t)`` ``[T, M, 4]``)."""
    models, kinds = _step_kinds(spec, plan)
    T, M = plan.n_steps, len(models)
    sym = np.asarray(plan.symbols)
    out = {k: np.zeros((T, M)) for k in ("f_up", "f_low", "s_up", "s_low")}
    out["loglik"] = np.zeros(M)
    out["v_logp"] = np.zeros(M)
    out["s_pair"] = np.zeros((T, M, 4))
    for m, mi in enumerate(models):
        pi, mats = _matrices(params, mi.group)
        logm = {k: _log(v) for k, v in mats.items()}
        liks = [np.zeros(4) if kinds[t][m] == "passive" else _log_lik(params, mi.group, sym[t, m], spec.n_channels)
                for t in range(T)]
        # forward: la[t] = log P(s_t, y_0..t); impossible steps are not possible in the cases used here
        la = np.zeros((T, 4))
        prev = _log(pi)
        for t in range(T):
            pred = _lse(prev[:, None] + logm[kinds[t][m]], axis=0)
            la[t] = pred + liks[t]
            prev = la[t]
        out["loglik"][m] = _lse(la[T - 1])
        # backward: lb[t] = log P(y_t+1.. | s_t)
        lb = np.zeros((T, 4))
        for t in range(T - 1, 0, -1):
            lb[t - 1] = _lse(logm[kinds[t][m]] + (liks[t] + lb[t])[None, :], axis=1)
        for t in range(T):
            f = la[t] - _lse(la[t])
            g = la[t] + lb[t]
            g = g - _lse(g)
            out["f_up"][t, m] = np.exp(_lse(f[2:]))
            out["f_low"][t, m] = np.exp(_lse(f[[1, 3]]))
            out["s_up"][t, m] = np.exp(_lse(g[2:]))
            out["s_low"][t, m] = np.exp(_lse(g[[1, 3]]))
            out["s_pair"][t, m] = np.exp(g)
        # Viterbi: no state before the first active action (delta 0 there, as the exact reference)
        delta = np.zeros(4)
        started = False
        for t in range(T):
            started = started or kinds[t][m] == "start"
            delta = np.max(delta[:, None] + logm[kinds[t][m]], axis=0) + liks[t]
        out["v_logp"][m] = delta.max() if started else 0.0
    return out
