"""Parser: precedence, associativity, declarations, positions and syntax errors."""

from __future__ import annotations

import pytest

from stlsynth.errors import SourcePos, SpecSyntaxError
from stlsynth.spec import ast, parse_expr, parse_formula, parse_spec
from stlsynth.spec.ast import (
    Always,
    And,
    BinOp,
    BoolConst,
    Call,
    Compare,
    Eventually,
    Implies,
    InRegion,
    Name,
    Neg,
    Not,
    Num,
    Or,
    Ref,
    Until,
)

x, y = Name("x"), Name("y")
a, b, c = Ref("a"), Ref("b"), Ref("c")


def syntax_error(text: str) -> str:
    with pytest.raises(SpecSyntaxError) as info:
        parse_spec(text, "t.stl")
    return info.value.render()


# ----------------------------------------------------------------------------- arithmetic

@pytest.mark.parametrize("text, tree", [
    ("1 + 2 * 3", BinOp("+", Num(1), BinOp("*", Num(2), Num(3)))),
    ("1 - 2 - 3", BinOp("-", BinOp("-", Num(1), Num(2)), Num(3))),
    ("8 / 4 / 2", BinOp("/", BinOp("/", Num(8), Num(4)), Num(2))),
    ("2^3^2", BinOp("^", Num(2), BinOp("^", Num(3), Num(2)))),
    ("-x^2", Neg(BinOp("^", x, Num(2)))),
    ("-2^2", Neg(BinOp("^", Num(2), Num(2)))),
    ("2^-1", BinOp("^", Num(2), Num(-1))),
    ("-2", Num(-2)),
    ("-(2)", Neg(Num(2))),
    ("--x", Neg(Neg(x))),
    ("x - -1", BinOp("-", x, Num(-1))),
    ("2*pi/5", BinOp("/", BinOp("*", Num(2), Name("pi")), Num(5))),
    ("1.5e-3 + .5 + 2. + 1E4", BinOp("+", BinOp("+", BinOp("+", Num(0.0015), Num(0.5)),
                                                    Num(2.0)), Num(1e4))),
    ("max(x, y, 1)", Call("max", (x, y, Num(1)))),
    ("exp(-(x-8)^2/36)", Call("exp", (BinOp("/", Neg(BinOp("^", BinOp("-", x, Num(8)),
                                                               Num(2))), Num(36)),))),
])
def test_arithmetic_precedence(text, tree):
    assert parse_expr(text) == tree


# ----------------------------------------------------------------------------- formulas

@pytest.mark.parametrize("text, tree", [
    ("a & b & c", And((a, b, c))),
    ("(a & b) & c", And((And((a, b)), c))),
    ("a | b & c", Or((a, And((b, c))))),
    ("a -> b -> c", Implies(a, Implies(b, c))),
    ("(a -> b) -> c", Implies(Implies(a, b), c)),
    ("a | b -> c", Implies(Or((a, b)), c)),
    ("a U[0,5] b & c", And((Until(0, 5, a, b), c))),
    ("a U[0,1] b U[2,3] c", Until(0, 1, a, Until(2, 3, b, c))),
    ("F[0,2] a U[1,3] b", Until(1, 3, Eventually(0, 2, a), b)),
    ("!a & b", And((Not(a), b))),
    ("!!a", Not(Not(a))),
    ("G[0,10] F[0,5] in(E)", Always(0, 10, Eventually(0, 5, InRegion("E")))),
    ("!x > 0", Not(Compare(">", x, Num(0)))),
    ("x - 3 >= 0 & abs(y) < 0.5", And((Compare(">=", BinOp("-", x, Num(3)), Num(0)),
                                        Compare("<", Call("abs", (y,)), Num(0.5))))),
    ("(x + 1) * 2 <= y", Compare("<=", BinOp("*", BinOp("+", x, Num(1)), Num(2)), y)),
    ("true | false", Or((BoolConst(True), BoolConst(False)))),
    ("((a))", a),
    ("(F[1,10] in(E1) | F[1,10] in(E2)) & G[1,20] !in(E3)",
     And((Or((Eventually(1, 10, InRegion("E1")), Eventually(1, 10, InRegion("E2")))),
          Always(1, 20, Not(InRegion("E3")))))),
])
def test_formula_precedence(text, tree):
    assert parse_formula(text) == tree


def test_keywords_are_names_where_no_keyword_fits():
    # declaration keywords may name things (the lexer is contextual); formula words may not
    f = parse_spec("signals horizon, over\nconst radius = 2\nspec horizon > radius")
    assert f.decls[0] == ast.SignalsDecl(("horizon", "over"))
    assert f.decls[2].formula == Compare(">", Name("horizon"), Name("radius"))


def test_all_declarations():
    text = """\
dynamics "my dir/model.py:Plant"   # a quoted target
horizon 20
const k = 2
init x in [0, 1], y = -k
init sphere(p, q) center [0, 1] radius 0.5
param delta = 0.01
param gain in [1, 2]
region A = x outside -x
reward x discount 0.9 over [1, 20]
reward y
weights softmax
formula r = F[0,1] in(A)
spec r
"""
    d = parse_spec(text).decls
    assert d[0] == ast.DynamicsDecl("my dir/model.py:Plant")
    assert d[1] == ast.HorizonDecl(20)
    assert d[2] == ast.ConstDecl("k", Num(2))
    assert d[3] == ast.InitBox((ast.Interval("x", Num(0), Num(1)),
                                ast.Interval("y", Neg(Name("k")), Neg(Name("k")), fixed=True)))
    assert d[4] == ast.InitBall(("p", "q"), (Num(0), Num(1)), Num(0.5), surface=True)
    assert d[5] == ast.ParamDecl(ast.Interval("delta", Num(0.01), Num(0.01), fixed=True))
    assert d[6] == ast.ParamDecl(ast.Interval("gain", Num(1), Num(2)))
    assert d[7] == ast.RegionDecl("A", x, Neg(x))
    assert d[8] == ast.RewardDecl(x, Num(0.9), (1, 20))
    assert d[9] == ast.RewardDecl(y)
    assert d[10] == ast.WeightsDecl("softmax")
    assert d[11] == ast.FormulaDecl("r", Eventually(0, 1, InRegion("A")))
    assert d[12] == ast.SpecDecl(Ref("r"))


def test_dynamics_targets():
    for target in ("unicycle", "pkg.mod:Name", "path/to/file.py:Name", "../up/f.py:K"):
        assert parse_spec(f"dynamics {target}").decls[0].name == target


def test_newlines_are_whitespace():
    one = parse_spec("region E3 = 1 - x outside 2 - x")
    two = parse_spec("region E3 = 1 - x\n    outside 2 - x   # comment\n")
    assert one == two


def test_positions_on_nodes():
    f = parse_spec("horizon 3\nspec F[0,2] x > 1 & in(A)")
    spec = f.decls[1]
    assert spec.pos == SourcePos(2, 1, 26)
    conj = spec.formula
    assert conj.pos == SourcePos(2, 6, 26)
    ev, region = conj.args
    assert ev.pos == SourcePos(2, 6, 18)
    assert ev.arg.left.pos == SourcePos(2, 13, 14)
    assert region.pos == SourcePos(2, 21, 26)


# ----------------------------------------------------------------------------- syntax errors

def test_error_expected_number():
    assert syntax_error("horizon x") == (
        't.stl:1:9: syntax error: unexpected "x"; expected a number. Write the number '
        "itself: a constant cannot stand here (interval bounds may name constants; the "
        "horizon may not).\n"
        "    horizon x\n"
        "            ^")


def test_error_negative_bound_shows_only_the_number():
    # the catch-all dynamics-name token used to swallow "-1,10]" into the message
    assert syntax_error("horizon 3\nspec F[-1,10] x > 0") == (
        't.stl:2:8: syntax error: unexpected "-1"; expected a whole number of steps or a '
        "constant's name. Step counts (horizon, interval bounds) are whole numbers, never "
        "negative.\n"
        "    spec F[-1,10] x > 0\n"
        "           ^^")


@pytest.mark.parametrize("text, hint", [
    ("spec x ≥ 1", 'Write ">=".'),
    ("spec ¬(x > 1)", 'Write "!" for not.'),
    ("spec x > 0 ∧ y > 0", 'Write "&" for and.'),
    ("const α = 1", "Names and operators are ASCII"),
])
def test_error_unicode_symbols_get_the_ascii_spelling(text, hint):
    assert hint in syntax_error(text).splitlines()[0]


def test_error_missing_window():
    assert syntax_error("horizon 3\nspec F in(A)") == (
        't.stl:2:8: syntax error: unexpected keyword "in"; expected "[".\n'
        "    spec F in(A)\n"
        "           ^^")


def test_error_word_operators_get_a_hint():
    msg = syntax_error("spec x > 0 and y > 0")
    assert msg.startswith('t.stl:1:12: syntax error: unexpected "and"; expected an operator')
    assert msg.splitlines()[0].endswith('Write "&" for and.')
    assert msg.splitlines()[2] == "               ^^^"


def test_error_equality():
    msg = syntax_error("spec x == 1")
    assert "There is no equality" in msg and msg.splitlines()[0].startswith("t.stl:1:8:")


def test_error_end_of_file_points_after_the_last_code():
    msg = syntax_error("horizon 3\nspec x &   # comment\n\n")
    assert msg == ("t.stl:2:9: syntax error: unexpected end of file; expected an operand (a "
                   'name, a number, "(", "-", "!", F, G, in(...), true or false).\n'
                   "    spec x &   # comment\n"
                   "            ^")


def test_error_bad_character():
    assert syntax_error("horizon 3 @").startswith(
        't.stl:1:11: syntax error: unexpected "@"; expected a new declaration (dynamics, ')
    assert syntax_error('"unterminated').startswith(
        "t.stl:1:1: syntax error: unexpected character '\"'; expected a new declaration")


def test_error_doubled_operator_gets_a_hint():
    msg = syntax_error("spec x > 0 && y > 0")
    assert msg.startswith('t.stl:1:13: syntax error: unexpected "&"; expected an operand')
    assert msg.splitlines()[0].endswith('Write a single "&".')


def test_kind_errors_are_collected():
    msg = syntax_error("spec x + 1\nregion A = x > 1\nspec F[1.5, 2] a & (a | b) + 1")
    lines = msg.splitlines()
    assert lines[0] == ('t.stl:1:6: The spec must be a formula, but "x + 1" is an arithmetic '
                        'expression. Compare it with a number, e.g. "x + 1 >= 0".')
    assert lines[3] == ("t.stl:2:12: A region's inside barrier must be an arithmetic expression,"
                        ' but "x > 1" is a formula. A region or reward is a plain expression'
                        " (a region's barrier is >= 0 inside): write e.g. \"x - 1\" instead of "
                        "a comparison.")
    assert lines[6] == ('t.stl:3:8: An interval bound must be a whole number of steps (an '
                        'integer literal such as 10 or a constant holding one), not "1.5".')
    assert lines[9].startswith('t.stl:3:21: An operand of "+" must be an arithmetic expression,'
                               ' but "a | b" is a formula.')
    assert len(lines) == 12


def test_bad_init_kind():
    msg = syntax_error("init cube(x) center [0] radius 1")
    assert msg.startswith('t.stl:1:6: "init cube(...)" is not an initial set')


def test_error_huge_number():
    assert "too large" in syntax_error("const a = 1e999")


def test_parse_errors_carry_no_lark_traceback():
    with pytest.raises(SpecSyntaxError) as info:
        parse_spec("spec (x > 0")
    assert info.value.__cause__ is None and info.value.__suppress_context__
