"""The HTML report in a real headless browser (tools/check-report-browser, Chromium).

Skipped only when no Chromium binary is found (Debian: ``apt-get install chromium``;
or set ``$CHROMIUM``).  The report is built from a small synthetic run folder
(real metrics and plots, no simulation) so the test takes seconds.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from importlib.machinery import SourceFileLoader
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "check-report-browser"


def _tool():
    loader = SourceFileLoader("check_report_browser", str(TOOL))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(loader.name, loader))
    loader.exec_module(module)
    return module


CHROMIUM = _tool().find_chromium()
# In CI (make test installs Chromium first, tools/ensure-chromium) a missing browser is a failure, not a skip.
if CHROMIUM is None and os.environ.get("CI") == "true":
    raise RuntimeError("CI=true but no Chromium binary found: tools/ensure-chromium should have installed it "
                       "(see /tmp/hhmm-fi-chromium.log)")
pytestmark = [pytest.mark.skipif(CHROMIUM is None, reason="no Chromium binary found (apt-get install chromium, "
                                                          "or set CHROMIUM=/path/to/chrome)"),
              pytest.mark.timeout(120)]


def _check(page: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), str(page), "--chromium", CHROMIUM, *args],
                          capture_output=True, text=True, timeout=110)


def test_the_main_report_renders_cleanly_at_desktop_and_phone_widths(tmp_path):
    from experiments.report_main import write_main_report
    from tests.report_fixtures import LEARNED, write_run_folder

    run = write_run_folder(tmp_path / "run")
    page = write_main_report(run, None, LEARNED, {}, None, {"skipped": "no UCI data here"})
    shots = tmp_path / "shots"
    proc = _check(page, "--screenshots", str(shots))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "OK: no problem found" in proc.stdout
    assert "headline table at" in proc.stdout
    for name in ("desktop", "phone"):
        assert (shots / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


BROKEN = """<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1"></head><body>
<img src="data:image/png;base64,AAAA" alt="nothing">
<img src="data:image/gif;base64,R0lGODlhAQABAIAAAAAAAP///yH5BAEAAAAALAAAAAABAAEAAAIBRAA7">
<img src="http://127.0.0.1:9/x.png" alt="remote">
<script>console.error("boom"); undefinedFunction();</script>
<div style="height: 2000px"></div>
<table id="headline"><tr>{cells}</tr></table>
</body></html>
"""


def test_the_check_fails_on_what_a_reader_would_see_broken(tmp_path):
    page = tmp_path / "bad.html"
    page.write_text(BROKEN.format(cells="".join(f"<td>column-{i}-value</td>" for i in range(30))))
    proc = _check(page)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    for expected in ("desktop: console error: boom", "desktop: uncaught exception", "phone: broken image nothing",
                     "desktop: request outside the report: http://127.0.0.1:9/x.png",
                     "desktop: 1 image(s) without alt text", "below the first screen (800 px)",
                     "phone: horizontal overflow", "desktop: horizontal overflow", "table#headline"):
        assert expected in proc.stdout, f"{expected!r} not in\n{proc.stdout}"
