"""``stlsynth check`` and ``stlsynth eval`` through the CLI (exit codes, text, JSON)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import stlsynth.cli  # noqa: F401  (registers the commands)
from stlsynth.cli.app import app
from stlsynth.semantics.exact import exact_robustness
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
UNICYCLE = str(ROOT / "specs" / "unicycle.stl")
MONITOR = str(ROOT / "specs" / "monitor_example.stl")
MONITOR_CSV = str(ROOT / "specs" / "monitor_example.csv")
runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, list(args))


# ----------------------------------------------------------------------------- check

def test_check_summary():
    res = run("check", UNICYCLE)
    assert res.exit_code == 0, res.output
    out = res.stdout
    for piece in ("unicycle", "x, y, theta", "20 (the formula looks at steps 0..20)",
                  "(F[1, 10] in(E1) | F[1, 10] in(E2)) & G[1, 20] !in(E3)",
                  "delta ~ U[-0.01, 0.01]",
                  "22 beta weights", "beta1_F", "sum over steps 1..20 of 0.9^k",
                  "theta in [1.25664,", "1.88496]"):
        assert piece in out, piece


def test_check_json():
    res = run("check", str(ROOT / "specs" / "quadrotor.stl"), "--json")
    assert res.exit_code == 0
    data = json.loads(res.stdout)
    assert data["states"] == ["x", "y", "z", "vx", "vy", "vz"]
    assert data["weights"] == "softmax" and data["needed_steps"] == 20
    (init,) = data["init"]
    assert init["text"] == "ball(x, y, z, vx, vy, vz) center [0.025, 0.025, 0, 0, 0, 0] " \
                           "radius 0.0125"
    assert init["kind"] == "ball" and init["radius"] == 0.0125 and init["center"][0] == 0.025
    assert data["n_beta"] == 22 and data["n_cbf_params"] == 23
    assert [e["size"] for e in data["cbf_layout"]] == [1, 2, 10, 10]
    assert data["reward"] == {"expr": "10 * exp(-((x - 0.1)^2 + (y - 0.1)^2 + (z + 0.0375)^2) "
                                      "/ 0.0056)", "discount": 0.9, "start": 1, "end": 20}


def test_check_reports_all_errors_with_exit_2(tmp_path):
    path = tmp_path / "bad.stl"
    path.write_text("signals x\nhorizon 5\nspec F[0,9] in(A) & y > 0\n")
    res = run("check", str(path))
    assert res.exit_code == 2 and res.stdout == ""
    err = res.stderr
    assert f"{path}:3:6: The formula looks at steps up to 9 but the horizon is 5." in err
    assert f"{path}:3:13: Unknown region \"A\". Regions: none." in err
    assert f"{path}:3:21: Unknown name \"y\". States: x; constants: pi, e." in err
    assert "    spec F[0,9] in(A) & y > 0\n" in err and "Traceback" not in res.output


def test_check_syntax_error_and_missing_file(tmp_path):
    path = tmp_path / "syn.stl"
    path.write_text("horizon 5\nspec x >\n")
    res = run("check", str(path))
    assert res.exit_code == 2
    assert f"{path}:2:9: syntax error: unexpected end of file" in res.stderr or \
        f"{path}:2:" in res.stderr
    res = run("check", str(tmp_path / "missing.stl"))
    assert res.exit_code == 2 and "not found" in res.stderr


def test_error_text_keeps_brackets(tmp_path):
    path = tmp_path / "b.stl"
    path.write_text("dynamics unicycle\nhorizon 5\ninit x in [0, 1], y in [0, 1]\nspec x > 0\n")
    res = run("check", str(path))
    assert res.exit_code == 2
    assert 'add "theta in [lo, hi]"' in res.stderr


def test_check_never_imports_torch():
    code = ("import sys\nfrom typer.testing import CliRunner\nimport stlsynth.cli\n"
            "from stlsynth.cli.app import app\n"
            f"r = CliRunner().invoke(app, ['check', {UNICYCLE!r}])\n"
            "assert r.exit_code == 0, r.output\n"
            "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
            "assert not bad, bad[:5]\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# ----------------------------------------------------------------------------- eval

def test_eval_csv_hand_computed():
    res = run("eval", MONITOR, MONITOR_CSV, "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    # a: never close, so the speed margin 30 - 22 decides; b: speed 31 at step 3;
    # c: at step 1 the best disjunct is max(gap - 5, 10 - min(speed at 1..4)) = max(2, 1) = 2
    assert data["robustness"] == [8.0, -1.0, 2.0]
    assert data["satisfied"] == 2 and data["n"] == 3 and data["ids"] == ["a", "b", "c"]
    assert "smooth" not in data


def test_eval_table_and_row_cap(tmp_path):
    spec = load_spec(UNICYCLE)
    g = np.random.default_rng(0)
    traj = g.uniform(0, 9, size=(30, 21, 3))
    np.save(tmp_path / "t.npy", traj)
    res = run("eval", UNICYCLE, str(tmp_path / "t.npy"))
    assert res.exit_code == 0, res.output
    assert "first 20 of 30 shown" in res.stdout
    expected = exact_robustness(spec)(torch.from_numpy(traj)).numpy()
    k = int((expected >= 0).sum())
    assert f"satisfied {k} of 30" in res.stdout
    data = json.loads(run("eval", UNICYCLE, str(tmp_path / "t.npy"), "--json").stdout)
    np.testing.assert_allclose(data["robustness"], expected, rtol=0, atol=1e-12)


def test_eval_smooth_is_a_lower_bound(tmp_path):
    g = np.random.default_rng(1)
    np.save(tmp_path / "t.npy", g.uniform(0, 9, size=(50, 21, 3)))
    data = json.loads(run("eval", UNICYCLE, str(tmp_path / "t.npy"), "--smooth", "--json").stdout)
    rob, smooth = np.array(data["robustness"]), np.array(data["smooth"])
    assert smooth.shape == (50,) and np.all(smooth <= rob + 1e-9)
    res = run("eval", MONITOR, MONITOR_CSV, "--smooth")
    assert res.exit_code == 0 and "smooth" in res.stdout


def test_eval_with_model_parameters(tmp_path):
    from stlsynth.controller import Controller
    from stlsynth.modelfile import save_model
    from stlsynth.semantics.smooth import SmoothCBF

    spec = load_spec(UNICYCLE)
    cbf = SmoothCBF(spec, lam_init=3.0, beta_init=0.5)
    with torch.no_grad():
        cbf.beta0_or.copy_(torch.tensor([1.0, 0.0]))
    model = save_model(tmp_path / "m.pt", spec=spec, controller=Controller(3, 2, (5,)), cbf=cbf)
    traj = np.random.default_rng(2).uniform(0, 9, size=(7, 21, 3))
    np.save(tmp_path / "t.npy", traj)
    res = run("eval", UNICYCLE, str(tmp_path / "t.npy"), "--model", str(model), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    expected = cbf.double()(torch.from_numpy(traj)).detach().numpy()
    np.testing.assert_allclose(data["smooth"], expected, rtol=1e-10, atol=1e-12)
    default = json.loads(run("eval", UNICYCLE, str(tmp_path / "t.npy"), "--smooth",
                             "--json").stdout)["smooth"]
    assert not np.allclose(default, expected)
    other = tmp_path / "other.stl"
    other.write_text(Path(UNICYCLE).read_text().replace("G[1,20]", "G[1,19]"))
    res = run("eval", str(other), str(tmp_path / "t.npy"), "--model", str(model))
    assert res.exit_code == 2 and "was trained for the formula" in res.stderr


@pytest.mark.parametrize("content, message", [
    ("speed,gap\n1,2\n", "at least 11 are needed"),
    ("speed\n1\n", "missing column gap"),
    ("speed,gap,extra\n1,2,3\n", "unknown column 'extra'"),
    ("speed,gap\n" + "nan,1\n" * 11, 'has NaN at step 0, state "speed"'),
])
def test_eval_bad_traces_exit_2(tmp_path, content, message):
    path = tmp_path / "t.csv"
    path.write_text(content)
    res = run("eval", MONITOR, str(path))
    assert res.exit_code == 2 and message in res.stderr, res.stderr
    assert "Traceback" not in res.output


def test_eval_bad_spec_exit_2(tmp_path):
    res = run("eval", str(tmp_path / "nope.stl"), MONITOR_CSV)
    assert res.exit_code == 2 and "not found" in res.stderr
    np.save(tmp_path / "t.npy", np.zeros((2, 21, 2)))
    res = run("eval", UNICYCLE, str(tmp_path / "t.npy"))
    assert res.exit_code == 2 and "2 state columns" in res.stderr


def test_eval_undefined_expression_is_an_error_not_nan(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text("signals x\nhorizon 1\nspec G[0,1] sqrt(x) > 1\n")
    path = tmp_path / "t.npy"
    np.save(path, np.array([[[4.0], [9.0]], [[4.0], [-1.0]]]))
    res = run("eval", str(spec), str(path))
    assert res.exit_code == 2
    assert "The robustness of 1 of 2 traces is NaN (first: trace 1)" in res.stderr


def test_eval_true_spec_is_infinitely_robust(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text("signals x\nhorizon 1\nspec true\n")
    np.save(tmp_path / "t.npy", np.zeros((2, 2, 1)))
    data = json.loads(run("eval", str(spec), str(tmp_path / "t.npy"), "--json").stdout)
    assert data["robustness"] == ["inf", "inf"] and data["satisfied"] == 2


def test_eval_model_of_other_dynamics_names_the_states(tmp_path):
    from stlsynth.controller import Controller
    from stlsynth.modelfile import save_model
    from stlsynth.semantics.smooth import SmoothCBF

    # the message showed two identical formula texts and hid that the states differ
    quad = load_spec(Path(UNICYCLE).parent / "quadrotor.stl")
    model = save_model(tmp_path / "q.pt", spec=quad, controller=Controller(6, 3, (10,)),
                       cbf=SmoothCBF(quad))
    np.save(tmp_path / "t.npy", np.zeros((2, 21, 3)))
    res = run("eval", UNICYCLE, str(tmp_path / "t.npy"), "--model", str(model))
    assert res.exit_code == 2
    assert "trained over the states x, y, z, vx, vy, vz (quadrotor), but this spec has x, y, " \
           "theta" in res.stderr.replace("\n", " ")


def test_eval_caption_is_not_wrapped(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((30, 21, 3)))
    res = CliRunner().invoke(app, ["eval", UNICYCLE, str(tmp_path / "t.npy"), "--rows", "2"],
                             env={"COLUMNS": "100"})
    assert res.exit_code == 0, res.output
    assert "first 2 of 30 shown; --rows N or --json for more" in res.stdout  # was split in two


def test_check_says_a_spec_without_reward_cannot_be_trained(tmp_path):
    # the row said "training can only maximise robustness", but stlsynth train refuses it
    spec = tmp_path / "norew.stl"
    spec.write_text("".join(line for line in Path(UNICYCLE).read_text().splitlines(True)
                            if not line.startswith("reward")))
    res = CliRunner().invoke(app, ["check", str(spec)], env={"COLUMNS": "120"})
    assert res.exit_code == 0, res.output
    assert "none (simulate and risk work; stlsynth train needs one)" in res.stdout
