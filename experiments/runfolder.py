"""A run folder: outputs of a multi-step job, with a manifest that makes it resumable.

Each step writes its files atomically and then records itself as done in
``manifest.json`` (with the configuration that produced it and ``written_by``).
Every file the run writes (through ``hhmm_jax.fileio``) is listed in the
manifest's ``files`` before it lands, so even a killed run's files are known.
A re-run with ``resume=True`` skips finished steps of the same configuration; a folder that exists is refused unless
``overwrite`` or ``resume`` is given; a step interrupted half-way is simply run
again (its partial output was never renamed into place, and the temporary
files a killed writer left are removed when the folder is opened). The
manifest says ``"complete": true`` only after the last step: a half-finished
folder never poses as a finished one.

Safety with a user's data:

- only a run folder (one whose ``manifest.json`` says so) or an empty folder
  is used; any other folder is refused, whatever the flags;
- ``overwrite`` deletes only the files the manifest lists as written by the
  run (and the folders they emptied), and refuses a folder that holds any
  other file;
- while a :class:`RunFolder` is open it holds an exclusive ``flock`` on
  ``.lock`` in the folder: a second writer is refused at once; the kernel
  drops the lock when the process dies, so a killed run never blocks the next.
"""

from __future__ import annotations

import errno
import fcntl
import itertools
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

from hhmm_jax.fileio import atomic_write_json, is_temp_file, remove_stale_temp_files, watch_writes
from hhmm_jax.provenance import environment_info

MANIFEST = "manifest.json"
LOCK = ".lock"
RUN_SCHEMA = "hhmm_fi.run"
RUN_VERSION = 1


class RunFolderError(ValueError):
    """The run folder cannot be used as asked (exists, other config, corrupt manifest, locked)."""


def folder_entries(folder: Path) -> set[str]:
    """Every file and link under ``folder`` as a POSIX path relative to it (links are not followed),
    except the manifest, the lock file and temporary files of :mod:`hhmm_jax.fileio`."""
    out = set()
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        links = [d for d in dirs if (Path(root) / d).is_symlink()]
        for name in files + links:
            if is_temp_file(name) or (rel == Path(".") and name in (MANIFEST, LOCK)):
                continue
            out.add((rel / name).as_posix())
    return out


def _first_names(folder: Path, n: int) -> list[str]:
    """Up to ``n + 1`` names at the top of ``folder``, the lock file aside (without listing it all:
    ``--out ~`` must not walk a home folder)."""
    with os.scandir(folder) as it:
        return sorted(itertools.islice((e.name for e in it if e.name != LOCK), n + 1))


def read_manifest(folder: Path) -> dict | None:
    """The folder's run manifest, ``None`` if it has none.

    Raises:
      RunFolderError: the manifest is corrupt or not a run manifest of this version.
    """
    p = Path(folder) / MANIFEST
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunFolderError(f"{p}: corrupt manifest ({e}); the toolkit cannot tell which files are its own: "
                             "delete the folder yourself or use another --out") from e
    if not isinstance(doc, dict) or doc.get("schema") != RUN_SCHEMA or doc.get("schema_version") != RUN_VERSION:
        raise RunFolderError(f"{p}: not a run manifest of this version ({RUN_SCHEMA!r} {RUN_VERSION}); "
                             "delete the folder yourself or use another --out")
    return doc


class FolderLock:
    """An exclusive, non-blocking ``flock`` on ``folder/.lock``, held until :meth:`release`."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / LOCK
        self._fd: int | None = None
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunFolderError(f"{folder}: another run is writing {folder} (it holds {self.path}); "
                                     "wait for it to finish or use another --out") from e
            raise
        self._fd = fd

    def __del__(self) -> None:
        self.release()

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)          # closing the descriptor drops the flock
            self._fd = None


class RunFolder:
    """A resumable output folder. ``config`` is a JSON-able dict identifying the run.

    Holds the folder's lock from construction until :meth:`finish` or :meth:`close`
    (also a context manager). Steps' files are recorded in the manifest's ``files``.
    """

    def __init__(self, path: str | Path, config: dict, *, overwrite: bool = False, resume: bool = False):
        self.path = Path(path)
        self.config = config
        if self.path.exists() and not self.path.is_dir():
            raise RunFolderError(f"{self.path}: exists and is not a folder; use another --out")
        self._check_usable(overwrite, resume)   # before the lock: never leave a .lock in a user's folder
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = FolderLock(self.path)
        try:
            self._open(overwrite, resume)
        except BaseException:
            self.close()
            raise

    def _check_usable(self, overwrite: bool, resume: bool) -> None:
        """Refuse a non-empty folder that is not a run folder, or any existing run without a flag."""
        if not self.path.exists():
            return
        manifest = read_manifest(self.path)
        if manifest is None:
            names = _first_names(self.path, 3)
            if names:
                shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
                raise RunFolderError(f"{self.path}: not a run folder (no {MANIFEST}) and not empty ({shown}); "
                                     "the toolkit never replaces a folder it did not make: use a new or empty --out")
        elif not (overwrite or resume):
            raise RunFolderError(f"{self.path}: the output folder exists; pass --overwrite to replace it "
                                 "or --resume to finish an interrupted run")

    def _open(self, overwrite: bool, resume: bool) -> None:
        manifest = read_manifest(self.path)       # again, now under the lock
        if manifest is not None:                  # (else the folder is empty: nothing to clean)
            remove_stale_temp_files(self.path)
        if manifest is not None and overwrite:
            self._remove_run_files(manifest)      # (a user's empty subfolder stays, harmless)
            manifest = None
        else:
            self._check_usable(overwrite, resume)
        self.manifest = manifest or {}
        if self.manifest.get("config") not in (None, self.config):
            raise RunFolderError(f"{self.path}: it holds a run with another configuration; "
                                 "use another folder or --overwrite")
        self.manifest.update({"schema": RUN_SCHEMA, "schema_version": RUN_VERSION, "config": self.config})
        self.manifest.setdefault("steps", {})
        self.manifest.setdefault("files", [])
        self.manifest["complete"] = False
        self._write_manifest()
        self._unwatch = watch_writes(self.path, self._claim)

    def _claim(self, rel: str) -> None:
        """Record ``rel`` as the run's, in the manifest, before the file lands (see ``watch_writes``)."""
        if rel != MANIFEST and rel not in self.manifest["files"]:
            self.manifest["files"] = sorted({*self.manifest["files"], rel})
            self._write_manifest()

    def _remove_run_files(self, manifest: dict) -> None:
        """Delete the files ``manifest`` lists (then the folders left empty); refuse if others exist."""
        if not isinstance(manifest.get("files"), list):
            raise RunFolderError(f"{self.path}: its manifest does not list the files the run wrote (an older "
                                 "version made it), so --overwrite cannot tell them from yours: delete the folder "
                                 "yourself or use another --out")
        entries = folder_entries(self.path)
        unknown = entries - set(manifest["files"])
        if unknown:
            shown = ", ".join(sorted(unknown)[:5]) + (", ..." if len(unknown) > 5 else "")
            raise RunFolderError(f"{self.path}: holds files the run did not write ({shown}); --overwrite "
                                 "deletes only the run's own files: move them away or use another --out")
        for rel in sorted(entries):                # listed and present (so inside the folder)
            (self.path / rel).unlink()
        dirs = {d for rel in entries for d in Path(rel).parents if d != Path(".")}
        for d in sorted(dirs, key=lambda d: len(d.parts), reverse=True):
            try:
                (self.path / d).rmdir()            # only if empty
            except OSError:
                pass
        (self.path / MANIFEST).unlink(missing_ok=True)

    def _write_manifest(self) -> None:
        self.manifest["written_by"] = environment_info()
        atomic_write_json(self.path / MANIFEST, self.manifest)

    def file(self, name: str) -> Path:
        return self.path / name

    def done(self, step: str) -> bool:
        return step in self.manifest["steps"]

    def step(self, name: str, fn: Callable[[], Any], log: Callable[[str], None] = print) -> Any:
        """Run ``fn`` unless ``name`` already finished; record its JSON-able result."""
        if self.done(name):
            log(f"[{name}] already done, skipped (resume)")
            return self.manifest["steps"][name]["result"]
        t0 = time.perf_counter()
        log(f"[{name}] ...")
        result = fn()
        seconds = time.perf_counter() - t0
        self.manifest["steps"][name] = {"seconds": round(seconds, 3), "result": result}
        self._write_manifest()
        log(f"[{name}] done in {seconds:.1f} s")
        return result

    def finish(self) -> None:
        """Mark the run complete and release the folder."""
        self.manifest["complete"] = True
        self._write_manifest()
        self.close()

    def close(self) -> None:
        """Stop recording writes and release the folder's lock (the run can be resumed later)."""
        getattr(self, "_unwatch", lambda: None)()
        self._lock.release()

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
