"""One function table (stlsynth.spec.ast.FUNCTION_TABLE): the checker's constant folding
and the torch lowering agree on every function and operator, so a function added to the
table works everywhere or fails here."""

import math

import pytest
import torch

from stlsynth.semantics.expr import lower_expr
from stlsynth.spec import ast, spec_from_text
from stlsynth.spec.parser import parse_expr

POINT = 0.4


@pytest.mark.parametrize("name", sorted(ast.FUNCTION_TABLE))
def test_every_function_folds_and_lowers_to_the_same_value(name):
    arity, value = ast.FUNCTION_TABLE[name]
    args = [POINT] if arity == 1 else [POINT, -POINT / 2]
    call = f"{name}({', '.join(map(repr, args))})"
    spec = spec_from_text(f"signals x\nhorizon 1\nconst c = {call}\nspec x > c\n")
    folded = spec.consts["c"]
    xs = ", ".join("x" for _ in args)
    lowered = lower_expr(parse_expr(f"{name}({xs})" if arity == 1 else
                                    f"{name}(x, {args[1]!r})"), ["x"])
    on_tensor = float(lowered(torch.tensor([[POINT]], dtype=torch.float64))[0])
    assert folded == pytest.approx(value(*args)) == pytest.approx(on_tensor)
    assert ast.FUNCTIONS[name] == arity


@pytest.mark.parametrize("op", sorted(ast.BINARY_OPS))
def test_every_operator_folds_and_lowers_to_the_same_value(op):
    spec = spec_from_text(f"signals x\nhorizon 1\nconst c = 1.5 {op} 0.5\nspec x > c\n")
    lowered = lower_expr(parse_expr(f"x {op} 0.5"), ["x"])
    on_tensor = float(lowered(torch.tensor([[1.5]], dtype=torch.float64))[0])
    assert spec.consts["c"] == pytest.approx(ast.BINARY_OPS[op](1.5, 0.5))
    assert math.isclose(spec.consts["c"], on_tensor)


def test_min_and_max_of_one_constant_fold():
    # was an internal error: Python's max(2.0) iterates its one argument
    spec = spec_from_text("signals x\nhorizon 1\nconst c = max(2)\nconst d = min(3)\n"
                          "spec x > c + d\n")
    assert (spec.consts["c"], spec.consts["d"]) == (2.0, 3.0)
