"""The notebooks in ``notebooks/`` (jupytext percent scripts) run top to bottom without errors.

Each one is converted to ``.ipynb`` in a temporary directory and executed with
nbclient in a kernel of *this* interpreter (a kernelspec written to a temporary
``JUPYTER_PATH``, so a system-wide ``python3`` kernel cannot be picked up), with
``HHMM_FI_NB_SMALL=1`` (small sizes), no ``MPLBACKEND`` (the kernel's inline backend, as a
user's) and ``JAX_PLATFORMS=cpu``.
The working directory is the repository root, as for a user; the test checks that
a notebook creates no files in the repository (they must use a temporary directory).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

REPO = Path(__file__).resolve().parents[2]
NOTEBOOKS = REPO / "notebooks"
# Paths the tooling itself writes (caches, bytecode); anything else new in the repo is a notebook's doing.
IGNORED_DIRS = {".git", ".venv", "__pycache__", ".cache", ".pytest_cache", ".hypothesis", ".ipynb_checkpoints"}

PROBE = "import sys, json\nprint(json.dumps({'executable': sys.executable, 'prefix': sys.prefix}))"


OUTPUT_SUFFIXES = {".png", ".pdf", ".svg", ".json", ".npz", ".npy", ".csv", ".html", ".ipynb", ".txt", ".pkl"}


def _repo_files() -> set[str]:
    """Files a notebook could have written: anything at the top level or under ``notebooks/``, and
    output-like files (plots, parameter or trace files, tables) anywhere else. (Other source files
    are left out so that edits made alongside a test run do not count.)"""
    out = set()
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in IGNORED_DIRS and not d.endswith(".egg-info")]
        rel = Path(root).relative_to(REPO)
        anywhere = rel == Path(".") or rel.parts[0] == "notebooks"
        out.update(str(rel / f) for f in files if anywhere or Path(f).suffix.lower() in OUTPUT_SUFFIXES)
    return out


@pytest.fixture
def notebook_env(tmp_path, monkeypatch):
    """A kernelspec for this interpreter first on JUPYTER_PATH, and the notebooks' environment."""
    spec_dir = tmp_path / "jupyter" / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (test interpreter)", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("HHMM_FI_NB_SMALL", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.delenv("HHMM_FI_LEARNED", raising=False)
    return tmp_path


def _execute(name: str, tmp_path: Path):
    src = NOTEBOOKS / f"{name}.py"
    nb = jupytext.read(src)
    ipynb = tmp_path / f"{name}.ipynb"
    nbformat.write(nb, ipynb)                       # the converted notebook, as a user would open it
    nb = nbformat.read(ipynb, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(PROBE))
    before = _repo_files()
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=600,
                                     resources={"metadata": {"path": str(REPO)}})
    try:
        client.execute()                             # raises CellExecutionError on any cell error
    finally:
        nbformat.write(nb, tmp_path / f"{name}.executed.ipynb")
    created = sorted(_repo_files() - before)
    probe = json.loads("".join(o.get("text", "") for o in nb.cells[0].outputs if o.get("name") == "stdout"))
    assert probe["prefix"] == sys.prefix and probe["executable"] == sys.executable, \
        f"kernel ran {probe}, not the test interpreter {sys.executable}"
    assert not created, f"{name} wrote files into the repository: {created}"
    return nb


def _outputs(nb) -> str:
    text = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            text.append(o.get("text", "") or str(o.get("data", {}).get("text/plain", "")))
    return "\n".join(text)


def _n_images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))


def test_notebooks_are_plain_percent_scripts():
    for name in ("quickstart", "paper_scenarios", "learning_cpts"):
        text = (NOTEBOOKS / f"{name}.py").read_text()
        assert "format_name: percent" in text and "# %%" in text, name
        assert '"outputs"' not in text and "image/png" not in text, f"{name} stores outputs"
        # figures display the normal way (issue 18): no PNG-through-IPython.display workaround
        assert "show_figure" not in text, name
        if name != "paper_scenarios":            # that one shows the PNG files reproduce_paper writes
            assert "# %matplotlib inline" in text, f"{name} draws figures but does not display them inline"
        assert "enable_compilation_cache()" in text, f"{name} does not turn on the compilation cache"


@pytest.mark.timeout(300)
def test_quickstart(notebook_env):
    nb = _execute("quickstart", notebook_env)
    out = _outputs(nb)
    assert "most probable cause set: ['vision(B)']" in out
    assert "max |online - batch filter|" in out
    assert _n_images(nb) >= 3


@pytest.mark.timeout(300)
def test_learning_cpts(notebook_env):
    nb = _execute("learning_cpts", notebook_env)
    out = _outputs(nb)
    assert "round trip OK" in out and "method: em" in out
    assert _n_images(nb) >= 2


@pytest.mark.mjx
@pytest.mark.timeout(600)
def test_paper_scenarios(notebook_env):
    pytest.importorskip("mujoco")
    pytest.importorskip("mujoco.mjx")
    nb = _execute("paper_scenarios", notebook_env)
    out = _outputs(nb)
    for scen in ("Scenario I:", "Scenario II:", "Scenario III:"):
        assert scen in out
    assert "paper_without" in out and "ours_gain" in out
    assert _n_images(nb) >= 9                        # 4 plans x 2 modes + Table 2
