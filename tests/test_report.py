"""Plots (experiments/plots.py) write PNGs; the HTML report (experiments/report.py)
is self-contained and escapes its text."""

import base64
import re

import numpy as np
import pytest

from experiments import metrics as m
from experiments import plots
from experiments import report as r

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 5000  # a real figure, not an empty canvas
    return data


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
    out = plots.plot_reliability_diagram({k: v["calibration"] for k, v in results.items()},
                                         tmp_path / "rel.png")
    assert out == tmp_path / "rel.png"
    _assert_png(out)


def test_threshold_curves(tmp_path, results):
    curve = results["exact"]["threshold_curve"]
    out = plots.plot_threshold_curves(curve["thetas"], {k: v["threshold_curve"]["accuracy"]
                                                        for k, v in results.items()},
                                      tmp_path / "thr.png", marked_theta=0.5)
    _assert_png(out)


def test_confusion_heatmap(tmp_path, results):
    conf = results["exact"]["confusion"]
    _assert_png(plots.plot_confusion_matrix(conf["matrix"], conf["labels"], tmp_path / "conf.png"))
    with pytest.raises(ValueError):
        plots.plot_confusion_matrix(np.zeros((2, 2)), ["a"], tmp_path / "bad.png")


def test_accuracy_bars(tmp_path, results):
    methods = list(results)
    keys = ["top-1", "top-3"]
    vals = np.array([[results[mm]["topk"][k]["accuracy"] for k in keys] for mm in methods])
    low = np.array([[results[mm]["topk"][k]["ci_low"] for k in keys] for mm in methods])
    high = np.array([[results[mm]["topk"][k]["ci_high"] for k in keys] for mm in methods])
    _assert_png(plots.plot_accuracy_bars(vals, low, high, methods, keys, tmp_path / "bars.png"))
    by_type = results["exact"]["topk_by_fault_type"]["top-1"]
    types = list(by_type)  # includes "none" with NaN accuracy: no bar, no crash
    col = lambda key: np.array([[by_type[t][key]] for t in types])  # noqa: E731
    _assert_png(plots.plot_accuracy_bars(col("accuracy"), col("ci_low"), col("ci_high"), types,
                                         ["exact"], tmp_path / "bars_type.png"))


def test_posterior_timeline(tmp_path):
    T = 30
    steps = np.arange(T)
    probs = np.stack([1 / (1 + np.exp(-(steps - 20) / 2.0)), np.full(T, 0.1), 0.05 + 0.01 * steps / T], 1)
    out = plots.plot_posterior_timeline(
        probs, ["gripper slip", "camera noise", "arm drift"], [0, 8, 16, 24],
        ["move(A)", "pick_up(A)", "move(B)", "pick_up(B)"], ["s", "s", "s", "f"],
        tmp_path / "fig3.png", theta=0.5)
    _assert_png(out)
    with pytest.raises(ValueError):
        plots.plot_posterior_timeline(probs, ["one"], [0], ["a"], ["s"], tmp_path / "bad.png")


def test_state_counts(tmp_path):
    out = plots.plot_state_counts(["1 action", "2 actions", "3 actions"], [4, 8, 16], [16, 256, 4096],
                                  tmp_path / "table2.png")
    _assert_png(out)


# ------------------------------------------------------------------ report


def _tiny_png(tmp_path):
    return plots.plot_state_counts(["a"], [1], [2], tmp_path / "tiny.png")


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
    png = plots.plot_accuracy_bars(by_type["values"], by_type["ci_low"], by_type["ci_high"],
                                   by_type["group_labels"], by_type["series_labels"], tmp_path / "t.png")
    page = r.build_html_report("t", [r.Section("Summary", blocks=[r.Table(rows), r.Image(png)])])
    assert "F1 micro (theta)" in page and "data:image/png;base64," in page
