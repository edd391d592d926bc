"""Checker: the shipped specs, the Spec it builds, and golden error messages."""
# ruff: noqa: E501  (golden messages are compared line by line, as the user sees them)

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import example, given, settings

from stlsynth.errors import SpecError, UsageError
from stlsynth.spec import (
    ast,
    format_formula,
    load_spec,
    needed_steps,
    parse_formula,
    spec_from_text,
)
from stlsynth.spec.model import DEFAULT_WEIGHTS, BallSet, BoxSet, ParamRange
from tests.strategies import SPEC_HEADER, formulas

ROOT = Path(__file__).resolve().parents[1]

PLUGIN = '''
from stlsynth.dynamics.base import Dynamics, ParamInfo

class Plant(Dynamics):
    name = "plant"
    state_names = ("p", "v")
    control_names = ("a",)
    params = {"drag": ParamInfo(0.0, 0.0, 0.1), "mass": ParamInfo(1.0, 0.5, 2.0)}
    position_states = ("p",)
'''


def check_error(text: str, tmp_path: Path | None = None) -> str:
    base = tmp_path
    with pytest.raises(SpecError) as info:
        spec_from_text(text, "t.stl", base)
    return info.value.render()


def golden(text: str) -> str:
    return textwrap.dedent(text).strip("\n")


# ----------------------------------------------------------------------------- success

def test_unicycle_spec_states_the_paper_problem():
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    assert spec.dynamics == "unicycle" and spec.states == ("x", "y", "theta")
    assert spec.horizon == 20 and spec.needed_steps == 20
    assert spec.init == (BoxSet(("x", "y", "theta"), (0.6, 0.6, 2 * math.pi / 5),
                                (1.4, 1.4, 3 * math.pi / 5)),)
    assert spec.params == (ParamRange("delta", -0.01, 0.01),)
    assert (spec.reward.discount, spec.reward.start, spec.reward.end) == (0.9, 1, 20)
    assert spec.weights == "squared"
    assert format_formula(spec.formula) == \
        "(F[1, 10] in(E1) | F[1, 10] in(E2)) & G[1, 20] !in(E3)"
    assert sorted(spec.regions) == ["E1", "E2", "E3"]
    assert spec.regions["E3"].outside is not None and spec.regions["E1"].outside is None
    assert spec.consts["pi"] == math.pi


def test_quadrotor_spec_states_the_paper_problem():
    spec = load_spec(ROOT / "specs" / "quadrotor.stl")
    assert spec.states == ("x", "y", "z", "vx", "vy", "vz")
    assert spec.init == (BallSet(("x", "y", "z", "vx", "vy", "vz"),
                                 (0.025, 0.025, 0, 0, 0, 0), 0.0125),)
    assert spec.weights == "softmax" and spec.needed_steps == 20
    assert spec.params == (ParamRange("delta", -0.01, 0.01),)
    assert spec.consts["r2"] == 0.00023438


def test_named_formulas_are_inlined():
    spec = spec_from_text("signals x\nhorizon 5\nformula up = x > 0\nformula both = up & "
                          "F[0,2] up\nspec G[0,3] both")
    assert spec.formula == parse_formula("G[0,3] (x > 0 & F[0,2] x > 0)")
    assert spec.needed_steps == 5 and spec.dynamics is None and spec.init == ()


def test_defaults_and_fixed_values(tmp_path):
    (tmp_path / "plant.py").write_text(PLUGIN)
    spec = spec_from_text("dynamics plant.py:Plant\nhorizon 4\nconst v0 = 2*3\n"
                          "init p in [0, 1], v = v0\nparam mass = 1.5\nreward p\n"
                          "spec F[0,4] p > 1", "t.stl", tmp_path)
    assert spec.states == ("p", "v")
    assert spec.init == (BoxSet(("p", "v"), (0.0, 6.0), (1.0, 6.0)),)
    assert dict(spec.fixed_params) == {"mass": 1.5} and spec.params == ()
    assert (spec.reward.discount, spec.reward.start, spec.reward.end) == (1.0, 0, 4)
    assert spec.weights == DEFAULT_WEIGHTS and spec.consts["v0"] == 6.0


@pytest.mark.parametrize("text, need", [
    ("x > 0", 0), ("F[2,7] x > 0", 7), ("G[1,3] F[0,4] x > 0", 7),
    ("x > 0 U[1,4] F[0,2] x > 0", 6), ("F[0,1] x > 0 | G[0,9] x > 0", 9),
    ("F[0,3] x > 0 -> G[0,2] x > 0", 3),
    # issue 12: constants fold first, as in the semantics (was 5 here, 0 in nnf.horizon)
    ("!F[0,5] true", 0), ("G[0,5] true", 0), ("x > 0 U[2,5] true", 1),
])
def test_needed_steps(text, need):
    assert needed_steps(parse_formula(text)) == need


def test_check_does_not_import_torch():
    code = ("import sys; from stlsynth.spec import load_spec; "
            f"load_spec({str(ROOT / 'specs' / 'unicycle.stl')!r}); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- golden errors

def test_golden_unicycle_faults():
    text = """\
dynamics unicycle
horizon 20
init x in [1.4, 0.6], y in [0.6, 1.4], thta in [0, 1]
param dlta in [-0.01, 0.01]
region E1 = 1 - (xx-2)^2
reward exp(x, y) discount 1.5 over [1, 25]
weights sqared
formula a = F[5,2] in(E2) | b
formula b = x
spec a & G[1,30] !in(E1) & foo(x) > 0
spec true
"""
    assert check_error(text) == golden('''
        t.stl:3:1: No initial set for the state theta: add "theta in [lo, hi]" (or "= value") to an init line.
            init x in [1.4, 0.6], y in [0.6, 1.4], thta in [0, 1]
            ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
        t.stl:3:6: Empty initial interval for "x": 1.4 > 0.6. Write [low, high].
            init x in [1.4, 0.6], y in [0.6, 1.4], thta in [0, 1]
                 ^^^^^^^^^^^^^^^
        t.stl:3:40: Unknown state "thta" in init. Did you mean "theta"? States of unicycle: x, y, theta.
            init x in [1.4, 0.6], y in [0.6, 1.4], thta in [0, 1]
                                                   ^^^^^^^^^^^^^^
        t.stl:4:1: Dynamics "unicycle" has no parameter "dlta". Did you mean "delta"? Its parameters: delta.
            param dlta in [-0.01, 0.01]
            ^^^^^^^^^^^^^^^^^^^^^^^^^^^
        t.stl:5:18: Unknown name "xx". Did you mean "x"? States: x, y, theta; constants: pi, e.
            region E1 = 1 - (xx-2)^2
                             ^^
        t.stl:6:1: The reward window [1, 25] lies outside the horizon [0, 20]; use steps between 0 and 20.
            reward exp(x, y) discount 1.5 over [1, 25]
            ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
        t.stl:6:8: "exp" takes 1 argument, got 2.
            reward exp(x, y) discount 1.5 over [1, 25]
                   ^^^^^^^^^
        t.stl:6:27: The discount must lie in (0, 1], got 1.5.
            reward exp(x, y) discount 1.5 over [1, 25]
                                      ^^^
        t.stl:7:1: Unknown weight form "sqared". Did you mean "squared"? Use one of squared, softmax, boltzmann, lse (docs/semantics.md, "Weight forms").
            weights sqared
            ^^^^^^^^^^^^^^
        t.stl:8:13: Empty interval [5, 2]: the first bound must not exceed the second. Write [2, 5]?
            formula a = F[5,2] in(E2) | b
                        ^^^^^^^^^^^^^
        t.stl:8:20: Unknown region "E2". Regions: E1.
            formula a = F[5,2] in(E2) | b
                               ^^^^^^
        t.stl:8:29: Formula "b" is used before it is declared (line 9). Move its declaration above this line.
            formula a = F[5,2] in(E2) | b
                                        ^
        t.stl:9:13: "x" is a state, not a formula. Compare it with a number, e.g. "x > 0".
            formula b = x
                        ^
        t.stl:10:6: The formula looks at steps up to 30 but the horizon is 20. Raise it to "horizon 30" or shorten the intervals.
            spec a & G[1,30] !in(E1) & foo(x) > 0
                 ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
        t.stl:10:28: Unknown function "foo". Functions: exp, log, sqrt, sin, cos, tan, tanh, abs, min, max.
            spec a & G[1,30] !in(E1) & foo(x) > 0
                                       ^^^^^^
        t.stl:11:1: Duplicate "spec" declaration; the first is at line 10. Keep one.
            spec true
            ^^^^^^^^^
        ''')


def test_golden_missing_declarations():
    assert check_error("# nothing but a comment\n") == golden('''
        t.stl: Missing "dynamics NAME" (a control problem, e.g. "dynamics unicycle") or "signals a, b, ..." (monitoring recorded traces).
        t.stl: Missing "horizon": say how many steps a trajectory has, e.g. "horizon 20" (steps 0..20).
        t.stl: Missing "spec": state the formula to satisfy, e.g. "spec G[0, 10] x > 0".
        ''')


def test_golden_unknown_dynamics():
    msg = check_error("dynamics unicycel\nhorizon 5\nspec x > 0")
    assert msg.splitlines()[0].startswith(
        't.stl:1:1: Unknown dynamics "unicycel". Did you mean "unicycle"? Available: ')
    assert msg.splitlines()[1:] == ["    dynamics unicycel", "    " + "^" * 17]
    assert msg.count("t.stl:") == 1  # no cascade of unknown state names


def test_golden_missing_init_and_ball_faults():
    text = "dynamics unicycle\nhorizon 5\nspec x > 0\n"
    assert check_error(text) == golden('''
        t.stl: Missing "init": give an initial set for the states x, y, theta, e.g. "init x in [0, 1], y in [0, 1], theta in [0, 1]".
        ''')
    text = ("dynamics unicycle\nhorizon 5\ninit ball(x, y) center [0, 0, 1] radius -1\n"
            "init theta = 0, x = 1\nspec x > 0\n")
    assert check_error(text) == golden('''
        t.stl:3:1: The ball is over 2 states but its centre has 3 coordinates; give one per state.
            init ball(x, y) center [0, 0, 1] radius -1
            ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^
        t.stl:3:41: The radius must be positive, got -1.0.
            init ball(x, y) center [0, 0, 1] radius -1
                                                    ^^
        t.stl:4:17: State "x" already has an initial set (line 3); give each state exactly one.
            init theta = 0, x = 1
                            ^^^^^
        ''')


def test_golden_signals_spec_faults():
    text = ("signals a, b, a, F\nhorizon 3\ninit a in [0, 1]\nparam k = 1\n"
            "const c = a + 1\nconst pi = 3\nregion R = a\nregion R = b\nformula R = in(R)\n"
            "spec R & c > 0 & in(Q) & G[0,3] log(-1) > d\n")
    assert check_error(text) == golden('''
        t.stl:1:1: Signal "a" is listed twice.
            signals a, b, a, F
            ^^^^^^^^^^^^^^^^^^
        t.stl:1:1: "F" is a reserved word of the formula syntax and cannot name a signal. Choose another name.
            signals a, b, a, F
            ^^^^^^^^^^^^^^^^^^
        t.stl:3:1: A "signals" spec monitors recorded traces and has no initial set; remove this "init" line (or declare "dynamics" instead of "signals").
            init a in [0, 1]
            ^^^^^^^^^^^^^^^^
        t.stl:4:1: A "signals" spec has no dynamics parameters; remove this "param" line (or declare "dynamics").
            param k = 1
            ^^^^^^^^^^^
        t.stl:5:11: A constant value cannot depend on the state "a"; use numbers and constants here.
            const c = a + 1
                      ^
        t.stl:6:1: "pi" is a built-in constant; choose another name for the constant.
            const pi = 3
            ^^^^^^^^^^^^
        t.stl:8:1: Duplicate name "R": a region of that name is declared at line 7. Rename one of them.
            region R = b
            ^^^^^^^^^^^^
        t.stl:10:18: Unknown region "Q". Regions: R.
            spec R & c > 0 & in(Q) & G[0,3] log(-1) > d
                             ^^^^^
        t.stl:10:33: Cannot evaluate "log" here (math domain error).
            spec R & c > 0 & in(Q) & G[0,3] log(-1) > d
                                            ^^^^^^^
        t.stl:10:43: Unknown name "d". States: a, b, F; constants: pi, e, c.
            spec R & c > 0 & in(Q) & G[0,3] log(-1) > d
                                                      ^
        ''')


def test_golden_names_used_before_declaration():
    text = "signals x\nhorizon 3\nregion A = x - k\nconst k = 1\nspec in(B) & x > k\n" \
           "region B = x\n"
    assert check_error(text) == golden('''
        t.stl:3:16: Constant "k" is used before it is declared (line 4). Move its declaration above this line.
            region A = x - k
                           ^
        t.stl:5:6: Region "B" is used before it is declared (line 6). Move its declaration above this line.
            spec in(B) & x > k
                 ^^^^^
        ''')


def test_rejected_declaration_is_not_reported_as_declared_later():
    text = "signals x\nhorizon 3\nregion F = x\nspec in(F)\n"
    assert check_error(text) == golden('''
        t.stl:3:1: "F" is a reserved word of the formula syntax and cannot name a region. Choose another name.
            region F = x
            ^^^^^^^^^^^^
        t.stl:4:6: Unknown region "F". Regions: none.
            spec in(F)
                 ^^^^^
        ''')


def test_golden_recursive_formula_and_const_math():
    text = "signals x\nhorizon 3\nconst z = 1/0\nconst w = sqrt(0 - 1)\n" \
           "formula A = F[0,1] A\nspec A | B\n"
    assert check_error(text) == golden('''
        t.stl:3:11: Division by zero in a constant expression.
            const z = 1/0
                      ^^^
        t.stl:4:11: Cannot evaluate "sqrt" here (math domain error).
            const w = sqrt(0 - 1)
                      ^^^^^^^^^^^
        t.stl:5:20: Formula "A" refers to itself; named formulas cannot be recursive.
            formula A = F[0,1] A
                               ^
        t.stl:6:10: Unknown formula "B". Named formulas: A.
            spec A | B
                     ^
        ''')


def test_golden_dynamics_and_signals_together(tmp_path):
    (tmp_path / "plant.py").write_text(PLUGIN)
    text = ("dynamics plant.py:Plant\nsignals a\nhorizon 3\ninit p in [0, 1], v = 0\n"
            "param drag in [0.1, 0]\nparam mass = 1\nparam mass = 2\nspec p > 0\n")
    assert check_error(text, tmp_path) == golden('''
        t.stl:2:1: A spec declares either "dynamics" (a control problem) or "signals" (monitoring recorded traces), not both. Remove one.
            signals a
            ^^^^^^^^^
        t.stl:5:1: Empty range for parameter "drag": 0.1 > 0.0. Write [low, high].
            param drag in [0.1, 0]
            ^^^^^^^^^^^^^^^^^^^^^^
        t.stl:7:1: Parameter "mass" is declared twice (first at line 6); keep one.
            param mass = 2
            ^^^^^^^^^^^^^^
        ''')


def test_golden_constant_parts_that_cannot_be_evaluated():
    text = ("signals x\nhorizon 3\nconst c = 2\nregion A = x - log(c - 3) + 1/(c-2)\n"
            "reward sqrt(x) * (1 + 0^-1)\nspec x > exp(1000) | x > -sqrt(4)\n")
    assert check_error(text) == golden('''
        t.stl:4:16: Cannot evaluate "log" here (math domain error).
            region A = x - log(c - 3) + 1/(c-2)
                           ^^^^^^^^^^
        t.stl:4:29: Division by zero in a constant expression.
            region A = x - log(c - 3) + 1/(c-2)
                                        ^^^^^^^
        t.stl:5:23: Division by zero in a constant expression.
            reward sqrt(x) * (1 + 0^-1)
                                  ^^^^
        t.stl:6:10: "exp" here overflows: its value is too large for a floating-point number (beyond about 1.8e308). Use smaller numbers.
            spec x > exp(1000) | x > -sqrt(4)
                     ^^^^^^^^^
        ''')


def test_golden_state_divided_by_a_constant_zero():
    # "x / 0" checked fine and gave inf/NaN robustness at run time
    text = "signals x, y\nhorizon 3\nconst c = 1 - 1\nspec x / (2*c) > 1 & y / 0.5 > 0\n"
    assert check_error(text) == golden('''
        t.stl:4:6: Division by zero: the divisor is always 0, so this expression is never a number.
            spec x / (2*c) > 1 & y / 0.5 > 0
                 ^^^^^^^^^
        ''')


def test_plugin_states_must_not_shadow_the_language(tmp_path):
    (tmp_path / "bad.py").write_text(PLUGIN.replace('("p", "v")', '("p", "e")'))
    msg = check_error("dynamics bad.py:Plant\nhorizon 3\ninit p = 0, e = 0\nspec p > 0",
                      tmp_path)
    assert msg.splitlines()[0] == ('t.stl:1:1: Dynamics "bad.py:Plant" names a state e, a '
                                   "reserved word or built-in constant of the spec language; "
                                   "rename it in the plugin.")


def test_plugin_file_errors_are_located(tmp_path):
    msg = check_error("dynamics nothere.py:Plant\nhorizon 3\nspec true", tmp_path)
    assert msg.startswith('t.stl:1:1: Dynamics file "nothere.py" not found')


def test_load_spec_file_errors(tmp_path):
    with pytest.raises(UsageError, match="not found"):
        load_spec(tmp_path / "missing.stl")
    with pytest.raises(UsageError, match="is a folder"):
        load_spec(tmp_path)
    (tmp_path / "bin.stl").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(UsageError, match="not UTF-8"):
        load_spec(tmp_path / "bin.stl")


def test_spec_keeps_source_and_filename(tmp_path):
    path = tmp_path / "m.stl"
    path.write_text("signals x\nhorizon 1\nspec x > 0\n")
    spec = load_spec(path)
    assert spec.source == path.read_text() and spec.filename == str(path)
    assert spec.formula == ast.Compare(">", ast.Name("x"), ast.Num(0))


@settings(max_examples=100, deadline=None)
@given(formulas(max_leaves=6, with_bool=True))
def test_random_formulas_check_and_need_exactly_their_steps(phi):
    need = needed_steps(phi)
    text = SPEC_HEADER.format(horizon=max(need, 1)) + f"spec {format_formula(phi)}\n"
    spec = spec_from_text(text)
    assert spec.formula == phi and spec.needed_steps == need
    if need > 1:
        short = SPEC_HEADER.format(horizon=need - 1) + f"spec {format_formula(phi)}\n"
        with pytest.raises(SpecError) as info:
            spec_from_text(short)
        (diag,) = info.value.diagnostics
        assert diag.message.startswith(f"The formula looks at steps up to {need} but the "
                                       f"horizon is {need - 1}.")


@settings(max_examples=150, deadline=None)
@given(formula=formulas())
@example(formula=ast.Until(0, 0, ast.Eventually(0, 2, ast.InRegion("A")),
                           ast.Compare("<", ast.Num(0.0), ast.Num(0.0))))  # U[0,0] counted l
def test_needed_steps_agrees_with_the_semantics_horizon(formula):
    """The checker's step count and the lowering's horizon are the same number (regression:
    the checker once counted ``l U[a,b] r`` as ``b + max(...)``, one step too many)."""
    from stlsynth.semantics.nnf import horizon, to_nnf
    from stlsynth.spec.ast import Name
    from stlsynth.spec.model import Region

    regions = {"A": Region("A", Name("x")), "B": Region("B", Name("x"), Name("y"))}
    assert needed_steps(formula) == horizon(to_nnf(formula, regions))


# ----------------------------------------------------------------------------- nesting depth
# 3000 levels raised RecursionError ("internal error"); the limit keeps every later stage
# (inlining, lowering, printing) inside Python's recursion limit.

_HEAD = "signals x, y\nhorizon 3\n"


@pytest.mark.parametrize("body", [
    "spec " + "(" * 3000 + "x > 0" + ")" * 3000,
    "spec " + "!" * 3000 + "x > 0",
    "spec " + "F[0,0] " * 3000 + "x > 0",
    "spec x" + " + 1" * 3000 + " > 0",
], ids=["parentheses", "negations", "eventually", "sum"])
def test_runaway_nesting_is_a_located_error(body):
    msg = check_error(_HEAD + body)
    assert msg.startswith("t.stl:3:1: This line nests too deeply to be read: stlsynth reads "
                          "a few hundred levels of nesting at most (parentheses")


def test_nesting_past_the_limit_after_parsing_is_refused():
    msg = check_error(_HEAD + "region R = x" + " + 1" * 250 + "\nspec in(R)\n")
    assert msg.startswith("t.stl:3:1: This declaration nests too deeply")


def test_named_formulas_deep_when_inlined_are_refused_once():
    lines = ["formula A0 = x > 0"] + [f"formula A{i} = !A{i - 1}" for i in range(1, 260)]
    msg = check_error(_HEAD + "\n".join(lines) + "\nspec A259 & y > 0\n")
    assert msg.count("nests too deeply") == 1
    assert msg.startswith("t.stl:202:1: This formula, with the named formulas it uses written "
                          "out, nests too deeply")


def test_nesting_at_the_limit_checks_and_evaluates():
    import torch

    from stlsynth.semantics.exact import exact_robustness
    from stlsynth.semantics.smooth import SmoothCBF

    lines = ["formula A0 = x > 0"] + [f"formula A{i} = {'!' if i % 2 else 'G[0,1]'} A{i - 1}"
                                      for i in range(1, 198)]
    spec = spec_from_text(_HEAD.replace("horizon 3", "horizon 100") + "\n".join(lines)
                          + "\nspec A197 & y" + " + 1" * 190 + " > 0\n", "t.stl")
    traj = torch.rand(4, 101, 2, dtype=torch.float64)
    exact = exact_robustness(spec)(traj)
    assert bool((SmoothCBF(spec).double()(traj) <= exact + 1e-9).all())


def test_utf8_bom_is_not_a_syntax_error(tmp_path):
    # Windows editors start UTF-8 files with a BOM; it was reported as an unexpected "\ufeff"
    path = tmp_path / "bom.stl"
    path.write_bytes(b"\xef\xbb\xbf" + (ROOT / "specs" / "unicycle.stl").read_bytes())
    spec = load_spec(path)
    assert spec.formula == load_spec(ROOT / "specs" / "unicycle.stl").formula
    assert not spec.source.startswith("\ufeff")


def test_absurd_horizon_is_refused_quickly():
    # horizon 1e8 checked in 90 s (a string per beta entry) and simulated for hours
    msg = check_error("signals x\nhorizon 100000000\nspec F[0,100000000] x > 0\n")
    assert msg.startswith("t.stl:2:1: A horizon of 100000000 steps is more than stlsynth "
                          "handles (at most 1,000,000")


def test_a_spec_with_declaration_errors_does_not_import_its_plugin(tmp_path):
    marker = tmp_path / "imported"
    (tmp_path / "plant.py").write_text(f"open({str(marker)!r}, 'w').close()\n" + PLUGIN)
    text = ("dynamics plant.py:Plant\nhorizon 3\nhorizon 4\ninit p in [0, 1], v = 0\n"
            "reward p\nspec F[0,3] p > 1\n")
    message = check_error(text, tmp_path)
    assert 'Duplicate "horizon" declaration' in message
    assert 'The plugin "plant.py:Plant" was not imported because of the errors above' in message
    assert not marker.exists()
    # fixed, the same spec imports it
    spec = spec_from_text(text.replace("horizon 4\n", ""), "t.stl", tmp_path)
    assert spec.states == ("p", "v") and marker.exists()
