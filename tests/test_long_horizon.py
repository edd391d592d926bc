"""Long horizons (issue 29): the long suite's specs, the double integrator's time step, a
smoke training at H = 300."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from stlsynth.dynamics.double_integrator import DoubleIntegrator
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
LONG = sorted((ROOT / "benchmarks" / "suite" / "long").glob("*.stl"))
LONG_HELD_OUT = sorted((ROOT / "benchmarks" / "suite" / "heldout" / "long").glob("*.stl"))
D64 = torch.float64


@pytest.mark.parametrize("path", LONG + LONG_HELD_OUT, ids=[p.stem for p in LONG + LONG_HELD_OUT])
def test_every_long_suite_spec_passes_check(path):
    from typer.testing import CliRunner

    import stlsynth.cli  # noqa: F401  (registers the commands)
    from stlsynth.cli.app import app

    res = CliRunner().invoke(app, ["check", str(path)])
    assert res.exit_code == 0 and "OK" in res.output, res.output
    spec = load_spec(path)
    assert spec.dynamics is not None and spec.reward is not None
    assert 200 <= spec.horizon <= 1000 and spec.needed_steps <= spec.horizon


def test_the_long_suite_has_the_kinds_the_issue_asks_for():
    from benchmarks.suite import LONG_HELD_OUT as held_out
    from benchmarks.suite import LONG_PROBLEMS, parse_problems

    assert len(LONG_PROBLEMS) >= 5 and len(held_out) >= 2
    assert {p for p, _, _ in LONG_PROBLEMS.values()} == set(LONG)
    assert {p for p, _, _ in held_out.values()} == set(LONG_HELD_OUT)
    specs = [load_spec(p) for p in LONG]
    assert {"double_integrator", "pendulum", "quadrotor"} <= {s.dynamics for s in specs}
    assert any(s.fixed_params.get("dt", 1.0) < 1.0 for s in specs)  # a fine time step
    assert max(s.horizon for s in specs) == 1000
    assert parse_problems("long") == list(LONG_PROBLEMS)
    assert parse_problems("long,patrol_200") == list(LONG_PROBLEMS)


def test_fine_reach_avoid_is_the_short_one_at_a_finer_step():
    """di_reach_avoid_fine.stl: di_reach_avoid.stl's sets and time span, at dt = 0.05."""
    short = load_spec(ROOT / "benchmarks" / "suite" / "di_reach_avoid.stl")
    fine = load_spec(ROOT / "benchmarks" / "suite" / "long" / "di_reach_avoid_fine.stl")
    dt = fine.fixed_params["dt"]
    assert fine.horizon * dt == pytest.approx(short.horizon)
    assert fine.init == short.init and fine.dynamics == short.dynamics


def test_double_integrator_time_step_by_hand():
    dyn = DoubleIntegrator()
    x = torch.tensor([[1.0, 2.0, 0.5, -0.25]], dtype=D64)
    u = torch.tensor([[0.1, -0.2]], dtype=D64)
    p = {"drag": torch.zeros(1, dtype=D64), "dt": torch.full((1,), 0.1, dtype=D64)}
    assert dyn.step(x, u, p, 0)[0].tolist() == pytest.approx([1.05, 1.975, 0.51, -0.27])
    # dt = 1 (the default every sampled scenario carries) is the old step, bit for bit
    g = torch.Generator().manual_seed(0)
    x, u = torch.randn(64, 4, generator=g), torch.randn(64, 2, generator=g)
    drag = torch.rand(64, generator=g) * 0.05
    old = dyn.step(x, u, {"drag": drag}, 0)
    assert torch.equal(dyn.step(x, u, {"drag": drag, "dt": torch.ones(64)}, 0), old)
    # the fine step converges to the continuous double integrator's motion
    p = {"drag": torch.zeros(1, dtype=D64), "dt": torch.full((1,), 1e-3, dtype=D64)}
    x = torch.zeros(1, 4, dtype=D64)
    for k in range(1000):
        x = dyn.step(x, torch.tensor([[0.5, 0.0]], dtype=D64), p, k)
    assert x[0, 0].item() == pytest.approx(0.25, rel=1e-2) and x[0, 2].item() == pytest.approx(0.5)


def test_double_integrator_gradcheck_in_dt():
    dyn = DoubleIntegrator()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 4, dtype=D64, generator=g).requires_grad_()
    raw = torch.randn(3, 2, dtype=D64, generator=g).requires_grad_()
    dt = (0.05 + torch.rand(3, dtype=D64, generator=g)).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda x, r, d: dyn.step(x, dyn.bound(r), {"drag": torch.zeros(3, dtype=D64), "dt": d},
                                 0), (x, raw, dt))


def test_smoke_training_at_horizon_300():
    """A few iterations on the 300-step pendulum settle: finite and the smooth robustness
    rises above the untrained controller's."""
    from stlsynth.train import train

    spec = load_spec(ROOT / "benchmarks" / "suite" / "long" / "pendulum_settle_300.stl")
    smoke = dict(compile=False, batch=128, val_samples=32, validation_samples=64, val_every=10,
                 restarts=1, certify_samples=0, rho=0.02, seed=0)
    assert spec.horizon == 300
    before = train(spec, iters=1, **smoke).metrics
    after = train(spec, iters=30, **smoke).metrics
    for key in ("E_J", "E_robustness", "E_performance"):
        assert math.isfinite(after[key]), (key, after)
    assert after["E_J"] > before["E_J"], (before["E_J"], after["E_J"])


def _patrol(H: int):
    from benchmarks.horizon_scaling import spec_text
    from stlsynth.spec import spec_from_text

    return spec_from_text(spec_text("patrol", H), filename="patrol.stl")


def test_receding_windows_plan_a_patrol_that_meets_its_margin():
    """plan_receding on a 40-step patrol over a wall in 20-step windows: the whole plan's
    trajectory under the real dynamics meets the formula with the least margin of the
    windows (the exact monitor), and the committed steps chain (u [H, m], x [H+1, n])."""
    import numpy as np

    from stlsynth.dynamics.registry import make as make_dynamics
    from stlsynth.semantics.exact import exact_robustness
    from stlsynth.spec import nnf
    from stlsynth.train import milp
    from stlsynth.train.linear_model import control_box, linear_model

    spec = _patrol(40)
    dyn = make_dynamics("double_integrator")
    p = {"drag": torch.zeros(1), "dt": torch.ones(1)}
    lo, hi = control_box(dyn, torch.zeros(1, 2))
    x0 = torch.tensor([0.5, 0.5, 0.0, 0.0])
    model = linear_model(dyn, x0, p, 40, lo, hi, torch.ones(4),
                              torch.Generator().manual_seed(0))
    box = np.array([-5.0, -4.5, -np.inf, -np.inf])
    res = milp.plan_receding(nnf.resolve(spec), model, x0.double().numpy(),
                             lo.double().numpy(), hi.double().numpy(), box,
                             np.array([10.0, 4.5, np.inf, np.inf]), 20, floor=0.05)
    assert res is not None and res.u.shape == (40, 2) and res.x.shape == (41, 4)
    assert len(res.status) == 3  # windows committing 10, 10, then the last 20 steps
    x = [x0.double().unsqueeze(0)]
    u = torch.as_tensor(res.u)
    pd = {k: v.double() for k, v in p.items()}
    for k in range(40):
        x.append(dyn.step(x[-1], u[k:k + 1], pd, k))
    traj = torch.stack(x, 1)
    assert torch.allclose(traj[0], torch.as_tensor(res.x), atol=1e-6)
    rob = float(exact_robustness(spec)(traj)[0])
    assert res.r > 0 and rob >= res.r - 1e-5, (rob, res.r)


def test_the_window_rule_and_its_option():
    from stlsynth.errors import UsageError
    from stlsynth.train import make_options
    from stlsynth.train.plan import milp_window

    assert milp_window(None, 100) is None and milp_window(None, 150) is None
    assert milp_window(None, 200) == 40 and milp_window(0, 1000) is None
    assert milp_window(30, 200) == 30 and milp_window(300, 200) is None
    spec = _patrol(40)
    for bad in (-1, 2.5, True):
        with pytest.raises(UsageError, match="plan_window"):
            make_options(spec, None, plan_window=bad)


@pytest.mark.parametrize("family", ["reach_avoid", "patrol"])
def test_horizon_scaling_families_are_one_task_at_every_horizon(family):
    """benchmarks/horizon_scaling.py: every horizon's spec checks; the reach-avoid keeps
    its 10 time units (dt = 10 / H), the patrol its 20-step windows over H steps."""
    from benchmarks.horizon_scaling import spec_text
    from stlsynth.spec import spec_from_text

    for H in (50, 100, 200, 500, 1000):
        spec = spec_from_text(spec_text(family, H), filename="h.stl")
        assert spec.horizon == H and spec.needed_steps == H
        dt = spec.fixed_params["dt"]
        assert (H * dt == pytest.approx(10.0)) if family == "reach_avoid" else dt == 1.0
    short = spec_from_text(spec_text("reach_avoid", 10), filename="h.stl")
    suite = load_spec(ROOT / "benchmarks" / "suite" / "di_reach_avoid.stl")
    assert short.init == suite.init and short.fixed_params["dt"] == 1.0


def test_coarsened_intervals_shrink_existential_and_widen_universal_ranges():
    """F[a,b] -> [ceil(a/c), b // c] (its middle where empty), G[a,b] -> [a // c,
    ceil(b/c)]; an until's range as F's, a release's as G's; c = 1 is the node itself."""
    from stlsynth.spec import nnf, spec_from_text

    text = ("dynamics double_integrator\nhorizon 400\n"
            "init x in [0, 0.1], y = 0, vx = 0, vy = 0\n"
            "spec F[15,105] x > 1 & G[3,97] y < 2 & F[12,18] x > 3 & (x > 0 U[25,95] y > 1)\n")
    node = nnf.resolve(spec_from_text(text, "c.stl")).node
    assert nnf.coarsen_intervals(node, 1) is node
    got = [(type(a).__name__, a.a, a.b) for a in nnf.coarsen_intervals(node, 10).args]
    assert ("Eventually", 2, 10) in got       # F[15,105]: steps 20..100
    assert ("Always", 0, 10) in got           # G[3,97]: covered by steps 0..100
    assert ("Eventually", 1, 1) in got        # F[12,18]: no multiple of 10 inside: 15 -> 1
    assert ("Until", 3, 9) in got             # U[25,95]: steps 30..90
    # under G, F is judged from every real step up to c - 1 after a coarse one
    nested = nnf.resolve(spec_from_text(text.replace(
        "spec F[15,105] x > 1 & G[3,97] y < 2 & F[12,18] x > 3 & (x > 0 U[25,95] y > 1)",
        "spec G[0,300] F[0,100] x > 1 & G[0,300] (x > 0 U[0,50] y > 1)"), "n.stl")).node
    g_f, g_u = nnf.coarsen_intervals(nested, 5).args
    assert (g_f.a, g_f.b, g_f.arg.a, g_f.arg.b) == (0, 60, 1, 20)
    assert (g_u.arg.a, g_u.arg.b) == (1, 10)


def test_the_coarse_step_resolves_the_shortest_interval_at_long_horizons_only():
    from stlsynth.spec import nnf
    from stlsynth.train.plan import RESOLVE, coarse_step

    def c(spec):
        return coarse_step(nnf.resolve(spec).node, spec.horizon)

    assert c(_patrol(200)) == 1                      # its 20-step recurrence window
    fine = load_spec(ROOT / "benchmarks" / "suite" / "long" / "patrol_fine_1000.stl")
    assert c(fine) == 100 // RESOLVE == 5            # the same patrol at a 5x finer step
    assert c(_patrol(100)) == 1                      # not above LONG_HORIZON


def test_a_held_control_is_the_plugins_steps_in_turn():
    from stlsynth.dynamics.registry import make as make_dynamics
    from stlsynth.train.linear_model import Held as _Held

    dyn = make_dynamics("double_integrator")
    p = {"drag": torch.full((2,), 0.1), "dt": torch.full((2,), 0.2)}
    x, u = torch.randn(2, 4, dtype=D64), torch.randn(2, 2, dtype=D64)
    want = x
    for k in range(6, 9):
        want = dyn.step(want, u, p, k)
    torch.testing.assert_close(_Held(dyn, 3).step(x, u, p, 2), want)


def test_a_fine_time_step_task_is_planned_at_the_coarse_step():
    """di_reach_avoid_fine (dt 0.05, H 200): the receding windows at the real step find no
    plan (docs/long_horizon.md); at the coarse step (controls held 9 steps: 23 steps) the
    program solves, and the plan meets rho on every real step."""
    from stlsynth.train import Problem, make_options
    from stlsynth.train.plan import milp_plan

    spec = load_spec(ROOT / "benchmarks" / "suite" / "long" / "di_reach_avoid_fine.stl")
    prob = Problem(spec, make_options(spec, rho=0.05, seed=0, compile=False))
    plan = milp_plan(prob)
    assert plan is not None and plan.source == "milp_coarse9"
    assert plan.rob >= 0.05 and plan.raw.shape == (200, 2)
    assert torch.equal(plan.raw[:9], plan.raw[:1].expand(9, 2))  # held for 9 steps


THIN_WALL = """dynamics double_integrator
horizon 60
init x in [-0.05, 0.05], y in [-0.05, 0.05], vx = 0, vy = 0
param drag = 0
param dt = 0.2
formula goal = x >= 4 & x <= 5 & y >= -0.5 & y <= 0.5
formula wall = x >= 2 & x <= 2.2 & y >= -3 & y <= 3
spec F[50,60] goal & G[0,60] !wall
"""


def test_a_coarse_plan_avoids_at_the_real_steps_between_its_own(monkeypatch):
    """A thin wall across the way at dt 0.2, the program at c = 5 (one step per time unit):
    judged at its own steps only, the smoothest plan of the greatest margin jumps the wall
    between two of them (negative on the real steps); with the real steps between them in
    the program (``coarse_model``'s ``Between``) it goes round, and its real-step
    robustness is the program's margin."""
    from stlsynth.spec import spec_from_text
    from stlsynth.train import Problem, make_options
    from stlsynth.train import plan as P

    spec = spec_from_text(THIN_WALL, "thin.stl")
    prob = Problem(spec, make_options(spec, rho=0.05, seed=0, compile=False))
    honest = P._milp(prob, 5, None, None)
    assert honest is not None and honest.rob >= 0.8 * 0.5 - 1e-4   # _KEEP of the goal's 0.5
    orig = P.coarse_model
    monkeypatch.setattr(P, "coarse_model", lambda *a, **k: (orig(*a, **k)[0], None))
    knots_only = P._milp(prob, 5, None, None)
    assert knots_only is not None and knots_only.rob < 0
