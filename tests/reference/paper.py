"""A plain NumPy reference of paper mode (Algorithm 1), written for clarity.

Python loops over plans, models, actions and steps; no code is shared with
``hhmm_jax.paper``. It takes the padded NumPy arrays of a ``PlanBatch`` (only
the plan structure and symbols) and float64 NumPy parameters, and returns a
dict with the same entries as ``hhmm_jax.paper.PaperPosterior``.

Conventions are the ones documented in ``hhmm_jax.paper``: evidence with zero
likelihood is ignored; ties in Viterbi go to state 0.
"""

import math

import numpy as np


def _log(x):
    return math.log(x) if x > 0 else -math.inf


def _step_likelihood(emission_of_group, symbols_at_step):
    """[2] likelihood of one model's symbols at one step (missing symbols count 1)."""
    lik = [1.0, 1.0]
    for c, y in enumerate(symbols_at_step):
        if y < 0:
            continue
        for z in range(2):
            lik[z] *= emission_of_group[c][z][y]
    return lik


def _viterbi_two_state(log_start, log_trans, log_liks):
    """Viterbi path of a 2-state chain; evidence making every path impossible is dropped."""
    n = len(log_liks)
    score = []
    backptr = []
    for t in range(n):
        if t == 0:
            base = list(log_start)
            bp = [0, 0]
        else:
            base, bp = [], []
            for j in range(2):
                cands = [score[-1][i] + log_trans[i][j] for i in range(2)]
                best = 0 if cands[0] >= cands[1] else 1
                base.append(cands[best])
                bp.append(best)
        with_obs = [base[j] + log_liks[t][j] for j in range(2)]
        s = with_obs if max(with_obs) > -math.inf else base
        top = max(s)
        s = [v - top for v in s]
        score.append(s)
        backptr.append(bp)
    path = [0] * n
    path[-1] = 0 if score[-1][0] >= score[-1][1] else 1
    for t in range(n - 2, -1, -1):
        path[t] = backptr[t + 1][path[t + 1]]
    return path


def reference_paper(batch, params):
    """Paper mode for every plan and model of a padded batch (NumPy, loops)."""
    symbols = np.asarray(batch.symbols)
    B, T, M, C = symbols.shape
    K = np.asarray(batch.action_mask).shape[1]
    action_mask = np.asarray(batch.action_mask)
    starts = np.asarray(batch.action_start)
    ends = np.asarray(batch.action_end)
    model_mask = np.asarray(batch.model_mask)
    group = np.asarray(batch.model_group)
    related = np.asarray(batch.related)
    step_mask = np.asarray(batch.step_mask)
    pi_up = np.asarray(params.pi_up, float)
    A_up = np.asarray(params.A_up, float)
    pi_low = np.asarray(params.pi_low, float)
    A_low = np.asarray(params.A_low, float)
    emission = np.asarray(params.emission, float)

    lower_faulty = np.zeros((B, T, M))
    upper_faulty = np.zeros((B, T, M))
    action_upper = np.zeros((B, K, M))
    action_m = np.zeros((B, K, M))
    lower_labels = np.full((B, T, M), -1, np.int64)
    upper_labels = np.full((B, K, M), -1, np.int64)
    lower_hmms = {}     # (b, m, k) -> (log start, log transition, per-step log-likelihoods, start, end)
    upper_hmms = {}     # (b, m) -> (log start, log transition, per-action log soft evidence, actions)

    for b in range(B):
        n_steps = int(step_mask[b].sum())
        actions = [k for k in range(K) if action_mask[b, k]]
        for m in range(M):
            if not model_mask[b, m]:
                continue
            g = group[b, m]
            belief = [pi_up[g, 0], pi_up[g, 1]]
            first = True
            soft_evidence = []          # (k, [1 - m_k, m_k]) of active actions, in order
            for k in actions:
                s, e = int(starts[b, k]), int(ends[b, k])
                if not related[b, k, m]:
                    # Passive: the last state is extended.
                    for t in range(s, e):
                        upper_faulty[b, t, m] = belief[1]
                    action_upper[b, k, m] = belief[1]
                    continue
                if first:
                    pred = [pi_up[g, 0], pi_up[g, 1]]
                    first = False
                else:
                    pred = [sum(belief[i] * A_up[g, i, j] for i in range(2)) for j in range(2)]
                start = [sum(pred[u] * pi_low[g, u, z] for u in range(2)) for z in range(2)]
                trans = [[sum(pred[u] * A_low[g, u, i, j] for u in range(2)) for j in range(2)]
                         for i in range(2)]
                filt = None
                running_max = 0.0
                running_min_ok = 1.0    # = 1 - running_max, kept separately to avoid cancellation
                log_liks = []
                for t in range(s, e):
                    lik = _step_likelihood(emission[g], symbols[b, t, m])
                    log_liks.append([_log(lik[0]), _log(lik[1])])
                    if t == s:
                        prior = start
                    else:
                        prior = [sum(filt[i] * trans[i][j] for i in range(2)) for j in range(2)]
                    joint = [prior[z] * lik[z] for z in range(2)]
                    total = joint[0] + joint[1]
                    filt = [v / total for v in joint] if total > 0 else list(prior)
                    running_max = filt[1] if t == s else max(running_max, filt[1])
                    running_min_ok = filt[0] if t == s else min(running_min_ok, filt[0])
                    lower_faulty[b, t, m] = filt[1]
                    weighted = [pred[0] * running_min_ok, pred[1] * running_max]
                    wsum = weighted[0] + weighted[1]
                    provisional = [v / wsum for v in weighted] if wsum > 0 else list(pred)
                    upper_faulty[b, t, m] = provisional[1]
                belief = provisional
                action_upper[b, k, m] = belief[1]
                action_m[b, k, m] = running_max
                soft_evidence.append((k, [running_min_ok, running_max]))
                log_start = [_log(v) for v in start]
                log_trans = [[_log(v) for v in row] for row in trans]
                lower_hmms[(b, m, k)] = (log_start, log_trans, log_liks, s, e)
                path = _viterbi_two_state(log_start, log_trans, log_liks)
                for i, t in enumerate(range(s, e)):
                    lower_labels[b, t, m] = path[i]
            # Padded steps after the plan keep the final belief only inside the valid range.
            for t in range(n_steps, T):
                upper_faulty[b, t, m] = 0.0
            if soft_evidence:
                log_start = [_log(pi_up[g, 0]), _log(pi_up[g, 1])]
                log_trans = [[_log(A_up[g, i, j]) for j in range(2)] for i in range(2)]
                log_ev = [[_log(ev[0]), _log(ev[1])] for _, ev in soft_evidence]
                upper_hmms[(b, m)] = (log_start, log_trans, log_ev, [k for k, _ in soft_evidence])
                path = _viterbi_two_state(log_start, log_trans, log_ev)
                for (k, _), u in zip(soft_evidence, path):
                    upper_labels[b, k, m] = u
    return {"lower_faulty": lower_faulty, "upper_faulty": upper_faulty,
            "action_upper_faulty": action_upper, "action_max_lower": action_m,
            "lower_labels": lower_labels, "upper_labels": upper_labels,
            "lower_hmms": lower_hmms, "upper_hmms": upper_hmms}


def path_log_prob(log_start, log_trans, log_liks, path):
    """Log-probability of a label path (with its evidence) under a 2-state chain."""
    total = log_start[path[0]] + log_liks[0][path[0]]
    for t in range(1, len(path)):
        total += log_trans[path[t - 1]][path[t]] + log_liks[t][path[t]]
    return total
