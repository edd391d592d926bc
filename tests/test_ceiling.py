"""The robustness ceiling: sound (no trajectory exceeds it, against the oracle on random
formulas), exact where it should be (boxes, discs, unions), and what train and check do
with it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import stlsynth.cli  # noqa: F401  (registers the commands)
from stlsynth.cli.app import app
from stlsynth.errors import UsageError
from stlsynth.spec import ceiling as ceil_mod
from stlsynth.spec import load_spec, nnf
from stlsynth.spec import spec_from_text as load_spec_text
from stlsynth.spec.ceiling import ceiling_and_source, check_reachable, robustness_ceiling
from stlsynth.spec.parser import parse_formula
from stlsynth.train.options import make_options
from stlsynth.train.problem import Problem
from tests import oracle
from tests.semantics_cases import STRATEGY_REGIONS
from tests.strategies import STATES, formulas


def ceiling(text: str, states=("x", "y"), **kw) -> float:
    return robustness_ceiling(nnf.resolve(parse_formula(text), states=list(states)), **kw)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(f=formulas(max_leaves=6, with_bool=True), data=st.data())
def test_no_trajectory_exceeds_the_ceiling(f, data):
    problem = nnf.resolve(f, states=list(STATES), regions=STRATEGY_REGIONS)
    top = robustness_ceiling(problem)
    steps = oracle.horizon(f) + 1
    values = st.floats(-3, 3, allow_nan=False, width=32)
    for _ in range(3):
        flat = data.draw(st.lists(values, min_size=2 * steps, max_size=2 * steps))
        trace = np.array(flat, dtype=np.float64).reshape(steps, 2).tolist()
        rob = oracle.robustness(f, trace, 0, STATES, STRATEGY_REGIONS)
        assert math.isnan(rob) or rob <= top + 1e-9, (rob, top)  # float rounding aside


@pytest.mark.parametrize("text, want", [
    ("x >= 0 & x <= 1 & y >= 0 & y <= 1", 0.5),               # a box: its half width
    ("x >= 0 & x <= 4 & y >= 0 & y <= 1", 0.5),               # the narrow side decides
    ("(x - 1)^2 + y^2 <= 0.03^2", 0.0009),                    # squared units: r^2
    ("sqrt((x - 1)^2 + y^2) <= 0.03", 0.03),                  # a distance: r
    ("abs(x) < 0.2", 0.2),
    ("F[0,3] (x >= 0 & x <= 1) | F[0,3] (x >= 5 & x <= 8)", 1.5),   # the wider box
    ("G[0,3] (x >= 0 & x <= 1) & F[0,3] (x >= 5 & x <= 8)", 0.5),
    ("(x >= 0 & x <= 1 | x >= 5 & x <= 8) & y >= 0 & y <= 2", 1.0),  # a union inside
    ("x >= 0 & x <= 2 & x + y >= 1 & x + y <= 3", 1.0),       # a tilted box (one LP)
    ("(x <= 1 & y <= 1) U[0,3] (x >= 0 & x <= 0.5)", 0.25),   # until from 0: the right
    ("(x >= 0 & x <= 0.2) U[1,3] (x >= 0 & x <= 4)", 0.1),    # from 1: the left too
    ("x >= 1", math.inf),                                     # a half-plane has none
    ("x >= 1 & x <= 0", -0.5),                                # an empty box: below 0
])
def test_exact_ceilings(text, want):
    assert ceiling(text) == pytest.approx(want, rel=1e-5, abs=1e-6)
    assert ceiling(text) >= want - 1e-12                      # never below the true sup


def test_without_lp_each_operand_is_bounded_alone_and_a_box_constrains():
    assert ceiling("x >= 0 & x <= 1", lp=False) == math.inf
    assert ceiling("x >= 0 & x <= 1", box_lo=[0.0, 0.0], box_hi=[0.8, 1.0], lp=False) == 0.8
    assert ceiling("x >= 0 & x <= 1", box_lo=[0.0, 0.0], box_hi=[0.2, 1.0]) == \
        pytest.approx(0.2, abs=1e-6)


def test_the_limiting_subformula_is_named():
    problem = nnf.resolve(parse_formula(
        "G[0,5] (x >= -5 & x <= 5) & F[0,5] (x - 1)^2 + y^2 <= 0.03^2"), states=["x", "y"])
    top, source = ceiling_and_source(problem)
    assert source.label == "(x - 1)^2 + y^2 <= 0.03^2"
    assert top == robustness_ceiling(problem) == pytest.approx(0.0009)


SPEC = """\
dynamics double_integrator
horizon 10
init x in [0, 0.1], y in [0, 0.1], vx = 0, vy = 0
formula goal = (x - 3)^2 + (y - 3)^2 <= 0.5^2
reward -(vx^2 + vy^2) over [1, 10]
spec F[5,10] goal
"""


def test_train_refuses_a_rho_above_the_ceiling(tmp_path):
    path = tmp_path / "disc.stl"
    path.write_text(SPEC)
    spec = load_spec(path)
    with pytest.raises(UsageError) as info:
        Problem(spec, make_options(spec, None, rho=0.3, iters=5))
    msg = str(info.value)
    assert "0.3 can never be met" in msg and "0.25" in msg and "sqrt" in msg
    assert "(x - 3)^2 + (y - 3)^2 <= 0.5^2" in msg
    Problem(spec, make_options(spec, None, rho=0.2, iters=5))   # below it: fine


def run_cli(*args: str):
    return CliRunner().invoke(app, list(args))


def test_cli_train_exits_2_and_check_reports_the_ceiling(tmp_path):
    path = tmp_path / "disc.stl"
    path.write_text(SPEC)
    out = tmp_path / "m.pt"
    out.write_bytes(b"keep me")
    res = run_cli("train", str(path), "--rho", "0.3", "--iters", "5", "--out", str(out))
    assert res.exit_code == 2 and "can never be met" in res.output
    assert "Traceback" not in res.output and out.read_bytes() == b"keep me"
    res = run_cli("check", str(path), "--json")
    data = json.loads(res.stdout)
    assert data["robustness_ceiling"] == pytest.approx(0.25)
    assert data["ceiling_set_by"] == "(x - 3)^2 + (y - 3)^2 <= 0.5^2"
    res = run_cli("check", str(path))
    assert "at most 0.25" in res.output


def test_a_sweep_refuses_an_unreachable_rho_before_training(tmp_path):
    from stlsynth.sweep import run_sweep

    path = tmp_path / "disc.stl"
    path.write_text(SPEC)
    with pytest.raises(UsageError, match="0.3 can never be met"):
        run_sweep(path, "0.1,0.3", "0", tmp_path / "sweep", jobs=1, plot=False)
    assert not (tmp_path / "sweep").exists()


@settings(max_examples=150, deadline=None)
@given(leaves=st.lists(st.tuples(st.integers(0, 2), st.sampled_from([-2.0, -1.0, -0.5, 0.0,
                                                                     0.5, 1.0, 3.0]),
                                 st.floats(-5, 5, allow_nan=False)), min_size=2, max_size=7),
       box=st.booleans())
def test_the_one_state_shortcut_agrees_with_the_linear_program(leaves, box):
    from stlsynth.spec.affine import Affine
    from stlsynth.spec.ceiling import _Ceiling

    conj = tuple(Affine(tuple(a if j == i else 0.0 for j in range(3)), c)
                 for i, a, c in leaves)
    lo, hi = ((-1.0, -2.0, 0.0), (1.0, 3.0, 0.5)) if box else ((-math.inf,) * 3,
                                                                (math.inf,) * 3)
    c = _Ceiling(nnf.Problem(nnf.TRUE, ("x", "y", "z"), {}), lo, hi, True)
    fast, lp = c._separable(conj), c._lp_solve(list(conj))
    assert fast == pytest.approx(lp, rel=1e-6, abs=1e-6) or fast == lp == math.inf


# ------------------------------------------------- bounded functions (issue 34, item 5)

def test_a_periodic_barrier_gets_its_true_maximum():
    # the pendulum's "up" region: the ceiling was 2.0 (cos(0.3) taken as anywhere in [-1, 1])
    assert ceiling("cos(x) - cos(0.3) >= 0") == pytest.approx(1 - math.cos(0.3), abs=1e-12)
    assert ceiling("cos(x) - cos(0.3) >= 0") >= 1 - math.cos(0.3)
    assert ceiling("G[0,3] sin(x) + 0.5*tanh(y) - 1 >= 0") == pytest.approx(0.5, abs=1e-12)
    assert ceiling("abs(sin(x)) <= 2") == pytest.approx(2.0)      # 2 - |sin x| at x = 0


@pytest.mark.parametrize("func, lo, hi, want_lo, want_hi", [
    ("cos", 0.0, 1.0, math.cos(1.0), 1.0),                 # the peak at 0 is inside
    ("cos", 0.5, 1.0, math.cos(1.0), math.cos(0.5)),       # no peak: the ends
    ("cos", 3.0, 3.5, -1.0, max(math.cos(3.0), math.cos(3.5))),   # the trough at pi
    ("sin", 0.0, 1.0, 0.0, math.sin(1.0)),
    ("sin", 1.0, 2.0, min(math.sin(1.0), math.sin(2.0)), 1.0),    # pi/2 inside
    ("sin", -100.0, 100.0, -1.0, 1.0),
    ("tan", -1.0, 1.0, math.tan(-1.0), math.tan(1.0)),      # between the poles
    ("tan", 1.0, 2.0, -math.inf, math.inf),                 # across the pole at pi/2
])
def test_function_ranges_are_exact(func, lo, hi, want_lo, want_hi):
    got = ceil_mod._call(func, [(lo, hi)])
    assert got[0] <= want_lo and got[1] >= want_hi                   # sound
    assert got == pytest.approx((want_lo, want_hi), abs=1e-12)       # and tight


@settings(max_examples=300, deadline=None)
@given(func=st.sampled_from(["sin", "cos", "tan"]), lo=st.floats(-20, 20),
       width=st.floats(0, 8))
def test_function_ranges_hold_and_are_reached_on_a_grid(func, lo, width):
    hi = lo + width
    got = ceil_mod._call(func, [(lo, hi)])
    xs = np.linspace(lo, hi, 20001)
    ys = getattr(np, func)(xs)
    assert got[0] <= ys.min() and ys.max() <= got[1]
    if math.isfinite(got[1]):                 # no pole inside: the grid comes near both ends
        slack = 1e-6 * (1 + abs(got[1]))
        assert ys.max() >= got[1] - max(slack, 1e-3 * width * (1 + abs(got[1])))


def test_an_unreachable_periodic_rho_gets_no_squared_units_hint():
    spec = load_spec_text("""dynamics pendulum
horizon 20
init theta in [-0.1, 0.1], omega = 0
region up = cos(theta) - cos(0.3)
reward -omega^2
spec G[0,20] in(up)
""")
    with pytest.raises(UsageError) as info:
        check_reachable(spec, 1.0)
    msg = str(info.value)
    assert "never be met" in msg and "0.04466" in msg and "squared" not in msg


def test_constant_parts_fold_and_a_fault_leaves_them_unbounded():
    assert ceiling("x <= 2^0.5 & x >= 0") == pytest.approx(2**0.5 / 2, abs=1e-9)
    assert ceiling("1 - x^2 - log(0 - 1) >= 0") == math.inf      # log of a negative: no bound
    assert ceiling("x^2 <= 1 - 1/(1 - 1)") == math.inf           # division by zero
