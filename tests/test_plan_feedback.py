"""The closed-loop plan search (:func:`stlsynth.train.closed_loop.plan_feedback`, issue 29): when
it applies, its LQR gains and equilibria, its plans (a path the fit tracks), and the raw
controls of nearly saturated torques."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stlsynth.dynamics.pendulum import Pendulum
from stlsynth.rollout import rollout
from stlsynth.spec import load_spec, spec_from_text
from stlsynth.train import Problem, make_options
from stlsynth.train.closed_loop import Feedback, Loop, PreBounded, plan_feedback, step_growth
from stlsynth.train.linear_model import control_box, invert_bound, jacobians, lqr_gains
from stlsynth.train.plan import PLAN_SEED_OFFSET, OpenLoop, find_plans

ROOT = Path(__file__).resolve().parents[1]
#: The plan search's seed at the default seed 0 (``find_plans`` asks with its own + 5).
SEED = PLAN_SEED_OFFSET + 5
LONG = ROOT / "benchmarks" / "suite" / "long"

# From 0.2 rad off upright, settle within 20 steps and balance for 40 (the open loop's error
# grows by about 1e5 over the hold; the search from the centre finds nothing).
BALANCE = """
dynamics pendulum
horizon 60
init theta in [0.15, 0.25], omega in [-0.05, 0.05]
param mass in [0.95, 1.05]
spec F[0,20] G[0,40] abs(theta) < 0.05
"""
SWING = """
dynamics pendulum
horizon 60
init theta in [pi - 0.1, pi + 0.1], omega in [-0.1, 0.1]
param mass in [0.95, 1.05]
spec F[0,40] G[0,20] abs(theta) < 0.2
"""
FAST = dict(compile=False, batch=100, val_samples=64, validation_samples=200,
            certify_samples=0, restarts=2)


def _problem(path_or_text, rho: float, **kw) -> Problem:
    spec = (load_spec(path_or_text) if isinstance(path_or_text, Path)
            else spec_from_text(path_or_text, filename="swing.stl"))
    return Problem(spec, make_options(spec, None, rho=rho, seed=0, **{**FAST, **kw}))


def test_the_closed_loop_applies_to_a_long_hold_on_an_unstable_plant_only():
    pend = _problem(LONG / "pendulum_settle_300.stl", 0.02)
    assert step_growth(pend, SEED) == pytest.approx(0.31, abs=0.02)  # near upright, DT = 0.1
    assert plan_feedback(pend, SEED)
    patrol = _problem(LONG / "patrol_200.stl", 0.05)
    assert step_growth(patrol, SEED) == 0.0  # linear growth only
    assert not plan_feedback(patrol, SEED)
    short = _problem(SWING, 0.02)
    assert not plan_feedback(short, SEED)  # 60 steps: at most LONG_HORIZON, nothing changes
    assert plan_feedback(_problem(SWING, 0.02, plan_feedback=True), SEED)
    assert not plan_feedback(_problem(LONG / "pendulum_settle_300.stl", 0.02,
                                      plan_feedback=False), SEED)


def test_the_option_is_checked():
    from stlsynth.errors import UsageError

    with pytest.raises(UsageError, match="plan.feedback"):
        _problem(SWING, 0.02, plan_feedback="yes")


def test_batched_lqr_gains_are_each_rows_own():
    dyn = Pendulum()
    g = torch.Generator().manual_seed(0)
    H = 12
    u = 4 * torch.rand((3, H, 1), generator=g, dtype=torch.float64) - 2
    x0 = torch.tensor([[3.0, 0.1], [0.1, -0.2], [1.0, 0.0]], dtype=torch.float64)
    p = {"mass": torch.tensor([1.0, 0.95, 1.05], dtype=torch.float64)}
    ref = rollout(PreBounded(dyn), _Const(u), x0, p, H)
    scale, half = torch.tensor([1.0, 2.0], dtype=torch.float64), torch.tensor([4.0])
    K = lqr_gains(dyn, u, ref, p, scale, half.double())
    assert K.shape == (3, H, 1, 2)
    for j in range(3):
        Kj = lqr_gains(dyn, u[j:j + 1], ref[j:j + 1], {"mass": p["mass"][j:j + 1]}, scale,
                       half.double())
        torch.testing.assert_close(K[j:j + 1], Kj)
    # The Jacobians are the pendulum's: A = [[1 + DT^2 g cos, DT], [DT g cos, 1 - DT B]].
    A, B = jacobians(dyn, x0, u[:, 0], p, 0)
    c = 0.1 * 9.81 * torch.cos(x0[:, 0])
    torch.testing.assert_close(A[:, 1, 0], c)
    torch.testing.assert_close(A[:, 0, 0], 1 + 0.1 * c)
    torch.testing.assert_close(B[:, 1, 0], 0.1 / p["mass"])


class _Const:
    """Bounded controls ``u [N, H, m]`` whatever the state."""

    def __init__(self, u):
        self.u, self.n_states, self.n_controls = u, 2, 1

    def __call__(self, x, k, params=None):
        return self.u[:, k]


def test_nearly_saturated_torques_have_raw_controls():
    """One L-BFGS over 300 rows stalls where many sit at 99.9% of the bound; the row-wise
    Newton fallback reaches every one."""
    dyn = Pendulum()
    g = torch.Generator().manual_seed(0)
    u = (2 * torch.rand((300, 1), generator=g, dtype=torch.float64) - 1) * 3.996
    u[::7] = 3.996
    raw = invert_bound(dyn, u)
    assert raw is not None
    assert float((dyn.bound(raw) - u).abs().max()) < 1e-5


def test_the_equilibrium_near_upright_is_a_rest():
    prob = _problem(SWING, 0.02, plan_feedback=True)
    U = torch.zeros((2, 60, 1), dtype=prob.dtype)
    loop = Loop(prob, U, {"mass": torch.ones(2, dtype=prob.dtype)})
    x = torch.tensor([[0.05, 0.3], [-0.08, -0.2]], dtype=prob.dtype)
    xe, ue = loop.equilibrium(x, torch.zeros((2, 1), dtype=prob.dtype), 0)
    step = prob.dynamics.step(xe, ue, loop.p, 0)
    assert float((step - xe).abs().max()) < 1e-4  # stays put
    assert float(xe[:, 1].abs().max()) < 1e-3  # at rest, near where it was
    assert float((xe[:, 0] - x[:, 0]).abs().max()) < 0.1


def test_the_closed_loop_search_finds_a_balance_and_its_plan_is_its_path():
    """A balance on the unstable top (forced on at 60 steps, to be quick): the open-loop
    search finds no plan, the closed loop does."""
    prob = _problem(BALANCE, 0.02, plan_feedback=True)
    H, dyn = 60, prob.dynamics
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the search's sums in one order (as train's threads=1)
    try:
        plans = find_plans(prob, 2, population=16, iters=400)
    finally:
        torch.set_num_threads(threads)
    assert plans and plans[0].source == "search_closed_loop"
    best = plans[0]
    assert best.ref.shape == (H + 1, 2) and best.raw.shape == (H, 1)
    assert best.rob > 0  # settled and held on the closed loop's path (0.025 measured)
    assert float(prob.rob_fn(best.ref.unsqueeze(0))[0]) == pytest.approx(best.rob, abs=1e-6)
    # The path follows the plan's controls: each state is the step of the one before.
    nxt = dyn.step(best.ref[:-1], dyn.bound(best.raw),
                   {"mass": torch.ones(H, dtype=prob.dtype)}, 0)
    assert float((nxt - best.ref[1:]).abs().max()) < 1e-3
    open_loop = _problem(BALANCE, 0.02, plan_feedback=False)
    assert find_plans(open_loop, 1, population=16, iters=400)[0].rob < 0
    # The fit tracks that path (an open-loop replay of its controls would fall).
    from stlsynth.sampling import sample_scenarios
    from stlsynth.train.fit import imitate

    theta0, _ = prob.initial_flat(1)
    fit = imitate(prob, theta0, best, steps=2000)
    x0, p = sample_scenarios(prob.spec, dyn, 0, 128, seed=9, dtype=prob.dtype)
    with torch.no_grad():
        own = rollout(dyn, prob.controller, x0, p, H,
                      controller_params=prob.theta_layout.views(prob.plain(fit)))
        replay = rollout(dyn, OpenLoop(2, best.raw.unsqueeze(0).expand(128, -1, -1)), x0, p,
                         H)
    fitted, replayed = prob.rob_fn(own), prob.rob_fn(replay)
    assert float(fitted.median()) > float(replayed.median()) + 0.5  # 15% satisfied; replay 0
    assert float((fitted >= 0).float().mean()) > float((replayed >= 0).float().mean())


def test_the_feedback_controller_clips_inside_the_box_and_tracks():
    dyn = Pendulum()
    lo, hi = control_box(dyn, torch.zeros((1, 1)))
    U = torch.full((1, 3, 1), 10.0)
    ref = torch.zeros((1, 4, 2))
    K = torch.tensor([[[[-50.0, -10.0]]]]).expand(1, 3, 1, 2)
    fb = Feedback(dyn, U, torch.zeros((1, 3, 1)), ref, K, 0.999 * lo, 0.999 * hi)
    u = fb(torch.tensor([[0.5, 0.0]]), 0)
    assert float(u) == pytest.approx(-0.999 * 4.0)  # pushed back hard, clipped in the box
