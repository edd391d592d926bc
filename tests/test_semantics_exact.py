"""Exact batched robustness against the pure-Python oracle, hand-computed cases, errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stlsynth.errors import UsageError
from stlsynth.semantics.exact import exact_robustness, robustness_signal
from stlsynth.semantics.expr import lower_expr
from stlsynth.semantics.reward import performance
from stlsynth.spec import ast
from tests import oracle
from tests.semantics_cases import STRATEGY_REGIONS, X, Y, num, sub, unicycle_spec
from tests.strategies import STATES, exprs, formulas

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _traces(draw, steps: int, n: int = 3) -> np.ndarray:
    values = st.floats(-3, 3, allow_nan=False, width=32)
    flat = draw(st.lists(values, min_size=n * steps * 2, max_size=n * steps * 2))
    return np.array(flat, dtype=np.float64).reshape(n, steps, 2)


def _close(a: float, b: float) -> bool:
    return a == b or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


@SETTINGS
@given(f=formulas(max_leaves=6, with_bool=True), extra=st.integers(0, 3), data=st.data())
def test_batched_matches_oracle_on_random_formulas(f, extra, data):
    steps = oracle.horizon(f) + 1 + extra
    traces = _traces(data.draw, steps)
    rob = exact_robustness(f, states=STATES, regions=STRATEGY_REGIONS)
    got = rob(torch.from_numpy(traces)).tolist()
    for i, trace in enumerate(traces.tolist()):
        want = oracle.robustness(f, trace, 0, STATES, STRATEGY_REGIONS)
        assert _close(got[i], want), (i, got[i], want)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(f=formulas(max_leaves=5), extra=st.integers(0, 4), data=st.data())
def test_signal_matches_oracle_at_every_step(f, extra, data):
    steps = oracle.horizon(f) + 1 + extra
    traces = _traces(data.draw, steps, n=2)
    sig = robustness_signal(f, states=STATES, regions=STRATEGY_REGIONS)
    got = sig(torch.from_numpy(traces))
    assert got.shape[-1] >= extra + 1
    for i, trace in enumerate(traces.tolist()):
        for t in range(extra + 1):
            want = oracle.robustness(f, trace, t, STATES, STRATEGY_REGIONS)
            assert _close(got[i, t].item(), want), (i, t, got[i, t].item(), want)


@settings(max_examples=100, deadline=None)
@given(e=exprs(max_leaves=8), data=st.data())
def test_lower_expr_matches_python(e, data):
    pts = data.draw(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1,
                             max_size=4))
    fn = lower_expr(e, STATES)
    got = fn(torch.tensor(pts, dtype=torch.float64)).tolist()
    for (x, y), g in zip(pts, got, strict=True):
        assert _close(g, oracle.eval_expr(e, {"x": x, "y": y}, {}))


# --------------------------------------------------------------------------- hand cases


def _p(name="x", thr=0.0):
    """Atom ``name >= thr`` (margin name - thr)."""
    return ast.Compare(">=", ast.Name(name), num(thr))


def _rob(f, xs, signal=False):
    traj = torch.tensor(xs, dtype=torch.float64)[None, :, None]
    fn = (robustness_signal if signal else exact_robustness)(f, states=("x",))
    return fn(traj)[0].tolist() if signal else fn(traj).item()


def test_until_excludes_the_release_step_from_the_left_operand():
    # left x >= 0 is violated only at step 2, where right (x <= -1) first holds: satisfied.
    f = ast.Until(0, 3, _p("x"), ast.Compare("<=", X, num(-1)))
    assert _rob(f, [1.0, 2.0, -1.5, 5.0]) == pytest.approx(0.5)
    # with the right operand only true at step 3, the left operand's -1.5 at step 2 counts
    g = ast.Until(0, 3, _p("x"), _p("x", 4.0))
    # k=0: -3; k=1: min(-2, 1); k=2: min(-5.5, ...); k=3: min(1, 1, 2, -1.5)
    assert _rob(g, [1.0, 2.0, -1.5, 5.0]) == pytest.approx(-1.5)


def test_until_with_lower_bound_needs_left_from_step_zero():
    f = ast.Until(2, 3, _p("x"), _p("x", 3.0))
    # k=2: min(x2-3, x0, x1) = min(1, -0.5, 2); k=3: min(x3-3, x0, x1, x2) = min(-3, ...)
    assert _rob(f, [-0.5, 2.0, 4.0, 0.0]) == pytest.approx(-0.5)


def test_release_is_the_negated_until():
    f = ast.Until(1, 3, _p("x"), _p("x", 2.0))
    xs = [0.3, 1.0, -0.2, 2.5, 0.0]
    assert _rob(ast.Not(f), xs) == pytest.approx(-_rob(f, xs))


def test_eventually_always_windows_are_inclusive_and_relative():
    xs = [9.0, 1.0, 2.0, 3.0, -4.0]
    assert _rob(ast.Eventually(1, 3, _p()), xs) == 3.0
    assert _rob(ast.Always(1, 3, _p()), xs) == 1.0
    assert _rob(ast.Always(1, 4, _p()), xs) == -4.0
    assert _rob(ast.Always(2, 3, _p()), xs, signal=True) == [2.0, -4.0]
    nested = ast.Always(0, 1, ast.Eventually(0, 2, _p()))  # horizon 3
    assert _rob(nested, xs, signal=True) == [3.0, 3.0]  # min(max(9,1,2), max(1,2,3)), ...
    other = ast.Eventually(1, 1, ast.Always(0, 2, _p()))  # at t: min(x[t+1..t+3])
    assert _rob(other, xs, signal=True) == [1.0, -4.0]


def test_margins_and_negated_regions():
    regions = STRATEGY_REGIONS
    traj = torch.tensor([[[2.0, 0.5]]], dtype=torch.float64)  # x=2, y=0.5
    rob = lambda f: exact_robustness(f, states=STATES, regions=regions)(traj).item()  # noqa: E731
    assert rob(ast.Compare(">", X, Y)) == 1.5
    assert rob(ast.Compare("<=", X, Y)) == -1.5
    assert rob(ast.Not(ast.Compare("<", X, Y))) == 1.5
    assert rob(ast.InRegion("B")) == 1.5                     # inside: x - y
    assert rob(ast.Not(ast.InRegion("B"))) == pytest.approx(-0.85)  # outside barrier
    inside_a = 1 - 1.5 ** 2 - 0.75 ** 2
    assert rob(ast.Not(ast.InRegion("A"))) == pytest.approx(-inside_a)  # no outside: -inside
    assert rob(ast.Implies(ast.InRegion("B"), ast.Compare(">=", Y, num(1)))) == -0.5


def test_constants_fold_and_whole_formula_constants():
    xs = [[1.0], [2.0]]
    traj = torch.tensor([xs], dtype=torch.float32)
    t = exact_robustness(ast.Or((_p(), ast.BoolConst(True))), states=("x",))(traj)
    assert t.item() == math.inf and t.dtype == torch.float32
    f = exact_robustness(ast.Eventually(0, 1, ast.BoolConst(False)), states=("x",))(traj)
    assert f.item() == -math.inf


def test_dtype_device_and_batch_shapes_are_preserved():
    f = ast.Eventually(0, 2, _p())
    rob = exact_robustness(f, states=("x",))
    base = torch.arange(12, dtype=torch.float32).reshape(2, 2, 3, 1)
    out = rob(base)
    assert out.shape == (2, 2) and out.dtype == torch.float32
    assert rob(base[0, 0]).shape == ()                                   # one trace [T+1, n]
    assert rob(base.double()).dtype == torch.float64
    assert rob(base.numpy()).tolist() == [[2.0, 5.0], [8.0, 11.0]]


def test_bad_trajectories_raise_usage_errors():
    rob = exact_robustness(ast.Always(0, 4, _p()), states=("x",))
    with pytest.raises(UsageError, match="5 steps"):
        rob(torch.zeros(3, 4, 1))
    with pytest.raises(UsageError, match="state columns"):
        rob(torch.zeros(3, 5, 2))
    with pytest.raises(UsageError, match="floating point"):
        rob(torch.zeros(3, 5, 1, dtype=torch.int64))
    with pytest.raises(UsageError, match="shape"):
        rob(torch.zeros(5))


def test_bad_formulas_raise_usage_errors():
    with pytest.raises(UsageError, match='Unknown region "E4"'):
        exact_robustness(ast.InRegion("E4"), states=("x",), regions={})
    with pytest.raises(UsageError, match='Unknown name "z"'):
        exact_robustness(ast.Compare(">", ast.Name("z"), num(0)), states=("x", "y"))
    with pytest.raises(UsageError, match="states"):
        exact_robustness(_p())
    with pytest.raises(UsageError, match="no real value"):
        lower_expr(ast.Call("log", (num(-1),)), ("x",))


def test_predicates_are_evaluated_only_on_needed_steps():
    seen = []

    def spy(W):
        seen.append((W.lo, W.hi, W[0].shape[-1]))
        return W[0]

    from stlsynth.semantics import exact as exact_mod

    original = exact_mod.lower_columns
    exact_mod.lower_columns = lambda *a, **k: spy
    try:
        exact_robustness(ast.Eventually(3, 7, _p()), states=("x",))(torch.zeros(2, 21, 1))
    finally:
        exact_mod.lower_columns = original
    assert seen == [(3, 7, 5)]


# --------------------------------------------------------------------------- the paper's specs


def _unicycle_hand(traj: torch.Tensor) -> torch.Tensor:
    x, y = traj[..., 0], traj[..., 1]
    b1 = 1 - 2 / 3 * ((x - 2) ** 2 + (y - 8) ** 2)
    b2 = 1 - 2 / 3 * ((x - 8) ** 2 + (y - 2) ** 2)
    b3 = 1 - torch.exp(1 - 2 / 3 * ((x - 5) ** 2 + (y - 5) ** 2))
    reach = torch.maximum(b1[:, 1:11].amax(1), b2[:, 1:11].amax(1))
    return torch.minimum(reach, b3[:, 1:21].amin(1))


def _quadrotor_hand(traj: torch.Tensor) -> torch.Tensor:
    x, y, z = traj[..., 0], traj[..., 1], traj[..., 2]
    b1 = 1 - ((x - 0.025) ** 2 + (y - 0.1) ** 2 + z ** 2) / 0.00023438
    b2 = 1 - ((x - 0.1) ** 2 + (y - 0.025) ** 2 + z ** 2) / 0.00023438
    b3 = 1 - torch.exp(1 - ((x - 0.0625) ** 2 + (y - 0.0625) ** 2 + z ** 2) / 0.00023438)
    reach = torch.maximum(b1[:, 1:11].amax(1), b2[:, 1:11].amax(1))
    return torch.minimum(reach, b3[:, 1:21].amin(1))


def test_unicycle_ast_matches_reference_formula():
    g = torch.Generator().manual_seed(0)
    traj = torch.rand(500, 21, 3, generator=g, dtype=torch.float64) * 10
    got = exact_robustness(unicycle_spec())(traj)
    torch.testing.assert_close(got, _unicycle_hand(traj), rtol=1e-12, atol=1e-12)


def _load(name: str):
    spec_mod = pytest.importorskip("stlsynth.spec")
    if not hasattr(spec_mod, "load_spec") or not (ROOT / "specs" / name).exists():
        pytest.skip("the spec front end or the shipped specs have not landed yet")
    return spec_mod.load_spec(ROOT / "specs" / name)


@pytest.mark.parametrize("name,hand,scale", [("unicycle.stl", _unicycle_hand, 10.0),
                                             ("quadrotor.stl", _quadrotor_hand, 0.15)])
def test_shipped_specs_match_reference_formulas(name, hand, scale):
    spec = _load(name)
    g = torch.Generator().manual_seed(1)
    traj = torch.rand(400, spec.horizon + 1, len(spec.states), generator=g,
                      dtype=torch.float64) * scale
    torch.testing.assert_close(exact_robustness(spec)(traj), hand(traj), rtol=1e-9, atol=1e-9)


def test_unicycle_performance_is_the_discounted_window_sum():
    spec = unicycle_spec()
    g = torch.Generator().manual_seed(2)
    traj = torch.rand(7, 21, 3, generator=g, dtype=torch.float64) * 10
    x, y = traj[..., 0], traj[..., 1]
    r = 10 * torch.exp(-((x - 8) ** 2 + (y - 8) ** 2) / 36)
    want = sum(0.9 ** k * r[:, k] for k in range(1, 21))
    torch.testing.assert_close(performance(spec)(traj), want)
    assert performance(spec)(traj.float()).dtype == torch.float32


def test_performance_needs_a_reward():
    spec = unicycle_spec()
    from dataclasses import replace

    with pytest.raises(UsageError, match="no reward"):
        performance(replace(spec, reward=None))


def test_constant_expression_is_broadcast_over_steps():
    fn = lower_expr(sub(num(2), num(0.5)), ("x",))
    assert fn(torch.zeros(4, 3, 1)).shape == (4, 3)
    assert fn(torch.zeros(4, 3, 1)).unique().item() == 1.5


def test_minmax_mixed_constant_and_tensor_arguments():
    e = ast.Call("max", (X, num(0.5), ast.Call("min", (Y, num(-1), X))))
    fn = lower_expr(e, STATES)
    pts = torch.tensor([[0.2, 3.0], [2.0, -5.0]], dtype=torch.float64)
    assert fn(pts).tolist() == [0.5, 2.0]


def test_compile_option_falls_back_to_eager_when_compilation_fails(monkeypatch):
    calls = []

    def broken_compile(fn, **kw):
        calls.append(kw)

        def run(X):
            raise RuntimeError("no compiler here")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    spec = unicycle_spec()
    traj = torch.rand(3, 21, 3, dtype=torch.float64) * 10
    rob = exact_robustness(spec, compile=True)
    want = exact_robustness(spec)(traj)
    torch.testing.assert_close(rob(traj), want)
    torch.testing.assert_close(rob(traj), want)
    assert len(calls) == 1  # compiled once, then eager for good
