"""Who wrote a file: the package version, its main dependencies' versions, and the device.

:func:`environment_info` is recorded as ``written_by`` in every file format the
toolkit writes, so a number can be traced to the code and machine that made it.
Versions come from package metadata (nothing heavy is imported: ``mujoco`` is
looked up, never loaded).
"""

from __future__ import annotations

import functools
import importlib.metadata
import platform
from pathlib import Path

DISTRIBUTION = "hhmm-fi"
_PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _installed(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _source_tree_version(pyproject: Path = _PYPROJECT) -> str | None:
    """``project.version`` of the source tree's ``pyproject.toml``, if it is this package's."""
    try:
        import tomllib
        project = tomllib.loads(pyproject.read_text(encoding="utf-8")).get("project", {})
    except (OSError, ValueError):
        return None
    return project.get("version") if project.get("name") == DISTRIBUTION else None


@functools.lru_cache(maxsize=None)
def package_version() -> str:
    """The installed ``hhmm-fi`` version, else the source tree's, else ``"unknown"``."""
    return _installed(DISTRIBUTION) or _source_tree_version() or "unknown"


def _device() -> str:
    """``"<backend>: <device kind> x <count>"`` of JAX's default backend (initialises it)."""
    try:
        import jax
        devices = jax.devices()
        return f"{jax.default_backend()}: {devices[0].device_kind} x {len(devices)}"
    except Exception as e:  # noqa: BLE001 -- a provenance field must never stop a write
        return f"unknown ({type(e).__name__})"


@functools.lru_cache(maxsize=None)
def environment_info() -> dict[str, str | None]:
    """Versions and device of this process, for a file's ``written_by`` field.

    Returns:
      ``{"hhmm_fi", "jax", "jaxlib", "mujoco", "mujoco_mjx", "numpy", "python", "device"}``;
      a package that is not installed is ``None``.
    """
    return {"hhmm_fi": package_version(), "jax": _installed("jax"), "jaxlib": _installed("jaxlib"),
            "mujoco": _installed("mujoco"), "mujoco_mjx": _installed("mujoco-mjx"),
            "numpy": _installed("numpy"), "python": platform.python_version(), "device": _device()}


def environment_line() -> str:
    """:func:`environment_info` as one human-readable line (report footers, PNG metadata)."""
    info = environment_info()
    deps = ", ".join(f"{k} {v}" for k, v in info.items() if k not in ("hhmm_fi", "device") and v)
    return f"hhmm-fi {info['hhmm_fi']} ({deps}) on {info['device']}"


__all__ = ["environment_info", "environment_line", "package_version"]
