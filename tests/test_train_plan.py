"""The ``plan`` warm start (:mod:`stlsynth.train.plan`): plans are what they claim (their
robustness recomputed independently), distinct, seeded; a fitted controller reproduces its
plan; the multi-start uses them; the options are checked."""

from __future__ import annotations

import pytest
import torch

from stlsynth.errors import UsageError
from stlsynth.rollout import rollout
from stlsynth.semantics.exact import exact_robustness
from stlsynth.spec import spec_from_text
from stlsynth.train import Problem, make_options
from stlsynth.train.fit import imitate
from stlsynth.train.plan import OpenLoop, centre, find_plans

# Two goal boxes to the left and right of the start: either one satisfies, straight up
# satisfies neither (a controller that averages the two pulls fails).
TWO_WAYS = """
dynamics double_integrator
horizon 10
init x in [-0.1, 0.1], y in [-0.1, 0.1], vx = 0, vy = 0
param drag = 0
formula left = x >= -5 & x <= -3 & y >= -1 & y <= 1
formula right = x >= 3 & x <= 5 & y >= -1 & y <= 1
reward -0.01*(vx^2 + vy^2) over [0, 10]
spec F[1,10] (left | right)
"""
FAST = dict(compile=False, batch=100, beta=0.9, val_samples=64, validation_samples=200,
            certify_samples=0, restarts=3, plan_population=32, plan_iters=40)


@pytest.fixture(scope="module")
def prob():
    spec = spec_from_text(TWO_WAYS, filename="two_ways.stl")
    return Problem(spec, make_options(spec, None, rho=0.05, seed=3, **FAST))


def test_plans_are_sorted_distinct_and_their_robustness_is_recomputed(prob):
    plans = prob.plans()
    assert 1 <= len(plans) <= 2  # restarts - 1 candidates
    robs = [pl.rob for pl in plans]
    assert robs == sorted(robs, reverse=True)
    assert robs[0] > 0  # an easy problem: the search finds a satisfying plan
    # The stated robustness is the exact robustness of the plan's rollout from the centre,
    # recomputed here with a fresh monitor.
    x0, p = centre(prob, 1, prob.opts.seed + 4_513)
    rob_fn = exact_robustness(prob.spec)
    for pl in plans:
        with torch.no_grad():
            traj = rollout(prob.dynamics, OpenLoop(4, pl.raw.unsqueeze(0)), x0, p, 10)
        assert float(rob_fn(traj)) == pytest.approx(pl.rob, abs=1e-5)
    if len(plans) == 2:
        assert not torch.equal(plans[0].raw, plans[1].raw)


def test_plans_are_seeded(prob):
    again = Problem(prob.spec, prob.opts).plans()
    assert [pl.rob for pl in again] == [pl.rob for pl in prob.plans()]
    assert all(torch.equal(a.raw, b.raw) for a, b in zip(again, prob.plans(), strict=True))


def test_a_fitted_controller_follows_its_plan(prob):
    plan = prob.plans()[0]
    theta0 = prob._random_flat(1)[0]
    theta = imitate(prob, theta0, plan, steps=400)
    x0, p = centre(prob, 1, 0)
    ctrl_views = prob.theta_layout.views(prob.plain(theta))
    with torch.no_grad():
        traj = rollout(prob.dynamics, prob.controller, x0, p, 10, controller_params=ctrl_views)
        ref = rollout(prob.dynamics, OpenLoop(4, plan.raw.unsqueeze(0)), x0, p, 10)
        before = rollout(prob.dynamics, prob.controller, x0, p, 10,
                         controller_params=prob.theta_layout.views(prob.plain(theta0)))
    err = (traj - ref).abs().max().item()
    assert err < 0.25 * (before - ref).abs().max().item()
    assert float(prob.rob_fn(traj)) > 0  # the closed loop satisfies, as the plan does


def test_the_multi_start_candidates_begin_at_the_plans(prob):
    theta1, _ = prob.initial_flat(1, plan=True)
    assert not torch.equal(theta1, prob._random_flat(1)[0])  # fitted, not the random draw
    assert torch.equal(prob.initial_flat(1)[0], prob._random_flat(1)[0])
    rnd = Problem(prob.spec, make_options(prob.spec, None, rho=0.05, seed=3, **{
        **FAST, "warm_start": "random"}))
    assert torch.equal(rnd.initial_flat(1)[0], rnd._random_flat(1)[0])
    assert rnd._plans is None  # no search without the plan warm start


def test_per_sample_methods_start_at_random():
    spec = spec_from_text(TWO_WAYS)
    assert make_options(spec, None, method="paper").warm_start == "random"
    assert make_options(spec, None).warm_start == "plan"


@pytest.mark.parametrize("bad, text", [
    (dict(warm_start="plans"), 'Did you mean "plan"'),
    (dict(plan_population=0), "plan.population"),
    (dict(plan_iters=1.5), "plan.iters"),
])
def test_bad_plan_options_are_named(bad, text):
    with pytest.raises(UsageError, match=text):
        make_options(spec_from_text(TWO_WAYS), None, **bad)


def test_tighten_raises_the_bound_and_keeps_it_below_the_robustness(prob):
    from stlsynth.train.fit import tighten

    theta, phi = prob._random_flat(1)
    theta = imitate(prob, theta, prob.plans()[0], steps=100, track_steps=0)
    x0, p = prob.draw(200)
    with torch.no_grad():
        before = prob.evaluate(prob.plain(theta), phi, x0, p)
        after = prob.evaluate(prob.plain(theta), tighten(prob, theta, phi, steps=100), x0, p)
    assert after[1].mean() > before[1].mean() + 0.05
    assert (after[1] <= prob.rob_fn(after[2]) + 1e-5).all()  # still a lower bound


@pytest.mark.parametrize("warm, rho, factor", [
    ("plan", 0.05, 0.2),     # the first candidate fails the requirement: explore
    ("plan", -50.0, 1.0),    # it meets it: random starts, no search
    ("random", 0.05, 1.0),
])
def test_a_planned_candidate_trains_at_the_smaller_step(warm, rho, factor):
    from stlsynth.sampling import sample_scenarios
    from stlsynth.train.ascent import Clock, Run, initial_iterate, tail_controls
    from stlsynth.train.explore import _end_candidate, start_candidate
    from stlsynth.train.log import TrainLog
    from stlsynth.train.method import compiled_step
    from stlsynth.train.observer import KeepBest, Observer
    from stlsynth.train.select import SearchState, multistart_record, select

    spec = spec_from_text(TWO_WAYS)
    o = make_options(spec, None, rho=rho, seed=3, **{**FAST, "restarts": 2,
                                                     "restart_iters": 5, "warm_start": warm})
    prob, keep, clock = Problem(spec, o), KeepBest(), Clock()
    clock.set_budget(o)
    val = sample_scenarios(spec, prob.dynamics, 0, o.val_samples, seed=9, dtype=prob.dtype)
    obs = Observer(o, keep, TrainLog(None, {}, append=False), log_every=100, progress=None,
                   progress_every=100, checkpoint=None, checkpoint_every=0,
                   save=lambda path, it: None)
    it = initial_iterate(prob)
    run = Run(prob, compiled_step(prob)[0], val, clock, obs, it)
    try:
        assert tail_controls(o, it, clock)["lr_scale"] == 1.0  # candidate 0: a random start
        clock.iteration = 5
        search = _end_candidate(run, SearchState(), it)
        tr = start_candidate(run, search, 1)  # candidate 1 begins
        tr.t = o.plan_warmup  # past a planned candidate's warm-up
        assert tr.lr_base == factor and tail_controls(o, tr, clock)["lr_scale"] == factor
        tr.t = 0
        assert search.use_plans is (factor != 1.0)
        assert (prob._plans is None) is (factor == 1.0)  # searched only when used
        assert tr.to_dict()["lr_base"] == factor  # checkpointed with the rest of the state
        random = torch.equal(tr.theta, prob._random_flat(1)[0])
        assert random is (factor == 1.0)
        kept = keep.best if keep.best is not None else keep.effort  # a fit is validated
        if factor != 1.0:
            assert kept.iteration == 5 and torch.equal(kept.theta, tr.theta)
        else:
            assert kept is None
        clock.iteration = 10
        search = _end_candidate(run, search, tr)  # candidate 1 ends; the better continues
        cont = select(search)
        rec = multistart_record(prob, search)  # what the model file and JSON say of it
    finally:
        obs.close()
    assert rec["warm_start"] == warm and rec["plans_used"] is (factor != 1.0)
    assert (rec["plan_robustness"] is None) is (factor == 1.0)
    if rec["plan_robustness"]:
        assert rec["plan_robustness"] == [pl.rob for pl in prob.plans()]
        assert rec["plan_sources"] == [pl.source for pl in prob.plans()]
    assert rec["continued"] in (0, 1)
    assert rec["continued_from_plan"] is (factor != 1.0 and rec["continued"] == 1)
    assert cont.lr_base == (factor if rec["continued"] == 1 else 1.0)


def test_options_recorded_before_the_warm_start_reproduce_their_run():
    from stlsynth.evaluate import training_options

    old = {"rho": 0.3, "restarts": 4, "betas": [0.95, 0.95]}  # a file from before the option
    assert training_options(old) == {"rho": 0.3, "restarts": 4, "betas": (0.95, 0.95),
                                     "warm_start": "random", "plan_milp": "off",
                                     "normalize_cap": 0.0, "escalate": False,
                                     "plan_warmup": 0, "plan_first_perf_weight": 0.1,
                                     "early_stop": 0, "extend": 0.0}
    assert training_options({**old, "warm_start": "plan"})["warm_start"] == "plan"
    # a file from before the budget's extension (with the early stop) extends nothing
    assert training_options({**old, "early_stop": 5})["extend"] == 0.0


# Balance an inverted pendulum: the plan "no torque" holds it exactly upright, but replayed
# open loop from any other initial state it falls; only feedback holds it up.
UPRIGHT = """
dynamics pendulum
horizon 30
init theta in [-0.1, 0.1], omega in [-0.1, 0.1]
param mass in [0.95, 1.05]
reward -0.001*omega^2 over [0, 30]
spec G[0,30] abs(theta) < 0.3
"""


def test_the_tracking_expert_holds_an_unstable_plan_and_the_fit_learns_its_feedback():
    from stlsynth.sampling import sample_scenarios
    from stlsynth.train.fit import _lqr_gains, _Tracking

    spec = spec_from_text(UPRIGHT, filename="upright.stl")
    prob = Problem(spec, make_options(spec, None, rho=0.02, seed=1, **FAST))
    H, dyn = spec.horizon, prob.dynamics
    raw = torch.zeros((H, 1), dtype=prob.dtype)
    xc, pc = torch.zeros((1, 2), dtype=prob.dtype), {"mass": torch.ones(1, dtype=prob.dtype)}
    with torch.no_grad():
        ref = rollout(dyn, OpenLoop(2, raw.unsqueeze(0)), xc, pc, H)[0]  # [H+1, 2]
        x0, p = sample_scenarios(spec, dyn, 0, 256, seed=5, dtype=prob.dtype)
        replay = rollout(dyn, OpenLoop(2, raw.unsqueeze(0).expand(256, -1, -1)), x0, p, H)
        scale = torch.tensor([0.1, 0.1], dtype=prob.dtype)
        K = _lqr_gains(dyn, raw, ref, pc, scale)
        tracked = _Tracking(dyn, raw, ref, K).rollout(dyn, x0, p, H)
    assert float((prob.rob_fn(replay) >= 0).float().mean()) < 0.5
    assert float((prob.rob_fn(tracked) >= 0).float().mean()) == 1.0
    assert float(tracked[..., 0].abs().amax()) < 0.15  # held near the plan (upright)
    # The tracking controller's torques stay inside the bound: |u| <= 4.
    u = torch.stack([_Tracking(dyn, raw, ref, K)(tracked[:, k], k) for k in range(H)])
    assert float(u.abs().max()) <= 4.0
    # A plan from the initial set's centre, fitted (DAgger on its tracking controller).
    plan = find_plans(prob, 1, population=64, iters=100)[0]
    assert plan.rob > 0
    theta0, _ = prob.initial_flat(1)
    fit = imitate(prob, theta0, plan)
    with torch.no_grad():
        own = rollout(dyn, prob.controller, x0, p, H,
                      controller_params=prob.theta_layout.views(prob.plain(fit)))
    assert float((prob.rob_fn(own) >= 0).float().mean()) >= 0.95


def test_an_unmet_requirement_says_that_plans_were_tried(prob):
    from stlsynth.train.certify import certify

    p = Problem(prob.spec, make_options(prob.spec, None, **{**FAST, "certify_samples": 300},
                                        rho=1.0, seed=3))
    theta, phi = p.initial_flat(0)
    assert "open-loop plans" not in certify(p, p.plain(theta), phi)["statement"]
    plans = p.plans()
    text = certify(p, p.plain(theta), phi)["statement"]
    assert text.startswith("NOT certified")
    assert f"{len(plans)} from open-loop plans, the best with robustness {plans[0].rob:.4f}" in text
