"""Paired comparison of two classifiers on the same test items: exact McNemar, and over CV repeats.

:func:`mcnemar_exact` is the two-sided exact (binomial) McNemar test: of the
discordant items, ``b`` only A gets right and ``c`` only B; under equal error
rates ``b ~ Binomial(b + c, 1/2)``, and ``p = min(1, 2 P(X <= min(b, c)))``.
:func:`compare_repeats` applies it to every repeat of a repeated cross-validation
(each repeat classifies every item once) and summarises the distribution.
"""

from __future__ import annotations

from math import comb

import numpy as np


def mcnemar_exact(correct_a, correct_b) -> dict:
    """Exact McNemar test of ``correct_a [N]`` against ``correct_b [N]`` (bools, same items).

    Returns ``{"a_only": b, "b_only": c, "p": two-sided p}`` (``p = 1`` when nothing is discordant).
    """
    a, b_ = np.asarray(correct_a, bool), np.asarray(correct_b, bool)
    if a.shape != b_.shape or a.ndim != 1:
        raise ValueError(f"correct_a, correct_b: need two 1-D arrays of one length, got {a.shape} and {b_.shape}")
    b, c = int((a & ~b_).sum()), int((~a & b_).sum())
    n = b + c
    tail = sum(comb(n, k) for k in range(min(b, c) + 1)) / 2 ** n
    return {"a_only": b, "b_only": c, "p": float(min(1.0, 2 * tail))}


def compare_repeats(correct_a, correct_b) -> dict:
    """Per-repeat McNemar and accuracy differences of ``correct_a [R, N]`` against ``correct_b [R, N]``.

    Returns the per-repeat tests, the mean and standard deviation of the
    accuracy difference ``A - B``, how many repeats A wins, ties and loses, in
    how many A (or B) is better at ``p < 0.05``, and the median ``p``.
    """
    a, b = np.asarray(correct_a, bool), np.asarray(correct_b, bool)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"correct_a, correct_b: need two [repeats, items] arrays, got {a.shape} and {b.shape}")
    tests = [mcnemar_exact(x, y) for x, y in zip(a, b)]
    diff = a.mean(1) - b.mean(1)
    sig = [t["p"] < 0.05 for t in tests]
    return {"per_repeat": tests, "diff_mean": float(diff.mean()),
            "diff_sd": float(diff.std(ddof=1)) if len(diff) > 1 else 0.0,
            "wins": int((diff > 0).sum()), "ties": int((diff == 0).sum()), "losses": int((diff < 0).sum()),
            "a_better_p05": int(sum(s and t["a_only"] > t["b_only"] for s, t in zip(sig, tests))),
            "b_better_p05": int(sum(s and t["b_only"] > t["a_only"] for s, t in zip(sig, tests))),
            "p_median": float(np.median([t["p"] for t in tests]))}
