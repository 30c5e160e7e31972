"""Plots (experiments/plots.py) draw on a given or new figure and return it (saving is
the caller's, as PNG); the HTML report (experiments/report.py) is self-contained and
escapes its text."""

import base64
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import metrics as m
from experiments import plots
from experiments import report as r

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_png(fig_or_path, tmp_path=None, name="figure.png"):
    """The PNG written from a figure (saved under ``tmp_path``) or a path: a real, non-empty image."""
    path = fig_or_path if isinstance(fig_or_path, Path) else plots.save_png(fig_or_path, tmp_path / name)
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 5000  # a real figure, not an empty canvas
    return path


@pytest.fixture(scope="module")
def results():
    rng = np.random.default_rng(0)
    n, M = 80, 4
    cand = rng.random((n, M)) < 0.8
    truth = (rng.random((n, M)) < 0.3) & cand
    scores = np.clip(truth * 0.5 + rng.random((n, M)) * 0.5, 0, 1)
    types = np.array(["arm", "gripper", "camera", "arm"])
    return {
        "exact": m.evaluate_method(scores, cand, truth, fault_type=types, n_bootstrap=20),
        "paper": m.evaluate_method(rng.random((n, M)), cand, truth, fault_type=types, n_bootstrap=20),
    }


def test_reliability_diagram(tmp_path, results):
    fig = plots.plot_reliability_diagram({k: v["calibration"] for k, v in results.items()})
    assert len(fig.axes) == 2                                  # the diagram and the bin counts
    assert plots.save_png(fig, tmp_path / "rel.png") == tmp_path / "rel.png"
    _assert_png(tmp_path / "rel.png")


def test_threshold_curves(tmp_path, results):
    curve = results["exact"]["threshold_curve"]
    fig = plots.plot_threshold_curves(curve["thetas"], {k: v["threshold_curve"]["accuracy"]
                                                        for k, v in results.items()}, marked_theta=0.5)
    _assert_png(fig, tmp_path)


def test_confusion_heatmap(tmp_path, results):
    conf = results["exact"]["confusion"]
    _assert_png(plots.plot_confusion_matrix(conf["matrix"], conf["labels"]), tmp_path)
    with pytest.raises(ValueError):
        plots.plot_confusion_matrix(np.zeros((2, 2)), ["a"])


def test_accuracy_bars(tmp_path, results):
    methods = list(results)
    keys = ["top-1", "top-3"]
    vals = np.array([[results[mm]["topk"][k]["accuracy"] for k in keys] for mm in methods])
    low = np.array([[results[mm]["topk"][k]["ci_low"] for k in keys] for mm in methods])
    high = np.array([[results[mm]["topk"][k]["ci_high"] for k in keys] for mm in methods])
    _assert_png(plots.plot_accuracy_bars(vals, low, high, methods, keys), tmp_path)
    by_type = results["exact"]["topk_by_fault_type"]["top-1"]
    types = list(by_type)  # includes "none" with NaN accuracy: no bar, no crash
    col = lambda key: np.array([[by_type[t][key]] for t in types])  # noqa: E731
    _assert_png(plots.plot_accuracy_bars(col("accuracy"), col("ci_low"), col("ci_high"), types,
                                         ["exact"]), tmp_path)


def test_posterior_timeline(tmp_path):
    T = 30
    steps = np.arange(T)
    probs = np.stack([1 / (1 + np.exp(-(steps - 20) / 2.0)), np.full(T, 0.1), 0.05 + 0.01 * steps / T], 1)
    fig = plots.plot_posterior_timeline(
        probs, ["gripper slip", "camera noise", "arm drift"], [0, 8, 16, 24],
        ["move(A)", "pick_up(A)", "move(B)", "pick_up(B)"], ["s", "s", "s", "f"], theta=0.5)
    _assert_png(fig, tmp_path)
    with pytest.raises(ValueError):
        plots.plot_posterior_timeline(probs, ["one"], [0], ["a"], ["s"])


def test_state_counts(tmp_path):
    fig = plots.plot_state_counts(["1 action", "2 actions", "3 actions"], [4, 8, 16], [16, 256, 4096])
    _assert_png(fig, tmp_path)


# ------------------------------------------------------------------ report


def _tiny_png(tmp_path):
    return plots.save_png(plots.plot_state_counts(["a"], [1], [2]), tmp_path / "tiny.png")


def test_report_contains_sections_tables_and_embedded_images(tmp_path):
    png = _tiny_png(tmp_path)
    sections = [
        r.Section("Top-1 accuracy", "Fraction of cases whose top-ranked candidate is truly faulty.", [
            r.Table([{"method": "exact", "top-1": 0.8123456, "n": 40},
                     {"method": "paper", "top-1": float("nan"), "n": 0}], caption="Top-1 per method"),
            r.Image(png, caption="State counts"),
            r.Section("Per fault type", blocks=[r.Table({"arm": 0.5, "gripper": None})]),
        ]),
        {"heading": "Calibration", "explanation": "ECE: mean gap.", "blocks": [
            r.Table({"bin": [1, 2], "count": np.array([3, 4])}),
            r.Table([[1, 2], [3, 4]], columns=["x", "y"]),
            r.Image(png.read_bytes(), alt="bytes image"),
        ]},
    ]
    out = r.write_html_report(tmp_path / "report.html", "Isolation report", sections,
                              subtitle="held-out fleet", footer="made by tests")
    page = out.read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>")
    for text in ("Isolation report", "Top-1 accuracy", "Per fault type", "Calibration",
                 "Top-1 per method", "0.812", "held-out fleet", "made by tests", "gripper"):
        assert text in page
    assert page.count("<section") == 3
    assert "<h3>Per fault type</h3>" in page
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(uris) == 2
    assert base64.b64decode(uris[0]) == png.read_bytes()
    assert 'href="#top-1-accuracy"' in page and 'id="top-1-accuracy"' in page
    # self-contained: no external references
    assert "http://" not in page and "https://" not in page
    assert "<link" not in page and "<script" not in page
    assert "&ndash;" in page  # NaN and None cells


def test_report_escapes_text(tmp_path):
    evil = "<script>alert('x')</script> & <b>"
    sections = [r.Section(evil, evil, [evil, r.Table([{evil: evil}], caption=evil),
                                       r.Image(_tiny_png(tmp_path), caption=evil, alt='" onerror="x')])]
    page = r.build_html_report(evil, sections)
    assert "<script>" not in page and "<b>" not in page
    assert "&lt;script&gt;" in page and "&amp;" in page
    assert 'alt="&quot; onerror=&quot;x"' in page


def test_report_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError):
        r.image_data_uri(b"GIF89a not a png")
    with pytest.raises(TypeError):
        r.build_html_report("t", [r.Section("s", blocks=[object()])])
    with pytest.raises(ValueError):
        r.build_html_report("t", [{"heading": "s", "text": "typo key"}])


def test_summary_table_and_bar_arrays_feed_the_plots_and_report(tmp_path, results):
    rows = m.summary_table(results)
    assert [row["method"] for row in rows] == ["exact", "paper"]
    assert rows[0]["top-1"] == results["exact"]["topk"]["top-1"]["accuracy"]
    bars = m.accuracy_bar_arrays(results, ("top-1", "top-2"))
    assert bars["values"].shape == (2, 2)
    by_type = m.accuracy_bar_arrays(results, fault_type_key="top-1")
    assert by_type["series_labels"] == ["exact", "paper"] and "none" not in by_type["group_labels"]
    png = plots.save_png(plots.plot_accuracy_bars(by_type["values"], by_type["ci_low"], by_type["ci_high"],
                                                  by_type["group_labels"], by_type["series_labels"]),
                         tmp_path / "t.png")
    page = r.build_html_report("t", [r.Section("Summary", blocks=[r.Table(rows),
                                                                   r.Image(png, alt="top-1 per fault type")])])
    assert "F1 micro (theta)" in page and "data:image/png;base64," in page


# ------------------------------------------------- plots in notebooks (issue 18)


def _plot_calls(results):
    """One call per plot function, each as ``f(ax=..., **rest)``."""
    conf = results["exact"]["confusion"]
    steps = np.arange(10)
    probs = np.stack([steps / 10, 1 - steps / 10], 1)
    return {
        "reliability": lambda ax: plots.plot_reliability_diagram(
            {k: v["calibration"] for k, v in results.items()}, ax=ax),
        "threshold": lambda ax: plots.plot_threshold_curves([0.2, 0.5, 0.8], {"m": [0.1, 0.4, 0.3]}, ax=ax),
        "confusion": lambda ax: plots.plot_confusion_matrix(conf["matrix"], conf["labels"], ax=ax),
        "bars": lambda ax: plots.plot_accuracy_bars([[0.5]], [[0.4]], [[0.6]], ["m"], ["top-1"], ax=ax),
        "timeline": lambda ax: plots.plot_posterior_timeline(probs, ["a", "b"], [0, 5], ["x", "y"], ["s", "f"],
                                                             ax=ax),
        "state_counts": lambda ax: plots.plot_state_counts(["I"], [4], [16], ax=ax),
    }


@pytest.mark.parametrize("name", ["reliability", "threshold", "confusion", "bars", "timeline", "state_counts"])
def test_plots_draw_on_a_given_axes_and_return_its_figure(name, results, tmp_path):
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    before = plt.get_fignums()
    call = _plot_calls(results)[name]
    fig = Figure()
    ax = fig.add_subplot(1, 2, 2)
    assert call(ax) is fig                       # drawn into the caller's figure, returned, not saved
    assert ax.has_data() or ax.images or ax.lines
    new = call(None)                             # no ax: a fresh figure of its own, not pyplot's
    assert isinstance(new, Figure) and new is not fig and new.axes
    assert plt.get_fignums() == before           # no pyplot figure was opened
    assert list(tmp_path.iterdir()) == []        # nothing written: saving is the caller's choice


def test_reliability_counts_panel_only_on_a_given_count_axes(results):
    from matplotlib.figure import Figure

    bins = {k: v["calibration"] for k, v in results.items()}
    fig = Figure()
    ax, count_ax = fig.subplots(1, 2)
    plots.plot_reliability_diagram(bins, ax=ax)
    assert not count_ax.patches                  # not asked for: not drawn
    plots.plot_reliability_diagram(bins, ax=ax, count_ax=count_ax)
    assert count_ax.patches                      # the bin-count bars


IMPORT_ALL = """
import importlib, pkgutil, sys
import matplotlib
before = matplotlib.get_backend()
names = []
for pkg_name in ("hhmm_jax", "learning", "mjx_env", "experiments"):
    pkg = importlib.import_module(pkg_name)
    names.append(pkg_name)
    for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
        importlib.import_module(info.name)
        names.append(info.name)
print(len(names), before, matplotlib.get_backend())
"""


def test_importing_any_module_keeps_the_matplotlib_backend():
    """A library must not pick the backend: importing every module of the four packages leaves a
    notebook's (here ``svg``, set by ``MPLBACKEND``) in place."""
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "MPLBACKEND": "svg", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", IMPORT_ALL], env=env, cwd=root, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    n, before, after = proc.stdout.split()[-3:]
    assert int(n) > 20 and before == "svg"
    assert after == "svg", f"importing the packages switched the matplotlib backend to {after}"


# ------------------------------------------------- the report as a web page (issue 18)


def test_tables_scroll_in_their_box_and_images_shrink_to_the_screen(tmp_path):
    page = r.build_html_report("t", [r.Section("s", blocks=[
        r.Table([{"a": 1, "b": "x"}], caption="wide one"), r.Image(_tiny_png(tmp_path), alt="tiny")])])
    css = page[page.index("<style>"):page.index("</style>")]
    assert re.search(r"\.table-wrap \{[^}]*overflow-x: auto", css)
    assert re.search(r"(^|\n)img \{[^}]*max-width: 100%", css)
    # every table sits in a scrolling box, its caption outside the box so that it wraps
    assert page.count("<table>") == page.count('<div class="table-wrap"') == 1
    assert page.index("<figcaption>wide one") < page.index('<div class="table-wrap"') < page.index("<table>")
    # the image's pixel size is given (no layout shift) and it is embedded, not linked
    assert re.search(r'<img src="data:image/png;base64,[^"]+" alt="tiny" width="\d+" height="\d+">', page)


def test_an_image_without_alt_text_is_refused(tmp_path):
    with pytest.raises(ValueError, match="alt="):
        r.Image(_tiny_png(tmp_path))
    with pytest.raises(ValueError, match="alt="):
        r.Image(_tiny_png(tmp_path), alt="  ")
    assert 'alt="State counts"' in r.render_image(r.Image(_tiny_png(tmp_path), caption="State counts"))


def test_links_are_relative_and_quoted():
    assert r.render_link(r.Link("uci/summary.json")) == '<a href="uci/summary.json">uci/summary.json</a>'
    assert r.render_link(r.Link("a b&c.txt", "notes")) == '<a href="a%20b%26c.txt">notes</a>'
    page = r.build_html_report("t", [r.Section("Files", blocks=[r.Table({"file": [r.Link("m.json")]})])])
    assert '<td class="text"><a href="m.json">m.json</a></td>' in page
    for bad in ("https://example.org/x.png", "/etc/passwd", "javascript:alert(1)", "//host/x", ""):
        with pytest.raises(ValueError, match="relative path"):
            r.Link(bad)


def test_the_lead_comes_before_the_contents_and_the_sections(tmp_path):
    page = r.build_html_report("t", [r.Section("One", blocks=["x"]), r.Section("Two", blocks=["y"])],
                               lead=["Verdict: fine.", r.Table([{"m": 1}], anchor="headline")])
    order = [page.index(s) for s in ("<h1>", "Verdict: fine.", 'id="headline"', '<nav class="toc"',
                                     'id="one"', 'id="two"')]
    assert order == sorted(order)
    assert '<a href="#summary">Summary</a>' in page and '<header id="summary">' in page
    assert '<a href="#one">One</a>' in page and '<a href="#two">Two</a>' in page


def test_a_gallery_takes_images_only(tmp_path):
    png = _tiny_png(tmp_path)
    html_ = r.render_block(r.Gallery([r.Image(png, alt="a"), r.Image(png, alt="b")]), 2, set())
    assert html_.startswith('<div class="gallery"') and html_.count("<figure>") == 2
    with pytest.raises(TypeError):
        r.Gallery(["not an image"])
    with pytest.raises(ValueError, match="CSS length"):
        r.Gallery([], min_width="20rem; background: url(x)")


def _summary_row(method, top1, lo, hi, cases=40):
    return {"method": method, "description": f"{method} method", "cases": cases, "top1": top1,
            "top1_ci": [lo, hi], "top2": top1, "f1_micro": 0.5, "ece": 0.1}


def test_the_verdict_names_the_best_method_and_whether_the_intervals_separate_it():
    from experiments.report_main import verdict

    rows = [_summary_row("paper_mode", 0.5, 0.35, 0.65), _summary_row("exact", 0.9, 0.77, 0.96),
            _summary_row("exact_counted", 0.99, 0.9, 1.0)]            # the labelled reference is not a contender
    text = verdict({"summary": rows, "n_cases": 40, "n_heldout": 50})
    assert "best top-1 accuracy is 0.90 [0.77, 0.96], by exact method." in text
    assert "reaches 0.50 [0.35, 0.65]; the 95% intervals do not overlap." in text
    assert "only" not in text                                        # 40 cases: no small-sample warning
    rows[0] = _summary_row("paper_mode", 0.8, 0.65, 0.9)
    assert "the 95% intervals overlap" in verdict({"summary": rows, "n_cases": 40, "n_heldout": 50})
    tied = verdict({"summary": [_summary_row("paper_mode", 1.0, 0.3, 1.0, 3), _summary_row("exact", 1.0, 0.3, 1.0, 3)],
                    "n_cases": 5, "n_heldout": 8})
    assert "(tied with 1 other method)" in tied and "The paper's method is among the best." in tied
    assert "3 evaluation cases from 8 held-out plans (2 more had no modelled cause" in tied
    assert "With only 3 cases every interval is wide" in tied
    assert "nothing to compare" in verdict({"summary": [], "n_cases": 0, "n_heldout": 0})


def test_the_main_report_opens_with_the_verdict_and_links_every_file(tmp_path):
    from urllib.parse import unquote

    from experiments.report_main import write_main_report
    from tests.report_fixtures import LEARNED, write_run_folder

    run = write_run_folder(tmp_path / "run")
    page = write_main_report(run, None, LEARNED, {}, None, {"skipped": "no UCI data here"}).read_text()
    body = page[page.index("<body>"):]
    assert body.index("Verdict: on ") < body.index('id="headline"') < body.index('<nav class="toc"') \
        < body.index("<section")
    assert 'alt="figure"' not in page and 'alt=""' not in page
    assert page.count("<img ") == 1 + 3 + 3       # EM history, accuracy/threshold/reliability, 3 confusions
    # EM progress is drawn, not tabulated per iteration
    assert "EM log-likelihood per iteration" in page
    assert "<th class=\"text\">iteration</th>" not in page
    # every file of the folder (subfolders too) is a relative link that resolves
    files = body[body.index('id="files"'):]
    hrefs = re.findall(r'<a href="([^"#]+)">', files)
    listed = {p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file() and p.name != "report.html"}
    assert set(map(unquote, hrefs)) == listed and "uci/summary.json" in listed
    assert all((run / unquote(h)).is_file() for h in hrefs)
    assert "http://" not in page and "https://" not in page and "<script" not in page
