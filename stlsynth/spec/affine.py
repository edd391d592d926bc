"""Piecewise-affine forms of predicate expressions (torch-free).

:func:`piecewise` writes an expression over the states as a tree of affine leaves under
``min`` / ``max`` (:class:`Affine`, :class:`MinMax`), or says it is not one (None): a
product or a power of states, ``exp``, a division by a state. Boxes written as
conjunctions of comparisons, half-planes, ``abs(x - c) < r`` and ``min``/``max`` of such
are; discs are not. Two users: the mixed-integer planner (:mod:`stlsynth.train.milp`),
which encodes each leaf as a linear constraint, and the spec's geometry
(:func:`thresholds`), which bounds the training's input normalisation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from stlsynth.spec import ast, nnf

#: A tree with more leaves than this is reported as not piecewise affine (its encoding
#: would be too large to be worth it).
MAX_LEAVES = 64


@dataclass(frozen=True)
class Affine:
    """``coef . x + const`` over the states ``x [n]``."""

    coef: tuple[float, ...]
    const: float

    @property
    def is_const(self) -> bool:
        return not any(self.coef)


@dataclass(frozen=True)
class MinMax:
    """``op(args)`` with ``op`` ``"min"`` or ``"max"``."""

    op: str
    args: tuple[Affine | MinMax, ...]


PW = Affine | MinMax


class _NotPiecewise(Exception):
    pass


def piecewise(expr: ast.Expr, states: Sequence[str],
              consts: Mapping[str, float] | None = None) -> PW | None:
    """The piecewise-affine tree of ``expr`` over ``states`` (constants from ``consts``
    and the built-ins), or None when it is not piecewise affine or has more than
    :data:`MAX_LEAVES` leaves."""
    table = {**ast.BUILTIN_CONSTANTS, **dict(consts or {})}
    try:
        out = _Decompose({s: i for i, s in enumerate(states)}, table).run(expr)
    except (_NotPiecewise, ArithmeticError, ValueError):
        return None
    return out if leaves(out) <= MAX_LEAVES else None


def leaves(pw: PW) -> int:
    """The number of affine leaves of ``pw``."""
    return 1 if isinstance(pw, Affine) else sum(leaves(a) for a in pw.args)


def atoms(node: nnf.Node) -> list[nnf.Atom]:
    """The predicates of an NNF tree, each once (first occurrence order)."""
    out: dict[int, nnf.Atom] = {}
    stack = [node]
    while stack:
        nd = stack.pop()
        if isinstance(nd, nnf.Atom):
            out.setdefault(id(nd), nd)
        stack.extend(reversed(nnf.children(nd)))
    return list(out.values())


def thresholds(problem: nnf.Problem) -> list[list[float]]:
    """Per state, the values where a one-state affine leaf of a predicate changes sign
    (``x >= 4`` gives 4 for ``x``): the spec's geometry along that state. A predicate
    that is not piecewise affine contributes nothing."""
    n = len(problem.states)
    out: list[list[float]] = [[] for _ in range(n)]
    for atom in atoms(problem.node):
        pw = piecewise(atom.expr, problem.states, problem.consts)
        for leaf in _leaf_list(pw) if pw is not None else ():
            used = [i for i, c in enumerate(leaf.coef) if c]
            if len(used) == 1:
                i = used[0]
                out[i].append(-leaf.const / leaf.coef[i])
    return out


def _leaf_list(pw: PW) -> list[Affine]:
    return [pw] if isinstance(pw, Affine) else [x for a in pw.args for x in _leaf_list(a)]


class _Decompose:
    def __init__(self, index: dict[str, int], consts: dict[str, float]):
        self.index, self.consts, self.n = index, consts, len(index)

    def const(self, v: float) -> Affine:
        if not math.isfinite(v):
            raise _NotPiecewise
        return Affine((0.0,) * self.n, float(v))

    def run(self, e: ast.Expr) -> PW:
        if isinstance(e, ast.Num):
            return self.const(e.value)
        if isinstance(e, ast.Name):
            if e.id in self.index:
                coef = [0.0] * self.n
                coef[self.index[e.id]] = 1.0
                return Affine(tuple(coef), 0.0)
            if e.id in self.consts:
                return self.const(self.consts[e.id])
            raise _NotPiecewise
        if isinstance(e, ast.Neg):
            return _scale(self.run(e.arg), -1.0)
        if isinstance(e, ast.BinOp):
            out = self._binop(e.op, self.run(e.left), self.run(e.right))
            if leaves(out) > MAX_LEAVES:  # stop before the distribution grows further
                raise _NotPiecewise
            return out
        if isinstance(e, ast.Call):
            args = [self.run(a) for a in e.args]
            if e.func in ("min", "max"):
                return MinMax(e.func, tuple(args)) if len(args) > 1 else args[0]
            if e.func == "abs":
                (a,) = args
                return MinMax("max", (a, _scale(a, -1.0)))
            if all(isinstance(a, Affine) and a.is_const for a in args):
                return self.const(ast.FUNCTION_TABLE[e.func][1](*(a.const for a in args)))
        raise _NotPiecewise

    def _binop(self, op: str, l: PW, r: PW) -> PW:
        lc = isinstance(l, Affine) and l.is_const
        rc = isinstance(r, Affine) and r.is_const
        if lc and rc:
            return self.const(ast.BINARY_OPS[op](l.const, r.const))
        if op == "+":
            return _add(l, r)
        if op == "-":
            return _add(l, _scale(r, -1.0))
        if op == "*" and (lc or rc):
            return _scale(r, l.const) if lc else _scale(l, r.const)
        if op == "/" and rc and r.const != 0:
            return _scale(l, 1.0 / r.const)
        if op == "^" and rc and r.const == 1.0:
            return l
        raise _NotPiecewise


def _scale(pw: PW, c: float) -> PW:
    if isinstance(pw, Affine):
        return Affine(tuple(c * a for a in pw.coef), c * pw.const)
    op = pw.op if c >= 0 else ("max" if pw.op == "min" else "min")
    return MinMax(op, tuple(_scale(a, c) for a in pw.args))


def _add(l: PW, r: PW) -> PW:
    if isinstance(l, MinMax):
        return MinMax(l.op, tuple(_add(a, r) for a in l.args))
    if isinstance(r, MinMax):
        return MinMax(r.op, tuple(_add(l, a) for a in r.args))
    return Affine(tuple(a + b for a, b in zip(l.coef, r.coef, strict=True)),
                  l.const + r.const)
