"""``substeps K``: the declaration, the refined semantics, intermediate states, between-step
checks (issue 30)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from stlsynth.between import between_steps, warning
from stlsynth.cli import app
from stlsynth.controller import Controller
from stlsynth.dynamics.base import Dynamics, intermediate_states
from stlsynth.dynamics.double_integrator import DoubleIntegrator
from stlsynth.dynamics.pendulum import Pendulum
from stlsynth.dynamics.quadrotor import Quadrotor
from stlsynth.dynamics.unicycle import Unicycle
from stlsynth.errors import SpecError, SpecSyntaxError, UsageError
from stlsynth.rollout import ChunkRunner, rollout
from stlsynth.semantics import sliding
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.layout import cbf_layout
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.semantics.substeps import refine_linear
from stlsynth.spec import (
    ast,
    format_formula,
    format_spec,
    load_spec,
    needed_steps,
    parse_spec,
    spec_from_text,
)
from tests.strategies import SPEC_HEADER, formulas

ROOT = Path(__file__).resolve().parents[1]
REACH_AVOID = (ROOT / "benchmarks" / "suite" / "di_reach_avoid.stl").read_text()


def with_substeps(text: str, line: str) -> str:
    return text.replace("horizon 10\n", f"horizon 10\n{line}\n", 1)


# --------------------------------------------------------------------------- the declaration


def test_substeps_line_is_checked_and_printed_back():
    spec = spec_from_text(with_substeps(REACH_AVOID, "substeps 10"))
    assert spec.substeps == 10 and spec.horizon == 10
    assert spec_from_text(REACH_AVOID).substeps == 1
    tree = parse_spec(with_substeps(REACH_AVOID, "substeps 7"))
    assert "substeps 7\n" in format_spec(tree)
    assert parse_spec(format_spec(tree)) == tree


@pytest.mark.parametrize("line, fault", [
    ("substeps 0", "at least 1"),
    ("substeps 101", "at most 100"),
    ("substeps 3\nsubsteps 4", 'Duplicate "substeps"'),
])
def test_bad_substeps_lines_are_named(line, fault):
    with pytest.raises(SpecError) as info:
        spec_from_text(with_substeps(REACH_AVOID, line))
    assert fault in str(info.value)


def test_substeps_must_be_a_whole_number():
    with pytest.raises(SpecSyntaxError, match="whole number"):
        spec_from_text(with_substeps(REACH_AVOID, "substeps 2.5"))


# --------------------------------------------------------------------------- the semantics


SETTINGS = settings(max_examples=120, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _scaled_ast(f, K: int):
    """The formula with every interval bound multiplied by K, written on the AST (a second
    implementation, independent of the semantics' own scaling of the normal form)."""
    if isinstance(f, ast.Eventually | ast.Always):
        return dataclasses.replace(f, a=f.a * K, b=f.b * K, arg=_scaled_ast(f.arg, K))
    if isinstance(f, ast.Until):
        return dataclasses.replace(f, a=f.a * K, b=f.b * K, left=_scaled_ast(f.left, K),
                                   right=_scaled_ast(f.right, K))
    if isinstance(f, ast.Not):
        return dataclasses.replace(f, arg=_scaled_ast(f.arg, K))
    if isinstance(f, ast.And | ast.Or):
        return dataclasses.replace(f, args=tuple(_scaled_ast(a, K) for a in f.args))
    if isinstance(f, ast.Implies):
        return dataclasses.replace(f, left=_scaled_ast(f.left, K), right=_scaled_ast(f.right, K))
    return f


def _spec(f, horizon: int, substeps: int | None = None):
    head = SPEC_HEADER.format(horizon=max(horizon, 1))
    if substeps is not None:
        head += f"substeps {substeps}\n"
    return spec_from_text(head + f"spec {format_formula(f)}\n")


def _fine(draw, rows: int, n: int = 3) -> torch.Tensor:
    vals = draw(st.lists(st.floats(-3, 3, allow_nan=False), min_size=n * rows * 2,
                         max_size=n * rows * 2))
    return torch.tensor(vals, dtype=torch.float64).reshape(n, rows, 2)


@SETTINGS
@given(f=formulas(max_leaves=5, with_bool=True), K=st.integers(1, 4), extra=st.integers(0, 1),
       data=st.data())
def test_exact_with_substeps_is_plain_robustness_of_the_refined_trace(f, K, extra, data):
    """Exact robustness with ``substeps K`` on a refined trajectory equals the plain
    semantics of the formula with its intervals scaled by K (written out), on the same
    trajectory."""
    H = max(needed_steps(f, K), 1) + extra
    spec_k, plain = _spec(f, H, K), _spec(_scaled_ast(f, K), H * K)
    fine = _fine(data.draw, H * K + 1)
    got = exact_robustness(spec_k)(fine)
    want = exact_robustness(plain)(fine)
    assert torch.equal(got, want), (got, want)


@SETTINGS
@given(f=formulas(max_leaves=5, with_bool=True), K=st.integers(2, 4),
       form=st.sampled_from(["squared", "boltzmann"]), per_op=st.booleans())
def test_smooth_layout_with_substeps_weighs_steps_and_a_release_rows(f, K, form, per_op):
    """With ``substeps K`` the smooth CBF's ``F`` / ``U`` weigh steps (the plain formula's
    ``b-a+1`` weights), a release the refined rows (``bK+1``); the reported layout is the
    module's."""
    H = max(needed_steps(f, K), 1)
    spec_k, plain = _spec(f, H, K), _spec(f, H)
    got = [r[:2] for r in cbf_layout(spec_k, weights=form, per_operator_lambda=per_op)]
    cbf = SmoothCBF(spec_k, weights=form, per_operator_lambda=per_op)
    assert got == [(n, p.numel()) for n, p in cbf.named_parameters()]
    want = [r[:2] for r in cbf_layout(plain, weights=form, per_operator_lambda=per_op)]
    for (name, size), (pname, psize) in zip(got, want, strict=True):
        assert name == pname
        assert size == (psize - 1) * K + 1 if name.endswith("_R") else size == psize


@SETTINGS
@given(f=formulas(max_leaves=5, with_bool=True), K=st.integers(2, 4),
       form=st.sampled_from(["squared", "softmax", "boltzmann", "lse"]), data=st.data())
def test_smooth_with_substeps_never_exceeds_exact(f, K, form, data):
    """Smooth <= exact with ``substeps K`` (existential choices at step rows, universal
    reductions by cells, a release on the rows) for every trajectory and every value of the
    CBF parameters (drawn at random, one lambda or one per operator), also when the
    trajectory is longer than the formula needs (operators evaluated at several rows)."""
    H = max(needed_steps(f, K), 1) + data.draw(st.integers(0, 1))
    spec_k = _spec(f, H, K)
    cbf = SmoothCBF(spec_k, weights=form, lam_init=data.draw(st.floats(-3, 3)),
                    per_operator_lambda=data.draw(st.booleans())).double()
    gen = torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1)))
    scale = data.draw(st.sampled_from([0.0, 1.0, 4.0]))
    with torch.no_grad():
        for p in cbf.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * scale)
    fine = _fine(data.draw, H * K + 1)
    smooth, exact = cbf(fine), exact_robustness(spec_k)(fine)
    assert not torch.isnan(smooth).any()
    assert (smooth <= exact + 1e-9 * (1 + exact.abs().nan_to_num(posinf=0.0))).all()


def test_refine_linear_is_the_straight_line_between_steps():
    traj = torch.tensor([[[0.0, 0.0], [1.0, 2.0], [3.0, 2.0]]], dtype=torch.float64)
    fine = refine_linear(traj, 4)
    assert fine.shape == (1, 9, 2)
    assert torch.equal(fine[:, ::4], traj)
    assert torch.allclose(fine[0, 1], torch.tensor([0.25, 0.5], dtype=torch.float64))
    assert torch.allclose(fine[0, 6], torch.tensor([2.0, 2.0], dtype=torch.float64))
    assert refine_linear(traj, 1) is traj


# The double integrator's reach-avoid, two steps that jump over the obstacle's corner.
_JUMP = torch.tensor([[0.2, 0.2], [2.2, 2.2], [4.7, 4.7], [6.2, 7.0]]
                     + [[7.0, 7.0]] * 7, dtype=torch.float64)


def _jump_traj():
    return torch.cat([_JUMP, torch.zeros(11, 2, dtype=torch.float64)], 1)[None]


def test_g_is_strict_between_the_steps_and_the_interval_ends_at_its_last_step():
    plain = spec_from_text(REACH_AVOID)
    fine_spec = spec_from_text(with_substeps(REACH_AVOID, "substeps 10"))
    traj = _jump_traj()
    assert float(exact_robustness(plain)(traj)) > 0          # no step is inside
    assert float(exact_robustness(fine_spec)(refine_linear(traj, 10))) < 0   # the path is
    # G[0,1] looks at the path from step 0 to step 1 only: the crossing is in step 1 -> 2
    early = REACH_AVOID.replace("G[0,10] !obstacle", "G[0,1] !obstacle")
    s1 = spec_from_text(with_substeps(early, "substeps 10"))
    assert float(exact_robustness(s1)(refine_linear(traj, 10))) > 0
    s2 = spec_from_text(with_substeps(early.replace("G[0,1]", "G[0,2]"), "substeps 10"))
    assert float(exact_robustness(s2)(refine_linear(traj, 10))) < 0


def test_f_counts_an_intermediate_state_as_a_visit():
    text = SPEC_HEADER.format(horizon=2) + "substeps 4\nspec F[0,2] x >= 1.5\n"
    spec = spec_from_text(text)
    traj = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    assert float(exact_robustness(spec)(refine_linear(traj, 4))) == 0.5
    # F[0,0] is step 0 only; F[1,1] is step 1 only (the states between are not in it)
    one = spec_from_text(text.replace("F[0,2]", "F[1,1]"))
    assert float(exact_robustness(one)(refine_linear(traj, 4))) == 0.5
    none = spec_from_text(text.replace("F[0,2]", "F[2,2]"))
    assert float(exact_robustness(none)(refine_linear(traj, 4))) == -1.5


def test_an_until_left_operand_may_need_one_more_step_with_substeps():
    """``(G[0,1] x > 0) U[0,2] y > 0`` judges its left operand up to the state just before
    step 2, whose ``G[0,1]`` reaches the path to step 3: the checker asks for horizon 3."""
    text = SPEC_HEADER.format(horizon=2) + "spec (G[0,1] x > 0) U[0,2] y > 0\n"
    assert spec_from_text(text).needed_steps == 2
    with pytest.raises(SpecError, match="up to 3"):
        spec_from_text(text.replace("horizon 2\n", "horizon 2\nsubsteps 4\n"))
    assert spec_from_text(text.replace("horizon 2\n", "horizon 3\nsubsteps 4\n")
                          ).needed_steps == 3


# --------------------------------------------------------------------------- intermediate states


D64 = torch.float64
PLUGINS = [DoubleIntegrator, Unicycle, Quadrotor, Pendulum]


def _inputs(dyn, n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((n, dyn.n_states), generator=g, dtype=D64)
    u = dyn.bound(2 * torch.randn((n, dyn.n_controls), generator=g, dtype=D64))
    p = {k: torch.full((n,), info.lo, dtype=D64) for k, info in dyn.params.items()}
    return x, u, p


@pytest.mark.parametrize("cls", PLUGINS)
def test_substates_lie_between_the_steps_and_agree_across_counts(cls):
    dyn = cls()
    x, u, p = _inputs(dyn)
    nxt = dyn.step(x, u, p, 0)
    fine = intermediate_states(dyn, x, u, p, 0, 8, nxt)
    assert len(fine) == 7 and all(s.shape == x.shape and s.dtype == D64 for s in fine)
    path = [x, *fine, nxt]
    jumps = torch.stack([(b - a).abs().amax() for a, b in zip(path, path[1:], strict=False)])
    assert float(jumps.amax()) <= 0.5 * float((nxt - x).abs().amax()) + 1e-12  # no jump
    if cls is not Pendulum:   # exact plants: the state at 1/2 does not depend on K
        half = intermediate_states(dyn, x, u, p, 0, 2, nxt)[0]
        assert torch.allclose(fine[3], half, rtol=1e-12, atol=1e-12)


def _integrate(f, x, t, n=20000):
    """Classic RK4 of ``x' = f(x)`` over time ``t``."""
    h = t / n
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_unicycle_and_quadrotor_substates_are_the_continuous_model():
    uni = Unicycle()
    x, u, p = _inputs(uni, 3)
    p = {"delta": torch.zeros(3, dtype=D64)}
    v, w = u.unbind(1)
    want = _integrate(lambda s: torch.stack([v * torch.cos(s[:, 2]), v * torch.sin(s[:, 2]), w],
                                            1), x, 0.3, 3000)
    got = uni.substates(x, u, p, 0, 10)[2]
    assert torch.allclose(got, want, atol=1e-9)
    quad = Quadrotor()
    x, u, p = _inputs(quad, 3)
    p = {"delta": torch.zeros(3, dtype=D64)}
    acc = torch.stack([9.81 * torch.tan(u[:, 0]), -9.81 * torch.tan(u[:, 1]), 9.81 - u[:, 2]], 1)
    want = _integrate(lambda s: torch.cat([s[:, 3:], acc], 1), x, 0.05 * 0.7, 1000)
    assert torch.allclose(quad.substates(x, u, p, 0, 10)[6], want, atol=1e-9)


class _NoSubstates(Dynamics):
    """A plugin without the optional method (the double integrator's step)."""

    name = "plain_di"
    state_names = DoubleIntegrator.state_names
    control_names = DoubleIntegrator.control_names
    params = DoubleIntegrator.params
    bound = DoubleIntegrator.bound
    step = DoubleIntegrator.step


@pytest.mark.parametrize("grad", [False, True])
@pytest.mark.parametrize("cls", [Unicycle, _NoSubstates])
def test_rollout_with_substeps_keeps_the_steps_bitwise(cls, grad):
    dyn = cls()
    c = Controller(dyn.n_states, dyn.n_controls, (8,), generator=torch.Generator().manual_seed(1))
    x0 = torch.randn((6, dyn.n_states), generator=torch.Generator().manual_seed(2))
    p = {k: torch.zeros(6) for k in dyn.params}
    with torch.set_grad_enabled(grad):
        plain = rollout(dyn, c, x0, p, 7)
        fine = rollout(dyn, c, x0, p, 7, substeps=5)
    assert fine.shape == (6, 36, dyn.n_states)
    assert torch.equal(fine[:, ::5], plain)
    if cls is _NoSubstates:   # no plugin method: straight lines
        assert torch.allclose(fine, refine_linear(plain, 5), atol=1e-6)


def test_chunk_runner_scores_the_refined_path_and_keeps_the_steps():
    spec = spec_from_text(with_substeps(REACH_AVOID, "substeps 4"))
    plain_spec = spec_from_text(REACH_AVOID)
    dyn = DoubleIntegrator()
    c = Controller(4, 2, (16,), generator=torch.Generator().manual_seed(0))
    run = ChunkRunner(spec, dyn, c, seed=3, scores={"robustness": exact_robustness(spec)})
    ch = run.chunk(0, 50)
    plain = ChunkRunner(plain_spec, dyn, c, seed=3).chunk(0, 50)
    assert torch.equal(ch.traj, plain.traj) and ch.fine.shape == (50, 41, 4)
    assert torch.equal(ch.scores["robustness"], exact_robustness(spec)(ch.fine))
    assert plain.fine is None


def test_a_plugin_whose_substates_have_the_wrong_shape_is_named():
    class Bad(DoubleIntegrator):
        name = "bad_di"

        def substates(self, x, u, p, k, K):
            return [x[:, :2]] * (K - 1)

    spec = spec_from_text(with_substeps(REACH_AVOID, "substeps 3"))
    c = Controller(4, 2, (16,), generator=torch.Generator().manual_seed(0))
    with pytest.raises(UsageError, match="substates"):
        ChunkRunner(spec, Bad(), c)


# --------------------------------------------------------------------------- the warning


# An untrained double-integrator controller drifts down through y = -1 between two steps,
# and few steps land in the thin band: satisfied at the steps, violated on the path.
WALL = """\
dynamics double_integrator
horizon 10
init x in [0.1, 0.3], y in [0.1, 0.3], vx = 0, vy = 0
param drag = 0
formula wall = y >= -1.1 & y <= -1
spec G[0,10] !wall
"""


def test_between_steps_counts_paths_that_cross_an_avoided_box_between_steps():
    traj = _jump_traj()
    plain = spec_from_text(REACH_AVOID)
    info = between_steps(plain, torch.cat([traj, traj.flip(-1) * 0 + traj[:, :1]]))
    assert info["checked"] == 2 and info["violating_between_steps"] == 1
    assert "substeps 10" in warning(info)
    assert warning({**info, "violating_between_steps": 0}) is None
    assert between_steps(spec_from_text(with_substeps(REACH_AVOID, "substeps 5")), traj) is None


def test_simulate_warns_and_reports_the_count_without_the_declaration(tmp_path):
    (tmp_path / "wall.stl").write_text(WALL)
    res = CliRunner().invoke(app, ["simulate", str(tmp_path / "wall.stl"), "--n", "30",
                                   "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    satisfied_at_steps = round(s["satisfied_fraction"] * 30)
    assert satisfied_at_steps >= 20   # few steps land in the band
    assert s["between_steps"]["violating_between_steps"] == satisfied_at_steps  # all cross it
    assert "substeps 10" in res.stderr
    (tmp_path / "wall10.stl").write_text(WALL.replace("horizon 10\n", "horizon 10\nsubsteps 10\n"))
    res = CliRunner().invoke(app, ["simulate", str(tmp_path / "wall10.stl"), "--n", "30",
                                   "--json"])
    s = json.loads(res.stdout)
    assert s["satisfied_fraction"] == 0.0 and "between_steps" not in s
    assert s["substeps"]["count"] == 10 and "substates()" in s["substeps"]["path"]
    assert "warning" not in res.stderr


# --------------------------------------------------------------------------- pictures


def test_pictures_draw_the_judged_path_and_say_which_lines_they_are(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.collections import LineCollection

    from stlsynth.plots.trajectories import trajectory_figure
    from stlsynth.simulate import simulate

    def drawn(text):
        (tmp_path / "s.stl").write_text(text)
        res = simulate(tmp_path / "s.stl", n=8, seed=1)
        fig = trajectory_figure(res)
        lines = [c for ax in fig.axes for c in ax.collections if isinstance(c, LineCollection)]
        labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
        return res, lines[0].get_segments()[0], labels

    res, seg, labels = drawn(WALL)
    assert res.paths is None and seg.shape[0] == 11
    assert any("not judged" in t for t in labels)
    res, seg, labels = drawn(WALL.replace("horizon 10\n", "horizon 10\nsubsteps 5\n"))
    assert res.paths.shape == (8, 51, 4) and seg.shape[0] == 51
    assert np.allclose(res.paths[:, ::5], res.trajectories)
    assert any("judged path" in t and "substeps 5" in t for t in labels)


def test_after_training_checks_fresh_scenarios_of_the_controller():
    from stlsynth.between import after_training

    spec = spec_from_text(WALL)
    c = Controller(4, 2, (16,), generator=torch.Generator().manual_seed(0))
    info = after_training(spec, c, n=40)
    assert info["checked"] == 40 and info["violating_between_steps"] >= 20
    assert after_training(spec_from_text(WALL.replace("horizon 10\n", "horizon 10\nsubsteps 4\n")),
                          c) is None


def test_eval_of_recorded_steps_judges_straight_lines_with_substeps(tmp_path):
    """The double integrator's intermediate states are the straight line, so ``eval`` of the
    saved steps gives ``simulate``'s robustness."""
    from stlsynth.evaluate import evaluate
    from stlsynth.simulate import simulate

    (tmp_path / "s.stl").write_text(WALL.replace("horizon 10\n", "horizon 10\nsubsteps 6\n"))
    res = simulate(tmp_path / "s.stl", n=20, seed=2)
    ev = evaluate(res.spec, res.trajectories)
    assert np.allclose(ev.robustness, res.robustness, atol=1e-5)
    plain = evaluate(spec_from_text(WALL), res.trajectories)
    assert (plain.robustness >= ev.robustness - 1e-6).all()   # G judged at more states


def test_the_gym_batch_judges_the_refined_path():
    pytest.importorskip("gymnasium")
    from stlsynth.gym import EpisodeBatch

    spec = spec_from_text(with_substeps(REACH_AVOID, "substeps 5"))
    env = EpisodeBatch(spec, dtype=torch.float64)
    env.reset(6, seed=4)
    g = torch.Generator().manual_seed(5)
    while not env.done:
        env.step(torch.randn((6, 2), generator=g, dtype=torch.float64))
    want = exact_robustness(spec)(refine_linear(env.traj, 5))   # the plugin's line is straight
    assert torch.allclose(env.robustness(), want, atol=1e-9)


def test_the_suite_variants_are_their_problems_with_substeps_10():
    from benchmarks.suite import PROBLEMS, SUBSTEPS

    assert set(SUBSTEPS) == {f"{n}_substeps" for n in ("di_reach_avoid", "door_puzzle",
                                                      "stepping_stones", "multitarget")}
    for name, (path, rho, _) in SUBSTEPS.items():
        plain_path, plain_rho, _ = PROBLEMS[name.removesuffix("_substeps")]
        variant, plain = load_spec(path), load_spec(plain_path)
        assert variant.substeps == 10 and plain.substeps == 1 and rho == plain_rho
        assert variant.formula == plain.formula and variant.horizon == plain.horizon
        assert variant.init == plain.init and variant.reward == plain.reward



@pytest.mark.parametrize("text, plain", [("x > 0 U[2,3] true", "G[0,3] x > 0"),
                                         ("!(x > 0 U[2,3] true)", "!G[0,3] x > 0")])
def test_a_folded_until_prefix_covers_the_path_up_to_its_step(text, plain):
    """``l U[a,b] true`` folds to ``G[0,a-1] l`` (its negation to a release's prefix, an
    ``F``); with ``substeps 2`` the left side is still judged up to the state just before
    step a (refined index 2a - 1 = 3), as the until scaled by K is (a Hypothesis
    counterexample: only refined indices 0..2 were judged)."""
    fine = torch.ones((1, 7, 2), dtype=torch.float64)
    fine[0, 3, 0] = -1.0  # between steps 1 and 2
    got = exact_robustness(spec_from_text(SPEC_HEADER.format(horizon=3)
                                          + f"substeps 2\nspec {text}\n"))(fine)
    want = exact_robustness(spec_from_text(SPEC_HEADER.format(horizon=6)
                                           + f"spec {plain}\n"))(fine)
    assert torch.equal(got, want) and abs(float(got[0])) == 1.0


NESTED = ["G[0,3] F[1,2] x >= 0", "F[0,3] G[0,2] (x >= 0 | y >= 0.5)",
          "G[0,2] (x >= 0 U[1,2] y >= 0)", "F[0,2] (x >= 0 U[0,2] F[0,1] y >= 0)",
          "!(x >= 0 U[1,3] y >= 0)", "G[0,2] !(x >= 0 U[0,2] y >= 0)",
          "(G[0,1] x >= 0) U[0,2] (y >= 0 & F[0,1] x <= 1)",
          "G[1,3] (x >= 0 & F[0,1] in(A))", "F[0,2] !(x >= 0 U[1,2] !in(B))"]


@pytest.mark.parametrize("text", NESTED)
@pytest.mark.parametrize("form", ["squared", "softmax", "boltzmann", "lse"])
def test_nested_operators_stay_below_exact_with_substeps(text, form):
    """Operators nested under temporal ones are evaluated at every refined row (off the
    steps): their smooth values stay below the exact ones for random parameters."""
    K = 3
    spec = spec_from_text(SPEC_HEADER.format(horizon=8) + f"substeps {K}\nspec {text}\n")
    gen = torch.Generator().manual_seed(7)
    for trial in range(4):
        cbf = SmoothCBF(spec, weights=form, per_operator_lambda=bool(trial % 2),
                        generator=gen).double()
        with torch.no_grad():
            for p in cbf.parameters():
                p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * trial)
        fine = torch.randn(64, 8 * K + 1, 2, generator=gen, dtype=torch.float64)
        smooth, exact = cbf(fine), exact_robustness(spec)(fine)
        assert not torch.isnan(smooth).any()
        assert (smooth <= exact + 1e-9).all(), (smooth - exact).max()


@pytest.mark.parametrize("form", ["boltzmann", "lse"])
def test_a_long_f_under_an_f_takes_the_blocked_windows_on_the_steps(form):
    """``F[0,12]`` under ``F[0,40]`` runs on the step rows, 41 windows of 13 steps: the
    blocked sliding sums (:mod:`stlsynth.semantics.sliding`), the same values as the
    direct windows up to rounding, below exact."""
    K = 2
    text = SPEC_HEADER.format(horizon=52) + f"substeps {K}\nspec F[0,40] F[0,12] in(A)\n"
    spec = spec_from_text(text)
    cbf = SmoothCBF(spec, weights=form).double()
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in cbf.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype))
    fine = torch.randn(32, 52 * K + 1, 2, generator=gen, dtype=torch.float64)
    got = cbf(fine)
    sliding.MIN_WIDTH, saved = 10**9, sliding.MIN_WIDTH
    try:
        direct = SmoothCBF(spec, weights=form).double()
        direct.load_state_dict(cbf.state_dict())
        want = direct(fine)
    finally:
        sliding.MIN_WIDTH = saved
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    assert (got <= exact_robustness(spec)(fine) + 1e-9).all()


def _e(text: str):
    """An expression from text (the spec parser's, through a one-predicate formula)."""
    from stlsynth.spec import nnf

    spec = spec_from_text(SPEC_HEADER.format(horizon=1) + f"spec {text} >= 0\n")
    return nnf.to_nnf(spec.formula, spec.regions).expr


@pytest.mark.parametrize("text, want", [
    ("x - 8", (0, 1)), ("8 - x", (0, -1)), ("2*y - 1", (1, 1)), ("-(y / -4) + 3", (1, 1)),
    ("x - y", None), ("x*x", None), ("1 / x", None), ("x - 2*x", None)])
def test_a_one_state_monotone_predicate_is_judged_at_its_cells_extreme(text, want):
    """Such a predicate's cell bound is its value at the state's cell minimum / maximum,
    bitwise its minimum over the cell's rows (rounding is monotone)."""
    from stlsynth.semantics.expr import Columns, lower_columns
    from stlsynth.semantics.smooth_refined import _cell_extreme, _Column, monotone_in

    expr = _e(text)
    got = monotone_in(expr, ("x", "y"))
    assert got == want
    if got is None:
        return
    i, up = got
    X = torch.randn(50, 4 * 3 + 1, 2, generator=torch.Generator().manual_seed(0))
    f = lower_columns(expr, ("x", "y"))
    cell = f(_Column(i, _cell_extreme(Columns(X), i, 0, 3, 3, up > 0)))
    assert torch.equal(cell, f(Columns(X[:, :12])).unflatten(-1, (4, 3)).amin(-1))
