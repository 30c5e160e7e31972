"""The packages' layering, read from every module's imports (``ast``, nothing is imported):
``hhmm_jax`` <- ``learning``, ``mjx_env`` <- ``experiments``; nothing imports ``benchmarks``, ``tools`` or
``tests``; no module imports another module's private (``_name``) definitions."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# What each package may import of the repository's top-level packages (besides itself).
ALLOWED = {"hhmm_jax": set(), "learning": {"hhmm_jax"}, "mjx_env": {"hhmm_jax"},
           "experiments": {"hhmm_jax", "learning", "mjx_env"}}
REPO_PACKAGES = set(ALLOWED) | {"benchmarks", "tools", "tests", "notebooks"}


def _modules():
    """``(package, module name, tree)`` of every module of the four packages."""
    for pkg in ALLOWED:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            yield pkg, ".".join(parts), ast.parse(f.read_text(encoding="utf-8"), str(f))


def _imports(module: str, tree: ast.AST):
    """``(imported module, names or None, line)`` for every import statement, at any depth."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:          # relative: resolve against this module's package
                base = module.split(".")[: len(module.split(".")) - node.level]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            yield name, [a.name for a in node.names], node.lineno


MODULES = list(_modules())


def test_the_scan_sees_every_package():
    assert {pkg for pkg, _, _ in MODULES} == set(ALLOWED)
    assert len(MODULES) > 40


def test_each_package_imports_only_the_layers_below_it():
    bad = []
    for pkg, module, tree in MODULES:
        for name, _, line in _imports(module, tree):
            top = name.split(".")[0]
            if top in REPO_PACKAGES and top != pkg and top not in ALLOWED[pkg]:
                bad.append(f"{module}:{line} imports {name}")
    assert bad == [], "layering: " + "; ".join(bad)


def _private_imports():
    found = []
    for _, module, tree in MODULES:
        for name, names, line in _imports(module, tree):
            if names is None or name.split(".")[0] not in ALLOWED or name == module:
                continue
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                found.append(f"{module}:{line} from {name} import {', '.join(private)}")
    return found


def test_the_private_import_check_finds_a_private_import():
    tree = ast.parse("from hhmm_jax.chain import _x, public\nfrom hhmm_jax import __version__\n")
    assert [(n, ns) for n, ns, _ in _imports("learning.m", tree)] == [("hhmm_jax.chain", ["_x", "public"]),
                                                                      ("hhmm_jax", ["__version__"])]


def test_no_module_imports_private_names_of_another():
    found = _private_imports()
    assert found == [], "private imports across modules: " + "; ".join(found)
