"""EM levers against counted and hand-set CPTs on the fleet's held-out failures (issue 16, item 2).

For each fleet (a run folder of ``hhmm-fi run``: its ``traces_train.npz``,
``traces_heldout.npz`` and ``traces_labelled.npz``), every lever setting of
:data:`SETTINGS` learns CPTs by EM on the *unlabelled* training plans (from
the hand-set CPTs), the held-out failures are isolated with the exact method
(``experiments.methods``), and its top-1 is compared with counted CPTs
(supervised, on the labelled fleet, as the main job) and the hand-set CPTs:
paired differences over the same cases with percentile-bootstrap intervals.
Semi-supervised EM labels a random 1 %, 10 % or 100 % of the training plans.

The best setting is chosen on training data only, by two criteria: the
top-1 on the labelled fleet's failures (the labelled fleet is the main job's
training data for counting; its plans are not held out) and the log-likelihood
of a quarter of the training plans held back from a fit on the other three
quarters (unsupervised). The held-out failures never choose.

Usage::

    PYTHONPATH=$PWD python benchmarks/em_levers.py --runs runs/mjx0 runs/mjx1 ... \\
        --out benchmarks/results/em_levers_cpu
    PYTHONPATH=$PWD python benchmarks/em_levers.py --model-seeds 0 1 --out /tmp/em_levers_model

``--model-seeds`` simulates cpu-preset fleets from the model's own sampler
instead (for development). ``--cache DIR`` keeps each fleet's results (per-case
hits and CPT rows included) so that adding fleets refits only the new ones.
Writes ``OUT.json`` (schema ``em_levers``, version 2: the summary, ECE included, and each
fleet's figures) and ``OUT.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from experiments import metrics as M
from experiments.methods import METHODS, evaluation_cases
from experiments.pipeline import RunConfig, learn, simulate_traces
from hhmm_jax.fileio import atomic_write_json, atomic_write_text
from hhmm_jax.inference import filter_exact
from hhmm_jax.params import HHMMParams, default_params
from hhmm_jax.provenance import environment_info
from hhmm_jax.spec import paper_spec
from hhmm_jax.traces import Traces, load_traces
from learning.em import DirichletPrior, fit_em, label_fraction
from hhmm_jax.params import CPT_FIELDS

SCHEMA, VERSION = "em_levers", 2
MAX_ITER, TOL = 40, 1e-5          # the cpu preset's EM iterations; the tolerance of em_levers_fleet.md (--tol)
FLAT = 1.0                         # the main job's flat pseudo-count (prior=1.0)
LOWER = ("pi_low", "A_low")


class Setting(NamedTuple):
    """One lever setting: ``fit_em`` keyword arguments, and the labelled fraction of the training plans."""

    name: str
    kwargs: dict
    fraction: float = 0.0
    note: str = ""


def _centred(s, **strength):
    return DirichletPrior(strength=strength or s, flat=FLAT)


SETTINGS: tuple[Setting, ...] = (
    Setting("em_flat1", {"prior": FLAT}, note="the main job before issue 16: flat pseudo-count 1 (now: centred_tied = tie_lower_centred_100)"),
    Setting("em_ml", {"prior": None}, note="maximum likelihood"),
    *(Setting(f"centred_{s:g}", {"prior": _centred(float(s))}, note=f"Dirichlet centred on the hand-set "
              f"CPTs, {s:g} pseudo-counts per row (+1 flat)") for s in (10, 100, 1000, 10000)),
    *(Setting(f"centred_upper_{s:g}", {"prior": _centred(None, pi_up=float(s), A_up=float(s))},
              note=f"centred prior on pi_up and A_up only, {s:g} per row") for s in (100, 1000, 10000)),
    Setting("centred_emission_1000", {"prior": _centred(None, emission=1000.0)},
            note="centred prior on the emissions only, 1000 per row"),
    *(Setting(f"centred_{s:g}", {"prior": _centred(float(s))}) for s in (30, 300)),
    Setting("tie_lower", {"prior": FLAT, "tie": LOWER}, note="pi_low and A_low shared by all groups"),
    *(Setting(f"tie_lower_centred_{s:g}", {"prior": _centred(float(s)), "tie": LOWER},
              note=f"pi_low, A_low shared; centred prior, {s:g} per row (+1 flat)") for s in (10, 30, 100, 300)),
    Setting("tie_transitions_centred_100", {"prior": _centred(100.0), "tie": ("A_up",) + LOWER},
            note="A_up, pi_low, A_low shared; centred prior, 100 per row"),
    Setting("restarts_4", {"prior": FLAT, "restarts": 4}, note="best log posterior of the init and 4 draws"),
    Setting("restarts_4_centred_100", {"prior": _centred(100.0), "restarts": 4}),
    Setting("noisy_or", {"prior": FLAT, "noisy_or": True},
            note="cause strengths and leak from the statuses (changes exact+detection only)"),
    *(Setting(f"semi_{int(f * 100)}pct", {"prior": FLAT}, fraction=f, note=f"{f:.0%} of the training plans "
              "labelled (clamped)") for f in (0.01, 0.1, 1.0)),
    *(Setting(f"semi_{int(f * 100)}pct_tie_lower_centred_100", {"prior": _centred(100.0), "tie": LOWER}, fraction=f)
      for f in (0.01, 0.1, 1.0)),
    # appended (not beside its relatives) so that the earlier settings keep their index, hence their PRNG keys
    Setting("tie_lower_centred_100_noisy_or", {"prior": _centred(100.0), "tie": LOWER, "noisy_or": True},
            note="tie_lower_centred_100 with cause strengths and leak learned from the statuses"),
    *(Setting(f"tie_lower_centred_{s:g}_noisy_or", {"prior": _centred(float(s)), "tie": LOWER, "noisy_or": True},
              note=f"tie_lower_centred_{s:g} with cause strengths and leak learned from the statuses")
      for s in (10, 30, 300)),
)
"""The lever settings measured (every EM starts from the hand-set CPTs)."""

BASES = ("hand", "counted", "em_from_counted")
"""Always measured: the hand-set and counted CPTs, and EM started from the counted CPTs."""

METRIC_METHODS = ("exact", "exact_detection")
"""The posteriors measured, by their keys in the results: the plain filter and the failure-conditioned
posterior before the main job's Platt map (the registry's ``exact_detection_raw``: these runs compare
the EM settings, not the recalibration fitted after them)."""
REGISTRY_NAME = {"exact": "exact", "exact_detection": "exact_detection_raw"}
UNLABELLED = tuple(s.name for s in SETTINGS if s.fraction == 0)
"""Settings that learn from unlabelled plans only: the candidates for the default."""


def select_settings(names: str | None) -> tuple[Setting, ...]:
    """The settings named in a comma-separated ``names`` (``None``: all), in :data:`SETTINGS` order."""
    if names is None:
        return SETTINGS
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    valid = [s.name for s in SETTINGS]
    unknown = [n for n in wanted if n not in valid]
    if unknown or not wanted:
        raise SystemExit(f"--settings: unknown setting(s) {', '.join(unknown) or '(none given)'}; "
                         f"valid: {', '.join(valid)}")
    return tuple(s for s in SETTINGS if s.name in wanted)


# ---- data ------------------------------------------------------------------------------------

def load_run(folder: str | Path, spec) -> dict[str, Traces]:
    """The training, held-out and labelled traces of a run folder."""
    folder = Path(folder)
    out = {}
    for which in ("train", "heldout", "labelled"):
        path = folder / f"traces_{which}.npz"
        if not path.exists():
            raise SystemExit(f"--runs {folder}: {path.name} is missing (run hhmm-fi run --out {folder} first)")
        out[which] = load_traces(path, spec)[0]
    return out


def model_fleet(seed: int, spec) -> dict[str, Traces]:
    """cpu-preset fleets from the model's sampler (the pipeline's ``--source model``)."""
    cfg = RunConfig(seed=seed, scale="cpu", source="model", scenarios=False)
    n_train, n_held, n_lab = cfg.sizes[:3]
    return {w: simulate_traces(cfg, w, n, spec) for w, n in (("train", n_train), ("heldout", n_held),
                                                           ("labelled", n_lab))}


def subset(tr: Traces, plans: np.ndarray) -> Traces:
    """The plans ``plans`` of ``tr`` (extras dropped)."""
    return Traces(type(tr.batch)(*(np.asarray(x)[plans] for x in tr.batch)),
                  type(tr.labels)(*(np.asarray(x)[plans] for x in tr.labels)), {})


# ---- learning and scoring --------------------------------------------------------------------

def fit(setting: Setting, train: Traces, spec, hand: HHMMParams, key, tol: float = TOL) -> tuple[HHMMParams, dict]:
    """EM of one setting on ``train`` (labels kept on ``setting.fraction`` of the plans), stopping at ``tol``."""
    k_lab, k_rs = jax.random.split(key)
    kw = dict(setting.kwargs)
    if kw.get("restarts"):
        kw["key"] = k_rs
    labels, n_lab = None, 0
    if setting.fraction > 0:
        labels, chosen = label_fraction(train.labels, setting.fraction, k_lab)
        n_lab = int(chosen.sum())
    res = fit_em(hand, train.batch, spec, labels=labels, max_iter=MAX_ITER, tol=tol, **kw)
    params = HHMMParams(*(np.asarray(x, np.float64) for x in res.params))
    info = {"iterations": int(res.n_iter), "final_log_likelihood": float(res.final_log_likelihood),
            "labelled_plans": n_lab}
    if res.restart_log_posteriors is not None:
        info["restart_log_posteriors"] = [float(x) for x in np.asarray(res.restart_log_posteriors)]
    return params, info


def case_hits(traces: Traces, spec, params: HHMMParams, method: str) -> dict[str, np.ndarray]:
    """Per evaluable case: top-1 hit (ties: expected), plan index, Brier score over the candidates.

    Also ``bins [3, 10]``: the reliability bin sums (count, sum p, sum y) over every case's
    candidate pairs (:func:`experiments.metrics.reliability_bin_sums`, as the main job's ECE).
    """
    cases = evaluation_cases(traces, spec, at="first")
    res = METHODS[REGISTRY_NAME[method]].apply(traces, cases, spec, params)
    truth = cases.truth & res.candidates
    hits = M.topk_hits(res.scores, res.candidates, truth, 1, "expected")
    sq = np.where(res.candidates, (np.asarray(res.scores) - truth) ** 2, 0.0)
    brier = sq.sum(1) / np.maximum(res.candidates.sum(1), 1)
    ev = truth.any(1)
    bins = np.stack(M.reliability_bin_sums(res.scores, truth, res.candidates)).astype(np.float64)
    return {"hit": hits[ev], "plan": np.asarray(cases.plan)[ev], "brier": brier[ev], "bins": bins}


def loglik(params: HHMMParams, traces: Traces) -> float:
    """Total log-likelihood of the traces' symbols (exact filter)."""
    return float(np.asarray(filter_exact(params, traces.batch).log_likelihood).sum())


def row_l1(a: HHMMParams, b: HHMMParams, spec) -> list[dict]:
    """L1 distance between the rows of two parameter sets, one record per row."""
    out = []
    for f in CPT_FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        for idx in np.ndindex(x.shape[:-1]):
            if x[idx].sum() > 0:
                out.append({"field": f, "group": spec.groups[idx[0]], "row": [int(i) for i in idx[1:]],
                            "l1": float(np.abs(x[idx] - y[idx]).sum()), "a": x[idx].round(4).tolist(),
                            "b": y[idx].round(4).tolist()})
    return out


def paired(a: list[np.ndarray], b: list[np.ndarray], seed: int, n: int = 4000) -> dict:
    """Mean paired difference ``a - b`` over the same cases (one array per fleet), 95% percentile bootstraps.

    ``low, high``: cases resampled (the fits held fixed); ``fleet_low, fleet_high``: whole fleets
    resampled (a cluster bootstrap: it also carries the fits' variation; coarse with few fleets).
    """
    d = [np.asarray(x, np.float64) - np.asarray(y, np.float64) for x, y in zip(a, b)]
    flat = np.concatenate(d)
    bi = M.bootstrap_interval(lambda i: flat[i].mean(), len(flat), n_resamples=n, seed=seed)
    bf = M.bootstrap_interval(lambda i: np.concatenate([d[j] for j in i]).mean(), len(d), n_resamples=n, seed=seed)
    return {"diff": bi["estimate"], "low": bi["low"], "high": bi["high"], "fleet_low": bf["low"],
            "fleet_high": bf["high"], "n": int(len(flat)), "fleets": len(d)}


# ---- one fleet ---------------------------------------------------------------------------------

def study_fleet(fleet: dict[str, Traces], spec, seed: int, log=print,
                settings: tuple[Setting, ...] = SETTINGS, tol: float = TOL) -> dict[str, Any]:
    """``settings`` (and :data:`BASES`, EM stopping at ``tol``) on one fleet: per-case hits on held-out and labelled failures, validation LL."""
    hand = default_params(spec)
    train, held, lab = fleet["train"], fleet["heldout"], fleet["labelled"]
    counted, _ = learn("count", lab, spec, hand, prior=FLAT)   # the main job's counted CPTs
    B = train.batch.symbols.shape[0]
    perm = np.asarray(jax.random.permutation(jax.random.key(1000 + seed), B))
    fit_part, val_part = subset(train, np.sort(perm[B // 4:])), subset(train, np.sort(perm[:B // 4]))
    base = {"hand": (hand, {}), "counted": (counted, {})}
    # diagnostic only (uses the labels): EM started from the counted CPTs
    em_c = fit_em(counted, train.batch, spec, max_iter=MAX_ITER, tol=tol, prior=FLAT)
    base["em_from_counted"] = (HHMMParams(*(np.asarray(x, np.float64) for x in em_c.params)), {})
    out = {"seed": seed, "train_plans": int(B), "settings": {}}
    key = jax.random.key(seed)
    learned = dict(base)
    for s in settings:
        i = SETTINGS.index(s)                 # the key of a setting does not depend on the subset run
        t0 = time.perf_counter()
        learned[s.name] = fit(s, train, spec, hand, jax.random.fold_in(key, i), tol)
        val = None
        if s.fraction == 0:
            p_fit, _ = fit(s, fit_part, spec, hand, jax.random.fold_in(key, i), tol)
            val = loglik(p_fit, val_part)
        learned[s.name][1]["val_loglik"] = val
        log(f"  seed {seed} {s.name}: {time.perf_counter() - t0:.1f} s")
    for name, (params, info) in learned.items():
        rec = {"info": info, "train_loglik": loglik(params, train),
               "p_fault_first": dict(zip(spec.groups, np.asarray(params.pi_up)[:, 1].round(4).tolist())),
               "cause_strength": dict(zip(spec.groups, np.asarray(params.cause_strength).round(4).tolist())),
               "leak": float(params.leak)}
        for meth in METRIC_METHODS:
            rec[f"heldout_{meth}"] = case_hits(held, spec, params, meth)
            rec[f"labelled_{meth}"] = case_hits(lab, spec, params, meth)
        out["settings"][name] = rec
    out["l1_vs_counted"] = {n: row_l1(p, counted, spec) for n, (p, _) in learned.items() if n != "counted"}
    return out


# ---- pooling and the report --------------------------------------------------------------------

def per_fleet(fleets: list[dict], name: str, key: str, what: str = "hit") -> list[np.ndarray]:
    """Per-case hits (or Brier scores) of one setting, one array per fleet."""
    return [f["settings"][name][key][what] for f in fleets]


def pooled(fleets: list[dict], name: str, key: str, what: str = "hit") -> np.ndarray:
    """:func:`per_fleet` concatenated."""
    return np.concatenate(per_fleet(fleets, name, key, what))


def pooled_ece(fleets: list[dict], name: str, key: str) -> float:
    """ECE of one setting over every fleet's candidate pairs: the fleets' reliability bin sums added."""
    return M.ece_from_bin_sums(*np.sum([np.asarray(f["settings"][name][key]["bins"]) for f in fleets], axis=0))


def summarise(fleets: list[dict]) -> dict[str, Any]:
    """Pooled figures per setting run, and the choice among the unlabelled settings run."""
    names = list(fleets[0]["settings"])
    rows = {}
    for n in names:
        r = {}
        for meth in METRIC_METHODS:
            k = f"heldout_{meth}"
            h = pooled(fleets, n, k)
            lo, hi = M.wilson_interval(float(h.sum()), len(h))
            r[meth] = {"top1": float(h.mean()), "ci": [lo, hi], "n": int(len(h)),
                       "labelled_top1": float(pooled(fleets, n, f"labelled_{meth}").mean()),
                       "labelled_brier": float(pooled(fleets, n, f"labelled_{meth}", "brier").mean()),
                       "brier": float(pooled(fleets, n, k, "brier").mean()), "ece": pooled_ece(fleets, n, k),
                       **{f"vs_{ref}": paired(per_fleet(fleets, n, k), per_fleet(fleets, ref, k), seed=i)
                          for i, ref in enumerate(("counted", "hand", "em_flat1")) if ref in names}}
        vals = [f["settings"][n]["info"].get("val_loglik") for f in fleets]
        # a cached -inf comes back as None (JSON has no inf); settings with labels have no validation
        r["val_loglik"] = (None if n not in UNLABELLED else
                           float(np.sum([-np.inf if v is None else v for v in vals])))
        r["train_loglik"] = float(np.sum([f["settings"][n]["train_loglik"] for f in fleets]))
        r["p_fault_first"] = {g: [f["settings"][n]["p_fault_first"][g] for f in fleets]
                              for g in fleets[0]["settings"][n]["p_fault_first"]}
        rows[n] = r
    eligible = [n for n in UNLABELLED if n in names]
    by_lab = max(eligible, key=lambda n: (rows[n]["exact"]["labelled_top1"], -rows[n]["exact"]["labelled_brier"]),
                 default=None)
    by_val = max(eligible, key=lambda n: rows[n]["val_loglik"], default=None)
    worst = {n: worst_rows(fleets, n) for n in dict.fromkeys(("em_flat1", "em_from_counted", "hand", by_lab))
             if n in names}
    return {"rows": rows, "chosen_by_labelled_fleet": by_lab, "chosen_by_validation_loglik": by_val,
            "worst_rows_vs_counted": worst}


def worst_rows(fleets: list[dict], name: str, n: int = 12) -> list[dict]:
    """The CPT rows of setting ``name`` farthest from the counted CPTs (L1, mean over fleets), and the total."""
    l1 = {}
    for f in fleets:
        for r in f["l1_vs_counted"][name]:
            l1.setdefault((r["field"], r["group"], tuple(r["row"])), []).append(r["l1"])
    rows = sorted(({"field": k[0], "group": k[1], "row": list(k[2]), "mean_l1": float(np.mean(v))}
                   for k, v in l1.items()), key=lambda r: -r["mean_l1"])
    return rows[:n] + [{"field": "all", "group": "all", "row": [], "mean_l1": float(sum(r["mean_l1"] for r in rows))}]


def _fmt_pair(p, fleet: bool = False):
    out = f"{100 * p['diff']:+.1f} [{100 * p['low']:+.1f}, {100 * p['high']:+.1f}]"
    return out + (f" ({100 * p['fleet_low']:+.1f}, {100 * p['fleet_high']:+.1f})" if fleet else "")


CAVEATS = (
    "Caveats: the fleets come from the current MJX simulator (its new fault table), four fleets of 400 "
    "training, 1000 held-out and 300 labelled robots, about 420 held-out failures each, so one fleet's "
    "interval is about +-1 point near a top-1 of 0.99 and pooling narrows it. The case bootstrap holds "
    "each fleet's fits fixed; the fleet bootstrap (in parentheses) resamples whole fleets (coarse with four). "
    "{provenance} ECE: 10 equal bins over every (case, candidate) pair of the held-out failures, the "
    "fleets' bin sums added (the main job's definition).")

PROVENANCE = (
    "The settings run here were chosen before these fleets' held-out results were seen: from the earlier "
    "study on the old simulator (tie_lower_centred_100 was chosen there by training-data rules) plus "
    "tie_lower_centred_100_noisy_or, added to test whether learned cause strengths fix the calibration of "
    "exact + detection.")
"""How the settings of ``benchmarks/results/em_levers_fleet.md`` were chosen (``--provenance`` for another run)."""


def markdown(summary: dict, fleets: list[dict], sources: list[str], commit: str = "",
             provenance: str = PROVENANCE) -> str:
    """The report: one table row per setting, detection, labelled fractions, the choice, CPT rows."""
    rows = summary["rows"]
    n = rows["counted"]["exact"]["n"]
    lines = [f"# EM levers, exact method, top-1 on held-out failures ({len(fleets)} fleets pooled, {n} cases)", "",
             f"Fleets: {', '.join(sources)}. Paired differences in points with 95% percentile-bootstrap "
             "intervals over the pooled cases (the fits are not resampled; in parentheses for 'vs counted': whole fleets "
             "resampled, which also carries the fits' variation). Top-1 CI: Wilson. 'lab. top-1' is on the labelled "
             "fleet's failures (training data, used for choosing; ties broken by its Brier score over the candidates); "
             "'val LL' the log-likelihood of a held-back "
             "quarter of the training plans (fit on the rest).", "",
             CAVEATS.format(provenance=provenance) + (f" Tree: {commit}." if commit else ""), "",
             "| setting | top-1 | 95% CI | vs counted | vs hand-set | vs em_flat1 | Brier | ECE (exact+detection) "
             "| lab. top-1 | lab. Brier | val LL | train LL | gripper pi_up faulty |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    notes = {s.name: s.note for s in SETTINGS if s.name in rows}
    for name, r in rows.items():
        e = r["exact"]
        grip = r["p_fault_first"].get("gripper", [])
        val = "" if r["val_loglik"] is None else f"{r['val_loglik']:.0f}"
        vs_em = _fmt_pair(e["vs_em_flat1"]) if "vs_em_flat1" in e else ""
        lines.append(f"| {name} | {e['top1']:.3f} | [{e['ci'][0]:.3f}, {e['ci'][1]:.3f}] | {_fmt_pair(e['vs_counted'], True)} "
                     f"| {_fmt_pair(e['vs_hand'])} | {vs_em} | {e['brier']:.4f} | {r['exact_detection']['ece']:.4f} "
                     f"| {e['labelled_top1']:.3f} | {e['labelled_brier']:.4f} | {val} | {r['train_loglik']:.0f} | "
                     f"{min(grip):.3f}-{max(grip):.3f} |")
    lines += ["", "Exact + detection (noisy-OR; EM settings keep the hand-set strengths unless `noisy_or`):", "",
              "| setting | top-1 | vs counted | vs hand-set | ECE (exact+detection) | ECE (exact) |",
              "|---|---|---|---|---|---|"]
    for name, r in rows.items():
        e = r["exact_detection"]
        lines.append(f"| {name} | {e['top1']:.3f} | {_fmt_pair(e['vs_counted'])} | {_fmt_pair(e['vs_hand'])} "
                     f"| {e['ece']:.4f} | {r['exact']['ece']:.4f} |")
    lines += ["", "Top-1 against the labelled fraction of the training plans (semi-supervised EM):", "",
              "| labelled | top-1 | vs counted | vs hand-set |", "|---|---|---|---|"]
    for prefix, base in (("semi_{}pct", "em_flat1"), ("semi_{}pct_tie_lower_centred_100", "tie_lower_centred_100")):
        present = [(pct, n) for pct, n in ((0, base), *((p, prefix.format(p)) for p in (1, 10, 100))) if n in rows]
        if present:
            lines.append(f"| **{base}** | | | |")
        for pct, n in present:
            e = rows[n]["exact"]
            lines.append(f"| {pct} % | {e['top1']:.3f} | {_fmt_pair(e['vs_counted'])} | {_fmt_pair(e['vs_hand'])} |")
    lines += ["", f"Chosen on training data: by the labelled fleet's top-1: **{summary['chosen_by_labelled_fleet']}**; "
              f"by the validation log-likelihood: **{summary['chosen_by_validation_loglik']}** "
              "(semi-supervised settings are not eligible: they need labels on the training plans).", "",
              "CPT rows farthest from the counted CPTs (L1 per row, mean over fleets; the last line sums all rows). "
              "Rows are `[u]`, `[u, z]` or `[channel, z]`:", ""]
    worst = summary["worst_rows_vs_counted"]
    names = list(worst)
    lines += ["| " + " | ".join(f"{n}: row | L1" for n in names) + " |", "|---" * (2 * len(names)) + "|"]
    for i in range(len(worst[names[0]])):
        cells = []
        for n in names:
            w = worst[n][i]
            cells += [f"{w['field']} {w['group']} {w['row']}", f"{w['mean_l1']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Settings:", ""] + [f"- `{k}`: {v}" for k, v in notes.items() if v]
    return "\n".join(lines) + "\n"


def compact(fleet: dict) -> dict:
    """A fleet's results for the JSON: per setting its figures and top-1s (per-case hits stay in the cache)."""
    out = {k: v for k, v in fleet.items() if k not in ("settings", "l1_vs_counted")}
    out["settings"] = {}
    for n, rec in fleet["settings"].items():
        r = {k: v for k, v in rec.items() if not k.startswith(("heldout_", "labelled_"))}
        for k in (k for k in rec if k.startswith(("heldout_", "labelled_"))):
            r[k] = {"top1": float(np.mean(rec[k]["hit"])), "n": int(len(rec[k]["hit"])),
                    "ece": M.ece_from_bin_sums(*np.asarray(rec[k]["bins"]))}
        out["settings"][n] = r
    return out


def _commit() -> str:
    """``git describe`` of the tree the study ran from ('' outside a checkout)."""
    import subprocess
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _settings_key(settings: tuple[Setting, ...] = SETTINGS, tol: float = TOL) -> str:
    """What a cached fleet result depends on besides its traces: the settings run (with their index, not
    their notes) and the loop."""
    index = {s.name: i for i, s in enumerate(SETTINGS)}
    return repr((tuple((index[s.name], s._replace(note="")) for s in settings), MAX_ITER, tol, FLAT, VERSION))


def _arrays(fleet: dict) -> dict:
    """A cached fleet result with its per-case lists back as arrays."""
    for rec in fleet["settings"].values():
        for k, v in rec.items():
            if k.startswith(("heldout_", "labelled_")):
                rec[k] = {kk: np.asarray(vv) for kk, vv in v.items()}
    return fleet


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--runs", nargs="+", help="run folders of hhmm-fi run (traces_*.npz)")
    src.add_argument("--model-seeds", nargs="+", type=int, help="simulate model-sampler fleets with these seeds")
    ap.add_argument("--out", required=True, help="output path without suffix (.json and .md are written)")
    ap.add_argument("--cache", help="folder of per-fleet results: a fleet found there is not refitted")
    ap.add_argument("--settings", help="comma-separated names of SETTINGS to run (default: all; "
                    + ", ".join(BASES) + " always)")
    ap.add_argument("--tol", type=float, default=TOL, help=f"EM's relative log-likelihood tolerance (default {TOL:g})")
    ap.add_argument("--provenance", default=PROVENANCE, help="how the settings run were chosen, for the "
                    "report's caveats (say whether the held-out results were seen first)")
    a = ap.parse_args(argv)
    if not 0.0 <= a.tol < 1.0:
        ap.error(f"--tol {a.tol}: outside [0, 1)")
    chosen = select_settings(a.settings)
    key = _settings_key(chosen, a.tol)
    spec = paper_spec()
    fleets, sources = [], []
    for i, src_ in enumerate(a.runs or a.model_seeds):
        name = str(src_) if a.runs else f"model seed {src_}"
        cached = Path(a.cache) / (name.replace("/", "_").replace(" ", "_") + ".json") if a.cache else None
        if cached is not None and cached.exists() and key == json.loads(cached.read_text())["key"]:
            fleets.append(_arrays(json.loads(cached.read_text())["fleet"]))
            print(f"fleet {name}: from {cached}", flush=True)
        else:
            fleet = load_run(src_, spec) if a.runs else model_fleet(src_, spec)
            print(f"fleet {name}: {fleet['train'].batch.symbols.shape[0]} training plans", flush=True)
            fleets.append(study_fleet(fleet, spec, seed=i, log=lambda m: print(m, flush=True), settings=chosen,
                                      tol=a.tol))
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_json(cached, M.to_jsonable({"key": key, "fleet": fleets[-1]}))
        sources.append(name)
    summary = summarise(fleets)
    doc = {"schema": SCHEMA, "schema_version": VERSION, "sources": sources,
           "settings": {s.name: {"kwargs": repr(s.kwargs), "fraction": s.fraction, "note": s.note} for s in chosen},
           "summary": summary, "fleets": [compact(f) for f in fleets], "written_by": environment_info()}
    commit = _commit()
    doc["commit"] = commit
    doc["provenance"] = a.provenance
    out = Path(a.out)
    atomic_write_json(out.with_suffix(".json"), M.to_jsonable(doc))
    text = markdown(summary, fleets, sources, commit, a.provenance)
    atomic_write_text(out.with_suffix(".md"), text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
