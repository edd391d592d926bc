"""Printer: canonical text, minimal parentheses, and parse(print(ast)) == ast."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.spec import (
    ast,
    format_expr,
    format_formula,
    format_spec,
    load_spec,
    parse_expr,
    parse_formula,
    parse_spec,
    spec_from_text,
)
from tests.strategies import exprs, formulas, intervals, numbers

SETTINGS = settings(max_examples=150, deadline=None)
NAMES = ("a", "k1", "E_2", "theta", "horizon")


@pytest.mark.parametrize("text, canonical", [
    ("(F[1,10] in(E1) | F[1,10] in(E2)) & G[1,20] !in(E3)",
     "(F[1, 10] in(E1) | F[1, 10] in(E2)) & G[1, 20] !in(E3)"),
    ("((a & b)) | (c)", "a & b | c"),
    ("(a | b) & c", "(a | b) & c"),
    ("(a & b) & c", "(a & b) & c"),
    ("a -> (b -> c)", "a -> b -> c"),
    ("(a -> b) -> c", "(a -> b) -> c"),
    ("!(a & b)", "!(a & b)"),
    ("(F[0,1] a) U[0,2] (b U[1,1] c)", "F[0, 1] a U[0, 2] b U[1, 1] c"),
    ("(a U[0,1] b) U[0,2] c", "(a U[0, 1] b) U[0, 2] c"),
    ("F[0,2] (a U[0,1] b)", "F[0, 2] (a U[0, 1] b)"),
    ("!((x)) > (0)", "!(x > 0)"),
    ("G[0, 30] !(vx^2 + vy^2 < vmax^2)", "G[0, 30] !(vx^2 + vy^2 < vmax^2)"),
    ("!!(x < 1)", "!!(x < 1)"),
    ("true & !false", "true & !false"),
])
def test_canonical_formula_text(text, canonical):
    assert format_formula(parse_formula(text)) == canonical


@pytest.mark.parametrize("text, canonical", [
    ("1 - 2/3*((x-2)^2 + (y-8)^2)", "1 - 2 / 3 * ((x - 2)^2 + (y - 8)^2)"),
    ("(1 - 2) - 3", "1 - 2 - 3"),
    ("1 - (2 - 3)", "1 - (2 - 3)"),
    ("(2^3)^2", "(2^3)^2"),
    ("2^(3^2)", "2^3^2"),
    ("-(x^2)", "-x^2"),
    ("(-x)^2", "(-x)^2"),
    ("(-2)^2", "(-2)^2"),
    ("-(2)", "-(2)"),
    ("2^(-1)", "2^-1"),
    ("x - (-1)", "x - -1"),
    ("10*exp(-((x-8)^2)/36)", "10 * exp(-(x - 8)^2 / 36)"),
    ("20.0 + 0.25 + 1e-07 + 1e22", "20 + 0.25 + 1e-07 + 1e+22"),
])
def test_canonical_expr_text(text, canonical):
    assert format_expr(parse_expr(text)) == canonical


@SETTINGS
@given(formulas(max_leaves=8, with_bool=True))
def test_formula_round_trip(phi):
    assert parse_formula(format_formula(phi)) == phi


@SETTINGS
@given(exprs(max_leaves=10))
def test_expr_round_trip(e):
    assert parse_expr(format_expr(e)) == e


@SETTINGS
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_numbers_print_exactly(value):
    parsed = parse_expr(format_expr(ast.Num(value)))
    assert parsed == ast.Num(value) and math.copysign(1, parsed.value) == math.copysign(1, value)


@SETTINGS
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_negated_literals_stay_negations(value):
    e = ast.Neg(ast.Num(value))
    assert parse_expr(format_expr(e)) == e
    assert parse_expr(format_expr(ast.BinOp("^", ast.Num(value), e))) == \
        ast.BinOp("^", ast.Num(value), e)


def _interval(name_strategy):
    return st.builds(
        lambda n, lo, hi, fixed: ast.Interval(n, lo, lo if fixed else hi, fixed=fixed),
        name_strategy, exprs(3), exprs(3), st.booleans())


def decls() -> st.SearchStrategy:
    names = st.sampled_from(NAMES)
    e = exprs(4)
    return st.one_of(
        st.builds(ast.DynamicsDecl, st.sampled_from(("unicycle", "pkg.mod:Name",
                                                     "dir/f.py:K", "with space.py:K"))),
        st.builds(lambda ns: ast.SignalsDecl(tuple(ns)), st.lists(names, min_size=1,
                                                                   max_size=3)),
        st.builds(ast.HorizonDecl, st.integers(0, 50)),
        st.builds(ast.SubstepsDecl, st.integers(0, 50)),
        st.builds(ast.ConstDecl, names, e),
        st.builds(lambda items: ast.InitBox(tuple(items)),
                  st.lists(_interval(names), min_size=1, max_size=3)),
        st.builds(lambda ns, c, r, s: ast.InitBall(tuple(ns), tuple(c), r, surface=s),
                  st.lists(names, min_size=1, max_size=3), st.lists(numbers(), min_size=1,
                                                                     max_size=3),
                  e, st.booleans()),
        st.builds(ast.ParamDecl, _interval(names)),
        st.builds(ast.RegionDecl, names, e, st.none() | e),
        st.builds(ast.RewardDecl, e, st.none() | e, st.none() | intervals(20)),
        st.builds(ast.WeightsDecl, st.sampled_from(("squared", "softmax", "other"))),
        st.builds(ast.FormulaDecl, names, formulas(5, with_bool=True)),
        st.builds(ast.SpecDecl, formulas(5, with_bool=True)),
    )


@settings(max_examples=100, deadline=None)
@given(st.lists(decls(), max_size=8))
def test_spec_file_round_trip(items):
    specfile = ast.SpecFile(tuple(items))
    assert parse_spec(format_spec(specfile)) == specfile


@pytest.mark.parametrize("name", ["unicycle", "quadrotor", "monitor_example"])
def test_shipped_specs_round_trip(name):
    path = Path(__file__).resolve().parents[1] / "specs" / f"{name}.stl"
    specfile = parse_spec(path.read_text())
    text = format_spec(specfile)
    assert parse_spec(text) == specfile
    # the canonical text states the same checked problem
    again = spec_from_text(text, str(path), path.parent)
    original = load_spec(path)
    assert dataclasses.replace(again, source=original.source) == original


def test_nan_has_no_literal():
    with pytest.raises(ValueError):
        format_expr(ast.Num(math.nan))


_NAMED = """signals x, y, vx, vy
horizon 40
const vmax = 0.4
formula slow = G[0, 30] !(vx^2 + vy^2 > vmax^2)
formula near = x < 1 & y < 1
formula reach = F[1, 20] near | F[1, 20] !near
formula both = reach & slow
formula same = both
spec (both U[0, 3] near) & !slow & same
"""


def _strip(node):
    """``node`` without source positions (they differ between two texts)."""
    if dataclasses.is_dataclass(node):
        return type(node)(**{f.name: _strip(getattr(node, f.name))
                             for f in dataclasses.fields(node) if f.name != "pos"})
    if isinstance(node, tuple):
        return tuple(_strip(v) for v in node)
    return node


def test_formulas_print_with_their_names_each_once():
    spec = spec_from_text(_NAMED)
    body = format_formula(spec.formula, spec.formulas)
    assert body == "both U[0, 3] near & !slow & both"  # "same" is "both": the first name
    texts = {n: format_formula(f, spec.formulas) for n, f in spec.formulas.items()}
    assert texts["both"] == "reach & slow"
    assert texts["reach"] == "F[1, 20] near | F[1, 20] !near"
    assert texts["slow"] == "G[0, 30] !(vx^2 + vy^2 > vmax^2)"
    # written out, "near" appears five times; with names, once in its own definition
    assert format_formula(spec.formula).count("x < 1") == 5
    assert sum(t.count("x < 1") for t in [body, *texts.values()]) == 1
    # the printed definitions read back as the same spec
    head = _NAMED.split("formula slow")[0]
    again = spec_from_text(head + "".join(f"formula {n} = {t}\n" for n, t in texts.items())
                           + f"spec {body}\n")
    assert _strip(again.formula) == _strip(spec.formula)


def test_check_prints_names_in_the_formula_and_the_cbf_table():
    from stlsynth.summary import spec_summary

    s = spec_summary(spec_from_text(_NAMED))
    assert s["formula_named"] == "both U[0, 3] near & !slow & both"
    assert s["formulas"]["reach"] == "F[1, 20] near | F[1, 20] !near"
    weights = [e["description"] for e in s["cbf_layout"] if e["name"].startswith("beta")]
    assert any("weights of `reach`: one per disjunct (F[1, 20] near; F[1, 20] !near)" in d
               for d in weights), weights
    from stlsynth.semantics.layout import cbf_layout

    inlined = cbf_layout(spec_from_text(_NAMED))
    assert sum(len(e["description"]) for e in s["cbf_layout"]) < sum(len(d) for *_, d in inlined)
    assert parse_formula(s["formula"]) is not None  # the written-out text still parses
