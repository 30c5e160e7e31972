"""Atomic, versioned file writing shared by every on-disk format of the project.

Every file is written into a temporary file ``.<name>.<random>.tmp`` beside it
(see :data:`TEMP_FILE`) that then replaces it, so a reader (or a full disk, or
a kill) never leaves a half-written file under the real name. The file gets
the mode ``0o666`` less the process's umask, as a plain ``open`` would.
"""

from __future__ import annotations

import csv
import json
import os
import re
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

TEMP_FILE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")
"""Names of this module's temporary files (``tempfile.mkstemp(prefix=".<name>.", suffix=".tmp")``)."""

_UMASK_LOCK = threading.Lock()
_WATCHERS: dict[str, Callable[[str], None]] = {}
_WATCHERS_LOCK = threading.Lock()


class FileFormatError(ValueError):
    """A file is missing, empty, truncated, corrupt or of the wrong schema/version."""


def current_umask() -> int:
    """The process's umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:                 # elsewhere: set and restore at once (other threads may race)
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def watch_writes(folder: str | os.PathLike, callback: Callable[[str], None]) -> Callable[[], None]:
    """Call ``callback(path relative to folder, POSIX)`` before :func:`atomic_write` puts a file under ``folder``.

    A run folder uses it to record each file it writes before the file lands, so
    even a killed run leaves a list of its files. Returns the function that stops
    watching.
    """
    root = os.path.realpath(folder)
    with _WATCHERS_LOCK:
        _WATCHERS[root] = callback

    def unwatch() -> None:
        with _WATCHERS_LOCK:
            if _WATCHERS.get(root) is callback:
                del _WATCHERS[root]
    return unwatch


def _notify(path: Path) -> None:
    parent = os.path.realpath(path.parent)
    with _WATCHERS_LOCK:
        hits = [(root, cb) for root, cb in _WATCHERS.items()
                if parent == root or parent.startswith(root.rstrip(os.sep) + os.sep)]
    for root, cb in hits:
        cb(Path(os.path.relpath(os.path.join(parent, path.name), root)).as_posix())


def atomic_write(path: str | os.PathLike, write: Callable[[Any], None], mode: str = "wb",
                 **open_kwargs: Any) -> Path:
    """Write a file atomically: ``write(fh)`` fills a temporary file that then replaces ``path``.

    A reader never sees a half-written file: either the old content or the new.
    ``open_kwargs`` (``encoding``, ``newline``) go to the file's ``open``; the
    file's mode is ``0o666 & ~umask``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as fh:
            write(fh)
            fh.flush()
            os.fchmod(fh.fileno(), 0o666 & ~current_umask())
            os.fsync(fh.fileno())
        _notify(path)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` exactly as given (no newline translation), atomically."""
    return atomic_write(path, lambda fh: fh.write(text), mode="w", encoding=encoding, newline="")


def atomic_write_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]], fieldnames: Sequence[str]) -> Path:
    """Write ``rows`` under a header of ``fieldnames`` (``csv`` module; missing cells empty), atomically."""
    def write(fh):
        writer = csv.DictWriter(fh, fieldnames=list(fieldnames), extrasaction="raise", restval="")
        writer.writeheader()
        writer.writerows(rows)
    return atomic_write(path, write, mode="w", newline="", encoding="utf-8")


def atomic_save_figure(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> Path:
    """``fig.savefig`` (matplotlib) into ``path`` atomically; the format follows the suffix.

    PNG files carry the writer (:func:`hhmm_jax.provenance.environment_line`) as
    their ``Software`` text field.
    """
    from hhmm_jax.provenance import environment_line
    path = Path(path)
    fmt = savefig_kwargs.pop("format", None) or path.suffix.lstrip(".").lower() or "png"
    if fmt == "png":
        savefig_kwargs["metadata"] = {"Software": environment_line(), **savefig_kwargs.get("metadata", {})}
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, **savefig_kwargs))


def is_temp_file(path: str | os.PathLike) -> bool:
    """Whether ``path``'s name is one of :func:`atomic_write`'s temporary files."""
    return bool(TEMP_FILE.match(Path(path).name))


def remove_stale_temp_files(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files a killed writer left under ``folder`` (recursively).

    Only regular files named like :data:`TEMP_FILE` are removed; call this only
    while no other process writes the folder (e.g. under a run folder's lock).
    Returns the paths removed.
    """
    removed = []
    for root, _, files in os.walk(folder):
        for name in files:
            p = Path(root) / name
            if is_temp_file(p) and p.is_file() and not p.is_symlink():
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    return atomic_write(path, lambda fh: json.dump(obj, fh, indent=1, allow_nan=False), mode="w")


def read_json(path: str | os.PathLike, schema: str, versions: tuple[int, ...]) -> dict:
    """Read a JSON document and check its ``schema`` name and ``schema_version``.

    Raises:
      FileFormatError: naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: file not found")
    text = path.read_text()
    if not text.strip():
        raise FileFormatError(f"{path}: file is empty")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{path}: not valid JSON (truncated or corrupt?): {e}") from e
    if not isinstance(doc, dict) or doc.get("schema") != schema:
        found = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise FileFormatError(f"{path}: expected a {schema!r} file, found schema {found!r}")
    version = doc.get("schema_version")
    if type(version) is not int or version not in versions:   # `True in (1,)` holds: no bools
        raise FileFormatError(
            f"{path}: schema_version {doc.get('schema_version')!r} is not supported "
            f"(this version reads {list(versions)}); re-create the file with this version")
    return doc
