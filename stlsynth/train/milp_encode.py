"""The mixed-integer encoding of a formula's satisfaction with a margin (Raman et al.
2014, stlpy; one margin variable): the program's variables and rows (:class:`Program`) and
the encoder of a formula over state variables (:class:`Encoder`), for
:mod:`stlsynth.train.milp`."""

from __future__ import annotations

import contextlib
import math
import os
import sys

import numpy as np

from stlsynth.spec import nnf
from stlsynth.spec.affine import Affine, MinMax, piecewise


class Unsupported(Exception):
    pass


def _range(a: Affine, box_lo: np.ndarray, box_hi: np.ndarray) -> tuple[float, float]:
    """The least and greatest value of ``a`` over the box ``[box_lo, box_hi] [n]``."""
    lo = hi = a.const
    for i, c in enumerate(a.coef):
        if c:
            ends = (c * box_lo[i], c * box_hi[i])
            lo, hi = lo + min(ends), hi + max(ends)
    return lo, hi


class Program:
    """Variables (bounds, integrality) and sparse rows of one mixed-integer program."""

    def __init__(self):
        self.lb: list[float] = []
        self.ub: list[float] = []
        self.integer: list[int] = []
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.row_lb: list[float] = []
        self.row_ub: list[float] = []

    def var(self, lb: float, ub: float, integer: bool = False) -> int:
        self.lb.append(lb)
        self.ub.append(ub)
        self.integer.append(1 if integer else 0)
        return len(self.lb) - 1

    def row(self, terms: dict[int, float], lb: float, ub: float) -> None:
        r = len(self.row_lb)
        for j, v in terms.items():
            if v:
                self.rows.append(r)
                self.cols.append(j)
                self.vals.append(v)
        self.row_lb.append(lb)
        self.row_ub.append(ub)

    def solve(self, objective: np.ndarray, nodes: int, time_limit: float):
        from scipy.optimize import Bounds, LinearConstraint, milp
        from scipy.sparse import csr_array

        A = csr_array((self.vals, (self.rows, self.cols)),
                      shape=(len(self.row_lb), len(self.lb)))
        with _quiet_stdout():
            return milp(objective, integrality=np.array(self.integer),
                    bounds=Bounds(np.array(self.lb), np.array(self.ub)),
                    constraints=LinearConstraint(A, np.array(self.row_lb),
                                                 np.array(self.row_ub)),
                    options={"node_limit": nodes, "time_limit": time_limit,
                             "disp": False})


@contextlib.contextmanager
def _quiet_stdout():
    """File descriptor 1 sent to stderr while HiGHS runs: its C++ core prints some
    internal messages (``HighsMipSolverData::...``) to the process's stdout whatever
    ``disp`` says, which would corrupt ``--json`` output there."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no real descriptor 1 (a test's captured stdout)
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


#: A Boolean value of the encoding: a variable's index, or a constant.
_Value = int | bool


class Encoder:
    """The formula's satisfaction with margin ``r`` over the state variables ``X[t][i]``.

    A receding window (:func:`plan_receding`) encodes only steps ``start..end``: a node at a
    step after ``end`` is true (the future is left to later windows: STL looks only
    forward), and a leaf at a step before ``start`` is a constant, whether the committed
    state ``fixed[t] [n]`` meets it with margin ``threshold``.

    ``between[t]`` (a coarse program, :func:`~stlsynth.train.milp.plan` with ``between``)
    lists the variables of the real-step states strictly between steps ``t`` and ``t+1``; a
    leaf judged for every step of a range (under ``G``, an until's prefix, a release's
    right side) holds at those states too, under the same binary, so that what the coarse
    program avoids at its steps it avoids at the real steps between them."""

    def __init__(self, prog: Program, problem: nnf.Problem, X: list[list[int] | None],
                 r: int, box_lo: np.ndarray, box_hi: np.ndarray, r_hi: float,
                 fixed: np.ndarray | None = None, threshold: float = 0.0,
                 end: int | None = None, between: list[list[list[int]]] | None = None):
        self.prog, self.problem, self.X, self.r = prog, problem, X, r
        self.between = between
        self.box_lo, self.box_hi, self.r_hi = box_lo, box_hi, r_hi
        self.fixed, self.threshold = fixed, threshold
        self.start = 0 if fixed is None else len(fixed)
        self.end = end  # None: the whole horizon, a step beyond it is not encodable
        self.memo: dict[tuple[int, int, bool], _Value] = {}
        self.keep: list[object] = []  # keeps memoised nodes alive (ids stay unique)

    @staticmethod
    def _fold(vals: list[_Value], absorbing: bool) -> _Value | list[int]:
        """``absorbing`` if any operand is that constant, the lone operand, else the
        variables left once the other constant is dropped (at least two)."""
        if any(v is absorbing for v in vals):
            return absorbing
        rest = [v for v in vals if v is not (not absorbing)]
        if not rest:
            return not absorbing
        return rest[0] if len(rest) == 1 else rest

    def all_(self, vals: list[_Value]) -> _Value:
        """A value at most each of ``vals`` (a conjunction)."""
        vals = self._fold(vals, False)
        if not isinstance(vals, list):
            return vals
        y = self.prog.var(0.0, 1.0)
        for v in vals:
            self.prog.row({y: 1.0, v: -1.0}, -math.inf, 0.0)
        return y

    def any_(self, vals: list[_Value]) -> _Value:
        """A value at most the sum of ``vals`` (a disjunction)."""
        vals = self._fold(vals, True)
        if not isinstance(vals, list):
            return vals
        y = self.prog.var(0.0, 1.0)
        terms = {y: 1.0}
        for v in vals:
            terms[v] = terms.get(v, 0.0) - 1.0
        self.prog.row(terms, -math.inf, 0.0)
        return y

    def leaves(self, group: list[Affine], t: int, every: bool = False) -> _Value:
        """One binary ``z`` with ``a(x_t) >= r`` for every ``a`` of ``group`` when
        ``z = 1`` (a box is one binary, not four), with ``every`` also at the real steps
        after ``t`` (``between[t]``); before the window, a constant."""
        if t < self.start:
            x = self.fixed[t]
            return all(a.const + float(np.dot(a.coef, x)) >= self.threshold for a in group)
        z = self.prog.var(0.0, 1.0, integer=True)
        for a in group:
            coef = np.array(a.coef)
            used = np.nonzero(coef)[0]
            low = _range(a, self.box_lo, self.box_hi)[0]
            if not math.isfinite(low):
                raise Unsupported
            M = self.r_hi - low + 1.0
            states = [self.X[t]]
            if every and self.between is not None and t < len(self.between):
                states += self.between[t]
            for x in states:
                terms = {x[i]: float(coef[i]) for i in used}
                terms[self.r] = -1.0
                terms[z] = -M
                self.prog.row(terms, -a.const - M, math.inf)
        return z

    def pw(self, p, t: int, every: bool) -> _Value:
        if isinstance(p, Affine):
            return self.leaves([p], t, every)
        if p.op == "min" and all(isinstance(a, Affine) for a in p.args):
            return self.leaves(list(p.args), t, every)
        vals = [self.pw(a, t, every) for a in p.args]
        return self.all_(vals) if p.op == "min" else self.any_(vals)

    def _until(self, nd: nnf.Until | nnf.Release, t: int) -> _Value:
        """Until: ``max_k min(right[t+k], left[t+j] for j < k)``; release: the dual. The
        prefix over ``left`` is built once per ``t``; an until's ``left`` and a release's
        ``right`` are judged at every step of their range."""
        until = isinstance(nd, nnf.Until)
        inner, outer = (self.all_, self.any_) if until else (self.any_, self.all_)
        prefix: _Value = until  # the empty prefix: true / false
        out = []
        for k in range(nd.b + 1):
            if k >= nd.a:
                out.append(inner([self.node(nd.right, t + k, not until), prefix]))
            prefix = inner([prefix, self.node(nd.left, t + k, until)])
        return outer(out)

    def conjunction(self, nd: nnf.And, t: int, every: bool) -> _Value:
        """An :class:`nnf.And` of predicates whose pieces are all affine leaves under
        ``min`` is one group (:meth:`leaves`); any other is a conjunction of values."""
        group: list[Affine] = []
        for a in nd.args:
            p = (piecewise(a.expr, self.problem.states, self.problem.consts)
                 if isinstance(a, nnf.Atom) else None)
            if isinstance(p, MinMax) and p.op == "min" and all(
                    isinstance(q, Affine) for q in p.args):
                group.extend(p.args)
            elif isinstance(p, Affine):
                group.append(p)
            else:
                return self.all_([self.node(a, t, every) for a in nd.args])
        return self.leaves(group, t, every)

    def node(self, nd: nnf.Node, t: int, every: bool = False) -> _Value:
        """The value of ``nd`` at step ``t``; ``every``: its leaves hold between the
        steps too (``between``; the nearest temporal operator above is universal)."""
        every = every and self.between is not None
        key = (id(nd), t, every)
        if key not in self.memo:
            self.keep.append(nd)
            self.memo[key] = self._node(nd, t, every)
        return self.memo[key]

    def _node(self, nd: nnf.Node, t: int, every: bool) -> _Value:
        if self.end is not None and t > self.end:
            return True
        if t >= len(self.X):
            raise Unsupported
        if isinstance(nd, nnf.Atom):
            p = piecewise(nd.expr, self.problem.states, self.problem.consts)
            if p is None:
                raise Unsupported
            return self.pw(p, t, every)
        if isinstance(nd, nnf.Const):
            return nd.value > 0
        if isinstance(nd, nnf.And):
            return self.conjunction(nd, t, every)
        if isinstance(nd, nnf.Or):
            return self.any_([self.node(a, t, every) for a in nd.args])
        if isinstance(nd, nnf.Always):
            return self.all_([self.node(nd.arg, t + k, True) for k in range(nd.a, nd.b + 1)])
        if isinstance(nd, nnf.Eventually):
            return self.any_([self.node(nd.arg, t + k) for k in range(nd.a, nd.b + 1)])
        if isinstance(nd, nnf.Until | nnf.Release):
            return self._until(nd, t)
        raise Unsupported
