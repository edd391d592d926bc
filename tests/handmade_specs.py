"""Checked ``Spec`` objects built by hand (no parser), for the dynamics/rollout tests."""

from __future__ import annotations

import math
from types import MappingProxyType

from stlsynth.spec import ast
from stlsynth.spec.model import BallSet, BoxSet, ParamRange, Region, Reward, Spec


def _n(v):
    return ast.Num(v)


def _sq(name, c):
    return ast.BinOp("^", ast.BinOp("-", ast.Name(name), _n(c)), _n(2.0))


def disc(cx, cy, scale=2 / 3):
    """``1 - scale ((x-cx)^2 + (y-cy)^2)``."""
    return ast.BinOp("-", _n(1.0), ast.BinOp("*", _n(scale),
                                             ast.BinOp("+", _sq("x", cx), _sq("y", cy))))


def unicycle_spec(**over) -> Spec:
    """The paper's unicycle problem (REFERENCE.md), formula F[1,10] in(E1) & G[1,20] !in(E3)."""
    regions = {"E1": Region("E1", disc(2, 8)), "E2": Region("E2", disc(8, 2)),
               "E3": Region("E3", disc(5, 5))}
    formula = ast.And((ast.Or((ast.Eventually(1, 10, ast.InRegion("E1")),
                               ast.Eventually(1, 10, ast.InRegion("E2")))),
                       ast.Always(1, 20, ast.Not(ast.InRegion("E3")))))
    reward = ast.BinOp("*", _n(10.0), ast.Call("exp", (ast.BinOp(
        "/", ast.Neg(ast.BinOp("+", _sq("x", 8), _sq("y", 8))), _n(36.0)),)))
    fields = dict(
        source="# hand-built unicycle spec\n", filename=None, dynamics="unicycle",
        states=("x", "y", "theta"), horizon=20, needed_steps=20, formula=formula,
        consts=MappingProxyType({"pi": math.pi}), regions=MappingProxyType(regions),
        init=(BoxSet(("x", "y", "theta"), (0.6, 0.6, 2 * math.pi / 5),
                     (1.4, 1.4, 3 * math.pi / 5)),),
        params=(ParamRange("delta", -0.01, 0.01),),
        reward=Reward(reward, 0.9, 1, 20), weights="squared")
    fields.update(over)
    return Spec(**fields)


def quadrotor_spec(**over) -> Spec:
    """The paper's quadrotor initial ball and horizon (formula: true)."""
    fields = dict(
        source="# hand-built quadrotor spec\n", filename=None, dynamics="quadrotor",
        states=("x", "y", "z", "vx", "vy", "vz"), horizon=20, needed_steps=0,
        formula=ast.BoolConst(True),
        init=(BallSet(("x", "y", "z", "vx", "vy", "vz"), (0.025, 0.025, 0, 0, 0, 0), 0.0125),),
        params=(ParamRange("delta", -0.01, 0.01),))
    fields.update(over)
    return Spec(**fields)
