"""Piecewise-affine forms of predicates (:mod:`stlsynth.spec.affine`): each tree equals the
lowered torch expression at random states (an independent evaluation), what is not
piecewise affine is said to be, and the spec's thresholds are where its leaves change sign."""

from __future__ import annotations

import pytest
import torch

from stlsynth.semantics.expr import lower_expr
from stlsynth.spec import nnf, parse_expr, spec_from_text
from stlsynth.spec.affine import MAX_LEAVES, Affine, MinMax, leaves, piecewise, thresholds

STATES = ("x", "y", "v")


def evaluate(pw, X: torch.Tensor) -> torch.Tensor:
    """The tree's value at states ``X [N, n]`` (a second evaluation, not the lowering)."""
    if isinstance(pw, Affine):
        return X @ torch.tensor(pw.coef, dtype=X.dtype) + pw.const
    vals = torch.stack([evaluate(a, X) for a in pw.args])
    return vals.amin(0) if pw.op == "min" else vals.amax(0)


@pytest.mark.parametrize("text", [
    "x - 4", "2*x - 3*y + v/2 - c", "-(x + 1)", "3 - abs(x - 2)", "abs(x) + abs(y) - 1",
    "min(x - 1, 5 - x, y)", "max(x, y) - min(v, 2)", "-max(x - 1, -y) * 2",
    "(x - y) / -4 + pi", "min(x, 3) - 2^2", "x^1 - exp(0)",
])
def test_the_tree_equals_the_expression(text):
    expr = parse_expr(text)
    pw = piecewise(expr, STATES, {"c": 1.5})
    assert pw is not None
    X = torch.randn(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 4
    want = lower_expr(expr, STATES, {"c": 1.5})(X)
    torch.testing.assert_close(evaluate(pw, X), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("text", ["x*y", "x^2 - 1", "exp(x)", "1/x", "sqrt(x^2 + y^2) - 1",
                                  "abs(x)*y", "x^y"])
def test_what_is_not_piecewise_affine_is_said_to_be(text):
    assert piecewise(parse_expr(text), STATES) is None


def test_a_tree_too_large_is_refused():
    # each abs doubles the leaves of a sum: 2^7 > MAX_LEAVES
    text = " + ".join(f"abs(x - {i})" for i in range(7))
    assert 2 ** 7 > MAX_LEAVES
    assert piecewise(parse_expr(text), STATES) is None
    small = piecewise(parse_expr("abs(x - 1) + abs(y)"), STATES)
    assert isinstance(small, MinMax) and leaves(small) == 4


def test_thresholds_are_where_one_state_leaves_change_sign():
    spec = spec_from_text("""
dynamics double_integrator
horizon 10
init x in [0, 0.2], y in [0, 0.2], vx = 0, vy = 0
formula A = x >= 4 & x <= 5 & y >= -1 & y <= 2*1
reward 0 over [0, 10]
spec F[0,10] A & G[0,10] (x + y <= 20) & G[0,10] abs(vx) <= 3 & G[0,10] x^2 + vy^2 >= 0
""", filename="t.stl")
    th = thresholds(nnf.resolve(spec))
    assert sorted(th[0]) == [4.0, 5.0]          # x; x + y mixes two states: no threshold
    assert sorted(th[1]) == [-1.0, 2.0]         # y
    assert sorted(th[2]) == [-3.0, 3.0]         # vx, from abs(vx) <= 3
    assert th[3] == []                          # vy only in a predicate that is not affine
