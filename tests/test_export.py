"""stlsynth export: ONNX and TorchScript controllers against the torch controller."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.errors import UsageError
from stlsynth.export import (
    METADATA_FILE,
    DeployedController,
    export_onnx,
    export_torchscript,
    read_metadata,
)
from stlsynth.modelfile import load_model
from stlsynth.sampling import sample_scenarios

ROOT = Path(__file__).resolve().parents[1]
MODELS = sorted((ROOT / "models").glob("*.pt"))
UNI = ROOT / "models" / "unicycle_rho0.3_paper.pt"
QUAD = ROOT / "models" / "quadrotor_rho0.1_paper.pt"
runner = CliRunner()
pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*:DeprecationWarning")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


def _torch_u(model, x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The model's own controller and bounding layer, in its own (float32) precision."""
    with torch.no_grad():
        xt = torch.from_numpy(x)
        kt = torch.from_numpy(k).expand(x.shape[0]) if k.size == 1 else torch.from_numpy(k)
        return model.dynamics.bound(model.controller(xt, kt)).numpy()


def _random_inputs(model, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    scale = 5.0 if model.spec.dynamics == "unicycle" else 0.1
    x = (rng.standard_normal((n, len(model.spec.states))) * scale).astype(np.float32)
    return x, rng.integers(0, model.spec.horizon, n).astype(np.int64)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    files = {}
    for path in (UNI, QUAD):
        onnx_res = export_onnx(path, out / f"{path.stem}.onnx")
        ts_res = export_torchscript(path, out / f"{path.stem}.ts.pt")
        files[path] = (onnx_res, ts_res)
    return files


@pytest.mark.parametrize("path", [UNI, QUAD], ids=["unicycle", "quadrotor"])
def test_onnx_matches_torch_on_random_states_and_steps(exported, path):
    model = load_model(path)
    res = exported[path][0]
    assert res.max_abs_diff <= 1e-5 and res.checked > 0
    sess = ort.InferenceSession(str(res.path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["x", "k"]
    for n, seed in ((1, 0), (37, 1), (4096, 2)):
        x, k = _random_inputs(model, n, seed)
        u = sess.run(["u"], {"x": x, "k": k})[0]
        assert u.shape == (n, model.dynamics.n_controls) and u.dtype == np.float32
        np.testing.assert_allclose(u, _torch_u(model, x, k), atol=1e-5, rtol=0)
        one = np.array([int(k[0])], dtype=np.int64)  # one step for every row
        np.testing.assert_allclose(sess.run(["u"], {"x": x, "k": one})[0],
                                   _torch_u(model, x, one), atol=1e-5, rtol=0)


@pytest.mark.parametrize("path", [UNI, QUAD], ids=["unicycle", "quadrotor"])
def test_torchscript_matches_torch_on_random_states_and_steps(exported, path):
    model = load_model(path)
    ts = torch.jit.load(str(exported[path][1].path))
    for n, seed in ((1, 3), (513, 4)):
        x, k = _random_inputs(model, n, seed)
        with torch.no_grad():
            u = ts(torch.from_numpy(x), torch.from_numpy(k)).numpy()
            u1 = ts(torch.from_numpy(x), torch.tensor([5])).numpy()
        np.testing.assert_allclose(u, _torch_u(model, x, k), atol=1e-5, rtol=0)
        np.testing.assert_allclose(u1, _torch_u(model, x, np.array([5])), atol=1e-5, rtol=0)


def _closed_loop(model, policy, n: int, seed: int) -> np.ndarray:
    """Trajectories ``[n, H+1, states]`` of ``policy(x [n, s] float32 np, k [1]) -> u``
    (bounded) on the scenarios simulate draws for ``seed``."""
    x, params = sample_scenarios(model.spec, model.dynamics, 0, n, seed=seed)
    xs = [x]
    for k in range(model.spec.horizon):
        u = torch.from_numpy(policy(x.numpy(), np.array([k], dtype=np.int64)))
        x = model.dynamics.step(x, u, params, k)
        xs.append(x)
    return torch.stack(xs, 1).numpy()


@pytest.mark.parametrize("path", [UNI, QUAD], ids=["unicycle", "quadrotor"])
def test_closed_loop_with_the_exported_policies_matches_simulate_save(exported, path, tmp_path):
    saved = tmp_path / "traj.npy"
    res = runner.invoke(app, ["simulate", str(path), "--n", "200", "--seed", "7", "--save",
                              str(saved), "--json"])
    assert res.exit_code == 0, res.output
    ref = np.load(saved)
    model = load_model(path)
    sess = ort.InferenceSession(str(exported[path][0].path), providers=["CPUExecutionProvider"])
    ts = torch.jit.load(str(exported[path][1].path))
    onnx_traj = _closed_loop(model, lambda x, k: sess.run(["u"], {"x": x, "k": k})[0], 200, 7)
    with torch.no_grad():
        ts_traj = _closed_loop(model, lambda x, k: ts(torch.from_numpy(x),
                                                      torch.from_numpy(k)).numpy(), 200, 7)
    assert onnx_traj.shape == ref.shape
    scale = np.abs(ref).max()
    np.testing.assert_allclose(onnx_traj, ref, atol=1e-4 * scale, rtol=0)
    np.testing.assert_allclose(ts_traj, ref, atol=1e-5 * scale, rtol=0)


def test_metadata_names_states_controls_horizon_spec_and_version(exported):
    from stlsynth import __version__

    model = load_model(QUAD)
    for res in exported[QUAD]:
        meta = read_metadata(res.path)
        assert meta == res.metadata
        assert json.loads(meta["states"]) == ["x", "y", "z", "vx", "vy", "vz"]
        assert json.loads(meta["controls"]) == ["u1", "u2", "u3"]
        assert meta["horizon"] == "20" and meta["stlsynth_version"] == __version__
        assert meta["spec"] == model.spec.source and meta["dynamics"] == "quadrotor"
        assert float(meta["time_scale"]) == model.controller.time_scale
        assert meta["method"] == model.options["method"]
    extra = {METADATA_FILE: ""}
    torch.jit.load(str(exported[QUAD][1].path), _extra_files=extra)  # what libtorch reads
    assert json.loads(extra[METADATA_FILE])["controls"] == meta["controls"]


@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_every_shipped_model_exports(path, tmp_path):
    res = runner.invoke(app, ["export", str(path), "--onnx", str(tmp_path / "c.onnx"),
                              "--torchscript", str(tmp_path / "c.pt"), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)["exports"]
    assert [e["format"] for e in out] == ["onnx", "torchscript"]
    assert all(e["max_abs_diff"] <= 1e-5 and e["seconds"] > 0 for e in out)
    assert (tmp_path / "c.onnx").stat().st_size == out[0]["bytes"]


def test_the_float64_model_exports_as_float32_without_changing_it():
    model = load_model(UNI)
    model.controller.double()
    net = DeployedController(model)
    assert next(net.controller.parameters()).dtype == torch.float32
    assert next(model.controller.parameters()).dtype == torch.float64


def _fails(args) -> str:
    res = runner.invoke(app, ["export", *map(str, args)])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    return " ".join(res.output.split())


def test_bad_inputs_exit_2_with_a_clear_message(tmp_path):
    assert "Nothing to export" in _fails([UNI])
    assert "input of this command" in _fails([UNI, "--torchscript", UNI])
    corrupt = tmp_path / "bad.pt"
    corrupt.write_bytes(b"PK\x03\x04garbage")
    assert "corrupt" in _fails([corrupt, "--onnx", tmp_path / "c.onnx"])
    assert "not found" in _fails([tmp_path / "none.pt", "--onnx", tmp_path / "c.onnx"])
    assert "does not exist" in _fails([UNI, "--onnx", tmp_path / "no" / "c.onnx"])
    assert "does not accept new files" in _fails([UNI, "--onnx", "/proc/c.onnx"])
    assert "ending in .onnx" in _fails([UNI, "--onnx", tmp_path / "c.txt"])
    assert "from 13 to 20" in _fails([UNI, "--onnx", tmp_path / "c.onnx", "--opset", "9"])
    assert "would both be written" in _fails([UNI, "--onnx", tmp_path / "c.onnx", "--torchscript",
                                  tmp_path / "c.onnx"])
    assert not list(tmp_path.glob("c.*")) and not list(tmp_path.glob(".c.*"))


def test_a_failed_export_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    import stlsynth.export as ex

    target = tmp_path / "c.onnx"
    target.write_bytes(b"old")
    monkeypatch.setattr(ex, "TOLERANCE", -1.0)  # every check fails
    with pytest.raises(UsageError, match="differs from the torch controller"):
        export_onnx(UNI, target)
    with pytest.raises(UsageError, match="differs from the torch controller"):
        export_torchscript(UNI, tmp_path / "c.pt")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.onnx"]


def test_missing_onnx_names_the_extra(tmp_path):
    code = ("import sys; sys.modules['onnx'] = None; sys.argv = ['stlsynth', 'export', "
            f"{str(UNI)!r}, '--onnx', {str(tmp_path / 'c.onnx')!r}]\n"
            "from stlsynth.cli import main\nmain()")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert res.returncode == 2, res.stderr
    assert "pip install 'stlsynth[onnx]'" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
