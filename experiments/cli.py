"""``hhmm-fi``: the project's command line.

Subcommands (each with ``--help``):

- ``run``       the whole pipeline (simulate, learn, isolate, evaluate, paper, real data, report)
- ``simulate``  a fleet's traces to a trace file
- ``learn``     parameters from a trace file (EM, supervised counting, or gradient)
- ``isolate``   ranked causes for every failed plan of a trace file
- ``evaluate``  metrics of the isolation methods on a trace file
- ``paper``     the paper's scenarios (Figure 3) and Table 2
- ``uci``       the real-data study on the UCI robot execution failures
- ``bench``     the benchmarks (inference, sim, learning)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _unit_float(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {v}")
    return v


def _refuse_existing(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise SystemExit(f"error: {path} exists; pass --overwrite to replace it")


def _add_run(sub):
    p = sub.add_parser("run", help="the whole pipeline on built-in defaults",
                       description="Simulate a training, a held-out and a labelled fleet; learn CPTs by EM and "
                                   "by counting; isolate every held-out failure with five methods; evaluate; "
                                   "reproduce the paper's scenarios and Table 2; study the UCI data; write "
                                   "report.html in the run folder.")
    p.add_argument("--out", type=Path, default=Path("runs/main"), help="run folder (default: runs/main)")
    p.add_argument("--seed", type=int, default=0, help="master seed (default 0); same seed, same numbers")
    p.add_argument("--scale", choices=["cpu", "gpu", "tiny"], default="cpu",
                   help="fleet sizes: cpu (a few minutes on 2 cores, default), gpu (thousands of robots), "
                        "tiny (smoke test)")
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
                        "../shared/data/uci-robot-execution-failures beside the repository)")
    p.add_argument("--no-scenarios", action="store_true", help="skip the paper's scenarios and Table 2")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run in the same folder")


def _cmd_run(a) -> int:
    from experiments.pipeline import RunConfig, run_pipeline
    cfg = RunConfig(seed=a.seed, scale="gpu" if a.gpu else a.scale, source=a.source, theta=a.theta, at=a.at,
                    max_objects=a.max_objects, uci_data=str(a.uci_data) if a.uci_data else None,
                    scenarios=not a.no_scenarios)
    report = run_pipeline(cfg, a.out, overwrite=a.overwrite, resume=a.resume)
    summary = json.loads((a.out / "metrics.json").read_text())["summary"]
    print(f"\nIsolation on {summary[0]['cases'] if summary else 0} held-out failures (top-1 accuracy, 95% CI):")
    for r in summary:
        print(f"  {r['method']:<16} {r['top1']:.3f}  [{r['top1_ci'][0]:.3f}, {r['top1_ci'][1]:.3f}]  {r['description']}")
    print(f"\nreport: {report}")
    return 0


def _add_simulate(sub):
    p = sub.add_parser("simulate", help="simulate a fleet and write its traces",
                       description="Random plans under random faults; writes a trace file (hhmm_jax.traces, "
                                   "version 1) with ground truth.")
    p.add_argument("--out", type=Path, required=True, help="trace file to write (.npz)")
    p.add_argument("--robots", type=_positive_int, default=32, help="fleet size (default 32)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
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
    _refuse_existing(a.out, a.overwrite)
    spec = paper_spec()
    key = jax.random.PRNGKey(a.seed)
    if a.source == "model":
        from experiments.pipeline import model_truth_params
        from hhmm_jax.sampling import sample
        tr = sample(key, spec, model_truth_params(spec), a.robots, max_objects=a.max_objects)
    else:
        from experiments.pipeline import sim_config
        from mjx_env.fleet import simulate_fleet
        try:
            cfg = sim_config(a.max_objects, a.impl)
        except ValueError as e:   # e.g. --impl warp without warp-lang
            print(f"error: {e}", file=sys.stderr)
            return 2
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
    p.add_argument("--max-iter", type=_positive_int, default=50, help="EM iterations / gradient steps (default 50)")
    p.add_argument("--tol", type=float, default=1e-5, help="EM relative log-likelihood tolerance (default 1e-5)")
    p.add_argument("--seed", type=int, default=0, help="seed of gradient minibatches (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing parameter file")


def _cmd_learn(a) -> int:
    import jax

    from hhmm_jax.params import HHMMParams, default_params, load_params, save_params
    from hhmm_jax.traces import load_traces
    _refuse_existing(a.out, a.overwrite)
    traces, spec, _ = load_traces(a.traces)
    init = load_params(a.init, spec)[0] if a.init else default_params(spec)
    prov = {"method": a.method, "data": str(a.traces), "seed": a.seed}
    if a.method == "em":
        if not 0 <= a.tol < 1:
            raise SystemExit(f"error: --tol must lie in [0, 1), got {a.tol}")
        from learning.em import fit_em
        res = fit_em(init, traces.batch, spec, max_iter=a.max_iter, tol=a.tol, prior=1.0)
        params = res.params
        prov.update(iterations=int(res.n_iter), final_log_likelihood=float(res.final_log_likelihood))
    elif a.method == "count":
        from learning.counting import fit_supervised
        params = fit_supervised(traces, spec, init, prior=1.0, noisy_or=True).params
    else:
        from learning.gradient import fit_gradient
        res = fit_gradient(init, traces.batch, spec, jax.random.PRNGKey(a.seed), max_steps=a.max_iter)
        params = res.params
    import numpy as np
    params = HHMMParams(*(np.asarray(x, np.float64) for x in params))
    save_params(a.out, params, spec, provenance=prov)
    print(f"wrote {a.out} ({a.method})")
    return 0


def _add_isolate(sub):
    p = sub.add_parser("isolate", help="rank the causes of each failed plan in a trace file",
                       description="For every plan with a failed action: the related failure models ranked by "
                                   "P(faulty), those over theta, and (exact mode) the noisy-OR posterior.")
    p.add_argument("--traces", type=Path, required=True, help="trace file (.npz)")
    p.add_argument("--params", type=Path, default=None, help="parameter file (default: hand-set CPTs)")
    p.add_argument("--mode", choices=["exact", "paper"], default="exact", help="inference mode (default exact)")
    p.add_argument("--at", choices=["first", "last", "every"], default="first", help="which failed action (default first)")
    p.add_argument("--theta", type=_unit_float, default=0.5, help="threshold (default 0.5)")
    p.add_argument("--out", type=Path, default=None, help="write JSON records here (default: print them)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")


def _cmd_isolate(a) -> int:
    import numpy as np

    from hhmm_jax.fileio import atomic_write_json
    from hhmm_jax.inference import filter_exact
    from hhmm_jax.isolation import condition_on_action, isolation_records, rank_candidates
    from hhmm_jax.paper import paper_posterior
    from hhmm_jax.params import default_params, load_params
    from hhmm_jax.traces import load_traces
    if a.out:
        _refuse_existing(a.out, a.overwrite)
    traces, spec, _ = load_traces(a.traces)
    params = load_params(a.params, spec)[0] if a.params else default_params(spec)
    b = traces.batch
    probs = (filter_exact(params, b).p_up_action_end if a.mode == "exact"
             else paper_posterior(params, b).action_upper_faulty)
    ranking = rank_candidates(probs, b, at=a.at, theta=a.theta)
    posterior = None
    if a.mode == "exact" and a.at != "every":
        posterior = condition_on_action(probs, b, params, at=a.at)
    names, objects = _model_names(spec, b)
    records = isolation_records(ranking, names=names, objects=objects, posterior=posterior)
    out = {"traces": str(a.traces), "mode": a.mode, "at": a.at, "theta": a.theta,
           "plans": [{"plan": i, "found": bool(np.asarray(ranking.found)[i].any()), "causes": r}
                     for i, r in enumerate(records)]}
    if a.out:
        atomic_write_json(a.out, out)
        print(f"wrote {a.out}")
    else:
        json.dump(out, sys.stdout, indent=1)
        print()
    return 0


def _model_names(spec, batch):
    """Display names and object labels of each plan's models, from the batch alone (as :func:`instantiate_models`)."""
    import numpy as np

    from hhmm_jax.spec import default_object_name
    mt, mo, mm = (np.asarray(x) for x in (batch.model_type, batch.model_object, batch.model_mask))
    names, objects = [], []
    for b in range(mt.shape[0]):
        n, o = [], []
        for m in range(mt.shape[1]):
            if not mm[b, m]:
                n.append("")
                o.append("")
                continue
            ft = spec.failure_types[mt[b, m]].name
            obj = "" if mo[b, m] < 0 else default_object_name(int(mo[b, m]))
            n.append(f"{ft}({obj})" if obj else ft)
            o.append(obj)
        names.append(n)
        objects.append(o)
    return names, objects


def _add_evaluate(sub):
    p = sub.add_parser("evaluate", help="metrics of the isolation methods on a trace file",
                       description="Runs every method on the failed plans of a labelled trace file and writes "
                                   "metrics.json, metrics.csv and cases.csv.")
    p.add_argument("--traces", type=Path, required=True, help="labelled trace file (.npz)")
    p.add_argument("--params", type=Path, default=None,
                   help="learned parameters for the exact methods (default: hand-set CPTs)")
    p.add_argument("--theta", type=_unit_float, default=0.5, help="threshold (default 0.5)")
    p.add_argument("--at", choices=["first", "last"], default="first", help="which failed action (default first)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_evaluate(a) -> int:
    from experiments import metrics as M
    from experiments.methods import evaluation_cases
    from experiments.pipeline import evaluate, summary_rows
    from hhmm_jax.fileio import atomic_write_json
    from hhmm_jax.params import default_params, load_params
    from hhmm_jax.traces import load_traces
    _refuse_existing(a.out / "metrics.json", a.overwrite)
    traces, spec, _ = load_traces(a.traces)
    hand = default_params(spec)
    learned = load_params(a.params, spec)[0] if a.params else hand
    cases = evaluation_cases(traces, at=a.at)
    if len(cases.plan) == 0:
        raise SystemExit(f"error: {a.traces} has no failed plan to evaluate")
    metrics, records = evaluate(traces, cases, spec, {"hand": hand, "em": learned, "counted": learned},
                                a.theta, a.seed)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(metrics)
    atomic_write_json(a.out / "metrics.json", M.to_jsonable({"methods": metrics, "summary": rows}))
    M.write_csv(a.out / "cases.csv", records)
    M.write_csv(a.out / "metrics.csv", [{**r, "top1_ci": str(r["top1_ci"])} for r in rows])
    for r in rows:
        print(f"{r['method']:<16} top-1 {r['top1']:.3f}  F1 {r['f1_micro']:.3f}")
    return 0


def _add_paper(sub):
    p = sub.add_parser("paper", help="the paper's scenarios (Figure 3) and Table 2",
                       description="Simulates scenarios I-III in the MJX fleet, plots the posteriors against "
                                   "time in paper and exact mode, and counts states with/without relations.")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--params", type=Path, default=None, help="parameters for exact mode (default: hand-set)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_paper(a) -> int:
    from experiments.scenarios import reproduce_paper
    from hhmm_jax.fileio import atomic_write_json
    from hhmm_jax.params import default_params, load_params
    from hhmm_jax.spec import paper_spec
    _refuse_existing(a.out / "scenarios.json", a.overwrite)
    spec = paper_spec()
    params = load_params(a.params, spec)[0] if a.params else default_params(spec)
    res = reproduce_paper(a.out, spec, params, seed=a.seed)
    atomic_write_json(a.out / "scenarios.json", res)
    for r in res["table2"]:
        print(f"scenario {r['scenario']}: ours {r['ours_without']} -> {r['ours_with']} (gain {r['ours_gain']:.1%}); "
              f"paper {r['paper_without']} -> {r['paper_with']} ({r['paper_gain']:.1%})")
    return 0


def _add_uci(sub):
    p = sub.add_parser("uci", help="the real-data study (UCI robot execution failures)")
    p.add_argument("--data", type=Path, default=None, help="data folder (default: $HHMM_UCI_DATA or ../shared/data/...)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="cross-validation seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def _cmd_uci(a) -> int:
    from experiments.pipeline import default_uci_dir
    from experiments.uci import run_uci_study
    _refuse_existing(a.out / "uci_summary.json", a.overwrite)
    res = run_uci_study(a.data or default_uci_dir(), a.out, seed=a.seed)
    print(json.dumps(res.get("summary", res), indent=1, default=str)[:4000])
    return 0


def _add_bench(sub):
    p = sub.add_parser("bench", help="run a benchmark script (arguments pass through)",
                       description="hhmm-fi bench {inference,sim,learning} [-- script options]; see each "
                                   "script's --help.")
    p.add_argument("which", choices=["inference", "sim", "learning"])
    p.add_argument("args", nargs=argparse.REMAINDER, help="options for the benchmark script")


def _cmd_bench(a) -> int:
    import importlib
    mod = importlib.import_module(f"experiments.bench_{a.which}")
    args = [x for x in a.args if x != "--"]
    return int(mod.main(args) or 0)


COMMANDS = {"run": (_add_run, _cmd_run), "simulate": (_add_simulate, _cmd_simulate),
            "learn": (_add_learn, _cmd_learn), "isolate": (_add_isolate, _cmd_isolate),
            "evaluate": (_add_evaluate, _cmd_evaluate), "paper": (_add_paper, _cmd_paper),
            "uci": (_add_uci, _cmd_uci), "bench": (_add_bench, _cmd_bench)}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hhmm-fi", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Run 'hhmm-fi COMMAND --help' for a command's options.")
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


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    enable_compilation_cache()
    from hhmm_jax.fileio import FileFormatError
    from experiments.runfolder import RunFolderError
    try:
        return COMMANDS[args.command][1](args)
    except (FileFormatError, RunFolderError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
