"""Your own robot's logs in: a table of steps (CSV or Parquet) and a spec file -> a traces file.

``hhmm-fi import --spec SPEC --log LOG --out traces.npz`` reads a log with one
row per observation step and writes a :mod:`hhmm_jax.traces` file that
``learn``, ``isolate``, ``evaluate`` and ``run --traces`` take like a
simulated fleet's. The spec file (:mod:`hhmm_jax.spec_file`) names the
object classes, action types, failure types, channels and relations.

Log columns (a header row, then one row per step, plans one after another):

- ``plan`` (required): the plan's id; a plan's rows are contiguous.
- ``step`` (optional): an integer; within a plan, consecutive and in order
  (the first may be any number). Without it, row order is step order.
- ``action`` (required): the action type running at this step.
- ``target``: the action's object (a declared object's name) or, for
  actions without an object, a location (free text, may be empty).
- ``status``: ``success``, ``failure``, ``running`` or empty. Consecutive
  rows with the same action and target are one action, ended early where a
  row says ``success`` or ``failure`` and the next row says something else
  (a new attempt). Its status is the one on its last row, so give it there;
  earlier rows may be empty, ``running`` or repeat it. Only a plan's last
  action may be ``running``. (Two attempts in a row with the status on every
  row and the same outcome read as one action: give the status on the last
  row only.)
- ``objects``: the plan's objects as ``name:class;name:class`` on its first
  row (later rows empty or the same), e.g. ``cup1:cup;bottle1:bottle``.
  Names keep: isolation reports ``vision(cup1)``.
- one column per sensor channel: ``<failure_type>.<channel>`` (e.g.
  ``gripper.pressure``) or, for a failure type bound to objects,
  ``<failure_type>(<object>).<channel>`` (e.g. ``vision(cup1).similarity``);
  every channel of every model of every plan needs its column. A cell holds
  a symbol name, or a raw number for a channel with thresholds (cut as the
  spec says), or a symbol index for a categorical channel; empty (Parquet:
  null or NaN) = not observed. Readings of a model while the running action
  does not relate to it are ignored (the model is passive then).
- ``truth.<model>`` (optional, e.g. ``truth.vision(cup1)``, ``truth.gripper``):
  ground truth for ``evaluate``: ``1``/``faulty`` or ``0``/``ok`` per step,
  empty = unknown. A model's truth during an action is its value on the
  action's last row that has one. If any truth column is given, every model
  needs one. Without truth columns the traces are unlabelled (``learn --method
  em`` and ``isolate`` work; ``evaluate`` needs labels).

Other columns (timestamps, notes) are ignored and listed in the summary.
Every problem raises :class:`LogError` naming the file, the row (CSV: its
line number; Parquet: its row number, 1 = first data row) and the column.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hhmm_jax.batch import Action, Plan, build_batch, resolve_shape, take_plans
from hhmm_jax.fileio import FileFormatError
from hhmm_jax.spec import ChannelSpec, Spec, instantiate_models
from hhmm_jax.traces import Labels, Traces, load_traces

REQUIRED = ("plan", "action", "status")
STATUSES = ("success", "failure", "running")
_SENSOR = re.compile(r"^(?P<ft>[A-Za-z_][A-Za-z0-9_\-]*)(?:\((?P<obj>[^()]*)\))?\.(?P<ch>[^.()]+)$")
_OBJECT_NAME = re.compile(r"^[^\s:;(),]+$")


class LogError(FileFormatError):
    """A log cannot be imported; the message names the file, row and column."""


@dataclasses.dataclass
class Table:
    """A log read into memory.

    Attributes:
      path: the file (for messages).
      header: the column names.
      rows: one list of cells per data row (``str``, numbers or ``None``).
      where: the row's name in messages, e.g. ``"line 7"`` (CSV) or ``"row 6"`` (Parquet).
    """

    path: Path
    header: list[str]
    rows: list[list[Any]]
    where: list[str]


@dataclasses.dataclass(frozen=True)
class Imported:
    """What :func:`import_log` made: the traces and what the summary says about them."""

    traces: Traces
    plan_ids: list[str]
    labelled: bool
    ignored_columns: list[str]


# ---- reading --------------------------------------------------------------------------------------

def read_table(path: str | Path, fmt: str | None = None) -> Table:
    """Read a CSV (``fmt="csv"``) or Parquet (``"parquet"``) log; default: from the file's suffix."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: file not found")
    if fmt is None:
        fmt = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}.get(path.suffix.lower())
        if fmt is None:
            raise LogError(f"{path}: unknown log format {path.suffix!r}; name it .csv or .parquet, or pass --format")
    if path.stat().st_size == 0:
        raise LogError(f"{path}: file is empty; a log needs a header row and one row per step")
    table = _read_csv(path) if fmt == "csv" else _read_parquet(path)
    if not table.rows:
        raise LogError(f"{path}: no data rows after the header; a log needs one row per step")
    seen = set()
    for c in table.header:
        if c in seen:
            raise LogError(f"{path}: column {c!r} appears twice in the header")
        seen.add(c)
    return table


def _read_csv(path: Path) -> Table:
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader, [])]
            rows, where = [], []
            for row in reader:
                if not any(cell.strip() for cell in row):
                    continue                                    # blank line
                if len(row) != len(header):
                    raise LogError(f"{path}: line {reader.line_num}: {len(row)} cells, but the header has "
                                   f"{len(header)} columns")
                rows.append(row)
                where.append(f"line {reader.line_num}")
    except UnicodeDecodeError as e:
        raise LogError(f"{path}: not UTF-8 text ({e}); save the log as UTF-8 CSV") from e
    except csv.Error as e:
        raise LogError(f"{path}: not a readable CSV file: {e}") from e
    if not header or not any(header):
        raise LogError(f"{path}: file is empty; a log needs a header row and one row per step")
    return Table(path, header, rows, where)


def _read_parquet(path: Path) -> Table:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise LogError(f"{path}: reading Parquet needs pyarrow; install it with pip install 'hhmm-fi[parquet]' "
                       "(or pip install pyarrow)") from None
    try:
        t = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 -- arrow raises several types for a damaged file
        raise LogError(f"{path}: not a readable Parquet file: {type(e).__name__}: {e}") from e
    header = [str(n) for n in t.column_names]
    cols = [t.column(i).to_pylist() for i in range(t.num_columns)]
    rows = [list(r) for r in zip(*cols)]
    return Table(path, header, rows, [f"row {i + 1}" for i in range(len(rows))])


# ---- cells -----------------------------------------------------------------------------------------

def _is_missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v)) or (isinstance(v, str) and not v.strip())


def _text(v: Any) -> str:
    if _is_missing(v):
        return ""
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return str(v).strip()


def _number(v: Any) -> float | None:
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)):
        return float(v)
    try:
        return float(str(v).strip())
    except ValueError:
        return None


def channel_symbol(ch: ChannelSpec, v: Any) -> int:
    """The symbol index of one cell of a sensor column; ``-1`` if empty. Raises ``ValueError``."""
    if _is_missing(v):
        return -1
    text = _text(v)
    if text in ch.symbols:
        return ch.symbols.index(text)
    x = _number(v)
    if ch.thresholds is not None:
        if x is None or not math.isfinite(x):
            raise ValueError(f"{text!r} is not a finite number (cut at {list(ch.thresholds)}) nor one of the "
                             f"symbols {list(ch.symbols)}; leave the cell empty for a missing reading")
        return ch.discretise(x)
    if x is not None and x.is_integer():
        if 0 <= x < ch.n_symbols:
            return int(x)
        raise ValueError(f"symbol {int(x)} out of range: the channel's symbols are 0..{ch.n_symbols - 1} "
                         f"({', '.join(ch.symbols)})")
    raise ValueError(f"{text!r} is not a symbol of this channel; expected one of {list(ch.symbols)} "
                     f"(or an index 0..{ch.n_symbols - 1})")


def _truth(v: Any) -> int:
    if _is_missing(v):
        return -1
    t = _text(v).lower()
    if t in ("0", "ok", "false"):
        return 0
    if t in ("1", "faulty", "true"):
        return 1
    raise ValueError(f"{_text(v)!r} is not a truth value; use 1 (faulty), 0 (ok) or leave it empty (unknown)")


# ---- columns --------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Columns:
    index: dict[str, int]                       # every column name -> position
    sensors: dict[tuple[str, str, str], int]    # (failure type, object or "", channel) -> position
    truth: dict[tuple[str, str], int]           # (failure type, object or "") -> position
    ignored: list[str]


def _parse_header(table: Table, spec: Spec) -> _Columns:
    path = table.path
    index = {c: i for i, c in enumerate(table.header)}
    need = list(REQUIRED)
    if spec.action_takes_object().any() or spec.object_bound().any():
        need += ["target", "objects"]
    for c in need:
        if c not in index:
            raise LogError(f"{path}: missing column {c!r}; the header has {table.header}")
    fts = {f.name: f for f in spec.failure_types}
    sensors, truth, ignored = {}, {}, []
    known = set(REQUIRED) | {"target", "objects", "step"}
    for c, i in index.items():
        if c in known:
            continue
        if c.startswith("truth."):
            m = _SENSOR.match(c[len("truth."):] + ".x")
            ft, obj = (m.group("ft"), m.group("obj")) if m else (None, None)
            if ft not in fts:
                raise LogError(f"{path}: column {c!r}: no failure model {c[6:]!r}; truth columns are "
                               f"truth.<type> or truth.<type>(<object>) with types {list(fts)}")
            _check_binding(path, c, fts[ft], obj)
            truth[ft, obj or ""] = i
            continue
        m = _SENSOR.match(c)
        if m is None:
            ignored.append(c)
            continue
        ft, obj, ch = m.group("ft"), m.group("obj"), m.group("ch")
        if ft not in fts:
            raise LogError(f"{path}: column {c!r}: unknown failure type {ft!r}; the spec's failure types are "
                           f"{list(fts)} (rename the column, or remove the '.' if it is not a sensor)")
        if ch not in [x.name for x in fts[ft].channels]:
            raise LogError(f"{path}: column {c!r}: failure type {ft!r} has no channel {ch!r}; its channels are "
                           f"{[x.name for x in fts[ft].channels]}")
        _check_binding(path, c, fts[ft], obj)
        sensors[ft, obj or "", ch] = i
    return _Columns(index, sensors, truth, ignored)


def _check_binding(path: Path, column: str, ft, obj: str | None) -> None:
    if ft.per_object and not obj:
        raise LogError(f"{path}: column {column!r}: {ft.name} is bound to an object; name it with the object, "
                       f"e.g. {ft.name}(cup1){column[len(ft.name):]}")
    if not ft.per_object and obj is not None:
        raise LogError(f"{path}: column {column!r}: {ft.name} is not bound to an object; drop '({obj})'")


def _sensor_column(ft: str, obj: str, ch: str) -> str:
    return f"{ft}({obj}).{ch}" if obj else f"{ft}.{ch}"


# ---- the conversion --------------------------------------------------------------------------------

def _plan_rows(table: Table, cols: _Columns) -> list[tuple[str, list[int]]]:
    """``(plan id, row indices)`` in order of first appearance; checks contiguity and steps."""
    pi, si = cols.index["plan"], cols.index.get("step")
    plans: list[tuple[str, list[int]]] = []
    seen: dict[str, int] = {}
    prev_step = None
    for r, row in enumerate(table.rows):
        pid = _text(row[pi])
        if not pid:
            raise LogError(f"{table.path}: {table.where[r]}, column 'plan': empty plan id")
        if not plans or plans[-1][0] != pid:
            if pid in seen:
                raise LogError(f"{table.path}: {table.where[r]}, column 'plan': plan {pid!r} appears again after "
                               f"other plans (it started at {table.where[seen[pid]]}); a plan's rows must be "
                               "contiguous: sort the log by plan and step")
            seen[pid] = r
            plans.append((pid, []))
            prev_step = None
        plans[-1][1].append(r)
        if si is not None:
            x = _number(row[si]) if not _is_missing(row[si]) else None
            if x is None or not x.is_integer():
                raise LogError(f"{table.path}: {table.where[r]}, column 'step': {_text(row[si])!r} is not an "
                               "integer step")
            if prev_step is not None and x != prev_step + 1:
                lo, hi = int(prev_step) + 1, int(x) - 1
                if x < prev_step + 1:
                    why = "steps must increase by one: sort the log by plan and step, or remove duplicate rows"
                else:
                    why = f"step {lo} is missing" if lo == hi else f"steps {lo}..{hi} are missing"
                raise LogError(f"{table.path}: {table.where[r]}, column 'step': step {int(x)} follows step "
                               f"{int(prev_step)} in plan {pid!r}; {why}")
            prev_step = x
    return plans


def _objects(table: Table, cols: _Columns, spec: Spec, pid: str, rows: list[int]) -> tuple[tuple[str, str], ...]:
    oi = cols.index.get("objects")
    if oi is None:
        return ()
    first = _text(table.rows[rows[0]][oi])
    for r in rows[1:]:
        t = _text(table.rows[r][oi])
        if t and t != first:
            raise LogError(f"{table.path}: {table.where[r]}, column 'objects': {t!r} differs from the plan's first "
                           f"row ({first!r}); give a plan's objects once, on its first row")
    out = []
    where = f"{table.path}: {table.where[rows[0]]}, column 'objects'"
    for part in filter(None, (p.strip() for p in first.split(";"))):
        name, sep, cls = (s.strip() for s in part.partition(":"))
        if not sep or not _OBJECT_NAME.match(name or " "):
            raise LogError(f"{where}: {part!r} is not name:class (names without spaces or ':;(),'), "
                           "e.g. cup1:cup;bottle1:bottle")
        if cls not in spec.object_classes:
            raise LogError(f"{where}: object {name!r} has unknown class {cls!r}; the spec's classes are "
                           f"{list(spec.object_classes)}")
        if name in [n for n, _ in out]:
            raise LogError(f"{where}: object {name!r} is declared twice in plan {pid!r}")
        out.append((name, cls))
    return tuple(out)


def _actions(table: Table, cols: _Columns, spec: Spec, pid: str, rows: list[int],
             objects: Sequence[str]) -> tuple[list[Action], list[list[int]]]:
    """The plan's actions and each one's row indices."""
    ai, ti, st = cols.index["action"], cols.index.get("target"), cols.index["status"]
    takes = spec.action_takes_object()
    keyed = []
    for r in rows:
        row, where = table.rows[r], f"{table.path}: {table.where[r]}"
        a = _text(row[ai])
        if a not in spec.action_types:
            raise LogError(f"{where}, column 'action': unknown action type {a!r}; the spec's action types are "
                           f"{list(spec.action_types)}")
        target = _text(row[ti]) if ti is not None else ""
        if takes[spec.action_types.index(a)] and target not in objects:
            raise LogError(f"{where}, column 'target': {a} acts on an object, and {target!r} is not one of the "
                           f"objects of plan {pid!r} {list(objects)}; declare it in the 'objects' column")
        status = _text(row[st]).lower()
        if status not in STATUSES + ("",):
            raise LogError(f"{where}, column 'status': {_text(row[st])!r} is not a status; use success, failure, "
                           "running, or leave it empty before the action's last row")
        keyed.append((a, target, status))
    groups: list[list[int]] = [[0]]
    for i in range(1, len(keyed)):
        (a0, t0, s0), (a1, t1, s1) = keyed[i - 1], keyed[i]
        if (a0, t0) != (a1, t1) or (s0 in ("success", "failure") and s1 != s0):
            groups.append([])
        groups[-1].append(i)
    actions, row_groups, step = [], [], 0
    for k, g in enumerate(groups):
        a, target, status = keyed[g[-1]]
        last = table.where[rows[g[-1]]]
        if not status:
            raise LogError(f"{table.path}: {last}, column 'status': the action {a}({target}) that ends here has no "
                           "status; give success, failure or running on its last row")
        if status == "running" and k != len(groups) - 1:
            raise LogError(f"{table.path}: {last}, column 'status': 'running' ends an action that another follows; "
                           "only a plan's last action can still be running")
        actions.append(Action(a, target, step, step + len(g), status))
        row_groups.append([rows[i] for i in g])
        step += len(g)
    return actions, row_groups


def _cell_error(table: Table, r: int, column: str, why: str) -> LogError:
    return LogError(f"{table.path}: {table.where[r]}, column {column!r}: {why}")


def _plan_symbols(table: Table, cols: _Columns, spec: Spec, pid: str, rows: list[int], objects, models):
    T, C = len(rows), spec.n_channels
    symbols = np.full((T, len(models), C), -1, np.int8)
    for m, mi in enumerate(models):
        ft = spec.failure_types[mi.failure_type]
        obj = objects[mi.object_index][0] if mi.object_index >= 0 else ""
        for c, ch in enumerate(ft.channels):
            key = (ft.name, obj, ch.name)
            if key not in cols.sensors:
                raise LogError(f"{table.path}: missing column {_sensor_column(*key)!r} for plan {pid!r} "
                               f"({table.where[rows[0]]}); add it, with empty cells if that sensor was not recorded")
            i = cols.sensors[key]
            for t, r in enumerate(rows):
                try:
                    symbols[t, m, c] = channel_symbol(ch, table.rows[r][i])
                except ValueError as e:
                    raise _cell_error(table, r, table.header[i], str(e)) from None
    return symbols


def _check_foreign_objects(table: Table, cols: _Columns, pid: str, rows: list[int], names: Sequence[str]) -> None:
    """Cells of another plan's objects must be empty in this plan."""
    keyed = [((ft, obj), i) for (ft, obj, _), i in cols.sensors.items()] + list(cols.truth.items())
    for (ft, obj), i in keyed:
        if obj and obj not in names:
            for r in rows:
                if not _is_missing(table.rows[r][i]):
                    raise _cell_error(table, r, table.header[i],
                                      f"plan {pid!r} has no object {obj!r} (its objects: {list(names)}); leave "
                                      "the cell empty or declare the object in the 'objects' column")


def _plan_truth(table: Table, cols: _Columns, spec: Spec, pid: str, row_groups, objects, models) -> np.ndarray:
    """``[K, M]`` int8: each model's truth on each action's last row that has one (``-1`` unknown)."""
    ua = np.full((len(row_groups), len(models)), -1, np.int8)
    if not cols.truth:
        return ua
    for m, mi in enumerate(models):
        ft = spec.failure_types[mi.failure_type].name
        obj = objects[mi.object_index][0] if mi.object_index >= 0 else ""
        if (ft, obj) not in cols.truth:
            name = f"truth.{ft}({obj})" if obj else f"truth.{ft}"
            raise LogError(f"{table.path}: missing column {name!r} for plan {pid!r} ({table.where[row_groups[0][0]]})"
                           "; with truth columns every model needs one (empty cells = unknown)")
        i = cols.truth[ft, obj]
        for k, g in enumerate(row_groups):
            for r in g:
                try:
                    v = _truth(table.rows[r][i])
                except ValueError as e:
                    raise _cell_error(table, r, table.header[i], str(e)) from None
                if v >= 0:
                    ua[k, m] = v
    return ua


def labels_from_u_action(batch, u_action: np.ndarray) -> Labels:
    """Labels from the upper state during each action (``[B, K, M]``, ``-1`` unknown).

    ``u_action`` is kept where the model is related to the action; ``u`` is
    it on active steps, extended over passive steps, ``-1`` before the
    model's first active action; ``z`` is unknown (``-1``).
    """
    related, active = np.asarray(batch.related), np.asarray(batch.active)
    u_action = np.where(related, u_action, -1).astype(np.int8)
    sa = np.clip(np.asarray(batch.step_action), 0, None)
    u_step = np.where(active, np.take_along_axis(u_action, sa[:, :, None], axis=1), -1)
    B, T, M = active.shape
    u = np.full((B, T, M), -1, np.int8)
    last = np.full((B, M), -1, np.int8)              # -1 until the model's first active step
    real = np.asarray(batch.step_mask)[:, :, None] & np.asarray(batch.model_mask)[:, None, :]
    for t in range(T):
        last = np.where(active[:, t], u_step[:, t], last)
        u[:, t] = np.where(real[:, t], last, -1)
    return Labels(u=u, z=np.full((B, T, M), -1, np.int8), u_action=u_action)


def import_log(table: Table, spec: Spec) -> Imported:
    """Convert a log table into :class:`~hhmm_jax.traces.Traces` (format: module docstring).

    The batch has exactly one row per plan (no padded plans); steps, actions
    and models are padded to powers of two as :func:`~hhmm_jax.batch.build_batch` does.
    """
    cols = _parse_header(table, spec)
    plans, names, u_actions = [], [], []
    plan_rows = _plan_rows(table, cols)
    for pid, rows in plan_rows:
        objects = _objects(table, cols, spec, pid, rows)
        obj_names = [n for n, _ in objects]
        actions, row_groups = _actions(table, cols, spec, pid, rows, obj_names)
        models = instantiate_models(spec, [c for _, c in objects], obj_names)
        _check_foreign_objects(table, cols, pid, rows, obj_names)
        symbols = _plan_symbols(table, cols, spec, pid, rows, objects, models)
        plans.append(Plan(objects, tuple(actions), symbols))
        names.append(tuple(obj_names))
        u_actions.append(_plan_truth(table, cols, spec, pid, row_groups, objects, models))
    need = (len(plans), max(p.n_steps for p in plans), max(len(p.actions) for p in plans),
            max(u.shape[1] for u in u_actions))
    shape = (len(plans),) + resolve_shape(need, None)[1:]
    try:
        batch = build_batch(plans, spec, shape=shape)
    except ValueError as e:   # not expected: every rule build_batch checks was checked above, by row
        raise LogError(f"{table.path}: {e}") from e
    B, T, K, M, _ = batch.shape
    ua = np.full((B, K, M), -1, np.int8)
    for b, u in enumerate(u_actions):
        ua[b, :u.shape[0], :u.shape[1]] = u
    labels = labels_from_u_action(batch, ua)
    traces = Traces(batch, labels, {}, object_names=tuple(names))
    return Imported(traces, [p for p, _ in plan_rows], bool(cols.truth), cols.ignored)


# ---- the other way: traces -> log rows --------------------------------------------------------------

def log_rows(traces: Traces, spec: Spec, objects: Sequence[Sequence[tuple[str, str]]],
             plan_ids: Sequence[str] | None = None, targets: Sequence[Sequence[str]] | None = None,
             truth: bool = True) -> tuple[list[str], list[list[str]]]:
    """A traces file's plans as a log (header, rows of strings) that :func:`import_log` reads back.

    Args:
      traces: the traces (padded plans, without actions, are skipped).
      spec: their spec.
      objects: ``[B][O_b]`` ``(name, class)`` of each plan's objects.
      plan_ids: ``[B]`` ids (default ``p0, p1, ...``).
      targets: ``[B][K_b]`` locations of actions without an object (default empty).
      truth: write ``truth.<model>`` columns from ``labels.u`` (where known).

    Symbols are written by name; the status on each action's last row.
    """
    b_ = traces.batch
    amask = np.asarray(b_.action_mask)
    real = [b for b in range(amask.shape[0]) if amask[b].any()]
    sensor_cols, truth_cols = {}, {}
    for b in real:
        for mi in instantiate_models(spec, [c for _, c in objects[b]], [n for n, _ in objects[b]]):
            ft = spec.failure_types[mi.failure_type]
            obj = objects[b][mi.object_index][0] if mi.object_index >= 0 else ""
            for ch in ft.channels:
                sensor_cols.setdefault(_sensor_column(ft.name, obj, ch.name), None)
            truth_cols.setdefault(f"truth.{ft.name}({obj})" if obj else f"truth.{ft.name}", None)
    header = ["plan", "step", "action", "target", "status", "objects", *sensor_cols, *(truth_cols if truth else ())]
    pos = {c: i for i, c in enumerate(header)}
    sym, u = np.asarray(b_.symbols), np.asarray(traces.labels.u)
    a_type, a_obj = np.asarray(b_.action_type), np.asarray(b_.action_object)
    a_start, a_end, a_status = np.asarray(b_.action_start), np.asarray(b_.action_end), np.asarray(b_.action_status)
    status_name = {v: k for k, v in {"success": 0, "failure": 1, "running": 2}.items()}
    rows = []
    for b in real:
        models = instantiate_models(spec, [c for _, c in objects[b]], [n for n, _ in objects[b]])
        for k in np.flatnonzero(amask[b]):
            for t in range(int(a_start[b, k]), int(a_end[b, k])):
                row = [""] * len(header)
                row[0] = plan_ids[b] if plan_ids is not None else f"p{b}"
                row[1] = str(t)
                row[2] = spec.action_types[a_type[b, k]]
                row[3] = (objects[b][a_obj[b, k]][0] if a_obj[b, k] >= 0
                          else (targets[b][k] if targets is not None else ""))
                row[4] = status_name[int(a_status[b, k])] if t == a_end[b, k] - 1 else ""
                row[5] = ";".join(f"{n}:{c}" for n, c in objects[b]) if t == 0 else ""
                for m, mi in enumerate(models):
                    ft = spec.failure_types[mi.failure_type]
                    obj = objects[b][mi.object_index][0] if mi.object_index >= 0 else ""
                    for c, ch in enumerate(ft.channels):
                        if sym[b, t, m, c] >= 0:
                            row[pos[_sensor_column(ft.name, obj, ch.name)]] = ch.symbols[sym[b, t, m, c]]
                    if truth and u[b, t, m] >= 0:
                        row[pos[f"truth.{ft.name}({obj})" if obj else f"truth.{ft.name}"]] = str(int(u[b, t, m]))
                rows.append(row)
    return header, rows


def write_log_csv(path: str | Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    """Write a log as CSV, atomically."""
    from hhmm_jax.fileio import atomic_write

    def write(fh):
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
    return atomic_write(path, write, mode="w")


# ---- runs on a trace file (hhmm-fi run --traces) --------------------------------------------------

def take_traces(traces: Traces, index) -> Traces:
    """The plans ``index`` (an index array) of ``traces``: batch, labels, extras and object names."""
    index = np.asarray(index, np.int64)
    names = None if traces.object_names is None else tuple(traces.object_names[i] for i in index)
    return Traces(take_plans(traces.batch, index), Labels(*(np.asarray(x)[index] for x in traces.labels)),
                  {k: np.asarray(v)[index] for k, v in traces.extras.items()}, names)


def split_traces(traces: Traces, seed: int, heldout: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Plan indices ``(train, held-out)`` of the real plans, in file order.

    Plans with a failed action and the others are each shuffled by ``seed`` and
    split in the proportion ``heldout``, so both parts get failures.
    """
    b = traces.batch
    real = np.asarray(b.action_mask).any(1)
    failed = (np.asarray(b.action_status) == 1).any(1)
    rng = np.random.default_rng(seed)
    train, held = [], []
    for group in (real & failed, real & ~failed):
        idx = rng.permutation(np.flatnonzero(group))
        n = int(round(len(idx) * heldout))
        held += idx[:n].tolist()
        train += idx[n:].tolist()
    return np.sort(np.asarray(train, np.int64)), np.sort(np.asarray(held, np.int64))


def imported_parts(traces: str, heldout_traces: str | None, seed: int
                   ) -> tuple[Spec, dict[str, tuple[Traces, list | None]]]:
    """The spec and ``{"train" | "heldout": (traces, plan ids)}`` of a run on a trace file.

    The real plans of ``traces`` are split by :func:`split_traces` with ``seed``;
    with ``heldout_traces`` they are all training plans and that file's are held out.

    Raises:
      FileFormatError: a file is unreadable, the specs differ, the held-out
        plans have no ground truth or no failure.
    """
    tr, spec, prov = load_traces(traces)
    ids = prov.get("plan_ids")
    if heldout_traces:
        held, _, held_prov = load_traces(heldout_traces, spec)
        real = np.flatnonzero(np.asarray(tr.batch.action_mask).any(1))
        held_real = np.flatnonzero(np.asarray(held.batch.action_mask).any(1))
        h_ids = held_prov.get("plan_ids")
        parts = {"train": (take_traces(tr, real), None if ids is None else [ids[i] for i in real]),
                 "heldout": (take_traces(held, held_real), None if h_ids is None else [h_ids[i] for i in held_real])}
        where = heldout_traces
    else:
        train, held_idx = split_traces(tr, seed)
        parts = {name: (take_traces(tr, idx), None if ids is None else [ids[i] for i in idx])
                 for name, idx in (("train", train), ("heldout", held_idx))}
        where = traces
    for part, _ in parts.values():
        if part.batch.symbols.shape[0] == 0:
            raise FileFormatError(f"{traces}: too few plans to split into training and held-out plans; "
                                  "give more plans or --heldout-traces")
    held = parts["heldout"][0]
    if not (np.asarray(held.labels.u_action) >= 0).any():
        raise FileFormatError(f"{where}: the held-out plans have no ground truth to evaluate against "
                              "(imported logs: add truth.<model> columns)")
    if not (np.asarray(held.batch.action_status) == 1).any():
        raise FileFormatError(f"{where}: the held-out plans have no failed action to isolate")
    return spec, parts


def countable(traces: Traces) -> bool:
    """Labels complete enough for supervised counting: some lower states known, and the
    upper state of every related finished action (what the noisy-OR estimate needs)."""
    b, lab = traces.batch, traces.labels
    status = np.asarray(b.action_status)
    finished = np.asarray(b.action_mask) & ((status == 0) | (status == 1))
    related = np.asarray(b.related) & finished[:, :, None]
    return bool((np.asarray(lab.z) >= 0).any() and (np.asarray(lab.u_action)[related] >= 0).all())


# ---- the command --------------------------------------------------------------------------------------

def add_import(sub) -> None:
    """Register ``hhmm-fi import`` on an argparse sub-parser collection."""
    p = sub.add_parser("import", help="a robot log (CSV or Parquet) and a spec file to a trace file",
                       description="Reads a log with one row per step (plan, step, action, target, status, "
                                   "objects, one column per sensor channel, optional truth.<model> columns) and a "
                                   "spec file (TOML or JSON); writes a trace file (hhmm_jax.traces, version 1) "
                                   "that learn, isolate, evaluate and run --traces read. Formats: README, "
                                   "'Your own robot logs'.")
    p.add_argument("--spec", type=Path, required=True, help="spec file (.toml or .json)")
    p.add_argument("--log", type=Path, required=True, help="log file (.csv or .parquet)")
    p.add_argument("--format", choices=["csv", "parquet"], default=None,
                   help="log format (default: from the file's suffix)")
    p.add_argument("--out", type=Path, required=True, help="trace file to write (.npz)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing trace file")


def cmd_import(a) -> int:
    """``hhmm-fi import``: convert, save, print a one-paragraph summary."""
    from experiments.cli import check_output_path
    from hhmm_jax.spec_file import load_spec_file
    from hhmm_jax.traces import save_traces
    check_output_path(a.out, a.overwrite)
    spec = load_spec_file(a.spec)
    imp = import_log(read_table(a.log, a.format), spec)
    b = imp.traces.batch
    failed = int((np.asarray(b.action_status) == 1).any(1).sum())
    save_traces(a.out, imp.traces, spec, provenance={
        "source": "import", "log": str(a.log), "spec_file": str(a.spec), "plan_ids": imp.plan_ids,
        "labelled": imp.labelled})
    print(f"wrote {a.out}: {len(imp.plan_ids)} plans ({failed} with a failed action), "
          f"{int(np.asarray(b.step_mask).sum())} steps, {'labelled' if imp.labelled else 'unlabelled'}"
          + (f"; ignored columns: {imp.ignored_columns}" if imp.ignored_columns else ""))
    return 0


__all__ = ["LogError", "Table", "Imported", "read_table", "import_log", "channel_symbol", "labels_from_u_action",
           "log_rows", "write_log_csv", "take_traces", "split_traces", "imported_parts", "countable",
           "add_import", "cmd_import"]
