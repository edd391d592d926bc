"""Rewards over controls (issue 31 item 1): ``reward -(x^2+y^2) - 0.1*(ax^2+ay^2)``."""

from __future__ import annotations

import pytest
import torch

from stlsynth.errors import SpecError, UsageError
from stlsynth.semantics.reward import performance, step_reward
from stlsynth.spec import spec_from_text

HEAD = """dynamics double_integrator
horizon 8
init x in [-1, 1], y in [-1, 1], vx = 0, vy = 0
"""
EFFORT = HEAD + """reward -(x^2 + y^2) - 0.1*(ax^2 + ay^2) discount 0.9
spec F[0, 8] x^2 + y^2 < 1
"""


def _spec(text=EFFORT):
    return spec_from_text(text)


def test_check_accepts_controls_in_the_reward_and_records_them():
    spec = _spec()
    assert spec.reward.controls == ("ax", "ay")
    state_only = _spec(EFFORT.replace(" - 0.1*(ax^2 + ay^2)", ""))
    assert state_only.reward.controls == ()


@pytest.mark.parametrize("line, col", [
    ("spec F[0, 8] ax < 0.1", 14),
    ("region r = ax - 1\nspec F[0, 8] in(r)", 12),
    ("const c = 2*ay\nspec F[0, 8] x < c", 13),
    ("spec F[0, 8] ax", 14),
])
def test_controls_outside_the_reward_are_refused_with_the_reason(line, col):
    with pytest.raises(SpecError) as e:
        _spec(HEAD + line + "\n")
    d = e.value.diagnostics[0]
    assert "is a control of dynamics \"double_integrator\"" in d.message
    assert "only in the reward" in d.message
    assert d.pos.column == col


def test_unknown_name_in_a_reward_lists_the_controls():
    # issue 34: 'Unknown name "ax". Did you mean "x"?' although ax is a control
    with pytest.raises(SpecError) as e:
        _spec(EFFORT.replace("ay^2", "ayy^2"))
    msg = e.value.diagnostics[0].message
    assert 'Unknown name "ayy"' in msg and 'Did you mean "ay"' in msg
    assert "controls: ax, ay;" in msg


def test_a_constant_named_like_a_control_in_the_reward_is_ambiguous():
    with pytest.raises(SpecError, match="both a constant of this spec and a control"):
        _spec("const ax = 1\n" + EFFORT)


def _oracle(traj, U, discount=0.9):
    total = torch.zeros(traj.shape[0], dtype=traj.dtype)
    for k in range(traj.shape[1]):
        u2 = (U[:, k] ** 2).sum(-1) if k < U.shape[1] else 0.0  # none applied at step H
        total += discount ** k * (-(traj[:, k, 0] ** 2 + traj[:, k, 1] ** 2) - 0.1 * u2)
    return total


def test_performance_prices_the_applied_controls():
    spec = _spec()
    gen = torch.Generator().manual_seed(0)
    traj = torch.randn(5, 9, 4, generator=gen, dtype=torch.float64)
    U = torch.randn(5, 8, 2, generator=gen, dtype=torch.float64)
    perf = performance(spec)
    assert perf.needs_controls
    torch.testing.assert_close(perf(traj, U), _oracle(traj, U))
    term = step_reward(spec)
    steps = sum(term(traj[:, k], k, U[:, k] if k < 8 else torch.zeros(5, 2, dtype=U.dtype))
                for k in range(9))
    torch.testing.assert_close(steps, perf(traj, U))


def test_states_alone_cannot_be_priced_by_a_control_reward():
    spec = _spec()
    traj = torch.zeros(2, 9, 4)
    with pytest.raises(UsageError, match=r"names the controls .*\(ax, ay\).*recorded traces"):
        performance(spec)(traj)
    with pytest.raises(UsageError, match=r"Controls must have shape \[2, 8, 2\]"):
        performance(spec)(traj, torch.zeros(2, 9, 2))
    with pytest.raises(UsageError, match="names the controls"):
        step_reward(spec)(traj[:, 0], 0)


def test_rollout_returns_the_applied_controls_and_the_same_states():
    from stlsynth.dynamics.registry import make
    from stlsynth.rollout import rollout
    from stlsynth.simulate import fresh_controller

    dyn = make("double_integrator")
    ctrl = fresh_controller(dyn, (8,), "tanh", 3)
    x0 = torch.rand(6, 4)
    p = {"drag": torch.zeros(6)}
    with torch.no_grad():
        plain = rollout(dyn, ctrl, x0, p, 8)
        traj, U = rollout(dyn, ctrl, x0, p, 8, with_controls=True)
    assert torch.equal(plain, traj) and U.shape == (6, 8, 2)
    for k in range(8):
        assert torch.equal(U[:, k], dyn.bound(ctrl(traj[:, k], k)))
    traj_g, U_g = rollout(dyn, ctrl, x0, p, 8, with_controls=True)  # the gradient path
    assert torch.equal(traj_g.detach(), traj) and torch.equal(U_g.detach(), U)


def test_simulate_and_training_price_the_controls(tmp_path):
    from stlsynth.dynamics.registry import make
    from stlsynth.rollout import rollout
    from stlsynth.simulate import fresh_controller, simulate
    from stlsynth.train import Problem, make_options

    path = tmp_path / "effort.stl"
    path.write_text(EFFORT)
    res = simulate(path, n=20, seed=4)  # a fresh controller seeded with the seed
    spec = res.spec
    dyn = make("double_integrator")
    c = fresh_controller(dyn, tuple(dyn.default_hidden), "tanh", 4)
    with torch.no_grad():
        traj, U = rollout(dyn, c, torch.as_tensor(res.x0), {k: torch.as_tensor(v) for k, v in
                                                            res.params.items()}, 8,
                          with_controls=True)
    want = _oracle(traj.double(), U.double())
    torch.testing.assert_close(torch.as_tensor(res.performance), want, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(want, _oracle(traj.double(), 0 * U.double()))

    prob = Problem(spec, make_options(spec, None, rho=0.1, iters=2, compile=False, batch=100))
    x0, p = prob.draw(16)
    th = prob.theta_layout.flatten(dict(prob.controller.named_parameters())).requires_grad_()
    ph = prob.phi_layout.flatten(dict(prob.cbf.named_parameters()))
    perf, _, traj = prob.evaluate(prob.plain(th), ph, x0, p)
    free = Problem(spec_from_text(EFFORT.replace(" - 0.1*(ax^2 + ay^2)", "")),
                   make_options(spec, None, rho=0.1, iters=2, compile=False, batch=100))
    perf_free = free.perf_fn(traj)
    assert bool((perf < perf_free).all())  # the effort term costs something
    perf.mean().backward()
    assert th.grad is not None and bool(th.grad.abs().sum() > 0)


def test_gym_refuses_a_control_reward_with_the_reason(tmp_path):
    pytest.importorskip("gymnasium")
    from stlsynth.gym import EpisodeBatch

    path = tmp_path / "effort.stl"
    path.write_text(EFFORT)
    with pytest.raises(UsageError, match="does not price controls"):
        EpisodeBatch(path)
