"""Atomic, versioned file writing shared by every on-disk format of the project."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable


class FileFormatError(ValueError):
    """A file is missing, empty, truncated, corrupt or of the wrong schema/version."""


def atomic_write(path: str | os.PathLike, write: Callable[[Any], None], mode: str = "wb") -> Path:
    """Write a file atomically: ``write(fh)`` fills a temporary file that then replaces ``path``.

    A reader never sees a half-written file: either the old content or the new.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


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
