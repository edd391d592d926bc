"""Built-in dynamics: hand-computed steps, the unicycle's removable singularity, gradcheck."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

from stlsynth.dynamics.quadrotor import Quadrotor
from stlsynth.dynamics.unicycle import Unicycle, stable_sinc

D64 = torch.float64


def _t(*rows):
    return torch.tensor(rows, dtype=D64)


def test_unicycle_step_matches_the_textbook_formula():
    x, y, th, v, w, d = 1.0, 2.0, 0.5, 0.8, 0.3, 0.005
    out = Unicycle().step(_t([x, y, th]), _t([v, w]), {"delta": _t(d)}, 0)
    want = [(1 + d) * x + v / w * (math.sin(th + w) - math.sin(th)),
            (1 + d) * y + v / w * (math.cos(th) - math.cos(th + w)),
            (1 + d) * th + w]
    assert out.tolist()[0] == pytest.approx(want, rel=1e-13, abs=1e-13)


@pytest.mark.parametrize("w", [0.0, 1e-8, -1e-8])
def test_unicycle_straight_line_limit_is_finite_and_exact(w):
    x, y, th, v, d = 1.0, 2.0, 0.7, 0.6, -0.01
    out = Unicycle().step(_t([x, y, th]), _t([v, w]), {"delta": _t(d)}, 3)
    want = [(1 + d) * x + v * math.cos(th), (1 + d) * y + v * math.sin(th), (1 + d) * th + w]
    assert torch.isfinite(out).all()
    assert out.tolist()[0] == pytest.approx(want, abs=1e-8)


@pytest.mark.parametrize("a2", [0.0, 4e-8, 1e-3, 3.0])
def test_unicycle_gradcheck_including_w_zero(a2):
    dyn = Unicycle()
    x = _t([1.0, 2.0, 0.4]).requires_grad_()
    raw = _t([0.3, a2]).requires_grad_()
    delta = _t(0.003).requires_grad_()

    def f(x, raw, delta):
        return dyn.step(x, dyn.bound(raw), {"delta": delta}, 0)

    assert torch.autograd.gradcheck(f, (x, raw, delta))
    grads = torch.autograd.grad(f(x, raw, delta).sum(), (x, raw, delta))
    assert all(torch.isfinite(g).all() for g in grads)


def test_stable_sinc_matches_sin_over_h_and_its_gradient():
    h = torch.linspace(-1.0, 1.0, 2001, dtype=D64).requires_grad_()
    s = stable_sinc(h)
    ref = torch.sinc(h.detach() / math.pi)
    assert torch.allclose(s, ref, rtol=0, atol=1e-15)
    (g,) = torch.autograd.grad(s.sum(), h)
    hd = h.detach()
    ref_g = torch.where(hd.abs() > 0.01, (hd * torch.cos(hd) - torch.sin(hd)) / hd**2,
                        -hd / 3 + hd**3 / 30)
    assert torch.allclose(g, ref_g, rtol=0, atol=1e-10)
    assert stable_sinc(torch.tensor([0.0])).item() == 1.0


def test_unicycle_bounds():
    u = Unicycle().bound(_t([-1e4, -1e4], [0.0, 0.0], [1e4, 1e4]))
    assert u[:, 0].tolist() == pytest.approx([0.0, 0.5, 1.0])
    assert u[:, 1].tolist() == pytest.approx([-0.5, 0.0, 0.5])


def test_quadrotor_step_by_hand():
    g, T, d = 9.81, 0.05, 0.01
    s = [0.1, -0.2, 0.3, 1.0, -2.0, 0.5]
    u1, u2, u3 = 0.05, -0.08, 9.0
    out = Quadrotor().step(_t(s), _t([u1, u2, u3]), {"delta": _t(d)}, 0).tolist()[0]
    acc = [g * math.tan(u1), -g * math.tan(u2), g - u3]
    want = [(1 + d) * s[i] + T * s[i + 3] + T * T / 2 * acc[i] for i in range(3)]
    want += [(1 + d) * s[i + 3] + T * acc[i] for i in range(3)]
    assert out == pytest.approx(want, rel=1e-13, abs=1e-14)


def test_quadrotor_bounds():
    u = Quadrotor().bound(_t([-1e4] * 3, [0.0] * 3, [1e4] * 3))
    assert u[:, 0].tolist() == pytest.approx([-0.1, 0.0, 0.1])
    assert u[:, 1].tolist() == pytest.approx([-0.1, 0.0, 0.1])
    assert u[:, 2].tolist() == pytest.approx([11.81, 9.81, 7.81])


def test_quadrotor_gradcheck():
    dyn = Quadrotor()
    x = torch.randn(3, 6, dtype=D64, generator=torch.Generator().manual_seed(0)).requires_grad_()
    raw = torch.randn(3, 3, dtype=D64, generator=torch.Generator().manual_seed(1)) * 5
    raw.requires_grad_()
    delta = _t(0.0, 0.01, -0.01).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda x, r, d: dyn.step(x, dyn.bound(r), {"delta": d}, 0), (x, raw, delta))


def test_describe_lists_states_controls_params():
    info = Quadrotor.describe()
    assert info["states"] == ["x", "y", "z", "vx", "vy", "vz"]
    assert info["controls"] == ["u1", "u2", "u3"]
    assert info["params"]["delta"]["lo"] == -0.01
    assert info["default_hidden"] == [10]
    assert Unicycle.describe()["default_hidden"] == [5]


def test_builtin_plugins_do_not_import_torch_at_import_time():
    code = ("import sys; import stlsynth.dynamics.registry as r; "
            "r.lookup('unicycle'); r.lookup('quadrotor'); import stlsynth.cli; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
