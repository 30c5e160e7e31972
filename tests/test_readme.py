"""The README's 30-second example runs and prints what the README says it prints (floats to 1e-5)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _example() -> tuple[str, list[dict]]:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## A 30-second example"):]
    code = section[section.index("```python\n") + 10:]
    code = code[:code.index("```")]
    shown = section[section.index("prints the candidates"):]
    shown = shown[shown.index("```\n") + 4:]
    shown = shown[:shown.index("```")]
    return code, [ast.literal_eval(line) for line in shown.splitlines() if line.strip()]


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    return all(np.isclose(a[k], b[k], rtol=1e-5, atol=1e-7) if isinstance(a[k], float) else a[k] == b[k]
               for k in a)


def test_the_30_second_example_prints_what_the_readme_shows():
    code, shown = _example()
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr[-2000:]
    printed = [ast.literal_eval(line) for line in run.stdout.splitlines() if line.startswith("{")]
    assert len(printed) == len(shown) and all(_same(p, s) for p, s in zip(printed, shown)), (printed, shown)
