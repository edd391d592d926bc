"""The controller's per-step feed-forward table (issue 29: long horizons)."""

from __future__ import annotations

import math

import pytest
import torch

from stlsynth.controller import Controller
from stlsynth.errors import UsageError
from stlsynth.spec import spec_from_text
from stlsynth.train.options import LONG_HORIZON, TrainOptions, feedforward_steps


def _pair(L: int = 6):
    """A controller with a table of ``L`` rows and its twin without, same network."""
    g = torch.Generator().manual_seed(3)
    with_ff = Controller(4, 2, (8,), generator=g, feedforward=L, dtype=torch.float64)
    plain = Controller(4, 2, (8,), dtype=torch.float64)
    plain.load_state_dict({k: v for k, v in with_ff.state_dict().items()
                           if k != "feedforward_table"})
    with torch.no_grad():
        with_ff.feedforward_table.copy_(torch.randn(L, 2, generator=g, dtype=torch.float64))
    return with_ff, plain


def test_the_table_adds_its_row_at_each_step_clamped_to_the_last():
    """u = network(x, k) + table[min(k, L-1)], for a scalar step, a step per sample, and
    per-sample (batched) parameters alike."""
    ctrl, plain = _pair(6)
    x = torch.randn(5, 4, dtype=torch.float64)
    table = ctrl.feedforward_table.detach()
    for k in (0, 3, 5, 9):
        torch.testing.assert_close(ctrl(x, k) - plain(x, k), table[min(k, 5)].expand(5, 2))
    ks = torch.tensor([0, 2, 5, 7, 40])
    want = table[ks.clamp(max=5)]
    torch.testing.assert_close(ctrl(x, ks) - plain(x, ks), want)
    batched = ctrl.expanded_params(5)
    torch.testing.assert_close(ctrl(x, ks, batched) - plain(x, ks), want)
    torch.testing.assert_close(ctrl(x, 2, batched) - plain(x, 2), table[2].expand(5, 2))


def test_a_fresh_table_is_zero_and_draws_nothing():
    """Zeros at initialisation, and the network's weights are the ones a controller without
    the table draws from the same generator (so the table changes nothing else)."""
    a = Controller(4, 2, (8,), generator=torch.Generator().manual_seed(1), feedforward=10)
    b = Controller(4, 2, (8,), generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.feedforward_table, torch.zeros(10, 2))
    for k, v in b.state_dict().items():
        assert torch.equal(a.state_dict()[k], v), k


def test_config_names_the_table_only_when_there_is_one():
    """A controller without a table writes the config it always wrote; with one, the config
    rebuilds the same parameter shapes."""
    assert "feedforward" not in Controller(4, 2).config()
    cfg = Controller(4, 2, feedforward=7).config()
    assert cfg["feedforward"] == 7
    assert Controller.param_shapes(cfg)["feedforward_table"] == (7, 2)
    rebuilt = Controller.from_config(cfg)
    assert rebuilt.feedforward == 7 and rebuilt.feedforward_table.shape == (7, 2)


@pytest.mark.parametrize("bad", [-1, 2.5, math.inf, "3", True])
def test_a_bad_table_length_is_refused(bad):
    with pytest.raises(UsageError, match="feedforward"):
        Controller(4, 2, feedforward=bad)


def test_the_table_is_on_above_the_long_horizon_unless_told():
    o = TrainOptions()
    assert feedforward_steps(o, LONG_HORIZON) == 0
    assert feedforward_steps(o, LONG_HORIZON + 1) == LONG_HORIZON + 1
    assert feedforward_steps(TrainOptions(feedforward=True), 20) == 20
    assert feedforward_steps(TrainOptions(feedforward=False), 1000) == 0


def test_a_non_boolean_feedforward_option_is_refused():
    from stlsynth.train.option_checks import check_options

    with pytest.raises(UsageError, match="feedforward"):
        check_options(TrainOptions(feedforward="yes"))


_SHORT = """dynamics double_integrator
horizon 12
init x in [-0.1, 0.1], y in [-0.1, 0.1], vx = 0, vy = 0
formula goal = x >= 2 & x <= 3 & y >= -0.5 & y <= 0.5
spec F[4,12] goal
"""


def test_a_model_with_a_table_trains_saves_reloads_and_exports(tmp_path):
    """--feedforward on a short spec: the model file keeps the table (config and weights),
    a reload acts the same, and the ONNX export matches the torch controller."""
    from stlsynth.modelfile import load_model
    from stlsynth.train import train

    spec = spec_from_text(_SHORT, filename="short.stl")
    out = tmp_path / "m.pt"
    res = train(spec, out=out, rho=0.05, seed=0, iters=20, batch=128, restarts=1,
                val_samples=32, validation_samples=64, certify_samples=0, compile=False,
                warm_start="random", feedforward=True)
    assert res.controller.feedforward == 12
    assert res.controller.feedforward_table.abs().sum() > 0  # trained, not left at zero
    model = load_model(out)
    assert model.controller.config()["feedforward"] == 12
    x = torch.randn(9, 4)
    k = torch.arange(9)
    with torch.no_grad():
        torch.testing.assert_close(model.controller(x, k), res.controller(x, k))
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    from stlsynth.export import DeployedController, export_onnx

    res = export_onnx(out, tmp_path / "m.onnx")
    assert "feed-forward table's row min(k, 11)" in res.metadata["inputs"]
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"))
    names = [i.name for i in sess.get_inputs()]
    got = sess.run(None, {names[0]: x.numpy(), names[1]: k.numpy()})[0]
    with torch.no_grad():
        want = DeployedController(model)(x, k).numpy()
    assert abs(got - want).max() < 1e-5


def test_the_fit_follows_a_long_plan_with_the_table():
    """imitate on a 200-step plan that turns back and forth: the fitted controller with the
    table follows the plan's rollout from the centre in closed loop (the network alone
    cannot store 200 distinct actions; docs/long_horizon.md)."""
    from stlsynth.rollout import rollout
    from stlsynth.train import Problem, make_options
    from stlsynth.train.fit import imitate
    from stlsynth.train.linear_model import invert_bound
    from stlsynth.train.plan import PLAN_SEED_OFFSET, OpenLoop, Plan, centre

    H = 200
    spec = spec_from_text(_SHORT.replace("horizon 12", f"horizon {H}")
                          .replace("F[4,12]", f"F[4,{H}]"), filename="long.stl")
    prob = Problem(spec, make_options(spec, rho=0.05, seed=0, compile=False))
    assert prob.controller.feedforward == H
    t = torch.arange(H, dtype=prob.dtype)
    u = torch.stack([0.27 * torch.cos(0.3 * t), 0.12 * torch.cos(0.2 * t)], -1)  # +-3 in x, y
    raw = invert_bound(prob.dynamics, u)
    theta = imitate(prob, prob._random_flat(1)[0], Plan(raw, 0.0, "test"), steps=400,
                    track_steps=20)
    xc, pc = centre(prob, 1, PLAN_SEED_OFFSET)
    with torch.no_grad():
        ref = rollout(prob.dynamics, OpenLoop(4, raw.unsqueeze(0)), xc, pc, H)
        own = rollout(prob.dynamics, prob.controller, xc, pc, H,
                      controller_params=prob.theta_layout.views(prob.plain(theta)))
    err = (own - ref)[0, :, :2].norm(dim=-1)
    spread = (ref[0, :, :2] - ref[0, :, :2].mean(0)).norm(dim=-1).max()
    # with the table the largest error is 10-25% of the plan's spread (it varies with the
    # thread count's summation order); without it, the whole spread (100%)
    assert float(err.max()) < 0.4 * float(spread), (float(err.max()), float(spread))
