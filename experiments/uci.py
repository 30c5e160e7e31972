"""Failure classification on the UCI Robot Execution Failures data with per-class HMMs.

The data (Seabra Lopes & Camarinha-Matos, UCI, CC BY 4.0) are five learning
problems ``lp1 .. lp5``; each record is a label and 15 force/torque samples
``(Fx, Fy, Fz, Tx, Ty, Tz)`` taken right after a failure was detected.

Where the data come from
------------------------
Never copied into the package. :func:`default_data_dir` resolves, in order:
the ``--uci-data DIR`` option / ``data_dir`` argument, the environment
variable ``HHMM_UCI_DATA``, and ``../shared/data/uci-robot-execution-failures``
relative to the repository root. :func:`load_uci` verifies every file against
``SHA256SUMS`` and parses it strictly (clear :class:`UCIDataError` on a missing
directory or file, a checksum mismatch, or a malformed record).

Duplicates (the README's trap)
------------------------------
Only 251 of the 463 traces are distinct: LP2/LP3 share 46 traces, LP4/LP5 share
116, and some traces repeat inside one file. Each trace gets an identity hash
(:func:`trace_id`, SHA-256 of its 15x6 readings); cross-validation groups by it
(:func:`grouped_stratified_folds`) so identical traces never straddle train and
test.

Discretisation (fitted on the TRAINING fold only)
-------------------------------------------------
:class:`Discretiser`. Feature sets (:func:`features`): ``"components"`` (the
six readings), ``"force_torque"`` (plus the force and torque magnitudes
``|F|``, ``|T|``: 8 channels, the original setting) and ``"force_torque_diff"``
(plus the step-to-step change of each reading: 14). Each channel is cut into
at most ``n_bins`` symbols, on the training traces of the fold only (all 15
steps pooled), either at its empirical quantiles ``1/n, .., (n-1)/n``
(``"quantile"``) or at the splits of a best-first Gini tree that separates the
training classes (``"supervised"``, :func:`supervised_edges`). Ties of the
integer readings may merge edges, so a channel can use fewer than ``n``
symbols (its spec still declares ``n``; unused symbols keep only the Dirichlet
pseudo-count mass). Symbol ``v`` = number of edges ``<= x`` (``np.searchsorted``,
right side), so values outside the training range fall in the end bins.

Models and classification
-------------------------
Each trace is one plan of a *flat* spec (:func:`learning.flat.flat_spec`): one failure type with one
channel per feature, always active over one action of 15 steps. With one
action the upper state ``u`` is drawn once and stays fixed, so each class model
is a two-component mixture (``u``) of 2-state HMMs over ``z`` whose emissions
(per channel, given ``z``) are shared by the components: 4 hidden states in
the flattened chain, fixed by the engine's model. Per class, parameters are
fitted by Baum-Welch EM (:func:`learning.em.fit_em`, MAP with pseudo-count
0.5) on all training traces of that class batched into one
:class:`~hhmm_jax.batch.PlanBatch`. A held-out trace goes to
``argmax_c log p(y | class c) + log prior_c`` with ``log p`` from
:func:`hhmm_jax.inference.filter_exact` and the prior the class frequency in
the training fold (add-one smoothed): :func:`hmm_fit_score`.

:class:`HMMConfig` is one setting (bins, features, edges); :data:`CURRENT`
the original one. :func:`select_hmm_config` picks a setting from a grid
(:func:`candidate_grid`) by grouped CV inside the traces it is given (the
training fold: nested CV). The repeated study, the baselines, the two-stage
LP5 classifier and the LP4 -> LP5 transfer are in :mod:`experiments.uci_study`.

Metrics
-------
Per class precision, recall, F1 and support, confusion matrices, accuracy with
a Wilson 95% score interval and macro F1 (:func:`classification_report`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

PROBLEMS: tuple[str, ...] = ("lp1", "lp2", "lp3", "lp4", "lp5")
EXPECTED_RECORDS: Mapping[str, int] = {"lp1": 88, "lp2": 47, "lp3": 47, "lp4": 117, "lp5": 164}
N_STEPS, N_AXES = 15, 6
AXES: tuple[str, ...] = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
DATA_ENV = "HHMM_UCI_DATA"
DEFAULT_RELATIVE = Path("..") / "shared" / "data" / "uci-robot-execution-failures"
REPO_ROOT = Path(__file__).resolve().parents[1]
# The checksums of the five files as published by UCI (shipped with the package, so that a folder holding
# just the downloaded files is verified too); a SHA256SUMS in the data folder takes precedence.
SHIPPED_CHECKSUMS = Path(__file__).resolve().with_name("uci_SHA256SUMS")
DOWNLOAD = ("the UCI Machine Learning Repository, 'Robot Execution Failures' (DOI 10.24432/C5M89N): "
            "lp1.data .. lp5.data")


class UCIDataError(ValueError):
    """The UCI data directory is missing, corrupted or malformed (message says where and why)."""


# ---- loading ---------------------------------------------------------------------------------------

def default_data_dir(data_dir: str | os.PathLike | None = None) -> Path | None:
    """The data directory: ``data_dir`` if given, else ``$HHMM_UCI_DATA``, else, in a source checkout
    (a ``pyproject.toml`` beside the packages), ``<repo>/../shared/data/uci-robot-execution-failures``;
    ``None`` for an installed package with neither (it has no folder of its own to look in)."""
    if data_dir is not None:
        return Path(data_dir)
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    if (REPO_ROOT / "pyproject.toml").is_file():
        return (REPO_ROOT / DEFAULT_RELATIVE).resolve()
    return None


def trace_id(trace: np.ndarray) -> str:
    """Identity hash of one ``[15, 6]`` trace (SHA-256 of its int64 readings, 16 hex digits)."""
    a = np.ascontiguousarray(np.asarray(trace, np.int64))
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


def read_checksums(data_dir: Path) -> dict[str, str]:
    """``{file: sha256}`` from ``data_dir/SHA256SUMS``, else from the checksums shipped with the package."""
    path = data_dir / "SHA256SUMS"
    if not path.is_file():
        path = SHIPPED_CHECKSUMS
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2 or len(parts[0]) != 64:
            raise UCIDataError(f"{path}:{i}: expected '<sha256>  <file>', got {line!r}")
        out[parts[1].lstrip("*")] = parts[0].lower()
    return out


def verify_checksums(data_dir: Path, files: Sequence[str]) -> None:
    """Raise :class:`UCIDataError` unless every file matches its SHA256SUMS entry."""
    sums = read_checksums(data_dir)
    for name in files:
        if name not in sums:
            raise UCIDataError(f"{data_dir / 'SHA256SUMS'}: no checksum listed for {name}; list it, or remove "
                               "the file to verify against the checksums of the UCI originals")
        got = hashlib.sha256((data_dir / name).read_bytes()).hexdigest()
        if got != sums[name]:
            raise UCIDataError(f"{data_dir / name}: checksum mismatch (sha256 {got[:16]}..., expected "
                               f"{sums[name][:16]}...); the file is corrupted or was edited; restore the "
                               f"original file from {DOWNLOAD}")


def parse_records(text: str, source: str = "<text>") -> list[tuple[str, np.ndarray]]:
    """Parse one ``lpN.data`` text into ``(label, [15, 6] int64)`` records.

    Format: a label line (no leading whitespace), then exactly 15 lines of 6
    integers separated by tabs, records separated by blank lines.
    """
    records: list[tuple[str, np.ndarray]] = []
    label, rows, label_line = None, [], 0

    def close(lineno):
        nonlocal label, rows
        if label is None:
            return
        if len(rows) != N_STEPS:
            raise UCIDataError(f"{source}:{label_line}: record {len(records) + 1} ({label!r}) has "
                               f"{len(rows)} sample lines, expected {N_STEPS}")
        records.append((label, np.asarray(rows, np.int64)))
        label, rows = None, []

    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            close(lineno)
            continue
        if not line[0].isspace():                      # a label line
            close(lineno)
            tok = line.strip()
            if not tok.replace("_", "").isalpha():
                raise UCIDataError(f"{source}:{lineno}: expected a class label, got {line!r}")
            label, label_line = tok, lineno
            continue
        if label is None:
            raise UCIDataError(f"{source}:{lineno}: sample line before any label line: {line!r}")
        fields = line.split()
        if len(fields) != N_AXES:
            raise UCIDataError(f"{source}:{lineno}: expected {N_AXES} integers (Fx Fy Fz Tx Ty Tz), "
                               f"got {len(fields)}: {line!r}")
        try:
            rows.append([int(f) for f in fields])
        except ValueError:
            raise UCIDataError(f"{source}:{lineno}: non-integer reading in {line!r}") from None
        if len(rows) > N_STEPS:
            raise UCIDataError(f"{source}:{lineno}: record {len(records) + 1} ({label!r}) has more than "
                               f"{N_STEPS} sample lines")
    close(None)
    if not records:
        raise UCIDataError(f"{source}: no records found")
    return records


@dataclasses.dataclass(frozen=True)
class UCIData:
    """All records, in file order.

    Attributes:
      traces: ``[N, 15, 6]`` int64 readings.
      labels: ``[N]`` str class labels.
      source: ``[N]`` str problem name (``"lp1"`` ..).
      ids: ``[N]`` str trace identity hashes (equal readings <=> equal id).
    """

    traces: np.ndarray
    labels: np.ndarray
    source: np.ndarray
    ids: np.ndarray

    def problem(self, name: str) -> "UCIData":
        keep = self.source == name
        return UCIData(self.traces[keep], self.labels[keep], self.source[keep], self.ids[keep])

    def __len__(self) -> int:
        return len(self.labels)


def load_uci(data_dir: str | os.PathLike | None = None, problems: Sequence[str] = PROBLEMS,
             verify: bool = True, check_counts: bool = True) -> UCIData:
    """Load (and by default verify) the UCI records of ``problems``.

    Raises :class:`UCIDataError` for a missing directory or file, a checksum
    mismatch, a malformed record, or (``check_counts``) a record count other
    than the published one.
    """
    d = default_data_dir(data_dir)
    if d is None:
        raise UCIDataError(f"no UCI data folder: pass --uci-data DIR or set ${DATA_ENV} (the data: {DOWNLOAD})")
    if not d.is_dir():
        raise UCIDataError(f"{d}: UCI data directory not found; pass --uci-data DIR or set ${DATA_ENV} "
                           f"(default: <repo>/{DEFAULT_RELATIVE})")
    files = [f"{p}.data" for p in problems]
    for f in files:
        if not (d / f).is_file():
            raise UCIDataError(f"{d / f}: file missing from the UCI data directory")
    if verify:
        verify_checksums(d, files)
    traces, labels, source = [], [], []
    for p, f in zip(problems, files):
        recs = parse_records((d / f).read_text(), source=str(d / f))
        if check_counts and p in EXPECTED_RECORDS and len(recs) != EXPECTED_RECORDS[p]:
            raise UCIDataError(f"{d / f}: {len(recs)} records, expected {EXPECTED_RECORDS[p]}")
        for lab, tr in recs:
            traces.append(tr)
            labels.append(lab)
            source.append(p)
    traces = np.stack(traces)
    ids = np.asarray([trace_id(t) for t in traces])
    return UCIData(traces, np.asarray(labels), np.asarray(source), ids)


def refinement_map(data: UCIData, coarse: str = "lp4", fine: str = "lp5") -> dict[str, str]:
    """The fine -> coarse label map read off the traces both problems share.

    Raises :class:`UCIDataError` if some fine label maps to two coarse labels,
    or a fine label has no shared trace.
    """
    c, f = data.problem(coarse), data.problem(fine)
    by_id: dict[str, set] = {}
    for i, lab in zip(c.ids, c.labels):
        by_id.setdefault(i, set()).add(lab)
    pairs: dict[str, set] = {}
    for i, lab in zip(f.ids, f.labels):
        if i in by_id:
            pairs.setdefault(lab, set()).update(by_id[i])
    out = {}
    for lab in sorted(set(f.labels)):
        got = pairs.get(lab, set())
        if len(got) != 1:
            raise UCIDataError(f"{fine} label {lab!r} refines {sorted(got) or 'no'} {coarse} labels on the "
                               "shared traces; expected exactly one")
        out[str(lab)] = str(next(iter(got)))
    return out


def shared_traces(data: UCIData) -> dict[str, int]:
    """Distinct traces shared by each pair of loaded problems (``"lp2/lp3": 46``, ...), non-zero only.

    Besides the README's LP2/LP3 (46) and LP4/LP5 (116), LP2 and LP3 also share
    45 traces with LP5, and LP5 holds two traces twice (one with two different
    labels); per-problem CV groups by trace id, so none of this leaks.
    """
    names = list(dict.fromkeys(data.source.tolist()))
    ids = {p: set(data.ids[data.source == p]) for p in names}
    out = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            n = len(ids[a] & ids[b])
            if n:
                out[f"{a}/{b}"] = n
    return out


# ---- discretisation --------------------------------------------------------------------------------

FEATURE_KINDS: tuple[str, ...] = ("components", "force_torque", "force_torque_diff")


def features(traces: np.ndarray, kind: str = "force_torque") -> tuple[np.ndarray, tuple[str, ...]]:
    """``[N, 15, F]`` float features of ``[N, 15, 6]`` readings and their names.

    ``components``: the six readings; ``force_torque``: plus ``|F|`` and ``|T|``
    (8); ``force_torque_diff``: plus the step-to-step change of each reading
    (``dFx`` .. ``dTz``, 0 at the first step; 14).
    """
    x = np.asarray(traces, np.float64)
    if kind == "components":
        return x, AXES
    if kind not in FEATURE_KINDS:
        raise ValueError(f"features: unknown kind {kind!r}; use one of {list(FEATURE_KINDS)}")
    fm = np.linalg.norm(x[..., :3], axis=-1, keepdims=True)
    tm = np.linalg.norm(x[..., 3:], axis=-1, keepdims=True)
    out, names = np.concatenate([x, fm, tm], -1), AXES + ("|F|", "|T|")
    if kind == "force_torque_diff":
        d = np.diff(x, axis=1, prepend=x[:, :1])
        out, names = np.concatenate([out, d], -1), names + tuple(f"d{a}" for a in AXES)
    return out, names


def _best_split(v: np.ndarray, cum: np.ndarray, lo: int, hi: int, min_leaf: int) -> tuple[float, int]:
    """Best Gini split of the sorted slice ``v[lo:hi]``: ``(impurity decrease x items, cut index)``."""
    i = np.arange(lo + min_leaf, hi - min_leaf + 1)
    i = i[v[i - 1] < v[np.minimum(i, len(v) - 1)]] if len(i) else i
    if len(i) == 0:
        return 0.0, -1
    left, right, node = cum[i] - cum[lo], cum[hi] - cum[i], cum[hi] - cum[lo]
    nl, nr, n = left.sum(1), right.sum(1), node.sum()
    gain = (n - (node ** 2).sum() / n) - (nl - (left ** 2).sum(1) / nl) - (nr - (right ** 2).sum(1) / nr)
    j = int(np.argmax(gain))
    return float(gain[j]), int(i[j])


def supervised_edges(values: np.ndarray, labels: np.ndarray, n_bins: int) -> np.ndarray:
    """Sorted interior cut points of one channel that best separate ``labels``.

    A best-first classification tree on the pooled values ``[n]`` with their
    traces' labels ``[n]`` (Gini impurity, at most ``n_bins`` leaves, leaves of
    at least 2% of the values, cuts midway between neighbouring values: the
    splits of scikit-learn's ``DecisionTreeClassifier(max_leaf_nodes=n_bins)``);
    fewer than ``n_bins - 1`` edges where no split lowers the impurity.
    """
    values = np.asarray(values, np.float64)
    order = np.argsort(values, kind="stable")
    v = values[order]
    codes = np.unique(np.asarray(labels), return_inverse=True)[1][order]
    cum = np.zeros((len(v) + 1, codes.max() + 1))
    cum[1:] = np.cumsum(np.eye(codes.max() + 1)[codes], 0)
    min_leaf = max(1, len(v) // 50)
    leaves = {(0, len(v)): _best_split(v, cum, 0, len(v), min_leaf)}
    edges = []
    while len(leaves) < n_bins:
        (lo, hi), (gain, i) = max(leaves.items(), key=lambda kv: kv[1][0])
        if gain <= 1e-12 or i < 0:
            break
        del leaves[(lo, hi)]
        edges.append((v[i - 1] + v[i]) / 2)
        leaves[(lo, i)] = _best_split(v, cum, lo, i, min_leaf)
        leaves[(i, hi)] = _best_split(v, cum, i, hi, min_leaf)
    return np.sort(np.asarray(edges, np.float64))


THRESHOLDS: tuple[str, ...] = ("quantile", "supervised")


@dataclasses.dataclass
class Discretiser:
    """Per-feature bins, fitted on training traces only (see the module docstring).

    Attributes:
      n_bins: symbols per channel (>= 2).
      kind: feature set (:data:`FEATURE_KINDS`).
      thresholds: ``"quantile"`` (edges at the pooled quantiles ``1/n .. (n-1)/n``)
        or ``"supervised"`` (:func:`supervised_edges`, needs the labels).
      edges: after :meth:`fit`, one sorted array of interior cut points per channel.
      fitted_ids: trace ids of the traces it was fitted on (audit trail for leakage tests).
    """

    n_bins: int = 4
    kind: str = "force_torque"
    thresholds: str = "quantile"
    edges: list | None = None
    names: tuple[str, ...] = ()
    fitted_ids: frozenset = frozenset()

    def fit(self, traces: np.ndarray, ids: Sequence[str] | None = None,
            labels: Sequence[str] | None = None) -> "Discretiser":
        """Fit on ``[N, 15, 6]`` training readings (``labels [N]`` for supervised thresholds)."""
        if self.n_bins < 2:
            raise ValueError(f"n_bins: need >= 2 symbols per channel, got {self.n_bins}")
        if self.thresholds not in THRESHOLDS:
            raise ValueError(f"thresholds: unknown {self.thresholds!r}; use one of {list(THRESHOLDS)}")
        x, self.names = features(traces, self.kind)
        flat = x.reshape(-1, x.shape[-1])
        if self.thresholds == "quantile":
            qs = np.arange(1, self.n_bins) / self.n_bins
            self.edges = [np.unique(np.quantile(flat[:, c], qs)) for c in range(flat.shape[1])]
        else:
            if labels is None or len(labels) != len(x):
                raise ValueError("labels: supervised thresholds need one label per training trace")
            lab = np.repeat(np.asarray(labels), x.shape[1])
            self.edges = [supervised_edges(flat[:, c], lab, self.n_bins) for c in range(flat.shape[1])]
        self.fitted_ids = frozenset(ids) if ids is not None else frozenset()
        return self

    def transform(self, traces: np.ndarray) -> np.ndarray:
        """``[N, 15, C]`` int symbols in ``0 .. n_bins - 1``."""
        if self.edges is None:
            raise RuntimeError("Discretiser.transform before fit")
        x, _ = features(traces, self.kind)
        out = np.stack([np.searchsorted(e, x[..., c], side="right") for c, e in enumerate(self.edges)], -1)
        return out.astype(np.int8)

    @property
    def n_channels(self) -> int:
        return len(features(np.zeros((1, N_STEPS, N_AXES)), self.kind)[1])


# ---- grouped, stratified cross-validation ---------------------------------------------------------

def grouped_stratified_folds(labels: Sequence[str], groups: Sequence[str], n_folds: int,
                             seed: int) -> list[np.ndarray]:
    """Test-index arrays of ``n_folds`` folds; all items of a group share a fold.

    Groups are shuffled with ``seed``, taken largest first, and each goes to the
    fold that currently holds the fewest items of the group's (majority) label,
    ties to the smaller fold, then at random: class proportions stay close to
    the whole where the group sizes allow.
    """
    labels, groups = np.asarray(labels), np.asarray(groups)
    rng = np.random.default_rng(seed)
    uniq = list(dict.fromkeys(groups.tolist()))
    if n_folds < 2 or n_folds > len(uniq):
        raise ValueError(f"n_folds: need 2 <= n_folds <= {len(uniq)} distinct groups, got {n_folds}")
    order = rng.permutation(len(uniq))
    members = {g: np.flatnonzero(groups == g) for g in uniq}
    order = sorted(order, key=lambda i: -len(members[uniq[i]]))   # stable: shuffled within a size
    classes = sorted(set(labels.tolist()))
    per_class = np.zeros((n_folds, len(classes)))
    size = np.zeros(n_folds)
    assign = {}
    for i in order:
        g = uniq[i]
        labs, counts = np.unique(labels[members[g]], return_counts=True)
        c = classes.index(labs[np.argmax(counts)])
        key = np.lexsort((rng.random(n_folds), size, per_class[:, c]))
        f = int(key[0])
        assign[g] = f
        for lab in labels[members[g]]:
            per_class[f, classes.index(lab)] += 1
        size[f] += len(members[g])
    fold_of = np.asarray([assign[g] for g in groups])
    return [np.flatnonzero(fold_of == f) for f in range(n_folds)]


# ---- flat plans (on learning.flat.flat_spec) and EM -----------------------------------------------

#: Plans per batch at least: with sizes 16, 32, 64, 128 only, the study's fits and scores share a few
#: compiled EM loops and filters per (channels, symbols); larger pads cost compute on tiny classes.
PAD_PLANS = 16


def make_batch(symbols: np.ndarray, spec, pad_to: int | None = None):
    """One flat plan per trace (``[N, 15, C]`` symbols), padded to ``pad_to`` plans (default: the
    next power of two, at least :data:`PAD_PLANS`)."""
    from hhmm_jax.batch import Action, Plan, bucket, build_batch
    N, T, C = symbols.shape
    plans = [Plan((), (Action("move_to_loc", "dest", 0, T),), s[:, None, :]) for s in symbols]
    B = pad_to or max(PAD_PLANS, bucket(N, 8))
    return build_batch(plans, spec, shape=(B, bucket(T, 8), 4, 4))


def init_params(spec, symbols: np.ndarray, rng: np.random.Generator, pseudo: float = 1.0):
    """A symmetry-broken start for EM: empirical symbol frequencies, perturbed per ``z``."""
    from hhmm_jax.params import HHMMParams
    C, V = spec.n_channels, spec.n_symbols_max
    emission = np.zeros((1, C, 2, V))
    for c in range(C):
        freq = np.bincount(symbols[..., c].ravel().astype(np.int64), minlength=V)[:V] + pseudo
        freq = freq / freq.sum()
        for z in range(2):
            e = freq * rng.dirichlet(np.full(V, 5.0)) * V
            emission[0, c, z] = e / e.sum()
    pi_up = np.array([[0.5, 0.5]])
    A_up = np.array([[[0.9, 0.1], [0.1, 0.9]]])
    pi_low = rng.dirichlet([3.0, 3.0], size=(1, 2))
    A_low = np.stack([rng.dirichlet([4.0, 1.0]), rng.dirichlet([1.0, 4.0])])  # sticky-ish per u
    A_low = np.stack([A_low, rng.dirichlet([2.0, 2.0], size=2)])[None]
    return HHMMParams(pi_up, A_up, pi_low, A_low, emission, np.array([0.5]), np.asarray(0.0))


def _fit_em(p0, batch, spec, n_iter, pseudo: float = 0.5):
    """MAP EM (:func:`learning.em.fit_em`): ``(params, log-likelihood history + final)``."""
    import jax.numpy as jnp
    from learning.em import fit_em
    res = fit_em(p0, batch, spec, tol=1e-5, max_iter=n_iter, prior=pseudo, dtype=jnp.float64)
    params = type(p0)(*(np.asarray(x) for x in res.params))
    hist = np.asarray(res.log_likelihood)
    hist = hist[np.isfinite(hist)]
    return params, np.r_[hist, float(res.final_log_likelihood)]


def fit_class_model(symbols: np.ndarray, spec, rng: np.random.Generator, n_iter: int,
                    pad_to: int | None = None):
    """EM-fitted parameters for one class from its ``[N, 15, C]`` training symbols.

    Returns ``(params, info)``; ``info`` says which EM ran and its log-likelihood trace.
    """
    batch = make_batch(symbols, spec, pad_to)
    p0 = init_params(spec, symbols, rng)
    params, ll = _fit_em(p0, batch, spec, n_iter)
    return params, {"em": "learning.em", "loglik": [float(x) for x in np.atleast_1d(ll)]}


def score(params_by_class: Mapping[str, object], symbols: np.ndarray, spec) -> np.ndarray:
    """``[N, K]`` log-likelihoods of each trace under each class model (``filter_exact``)."""
    import jax.numpy as jnp
    from hhmm_jax.inference import filter_exact
    batch = make_batch(symbols, spec)
    N = len(symbols)
    cols = []
    for c, p in params_by_class.items():
        f = filter_exact(p, batch, dtype=jnp.float64)
        cols.append(np.asarray(f.log_likelihood)[:N])
    return np.stack(cols, -1)


# ---- metrics -----------------------------------------------------------------------------------------

def wilson_interval(k: int, n: int) -> tuple[float, float]:
    """95% Wilson interval of ``k / n`` (:func:`experiments.metrics.wilson_interval`); ``(0, 1)`` when ``n == 0``."""
    from experiments.metrics import wilson_interval as wilson
    return (0.0, 1.0) if n <= 0 else wilson(k, n)


def classification_report(y_true: Sequence[str], y_pred: Sequence[str],
                          classes: Sequence[str]) -> dict:
    """Per-class precision / recall / F1 / support, confusion matrix (rows true), accuracy + Wilson CI."""
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    idx = {c: i for i, c in enumerate(classes)}
    cm = np.zeros((len(classes), len(classes)), np.int64)
    for t, p in zip(y_true, y_pred):
        cm[idx[t], idx[p]] += 1
    per = {}
    for i, c in enumerate(classes):
        tp, sup, pred = cm[i, i], cm[i].sum(), cm[:, i].sum()
        prec = tp / pred if pred else 0.0
        rec = tp / sup if sup else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        per[c] = {"precision": float(prec), "recall": float(rec), "f1": float(f1), "support": int(sup)}
    n, k = int(cm.sum()), int(np.trace(cm))
    lo, hi = wilson_interval(k, n)
    present = [c for c in classes if per[c]["support"] > 0]
    return {"accuracy": k / n if n else 0.0, "accuracy_ci95": [lo, hi], "n": n, "correct": k,
            "macro_f1": float(np.mean([per[c]["f1"] for c in present])) if present else 0.0,
            "per_class": per, "classes": list(classes), "confusion": cm.tolist()}


# ---- our classifier: per-class HMMs on discretised readings ---------------------------------------

@dataclasses.dataclass(frozen=True)
class HMMConfig:
    """One setting of our classifier: symbols per channel, feature set, how edges are cut."""

    n_bins: int = 4
    features: str = "force_torque"
    thresholds: str = "quantile"

    @property
    def name(self) -> str:
        return f"{self.features}/{self.thresholds}/{self.n_bins}"


#: The study's original setting ("ours, current").
CURRENT = HMMConfig()


def candidate_grid(bins: Sequence[int] = (4, 6, 8),
                   feature_kinds: Sequence[str] = ("force_torque", "force_torque_diff"),
                   thresholds: Sequence[str] = THRESHOLDS) -> list[HMMConfig]:
    """All combinations, simplest first (fewer bins, quantile edges, fewer features): ties go to it."""
    for b in bins:
        if b < 2:
            raise ValueError(f"bins: need >= 2 symbols per channel, got {b}")
    return [HMMConfig(b, f, t) for b in bins for t in thresholds for f in feature_kinds]


def _log_prior(train_labels: np.ndarray, classes: Sequence[str]) -> np.ndarray:
    counts = np.asarray([(train_labels == c).sum() for c in classes], np.float64)
    return np.log((counts + 1) / (counts.sum() + len(classes)))


def _fit_classes(sym_train, lab_train, classes, spec, rng, n_iter, n_restarts, info_sink):
    """Per-class EM (best of ``n_restarts`` by final log-likelihood); ``None`` for an absent class."""
    out = {}
    for c in classes:
        s = sym_train[lab_train == c]
        if len(s) == 0:
            out[c] = None
            continue
        best = None
        for _ in range(n_restarts):
            p, info = fit_class_model(s, spec, rng, n_iter)
            if best is None or info["loglik"][-1] > best[1]["loglik"][-1]:
                best = (p, info)
        out[c] = best[0]
        if info_sink is not None:
            info_sink.append({"class": c, "n_train": int(len(s)), **best[1]})
    return out


def _scores(models, sym, spec, classes):
    present = {c: p for c, p in models.items() if p is not None}
    ll = np.full((len(sym), len(classes)), -np.inf)
    if present:
        got = score(present, sym, spec)
        for j, c in enumerate(present):
            ll[:, list(classes).index(c)] = got[:, j]
    return ll


def hmm_fit_score(train_traces: np.ndarray, train_labels: np.ndarray, train_ids: Sequence[str],
                  test_traces: np.ndarray, classes: Sequence[str], cfg: HMMConfig,
                  rng: np.random.Generator, n_iter: int = 25, n_restarts: int = 1,
                  info_sink: list | None = None) -> tuple[np.ndarray, Discretiser]:
    """Fit our classifier on the training traces only and score the test traces.

    Args:
      train_traces: ``[N, 15, 6]``; train_labels: ``[N]``; train_ids: ``[N]`` trace ids.
      test_traces: ``[M, 15, 6]``.
      classes: the ``K`` class labels (columns; a class absent from training scores ``-inf``).
    Returns:
      ``([M, K] log p(y | class) + log prior, the fitted discretiser)``.
    """
    from learning.flat import flat_spec
    train_labels = np.asarray(train_labels)
    disc = Discretiser(cfg.n_bins, cfg.features, cfg.thresholds).fit(train_traces, train_ids, train_labels)
    spec = flat_spec(cfg.n_bins, disc.names)
    models = _fit_classes(disc.transform(train_traces), train_labels, classes, spec, rng, n_iter,
                          n_restarts, info_sink)
    ll = _scores(models, disc.transform(test_traces), spec, classes)
    return ll + _log_prior(train_labels, classes), disc


def select_hmm_config(traces: np.ndarray, labels: np.ndarray, ids: np.ndarray,
                      candidates: Sequence[HMMConfig], classes: Sequence[str], n_inner: int, seed: int,
                      rng: np.random.Generator, n_iter: int = 25,
                      n_restarts: int = 1) -> tuple[HMMConfig, dict[str, float]]:
    """Nested selection: the candidate with the best accuracy over ``n_inner`` grouped folds of the
    given (training) traces; ties go to the earlier candidate. Sees nothing but its arguments.

    Returns ``(best, {candidate name: inner accuracy})``.
    """
    labels, ids = np.asarray(labels), np.asarray(ids)
    if len(candidates) == 1:
        return candidates[0], {}
    folds = grouped_stratified_folds(labels, ids, n_inner, seed)
    names = np.asarray(classes)
    acc: dict[str, float] = {}
    for cfg in candidates:
        correct = 0
        for test in folds:
            train = np.setdiff1d(np.arange(len(labels)), test)
            ll, _ = hmm_fit_score(traces[train], labels[train], ids[train], traces[test], classes, cfg, rng,
                                  n_iter, n_restarts)
            correct += int((names[ll.argmax(1)] == labels[test]).sum())
        acc[cfg.name] = correct / len(labels)
    best = max(candidates, key=lambda c: acc[c.name])
    return best, acc


def _plot_confusion(rep: dict, title: str, path: Path) -> None:
    from matplotlib.figure import Figure  # no pyplot, no backend switch: importers keep theirs
    cm = np.asarray(rep["confusion"])
    k = len(rep["classes"])
    fig = Figure(figsize=(1.2 * k + 2.5, 1.1 * k + 2))
    ax = fig.add_subplot()
    ax.imshow(cm, cmap="Blues")
    ax.set_xticks(range(k), rep["classes"], rotation=45, ha="right")
    ax.set_yticks(range(k), rep["classes"])
    for i in range(k):
        for j in range(k):
            ax.text(j, i, str(cm[i, j]), ha="center", va="center",
                    color="white" if cm[i, j] > cm.max() / 2 else "black")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    fig.tight_layout()
    from hhmm_jax.fileio import atomic_save_figure
    atomic_save_figure(fig, path, dpi=110)
