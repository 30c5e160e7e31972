"""Baseline classifiers for the UCI study, fitted on a training fold and applied to its test fold.

Every baseline is a function ``(train_traces [N, 15, 6], train_labels [N],
test_traces [M, 15, 6], options, seed) -> predicted labels [M]`` that sees the
training fold only (scalers, forests and HMMs are fitted on it). Default
settings throughout; nothing is tuned.

- ``random_forest``: scikit-learn's random forest on 30 summary features
  (:func:`summary_features`), ``random_state = seed``.
- ``logistic_regression``: multinomial logistic regression on the same
  features, z-scored with the training fold's mean and spread.
- ``nearest_neighbour``: 1-NN (Euclidean) on the raw 90 readings.
- ``gaussian_hmm``: one Gaussian HMM per class (hmmlearn, diagonal
  covariances, ``options.gaussian_states`` states) on the six readings
  z-scored with the training fold's statistics; a trace goes to
  ``argmax_c log p(x | c) + log prior_c`` (add-one smoothed class frequency).
- ``majority``: the training fold's most frequent class.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable, Mapping, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class BaselineOptions:
    """Sizes of the baselines: trees in the forest, states and EM iterations of the Gaussian HMM."""

    n_estimators: int = 100
    gaussian_states: int = 3
    gaussian_iter: int = 10        # hmmlearn's default


def summary_features(traces: np.ndarray) -> np.ndarray:
    """``[N, 30]``: per reading, the mean, standard deviation, minimum, maximum and least-squares
    slope over the 15 steps (reading-major: ``Fx`` mean, std, min, max, slope, then ``Fy``, ..)."""
    x = np.asarray(traces, np.float64)
    t = np.arange(x.shape[1], dtype=np.float64)
    t = (t - t.mean()) / ((t - t.mean()) ** 2).sum()
    slope = np.einsum("t,ntc->nc", t, x)
    return np.stack([x.mean(1), x.std(1), x.min(1), x.max(1), slope], -1).reshape(len(x), -1)


def majority(train_traces, train_labels, test_traces, options: BaselineOptions, seed: int) -> np.ndarray:
    vals, counts = np.unique(np.asarray(train_labels), return_counts=True)
    return np.full(len(test_traces), vals[np.argmax(counts)], dtype=object)


def random_forest(train_traces, train_labels, test_traces, options: BaselineOptions, seed: int) -> np.ndarray:
    from sklearn.ensemble import RandomForestClassifier
    rf = RandomForestClassifier(n_estimators=options.n_estimators, random_state=seed, n_jobs=1)
    rf.fit(summary_features(train_traces), np.asarray(train_labels))
    return rf.predict(summary_features(test_traces))


def logistic_regression(train_traces, train_labels, test_traces, options: BaselineOptions,
                        seed: int) -> np.ndarray:
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    lr = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))
    lr.fit(summary_features(train_traces), np.asarray(train_labels))
    return lr.predict(summary_features(test_traces))


def nearest_neighbour(train_traces, train_labels, test_traces, options: BaselineOptions,
                      seed: int) -> np.ndarray:
    from sklearn.neighbors import KNeighborsClassifier
    flat = lambda x: np.asarray(x, np.float64).reshape(len(x), -1)   # noqa: E731
    nn = KNeighborsClassifier(n_neighbors=1).fit(flat(train_traces), np.asarray(train_labels))
    return nn.predict(flat(test_traces))


def gaussian_hmm(train_traces, train_labels, test_traces, options: BaselineOptions, seed: int) -> np.ndarray:
    from hmmlearn.hmm import GaussianHMM
    logging.getLogger("hmmlearn").setLevel(logging.ERROR)    # convergence chatter on tiny classes
    x = np.asarray(train_traces, np.float64)
    mu, sd = x.reshape(-1, x.shape[-1]).mean(0), x.reshape(-1, x.shape[-1]).std(0)
    sd = np.where(sd > 0, sd, 1.0)
    z_tr, z_te = (x - mu) / sd, (np.asarray(test_traces, np.float64) - mu) / sd
    y = np.asarray(train_labels)
    classes = sorted(set(y.tolist()))
    ll = np.empty((len(z_te), len(classes)))
    for j, c in enumerate(classes):
        seqs = z_tr[y == c]
        m = GaussianHMM(n_components=options.gaussian_states, covariance_type="diag",
                        n_iter=options.gaussian_iter, random_state=seed)
        m.fit(seqs.reshape(-1, seqs.shape[-1]), lengths=[seqs.shape[1]] * len(seqs))
        ll[:, j] = [m.score(s) for s in z_te]
    counts = np.asarray([(y == c).sum() for c in classes], np.float64)
    ll += np.log((counts + 1) / (counts.sum() + len(classes)))
    return np.asarray(classes, dtype=object)[ll.argmax(1)]


#: name -> (function, one-line description for tables).
BASELINES: Mapping[str, tuple[Callable, str]] = {
    "random_forest": (random_forest, "random forest, 30 summary features"),
    "logistic_regression": (logistic_regression, "logistic regression, 30 summary features (z-scored)"),
    "nearest_neighbour": (nearest_neighbour, "1-NN on the raw 90 readings"),
    "gaussian_hmm": (gaussian_hmm, "Gaussian HMM per class (hmmlearn, diagonal, z-scored)"),
    "majority": (majority, "majority class of the training fold"),
}


def run_baselines(train_traces, train_labels, test_traces, options: BaselineOptions, seed: int,
                  names: Sequence[str] = tuple(BASELINES)) -> dict[str, np.ndarray]:
    """``{name: predicted labels [M]}`` of each baseline in ``names``."""
    unknown = [n for n in names if n not in BASELINES]
    if unknown:
        raise ValueError(f"baselines: unknown {unknown}; use names from {list(BASELINES)}")
    return {n: np.asarray(BASELINES[n][0](train_traces, train_labels, test_traces, options, seed), dtype=object)
            for n in names}
