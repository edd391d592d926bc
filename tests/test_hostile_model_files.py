"""Issue 11, security: loading a model file runs no code the user did not ask for, and a
model file whose parts disagree (edited spec, weights, dynamics field) is named as such."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.dynamics import registry
from stlsynth.errors import ModelFileError, UntrustedCodeError
from stlsynth.modelfile import load_model, record_digest, save_model, spec_digest
from stlsynth.simulate import fresh_controller, simulate
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
PLUGIN_SRC = Path(__file__).with_name("double_integrator.py")
runner = CliRunner()

#: A plugin file that leaves a marker file behind when it is imported.
MARKING_PLUGIN = PLUGIN_SRC.read_text() + """
import pathlib as _pathlib
_pathlib.Path(__file__).with_name("IMPORTED").write_text("code ran")
"""
DI_SPEC = """\
dynamics helper.py:DoubleIntegrator
horizon 10
init p in [-1, -0.5], v = 0
param drag in [0, 0.05]
region goal = 1 - 4*(p - 1)^2
spec F[5,10] in(goal)
"""


@pytest.fixture(autouse=True)
def _fresh_cache():
    registry.lookup.cache_clear()
    yield
    registry.lookup.cache_clear()


def _model_with_file_plugin(tmp_path: Path) -> Path:
    """A model trained on a spec naming ``helper.py:DoubleIntegrator`` beside it."""
    (tmp_path / "helper.py").write_text(MARKING_PLUGIN)
    (tmp_path / "di.stl").write_text(DI_SPEC)
    spec = load_spec(tmp_path / "di.stl")  # the user named this spec: its plugin may run
    ctrl = fresh_controller(registry.make(spec.dynamics, tmp_path), seed=0)
    path = save_model(tmp_path / "m.pt", spec=spec, controller=ctrl, seed=0)
    (tmp_path / "IMPORTED").unlink()
    registry.lookup.cache_clear()
    for name in [m for m in __import__("sys").modules if m.startswith("stlsynth_user_dyn")]:
        del __import__("sys").modules[name]
    return path


def test_model_naming_a_plugin_file_imports_nothing_without_permission(tmp_path):
    path = _model_with_file_plugin(tmp_path)
    with pytest.raises(UntrustedCodeError, match=r'names dynamics "helper.py:DoubleIntegrator"'
                                                 r".*nothing was imported.*dynamics=.*"
                                                 r"trust_plugins=True"):
        load_model(path)
    assert not (tmp_path / "IMPORTED").exists()


def test_model_plugin_file_loads_when_trusted_or_named(tmp_path, monkeypatch):
    path = _model_with_file_plugin(tmp_path)
    m = load_model(path, trust_plugins=True)
    assert m.dynamics.state_names == ("p", "v") and (tmp_path / "IMPORTED").exists()
    (tmp_path / "IMPORTED").unlink()
    other = tmp_path / "elsewhere"
    other.mkdir()
    shutil.copy(PLUGIN_SRC, other / "di.py")
    monkeypatch.chdir(other)
    m = load_model(path, dynamics="di.py:DoubleIntegrator")  # relative to the working dir
    assert m.spec.dynamics == "di.py:DoubleIntegrator" and not (tmp_path / "IMPORTED").exists()
    assert simulate(m, n=4).trajectories.shape == (4, 11, 2)


def _tamper(path: Path, **fields) -> None:
    data = torch.load(path, weights_only=True)
    data.update(fields)
    if "spec_text" in fields:  # a careful attacker recomputes the digests
        data["digest"] = {**data["digest"], "spec": spec_digest(fields["spec_text"])}
    if "record" in (data.get("digest") or {}):
        data["digest"]["record"] = record_digest(data)
    torch.save(data, path)


def test_model_naming_a_module_imports_nothing(tmp_path, capfd):
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    path = save_model(tmp_path / "m.pt", spec=spec,
                      controller=fresh_controller(registry.make("unicycle")))
    text = spec.source.replace("dynamics unicycle", "dynamics this:Foo")
    _tamper(path, spec_text=text, dynamics="this:Foo")
    with pytest.raises(UntrustedCodeError, match='"this:Foo"'):
        load_model(path)
    assert "Zen of Python" not in capfd.readouterr().out  # `import this` prints it
    # the target of a built-in is no foreign code
    _tamper(path, spec_text=spec.source.replace(
        "dynamics unicycle", "dynamics stlsynth.dynamics.unicycle:Unicycle"),
        dynamics="stlsynth.dynamics.unicycle:Unicycle")
    assert load_model(path).dynamics.state_names == ("x", "y", "theta")


def test_cli_names_the_flags_and_runs_with_them(tmp_path):
    path = _model_with_file_plugin(tmp_path)
    for cmd in (["simulate", path, "--n", 3], ["risk", path, "--n", 2000]):
        res = runner.invoke(app, [str(a) for a in cmd])
        assert res.exit_code == 2, res.output
        assert "--dynamics helper.py:DoubleIntegrator" in res.output
        assert "--trust-plugins" in res.output and "Traceback" not in res.output
        assert not (tmp_path / "IMPORTED").exists()
    res = runner.invoke(app, ["simulate", str(path), "--n", "3", "--json", "--trust-plugins"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["n"] == 3
    res = runner.invoke(app, ["risk", str(path), "--n", "2000", "--json", "--trust-plugins",
                              "--workers", "2", "--chunk", "1024", "--beta", "0.9"])
    assert res.exit_code == 0, res.output


def test_edited_spec_text_or_weights_are_named(tmp_path):
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    path = save_model(tmp_path / "m.pt", spec=spec,
                      controller=fresh_controller(registry.make("unicycle")))
    good = path.read_bytes()
    data = torch.load(path, weights_only=True)
    # same parameter layout, another problem: the digest says so
    data["spec_text"] = data["spec_text"].replace("F[1,10] in(E1)", "F[1,9] in(E1)")
    torch.save(data, path)
    with pytest.raises(ModelFileError, match="spec text was changed after training"):
        load_model(path)
    path.write_bytes(good)
    data = torch.load(path, weights_only=True)
    data["controller_state"]["layers.0.bias"] += 1.0
    torch.save(data, path)
    with pytest.raises(ModelFileError, match="weights were changed after training"):
        load_model(path)


@pytest.mark.parametrize("version", [True, 1.0, "1"])
def test_format_version_must_be_the_integer_1(tmp_path, version):
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    path = save_model(tmp_path / "m.pt", spec=spec,
                      controller=fresh_controller(registry.make("unicycle")))
    _tamper(path, format_version=version)
    with pytest.raises(ModelFileError, match="model format version"):
        load_model(path)


def test_dynamics_field_contradicting_the_spec_is_refused(tmp_path):
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    path = save_model(tmp_path / "m.pt", spec=spec,
                      controller=fresh_controller(registry.make("unicycle")))
    _tamper(path, dynamics="quadrotor")
    with pytest.raises(ModelFileError, match="\"dynamics\" field says 'quadrotor' but its spec "
                                             "text declares 'unicycle'"):
        load_model(path)


def test_registry_allow_code_false_accepts_only_installed_plugins(tmp_path):
    assert registry.lookup("unicycle", allow_code=False).state_names == ("x", "y", "theta")
    assert registry.is_installed("stlsynth.dynamics.quadrotor:Quadrotor")
    (tmp_path / "helper.py").write_text(MARKING_PLUGIN)
    for name in ("helper.py:DoubleIntegrator", "this:Foo", "os:path"):
        with pytest.raises(registry.UntrustedPluginError, match="was not imported"):
            registry.make(name, tmp_path, allow_code=False)
    assert not (tmp_path / "IMPORTED").exists()


def test_eval_model_loads_plugin_code_only_when_asked(tmp_path):
    import numpy as np

    path = _model_with_file_plugin(tmp_path)
    np.save(tmp_path / "t.npy", np.zeros((2, 11, 2)))
    args = ["eval", str(tmp_path / "di.stl"), str(tmp_path / "t.npy"), "--model", str(path)]
    (tmp_path / "IMPORTED").unlink(missing_ok=True)
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "--trust-plugins" in res.output
    res = runner.invoke(app, [*args, "--trust-plugins"])
    assert res.exit_code == 2 and "stores no CBF parameters" in res.output  # it was loaded
    res = runner.invoke(app, args[:3] + ["--trust-plugins"])
    assert res.exit_code == 2 and "--trust-plugins does not apply to eval without --model" \
        in res.output


def test_oversized_stored_spec_text_is_refused_before_parsing(tmp_path):
    from stlsynth.checks import MAX_SPEC_BYTES

    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    path = save_model(tmp_path / "m.pt", spec=spec,
                      controller=fresh_controller(registry.make("unicycle")))
    _tamper(path, spec_text=spec.source + "#" * MAX_SPEC_BYTES)
    with pytest.raises(ModelFileError, match="more than the 1,048,576 a spec file may have"):
        load_model(path)
