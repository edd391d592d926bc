"""The shipped models (``models/*.pt``) and ``benchmarks/reproduce_paper.py``.

Each shipped model loads, names its spec and dynamics, and a fresh seeded risk run with
N = 1e4 scenarios agrees with the numbers ``docs/results.md`` reports for it (read from
``docs/results.json``, which the script writes next to it) within the sampling error of the
two runs:

* VaR_beta: distribution-free, from order statistics. The reported VaR ``v`` is the
  ``ceil(beta M)``-th smallest of M losses, so ``F(v)`` lies within ``beta +- e``,
  ``e = z sqrt(beta (1 - beta) / M)``; the number of the N fresh losses ``<= v`` is then
  ``Binomial(N, F(v))`` and must fall inside that binomial's two-sided ``1 - ALPHA`` range.
* CVaR_beta: the asymptotic normal law of the tail-mean estimator, standard error
  ``sd((L - VaR)+) / ((1 - beta) sqrt(N))`` for each run (checked where the N = 1e4 run has at
  least 100 tail samples, i.e. beta <= 0.99; at 0.999 only VaR is checked).
* P(robustness < 0): the fresh count against the Clopper-Pearson ``1 - ALPHA`` interval of
  the reported one. Means (robustness, performance): normal law with the sample sd.

ALPHA = 1e-6 per comparison (z = 4.9), so a correct model fails one of these with a chance of
about 1e-4 over the whole file; a wrong model, a stale results file or a changed simulator
fails them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom, norm

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results.json"
MARKDOWN = ROOT / "docs" / "results.md"
SHIPPED = {  # row -> (dynamics, spec file, rho, method): the default command's models and
    # the paper's Algorithm 2 (--method paper) on the same rows
    "unicycle_rho0.3": ("unicycle", "specs/unicycle.stl", 0.3, "tail"),
    "unicycle_rho0.5": ("unicycle", "specs/unicycle.stl", 0.5, "tail"),
    "quadrotor_rho0.1": ("quadrotor", "specs/quadrotor.stl", 0.1, "tail"),
    "unicycle_rho0.3_paper": ("unicycle", "specs/unicycle.stl", 0.3, "paper"),
    "unicycle_rho0.5_paper": ("unicycle", "specs/unicycle.stl", 0.5, "paper"),
    "quadrotor_rho0.1_paper": ("quadrotor", "specs/quadrotor.stl", 0.1, "paper"),
}
N = 10_000
SEED = 424_242  # independent of the results' risk seed
ALPHA = 1e-6
Z = float(norm.isf(ALPHA / 2))
REGENERATE = "Regenerate with `python benchmarks/reproduce_paper.py --skip-train`."


def _model(name: str) -> Path:
    path = ROOT / "models" / f"{name}.pt"
    if not path.is_file():
        pytest.skip(f"models/{name}.pt is not in this checkout, so there is no shipped model "
                    "to check (stlsynth train writes it; see docs/results.md).")
    return path


def _entry(name: str, path: Path) -> dict:
    assert RESULTS.is_file(), f"{RESULTS.relative_to(ROOT)} is missing. {REGENERATE}"
    results = json.loads(RESULTS.read_text(encoding="utf-8"))
    assert not results["quick"], f"{RESULTS.relative_to(ROOT)} holds a --quick run. {REGENERATE}"
    rows = results["rows"]
    assert name in rows, f"{RESULTS.relative_to(ROOT)} has no row {name}. {REGENERATE}"
    entry = rows[name]
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert entry["sha256"] == digest, (f"docs/results.json describes another {path.name} "
                                       f"than the one in models/. {REGENERATE}")
    return entry


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_loads_and_names_its_spec(name):
    from stlsynth.modelfile import load_model
    from stlsynth.spec import format_formula, load_spec

    dyn, spec_file, rho, method = SHIPPED[name]
    model = load_model(_model(name))
    assert model.spec.dynamics == dyn
    assert Path(model.spec.filename).name == Path(spec_file).name
    shipped = load_spec(ROOT / spec_file)
    assert model.spec.formula == shipped.formula, "the model was trained on another formula"
    assert model.spec.source == shipped.source, (f"{spec_file} changed after the model was "
                                                 "trained; retrain or restore the spec")
    assert format_formula(model.spec.formula) == format_formula(shipped.formula)
    assert model.options["rho"] == rho and model.options["method"] == method
    if method == "tail":  # the default command, seed 0: the options are the defaults
        from stlsynth.train import make_options

        defaults = make_options(shipped, rho=rho)
        for key in ("method", "beta", "batch", "iters", "restarts", "normalize", "seed"):
            assert model.options[key] == getattr(defaults, key), key
        assert "certificate" in model.metrics
    assert isinstance(model.seed, int)
    assert model.cbf is not None
    assert (model.controller.n_states, model.controller.n_controls) == (
        model.dynamics.n_states, model.dynamics.n_controls)
    for key in ("E_performance", "E_J", "E_robustness", "satisfied", "runtime_s"):
        assert math.isfinite(model.metrics[key]), key


def _tail_se(losses: np.ndarray, var: float, beta: float) -> float:
    """Standard error of the CVaR_beta estimate from ``losses [n]`` (asymptotic normal law:
    CVaR = VaR + E[(L - VaR)+] / (1 - beta))."""
    excess = np.maximum(losses - var, 0.0)
    return float(excess.std(ddof=1) / ((1 - beta) * math.sqrt(losses.size)))


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_risk_matches_reported_numbers(name):
    from stlsynth.risk import clopper_pearson, estimate_risk, tail_size
    from stlsynth.simulate import simulate

    path = _model(name)
    entry = _entry(name, path)
    ref = entry["risk"]
    M = ref["n"]
    betas = [lv["beta"] for lv in ref["levels"]]
    report = estimate_risk(path, n=N, betas=betas, seed=SEED)
    sim = simulate(path, n=N, seed=SEED)
    losses = np.sort(-sim.robustness)
    for lv, mine in zip(ref["levels"], report.levels, strict=True):
        beta = lv["beta"]
        k = tail_size(N, beta)
        # the risk run and the simulation saw the same scenarios
        assert mine.var == pytest.approx(losses[N - k], abs=1e-5)
        e = Z * math.sqrt(beta * (1 - beta) / M)
        lo = binom.ppf(ALPHA / 2, N, max(beta - e, 0.0))
        hi = binom.isf(ALPHA / 2, N, min(beta + e, 1.0))
        count = int(np.searchsorted(losses, lv["var"], side="right"))
        assert lo <= count <= hi, (
            f"{name}: beta {beta}: {count} of {N} fresh losses are <= the reported VaR "
            f"{lv['var']:.4f} (expected {lo:.0f}..{hi:.0f}); fresh VaR {mine.var:.4f}. "
            + REGENERATE)
        if N * (1 - beta) >= 100:
            se = _tail_se(losses, mine.var, beta)
            tol = Z * se * math.sqrt(1 + N / M)
            assert abs(mine.cvar - lv["cvar"]) <= tol, (
                f"{name}: beta {beta}: CVaR {mine.cvar:.4f} vs reported {lv['cvar']:.4f}, "
                f"tolerance {tol:.4f}. " + REGENERATE)
    v = ref["violation"]
    p_lo, p_hi = clopper_pearson(v["count"], v["n"], 1 - ALPHA)
    c = int((sim.robustness < 0).sum())
    assert binom.sf(c - 1, N, p_hi) >= ALPHA / 2 and binom.cdf(c, N, p_lo) >= ALPHA / 2, (
        f"{name}: {c} of {N} fresh scenarios violate; reported {v['count']} of {v['n']}.")
    sd = float(sim.robustness.std(ddof=1))
    tol = Z * sd * math.sqrt(1 / N + 1 / M)
    assert abs(sim.robustness.mean() - ref["robustness_mean"]) <= tol + 1e-12


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_table_one_matches_reported_numbers(name):
    from stlsynth.simulate import simulate

    path = _model(name)
    entry = _entry(name, path)
    val = entry["validation"]
    sim = simulate(path, n=N, seed=SEED)
    for key, values in (("E_performance", sim.performance), ("E_robustness", sim.robustness)):
        tol = Z * float(values.std(ddof=1)) * math.sqrt(1 / N + 1 / val["samples"])
        assert abs(values.mean() - val[key]) <= tol, (
            f"{name}: fresh {key} {values.mean():.4f} vs reported {val[key]:.4f} (tolerance "
            f"{tol:.4f}). " + REGENERATE)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_results_markdown_shows_the_json_numbers(name):
    path = _model(name)
    entry = _entry(name, path)
    text = MARKDOWN.read_text(encoding="utf-8")
    section = text.split(f"**{name}** (", 1)
    assert len(section) == 2, f"docs/results.md has no Table III block for {name}"
    block = section[1].split("\n\n", 2)[1]
    for lv in entry["risk"]["levels"]:
        row = re.search(rf"^\| {re.escape(format(lv['beta'], 'g'))} \|.*$", block, re.M)
        assert row, f"no beta {lv['beta']} row for {name}"
        cells = [c.strip() for c in row.group(0).strip("|").split("|")]
        assert cells[2] == f"{lv['rob_var']:.3f}" and cells[4] == f"{lv['rob_cvar']:.3f}"
    v = entry["validation"]
    assert f"| {v['E_performance']:.4f} | {v['E_J']:.4f} | {v['E_robustness']:.4f} |" in text


# ------------------------------------------------------------------------ the script itself

def _script():
    spec = importlib.util.spec_from_file_location("reproduce_paper",
                                                  ROOT / "benchmarks" / "reproduce_paper.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("reproduce_paper", mod)  # dataclasses look their module up
    spec.loader.exec_module(sys.modules["reproduce_paper"])
    return sys.modules["reproduce_paper"]


TINY = ["--quick", "--iters", "30", "--n-val", "300", "--n-risk", "2000", "--n-traj", "30",
        "--log-every", "10", "--no-compile"]


def test_reproduce_paper_quick_machinery(tmp_path, capsys):
    script = _script()
    out = tmp_path / "quick"
    assert script.main([*TINY, "--out", str(out), "--only",
                        "unicycle_rho0.3,unicycle_rho0.3_paper,unicycle_rho0.3_lagrangian"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results["rows"]) == ["unicycle_rho0.3", "unicycle_rho0.3_paper",
                                     "unicycle_rho0.3_lagrangian"]
    assert results["machine"]["nproc"] >= 1 and results["quick"] is True
    first = results["rows"]["unicycle_rho0.3_paper"]
    assert first["options"]["iters"] == 30 and first["trained_here"]
    assert results["rows"]["unicycle_rho0.3_lagrangian"]["options"]["method"] == "lagrangian"
    assert results["rows"]["unicycle_rho0.3"]["options"]["method"] == "tail"
    assert first["options"]["method"] == "paper"
    assert (out / "models" / "unicycle_rho0.3_paper.pt").is_file()  # never models/ of the repo
    assert (out / "baselines" / "unicycle_rho0.3_lagrangian.pt").is_file()
    figs = {**first["figures"], "untrained": results["rows"]["unicycle_rho0.3"]["figures"][
        "untrained"]}  # drawn with the first row of each dynamics
    for kind in ("trajectories", "tradeoff", "betas", "risk", "untrained"):
        png = ROOT / figs[kind] if not Path(figs[kind]).is_absolute() else Path(figs[kind])
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", kind
    md = (out / "results.md").read_text()
    for needle in ("Quick run", "Table I", "Table III", "Lagrangian baseline", "nproc",
                   "stlsynth train specs/unicycle.stl", "**behind**"):
        assert needle in md, needle
    assert [lv["beta"] for lv in first["risk"]["levels"]] == [0.95, 0.98, 0.99, 0.999]

    # --skip-train regenerates from the model as it is: same model, same numbers
    assert script.main([*TINY, "--out", str(out), "--only", "unicycle_rho0.3_paper",
                        "--skip-train"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert list(again["rows"]) == ["unicycle_rho0.3", "unicycle_rho0.3_paper",
                                   "unicycle_rho0.3_lagrangian"]  # kept
    row = again["rows"]["unicycle_rho0.3_paper"]
    assert row["sha256"] == first["sha256"] and not row["trained_here"]
    assert row["validation"]["E_robustness"] == first["validation"]["E_robustness"]
    assert row["risk"]["levels"] == first["risk"]["levels"]
    assert "tradeoff" in row["figures"]  # the run's own log was found and matched

    # --log: another run's log is refused, not drawn as this model's training
    other = out / "logs" / "unicycle_rho0.3_lagrangian.jsonl"
    assert script.main([*TINY, "--out", str(out), "--only", "unicycle_rho0.3_paper", "--skip-train",
                        "--log", f"unicycle_rho0.3_paper={other}"]) == 2
    assert "is the log of another run" in capsys.readouterr().err
    # ... also when only the parameters tell (same options: a log edited or of a changed code)
    lines = (out / "logs" / "unicycle_rho0.3_paper.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    for rec in recs[1:]:
        rec["params"] = {k: (np.asarray(v) + 0.5).tolist() for k, v in rec["params"].items()}
    forged = tmp_path / "forged.jsonl"
    forged.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    assert script.main([*TINY, "--out", str(out), "--only", "unicycle_rho0.3_paper", "--skip-train",
                        "--log", f"unicycle_rho0.3_paper={forged}"]) == 2
    assert "CBF parameters" in capsys.readouterr().err


def test_reproduce_paper_errors_exit_2(tmp_path, capsys):
    script = _script()
    assert script.main([*TINY, "--out", str(tmp_path), "--only", "unicycle"]) == 2
    err = capsys.readouterr().err
    assert 'Unknown row "unicycle"' in err and "unicycle_rho0.3" in err
    assert script.main([*TINY, "--out", str(tmp_path), "--only", "quadrotor_rho0.1",
                        "--skip-train"]) == 2
    err = capsys.readouterr().err
    assert "quadrotor_rho0.1.pt" in err and "does not exist" in err
    assert script.main([*TINY, "--out", str(tmp_path), "--n-risk", "0.5"]) == 2
    assert "--n-risk must be a positive whole number" in capsys.readouterr().err
