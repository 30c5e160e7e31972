"""Plots for the evaluation report and the notebooks (matplotlib).

Every function takes arrays (plus labels) and an optional ``ax``, draws on
``ax`` (or on a new :class:`matplotlib.figure.Figure` when ``ax`` is None)
and returns the figure.  No pyplot state is touched and no backend is
selected, so the figures display inline in a notebook and save anywhere;
:func:`save_png` writes one atomically.  Inputs are plain arrays so the
functions also work on results read back from JSON.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from hhmm_jax.fileio import atomic_save_figure

DPI = 110


def _figure_axes(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    """``(figure, ax)``: ``ax``'s figure, or a new tight-layout figure of ``figsize`` inches and its axes."""
    if ax is not None:
        return ax.figure.figure, ax  # .figure of a SubFigure is its root Figure
    fig = Figure(figsize=figsize, layout="tight")
    return fig, fig.add_subplot()


def save_png(fig: Figure, out_path) -> Path:
    """Write ``fig`` as a PNG at :data:`DPI` to ``out_path`` (atomically, parent folders made)."""
    path = Path(out_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_save_figure(fig, path, dpi=DPI, format="png")


def png_bytes(fig: Figure) -> bytes:
    """``fig`` as PNG bytes at :data:`DPI` (for a report that embeds it without writing a file)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def plot_reliability_diagram(
    bins_by_method: Mapping[str, Mapping[str, Sequence[float]]],
    *,
    title: str = "Reliability of P(model faulty)",
    ax: Axes | None = None,
    count_ax: Axes | None = None,
) -> Figure:
    """Reliability diagram, one line per method, with a bin-count panel.

    Args:
      bins_by_method: ``{method: bins}`` where ``bins`` has ``mean_confidence
        [B]``, ``fraction_positive [B]`` (NaN / None for empty bins),
        ``count [B]`` and optionally ``bin_edges [B+1]`` and ``ece`` (as from
        ``metrics.reliability_bins``).
      ax, count_ax: axes for the diagram and the bin counts; with ``ax`` None a
        new figure holds both, with ``ax`` given the counts are drawn only on a
        given ``count_ax``.
    """
    if ax is None:
        fig = Figure(figsize=(6.0, 6.4), layout="tight")
        ax, count_ax = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    fig = ax.figure.figure
    ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="perfectly calibrated")
    n_methods = max(len(bins_by_method), 1)
    for i, (method, bins) in enumerate(bins_by_method.items()):
        conf = np.array(bins["mean_confidence"], dtype=float)
        freq = np.array(bins["fraction_positive"], dtype=float)
        count = np.array(bins["count"], dtype=float)
        edges = np.array(bins.get("bin_edges", np.linspace(0, 1, count.size + 1)), dtype=float)
        ece = bins.get("ece")
        label = method if ece is None else f"{method} (ECE {float(ece):.3f})"
        ok = np.isfinite(conf) & np.isfinite(freq)
        ax.plot(conf[ok], freq[ok], marker="o", markersize=4, linewidth=1.5, label=label)
        if count_ax is not None:
            width = np.diff(edges) / n_methods
            count_ax.bar(edges[:-1] + i * width, count, width=width, align="edge", label=method)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("observed fraction faulty")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    if count_ax is None:
        ax.set_xlabel("predicted probability (bin mean)")
        return fig
    count_ax.set_yscale("symlog", linthresh=1)
    count_ax.set_xlabel("predicted probability (bin mean)")
    count_ax.set_ylabel("pairs per bin")
    count_ax.grid(alpha=0.3)
    return fig


def plot_threshold_curves(
    thetas: Sequence[float],
    curves: Mapping[str, Sequence[float]],
    *,
    ylabel: str = "exact-match accuracy of the isolated set",
    title: str = "Accuracy against the threshold theta",
    marked_theta: float | None = None,
    ax: Axes | None = None,
) -> Figure:
    """One line per method of a metric against the threshold.

    Args:
      thetas: ``[K]`` thresholds.
      curves: ``{method: [K] values}`` (NaN gaps allowed).
      marked_theta: draws a vertical line at the threshold the report uses.
      ax: the axes to draw on (None: a new figure).
    """
    fig, ax = _figure_axes(ax, (6.4, 4.2))
    x = np.asarray(thetas, dtype=float)
    for method, values in curves.items():
        ax.plot(x, np.array(values, dtype=float), linewidth=1.6, label=method)
    if marked_theta is not None:
        ax.axvline(marked_theta, color="0.4", linestyle=":", linewidth=1, label=f"theta = {marked_theta:g}")
    ax.set_xlim(float(x.min()), float(x.max()))
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("threshold theta")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def plot_confusion_matrix(
    matrix,
    labels: Sequence[str],
    *,
    title: str = "True fault type x top-ranked fault type",
    normalise_rows: bool = True,
    ax: Axes | None = None,
) -> Figure:
    """Heatmap of a confusion matrix ``[L, L]`` (rows true, columns predicted).

    Colours show row fractions when ``normalise_rows`` (each true type sums
    to 1); the cells are annotated with the raw counts.  ``ax``: the axes to
    draw on (None: a new figure); the colour bar takes room from it.
    """
    counts = np.asarray(matrix, dtype=float)
    if counts.shape != (len(labels), len(labels)):
        raise ValueError("matrix must be [L, L] with L = len(labels)")
    shown = counts
    if normalise_rows:
        totals = counts.sum(axis=1, keepdims=True)
        shown = np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)
    size = 1.6 + 0.75 * len(labels)
    fig, ax = _figure_axes(ax, (size + 1.2, size))
    image = ax.imshow(shown, cmap="Blues", vmin=0, vmax=1 if normalise_rows else None)
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04,
                 label="fraction of the row" if normalise_rows else "cases")
    ax.set_xticks(range(len(labels)), labels=[str(x) for x in labels], rotation=40, ha="right")
    ax.set_yticks(range(len(labels)), labels=[str(x) for x in labels])
    ax.set_xlabel("top-ranked (predicted) fault type")
    ax.set_ylabel("true fault type")
    ax.set_title(title)
    threshold = 0.5 * (shown.max() if shown.size else 1)
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            ax.text(j, i, f"{int(counts[i, j])}", ha="center", va="center", fontsize=8,
                    color="white" if shown[i, j] > threshold else "black")
    return fig


def plot_accuracy_bars(
    values,
    ci_low,
    ci_high,
    group_labels: Sequence[str],
    series_labels: Sequence[str],
    *,
    ylabel: str = "accuracy",
    title: str = "Top-1 / top-k accuracy (95% Wilson interval)",
    ax: Axes | None = None,
) -> Figure:
    """Grouped bars with confidence-interval error bars.

    Args:
      values, ci_low, ci_high: ``[G, S]`` estimates and interval ends (NaN =
        not available: no bar).  E.g. groups = methods and series = "top-1",
        "top-3"; or groups = fault types and series = methods.
      group_labels: ``[G]`` names on the x axis.
      series_labels: ``[S]`` legend entries.
      ax: the axes to draw on (None: a new figure).
    """
    est = np.array(values, dtype=float)
    low = np.array(ci_low, dtype=float)
    high = np.array(ci_high, dtype=float)
    G, S = est.shape
    if low.shape != est.shape or high.shape != est.shape or len(group_labels) != G or len(series_labels) != S:
        raise ValueError("values, ci_low, ci_high must be [G, S] matching the labels")
    fig, ax = _figure_axes(ax, (max(5.0, 1.1 * G * max(S, 1) * 0.55 + 2.5), 4.2))
    width = 0.8 / max(S, 1)
    x = np.arange(G)
    for s in range(S):
        pos = x - 0.4 + (s + 0.5) * width
        height = np.nan_to_num(est[:, s])
        err = np.vstack([np.clip(est[:, s] - low[:, s], 0, None), np.clip(high[:, s] - est[:, s], 0, None)])
        err = np.nan_to_num(err)
        ax.bar(pos, height, width=width * 0.95, label=series_labels[s],
               yerr=err, capsize=3, error_kw={"linewidth": 1})
    ax.set_xticks(x, labels=[str(g) for g in group_labels], rotation=20 if G > 4 else 0,
                  ha="right" if G > 4 else "center")
    ax.set_ylim(0, 1.18)  # head room for the legend above the bars
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(S, 4), loc="upper center")
    return fig


def plot_posterior_timeline(
    probs,
    model_names: Sequence[str],
    action_starts: Sequence[int],
    action_labels: Sequence[str],
    action_status: Sequence[str],
    *,
    theta: float | None = None,
    title: str = "Posterior P(u = faulty) against observation step",
    ax: Axes | None = None,
) -> Figure:
    """The paper's Figure 3: each failure model's P(u = faulty) over the steps.

    Args:
      probs: ``[T, M]`` probability per observation step and model.
      model_names: ``[M]`` legend entries.
      action_starts: ``[A]`` first step of each action (increasing).
      action_labels: ``[A]`` e.g. "pick_up(B)".
      action_status: ``[A]`` "s" (succeeded) or "f" (failed); drawn as
        "pick_up(B) f" above each action, failed actions shaded.
      theta: optional isolation threshold, drawn as a dashed line.
      ax: the axes to draw on (None: a new figure).
    """
    p = np.asarray(probs, dtype=float)
    if p.ndim != 2 or p.shape[1] != len(model_names):
        raise ValueError("probs must be [T, M] with M = len(model_names)")
    if not (len(action_starts) == len(action_labels) == len(action_status)):
        raise ValueError("action_starts, action_labels and action_status must have equal lengths")
    T = p.shape[0]
    steps = np.arange(T)
    fig, ax = _figure_axes(ax, (max(7.0, min(16.0, 0.12 * T + 5)), 4.4))
    for j, name in enumerate(model_names):
        ax.plot(steps, p[:, j], linewidth=1.6, label=str(name))
    ends = list(action_starts[1:]) + [T]
    for start, end, label, status in zip(action_starts, ends, action_labels, action_status):
        ax.axvline(start - 0.5, color="0.35", linewidth=0.8)
        if str(status).lower().startswith("f"):
            ax.axvspan(start - 0.5, end - 0.5, color="tab:red", alpha=0.08)
        ax.text((start + end - 1) / 2.0, 1.03, f"{label} {status}", ha="center", va="bottom",
                fontsize=8, rotation=0 if len(action_starts) <= 6 else 30,
                transform=ax.get_xaxis_transform(), clip_on=False)
    if theta is not None:
        ax.axhline(theta, color="0.3", linestyle="--", linewidth=1, label=f"theta = {theta:g}")
    ax.set_xlim(-0.5, T - 0.5)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("observation step")
    ax.set_ylabel("P(u = faulty)")
    ax.set_title(title, pad=28)
    ax.grid(alpha=0.25)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return fig


def plot_state_counts(
    labels: Sequence[str],
    with_relations: Sequence[float],
    without_relations: Sequence[float],
    *,
    ylabel: str = "number of joint hidden states",
    title: str = "Joint states with and without the relation table (cf. Table 2)",
    log_scale: bool = True,
    ax: Axes | None = None,
) -> Figure:
    """Table-2-like grouped bars: state counts with / without relations.

    Args:
      labels: ``[G]`` scenarios (e.g. actions or plan sizes).
      with_relations, without_relations: ``[G]`` counts.
      log_scale: counts grow exponentially without relations, so log y.
      ax: the axes to draw on (None: a new figure).
    """
    with_r = np.asarray(with_relations, dtype=float)
    without_r = np.asarray(without_relations, dtype=float)
    G = len(labels)
    if with_r.shape != (G,) or without_r.shape != (G,):
        raise ValueError("with_relations and without_relations must have len(labels) entries")
    fig, ax = _figure_axes(ax, (max(5.5, 0.9 * G + 2.5), 4.2))
    x = np.arange(G)
    bars_w = ax.bar(x - 0.2, with_r, width=0.4, label="with relations")
    bars_wo = ax.bar(x + 0.2, without_r, width=0.4, label="without relations")
    for bars in (bars_w, bars_wo):
        ax.bar_label(bars, labels=[f"{v:.4g}" for v in bars.datavalues], fontsize=7, padding=2)
    if log_scale:
        ax.set_yscale("log")
    ax.set_xticks(x, labels=[str(g) for g in labels], rotation=20 if G > 5 else 0,
                  ha="right" if G > 5 else "center")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def plot_em_history(
    log_likelihood: Sequence[float],
    *,
    title: str = "EM log-likelihood per iteration",
    ax: Axes | None = None,
) -> Figure:
    """A small line chart of EM's log-likelihood ``[I]`` against the iteration (0 = the start).

    Args:
      log_likelihood: ``[I]`` total log-likelihood of the training traces after each iteration.
      ax: the axes to draw on (None: a new, small figure).
    """
    ll = np.asarray(log_likelihood, dtype=float)
    if ll.ndim != 1 or ll.size == 0:
        raise ValueError("log_likelihood must be a non-empty [I] sequence")
    fig, ax = _figure_axes(ax, (5.6, 2.6))
    ax.plot(np.arange(ll.size), ll, marker="o", markersize=3, linewidth=1.4)
    ax.set_xlabel("EM iteration")
    ax.set_ylabel("log-likelihood")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if ll.size > 1:
        ax.set_xlim(0, ll.size - 1)
    return fig
