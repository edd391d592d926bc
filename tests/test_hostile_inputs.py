"""Issue 11: hostile inputs get a one-paragraph error and exit 2, never a traceback, a hang,
a destroyed file or a silently wrong number. One regression test per reported example."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stlsynth import checks
from stlsynth.cli import app
from stlsynth.dynamics import registry
from stlsynth.errors import UsageError
from stlsynth.modelfile import save_model
from stlsynth.outputs import atomic_write, check_output_path
from stlsynth.simulate import fresh_controller
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
UNI = ROOT / "specs" / "unicycle.stl"
runner = CliRunner()


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in res.output and res.exception is None or \
        isinstance(res.exception, SystemExit), res.output
    return res


def _model(path: Path) -> Path:
    spec = load_spec(UNI)
    return save_model(path, spec=spec, controller=fresh_controller(registry.make("unicycle")))


# ------------------------------------------------------------------ nothing lost


def test_risk_plot_over_its_own_model_is_refused(tmp_path):
    model = _model(tmp_path / "m.svg")  # a model file may have any name
    before = model.read_bytes()
    res = run("risk", model, "--n", 2000, "--plot", model)
    assert res.exit_code == 2 and "input of this command" in res.stderr
    assert model.read_bytes() == before


def test_simulate_outputs_over_the_target_are_refused_also_through_a_link(tmp_path):
    model = _model(tmp_path / "m.png")
    before = model.read_bytes()
    (tmp_path / "alias.png").symlink_to(model)
    for flag, out in (("--plot", model), ("--plot", tmp_path / "alias.png")):
        res = run("simulate", model, "--n", 3, flag, out)
        assert res.exit_code == 2 and "input of this command" in res.stderr, res.output
    spec = tmp_path / "s.npy"
    spec.write_text(UNI.read_text())  # a spec under a trajectory name
    res = run("simulate", spec, "--n", 3, "--save", spec)
    assert res.exit_code == 2 and "input of this command" in res.stderr
    assert model.read_bytes() == before and spec.read_text() == UNI.read_text()


def test_model_file_never_replaces_its_spec(tmp_path):
    spec_path = tmp_path / "u.stl"
    spec_path.write_text(UNI.read_text())
    spec = load_spec(spec_path)
    with pytest.raises(UsageError, match="input of this command"):
        save_model(spec_path, spec=spec, controller=fresh_controller(registry.make("unicycle")))
    assert spec_path.read_text() == UNI.read_text()


@pytest.mark.parametrize("flag", ["--out", "--checkpoint", "--log"])
def test_train_refuses_its_spec_as_an_output_before_any_work(tmp_path, flag):
    spec_path = tmp_path / ("u.jsonl" if flag == "--log" else "u.stl")
    spec_path.write_text(UNI.read_text())
    before = spec_path.read_bytes()
    res = run("train", spec_path, "--rho", 0.3, "--iters", 1, "--no-compile", flag, spec_path)
    assert res.exit_code == 2, res.output
    assert "input of this command" in res.output
    assert spec_path.read_bytes() == before


def test_failed_trajectory_and_plot_writes_keep_the_old_file(tmp_path, monkeypatch):
    save, plot = tmp_path / "t.npy", tmp_path / "t.png"
    assert run("simulate", UNI, "--n", 4, "--save", save, "--plot", plot).exit_code == 0
    old_save, old_plot = save.read_bytes(), plot.read_bytes()

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", disk_full)
    res = run("simulate", UNI, "--n", 4, "--save", save)
    assert res.exit_code == 2 and "No space left on device" in res.stderr
    from matplotlib.figure import Figure

    monkeypatch.setattr(Figure, "savefig", disk_full)
    res = run("simulate", UNI, "--n", 4, "--plot", plot)
    assert res.exit_code == 2 and "No space left on device" in res.stderr
    assert save.read_bytes() == old_save and plot.read_bytes() == old_plot
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npy", "t.png"]  # no temporaries


def test_atomic_write_failing_midway_keeps_the_old_file(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"good")
    with pytest.raises(RuntimeError), atomic_write(target, "a file") as fh:
        fh.write(b"half")
        raise RuntimeError("interrupted")
    assert target.read_bytes() == b"good" and os.listdir(tmp_path) == ["f.bin"]


def test_devices_are_never_replaced(tmp_path):
    for dev in ("/dev/full", "/dev/null"):
        if not os.path.exists(dev):
            continue
        with pytest.raises(UsageError, match="not a regular file"):
            check_output_path(dev, None, "a model file")
        with pytest.raises(UsageError, match="not a regular file"):
            _model(Path(dev))
        assert stat.S_ISCHR(os.stat(dev).st_mode)


def test_a_symlinked_output_is_written_through(tmp_path):
    real = tmp_path / "data" / "real.npy"
    real.parent.mkdir()
    real.write_bytes(b"old")
    link = tmp_path / "link.npy"
    link.symlink_to(real)
    assert run("simulate", UNI, "--n", 4, "--save", link).exit_code == 0
    assert link.is_symlink() and np.load(real).shape == (4, 21, 3)


# ------------------------------------------------------------------ no hang, no blow-up


def test_doubling_named_formulas_are_refused_with_a_location(tmp_path):
    lines = ["signals x", "horizon 5", "formula f1 = x > 0"]
    lines += [f"formula f{i} = f{i - 1} & f{i - 1}" for i in range(2, 26)]
    spec = tmp_path / "dbl.stl"
    spec.write_text("\n".join([*lines, "spec f25"]) + "\n")
    res = run("check", spec)
    assert res.exit_code == 2
    assert "dbl.stl:18:1: This formula, with the named formulas it uses written out, has " \
           "131,071 operators" in res.stderr


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_endless_inputs_are_refused(tmp_path, device):
    if not os.path.exists(device):
        pytest.skip(f"no {device}")
    assert "not a regular file" in run("check", device).stderr
    assert "not a regular file" in run("eval", UNI, device).stderr
    assert "not a regular file" in run("simulate", device, "--n", 2).stderr
    assert "not a regular file" in run("risk", device, "--n", 2000).stderr
    traces = tmp_path / "t.npy"
    np.save(traces, np.zeros((1, 21, 3)))
    res = run("eval", UNI, traces, "--model", device)
    assert res.exit_code == 2 and "not a regular file" in res.stderr


def test_oversized_spec_file_is_refused(tmp_path):
    spec = tmp_path / "big.stl"
    spec.write_text(UNI.read_text() + "#" * checks.MAX_SPEC_BYTES)
    res = run("check", spec)
    assert res.exit_code == 2 and "more than the 1,048,576 stlsynth reads" in res.stderr


def test_npy_header_claiming_a_huge_shape_is_refused_without_allocating(tmp_path):
    path = tmp_path / "t.npy"
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 21, 3)})
        fh.write(b"\0" * 64)
    res = run("eval", UNI, path)
    assert res.exit_code == 2 and "header claims an array of shape [1000000000000, 21, 3]" \
        in res.stderr


def test_huge_hidden_sizes_in_simulate_are_refused_before_allocating(monkeypatch):
    monkeypatch.setattr(checks, "memory_available", lambda device="cpu": 2 * 2**30)
    res = run("simulate", UNI, "--n", 500, "--hidden", "30000,30000")
    assert res.exit_code == 2, res.output
    assert "hidden sizes [30000, 30000]" in res.stderr and "GiB" in res.stderr


# ------------------------------------------------------------------ no silent nonsense


def test_infinite_robustness_from_finite_traces_is_a_fault(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text("signals x\nhorizon 20\nregion A = 1/(x-x)\nspec G[0,20] in(A)\n")
    traces = tmp_path / "t.npy"
    np.save(traces, np.ones((20, 21, 1)))
    res = run("eval", spec, traces)
    assert res.exit_code == 2
    assert "The robustness of 20 of 20 traces is infinite (first: trace 0)" in res.stderr
    assert "divides by zero" in res.stderr and "log or sqrt" not in res.stderr


def test_nan_reward_in_simulate_is_a_fault(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text(UNI.read_text().replace("reward 10*exp", "reward log(x - 1)*exp"))
    res = run("simulate", spec, "--n", 20)
    assert res.exit_code == 2 and "The performance of" in res.stderr
    assert "is NaN" in res.stderr and "reward" in res.stderr


def test_spec_true_is_infinitely_robust_not_a_fault(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text(UNI.read_text().replace("spec (F[1,10]", "spec true | (F[1,10]"))
    res = run("simulate", spec, "--n", 5, "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["satisfied_fraction"] == 1.0


def test_bool_traces_are_refused(tmp_path):
    traces = tmp_path / "t.npy"
    np.save(traces, np.ones((2, 21, 3), dtype=bool))
    res = run("eval", UNI, traces)
    assert res.exit_code == 2 and "holds booleans" in res.stderr


def test_options_that_do_not_apply_to_a_model_are_refused(tmp_path):
    model = _model(tmp_path / "m.pt")
    res = run("simulate", model, "--hidden", 999, "--activation", "bogus")
    assert res.exit_code == 2
    assert "--hidden and --activation do not apply to a model file" in res.stderr
    res = run("simulate", UNI, "--dynamics", "unicycle")
    assert res.exit_code == 2 and "--dynamics does not apply to a spec file" in res.stderr


def test_nan_time_scale_is_blamed_on_the_model_not_the_plugin(tmp_path):
    import torch

    model = _model(tmp_path / "m.pt")
    data = torch.load(model, weights_only=True)
    data["controller_config"]["time_scale"] = float("nan")
    torch.save(data, model)
    res = run("simulate", model, "--n", 3)
    assert res.exit_code == 2 and "time_scale must be a finite number" in res.stderr
    assert "plugin" not in res.stderr


def test_power_tower_overflow_is_named(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text("signals x\nhorizon 5\nconst c = 2^2^2^2^2^2\nspec G[0,5] x > c\n")
    res = run("check", spec)
    assert res.exit_code == 2 and "This constant expression overflows" in res.stderr
    # Python's raw OverflowError reads "(34, 'Numerical result out of range')"; a bare "34"
    # would also match pytest's numbered temporary directory in the file name
    assert "(34," not in res.stderr and "Numerical result" not in res.stderr


def test_caret_is_aligned_under_tabs(tmp_path):
    spec = tmp_path / "s.stl"
    spec.write_text("signals x\nhorizon 5\n\tspec\tG[0,5] x >> 1\n")
    res = run("check", spec)
    quoted, caret = res.stderr.splitlines()[-2:]
    assert "\t" not in quoted and quoted[caret.index("^")] == ">"
    assert quoted[caret.index("^") - 1] == ">"  # the second > of ">>" is the fault


def test_escape_codes_in_file_names_and_spec_text_are_not_echoed(tmp_path):
    spec = tmp_path / "a\x1b[2Jb.stl"
    spec.write_text("signals x\nhorizon 5\nspec G[0,5] x > 1 \x1b[31mred\u202e\n")
    res = run("check", spec)
    assert res.exit_code == 2
    assert "\x1b" not in res.stderr and "\u202e" not in res.stderr
    assert "a\\x1b[2Jb.stl" in res.stderr and "\\x1b[31mred" in res.stderr
    good = tmp_path / "ok\x1b[1m.stl"
    good.write_text("signals x\nhorizon 5\nspec G[0,5] x > 1\n")
    res = run("check", good)
    assert res.exit_code == 0 and "\x1b[1m" not in res.stdout and "ok\\x1b[1m" in res.stdout


def test_rows_does_not_apply_to_json_output(tmp_path):
    res = run("eval", ROOT / "specs" / "monitor_example.stl",
              ROOT / "specs" / "monitor_example.csv", "--json", "--rows", 3)
    assert res.exit_code == 2 and "--rows does not apply to --json output" in res.stderr
    res = run("eval", ROOT / "specs" / "monitor_example.stl",
              ROOT / "specs" / "monitor_example.csv", "--rows", 1)
    assert res.exit_code == 0 and "first 1 of" in res.stdout
