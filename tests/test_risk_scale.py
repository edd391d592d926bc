"""Risk at scale without Ray: the missing-extra error, no ray import at CLI start-up, the
bound on N, and one runner for simulate and risk."""

from __future__ import annotations

import builtins
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import unicycle_model
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.errors import UsageError
from stlsynth.risk import MAX_SCENARIOS, estimate_risk, parse_count, split_ranges
from stlsynth.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return unicycle_model(tmp_path_factory.mktemp("riskscale") / "uni.pt", seed=3)


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def no_ray(monkeypatch):
    """Make ``import ray`` fail as it does where the extra is not installed."""
    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ModuleNotFoundError("No module named 'ray'")
        return real(name, *args, **kwargs)

    for mod in [m for m in sys.modules if m == "ray" or m.startswith("ray.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, "__import__", fake)


def test_missing_ray_names_the_extra_library(model_path, no_ray):
    with pytest.raises(UsageError) as info:
        estimate_risk(model_path, n=1000, betas=(0.9,), ray="auto")
    msg = str(info.value)
    assert msg.startswith("ray needs Ray") and 'pip install -e ".[ray]"' in msg


def test_missing_ray_cli_one_line_exit_2(model_path, no_ray):
    res = _run("risk", model_path, "--n", 1000, "--beta", 0.9, "--ray")  # bare: auto
    assert res.exit_code == 2
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "--ray needs Ray" in err
    assert 'pip install -e ".[ray]"' in err and "Traceback" not in res.output


def test_cli_import_and_risk_help_do_not_import_ray():
    code = ("import sys; import stlsynth.cli; from stlsynth.cli import app; "
            "from typer.testing import CliRunner; r = CliRunner().invoke(app, ['risk', "
            "'--help']); assert r.exit_code == 0, r.output; import stlsynth.risk; "
            "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def test_risk_package_imports_without_torch():
    code = "import sys, stlsynth.risk; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("n", ["1e19", "1e20", str(2**53 + 1)])
def test_huge_n_is_refused_fast_with_the_flag_named(model_path, n):
    res = _run("risk", model_path, "--n", n)
    assert res.exit_code == 2
    assert "--n must be at most 2**53" in res.stderr and "Traceback" not in res.output


def test_largest_n_parses_and_library_names_keywords():
    assert parse_count(MAX_SCENARIOS) == MAX_SCENARIOS
    with pytest.raises(UsageError, match=r"^chunk must be at least 1") as info:
        parse_count(0, "chunk")
    assert info.value.render_cli().startswith("--chunk must be at least 1")


def test_cli_names_flags_for_library_faults(model_path):
    res = _run("risk", model_path, "--n", 100, "--beta", 0.999)
    assert res.exit_code == 2 and "Use --n 1000 or more" in res.stderr
    res = _run("risk", model_path, "--n", 100, "--beta", 0.9, "--chunk", 0)
    assert res.exit_code == 2 and "--chunk must be at least 1" in res.stderr


def test_simulate_and_risk_give_identical_robustness(model_path):
    """One runner: the same seed and scenario index give the same bits in both."""
    sim = simulate(model_path, n=3000, seed=7, chunk_size=1100)
    report = estimate_risk(model_path, n=3000, betas=(0.9,), seed=7, chunk=700)
    rob = np.sort(sim.robustness)
    assert report.min_robustness == rob[0] and report.max_robustness == rob[-1]
    tail = report.accumulator.tail()  # the kept largest losses, descending
    assert np.array_equal(tail, -rob[:tail.size])
    assert report.violation.count == int((sim.robustness < 0).sum())


def test_split_ranges_cover_n_chunk_aligned():
    for n, chunk, workers in [(10, 3, 2), (1_000_000, 65536, 2), (5, 100, 4), (999, 1, 3)]:
        r = split_ranges(n, chunk, workers)
        assert r[0][0] == 0 and r[-1][1] == n
        assert all(a % chunk == 0 and b > a for a, b in r)
        assert all(r[i][1] == r[i + 1][0] for i in range(len(r) - 1))


def test_report_json_names_backend(model_path):
    res = _run("risk", model_path, "--n", 500, "--beta", 0.9, "--json")
    assert res.exit_code == 0
    assert json.loads(res.stdout)["backend"] == "local"

