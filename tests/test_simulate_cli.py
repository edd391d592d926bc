"""The ``simulate`` and ``dynamics`` commands, and a user plugin named by file in a spec."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.dynamics import registry

ROOT = Path(__file__).resolve().parents[1]
UNI = str(ROOT / "specs" / "unicycle.stl")
runner = CliRunner()

DI_SPEC = """\
dynamics plugins/di.py:DoubleIntegrator
horizon 20
init p in [-1, -0.5], v = 0
param drag in [0, 0.05]
region goal = 1 - 4*(p - 1)^2
reward -p^2 discount 0.9 over [0, 20]
spec F[5,20] in(goal)
"""


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_simulate_spec_json_save_and_plot(tmp_path):
    res = _run("simulate", UNI, "--n", 40, "--seed", 3, "--json", "--save", tmp_path / "t.npy",
               "--plot", tmp_path / "t.png")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["n"] == 40 and s["seed"] == 3 and 0 <= s["satisfied_fraction"] <= 1
    assert {"robustness_mean", "robustness_min", "performance_mean"} <= set(s)
    assert np.load(tmp_path / "t.npy").shape == (40, 21, 3)
    assert (tmp_path / "t.png").stat().st_size > 10000
    ev = _run("eval", UNI, tmp_path / "t.npy", "--json")
    assert ev.exit_code == 0, ev.output
    rob = json.loads(ev.stdout)["robustness"]
    assert len(rob) == 40
    assert np.mean(rob) == pytest.approx(s["robustness_mean"], abs=1e-5)


def test_simulate_table_output():
    res = _run("simulate", UNI, "--n", 10)
    assert res.exit_code == 0, res.output
    assert "satisfied" in res.stdout and "robustness mean / min" in res.stdout
    assert "performance mean" in res.stdout and "steps 1..20" in res.stdout


@pytest.mark.parametrize("args, message", [
    (("--device", "cuda"), "CUDA is not available"),
    (("--save", "out.txt"), ".npy or .csv"),
    (("--plot", "nodir/x.png"), "does not exist"),
    (("--hidden", "5,x"), "Bad hidden layer sizes"),
    (("--activation", "swish"), "Choose one of"),
    (("--n", "0"), "at least 1"),
])
def test_simulate_bad_options_exit_2(args, message):
    if args[0] == "--device" and torch.cuda.is_available():
        pytest.skip("CUDA present")
    res = _run("simulate", UNI, *args)
    assert res.exit_code == 2
    assert message in res.stderr.replace("\n", " ")
    assert "Traceback" not in res.output


def test_simulate_refuses_a_hostile_or_missing_model(tmp_path):
    res = _run("simulate", tmp_path / "absent.pt")
    assert res.exit_code == 2 and "not found" in res.stderr
    bad = tmp_path / "bad.pt"
    torch.save({"weights": torch.zeros(2)}, bad)
    res = _run("simulate", bad)
    assert res.exit_code == 2 and "not a stlsynth model file" in res.stderr


def test_dynamics_listing():
    res = _run("dynamics", "--json")
    assert res.exit_code == 0, res.output
    infos = {d["name"]: d for d in json.loads(res.stdout)}
    assert infos["unicycle"]["states"] == ["x", "y", "theta"]
    assert infos["quadrotor"]["controls"] == ["u1", "u2", "u3"]
    assert infos["unicycle"]["params"]["delta"]["hi"] == 0.01
    table = _run("dynamics")
    assert table.exit_code == 0 and "quadrotor" in table.stdout and "delta" in table.stdout


def test_user_plugin_file_named_in_a_spec(tmp_path, monkeypatch):
    registry.lookup.cache_clear()
    (tmp_path / "plugins").mkdir()
    shutil.copy(ROOT / "tests" / "double_integrator.py", tmp_path / "plugins" / "di.py")
    spec = tmp_path / "di.stl"
    spec.write_text(DI_SPEC)
    monkeypatch.chdir(ROOT)  # the plugin path resolves from the spec's folder, not the cwd
    res = _run("check", spec)
    assert res.exit_code == 0, res.output
    res = _run("simulate", spec, "--n", 25, "--json", "--save", tmp_path / "di.csv",
               "--plot", tmp_path / "di.png")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["dynamics"] == "plugins/di.py:DoubleIntegrator" and s["n"] == 25
    lines = (tmp_path / "di.csv").read_text().splitlines()
    assert lines[0] == "trace,step,p,v" and len(lines) == 1 + 25 * 21
    assert (tmp_path / "di.png").stat().st_size > 10000


def test_module_form_in_a_spec(tmp_path):
    text = (ROOT / "specs" / "unicycle.stl").read_text().replace(
        "dynamics unicycle", "dynamics stlsynth.dynamics.unicycle:Unicycle")
    spec = tmp_path / "mod.stl"
    spec.write_text(text)
    res = _run("simulate", spec, "--n", 8, "--json")
    assert res.exit_code == 0, res.output
    ref = json.loads(_run("simulate", UNI, "--n", 8, "--json").stdout)
    assert json.loads(res.stdout)["robustness_mean"] == pytest.approx(ref["robustness_mean"])


def test_simulate_a_model_file(tmp_path):
    from stlsynth.modelfile import save_model
    from stlsynth.simulate import fresh_controller
    from stlsynth.spec import load_spec

    spec = load_spec(UNI)
    ctrl = fresh_controller(registry.make("unicycle"), seed=3)
    path = save_model(tmp_path / "m.pt", spec=spec, controller=ctrl, seed=3)
    res = _run("simulate", path, "--n", 12, "--seed", 3, "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["source"] == {"kind": "model", "path": str(path)}
    ref = json.loads(_run("simulate", UNI, "--n", 12, "--seed", 3, "--json").stdout)
    assert s["robustness_mean"] == pytest.approx(ref["robustness_mean"], abs=1e-6)
    table = _run("simulate", path, "--n", 12)
    assert table.exit_code == 0 and "simulate: model" in table.stdout


@pytest.mark.parametrize("option, name", [("--save", "t.npy"), ("--plot", "t.png")])
def test_unwritable_output_refused_before_simulating(tmp_path, monkeypatch, option, name):
    import stlsynth.simulate

    def never(*args, **kwargs):
        raise AssertionError("simulated although the output path was bad")

    monkeypatch.setattr(stlsynth.simulate, "simulate", never)
    (tmp_path / name).mkdir()  # a folder where the file should go
    res = _run("simulate", UNI, option, tmp_path / name)
    assert res.exit_code == 2 and "that is a folder" in res.stderr
    if Path("/proc/self").is_dir():  # procfs refuses new files, even for root
        res = _run("simulate", UNI, option, Path("/proc") / name)
        assert res.exit_code == 2, res.output
        assert "does not accept new files" in res.stderr.replace("\n", " ")


def test_upper_case_npy_suffix_saved_as_named(tmp_path):
    res = _run("simulate", UNI, "--n", 3, "--save", tmp_path / "T.NPY")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "T.NPY").is_file() and np.load(tmp_path / "T.NPY").shape == (3, 21, 3)


def test_dynamics_listing_keeps_brackets_and_fits_80_columns():
    res = CliRunner().invoke(app, ["dynamics"], env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    assert "delta in [-0.01, 0.01], default 0" in res.stdout  # was eaten as rich markup
    assert "exact step-1 discretisation" in res.stdout.replace("\n", " ")  # was cut short
    assert "…" not in res.stdout


def test_binary_file_that_is_no_model_is_named_as_neither(tmp_path):
    arr = tmp_path / "traj.npy"
    np.save(arr, np.zeros((2, 21, 3)))
    res = _run("simulate", arr)
    assert res.exit_code == 2  # was: 'Spec file "traj.npy" is not UTF-8 text'
    assert "neither a model file" in res.stderr and "nor a spec file" in res.stderr


def test_seed_beyond_64_bits_is_a_usage_error():
    res = _run("simulate", UNI, "--n", 2, "--seed", 2**70)
    assert res.exit_code == 2 and "from 0 to 2^63 - 1" in res.stderr  # was an internal error
