"""Spec messages for the second try (issue 34 item 3): constants as interval bounds, and
every grammar fault of a file reported at once (golden texts)."""

from __future__ import annotations

import pytest

from stlsynth.errors import SpecError, SpecSyntaxError
from stlsynth.spec import ast, format_spec, parse_formula, parse_spec, spec_from_text
from stlsynth.spec.parser import MAX_SYNTAX_ERRORS, decl_keywords

HEAD = ("dynamics unicycle\nhorizon 30\ninit x in [0, 1], y in [0, 1], theta = 0\n"
        "region goal = 1 - (x-5)^2 - (y-5)^2\n")


def spec_errors(text: str) -> list[str]:
    with pytest.raises(SpecError) as info:
        spec_from_text(text, "t.stl")
    return [line for line in info.value.render().splitlines() if line.startswith("t.stl:")]


def syntax_errors(text: str) -> str:
    with pytest.raises(SpecSyntaxError) as info:
        parse_spec(text, "t.stl")
    return info.value.render()


# ----------------------------------------------------------------------------- constant bounds

def test_a_constant_bound_is_its_whole_number_value():
    spec = spec_from_text(HEAD + "const H = 30\nconst A = H / 3\nreward -x^2 over [1, H]\n"
                          "spec F[A,H] in(goal) & x > 0 U[0, A] in(goal)\n")
    phi = spec.formula
    assert phi.args[0] == ast.Eventually(10, 30, ast.InRegion("goal"))
    assert (phi.args[1].a, phi.args[1].b) == (0, 10)
    assert (spec.reward.start, spec.reward.end) == (1, 30)
    assert spec.needed_steps == 30


def test_a_constant_bound_prints_and_parses_back_as_a_name():
    specfile = parse_spec("const H = 3\nspec G[0, H] F[H, 4] x > 0\n")
    assert specfile.decls[1].formula.a == 0 and specfile.decls[1].formula.b == "H"
    assert "G[0, H] F[H, 4] x > 0" in format_spec(specfile)
    assert parse_spec(format_spec(specfile)) == specfile


def test_a_constant_bound_that_is_no_whole_number_is_named():
    assert spec_errors(HEAD + "const K = 2.5\nspec G[0, K] x > 0\n") == [
        't.stl:6:6: The constant "K" is 2.5, not a whole number of steps >= 0. Interval '
        "bounds are whole numbers of steps: an integer literal or a constant declared above "
        "that holds one."]


def test_an_unknown_bound_name_suggests_the_constant():
    assert spec_errors(HEAD + "const H = 30\nspec F[10, HH] in(goal)\n") == [
        't.stl:6:6: Unknown constant "HH" in an interval bound. Did you mean "H"? Interval '
        "bounds are whole numbers of steps: an integer literal or a constant declared above "
        "that holds one (declared constants: H)."]


def test_a_state_or_a_later_constant_as_a_bound():
    errs = spec_errors(HEAD + "spec F[0, x] in(goal) & G[0, H] x > 0\nconst H = 3\n")
    assert errs[0].startswith('t.stl:5:6: "x" is a state; interval bounds are whole numbers')
    assert errs[1] == ('t.stl:5:25: Constant "H" is used before it is declared (line 6). Move '
                       "its declaration above this line.")


def test_a_constant_bound_past_the_horizon_is_reported_with_its_value():
    assert spec_errors(HEAD + "const H = 40\nspec F[0, H] in(goal)\n")[0].endswith(
        'The formula looks at steps up to 40 but the horizon is 30. Raise it to "horizon 40" '
        "or shorten the intervals.")


def test_a_bound_expression_says_what_a_bound_may_be():
    msg = syntax_errors("const H = 3\nspec F[0, -H] x > 0\n").splitlines()[0]
    assert msg == ('t.stl:2:11: syntax error: unexpected "-H"; expected a whole number of steps '
                   "or a constant's name. Step counts (horizon, interval bounds) are whole "
                   "numbers, never negative.")


# ----------------------------------------------------------------------------- several faults

BROKEN = """dynamics unicycle
horizon 20
init x in [0, 1] y in [0, 1], theta = 0
region goal = 1 - (x-5)^2 -
spec F[0,10] in(goal) and G[0,20] x >= 0
reward x ≥ 1
"""


def test_every_grammar_fault_is_reported_once_in_order():
    assert syntax_errors(BROKEN) == (
        't.stl:3:18: syntax error: unexpected "y"; expected "," or a new declaration '
        f"({', '.join(decl_keywords())}).\n"
        "    init x in [0, 1] y in [0, 1], theta = 0\n"
        "                     ^\n"
        't.stl:5:1: syntax error: the declaration above line 5 is unfinished, so "spec" here '
        "was read as a name inside it. Complete the declaration above (or join the lines if "
        "this one continues it).\n"
        "    spec F[0,10] in(goal) and G[0,20] x >= 0\n"
        "    ^^^^\n"
        't.stl:5:23: syntax error: unexpected "and"; expected an operator (+ - * / ^, < <= > '
        '>=, & | -> U), a closing bracket or a new declaration. Write "&" for and.\n'
        "    spec F[0,10] in(goal) and G[0,20] x >= 0\n"
        "                          ^^^\n"
        't.stl:6:10: syntax error: unexpected "≥"; expected an operator (+ - * / ^, < <= > >=, '
        '& | -> U), a closing bracket or a new declaration. Write ">=".\n'
        "    reward x ≥ 1\n"
        "             ^")


def test_recovery_invents_no_fault_in_good_lines():
    good = "dynamics unicycle\nhorizon 20\nregion A = 1 - x^2\n    outside x^2 - 1\n"
    text = good + "spec F[0,1] in(A) &&\n" + good.replace("dynamics unicycle\n", "")
    errs = syntax_errors(text).splitlines()
    assert [e for e in errs if e.startswith("t.stl:")] == [
        't.stl:5:20: syntax error: unexpected "&"; expected an operand (a name, a number, '
        '"(", "-", "!", F, G, in(...), true or false). Write a single "&".']


def test_a_keyword_after_a_finished_declaration_is_not_blamed_on_it():
    assert syntax_errors("horizon 3\nspec\n)\n").splitlines()[0] == (
        't.stl:3:1: syntax error: unexpected ")"; expected an operand (a name, a number, "(", '
        '"-", "!", F, G, in(...), true or false).')


def test_kind_faults_wait_for_the_grammar_faults():
    # "F[1.5, 2]" is a kind fault; the grammar fault on line 2 is reported alone
    errs = syntax_errors("spec F[1.5, 2] x > 0\nhorizon x\n").splitlines()
    assert [e for e in errs if e.startswith("t.stl:")] == [
        't.stl:2:9: syntax error: unexpected "x"; expected a number. Write the number '
        "itself: a constant cannot stand here (interval bounds may name constants; the "
        "horizon may not)."]


def test_the_declaration_keywords_come_from_the_grammar():
    words = decl_keywords()
    assert words[:3] == ("dynamics", "signals", "horizon") and "require" in words
    assert {"spec", "formula", "weights", "reward", "region", "param", "init", "const"} <= set(
        words)


def test_at_most_max_syntax_errors_are_reported():
    text = "horizon x\n" * (MAX_SYNTAX_ERRORS + 5)
    errs = [e for e in syntax_errors(text).splitlines() if e.startswith("t.stl:")]
    assert len(errs) == MAX_SYNTAX_ERRORS
    assert errs[-1].startswith(f"t.stl:{MAX_SYNTAX_ERRORS}:9: ")


def test_a_name_as_the_horizon_says_only_bounds_take_constants():
    assert syntax_errors("const H = 3\nhorizon H\n").splitlines()[0].endswith(
        "a constant cannot stand here (interval bounds may name constants; the horizon may "
        "not).")


def test_a_lone_formula_reports_its_first_fault():
    with pytest.raises(SpecSyntaxError) as info:
        parse_formula("x > 0 and\nspec y", "t.stl")
    assert len(info.value.diagnostics) == 1


def test_a_bad_reward_window_bound_is_reported_alone():
    assert spec_errors(HEAD + "reward -x^2 over [1, T]\nspec F[0, 3] in(goal)\n") == [
        't.stl:5:1: Unknown constant "T" in an interval bound. Interval bounds are whole '
        "numbers of steps: an integer literal or a constant declared above that holds one "
        "(declared constants: none)."]


def test_lowering_a_parsed_formula_with_a_named_bound_asks_for_a_checked_spec():
    from stlsynth.errors import UsageError
    from stlsynth.spec import nnf

    with pytest.raises(UsageError, match='The interval bound "H" names a constant'):
        nnf.resolve(parse_formula("x > 0 U[0, H] x > 1"), states=["x"], consts={"H": 3})
