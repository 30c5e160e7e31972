"""A run folder: outputs of a multi-step job, with a manifest that makes it resumable.

Each step writes its files atomically and then records itself as done in
``manifest.json`` (with the configuration that produced it). A re-run with
``resume=True`` skips finished steps of the same configuration; a folder
that exists is refused unless ``overwrite`` or ``resume`` is given; a step
interrupted half-way is simply run again (its partial output was never
renamed into place). The manifest says ``"complete": true`` only after the
last step: a half-finished folder never poses as a finished one.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from hhmm_jax.fileio import atomic_write_json

MANIFEST = "manifest.json"
RUN_SCHEMA = "hhmm_fi.run"
RUN_VERSION = 1


class RunFolderError(ValueError):
    """The run folder cannot be used as asked (exists, other config, corrupt manifest)."""


class RunFolder:
    """A resumable output folder. ``config`` is a JSON-able dict identifying the run."""

    def __init__(self, path: str | Path, config: dict, *, overwrite: bool = False, resume: bool = False):
        self.path = Path(path)
        self.config = config
        if self.path.exists() and any(self.path.iterdir()):
            if overwrite:
                shutil.rmtree(self.path)
            elif not resume:
                raise RunFolderError(f"{self.path}: the output folder exists; pass --overwrite to replace it "
                                     "or --resume to finish an interrupted run")
        self.path.mkdir(parents=True, exist_ok=True)
        self.manifest = self._read_manifest()
        if self.manifest.get("config") not in (None, config):
            raise RunFolderError(f"{self.path}: it holds a run with another configuration; "
                                 "use another folder or --overwrite")
        self.manifest.update({"schema": RUN_SCHEMA, "schema_version": RUN_VERSION, "config": config})
        self.manifest.setdefault("steps", {})
        self.manifest["complete"] = False
        self._write_manifest()

    def _read_manifest(self) -> dict:
        p = self.path / MANIFEST
        if not p.exists():
            return {}
        try:
            doc = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise RunFolderError(f"{p}: corrupt manifest ({e}); use --overwrite to start again") from e
        if doc.get("schema") != RUN_SCHEMA or doc.get("schema_version") != RUN_VERSION:
            raise RunFolderError(f"{p}: not a run manifest of this version; use --overwrite")
        return doc

    def _write_manifest(self) -> None:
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
        self.manifest["complete"] = True
        self._write_manifest()
