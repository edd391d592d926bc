"""Shared inputs for the semantics tests: the regions of tests/strategies.py and the
unicycle spec of REFERENCE.md, built as AST directly (no parser needed)."""

from __future__ import annotations

from types import MappingProxyType

from stlsynth.spec import ast
from stlsynth.spec.model import Region, Spec

X, Y = ast.Name("x"), ast.Name("y")


def num(v: float) -> ast.Num:
    return ast.Num(float(v))


def sub(a, b):
    return ast.BinOp("-", a, b)


def add(a, b):
    return ast.BinOp("+", a, b)


def mul(a, b):
    return ast.BinOp("*", a, b)


def sq(a):
    return ast.BinOp("^", a, num(2))


# tests/strategies.py: A = 1 - (x - 0.5)^2 - (y + 0.25)^2; B = x - y outside 0.5*(y - x) - 0.1
STRATEGY_REGIONS = {
    "A": Region("A", sub(sub(num(1), sq(sub(X, num(0.5)))), sq(add(Y, num(0.25))))),
    "B": Region("B", sub(X, Y), sub(mul(num(0.5), sub(Y, X)), num(0.1))),
}


def disc(cx: float, cy: float, scale: float = 2 / 3):
    """1 - scale*((x-cx)^2 + (y-cy)^2)."""
    return sub(num(1), mul(num(scale), add(sq(sub(X, num(cx))), sq(sub(Y, num(cy))))))


def unicycle_spec() -> Spec:
    """The paper's unicycle problem (REFERENCE.md), as a checked Spec."""
    e3_out = sub(num(1), ast.Call("exp", (disc(5, 5),)))
    regions = {"E1": Region("E1", disc(2, 8)), "E2": Region("E2", disc(8, 2)),
               "E3": Region("E3", disc(5, 5), e3_out)}
    formula = ast.And((
        ast.Or((ast.Eventually(1, 10, ast.InRegion("E1")),
                ast.Eventually(1, 10, ast.InRegion("E2")))),
        ast.Always(1, 20, ast.Not(ast.InRegion("E3")))))
    from stlsynth.spec.model import Reward
    reward = Reward(mul(num(10), ast.Call("exp", (ast.BinOp(
        "/", ast.Neg(add(sq(sub(X, num(8))), sq(sub(Y, num(8))))), num(36)),))), 0.9, 1, 20)
    return Spec(source="", filename=None, dynamics="unicycle", states=("x", "y", "theta"),
                horizon=20, needed_steps=20, formula=formula,
                consts=MappingProxyType(dict(ast.BUILTIN_CONSTANTS)),
                regions=MappingProxyType(regions), reward=reward, weights="squared")
