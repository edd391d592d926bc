"""Negation normal form: the small core every semantics lowers from (torch-free).

It sits in the spec layer so that the checker's "how far the formula looks"
(:func:`horizon`) is the very function the semantics use; ``stlsynth.semantics.nnf`` is
this module.

:func:`to_nnf` turns a spec formula (user sugar included: ``!`` anywhere, ``->``) into a tree
of core nodes where negation only survives inside predicates:

* :class:`Atom` ``(expr)``: a predicate whose value is a barrier / margin, ``>= 0`` means true;
* :class:`Const` ``(+inf | -inf)``: ``true`` / ``false``, folded away wherever possible;
* n-ary :class:`And` / :class:`Or`;
* :class:`Always`, :class:`Eventually` over a discrete inclusive window ``[a, b]``;
* :class:`Until` (the paper's until) and :class:`Release`, its dual (``!(a U b)``).

Margins: ``e1 >= e2`` and ``e1 > e2`` give ``e1 - e2``; ``<=`` and ``<`` give ``e2 - e1``;
negation flips them. ``in(R)`` is R's inside barrier; ``!in(R)`` is R's outside barrier when
one is declared, else the negated inside barrier. Exact and smooth semantics both lower this
one tree, so they use the same barrier for every predicate (soundness depends on it).

Every node keeps a human ``label``: the canonical text of the source sub-formula it came
from (``!(...)`` around it when it came from a negated context). Labels do not take part
in equality.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from stlsynth.errors import UsageError, did_you_mean
from stlsynth.spec import ast
from stlsynth.spec.model import Region, Spec

_LABEL = dict(default="", compare=False)

# --------------------------------------------------------------------------- core nodes


@dataclass(frozen=True, slots=True)
class Atom:
    """A predicate; ``expr`` (an AST expression over states and constants) >= 0 means true."""

    expr: ast.Expr
    label: str = field(**_LABEL)


@dataclass(frozen=True, slots=True)
class Const:
    """``true`` (value +inf) or ``false`` (value -inf)."""

    value: float
    label: str = field(**_LABEL)


@dataclass(frozen=True, slots=True)
class And:
    """Conjunction of two or more nodes."""

    args: tuple[Node, ...]
    label: str = field(**_LABEL)


@dataclass(frozen=True, slots=True)
class Or:
    """Disjunction of two or more nodes."""

    args: tuple[Node, ...]
    label: str = field(**_LABEL)


@dataclass(frozen=True, slots=True)
class Always:
    """``G[a,b] arg``: arg at every step of ``t+a .. t+b``. ``before_next``: the node is an
    until's prefix (``l U[a,b] true`` folded to ``G[0,a-1] l``), which covers the path up
    to just before step ``b + 1``: with ``substeps K`` it scales to ``(b+1) K - 1``, not
    ``b K`` (:func:`scale_intervals`). It does not take part in equality."""

    a: int
    b: int
    arg: Node
    label: str = field(**_LABEL)
    before_next: bool = field(default=False, compare=False)


@dataclass(frozen=True, slots=True)
class Eventually:
    """``F[a,b] arg``: arg at some step of ``t+a .. t+b``; ``before_next`` as for
    :class:`Always` (a release's prefix, ``l R[a,b] false`` folded to ``F[0,a-1] l``)."""

    a: int
    b: int
    arg: Node
    label: str = field(**_LABEL)
    before_next: bool = field(default=False, compare=False)


@dataclass(frozen=True, slots=True)
class Until:
    """``left U[a,b] right``: right at some ``t+k``, ``k in [a,b]``, left at ``t .. t+k-1``.

    Robustness ``max_{k=a..b} min(right(t+k), min_{j=0..k-1} left(t+j))``. Always ``b >= 1``
    after normalisation (``U[0,0]`` is just ``right``).
    """

    a: int
    b: int
    left: Node
    right: Node
    label: str = field(**_LABEL)


@dataclass(frozen=True, slots=True)
class Release:
    """The dual of :class:`Until`: ``!(!left U[a,b] !right)``.

    Robustness ``min_{k=a..b} max(right(t+k), max_{j=0..k-1} left(t+j))``; ``b >= 1``.
    """

    a: int
    b: int
    left: Node
    right: Node
    label: str = field(**_LABEL)


Node = Atom | Const | And | Or | Always | Eventually | Until | Release
NODE_TYPES = (Atom, Const, And, Or, Always, Eventually, Until, Release)

TRUE = Const(math.inf, "true")
FALSE = Const(-math.inf, "false")


def unhandled(node: object, where: str) -> TypeError:
    """The error of a dispatch that met a node type it does not know: every dispatch over
    core nodes ends with ``raise unhandled(node, "<where>")``, so a new operator fails
    loudly in each place that must learn it (see docs/semantics.md)."""
    return TypeError(f"{where} does not handle formula node {type(node).__name__}; a new "
                     "operator must be added there (docs/semantics.md, adding a temporal "
                     "operator)")


def children(node: Node) -> tuple[Node, ...]:
    """The direct sub-nodes, in a fixed order (left before right)."""
    if isinstance(node, Atom | Const):
        return ()
    if isinstance(node, And | Or):
        return node.args
    if isinstance(node, Always | Eventually):
        return (node.arg,)
    if isinstance(node, Until | Release):
        return (node.left, node.right)
    raise unhandled(node, "nnf.children")


def horizon(node: Node) -> int:
    """The last step (relative to the evaluation step) the node looks at."""
    if isinstance(node, Atom | Const):
        return 0
    if isinstance(node, And | Or):
        return max(horizon(c) for c in node.args)
    if isinstance(node, Always | Eventually):
        return node.b + horizon(node.arg)
    if isinstance(node, Until | Release):
        return max(node.b - 1 + horizon(node.left), node.b + horizon(node.right))
    raise unhandled(node, "nnf.horizon")


def child_ranges(node: Node, lo: int, hi: int) -> tuple[tuple[int, int], ...]:
    """Steps ``(lo_i, hi_i)`` (inclusive) each child must be evaluated on so that ``node``
    can be evaluated on steps ``lo .. hi``. Both semantics use this, so each predicate is
    evaluated exactly on the steps it is needed."""
    if isinstance(node, Atom | Const):
        return ()
    if isinstance(node, And | Or):
        return tuple((lo, hi) for _ in node.args)
    if isinstance(node, Always | Eventually):
        return ((lo + node.a, hi + node.b),)
    if isinstance(node, Until | Release):
        return ((lo, hi + node.b - 1), (lo + node.a, hi + node.b))
    raise unhandled(node, "nnf.child_ranges")


# --------------------------------------------------------------------------- labels


def _format(formula: ast.Formula, names: Mapping[str, ast.Formula] | None = None) -> str:
    from stlsynth.spec.printer import format_formula  # the canonical printer (parse-able)

    return format_formula(formula, names)


# --------------------------------------------------------------------------- normalisation


def to_nnf(formula: ast.Formula, regions: Mapping[str, Region] | None = None,
           names: Mapping[str, ast.Formula] | None = None) -> Node:
    """Normalise an AST formula (references already inlined) to negation normal form.

    Args:
        formula: a spec formula (``Spec.formula``).
        regions: region name -> :class:`~stlsynth.spec.model.Region`, for ``in(R)``.
        names: named formulas (``Spec.formulas``): labels then use their names (a named
            sub-formula's node is labelled with its name), as ``stlsynth check`` prints them.

    Raises:
        UsageError: an unknown region, or an un-inlined named sub-formula reference.
    """
    return _Normaliser(regions or {}, names).run(formula, False)


class _Normaliser:
    def __init__(self, regions: Mapping[str, Region],
                 names: Mapping[str, ast.Formula] | None = None):
        self.regions, self.names = regions, names
        self.by_id: dict[int, str] = {}
        for name, body in (names or {}).items():
            self.by_id.setdefault(id(body), name)

    def run(self, f: ast.Formula, neg: bool) -> Node:
        if id(f) in self.by_id:
            label = ("!" if neg else "") + self.by_id[id(f)]
        else:
            label = _format(ast.Not(f) if neg else f, self.names)
        if isinstance(f, ast.BoolConst):
            return TRUE if f.value != neg else FALSE
        if isinstance(f, ast.Compare):
            hi, lo = (f.left, f.right) if f.op in (">=", ">") else (f.right, f.left)
            if neg:
                hi, lo = lo, hi
            return Atom(ast.BinOp("-", hi, lo), label)
        if isinstance(f, ast.InRegion):
            region = self._region(f.region)
            if not neg:
                return Atom(region.inside, label)
            outside = region.outside if region.outside is not None else ast.Neg(region.inside)
            return Atom(outside, label)
        if isinstance(f, ast.Not):
            return self.run(f.arg, not neg)
        if isinstance(f, ast.And | ast.Or):
            args = tuple(self.run(c, neg) for c in f.args)
            conj = isinstance(f, ast.And) != neg
            return make_and(args, label) if conj else make_or(args, label)
        if isinstance(f, ast.Implies):
            if neg:  # !(l -> r) = l & !r
                return make_and((self.run(f.left, False), self.run(f.right, True)), label)
            return make_or((self.run(f.left, True), self.run(f.right, False)), label)
        if isinstance(f, ast.Eventually | ast.Always | ast.Until):
            for bound in (f.a, f.b):
                if isinstance(bound, str):  # a constant's name, as parsed
                    raise UsageError(
                        f'The interval bound "{bound}" names a constant. Lower a checked '
                        "spec (stlsynth.spec.load_spec / check_spec put in its value), or "
                        "write the number.")
        if isinstance(f, ast.Eventually | ast.Always):
            arg = self.run(f.arg, neg)
            if isinstance(f, ast.Always) != neg:
                return make_always(f.a, f.b, arg, label)
            return make_eventually(f.a, f.b, arg, label)
        if isinstance(f, ast.Until):
            left, right = self.run(f.left, neg), self.run(f.right, neg)
            if neg:
                return make_release(f.a, f.b, left, right, label)
            return make_until(f.a, f.b, left, right, label)
        if isinstance(f, ast.Ref):
            raise UsageError(
                f'The formula still refers to the named sub-formula "{f.name}". Lower a '
                "checked spec (stlsynth.spec.load_spec / check_spec inline references).")
        raise UsageError(f"Cannot lower formula node {type(f).__name__}; expected an STL "
                         "formula from stlsynth.spec.ast.")

    def _region(self, name: str) -> Region:
        try:
            return self.regions[name]
        except KeyError:
            known = ", ".join(sorted(self.regions)) or "none"
            raise UsageError(f'Unknown region "{name}" in the formula.'
                             f"{did_you_mean(name, self.regions)} Declared regions: {known}."
                             ) from None


def make_and(args: tuple[Node, ...], label: str = "") -> Node:
    """Conjunction with constants folded (``true`` dropped, ``false`` absorbing)."""
    if any(a == FALSE for a in args):
        return FALSE
    args = tuple(a for a in args if a != TRUE)
    if not args:
        return TRUE
    return args[0] if len(args) == 1 else And(args, label)


def make_or(args: tuple[Node, ...], label: str = "") -> Node:
    """Disjunction with constants folded (``false`` dropped, ``true`` absorbing)."""
    if any(a == TRUE for a in args):
        return TRUE
    args = tuple(a for a in args if a != FALSE)
    if not args:
        return FALSE
    return args[0] if len(args) == 1 else Or(args, label)


def make_always(a: int, b: int, arg: Node, label: str = "") -> Node:
    """``G[a,b] arg``; a constant stays constant."""
    return arg if isinstance(arg, Const) else Always(a, b, arg, label)


def make_eventually(a: int, b: int, arg: Node, label: str = "") -> Node:
    """``F[a,b] arg``; a constant stays constant."""
    return arg if isinstance(arg, Const) else Eventually(a, b, arg, label)


def make_until(a: int, b: int, left: Node, right: Node, label: str = "") -> Node:
    """``left U[a,b] right`` with constant operands folded (see :class:`Until`)."""
    if b == 0 or left == FALSE and a == 0:
        return right
    if right == FALSE or left == FALSE:
        return FALSE
    if right == TRUE:  # max over k of G[0,k-1] left is reached at k = a
        return TRUE if a == 0 else _prefix(make_always(0, a - 1, left, label))
    if left == TRUE:
        return make_eventually(a, b, right, label)
    return Until(a, b, left, right, label)


def _prefix(node: Node) -> Node:
    """An until's (or release's) folded prefix, marked ``before_next`` (a constant stays)."""
    return replace(node, before_next=True) if isinstance(node, Always | Eventually) else node


def make_release(a: int, b: int, left: Node, right: Node, label: str = "") -> Node:
    """``left R[a,b] right`` with constant operands folded (see :class:`Release`)."""
    if b == 0 or left == TRUE and a == 0:
        return right
    if right == TRUE or left == TRUE:
        return TRUE
    if right == FALSE:  # min over k of F[0,k-1] left is reached at k = a
        return FALSE if a == 0 else _prefix(make_eventually(0, a - 1, left, label))
    if left == FALSE:
        return make_always(a, b, right, label)
    return Release(a, b, left, right, label)


def scale_intervals(node: Node, K: int) -> Node:
    """``node`` with every interval bound multiplied by ``K`` (labels kept): a spec's
    ``substeps K`` formula over the refined trajectory's rows (docs/semantics.md, "Between
    the steps"). ``K = 1`` returns ``node`` itself."""
    if K == 1 or isinstance(node, Atom | Const):
        return node
    if isinstance(node, And | Or):
        return replace(node, args=tuple(scale_intervals(c, K) for c in node.args))
    if isinstance(node, Always | Eventually):
        b = (node.b + 1) * K - 1 if node.before_next else node.b * K
        return replace(node, a=node.a * K, b=b, arg=scale_intervals(node.arg, K))
    if isinstance(node, Until | Release):
        return replace(node, a=node.a * K, b=node.b * K, left=scale_intervals(node.left, K),
                       right=scale_intervals(node.right, K))
    raise unhandled(node, "nnf.scale_intervals")


def coarsen_intervals(node: Node, c: int, every: bool = False) -> Node:
    """``node`` over every ``c``-th step (a warm-start plan's formula at a coarse time step,
    :func:`stlsynth.train.plan.milp_plan`; not a semantics): an existential range (``F``,
    an until's right side) shrinks to the coarse steps inside it, ``[ceil(a/c), b // c]``
    (its middle where none is), a universal one (``G``, a release's) widens to the coarse
    steps that cover it, ``[a // c, ceil(b/c)]``. Under a universal range (``every``) the
    existential one is judged from every real step up to ``c - 1`` after a coarse one, so
    it starts at ``ceil((a + c - 1) / c)``: ``G F[0,100]`` at ``c = 5`` asks for a visit in
    coarse steps ``1..20`` after each, which every real step in between reaches. ``c = 1``
    returns ``node`` itself."""
    if c == 1 or isinstance(node, Atom | Const):
        return node
    if isinstance(node, And | Or):
        return replace(node, args=tuple(coarsen_intervals(a, c, every) for a in node.args))

    def inside(a: int, b: int) -> tuple[int, int]:
        lo, hi = -(-(a + (c - 1 if every else 0)) // c), b // c
        return (lo, hi) if lo <= hi else ((a + b) // (2 * c),) * 2

    if isinstance(node, Always):
        return replace(node, a=node.a // c, b=-(-node.b // c),
                       arg=coarsen_intervals(node.arg, c, True))
    if isinstance(node, Eventually):
        a, b = inside(node.a, node.b)
        return replace(node, a=a, b=b, arg=coarsen_intervals(node.arg, c))
    if isinstance(node, Until | Release):
        until = isinstance(node, Until)
        a, b = inside(node.a, node.b) if until else (node.a // c, -(-node.b // c))
        return replace(node, a=a, b=b, left=coarsen_intervals(node.left, c, until),
                       right=coarsen_intervals(node.right, c, not until))
    raise unhandled(node, "nnf.coarsen_intervals")


def constant_value(spec_or_formula: Spec | ast.Formula | Node,
                   regions: Mapping[str, Region] | None = None) -> float | None:
    """``+inf`` if the formula folds to ``true``, ``-inf`` if to ``false``, else None.

    Constants fold away everywhere else (:func:`make_and` ...), so only a constant formula
    has an infinite robustness on finite predicate values; for any other an infinite
    robustness means a predicate's expression overflowed or divided by zero."""
    if isinstance(spec_or_formula, Spec):
        node = to_nnf(spec_or_formula.formula, spec_or_formula.regions)
    elif isinstance(spec_or_formula, NODE_TYPES):
        node = spec_or_formula
    else:
        node = to_nnf(spec_or_formula, regions)
    return node.value if isinstance(node, Const) else None


# --------------------------------------------------------------------------- problems


@dataclass(frozen=True)
class Problem:
    """What a lowering needs: the normalised formula and the names its predicates use."""

    node: Node
    states: tuple[str, ...]
    consts: Mapping[str, float]


def resolve(spec_or_formula: Spec | ast.Formula | Node,
            states: tuple[str, ...] | list[str] | None = None,
            consts: Mapping[str, float] | None = None,
            regions: Mapping[str, Region] | None = None, *,
            with_names: bool = False) -> Problem:
    """Accept a checked :class:`Spec`, an AST formula or a core node, and normalise it.

    For a formula or node, ``states`` (trajectory column names) is required; ``consts``
    adds named constants to the built-ins (``pi``, ``e``). ``with_names``: a spec's node
    labels use its formula names (:func:`to_nnf`).
    """
    builtins = dict(ast.BUILTIN_CONSTANTS)
    if isinstance(spec_or_formula, Spec):
        spec = spec_or_formula
        names = spec.formulas if with_names else None
        return Problem(to_nnf(spec.formula, spec.regions, names), tuple(spec.states),
                       {**builtins, **dict(spec.consts)})
    if states is None:
        raise UsageError("Lowering a bare formula needs the state names (states=...), in "
                         "trajectory column order; or pass a checked Spec.")
    node = (spec_or_formula if isinstance(spec_or_formula, NODE_TYPES)
            else to_nnf(spec_or_formula, regions))
    return Problem(node, tuple(states), {**builtins, **dict(consts or {})})
