"""The robustness ceiling: a sound upper bound on the exact robustness of a formula over
every trajectory, whatever the dynamics (torch-free).

No trajectory's robustness exceeds :func:`robustness_ceiling`, so a requirement
``robustness >= rho`` with ``rho`` above it can never hold: ``train`` refuses it before
training, and ``check`` reports the ceiling. It is also what the mixed-integer planner bounds
its margin variable with.

How it is bounded (states free, or inside ``[box_lo, box_hi]`` where given):

* a predicate: its largest value over the states. Piecewise-affine ones
  (:func:`~stlsynth.spec.affine.piecewise`) exactly, over the box, per affine leaf;
  others by interval arithmetic over the expression tree, with the exact range of every
  function over an interval (``sin``/``cos`` peak at +-1 only where the interval holds a
  peak, ``tan`` between its poles, constant parts folded), so it is exact where each state
  occurs once (``cos(theta) - cos(0.3)`` is at most ``1 - cos(0.3)``; ``c - (x-a)^2 -
  (y-b)^2`` at most ``c``: a disc's margin written with squared distances never exceeds
  ``r^2``) and an upper bound where one occurs twice (``x - x`` gets the box's width);
* with ``lp``, a conjunction at one step of piecewise-affine predicates (a box written as
  ``x >= 0 & x <= 1``, and ``|`` inside it, as a union of such) jointly: the largest
  ``min_i (a_i . x + c_i)`` is a linear program (the box's half width, 0.5);
* ``&`` and ``G``: the least of the operands' ceilings; ``|`` and ``F``: the greatest; until:
  the right operand's (and the left's, when the window starts after 0); release: the
  right operand's when the window starts at 0, else the greater of both.

Every bound is a sup over states chosen freely at each step, so it ignores the dynamics and
the initial set: sound, but not necessarily reached. It is a bound in real arithmetic: a
float evaluation of a predicate can exceed it by its rounding error (``(x + 0.01) - x``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from stlsynth.errors import UsageError, arg
from stlsynth.spec import ast, nnf
from stlsynth.spec.affine import Affine, MinMax, piecewise
from stlsynth.spec.model import Spec

#: A conjunction expanded into more alternatives than this (a product of disjunctions) is
#: bounded operand by operand instead of by one linear program per alternative.
MAX_ALTERNATIVES = 64
#: At most this many distinct linear programs per formula (a few ms each); past it a
#: conjunction is bounded leaf by leaf (still sound, looser).
MAX_PROGRAMS = 256
#: Added to each linear program's optimum, relative to its size, so solver tolerance never
#: makes the bound fall below the true supremum.
_LP_SLACK = 1e-7

Interval = tuple[float, float]
_FULL: Interval = (-math.inf, math.inf)


def robustness_ceiling(problem: nnf.Problem, box_lo: Sequence[float] | None = None,
                       box_hi: Sequence[float] | None = None, lp: bool = True) -> float:
    """The most robustness any trajectory can have: ``problem.node``'s exact robustness is
    at most this (+inf when unbounded) for every trajectory whose states lie in
    ``[box_lo, box_hi]`` (``[n]`` each, in ``problem.states`` order; free where omitted or
    infinite). ``lp``: bound conjunctions of piecewise-affine predicates jointly (one small
    linear program per alternative); without it every operand is bounded on its own."""
    n = len(problem.states)
    lo = tuple(-math.inf for _ in range(n)) if box_lo is None else tuple(map(float, box_lo))
    hi = tuple(math.inf for _ in range(n)) if box_hi is None else tuple(map(float, box_hi))
    return _Ceiling(problem, lo, hi, lp).node(problem.node)


def ceiling_and_source(problem: nnf.Problem) -> tuple[float, nnf.Node]:
    """:func:`robustness_ceiling` (states free) and the sub-formula that sets it (its
    ``label`` is its text): from the top, the operand that decides each bound (the least
    under ``&`` / ``G``, the greatest under ``|`` / ``F``), down to a predicate or a
    conjunction bounded jointly. One computation serves both."""
    n = len(problem.states)
    c = _Ceiling(problem, (-math.inf,) * n, (math.inf,) * n, True)
    nd = problem.node
    while (pick := c.deciding(nd)) is not None:
        nd = pick
    return c.node(problem.node), nd


def check_reachable(spec: Spec, rho: float) -> None:
    """:class:`UsageError` when no trajectory can have robustness ``rho``: above the
    formula's :func:`~stlsynth.spec.ceiling.robustness_ceiling` the requirement can never
    hold, whatever the controller."""
    problem = nnf.resolve(spec)
    top, where = ceiling_and_source(problem)
    # in real arithmetic; a float evaluation may exceed it by rounding, hence the slack
    if rho <= top + 1e-9 * (1.0 + abs(top)) or top == -math.inf:  # -inf: `false`, refused
        return                                                   # as such by training
    units = ("" if not isinstance(where, nnf.Atom) or not _has_power(where.expr) or piecewise(
        where.expr, problem.states, problem.consts) is not None else
             " A margin is in the predicate's own units: a squared distance `d^2 <= r^2` "
             "reaches at most r^2, while `sqrt(d^2) <= r` measures it in the states' units.")
    raise UsageError(
        f"{arg('rho')} {rho:g} can never be met: no trajectory has robustness above "
        f"{top:.4g} for this formula, whatever the controller and the dynamics (the bound "
        f"is set by `{where.label}`). Choose {arg('rho')} at most {top:.4g}.{units}")


def _has_power(e: ast.Expr) -> bool:
    """Whether ``e`` raises something to a power (where a squared-units hint applies)."""
    if isinstance(e, ast.BinOp):
        return e.op == "^" or _has_power(e.left) or _has_power(e.right)
    if isinstance(e, ast.Neg):
        return _has_power(e.arg)
    if isinstance(e, ast.Call):
        return any(map(_has_power, e.args))
    return False


class _Ceiling:
    def __init__(self, problem: nnf.Problem, lo: tuple[float, ...], hi: tuple[float, ...],
                 lp: bool):
        self.problem, self.lo, self.hi, self.lp = problem, lo, hi, lp
        self.names = {s: (lo[i], hi[i]) for i, s in enumerate(problem.states)}
        # by id (hashing a deep frozen tree would cost its size per lookup): `deciding`
        # asks for the same operands' bounds again
        self._memo: dict[int, tuple[nnf.Node, float]] = {}
        self._pw_memo: dict[int, tuple[nnf.Node, Affine | MinMax | None]] = {}
        self._programs: dict[tuple[Affine, ...], float] = {}

    def node(self, nd: nnf.Node) -> float:
        hit = self._memo.get(id(nd))
        if hit is None or hit[0] is not nd:
            hit = self._memo[id(nd)] = (nd, self._node(nd))
        return hit[1]

    def _node(self, nd: nnf.Node) -> float:
        if isinstance(nd, nnf.Atom):
            pw = self._pw(nd)
            return self._pw_sup(pw) if pw is not None else self.interval(nd.expr)[1]
        if isinstance(nd, nnf.Const):
            return nd.value
        if isinstance(nd, nnf.And) and self.lp:
            return self._conjunction(nd)
        kids = [self.node(c) for c in nnf.children(nd)]
        if isinstance(nd, nnf.And | nnf.Always):
            return min(kids)
        if isinstance(nd, nnf.Or | nnf.Eventually):
            return max(kids)
        if isinstance(nd, nnf.Until):  # right at t+k, left at t .. t+k-1 (k >= a)
            return kids[1] if nd.a == 0 else min(kids)
        if isinstance(nd, nnf.Release):  # k = a = 0 leaves right(t) alone
            return kids[1] if nd.a == 0 else max(kids)
        raise nnf.unhandled(nd, "robustness_ceiling")

    def deciding(self, nd: nnf.Node) -> nnf.Node | None:
        """The operand of ``nd`` whose ceiling is ``nd``'s, or None where ``nd`` is a
        predicate, a constant or a jointly bounded conjunction."""
        if isinstance(nd, nnf.Atom | nnf.Const):
            return None
        kids = nnf.children(nd)
        if isinstance(nd, nnf.And) and self.lp:
            joint, other = self._split(nd)
            if other and min(map(self.node, other)) <= self._joint_sup(joint):
                return min(other, key=self.node)
            return joint[0] if len(joint) == 1 else None
        vals = [self.node(k) for k in kids]
        if isinstance(nd, nnf.Until | nnf.Release) and nd.a == 0:
            return kids[1]
        least = isinstance(nd, nnf.And | nnf.Always | nnf.Until)
        return kids[vals.index(min(vals) if least else max(vals))]

    # ------------------------------------------------------------ piecewise-affine parts

    def _pw(self, nd: nnf.Node) -> Affine | MinMax | None:
        """A step-local node (predicates under ``&`` / ``|``) as one min / max tree of
        affine leaves, or None."""
        hit = self._pw_memo.get(id(nd))
        if hit is None or hit[0] is not nd:
            hit = self._pw_memo[id(nd)] = (nd, self._pw_tree(nd))
        return hit[1]

    def _pw_tree(self, nd: nnf.Node) -> Affine | MinMax | None:
        if isinstance(nd, nnf.Atom):
            return piecewise(nd.expr, self.problem.states, self.problem.consts)
        if isinstance(nd, nnf.And | nnf.Or):
            kids = [self._pw(c) for c in nd.args]
            if any(k is None for k in kids):
                return None
            return MinMax("min" if isinstance(nd, nnf.And) else "max", tuple(kids))
        return None

    def _split(self, nd: nnf.And) -> tuple[list[nnf.Node], list[nnf.Node]]:
        """A conjunction's operands: those bounded jointly (piecewise affine at one step)
        and the others."""
        joint = [k for k in nd.args if self._pw(k) is not None]
        return joint, [k for k in nd.args if self._pw(k) is None]

    def _joint_sup(self, joint: list[nnf.Node]) -> float:
        """The jointly bounded operands' ``sup`` of their minimum (+inf for none)."""
        if not joint:
            return math.inf
        trees = [self._pw(k) for k in joint]
        return self._pw_sup(trees[0] if len(trees) == 1 else MinMax("min", tuple(trees)))

    def _conjunction(self, nd: nnf.And) -> float:
        joint, other = self._split(nd)
        return min([self._joint_sup(joint), *map(self.node, other)])

    def _pw_sup(self, pw: Affine | MinMax) -> float:
        """``sup`` of a min / max tree over the box: exact (one linear program per
        alternative of its disjunctive form) with ``lp``, else leaf by leaf."""
        if not self.lp:
            return self._pw_interval(pw)
        alts = _alternatives(pw)
        if alts is None:
            return self._pw_interval(pw)
        return max(self._lp(conj) for conj in alts)

    def _pw_interval(self, pw: Affine | MinMax) -> float:
        if isinstance(pw, Affine):
            return self._affine_max(pw)
        vals = [self._pw_interval(a) for a in pw.args]
        return min(vals) if pw.op == "min" else max(vals)

    def _affine_max(self, a: Affine) -> float:
        top = a.const
        for c, l, h in zip(a.coef, self.lo, self.hi, strict=True):
            if c:
                top += max(c * l, c * h)
        return top

    def _lp(self, conj: list[Affine]) -> float:
        """``max_x min_i (a_i . x + c_i)`` over the box (each distinct program solved once,
        at most :data:`MAX_PROGRAMS` of them)."""
        if len(conj) == 1:
            return self._affine_max(conj[0])
        key = tuple(sorted(set(conj), key=repr))
        if key not in self._programs:
            if all(sum(1 for c in a.coef if c) <= 1 for a in key):
                self._programs[key] = self._separable(key)
            elif len(self._programs) >= MAX_PROGRAMS:
                return min(self._affine_max(a) for a in key)
            else:
                self._programs[key] = self._lp_solve(list(key))
        return self._programs[key]

    def _separable(self, conj: tuple[Affine, ...]) -> float:
        """The program when every leaf involves one state at most (boxes, slabs): per
        state, the greatest ``min_j (a_j x + c_j)`` of a concave piecewise-linear function
        of one variable, at a crossing of a rising and a falling line or at the box's
        end; the least over the states (and the constant leaves). Exact up to float
        rounding (no solver tolerance, so no slack)."""
        best = min((a.const for a in conj if a.is_const), default=math.inf)
        for i, (lo, hi) in enumerate(zip(self.lo, self.hi, strict=True)):
            lines = [(a.coef[i], a.const) for a in conj if a.coef[i]]
            if not lines:
                continue
            points = [x for x in (lo, hi) if math.isfinite(x)]
            up = [ln for ln in lines if ln[0] > 0]
            down = [ln for ln in lines if ln[0] < 0]
            points += [min(max((cd - cu) / (au - ad), lo), hi)
                       for au, cu in up for ad, cd in down]
            if not down and hi == math.inf or not up and lo == -math.inf:
                continue                                   # rises without limit
            top = max(min(a * x + c for a, c in lines) for x in points)
            best = min(best, top)
        return best

    def _lp_solve(self, conj: list[Affine]) -> float:
        """Maximise r subject to r <= a_i . x + c_i for every leaf, x in the box."""
        import numpy as np
        from scipy.optimize import linprog

        n = len(self.lo)
        A = np.array([[-c for c in a.coef] + [1.0] for a in conj])   # r - a.x <= c
        b = np.array([a.const for a in conj])
        cost = np.zeros(n + 1)
        cost[-1] = -1.0
        bounds = [(None if math.isinf(l) else l, None if math.isinf(h) else h)
                  for l, h in zip(self.lo, self.hi, strict=True)] + [(None, None)]
        res = linprog(cost, A_ub=A, b_ub=b, bounds=bounds, method="highs")
        if res.status == 3:          # unbounded: r grows without limit
            return math.inf
        if res.status != 0:          # no answer: fall back to the leaves' own bounds
            return min(self._affine_max(a) for a in conj)
        r = -float(res.fun)
        return r + _LP_SLACK * (1.0 + abs(r) + float(np.abs(b).max(initial=0.0)))

    # ------------------------------------------------------------ interval arithmetic

    def interval(self, e: ast.Expr) -> Interval:
        """An interval holding every value of ``e`` over the box (NaN values aside)."""
        consts: Mapping[str, float] = self.problem.consts
        if isinstance(e, ast.Num):
            return (e.value, e.value)
        if isinstance(e, ast.Name):
            if e.id in self.names:
                return self.names[e.id]
            if e.id in consts:
                v = float(consts[e.id])
                return (v, v)
            return _FULL
        if isinstance(e, ast.Neg):
            lo, hi = self.interval(e.arg)
            return (-hi, -lo)
        if isinstance(e, ast.BinOp):
            left, right = self.interval(e.left), self.interval(e.right)
            out = _binop(e, left, right)
            if not _point(out) and _point(left) and _point(right):  # 2^0.5, 1/0
                out = _folded(lambda: ast.BINARY_OPS[e.op](left[0], right[0]))
            return out
        if isinstance(e, ast.Call):
            args = [self.interval(a) for a in e.args]
            out = _call(e.func, args)
            if not _point(out) and all(map(_point, args)):            # cos(0.3)
                out = _folded(lambda: ast.FUNCTION_TABLE[e.func][1](*(a[0] for a in args)))
            return out
        return _FULL


def _alternatives(pw: Affine | MinMax) -> list[list[Affine]] | None:
    """The disjunctive form of a min / max tree: a list of conjunctions (lists of leaves)
    whose greatest minimum is the tree's value; None past :data:`MAX_ALTERNATIVES`."""
    if isinstance(pw, Affine):
        return [[pw]]
    parts = [_alternatives(a) for a in pw.args]
    if any(p is None for p in parts):
        return None
    if pw.op == "max":
        out = [c for p in parts for c in p]
        return out if len(out) <= MAX_ALTERNATIVES else None
    out = [[]]
    for p in parts:
        out = [c + d for c in out for d in p]
        if len(out) > MAX_ALTERNATIVES:
            return None
    return out


def _point(iv: Interval) -> bool:
    return iv[0] == iv[1] and math.isfinite(iv[0])


def _outward(lo: float, hi: float) -> Interval:
    """``[lo, hi]`` widened by one float step each way: a libm result is within an ulp of
    the real value, so the widened interval holds it."""
    return (math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf))


def _folded(value) -> Interval:
    """The interval of a constant sub-expression: ``value()`` widened by an ulp, or every
    value where it has none (a division by zero, ``log(-1)``, an overflow)."""
    try:
        v = float(value())
    except (ArithmeticError, ValueError, TypeError):
        return _FULL
    return _outward(v, v) if math.isfinite(v) else _FULL


def _hits(lo: float, hi: float, first: float, period: float) -> bool:
    """Whether ``[lo, hi]`` holds a point ``first + k * period`` (k an integer)."""
    return math.ceil((lo - first) / period) <= math.floor((hi - first) / period)


def _periodic(func: str, lo: float, hi: float) -> Interval:
    """The exact range of ``sin`` / ``cos`` / ``tan`` over ``[lo, hi]`` (an ulp wider):
    the ends' values, and +-1 where a peak or trough lies inside (``tan``: increasing
    between its poles, unbounded across one)."""
    tau = 2 * math.pi
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return _FULL if func == "tan" else (-1.0, 1.0)
    if func == "tan":
        if hi - lo >= math.pi or _hits(lo, hi, math.pi / 2, math.pi):
            return _FULL
        return _outward(math.tan(lo), math.tan(hi))
    if hi - lo >= tau:
        return (-1.0, 1.0)
    f = math.sin if func == "sin" else math.cos
    peak = math.pi / 2 if func == "sin" else 0.0
    ends = (f(lo), f(hi))
    low, high = _outward(min(ends), max(ends))
    return (-1.0 if _hits(lo, hi, peak + math.pi, tau) else max(low, -1.0),
            1.0 if _hits(lo, hi, peak, tau) else min(high, 1.0))


def _safe(v: float) -> float:
    return -math.inf if math.isnan(v) else v


def _pow(a: float, p: int) -> float:
    try:
        return a ** p
    except OverflowError:
        return math.copysign(math.inf, a) if p % 2 else math.inf


def _mul(a: float, b: float) -> float:
    return 0.0 if a == 0.0 or b == 0.0 else a * b


def _binop(e: ast.BinOp, l: Interval, r: Interval) -> Interval:
    if e.op == "+":
        lo, hi = l[0] + r[0], l[1] + r[1]
        return (-math.inf if math.isnan(lo) else lo, math.inf if math.isnan(hi) else hi)
    if e.op == "-":
        lo, hi = l[0] - r[1], l[1] - r[0]
        return (-math.inf if math.isnan(lo) else lo, math.inf if math.isnan(hi) else hi)
    if e.op == "*":
        ends = [_mul(a, b) for a in l for b in r]
        return (min(ends), max(ends))
    if e.op == "/":
        if r[0] > 0 or r[1] < 0:
            inv = (1.0 / r[1], 1.0 / r[0])
            ends = [_mul(a, b) for a in l for b in inv]
            return (min(ends), max(ends))
        return _FULL
    if e.op == "^" and isinstance(e.right, ast.Num) and float(e.right.value).is_integer() \
            and e.right.value >= 0:
        p = int(e.right.value)
        if p == 0:
            return (1.0, 1.0)
        if p % 2 or l[0] >= 0:
            return (_pow(l[0], p), _pow(l[1], p))
        if l[1] <= 0:
            return (_pow(l[1], p), _pow(l[0], p))
        return (0.0, _pow(max(-l[0], l[1]), p))
    return _FULL


def _call(func: str, args: list[Interval]) -> Interval:
    if func in ("min", "max"):
        pick = min if func == "min" else max
        return (pick(a[0] for a in args), pick(a[1] for a in args))
    (lo, hi), = args if len(args) == 1 else (_FULL,)
    if func == "abs":
        if lo >= 0:
            return (lo, hi)
        if hi <= 0:
            return (-hi, -lo)
        return (0.0, max(-lo, hi))
    if func == "sqrt":
        return (math.sqrt(max(lo, 0.0)), math.sqrt(max(hi, 0.0)))
    if func in ("exp", "tanh"):
        f = math.tanh if func == "tanh" else (lambda v: math.exp(v) if v < 709 else math.inf)
        return (f(lo), f(hi))
    if func == "log":
        return (_safe(math.log(lo)) if lo > 0 else -math.inf,
                math.log(hi) if hi > 0 else -math.inf)
    if func in ("sin", "cos", "tan"):
        return _periodic(func, lo, hi)
    return _FULL
