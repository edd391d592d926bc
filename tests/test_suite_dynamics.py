"""The new built-in dynamics (double integrator, pendulum) and the problem suite's specs."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from stlsynth.dynamics import registry
from stlsynth.dynamics.double_integrator import DoubleIntegrator
from stlsynth.dynamics.pendulum import Pendulum
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
SUITE = sorted((ROOT / "benchmarks" / "suite").glob("*.stl"))
D64 = torch.float64


def _t(*rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=D64)


def test_builtins_are_registered():
    assert registry.lookup("double_integrator") is DoubleIntegrator
    assert registry.lookup("pendulum") is Pendulum
    d = DoubleIntegrator.describe()
    assert d["states"] == ["x", "y", "vx", "vy"] and d["position_states"] == ["x", "y"]
    assert Pendulum.describe()["params"]["mass"]["default"] == 1.0


def test_double_integrator_step_and_bound_by_hand():
    dyn = DoubleIntegrator()
    u = dyn.bound(_t([-1e4, 0.0], [1e4, 0.3]))
    assert u[:, 0].tolist() == pytest.approx([-0.5, 0.5])
    assert u[1, 1].item() == pytest.approx(0.5 * math.tanh(0.3))
    x = _t([1.0, 2.0, 0.5, -0.25])
    nxt = dyn.step(x, _t([0.1, -0.2]), {"drag": _t(0.0)}, 0)
    assert nxt[0].tolist() == pytest.approx([1.5, 1.75, 0.6, -0.45])
    nxt = dyn.step(x, _t([0.0, 0.0]), {"drag": _t(0.1)}, 0)
    assert nxt[0].tolist() == pytest.approx([1.5, 1.75, 0.45, -0.225])


def test_pendulum_step_and_bound_by_hand():
    dyn = Pendulum()
    assert dyn.bound(_t([-1e4], [1e4])).flatten().tolist() == pytest.approx([-4.0, 4.0])
    theta, omega, u, m = 0.3, -0.5, 2.0, 1.1
    nxt = dyn.step(_t([theta, omega]), _t([u]), {"mass": _t(m)}, 0)
    w = omega + 0.1 * (9.81 * math.sin(theta) - 0.05 * omega + u / m)
    assert nxt[0].tolist() == pytest.approx([theta + 0.1 * w, w])
    # hanging straight down with no torque is an equilibrium
    rest = dyn.step(_t([math.pi, 0.0]), _t([0.0]), {"mass": _t(1.0)}, 0)[0].tolist()
    assert rest == pytest.approx([math.pi, 0.0], abs=1e-12)


@pytest.mark.parametrize("cls,n,m,param", [(DoubleIntegrator, 4, 2, "drag"),
                                           (Pendulum, 2, 1, "mass")])
def test_gradcheck(cls, n, m, param):
    dyn = cls()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, n, dtype=D64, generator=g).requires_grad_()
    raw = (torch.randn(3, m, dtype=D64, generator=g) * 3).requires_grad_()
    p = (torch.rand(3, dtype=D64, generator=g) * 0.05 + (1.0 if param == "mass" else 0.0))
    p.requires_grad_()
    assert torch.autograd.gradcheck(lambda x, r, q: dyn.step(x, dyn.bound(r), {param: q}, 0),
                                    (x, raw, p))


HELD_OUT = sorted((ROOT / "benchmarks" / "suite" / "heldout").glob("*.stl"))


@pytest.mark.parametrize("path", SUITE + HELD_OUT, ids=[p.stem for p in SUITE + HELD_OUT])
def test_every_suite_spec_passes_check(path):
    spec = load_spec(path)
    assert spec.dynamics is not None and spec.reward is not None
    assert spec.needed_steps <= spec.horizon


def test_every_suite_requirement_is_below_its_formulas_ceiling():
    """No problem asks for a margin that no trajectory can have (quadrotor_gate's squared
    goal once did: ceiling 0.0009 against rho 0.002)."""
    from benchmarks.suite import ALL_PROBLEMS
    from stlsynth.spec import nnf
    from stlsynth.spec.ceiling import robustness_ceiling

    for name, (path, rho, _) in ALL_PROBLEMS.items():
        top = robustness_ceiling(nnf.resolve(load_spec(path)))
        assert rho <= 0.5 * top, (name, rho, top)


def test_the_suite_has_the_problems_the_issue_asks_for():
    from benchmarks.suite import HELD_OUT as held_out
    from benchmarks.suite import PROBLEMS

    assert len(PROBLEMS) >= 8
    assert {p for p, _, _ in PROBLEMS.values()} == set(SUITE)
    assert {p for p, _, _ in held_out.values()} == set(HELD_OUT)
    assert max(load_spec(p).horizon for p in SUITE) >= 100
    dyn = {load_spec(p).dynamics for p in SUITE}
    assert {"double_integrator", "pendulum", "quadrotor", "unicycle"} <= dyn


SMOKE = dict(compile=False, batch=128, val_samples=64, validation_samples=256, val_every=20,
             restarts=1)


@pytest.mark.parametrize("name,rho,iters", [("di_reach_avoid", 0.05, 150),
                                            ("pendulum_swingup", 0.02, 40)])
def test_smoke_training_on_each_new_dynamics(name, rho, iters):
    """A short default run on each new dynamics: finite, and the smooth robustness (the
    trained objective) rises above the untrained controller's on the same scenarios."""
    from stlsynth.train import train

    spec = load_spec(ROOT / "benchmarks" / "suite" / f"{name}.stl")
    before = train(spec, iters=1, rho=rho, seed=0, **SMOKE).metrics
    after = train(spec, iters=iters, rho=rho, seed=0, weights="boltzmann", **SMOKE).metrics
    for key in ("E_J", "E_robustness", "E_performance"):
        assert math.isfinite(after[key]), (key, after)
    assert after["E_J"] > before["E_J"] + 0.1, (before["E_J"], after["E_J"])


def test_suite_ab_counts_satisfied_certified_and_wins(tmp_path):
    """Two runs folders, one problem, two seeds: the table and counts of suite_ab.py, the
    certificate read from each run's model (the shipped default model is certified, the
    rho 0.3 ``--method paper`` one is not)."""
    import json

    from benchmarks.suite_ab import compare, main, markdown

    models = {"a": ROOT / "models" / "unicycle_rho0.3_paper.pt",
              "b": ROOT / "models" / "unicycle_rho0.3.pt"}
    scores = {("a", 0): (0.95, 0.1, 30.0), ("b", 0): (1.0, 0.4, 31.0),
              ("a", 1): (1.0, 0.2, 35.0), ("b", 1): (0.999, 0.3, 34.0)}
    for (side, seed), (sat, var, perf) in scores.items():
        d = tmp_path / side
        d.mkdir(exist_ok=True)
        (d / f"unicycle__default__s{seed}.json").write_text(json.dumps(
            {"satisfied": sat, "neg_var_0.99": var, "E_performance": perf, "wall_s": 9.0,
             "model": str(models[side])}))
    pairs = compare(tmp_path / "a", tmp_path / "b", ["unicycle", "quadrotor"], [0, 1, 2])
    assert [(q["problem"], q["seed"]) for q in pairs] == [("unicycle", 0), ("unicycle", 1)]
    text = markdown(pairs, "old", "new")
    assert "| unicycle | 0 | 95.00% / 100.00% | 0.100 / 0.400 | 30.000 / 31.000 | **no** / yes" \
        in text
    assert "at >= 99% satisfied: old 1 of 2, new 2 of 2" in text
    assert "certified: old 0 of 2, new 2 of 2" in text
    assert "certified in both: 0;" in text
    assert main([str(tmp_path / "a"), str(tmp_path / "nowhere")]) == 2


def test_eta_scale_rejects_an_unknown_problem():
    """benchmarks/eta_scale.py: an unknown problem name exits 2."""
    from benchmarks.eta_scale import main

    assert main(["--problems", "nowhere"]) == 2
