"""The checklist of docs/semantics.md ("adding a temporal operator"): a node type that a
place has not learnt fails loudly there, with an error naming the node, instead of being
lowered as something else. Each place is one case; a new operator added to the grammar
and the AST but forgotten somewhere fails the case of that place."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from stlsynth.errors import SourcePos, StlsynthError
from stlsynth.semantics import nnf
from stlsynth.spec import ast


@dataclass(frozen=True, slots=True)
class Next:  # an AST operator nobody knows
    arg: object
    pos: SourcePos | None = field(default=None, compare=False)


@dataclass(frozen=True, slots=True)
class NextNode:  # its core (NNF) node
    arg: object
    label: str = field(default="", compare=False)


X_POS = ast.Compare(">", ast.Name("x"), ast.Num(0.0))
AST_NODE = Next(X_POS)
CORE_NODE = NextNode(nnf.Atom(ast.BinOp("-", ast.Name("x"), ast.Num(0.0))))


def _printer():
    from stlsynth.spec.printer import format_formula

    format_formula(ast.And((X_POS, AST_NODE)))


def _checker():
    from stlsynth.spec.check import _Checker

    _Checker(ast.SpecFile(()), None).formula(ast.Not(AST_NODE))


def _needed_steps():
    from stlsynth.spec import needed_steps

    needed_steps(ast.Always(0, 2, AST_NODE))


def _to_nnf():
    nnf.to_nnf(ast.Or((X_POS, AST_NODE)))


def _exact():
    from stlsynth.semantics.exact import exact_robustness

    exact_robustness(nnf.And((nnf.Atom(ast.Name("x")), CORE_NODE)), states=["x"])


AST_PLACES = {"printer (spec/printer.py)": _printer, "checker (spec/check.py)": _checker,
              "needed_steps (spec/check.py)": _needed_steps, "to_nnf (semantics/nnf.py)": _to_nnf}
CORE_PLACES = {
    "nnf.children": lambda: nnf.children(CORE_NODE),
    "nnf.horizon": lambda: nnf.horizon(nnf.Always(0, 1, CORE_NODE)),
    "nnf.child_ranges": lambda: nnf.child_ranges(CORE_NODE, 0, 3),
    "exact robustness (semantics/exact.py)": _exact,
}


@pytest.mark.parametrize("place", sorted({**AST_PLACES, **CORE_PLACES}))
def test_an_unknown_operator_fails_loudly_naming_itself(place):
    fn = {**AST_PLACES, **CORE_PLACES}[place]
    with pytest.raises((TypeError, StlsynthError)) as info:
        fn()
    assert "Next" in str(info.value), f"{place} did not name the unknown node: {info.value}"


@pytest.fixture
def nnf_knows_next(monkeypatch):
    """As if the operator had been added to nnf.py (children, horizon, ranges) but not yet
    to a lowering."""
    children, horizon, ranges = nnf.children, nnf.horizon, nnf.child_ranges
    monkeypatch.setattr(nnf, "children", lambda n: (n.arg,) if isinstance(n, NextNode)
                        else children(n))
    monkeypatch.setattr(nnf, "horizon", lambda n: 1 + horizon(n.arg)
                        if isinstance(n, NextNode) else horizon(n))
    monkeypatch.setattr(nnf, "child_ranges", lambda n, lo, hi: ((lo + 1, hi + 1),)
                        if isinstance(n, NextNode) else ranges(n, lo, hi))
    monkeypatch.setattr(nnf, "NODE_TYPES", (*nnf.NODE_TYPES, NextNode))


def _smooth():
    from stlsynth.semantics.smooth import SmoothCBF

    SmoothCBF(nnf.And((nnf.Atom(ast.Name("x")), CORE_NODE)), states=["x"])


def _layout():
    from stlsynth.semantics.layout import param_layout

    param_layout(nnf.Or((nnf.Atom(ast.Name("x")), CORE_NODE)))


def _ceiling():
    from stlsynth.spec.ceiling import robustness_ceiling

    robustness_ceiling(nnf.Problem(nnf.And((nnf.Atom(ast.Name("x")), CORE_NODE)), ("x",), {}))


LOWERINGS = {
    "exact robustness (semantics/exact.py)": _exact,
    "robustness ceiling (spec/ceiling.py)": _ceiling,
    "smooth CBF (semantics/smooth.py)": _smooth,
    "CBF layout (semantics/layout.py)": _layout,
}


@pytest.mark.parametrize("fn", list(LOWERINGS.values()), ids=list(LOWERINGS))
def test_every_lowering_refuses_a_core_node_it_does_not_know(nnf_knows_next, fn):
    with pytest.raises((TypeError, StlsynthError)) as info:
        fn()
    assert "NextNode" in str(info.value)
