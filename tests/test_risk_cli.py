"""``stlsynth risk`` through the CLI: Table III layout, JSON, plot, exit status 2 on faults."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.dynamics.registry import make
from stlsynth.modelfile import save_model
from stlsynth.plots.risk import rebinned
from stlsynth.simulate import fresh_controller
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    return save_model(tmp_path_factory.mktemp("riskcli") / "uni.pt", spec=spec,
                      controller=fresh_controller(make(spec.dynamics), seed=1))


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_json_report_has_everything(model_path, tmp_path):
    res = _run("risk", model_path, "--n", "4e3", "--beta", 0.9, "--beta", 0.99, "--seed", 2,
               "--confidence", 0.9, "--json", "--plot", tmp_path / "h.png")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert (r["n"], r["seed"], r["confidence"], r["device"]) == (4000, 2, 0.9, "cpu")
    assert [lv["beta"] for lv in r["levels"]] == [0.9, 0.99]
    for lv in r["levels"]:
        assert lv["rob_var"] == -lv["var"] and lv["rob_cvar"] == -lv["cvar"]
        assert lv["cvar"] >= lv["var"] and lv["var_upper"] >= lv["var"]
    v = r["violation"]
    assert v["ci_low"] <= v["p"] <= v["ci_high"]
    assert r["robustness_min"] <= r["robustness_mean"] <= r["robustness_max"]
    assert r["seconds"] > 0 and r["dynamics"] == "unicycle"
    assert Path(r["plot"]).stat().st_size > 1000


def test_table_in_paper_layout(model_path):
    res = _run("risk", model_path, "--n", 3000, "--beta", 0.95)
    assert res.exit_code == 0, res.output
    for word in ("beta", "VaR", "CVaR", "-VaR", "-CVaR", "VaR upper (0.95)", "0.95",
                 "P(robustness < 0)", "Clopper-Pearson", "3,000", "seed 0"):
        assert word in res.stdout


def test_bound_shown_as_missing_below_needed_n(model_path):
    res = _run("risk", model_path, "--n", 1000, "--beta", 0.999, "--json")
    lv = json.loads(res.stdout)["levels"][0]
    assert lv["var_upper"] is None and lv["n_needed"] == 2995
    res = _run("risk", model_path, "--n", 1000, "--beta", 0.999)
    assert "n/a (needs N >= 2,995)" in res.stdout


@pytest.mark.parametrize(("args", "message"), [
    (("--n", "1.5"), "whole number"),
    (("--n", "100", "--beta", "0.999"), "needs at least 1000 scenarios"),
    (("--beta", "1.0", "--n", "100"), "strictly between 0 and 1"),
    (("--confidence", "0", "--n", "100", "--beta", "0.9"), "confidence"),
    (("--workers", "0", "--n", "100", "--beta", "0.9"), "--workers"),
    (("--chunk", "2.5", "--n", "100", "--beta", "0.9"), "--chunk"),
    (("--plot", "h.gif", "--n", "100", "--beta", "0.9"), ".png"),
    (("--dtype", "half", "--n", "100", "--beta", "0.9"), "float32 or float64"),
])
def test_bad_options_exit_2(model_path, args, message):
    res = _run("risk", model_path, *args)
    assert res.exit_code == 2
    assert message in res.stderr and "Traceback" not in res.output


def test_missing_and_hostile_model_exit_2(tmp_path):
    res = _run("risk", tmp_path / "none.pt", "--n", 100, "--beta", 0.9)
    assert res.exit_code == 2 and "not found" in res.stderr

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    import torch

    evil = tmp_path / "evil.pt"
    torch.save({"format": "stlsynth-model", "x": Evil()}, evil)
    res = _run("risk", evil, "--n", 100, "--beta", 0.9)
    assert res.exit_code == 2 and "Refused to load" in res.stderr
    assert "pwned" not in res.output


def test_rebinned_merges_whole_groups():
    edges = np.arange(0, 1001) * 0.5
    counts = np.arange(1000)
    e, c = rebinned(edges, counts, max_bars=120)
    assert c.sum() == counts.sum() and c.size <= 120
    assert c[0] == counts[:16].sum() and e[1] - e[0] == 8.0  # 1000 / 16 <= 120 < 1000 / 8


def test_risk_figure_names_the_model_and_keeps_the_legend_off_the_bars(model_path):
    from stlsynth.plots.risk import risk_figure
    from stlsynth.risk import estimate_risk

    report = estimate_risk(model_path, n=3000, betas=(0.9, 0.99), seed=4)
    fig = risk_figure(report)
    (ax,) = fig.axes
    title = ax.get_title()
    assert title.startswith("uni.pt: robustness of 3,000 scenarios (seed 4)")
    assert f"{report.violation.count:,} of 3,000" in title
    legend = ax.get_legend()
    labels = [t.get_text() for t in legend.get_texts()]
    for lv in report.levels:
        assert f"\N{GREEK SMALL LETTER BETA} {lv.beta:g}: -VaR = {lv.rob_var:.4g}" in labels
        assert f"\N{GREEK SMALL LETTER BETA} {lv.beta:g}: -CVaR = {lv.rob_cvar:.4g}" in labels
    # one vertical line per -VaR / -CVaR value at that value, plus the zero line
    xs = sorted(line.get_xdata()[0] for line in ax.get_lines())
    values = [v for lv in report.levels for v in (lv.rob_var, lv.rob_cvar)]
    assert np.allclose(xs, sorted([0.0, *values]))
    fig.canvas.draw()
    box, axbox = legend.get_window_extent(), ax.get_window_extent()
    assert box.x0 >= axbox.x1  # right of the axes: covers no bar
    assert box.x1 <= fig.bbox.x1 + 1  # and still on the figure
    assert risk_figure(report, title="mine").axes[0].get_title() == "mine"
