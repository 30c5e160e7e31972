"""``hhmm-fi``: the project's command line.

Subcommands (each with ``--help``):

- ``run``       the whole pipeline (simulate, learn, isolate, evaluate, paper, real data, report)
- ``simulate``  a fleet's traces to a trace file
- ``import``    your robot's log (CSV or Parquet) and a spec file to a trace file
- ``learn``     parameters from a trace file (EM, supervised counting, or gradient)
- ``isolate``   ranked causes for every failed plan of a trace file
- ``calibrate`` the Platt map of a parameter file's posterior, fitted on labelled traces
- ``evaluate``  metrics of the isolation methods on a trace file
- ``paper``     the paper's scenarios (Figure 3) and Table 2
- ``uci``       the real-data study on the UCI robot execution failures

Errors you can fix (a bad option, file or output path, data that do not
suit the command, a full disk) print one line ``error: ...`` naming the
problem and the fix, and exit with status 2; ``hhmm-fi --debug COMMAND ...``
prints the traceback first. Any other exception is a bug: it propagates
with its traceback (exit status 1).
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
import traceback
from pathlib import Path

SEED_MAX = 2**32 - 1
"""Seeds lie in ``[0, 2**32 - 1]``."""


class CLIError(Exception):
    """A problem the user can fix: :func:`main` prints it as one line ``error: ...`` and returns 2."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line ``error: ...`` (exit status 2), like the commands'."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message}; see '{self.prog} --help'\n")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _positive_int(text: str) -> int:
    v = _int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _seed(text: str) -> int:
    v = _int(text)
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"a seed must lie in [0, {SEED_MAX}] (2**32 - 1), got {v}")
    return v


def _tolerance(text: str) -> float:
    v = _float(text)
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1), got {v}")
    return v


def _prior(text: str) -> float:
    v = _float(text)
    if not (v >= 0.0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"a pseudo-count must be a finite number >= 0, got {text}")
    return v


def _seed_list(text: str) -> tuple[int, ...]:
    seeds = tuple(_seed(part.strip()) for part in text.split(","))
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r} repeats a seed; give each seed once")
    return seeds


def _unit_float(text: str) -> float:
    v = _float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {v}")
    return v


def check_output_path(path: Path, overwrite: bool, kind: str = "file", option: str = "--out") -> Path:
    """Check, before any work, that ``path`` can be written as a ``kind`` (``"file"`` or ``"folder"``).

    Raises :class:`CLIError` naming ``option``, the problem and the fix if the
    target is a folder where a file is wanted (or a file where a folder is);
    if it exists (a file, or a folder that is not empty) and ``overwrite`` is
    False; if its nearest existing parent is a file, not a folder; or if that
    folder is not writable. Missing parent folders are fine: the writers
    create them.
    """
    if kind not in ("file", "folder"):
        raise ValueError(f"kind: {kind!r} is not 'file' or 'folder'")
    path = Path(path)
    where = f"{option} {path}"
    if path.is_dir():
        if kind == "file":
            raise CLIError(f"{where}: is a folder; give the name of a file to write")
        if not overwrite and any(path.iterdir()):
            raise CLIError(f"{where}: the folder exists and is not empty; pass --overwrite to write into it, "
                           "or choose a new folder")
    elif path.exists():
        if kind == "folder":
            raise CLIError(f"{where}: is a file, not a folder; give the name of a folder")
        if not overwrite:
            raise CLIError(f"{where}: exists; pass --overwrite to replace it")
    parent = path if path.is_dir() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise CLIError(f"{where}: {parent} is a file, not a folder; choose a path inside a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CLIError(f"{where}: cannot write in {parent} (read-only or no permission); choose a writable "
                       "location")
    return path


def _input_file(path: Path, option: str) -> Path:
    """``path`` if it is an existing file, else :class:`CLIError` naming ``option``."""
    if path.is_dir():
        raise CLIError(f"{option} {path}: is a folder; give a file")
    if not path.exists():
        raise CLIError(f"{option} {path}: file not found; check the path")
    return path


def _load_traces(path: Path, option: str = "--traces"):
    """``(traces, spec, provenance)`` of the trace file given as ``option``."""
    from hhmm_jax.traces import load_traces
    return load_traces(_input_file(path, option))


def _params_or_default(path: Path | None, spec, option: str):
    """The parameters of the file given as ``option``, or the hand-set CPTs if it was not given."""
    from hhmm_jax.params import default_params, load_params
    if path is None:
        return default_params(spec)
    try:
        return load_params(_input_file(path, option), spec)[0]
    except UnicodeDecodeError:
        raise CLIError(f"{option} {path}: not a parameter file (not UTF-8 JSON text); give a .json file "
                       "written by 'hhmm-fi learn'") from None


def _calibration(path: Path, option: str = "--calibration"):
    """The Platt map of the calibration file given as ``option``."""
    from hhmm_jax.calibration import load_calibration
    try:
        return load_calibration(_input_file(path, option))[0]
    except UnicodeDecodeError:
        raise CLIError(f"{option} {path}: not a calibration file (not UTF-8 JSON text); give a .json file "
                       "written by 'hhmm-fi calibrate'") from None


def _labelled_cases(traces, spec, path: Path, at: str, command: str):
    """The evaluation cases of labelled ``traces``; :class:`CLIError` if none failed or labels are missing."""
    import numpy as np

    from experiments.methods import evaluation_cases
    cases = evaluation_cases(traces, spec, at=at)
    if len(cases.plan) == 0:
        raise CLIError(f"--traces {path}: no plan has a failed action, so there is nothing to {command}")
    unknown = cases.candidates & (np.asarray(traces.labels.u_action)[cases.plan, cases.action] < 0)
    if unknown.any():
        raise CLIError(f"--traces {path}: {command} needs ground-truth labels (the truly faulty models), and "
                       f"{int(unknown.any(1).sum())} of {len(cases.plan)} failed plans have none; to rank the "
                       "causes of unlabelled traces use 'hhmm-fi isolate'")
    return cases


def _has_labels(traces) -> bool:
    """Whether the traces carry any ground truth (a known ``u`` or ``z`` label)."""
    import numpy as np
    return bool((np.asarray(traces.labels.u) >= 0).any() or (np.asarray(traces.labels.z) >= 0).any())


def learn_outcome(info: dict) -> str:
    """What a fit did, for ``learn``'s closing line: EM's iterations, whether it converged, its final
    log-likelihood (gradient: epochs and the best one); empty for counting."""
    if "converged" in info:
        how = "converged" if info["converged"] else f"NOT converged: stopped at --max-iter {info['max_iter']}"
        return (f": {info['iterations']} iterations, {how}, final log-likelihood "
                f"{info['final_log_likelihood']:.6g}")
    if "epochs" in info:
        return f": {info['epochs']} epochs, best epoch {info['best_epoch']}"
    return ""


def _add_learning_settings(p, max_iter_default, max_iter_help):
    """``--prior``, ``--tol`` and ``--max-iter``: the same learning settings for ``run`` and ``learn``."""
    p.add_argument("--prior", type=_prior, default=1.0,
                   help="Dirichlet pseudo-count added to every allowed CPT entry by EM and counting "
                        "(default 1; 0 = maximum likelihood)")
    p.add_argument("--em-setting", choices=["centred_tied", "centred", "flat", "centred10_tied_noisy_or"],
                   default="centred_tied",
                   help="EM's prior and tying (learning.em.EM_SETTINGS): centred_tied (default: a Dirichlet prior "
                        "centred on the initial CPTs, 100 pseudo-counts a row, lower-level CPTs shared by the "
                        "groups), centred (no sharing), flat (--prior alone, the main job before issue 16) or "
                        "centred10_tied_noisy_or (10 pseudo-counts a row, shared, and the noisy-OR learned from "
                        "the action outcomes: better calibrated, slightly less accurate on the fleet)")
    p.add_argument("--tol", type=_tolerance, default=1e-6,
                   help="EM relative log-likelihood tolerance, in [0, 1) (default 1e-6)")
    p.add_argument("--max-iter", type=_positive_int, default=max_iter_default, help=max_iter_help)


def _add_run(sub):
    p = sub.add_parser("run", help="the whole pipeline on built-in defaults",
                       description="Simulate a training, a held-out and a labelled fleet; learn CPTs by EM and "
                                   "by counting; isolate every held-out failure with every method of the registry "
                                   "(experiments.methods.METHODS); evaluate (metrics.json: summary and paired "
                                   "differences); reproduce the paper's scenarios and Table 2; study the UCI data; write "
                                   "report.html in the run folder.")
    p.add_argument("--out", type=Path, default=Path("runs/main"), help="run folder (default: runs/main)")
    p.add_argument("--seed", type=_seed, default=None, help="master seed (default 0); same seed, same numbers")
    p.add_argument("--seeds", type=_seed_list, default=None, metavar="S1,S2,...",
                   help="run one replicate per seed (fleets simulated, learned from and evaluated per seed) "
                        "and pool their cases for the metrics; each seed's figures are kept too; the first "
                        "seed also seeds the bootstrap (not with --seed or --traces)")
    p.add_argument("--scale", choices=["cpu", "gpu", "tiny"], default="cpu",
                   help="fleet sizes: cpu (a few minutes on 2 cores, default), gpu (thousands of robots), "
                        "tiny (smoke test)")
    for fleet, what in (("train", "training"), ("heldout", "held-out"), ("labelled", "labelled")):
        p.add_argument(f"--{fleet}", type=_positive_int, default=None, metavar="N",
                       help=f"robots in the {what} fleet (default: the scale's preset)")
    _add_learning_settings(p, None, "EM iterations at most (default: the scale's preset)")
    p.add_argument("--gpu", action="store_true", help="shorthand for --scale gpu")
    p.add_argument("--source", choices=["mjx", "model"], default="mjx",
                   help="traces from the MJX robot fleet (default) or from the HHMM's generative model")
    p.add_argument("--theta", type=_unit_float, default=0.5, help="isolation threshold (default 0.5)")
    p.add_argument("--at", choices=["first", "last"], default="first",
                   help="isolate at the first (default) or last failed action of each plan")
    p.add_argument("--max-objects", type=int, choices=[1, 2, 3], default=2,
                   help="objects per random plan: 1 to this many, random classes (default 2)")
    p.add_argument("--uci-data", type=Path, default=None,
                   help="folder of the UCI robot execution failures (default: $HHMM_UCI_DATA or "
                        "../shared/data/uci-robot-execution-failures beside the repository; the study is "
                        "skipped if the default folder is missing, an error if the folder given here is)")
    p.add_argument("--no-scenarios", action="store_true", help="skip the paper's scenarios and Table 2")
    p.add_argument("--no-uci", action="store_true", help="skip the UCI study (hhmm-fi uci runs it on its own)")
    p.add_argument("--traces", type=Path, default=None,
                   help="learn and evaluate on this trace file (e.g. from hhmm-fi import) instead of simulating; "
                        "its plans are split into training and held-out plans by --seed; the scenarios and the "
                        "UCI study are skipped")
    p.add_argument("--heldout-traces", type=Path, default=None,
                   help="with --traces: the held-out plans (then --traces is all training)")
    p.add_argument("--uci-repeats", type=int, default=2,
                   help="repeats of the UCI study's grouped 5-fold CV (default 2, about 4 CPU-minutes; hhmm-fi uci --repeats 10 for the full table)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run in the same folder")


def _cmd_run(a) -> int:
    from experiments.pipeline import RunConfig, check_uci_dir, run_pipeline
    if a.heldout_traces and not a.traces:
        raise CLIError("--heldout-traces needs --traces (the training plans)")
    if a.seeds is not None and a.seed is not None:
        raise CLIError("--seed and --seeds: give one of them (with --seeds the first seed also seeds the bootstrap)")
    if a.traces is not None:
        given = [f"--{f}" for f in ("train", "heldout", "labelled", "seeds") if getattr(a, f) is not None]
        if given:
            raise CLIError(f"{given[0]} does not go with --traces (the trace file's plans are split by --seed); "
                           f"leave {given[0]} out")
    check_output_path(a.out, True, "folder")      # where only: RunFolder refuses or resumes an existing run
    if a.uci_data is not None:
        if a.no_uci:
            raise CLIError("--uci-data and --no-uci: give one of them")
        check_uci_dir(a.uci_data, "--uci-data")
    seed = a.seeds[0] if a.seeds else (a.seed or 0)
    cfg = RunConfig(seed=seed, scale="gpu" if a.gpu else a.scale, source=a.source, theta=a.theta, at=a.at,
                    max_objects=a.max_objects, uci_data=str(a.uci_data) if a.uci_data else None,
                    scenarios=not a.no_scenarios and a.traces is None,
                    traces=str(a.traces) if a.traces else None,
                    heldout_traces=str(a.heldout_traces) if a.heldout_traces else None,
                    prior=a.prior, em_setting=a.em_setting, tol=a.tol, max_iter=a.max_iter, train=a.train,
                    heldout=a.heldout,
                    labelled=a.labelled, seeds=a.seeds if a.seeds and len(a.seeds) > 1 else None,
                    uci_repeats=a.uci_repeats, uci=not a.no_uci)
    report = run_pipeline(cfg, a.out, overwrite=a.overwrite, resume=a.resume)
    print_headline(json.loads((a.out / "metrics.json").read_text()), len(cfg.replicates))
    print(f"\nreport: {report}")
    return 0


def print_headline(doc: dict, n_seeds: int = 1) -> None:
    """The headline figures of a run's ``metrics.json``: each method's top-1, interval and ECE, then
    the paired differences (what ``hhmm-fi run`` prints at the end)."""
    summary = doc["summary"]
    width = max([len(r["method"]) for r in summary] + [16])
    pooled = f" of {n_seeds} seeds, pooled" if n_seeds > 1 else ""
    print(f"\nIsolation on {summary[0]['cases'] if summary else 0} held-out failures{pooled} "
          "(top-1 accuracy, 95% CI; ECE):")
    for r in summary:
        print(f"  {r['method']:<{width}} {_num(r['top1'])}  {_ci(r['top1_ci'])}  {_num(r['ece'])}  {r['description']}")
    if doc.get("paired"):
        print("\nTop-1 difference, paired on the same cases (95% bootstrap CI):")
        for r in doc["paired"]:
            print(f"  {r['method_a']} - {r['method_b']:<{width}} {_num(r['difference'], '+.3f')}  {_ci(r['ci'])}  "
                  f"({r['cases']} cases)")


def _num(v, fmt: str = ".3f") -> str:
    """A figure of ``metrics.json`` (``None`` where undefined) for the terminal."""
    return "-" if v is None else format(v, fmt)


def _ci(ci) -> str:
    return "[-]" if None in ci else f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def _add_simulate(sub):
    p = sub.add_parser("simulate", help="simulate a fleet and write its traces",
                       description="Random plans under random faults; writes a trace file (hhmm_jax.traces, "
                                   "version 1) with ground truth.")
    p.add_argument("--out", type=Path, required=True, help="trace file to write (.npz)")
    p.add_argument("--robots", type=_positive_int, default=32, help="fleet size (default 32)")
    p.add_argument("--seed", type=_seed, default=0, help="seed (default 0)")
    p.add_argument("--source", choices=["mjx", "model"], default="mjx", help="MJX fleet (default) or the generative model")
    p.add_argument("--max-objects", type=int, choices=[1, 2, 3], default=2,
                   help="objects per random plan: 1 to this many (default 2)")
    p.add_argument("--chunk-size", type=_positive_int, default=32, help="robots per compiled chunk (default 32)")
    p.add_argument("--impl", choices=["jax", "warp"], default="jax",
                   help="MJX implementation: jax (default, runs everywhere) or warp (NVIDIA GPUs; needs warp-lang, "
                        "pip install -e '.[warp]')")
    p.add_argument("--chunk-dir", type=Path, default=None,
                   help="keep finished chunks here so an interrupted run resumes (default: none)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing trace file")


def _cmd_simulate(a) -> int:
    import jax

    from hhmm_jax.spec import paper_spec
    from hhmm_jax.traces import save_traces
    check_output_path(a.out, a.overwrite)
    if a.chunk_dir is not None:
        check_output_path(a.chunk_dir, True, "folder", "--chunk-dir")     # finished chunks are reused
    spec = paper_spec()
    key = jax.random.PRNGKey(a.seed)
    if a.source == "model":
        from experiments.pipeline import model_truth_params
        from hhmm_jax.sampling import sample
        tr = sample(key, spec, model_truth_params(spec), a.robots, max_objects=a.max_objects)
    else:
        from experiments.pipeline import sim_config
        from mjx_env.fleet import simulate_fleet
        cfg = sim_config(a.max_objects, a.impl)      # ValueError (one line, exit 2): --impl warp without warp-lang
        tr = simulate_fleet(key, cfg, n_robots=a.robots, spec=spec, chunk_size=min(a.chunk_size, a.robots),
                            out_dir=a.chunk_dir, max_objects=a.max_objects)
    save_traces(a.out, tr, spec, provenance={"source": a.source, "seed": a.seed, "robots": a.robots,
                                                   **({"impl": a.impl} if a.source == "mjx" else {})})
    print(f"wrote {a.out}: {a.robots} plans")
    return 0


def _add_learn(sub):
    p = sub.add_parser("learn", help="learn CPTs from a trace file",
                       description="EM (unlabelled), supervised counting (labelled) or gradient fitting; writes "
                                   "a parameter file (hhmm_jax.params, version 1) with provenance.")
    p.add_argument("--traces", type=Path, required=True, help="trace file (.npz)")
    p.add_argument("--out", type=Path, required=True, help="parameter file to write (.json)")
    p.add_argument("--method", choices=["em", "count", "gradient"], default="em", help="learning method (default em)")
    p.add_argument("--init", type=Path, default=None, help="starting/prior parameters (default: hand-set CPTs)")
    _add_learning_settings(p, 50, "EM iterations / gradient epochs (default 50)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of gradient minibatches (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing parameter file")


def _cmd_learn(a) -> int:
    import numpy as np

    from experiments.pipeline import learn
    from learning.stats import observations_per_group
    check_output_path(a.out, a.overwrite)
    traces, spec, _ = _load_traces(a.traces)
    init = _params_or_default(a.init, spec, "--init")
    if not np.asarray(traces.batch.step_mask).any():
        raise CLIError(f"--traces {a.traces}: holds no plans; there is nothing to learn from")
    if a.method == "count" and not _has_labels(traces):
        raise CLIError(f"--traces {a.traces}: has no ground-truth labels; --method count needs labelled traces "
                       "(e.g. from 'hhmm-fi simulate'); use --method em for unlabelled ones")
    n_obs = observations_per_group(traces.batch, len(spec.groups), traces.labels if a.method == "count" else None)
    empty = [spec.groups[g] for g in np.flatnonzero(n_obs == 0)]
    if empty:
        from learning.em import em_settings
        tied = em_settings(a.em_setting).get("tie", ()) if a.method == "em" else ()
        shared = f" (except {', '.join(tied)}, shared with the other groups by --em-setting {a.em_setting})" \
            if tied else ""
        print(f"warning: no observations of group(s) {', '.join(empty)} in {a.traces}: their CPTs keep the "
              f"initial values ({'--init ' + str(a.init) if a.init else 'hand-set'}){shared}", file=sys.stderr)
    _, info = learn(a.method, traces, spec, init, prior=a.prior, tol=a.tol, max_iter=a.max_iter, seed=a.seed,
                    out=a.out, em_setting=a.em_setting, data=str(a.traces))
    print(f"wrote {a.out} ({a.method}{learn_outcome(info)})")
    return 0


def _add_isolate(sub):
    p = sub.add_parser("isolate", help="rank the causes of each failed plan in a trace file",
                       description="For every plan with a failed action: the related failure models ranked by "
                                   "P(faulty), those over theta, and (exact mode, --at first or last) the "
                                   "noisy-OR posterior conditioned on the failure, which then leads each record "
                                   "and orders the list (rank; equal posteriors keep the order of P(faulty)).")
    p.add_argument("--traces", type=Path, required=True, help="trace file (.npz)")
    p.add_argument("--params", type=Path, default=None, help="parameter file (default: hand-set CPTs)")
    p.add_argument("--mode", choices=["exact", "paper"], default="exact", help="inference mode (default exact)")
    p.add_argument("--at", choices=["first", "last", "every"], default="first", help="which failed action (default first)")
    p.add_argument("--theta", type=_unit_float, default=0.5, help="threshold (default 0.5)")
    p.add_argument("--calibration", type=Path, default=None,
                   help="calibration file of --params (from 'hhmm-fi calibrate' or a run folder's "
                        "calibration_em.json): the failure-conditioned posterior goes through its Platt map "
                        "(the raw value is kept as posterior_raw; the order is unchanged). Exact mode, "
                        "--at first or last")
    p.add_argument("--out", type=Path, default=None, help="write JSON records here (default: print them)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")


def _cmd_isolate(a) -> int:
    import numpy as np

    from experiments.methods import model_display_names
    from hhmm_jax.fileio import atomic_write_json
    from hhmm_jax.inference import filter_exact
    from hhmm_jax.isolation import condition_on_action, isolation_records, rank_candidates
    from hhmm_jax.paper import paper_posterior
    if a.calibration is not None and (a.mode != "exact" or a.at == "every"):
        raise CLIError("--calibration maps the failure-conditioned posterior, which needs --mode exact and "
                       "--at first or last")
    if a.out:
        check_output_path(a.out, a.overwrite)
    traces, spec, prov = _load_traces(a.traces)
    params = _params_or_default(a.params, spec, "--params")
    cal = _calibration(a.calibration) if a.calibration is not None else None
    b = traces.batch
    probs = (filter_exact(params, b).p_up_action_end if a.mode == "exact"
             else paper_posterior(params, b).action_upper_faulty)
    ranking = rank_candidates(probs, b, at=a.at, theta=a.theta)
    posterior = None
    if a.mode == "exact" and a.at != "every":
        posterior = condition_on_action(probs, b, params, at=a.at)
    names, objects = model_display_names(spec, b, traces.object_names)
    records = isolation_records(ranking, names=names, objects=objects, posterior=posterior)
    if cal is not None:         # the Platt map is increasing: the order below is the raw posterior's
        from hhmm_jax.calibration import apply_platt
        records = [[{**r, "posterior": float(apply_platt(cal, r["posterior"])), "posterior_raw": r["posterior"]}
                    for r in recs] for recs in records]
    if posterior is not None:   # lead with the failure-conditioned posterior; ties keep the filter's order
        records = [[{"posterior": r["posterior"], **r, "rank": i + 1}
                    for i, r in enumerate(sorted(recs, key=lambda r: -r["posterior"]))] for recs in records]
    from hhmm_jax.provenance import environment_info
    real = np.asarray(b.action_mask).any(1)            # padded plans (no actions) are not plans
    ids = prov.get("plan_ids")
    out = {"traces": str(a.traces), "mode": a.mode, "at": a.at, "theta": a.theta,
           **({"calibration": {"file": str(a.calibration), **cal._asdict()}} if cal is not None else {}),
           "plans": [{"plan": i, **({"id": ids[i]} if ids else {}),
                      "found": bool(np.asarray(ranking.found)[i].any()), "causes": r}
                     for i, r in enumerate(records) if real[i]],
           "written_by": environment_info()}
    if a.out:
        atomic_write_json(a.out, out)
        print(f"wrote {a.out}")
    else:
        json.dump(out, sys.stdout, indent=1)
        print()
    return 0


def _add_evaluate(sub):
    p = sub.add_parser("evaluate", help="metrics of the isolation methods on a trace file",
                       description="Runs every method on the failed plans of a labelled trace file and writes "
                                   "metrics.json, metrics.csv and cases.csv.")
    p.add_argument("--traces", type=Path, required=True, help="labelled trace file (.npz)")
    p.add_argument("--params", type=Path, default=None,
                   help="learned parameters for the exact methods (default: hand-set CPTs)")
    p.add_argument("--counted-params", type=Path, default=None,
                   help="parameters learned by counting (learn --method count) for the methods that use "
                        "counted CPTs, e.g. the reference row exact_counted (default: those are left out)")
    p.add_argument("--calibration", type=Path, default=None,
                   help="calibration file of --params (from 'hhmm-fi calibrate'): the headline exact_detection "
                        "goes through its Platt map (default: none, exact_detection equals exact_detection_raw)")
    p.add_argument("--theta", type=_unit_float, default=0.5, help="threshold (default 0.5)")
    p.add_argument("--at", choices=["first", "last"], default="first", help="which failed action (default first)")
    p.add_argument("--seed", type=_seed, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_evaluate(a) -> int:
    from experiments.pipeline import evaluate, write_evaluation
    from hhmm_jax.params import default_params
    check_output_path(a.out, a.overwrite, "folder")
    traces, spec, _ = _load_traces(a.traces)
    params = {"hand": default_params(spec), "em": _params_or_default(a.params, spec, "--params")}
    if a.counted_params is not None:
        params["counted"] = _params_or_default(a.counted_params, spec, "--counted-params")
    if a.calibration is not None:
        from experiments.methods import Calibrated
        params["em_calibrated"] = Calibrated(params["em"], _calibration(a.calibration))
    cases = _labelled_cases(traces, spec, a.traces, a.at, "evaluate")
    ev, records = evaluate(traces, cases, spec, params, a.theta, a.seed)
    a.out.mkdir(parents=True, exist_ok=True)
    write_evaluation(a.out, ev, records)
    for r in ev.summary:
        print(f"{r['method']:<16} top-1 {_num(r['top1'])}  F1 {_num(r['f1_micro'])}")
    return 0


def _add_calibrate(sub):
    p = sub.add_parser("calibrate", help="fit the Platt map of a parameter file's posterior on labelled traces",
                       description="Isolates every failed plan of a labelled trace file with the failure-conditioned "
                                   "exact posterior of --params and fits logit p' = a + b logit p to the "
                                   "candidates' truth (hhmm_jax.calibration; b > 0, so rankings are unchanged). "
                                   "Writes a calibration file for 'isolate --calibration' and 'evaluate "
                                   "--calibration'. Fit it on labelled plans that the evaluation does not use.")
    p.add_argument("--traces", type=Path, required=True, help="labelled trace file (.npz)")
    p.add_argument("--params", type=Path, default=None, help="parameter file (default: hand-set CPTs)")
    p.add_argument("--at", choices=["first", "last"], default="first", help="which failed action (default first)")
    p.add_argument("--out", type=Path, required=True, help="calibration file to write (.json)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing calibration file")


def _cmd_calibrate(a) -> int:
    from experiments.methods import calibration_pairs
    from hhmm_jax.calibration import fit_platt, save_calibration
    check_output_path(a.out, a.overwrite)
    traces, spec, _ = _load_traces(a.traces)
    params = _params_or_default(a.params, spec, "--params")
    p, y = calibration_pairs(traces, _labelled_cases(traces, spec, a.traces, a.at, "calibrate"), spec, params)
    try:
        cal = fit_platt(p, y)
    except ValueError as e:
        raise CLIError(f"--traces {a.traces}: {e}") from None
    save_calibration(a.out, cal, provenance={"method": "platt", "params": str(a.params) if a.params else "hand-set",
                                             "data": str(a.traces), "at": a.at})
    print(f"wrote {a.out} (logit p' = {cal.intercept:+.3f} + {cal.slope:.3f} logit p, fitted on {cal.pairs} "
          f"labelled candidates, {cal.positives} faulty)")
    return 0


def _add_paper(sub):
    p = sub.add_parser("paper", help="the paper's scenarios (Figure 3) and Table 2",
                       description="Simulates scenarios I-III in the MJX fleet, plots the posteriors against "
                                   "time in paper and exact mode, and counts states with/without relations.")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--params", type=Path, default=None, help="parameters for exact mode (default: hand-set)")
    p.add_argument("--seed", type=_seed, default=0, help="seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_paper(a) -> int:
    from experiments.scenarios import reproduce_paper
    from hhmm_jax.fileio import atomic_write_json
    from hhmm_jax.spec import paper_spec
    check_output_path(a.out, a.overwrite, "folder")
    spec = paper_spec()
    params = _params_or_default(a.params, spec, "--params")
    res = reproduce_paper(a.out, spec, params, seed=a.seed)
    from hhmm_jax.provenance import environment_info
    atomic_write_json(a.out / "scenarios.json", {**res, "written_by": environment_info()})
    for r in res["table2"]:
        print(f"scenario {r['scenario']}: ours {r['ours_without']} -> {r['ours_with']} (gain {r['ours_gain']:.1%}); "
              f"paper {r['paper_without']} -> {r['paper_with']} ({r['paper_gain']:.1%})")
    return 0


def _add_uci(sub):
    p = sub.add_parser("uci", help="the real-data study (UCI robot execution failures)")
    p.add_argument("--data", type=Path, default=None, help="data folder (default: $HHMM_UCI_DATA or ../shared/data/...)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=_seed, default=0, help="cross-validation seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    from experiments.uci_study import add_study_options
    add_study_options(p)


def _cmd_uci(a) -> int:
    from experiments.pipeline import check_uci_dir
    from experiments.uci import default_data_dir
    from experiments.uci_study import markdown_report, run_uci_study, study_settings
    check_output_path(a.out, a.overwrite, "folder")
    if a.data is not None:
        data = check_uci_dir(a.data, "--data")
    else:
        data = check_uci_dir(default_data_dir(), "the default UCI data folder",
                             "pass --data DIR or set $HHMM_UCI_DATA")
    res = run_uci_study(data, a.out, seed=a.seed, **study_settings(a))
    print(markdown_report(res))
    print(f"wrote {a.out}: summary.json, uci.md, per_class.csv, predictions.csv and the confusion plots")
    return 0


def _add_import(sub):
    from experiments.importer import add_import
    add_import(sub)


def _cmd_import(a) -> int:
    from experiments.importer import cmd_import
    return cmd_import(a)


COMMANDS = {"run": (_add_run, _cmd_run), "simulate": (_add_simulate, _cmd_simulate),
            "import": (_add_import, _cmd_import),
            "learn": (_add_learn, _cmd_learn), "isolate": (_add_isolate, _cmd_isolate),
            "calibrate": (_add_calibrate, _cmd_calibrate),
            "evaluate": (_add_evaluate, _cmd_evaluate), "paper": (_add_paper, _cmd_paper),
            "uci": (_add_uci, _cmd_uci)}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hhmm-fi", description=__doc__.split("\n\n")[0],
                     formatter_class=argparse.RawDescriptionHelpFormatter,
                     epilog="Run 'hhmm-fi COMMAND --help' for a command's options.")
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an error too (by default an error you can fix is one line)")
    from hhmm_jax.provenance import package_version
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add, _ in COMMANDS.values():
        add(sub)
    return parser


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache (``$HHMM_FI_JAX_CACHE`` or ``~/.cache/hhmm-fi/jax``).

    A simulator rollout takes tens of seconds to compile on a small CPU; the
    cache makes every later run start in a few.
    """
    import os

    import jax
    path = Path(os.environ.get("HHMM_FI_JAX_CACHE", Path.home() / ".cache" / "hhmm-fi" / "jax"))
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


_OS_HINTS = {
    errno.ENOSPC: "free some disk space or write to another disk",
    errno.EDQUOT: "free some space in your quota or write elsewhere",
    errno.EACCES: "check the permissions or choose another location",
    errno.EPERM: "check the permissions or choose another location",
    errno.EROFS: "the file system is read-only; choose another location",
    errno.ENOENT: "check the path",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "give a file, not a folder",
}


def _error_line(e: Exception) -> str:
    """One line naming the problem and, where known, the fix."""
    from experiments.runfolder import RunFolderError
    from experiments.uci import UCIDataError
    from hhmm_jax.fileio import FileFormatError
    if isinstance(e, OSError):
        msg = f"{e.filename}: {e.strerror or e}" if e.filename else str(e.strerror or e)
        if e.errno in _OS_HINTS:
            msg += f"; {_OS_HINTS[e.errno]}"
    else:
        msg = str(e)
        if not isinstance(e, (CLIError, FileFormatError, RunFolderError, UCIDataError)):
            msg += " (hhmm-fi --debug shows where)"       # a ValueError from validation deeper down
    return "error: " + " ".join(msg.split())


def main(argv=None) -> int:
    """Run ``hhmm-fi`` (module docstring); returns the exit status.

    An error the user can fix (:class:`CLIError`, a ``ValueError`` such as
    :class:`~hhmm_jax.fileio.FileFormatError`, :class:`~experiments.runfolder.RunFolderError`
    or :class:`~experiments.uci.UCIDataError`, or an ``OSError`` such as a full
    disk) prints one line ``error: ...`` to stderr and returns 2 (with
    ``--debug``, after its traceback). Other exceptions propagate.
    """
    args = build_parser().parse_args(argv)
    try:
        enable_compilation_cache()
        return COMMANDS[args.command][1](args)
    except (CLIError, ValueError, OSError) as e:
        if args.debug:
            traceback.print_exc()
        print(_error_line(e), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
