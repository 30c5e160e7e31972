"""Does the simulator's physics follow the relation table? Fault type x action -> failure and symptom rates.

Simulates ``--robots`` robots (random plans and faults, the main job's fleet
settings by default: 1-2 objects a plan, 200 observation steps an object,
``FaultRates()``) and measures, from the traces' ground truth:

* **failure rates**: for each fault type x action type, P(action fails | the fault
  is active during it) and P(action fails | it is not), beside the relation
  table (Table 1 of the paper); and P(action fails | no fault at all active);
* **symptom rates**: for each fault type, each of its own channels and each
  action type, the share of abnormal symbols (symbol > 0 of the observed ones)
  on steps where the fault is active and where it is not, read from
  ``extras["all_symbols"]`` (so also on steps where the model is passive);
* **uncaused failures**: the share of failed actions with no related model whose
  fault is active (the model's ``u_action`` label, what isolation is scored
  against), split into "no fault active at all" and "only unrelated faults
  active", by action type, at each plan's first failed action (the case the
  main job isolates) and at every failed action.

"Active during an action" means active at its last step (faults persist). A
per-object fault concerns the action's object (vision of X; the external
agent moved X); on ``move_to_loc``, which has no object, any of the plan's
objects. The shared External model's label counts an event on any object.

Writes a JSON document (schema ``hhmm-fi/fault-table``) and a Markdown
report, atomically (its run time: docs/benchmarks.md). Example::

    PYTHONPATH=. nice .venv/bin/python benchmarks/fault_table.py --robots 256 --seed 0 \\
        --json benchmarks/results/fault_table.json --md benchmarks/results/fault_table.md \\
        --chunks-dir runs/fault_table_s0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

SCHEMA, VERSION = "hhmm-fi/fault-table", 1
NEVER = 1 << 30


# ---- analysis (pure NumPy over traces) ---------------------------------------------------------

def _onset(extras: dict, fault: str, slot: np.ndarray) -> np.ndarray:
    """``[B, X]`` onset step of ``fault`` as it concerns object ``slot`` ``[B, X]`` (-1: any of the
    plan's objects); :data:`NEVER` where the robot has no such fault."""
    B = slot.shape[0]
    plan_slots = np.asarray(extras["object_slot"])                                   # [B, O], -1 padding
    if fault == "vision":
        vis = np.asarray(extras["vis_onset"]).astype(np.int64)                       # [B, 3]
        per_obj = np.where(plan_slots >= 0, np.take_along_axis(vis, np.clip(plan_slots, 0, None), 1), NEVER)
        own = np.take_along_axis(vis, np.clip(slot, 0, None), 1)
        return np.where(slot >= 0, own, per_obj.min(1, keepdims=True))
    if fault in ("localization", "gripper"):
        key = {"localization": "loc_onset", "gripper": "grip_onset"}[fault]
        return np.broadcast_to(np.asarray(extras[key]).astype(np.int64)[:, None], slot.shape)
    if fault == "external":     # the step the agent acted at (it waits while the object is held)
        on = np.asarray(extras.get("ext_event", extras["ext_onset"])).astype(np.int64)[:, None]
        es = np.asarray(extras["ext_slot"])[:, None]
        return np.where((slot < 0) | (slot == es), on, NEVER) * np.ones((B, 1), np.int64)
    raise ValueError(f"fault_table: no onset for fault type {fault!r}")


def _slots(extras: dict, obj_index: np.ndarray) -> np.ndarray:
    """World slot of plan objects ``obj_index`` ``[B, X]`` (-1 stays -1)."""
    plan_slots = np.asarray(extras["object_slot"])
    s = np.take_along_axis(plan_slots, np.clip(obj_index, 0, None), 1)
    return np.where(obj_index >= 0, s, -1)


def _rate(k, n):
    return float(k) / float(n) if n else None


def analyse(traces, spec) -> dict:
    """Failure, symptom and uncaused-failure tables of ``traces`` (simulator traces: fault fields,
    ``object_slot`` and ``all_symbols`` in ``extras``). Returns a JSON-ready dict."""
    b = traces.batch
    ex = traces.extras
    for need in ("object_slot", "vis_onset", "loc_onset", "grip_onset", "ext_onset", "ext_slot", "all_symbols"):
        if need not in ex:
            raise ValueError(f"traces.extras[{need!r}]: missing; fault_table needs traces from mjx_env.simulate_fleet")
    atype, aobj = np.asarray(b.action_type), np.asarray(b.action_object)
    amask, status = np.asarray(b.action_mask), np.asarray(b.action_status)
    astart, aend = np.asarray(b.action_start), np.asarray(b.action_end)
    mtype, mobj, mmask = np.asarray(b.model_type), np.asarray(b.model_object), np.asarray(b.model_mask)
    related, u_action = np.asarray(b.related), np.asarray(traces.labels.u_action)
    sa, smask = np.asarray(b.step_action), np.asarray(b.step_mask)
    sym = np.asarray(ex["all_symbols"])                                              # [B, T, M, C]
    B, T, M, C = sym.shape
    names, actions = spec.failure_type_names, spec.action_types
    finished = amask & (status != 2)
    failed = amask & (status == 1)
    aslot = _slots(ex, aobj)                                                         # [B, K]
    last = aend - 1
    on_at_end = {f: _onset(ex, f, aslot) <= last for f in names}                     # [B, K] each
    any_on = np.any([on_at_end[f] for f in names], axis=0)

    failure = {}
    for f in names:
        failure[f] = {}
        for ai, a in enumerate(actions):
            sel = finished & (atype == ai)
            w, wo = sel & on_at_end[f], sel & ~on_at_end[f]
            only = w & ~np.any([on_at_end[g] for g in names if g != f], axis=0)
            failure[f][a] = dict(n_with=int(w.sum()), fail_with=int((w & failed).sum()),
                                 p_with=_rate((w & failed).sum(), w.sum()),
                                 n_only=int(only.sum()), fail_only=int((only & failed).sum()),
                                 p_only=_rate((only & failed).sum(), only.sum()),
                                 n_without=int(wo.sum()), fail_without=int((wo & failed).sum()),
                                 p_without=_rate((wo & failed).sum(), wo.sum()))
    clean = {}
    for ai, a in enumerate(actions):
        sel = finished & (atype == ai) & ~any_on
        clean[a] = dict(n=int(sel.sum()), fail=int((sel & failed).sum()), p=_rate((sel & failed).sum(), sel.sum()))

    # symptoms: model m at step t, in an action of type a, the model "for" that action (bound to its
    # object, or unbound; every model of the type on move_to_loc)
    k_t = np.clip(sa, 0, None)
    a_t = np.where(smask, np.take_along_axis(atype, k_t, 1), -1)                     # [B, T]
    obj_t = np.take_along_axis(aobj, k_t, 1)
    slot_t = np.take_along_axis(aslot, k_t, 1)
    mslot = _slots(ex, mobj)                                                         # [B, M]
    t_idx = np.arange(T)[None, :, None]
    first_onset = np.min([_onset(ex, f, -np.ones((B, 1), np.int64)) for f in names], axis=0)   # [B, 1]
    clean_t = (np.arange(T)[None, :] < first_onset)[:, :, None]                               # no fault yet
    symptoms = {}
    for fi, f in enumerate(names):
        is_f = mmask & (mtype == fi)                                                  # [B, M]
        for_action = is_f[:, None, :] & ((mobj[:, None, :] < 0) | (obj_t[:, :, None] < 0)
                                         | (mobj[:, None, :] == obj_t[:, :, None]))  # [B, T, M]
        slot_bt_m = np.where(mobj[:, None, :] >= 0, mslot[:, None, :], slot_t[:, :, None])
        on = _onset(ex, f, slot_bt_m.reshape(B, T * M)).reshape(B, T, M) <= t_idx
        symptoms[f] = {}
        for c, ch in enumerate(spec.failure_types[fi].channels):
            s = sym[..., c]
            obs = s >= 0
            symptoms[f][ch.name] = {}
            for ai, a in enumerate(actions):
                sel = for_action & (a_t == ai)[:, :, None] & obs
                w, wo, cl = sel & on, sel & ~on, sel & clean_t
                symptoms[f][ch.name][a] = dict(n_with=int(w.sum()), abnormal_with=_rate((w & (s > 0)).sum(), w.sum()),
                                               n_without=int(wo.sum()),
                                               abnormal_without=_rate((wo & (s > 0)).sum(), wo.sum()),
                                               n_no_fault=int(cl.sum()),
                                               abnormal_no_fault=_rate((cl & (s > 0)).sum(), cl.sum()))

    # uncaused failures
    caused = np.any(related & (u_action == 1), axis=2)                               # [B, K]
    own_obj = np.zeros_like(caused)
    for fi, f in enumerate(names):
        rel_f = np.any(related & (mtype[:, None, :] == fi), axis=2)
        own_obj |= rel_f & on_at_end[f]
    step_k = sa[:, :, None] == np.arange(amask.shape[1])[None, None, :]              # [B, T, K]
    abn_step = np.any((sym > 0), axis=3)                                             # [B, T, M]
    abn_k = np.einsum("btk,btm->bkm", step_k.astype(np.int32), abn_step.astype(np.int32)) > 0
    abnormal_related = np.any(abn_k & related, axis=2)                               # [B, K]
    first = failed & (np.cumsum(failed, axis=1) == 1)
    uncaused = {}
    for scope, sel in (("first_failure", first), ("every_failure", failed)):
        rows = {}
        for ai, a in enumerate(list(actions) + ["all"]):
            s = sel & ((atype == ai) if a != "all" else True)
            un = s & ~caused
            rows[a] = dict(failures=int(s.sum()), uncaused=int(un.sum()), share=_rate(un.sum(), s.sum()),
                           no_fault_active=int((un & ~any_on).sum()), only_unrelated=int((un & any_on).sum()),
                           uncaused_with_abnormal_related_symbols=int((un & abnormal_related).sum()),
                           caused_on_own_object=int((s & own_obj).sum()))
        uncaused[scope] = rows
    return dict(failure=failure, no_fault_active=clean, symptoms=symptoms, uncaused=uncaused,
                relations={a: list(r) for a, r in spec.relations},
                plans=int(B), plans_with_failure=int(failed.any(1).sum()), actions=int(finished.sum()),
                failed_actions=int(failed.sum()))


# ---- report -------------------------------------------------------------------------------------

def _p(x, n=None):
    s = "–" if x is None else f"{x:.2f}"
    return s if n is None else f"{s} ({n})"


def markdown(doc: dict) -> str:
    """The Markdown report of an :func:`analyse` document (plus run metadata)."""
    t = doc["table"]
    acts = list(t["no_fault_active"])
    rel = t["relations"]
    faults = list(t["failure"])
    L = [f"# Fault type x action: failure and symptom rates of the MJX fleet", "",
         f"Command: `{doc['command']}`  ", f"Seed {doc['seed']}, {doc['robots']} robots "
         f"({t['plans_with_failure']} plans with a failure, {t['failed_actions']} failed of {t['actions']} finished "
         f"actions), {doc['config']}.", "",
         "## Failure rates", "",
         "P(action fails | fault active during it) (actions), then P(fails | not active); "
         "**R** marks the relation table's pairs (Table 1 of the paper).", "",
         "| fault \\ action | " + " | ".join(acts) + " |", "|---|" + "---|" * len(acts)]
    for f in faults:
        cells = []
        for a in acts:
            r = t["failure"][f][a]
            mark = "**R** " if f in rel.get(a, []) else ""
            cells.append(f"{mark}{_p(r['p_with'], r['n_with'])} / {_p(r['p_without'], r['n_without'])}")
        L.append(f"| {f} | " + " | ".join(cells) + " |")
    L.append("| no fault active | " + " | ".join(_p(t["no_fault_active"][a]["p"], t["no_fault_active"][a]["n"])
                                          for a in acts) + " |")
    L += ["", "P(action fails | this fault is the only one active during it) (actions): the fault's own "
          "cause strength.", "", "| fault \\ action | " + " | ".join(acts) + " |", "|---|" + "---|" * len(acts)]
    for f in faults:
        L.append(f"| {f} | " + " | ".join(("**R** " if f in rel.get(a, []) else "")
                                          + _p(t["failure"][f][a]["p_only"], t["failure"][f][a]["n_only"])
                                          for a in acts) + " |")
    L += ["", "## Symptom rates", "",
          "Share of abnormal symbols (symbol > 0) among observed ones, on steps where the fault is active / "
          "not active / no fault of any type is active yet (observed steps in parentheses), in the fault "
          "type's own channels, all steps (also where the model is passive). \"Not active\" includes the "
          "symptoms other faults cause in this channel (e.g. a grasp that another fault puts beside the object "
          "may push it, a scene symptom).", "",
          "| fault: channel | " + " | ".join(acts) + " |", "|---|" + "---|" * len(acts)]
    for f in faults:
        for ch, row in t["symptoms"][f].items():
            L.append(f"| {f}: {ch} | " + " | ".join(
                f"{_p(row[a]['abnormal_with'], row[a]['n_with'])} / {_p(row[a]['abnormal_without'], row[a]['n_without'])}"
                f" / {_p(row[a]['abnormal_no_fault'], row[a]['n_no_fault'])}"
                for a in acts) + " |")
    for scope, title in (("first_failure", "each plan's first failed action"), ("every_failure", "every failed action")):
        u = t["uncaused"][scope]
        L += ["", f"## Failures with no injected related cause: {title}", "",
              "| action | failures | uncaused | share | no fault active | only unrelated faults | "
              "uncaused with abnormal related symbols | related fault on the action's own object |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for a, r in u.items():
            L.append(f"| {a} | {r['failures']} | {r['uncaused']} | {_p(r['share'])} | {r['no_fault_active']} | "
                     f"{r['only_unrelated']} | {r['uncaused_with_abnormal_related_symbols']} | "
                     f"{r['caused_on_own_object']} |")
    return "\n".join(L) + "\n"


# ---- command line ---------------------------------------------------------------------------------

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk-size", type=int, default=32, help="robots per compiled chunk (default 32, as the main job)")
    ap.add_argument("--max-objects", type=int, default=2, help="objects per plan, 1..this (default 2, as the main job)")
    ap.add_argument("--steps", type=int, default=None, help="observation steps (default 200 x --max-objects)")
    ap.add_argument("--variant", default="base", help="physics model variant (mjx_env.world.MODEL_VARIANTS)")
    ap.add_argument("--chunks-dir", default=None, help="write/reuse finished chunks here (resume)")
    ap.add_argument("--json", default=None, help="write the JSON document here")
    ap.add_argument("--md", default=None, help="write the Markdown report here")
    a = ap.parse_args(argv)
    if a.robots < 1 or a.chunk_size < 1:
        raise SystemExit("--robots/--chunk-size: must be >= 1")
    import jax

    from experiments.cli import enable_compilation_cache
    from hhmm_jax.fileio import atomic_write, atomic_write_json
    from hhmm_jax.spec import paper_spec
    from mjx_env.env import SimConfig
    from mjx_env.faults import FaultRates
    from mjx_env.fleet import simulate_fleet

    enable_compilation_cache()
    steps = a.steps or 200 * a.max_objects
    try:
        cfg = SimConfig(n_steps=steps, variant=a.variant)
    except ValueError as e:
        raise SystemExit(str(e))
    spec, rates = paper_spec(), FaultRates()
    tr = simulate_fleet(jax.random.fold_in(jax.random.PRNGKey(a.seed), 2), cfg, n_robots=a.robots, rates=rates,
                        spec=spec, chunk_size=min(a.chunk_size, a.robots), out_dir=a.chunks_dir,
                        max_objects=a.max_objects)
    doc = dict(schema=SCHEMA, schema_version=VERSION,
               command="python benchmarks/fault_table.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               seed=a.seed, robots=a.robots, config=repr(cfg), rates=repr(rates), max_objects=a.max_objects,
               table=analyse(tr, spec))
    md = markdown(doc)
    if a.json:
        atomic_write_json(a.json, doc)
    if a.md:
        atomic_write(a.md, lambda fh: fh.write(md), mode="w")
    print(md)


if __name__ == "__main__":
    main()
