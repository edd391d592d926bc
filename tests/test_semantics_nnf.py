"""Negation normal form and the parameter layout: structure, folding, labels, no torch."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hypothesis import given, settings

from stlsynth.semantics import nnf
from stlsynth.semantics.layout import cbf_layout, param_layout
from stlsynth.spec import ast, parse_formula
from tests.semantics_cases import STRATEGY_REGIONS, X, Y, num, sub
from tests.strategies import formulas

P = ast.Compare(">=", X, num(1))
Q = ast.Compare("<", Y, X)
AP, AQ = nnf.Atom(sub(X, num(1))), nnf.Atom(sub(X, Y))


def norm(f):
    return nnf.to_nnf(f, STRATEGY_REGIONS)


def test_margins_flip_with_negation_and_strictness_is_ignored():
    assert norm(P) == AP
    assert norm(ast.Compare(">", X, num(1))) == AP
    assert norm(Q) == AQ
    assert norm(ast.Not(Q)) == nnf.Atom(sub(Y, X))
    assert norm(ast.Not(ast.Not(P))) == AP


def test_regions_use_the_outside_barrier_when_declared():
    a, b = STRATEGY_REGIONS["A"], STRATEGY_REGIONS["B"]
    assert norm(ast.InRegion("B")) == nnf.Atom(b.inside)
    assert norm(ast.Not(ast.InRegion("B"))) == nnf.Atom(b.outside)
    assert norm(ast.Not(ast.InRegion("A"))) == nnf.Atom(ast.Neg(a.inside))


def test_negation_is_pushed_through_every_operator():
    f = ast.Not(ast.And((ast.Eventually(1, 3, P), ast.Implies(Q, ast.Always(0, 2, P)))))
    neg_p = nnf.Atom(sub(num(1), X))
    want = nnf.Or((nnf.Always(1, 3, neg_p),
                   nnf.And((AQ, nnf.Eventually(0, 2, neg_p)))))
    assert norm(f) == want
    assert norm(ast.Not(ast.Until(1, 4, P, Q))) == nnf.Release(1, 4, neg_p,
                                                                nnf.Atom(sub(Y, X)))


@pytest.mark.parametrize("text,want", [
    ("true & x >= 1", AP),
    ("false | x >= 1", AP),
    ("x >= 1 & false", nnf.FALSE),
    ("F[0, 3] true", nnf.TRUE),
    ("x >= 1 U[0, 0] y < x", AQ),
    ("x >= 1 U[2, 5] true", nnf.Always(0, 1, AP)),
    ("x >= 1 U[0, 5] true", nnf.TRUE),
    ("true U[2, 5] y < x", nnf.Eventually(2, 5, AQ)),
    ("false U[0, 5] y < x", AQ),
    ("false U[1, 5] y < x", nnf.FALSE),
    ("!(x < 1 U[2, 5] false)", nnf.TRUE),
    ("!(x < 1 U[2, 5] true)", nnf.Eventually(0, 1, AP)),  # release, right operand false
    ("!(true U[2, 5] y >= x)", nnf.Always(2, 5, AQ)),    # release, left operand false
    ("!(x < 1 U[0, 5] y >= x)", nnf.Release(0, 5, AP, AQ)),
])
def test_constants_fold(text, want):
    assert norm(parse_formula(text)) == want


def test_labels_are_the_canonical_source_text():
    f = parse_formula("F[1, 10] in(A) | !(G[0, 2] in(B))")
    node = norm(f)
    assert node.label == "F[1, 10] in(A) | !G[0, 2] in(B)"
    assert node.args[0].label == "F[1, 10] in(A)"
    assert node.args[1].label == "!G[0, 2] in(B)"      # came from a negated context
    assert node.args[1].arg.label == "!in(B)"


def test_horizon_and_child_ranges():
    node = norm(parse_formula("G[0, 2] (x >= 1 U[1, 3] F[2, 4] y < x)"))
    assert nnf.horizon(node) == 2 + 3 + 4
    until = node.arg
    assert nnf.child_ranges(until, 0, 2) == ((0, 4), (1, 5))
    assert nnf.child_ranges(node, 0, 0) == ((0, 2),)


@settings(max_examples=100, deadline=None)
@given(f=formulas(max_leaves=6, with_bool=True))
def test_nnf_has_negation_only_in_predicates_and_no_inner_constants(f):
    node = norm(f)

    def walk(n, root):
        assert isinstance(n, nnf.NODE_TYPES)
        assert not isinstance(n, nnf.Const) or root
        if isinstance(n, nnf.Until | nnf.Release):
            assert n.b >= 1
        for c in nnf.children(n):
            walk(c, False)

    walk(node, True)


def test_layout_counts_betas_per_disjunctive_node():
    node = norm(parse_formula(
        "(F[1, 10] in(A) | x >= 1 U[2, 4] in(B) | y < x) & !(x >= 1 U[0, 3] y < x)"))
    slots = param_layout(node, weights="squared")
    assert [(s.name, s.shape) for s in slots] == [
        ("lam", ()), ("beta0_or", (3,)), ("beta1_F", (10,)), ("beta2_U", (3,)),
        ("beta3_R", (4,))]
    assert slots[3].entries[0] == "x >= 1 U[2, 4] in(B): in(B) at step 2"
    assert slots[4].entries[1].endswith(": !(x >= 1) at step 0")
    per_op = [s.name for s in param_layout(node, per_operator_lambda=True, weights="squared")]
    assert per_op == ["lam0_and", "beta0_or", "beta1_F", "lam1_U", "beta2_U", "lam2_R",
                      "beta3_R"]
    rows = cbf_layout(parse_formula("F[1, 10] in(A)"), regions=STRATEGY_REGIONS,
                      weights="squared")
    assert rows[1] == ("beta0_F", 10, "weights of `F[1, 10] in(A)`: one per step 1..10")
    # a value-dependent form adds one sharpness after each beta
    sharp = [s.name for s in param_layout(node, weights="lse")]
    assert sharp == ["lam", "beta0_or", "kappa0_or", "beta1_F", "kappa1_F", "beta2_U",
                     "kappa2_U", "beta3_R", "kappa3_R"]


def test_nnf_and_layout_do_not_import_torch():
    code = ("import sys\nfrom stlsynth.spec import load_spec\n"
            "from stlsynth.semantics.layout import cbf_layout\n"
            "cbf_layout(load_spec('specs/unicycle.stl'))\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True,
                   cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]))


def test_unresolved_reference_is_a_usage_error():
    from stlsynth.errors import UsageError

    with pytest.raises(UsageError, match="named sub-formula"):
        nnf.to_nnf(ast.Ref("reach"))
