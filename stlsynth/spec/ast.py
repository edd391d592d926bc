"""The spec AST: frozen, slotted dataclasses with no semantics attached.

Every node carries an optional source position ``pos`` that is excluded from equality, so
``parse(print(ast)) == ast`` compares structure only. Semantics live elsewhere
(``stlsynth.semantics``), as dispatch over these node types.

Three layers:

* arithmetic expressions (:data:`Expr`) over state names, constants and numbers;
* formulas (:data:`Formula`), the STL operators as written by the user (sugar included:
  ``->``, named sub-formula references, ``!`` anywhere);
* declarations (:data:`Decl`) making up a :class:`SpecFile`.

Time intervals are discrete and inclusive: ``F[a,b]`` looks at steps ``t+a .. t+b``. A bound
is an int, or, as parsed, the name of a constant (:data:`Bound`); the checker replaces the
names by their whole-number values, so a checked spec's windows hold ints only.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field

from stlsynth.errors import SourcePos

_POS = dict(default=None, compare=False, repr=False, hash=False)

# --------------------------------------------------------------------------- expressions


@dataclass(frozen=True, slots=True)
class Num:
    """A numeric literal."""

    value: float
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Name:
    """A state name, signal name, named constant or ``pi``."""

    id: str
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Neg:
    """Unary minus."""

    arg: Expr
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class BinOp:
    """``left op right`` with op one of ``+ - * / ^``."""

    op: str
    left: Expr
    right: Expr
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Call:
    """``func(args...)``; func in :data:`FUNCTIONS`."""

    func: str
    args: tuple[Expr, ...]
    pos: SourcePos | None = field(**_POS)


Expr = Num | Name | Neg | BinOp | Call

#: The one function table: name -> (arity (None: one or more arguments), its value on
#: floats). The checker folds constant expressions with it; the lowering
#: (:mod:`stlsynth.semantics.expr`) applies ``torch.<name>`` to tensors (``min``/``max``:
#: ``torch.minimum``/``maximum``) and folds constant arguments with it. A new function is
#: one line here (``tests/test_function_table.py`` checks both sides agree).
FUNCTION_TABLE: dict[str, tuple[int | None, Callable[..., float]]] = {
    "exp": (1, math.exp), "log": (1, math.log), "sqrt": (1, math.sqrt), "sin": (1, math.sin),
    "cos": (1, math.cos), "tan": (1, math.tan), "tanh": (1, math.tanh), "abs": (1, abs),
    "min": (None, lambda *v: min(v)), "max": (None, lambda *v: max(v)),
}
#: Functions allowed in expressions, with their arity (None: one or more arguments).
FUNCTIONS: dict[str, int | None] = {name: arity for name, (arity, _) in FUNCTION_TABLE.items()}
#: Functions of :data:`FUNCTION_TABLE` that are never +-inf at finite arguments (``exp``
#: overflows, ``log`` has -inf at 0, ``tan`` poles; ``sqrt`` of a negative is NaN, not inf).
FINITE_FUNCTIONS = frozenset({"sqrt", "sin", "cos", "tanh", "abs", "min", "max"})
#: Binary operators of expressions and their value on floats (constant folding).
BINARY_OPS: dict[str, Callable[[float, float], float]] = {
    "+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv,
    "^": operator.pow,
}

#: Built-in constants usable in every expression.
BUILTIN_CONSTANTS: dict[str, float] = {"pi": 3.141592653589793, "e": 2.718281828459045}


def never_infinite(expr: Expr) -> bool:
    """Whether ``expr`` is finite (or NaN, never +-inf) wherever its names are finite: sums,
    products, non-negative integer powers and :data:`FINITE_FUNCTIONS` of such (float
    overflow of a huge polynomial aside). Division, ``exp``, ``log``, ``tan`` and other
    powers are not. Lets the smooth semantics skip its +-inf guards where no operand can
    be infinite."""
    if isinstance(expr, Num | Name):
        return True
    if isinstance(expr, Neg):
        return never_infinite(expr.arg)
    if isinstance(expr, BinOp):
        if expr.op in ("+", "-", "*"):
            return never_infinite(expr.left) and never_infinite(expr.right)
        if expr.op == "^":
            r = expr.right
            return (isinstance(r, Num) and float(r.value).is_integer() and r.value >= 0
                    and never_infinite(expr.left))
        return False
    if isinstance(expr, Call):
        return expr.func in FINITE_FUNCTIONS and all(never_infinite(a) for a in expr.args)
    return False

# --------------------------------------------------------------------------- formulas

#: An interval bound: a whole number of steps, or (before checking) a constant's name.
Bound = int | str


@dataclass(frozen=True, slots=True)
class BoolConst:
    """``true`` or ``false``."""

    value: bool
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Compare:
    """``left op right`` with op one of ``< <= > >=``; margin ``left - right`` (or reversed)."""

    op: str
    left: Expr
    right: Expr
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class InRegion:
    """``in(R)``: the state is inside region R (its inside barrier is >= 0)."""

    region: str
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Ref:
    """A reference to a named sub-formula declared earlier with ``formula NAME = ...``."""

    name: str
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Not:
    """``!arg``."""

    arg: Formula
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class And:
    """``a & b & ...`` (n-ary, at least two operands)."""

    args: tuple[Formula, ...]
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Or:
    """``a | b | ...`` (n-ary, at least two operands)."""

    args: tuple[Formula, ...]
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Implies:
    """``a -> b`` (right-associative), sugar for ``!a | b``."""

    left: Formula
    right: Formula
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Eventually:
    """``F[a,b] arg``."""

    a: Bound
    b: Bound
    arg: Formula
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Always:
    """``G[a,b] arg``."""

    a: Bound
    b: Bound
    arg: Formula
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Until:
    """``left U[a,b] right``: right holds at some t' in t+[a,b], left at every step of [t, t')."""

    a: Bound
    b: Bound
    left: Formula
    right: Formula
    pos: SourcePos | None = field(**_POS)


Formula = (BoolConst | Compare | InRegion | Ref | Not | And | Or | Implies | Eventually | Always
           | Until)

# --------------------------------------------------------------------------- declarations


@dataclass(frozen=True, slots=True)
class DynamicsDecl:
    """``dynamics NAME``: a built-in plugin name, ``pkg.mod:Name`` or ``path/file.py:Name``."""

    name: str
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class SignalsDecl:
    """``signals a, b, c``: a monitoring-only spec over recorded traces (no plugin)."""

    names: tuple[str, ...]
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class HorizonDecl:
    """``horizon H``: trajectories have H+1 states, steps 0..H."""

    steps: int
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class SubstepsDecl:
    """``substeps K``: every state predicate is judged also at K - 1 intermediate states
    of every step (docs/semantics.md, "Between the steps")."""

    count: int
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class ConstDecl:
    """``const NAME = expr`` (expr over numbers and earlier constants)."""

    name: str
    value: Expr
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class Interval:
    """``name in [lo, hi]`` or ``name = value`` (then ``lo == hi``)."""

    name: str
    lo: Expr
    hi: Expr
    fixed: bool = False
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class InitBox:
    """``init x in [a, b], y = c, ...``: uniform over a box (fixed values allowed)."""

    intervals: tuple[Interval, ...]
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class InitBall:
    """``init ball(x, y, ...) center [c...] radius r``: uniform in volume over the ball.

    With ``surface=True`` (keyword ``sphere``) the samples are uniform on the sphere surface.
    """

    names: tuple[str, ...]
    center: tuple[Expr, ...]
    radius: Expr
    surface: bool = False
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class ParamDecl:
    """``param NAME in [lo, hi]`` (uniform, drawn once per trajectory) or ``param NAME = v``."""

    interval: Interval
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class RegionDecl:
    """``region NAME = inside [outside expr]``: barriers, >= 0 means inside (resp. outside)."""

    name: str
    inside: Expr
    outside: Expr | None = None
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class RewardDecl:
    """``reward expr [discount g] [over [a, b]]``: sum_{k=a..b} g^k r(x_k)."""

    expr: Expr
    discount: Expr | None = None
    window: tuple[Bound, Bound] | None = None
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class WeightsDecl:
    """``weights NAME``: the smooth semantics' weight form, a name of
    :data:`stlsynth.spec.model.WEIGHT_FORMS` (checked by the checker, not the parser)."""

    form: str
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class RequireDecl:
    """``require rho R``: the requirement's margin, ``P(robustness >= R) >= beta`` (``what``
    is checked by the checker: ``rho`` is the one quantity a spec may require)."""

    what: str
    value: Expr
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class FormulaDecl:
    """``formula NAME = phi``: a named sub-formula that later lines may reuse."""

    name: str
    formula: Formula
    pos: SourcePos | None = field(**_POS)


@dataclass(frozen=True, slots=True)
class SpecDecl:
    """``spec phi``: the hard constraint."""

    formula: Formula
    pos: SourcePos | None = field(**_POS)


Decl = (DynamicsDecl | SignalsDecl | HorizonDecl | SubstepsDecl | ConstDecl | InitBox | InitBall
        | ParamDecl | RegionDecl | RewardDecl | WeightsDecl | RequireDecl | FormulaDecl | SpecDecl)


@dataclass(frozen=True, slots=True)
class SpecFile:
    """A whole parsed spec file: declarations in source order."""

    decls: tuple[Decl, ...]
