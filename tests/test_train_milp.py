"""The mixed-integer planner (:mod:`stlsynth.train.milp`): the linear model is the
dynamics, every plan's margin is met by its trajectory under the real dynamics (checked with
the exact monitor), the margin is the closed-form optimum where one is known, and the warm
start uses the planner as the ``plan_milp`` option says. Also the geometry cap on the
input normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stlsynth.dynamics.registry import make as make_dynamics
from stlsynth.errors import UsageError
from stlsynth.semantics.exact import exact_robustness
from stlsynth.spec import nnf, spec_from_text
from stlsynth.train import Problem, make_options, milp
from stlsynth.train.linear_model import control_box, linear_model

HEAD = """
dynamics double_integrator
horizon {H}
init x in [-0.1, 0.1], y in [-0.1, 0.1], vx = 0, vy = 0
param drag = {drag}
reward -0.01*(vx^2 + vy^2) over [0, {H}]
"""


def di_spec(body: str, H: int = 10, drag: float = 0.0):
    return spec_from_text(HEAD.format(H=H, drag=drag) + body, filename="m.stl")


def solve(spec):
    """The plan of ``spec`` from the origin, and its trajectory under the real dynamics
    ``[1, H+1, 4]`` (float64)."""
    dyn = make_dynamics("double_integrator")
    H = spec.horizon
    p = {"drag": torch.tensor([float(dict(spec.fixed_params).get("drag", 0.0))])}
    lo, hi = control_box(dyn, torch.zeros(1, 2))
    model = linear_model(dyn, torch.zeros(4), p, H, lo, hi, torch.ones(4),
                              torch.Generator().manual_seed(0))
    assert model is not None
    box_lo = np.array([-30.0, -30.0, -np.inf, -np.inf])
    box_hi = -box_lo
    res = milp.plan(nnf.resolve(spec), model, np.zeros(4), lo.double().numpy(),
                    hi.double().numpy(), box_lo, box_hi)
    assert res is not None
    x = [torch.zeros(1, 4, dtype=torch.float64)]
    u = torch.as_tensor(res.u)
    for k in range(H):
        x.append(dyn.step(x[-1], u[k:k + 1], {"drag": p["drag"].double()}, k))
    return res, torch.stack(x, 1)


def test_the_linear_model_is_the_dynamics_and_a_nonlinear_one_is_refused():
    dyn = make_dynamics("double_integrator")
    lo, hi = control_box(dyn, torch.zeros(1, 2))
    p = {"drag": torch.tensor([0.02])}
    model = linear_model(dyn, torch.zeros(4), p, 3, lo, hi, torch.ones(4),
                              torch.Generator().manual_seed(0))
    x = torch.randn(5, 4, dtype=torch.float64)
    u = 0.4 * torch.rand(5, 2, dtype=torch.float64) - 0.2
    want = dyn.step(x, u, {"drag": torch.full((5,), 0.02, dtype=torch.float64)}, 1)
    got = x @ torch.as_tensor(model.A[1]).T + u @ torch.as_tensor(model.B[1]).T
    torch.testing.assert_close(got + torch.as_tensor(model.c[1]), want)
    uni = make_dynamics("unicycle")
    lo, hi = control_box(uni, torch.zeros(1, 2))
    assert linear_model(uni, torch.zeros(3), {"delta": torch.zeros(1)}, 3, lo, hi,
                             torch.ones(3), torch.Generator().manual_seed(0)) is None


def test_nearly_affine_dynamics_get_their_tangent_model():
    """The quadrotor's g tan(u) is not affine, but nearly so within its 0.1 rad tilt: the
    tangent model predicts it to 1e-3 over the box (the unicycle's and the pendulum's
    errors are far larger: none for them, above)."""
    quad = make_dynamics("quadrotor")
    lo, hi = control_box(quad, torch.zeros(1, 3))
    p = {"delta": torch.zeros(1)}
    model = linear_model(quad, torch.zeros(6), p, 4, lo, hi, 0.05 * torch.ones(6),
                              torch.Generator().manual_seed(0))
    assert model is not None
    x = 0.05 * torch.randn(16, 6, dtype=torch.float64)
    u = lo.double() + (hi - lo).double() * torch.rand(16, 3, dtype=torch.float64)
    want = quad.step(x, u, {"delta": torch.zeros(16, dtype=torch.float64)}, 2)
    got = x @ torch.as_tensor(model.A[2]).T + u @ torch.as_tensor(model.B[2]).T
    assert float((got + torch.as_tensor(model.c[2]) - want).abs().max()) < 5e-4
    assert model.B[2][3, 0] == pytest.approx(0.05 * 9.81, rel=1e-3)   # vx+ = vx + T g u1
    pend = make_dynamics("pendulum")
    lo, hi = control_box(pend, torch.zeros(1, 1))
    assert linear_model(pend, torch.tensor([3.0, 0.0]), {"mass": torch.ones(1)}, 3,
                             lo, hi, torch.ones(2), torch.Generator().manual_seed(0)) is None


def test_a_nearly_affine_problem_is_planned():
    """A quadrotor hover that gradient search from random starts misses: the planner
    finds a satisfying plan through the tangent model, scored on the true dynamics."""
    from stlsynth.train.plan import milp_plan

    spec = spec_from_text("""
dynamics quadrotor
horizon 25
init ball(x, y, z, vx, vy, vz) center [0, 0, 0, 0, 0, 0] radius 0.01
param delta in [-0.01, 0.01]
formula target = abs(x - 0.15) <= 0.02 & abs(y + 0.05) <= 0.02 & abs(z - 0.05) <= 0.02
reward -(vx^2 + vy^2 + vz^2) over [1, 25]
spec F[0,15] G[0,10] target & G[0,25] z <= 0.08
""", filename="hover.stl")
    prob = Problem(spec, make_options(spec, None, rho=0.002, seed=0))
    plan = milp_plan(prob)
    assert plan is not None and plan.source == "milp" and plan.rob > 0.002


@pytest.mark.parametrize("body", [
    "spec F[0,10] (x >= 2 & x <= 3 & y >= -0.5 & y <= 0.5)",
    "formula O = x >= 0.5 & x <= 1.5 & y >= -0.5 & y <= 0.5\n"
    "spec F[5,10] (x >= 2 & x <= 3 & abs(y) <= 0.5) & G[0,10] !O",
    "spec (y <= 0.3 U[0,10] x >= 1.5) & F[0,7] G[0,3] abs(y - 1) <= 0.4",
    "spec !(x <= 1 U[0,10] y >= 1) & F[0,10] min(x - 1, 2 - x) >= 0",
    "spec F[0,8] (G[0,2] (x >= 1 & x <= 2) | G[0,2] (y >= 1 & y <= 2))",
])
def test_the_plan_meets_its_margin_under_the_real_dynamics(body):
    spec = di_spec(body)
    res, traj = solve(spec)
    rob = float(exact_robustness(spec)(traj))
    assert res.r > 0                      # each of these is satisfiable
    assert rob >= res.r - 1e-6            # the encoding is sound: its margin is met
    assert res.r >= milp._KEEP * res.r_best - 1e-9
    torch.testing.assert_close(traj[0].double(), torch.as_tensor(res.x))


def test_the_greatest_margin_is_the_closed_form_one():
    # A unit-wide box reachable in time: the best margin is its half width.
    res, _ = solve(di_spec("spec F[0,10] (x >= 2 & x <= 3 & y >= -0.5 & y <= 0.5)"))
    assert res.r_best == pytest.approx(0.5, abs=1e-6)
    # Out of reach in 5 steps: full acceleration (the bound shrunk by _SHRINK) for 5 steps
    # gets x to a (0 + 1 + 2 + 3 + 4), so the best margin is that minus 10.
    a = 0.5 * milp._SHRINK
    res, traj = solve(di_spec("spec F[0,5] (x >= 10 & x <= 11 & y >= -1 & y <= 1)", H=5))
    assert res.r_best == pytest.approx(10 * a - 10, abs=1e-6)
    assert float(exact_robustness(di_spec(
        "spec F[0,5] (x >= 10 & x <= 11 & y >= -1 & y <= 1)", H=5))(traj)) >= res.r - 1e-6


def test_a_nonlinear_predicate_is_not_planned():
    spec = di_spec("spec F[0,10] x^2 + y^2 >= 4")
    dyn = make_dynamics("double_integrator")
    lo, hi = control_box(dyn, torch.zeros(1, 2))
    model = linear_model(dyn, torch.zeros(4), {"drag": torch.zeros(1)}, 10, lo, hi,
                              torch.ones(4), torch.Generator().manual_seed(0))
    assert milp.plan(nnf.resolve(spec), model, np.zeros(4), lo.numpy(), hi.numpy(),
                     np.full(4, -9.0), np.full(4, 9.0)) is None


FAST = dict(compile=False, batch=100, val_samples=64, validation_samples=200,
            certify_samples=0, restarts=3, plan_population=32, plan_iters=40)
TWO_WAYS = """formula left = x >= -5 & x <= -3 & y >= -1 & y <= 1
formula right = x >= 3 & x <= 5 & y >= -1 & y <= 1
spec F[1,10] (left | right)"""


def test_best_lets_the_planner_lead_exactly_when_its_plan_is_more_robust():
    """``best`` (the default) asks the planner even where searched plans reach rho; its plan
    leads (replacing the worst searched one) iff its robustness beats the best searched
    plan's, else the candidates are exactly the searched plans (the training unchanged)."""
    from stlsynth.train.plan import milp_margin_floor, milp_plan

    dodge = """formula goal = x >= 4 & x <= 5 & y >= -0.5 & y <= 0.5
formula obs = x >= 1.5 & x <= 2.5 & y >= -1 & y <= 1
spec F[1,10] goal & G[0,10] !obs"""
    led = []
    for body in (TWO_WAYS, dodge):  # the search wins the first, the planner the second
        spec = di_spec(body)
        prob = Problem(spec, make_options(spec, None, rho=0.05, seed=3, **FAST))
        assert prob.opts.plan_milp == "best"
        searched = Problem(spec, make_options(spec, None, rho=0.05, seed=3, plan_milp="off",
                                              **FAST)).plans()
        planned = milp_plan(prob, milp_margin_floor("best", searched))
        plans = prob.plans()
        led.append(planned is not None and planned.rob > searched[0].rob)
        if led[-1]:
            assert plans[0].source == "milp" and plans[0].rob == planned.rob
            assert [p.rob for p in plans[1:]] == [p.rob for p in searched[:-1]]
        else:
            assert [p.rob for p in plans] == [p.rob for p in searched]
    assert led == [False, True]


def test_the_planner_seeks_only_plans_that_could_lead():
    """Under ``best`` the first solve is floored at the margin from which its kept plan
    beats the best searched one: above the reachable optimum there is no plan, below it the
    plan is as robust as the unfloored one."""
    from stlsynth.train import milp
    from stlsynth.train.plan import Plan, milp_margin_floor, milp_plan

    spec = di_spec(TWO_WAYS)
    prob = Problem(spec, make_options(spec, None, rho=0.05, seed=3, **FAST))
    free = milp_plan(prob)
    assert free is not None and free.rob > 0.79               # r* = 1, kept 0.8 of it
    raw = torch.zeros(1)
    assert milp_margin_floor("best", [Plan(raw, 0.4)]) == pytest.approx(0.4 / milp._KEEP)
    for mode, searched in (("fallback", [Plan(raw, 0.4)]), ("first", [Plan(raw, 0.4)]),
                           ("best", [Plan(raw, -0.3)]), ("best", [])):
        assert milp_margin_floor(mode, searched) is None
    assert milp_plan(prob, r_min=1.2) is None                  # above the optimum
    floored = milp_plan(prob, r_min=0.5)
    assert floored is not None and floored.rob == pytest.approx(free.rob, abs=1e-4)


@pytest.mark.parametrize("mode", ["first", "fallback", "off"])
def test_the_warm_start_asks_the_planner_as_told(mode):
    spec = di_spec(TWO_WAYS)
    prob = Problem(spec, make_options(spec, None, rho=0.05, seed=3, plan_milp=mode, **FAST))
    plans = prob.plans()
    sources = [p.source for p in plans]
    if mode == "first":
        assert sources[0] == "milp" and len(plans) == 2
        # its robustness is the exact one of the inverted controls' rollout: near the margin
        assert plans[0].rob > 0.8 * 1.0 - 1e-3
    else:  # the search reaches rho on this easy problem, so fallback does not ask
        assert "milp" not in sources and plans[0].rob >= 0.05


def test_a_bad_planner_mode_is_named():
    spec = di_spec(TWO_WAYS)
    with pytest.raises(UsageError, match="plan_milp|plan-milp"):
        make_options(spec, None, rho=0.05, plan_milp="always")


def test_the_input_scale_is_capped_by_the_spec_geometry():
    # H = 100 of random accelerations spread x over about +-100; the boxes span 5 and 1.
    spec = spec_from_text(HEAD.format(H=100, drag=0) + """
formula A = x >= 0 & x <= 1 & y >= 0 & y <= 1
formula B = x >= 4 & x <= 5 & y >= 0 & y <= 1
spec G[0,80] F[0,20] A & G[0,80] F[0,20] B""", filename="p.stl")
    prob = Problem(spec, make_options(spec, None, rho=0.05, **FAST))
    scale = prob.in_scale.double()
    assert float(scale[0]) == pytest.approx(2 * 5.1, rel=1e-3)    # x: hull [-0.1, 5] (sampled)
    assert float(scale[1]) == pytest.approx(2 * 1.1, rel=1e-3)    # y: hull [-0.1, 1]
    assert 1.0 < float(scale[2]) < 10.0                          # vx: no geometry, explored
    uncapped = Problem(spec, make_options(spec, None, rho=0.05, normalize_cap=0, **FAST))
    assert float(uncapped.in_scale[0]) > 50.0                    # the explored spread
    torch.testing.assert_close(uncapped.in_scale[2:], prob.in_scale[2:])


@pytest.mark.parametrize("bad", [-1.0, float("nan"), True, "2"])
def test_a_bad_cap_is_named(bad):
    spec = di_spec(TWO_WAYS)
    with pytest.raises(UsageError, match="normalize_cap|normalize-cap"):
        make_options(spec, None, rho=0.05, normalize_cap=bad)


def test_roughness_is_in_half_ranges_of_the_bound():
    from stlsynth.train.fit import roughness

    dyn = make_dynamics("double_integrator")
    assert roughness(dyn, torch.full((10, 2), 0.3)) == 0.0
    flip = torch.tensor([[30.0, -30.0], [-30.0, 30.0]]).repeat(5, 1)  # saturated, alternating
    assert roughness(dyn, flip) == pytest.approx(2.0, abs=1e-6)


def test_highs_messages_on_descriptor_1_do_not_reach_stdout():
    """HiGHS's C++ core writes some messages straight to file descriptor 1 (seen in
    ``train --json`` at 200 steps: "HighsMipSolverData::..." before the JSON): while a
    program is solved, descriptor 1 goes to stderr, and stdout is back afterwards."""
    import subprocess
    import sys

    code = ("import os; from stlsynth.train.milp_encode import _quiet_stdout\n"
            "with _quiet_stdout(): os.write(1, b'solver noise\\n')\n"
            "print('after')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    assert done.stdout == "after\n"
    assert "solver noise" in done.stderr
