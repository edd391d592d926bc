"""Arithmetic expressions (AST) lowered to torch functions over state tensors.

``lower_expr(expr, states, consts)`` compiles once into a closure ``fn(X[..., n]) -> [...]``
that works for any float dtype and device. Constant sub-expressions are folded at lowering
time, so ``2/3*((x-2)^2 + ...)`` costs one multiply by a Python float per evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch

from stlsynth.errors import UsageError, did_you_mean
from stlsynth.spec import ast

ExprFn = Callable[[torch.Tensor], torch.Tensor]
_Lowered = float | Callable[["Columns"], torch.Tensor]

#: ``torch.<name>`` of every one-argument function of :data:`stlsynth.spec.ast.FUNCTION_TABLE`
#: (a view of that one table, not a second one).
_UNARY_TORCH = {name: getattr(torch, name) for name, (arity, _) in ast.FUNCTION_TABLE.items()
                if arity == 1}


def lower_expr(expr: ast.Expr, states: Sequence[str],
               consts: Mapping[str, float] | None = None) -> ExprFn:
    """Compile an expression into ``fn(X[..., n]) -> [...]``.

    Args:
        expr: an AST expression over state names, constants and numbers.
        states: state names; ``X[..., i]`` is ``states[i]``.
        consts: named constants (the built-ins ``pi`` and ``e`` are always known).

    Raises:
        UsageError: an unknown name or function, a wrong arity, or a constant
            sub-expression with no value (``log(-1)``, ``1/0``).
    """
    fn = lower_columns(expr, states, consts)
    return lambda X: fn(Columns(X))


class Columns:
    """The state columns ``X[..., i]`` of ``X[..., n]``, each made once (so a backward pass
    scatters one gradient per state, not one per reference)."""

    __slots__ = ("X", "_cache")

    def __init__(self, X: torch.Tensor):
        self.X, self._cache = X, {}

    def __getitem__(self, i: int) -> torch.Tensor:
        col = self._cache.get(i)
        if col is None:
            col = self._cache[i] = self.X[..., i]
        return col

    def full(self, value: float) -> torch.Tensor:
        return self.X.new_full(self.X.shape[:-1], value)


class Window:
    """Steps ``lo .. hi`` of the columns of a trajectory ``[..., T+1, n]``: ``[..., L]``."""

    __slots__ = ("cols", "lo", "hi")

    def __init__(self, cols: Columns, lo: int, hi: int):
        self.cols, self.lo, self.hi = cols, lo, hi

    def __getitem__(self, i: int) -> torch.Tensor:
        return self.cols[i][..., self.lo:self.hi + 1]

    def full(self, value: float) -> torch.Tensor:
        X = self.cols.X
        return X.new_full((*X.shape[:-2], self.hi - self.lo + 1), value)


def lower_columns(expr: ast.Expr, states: Sequence[str],
                  consts: Mapping[str, float] | None = None
                  ) -> Callable[[Columns | Window], torch.Tensor]:
    """Like :func:`lower_expr`, but over a :class:`Columns` / :class:`Window` (used by the
    formula lowerings, which share one :class:`Columns` per evaluation)."""
    index = {s: i for i, s in enumerate(states)}
    table = {**ast.BUILTIN_CONSTANTS, **dict(consts or {})}
    lowered = _Lowering(index, table).run(expr)
    if isinstance(lowered, float):
        value = lowered
        return lambda C: C.full(value)
    return lowered


class _Lowering:
    def __init__(self, index: dict[str, int], consts: dict[str, float]):
        self.index, self.consts = index, consts

    def run(self, e: ast.Expr) -> _Lowered:
        if isinstance(e, ast.Num):
            return float(e.value)
        if isinstance(e, ast.Name):
            return self._name(e.id)
        if isinstance(e, ast.Neg):
            f = self.run(e.arg)
            if isinstance(f, float):
                return -f
            return lambda C: -f(C)
        if isinstance(e, ast.BinOp):
            return self._binop(e.op, self.run(e.left), self.run(e.right))
        if isinstance(e, ast.Call):
            return self._call(e)
        raise UsageError(f"Cannot lower expression node {type(e).__name__}.")

    def _name(self, name: str) -> _Lowered:
        if name in self.index:
            i = self.index[name]
            return lambda C: C[i]
        if name in self.consts:
            return float(self.consts[name])
        known = [*self.index, *self.consts]
        raise UsageError(f'Unknown name "{name}" in an expression.{did_you_mean(name, known)}'
                         f" Known states: {', '.join(self.index) or 'none'}; constants: "
                         f"{', '.join(self.consts)}.")

    def _binop(self, op: str, l: _Lowered, r: _Lowered) -> _Lowered:
        if isinstance(l, float) and isinstance(r, float):
            return _const(lambda: ast.BINARY_OPS[op](l, r), f"{l} {op} {r}")
        if op == "^" and isinstance(r, float):
            if r == 2.0:
                return lambda C: torch.square(l(C))
            if r == 1.0:
                return l
            return lambda C: l(C) ** r
        if isinstance(l, float):
            return {"+": lambda C: l + r(C), "-": lambda C: l - r(C),
                    "*": lambda C: l * r(C), "/": lambda C: l / r(C),
                    "^": lambda C: torch.pow(l, r(C))}[op]
        if isinstance(r, float):
            return {"+": lambda C: l(C) + r, "-": lambda C: l(C) - r,
                    "*": lambda C: l(C) * r, "/": lambda C: l(C) / r}[op]
        return {"+": lambda C: l(C) + r(C), "-": lambda C: l(C) - r(C),
                "*": lambda C: l(C) * r(C), "/": lambda C: l(C) / r(C),
                "^": lambda C: torch.pow(l(C), r(C))}[op]

    def _call(self, e: ast.Call) -> _Lowered:
        if e.func not in ast.FUNCTIONS:
            raise UsageError(f'Unknown function "{e.func}".{did_you_mean(e.func, ast.FUNCTIONS)}'
                             f" Known functions: {', '.join(ast.FUNCTIONS)}.")
        arity = ast.FUNCTIONS[e.func]
        if (arity is None and not e.args) or (arity is not None and len(e.args) != arity):
            want = "one or more arguments" if arity is None else f"{arity} argument(s)"
            raise UsageError(f"{e.func}() takes {want}, got {len(e.args)}.")
        args = [self.run(a) for a in e.args]
        if e.func in _UNARY_TORCH:
            (f,) = args
            if isinstance(f, float):
                return _const(lambda: ast.FUNCTION_TABLE[e.func][1](f), f"{e.func}({f})")
            tf = _UNARY_TORCH[e.func]
            return lambda C: tf(f(C))
        return _minmax(e.func, args)


def _minmax(func: str, args: list[_Lowered]) -> _Lowered:
    consts = [a for a in args if isinstance(a, float)]
    fns = [a for a in args if not isinstance(a, float)]
    c = ast.FUNCTION_TABLE[func][1](*consts) if consts else None
    if not fns:
        return c
    pair = torch.minimum if func == "min" else torch.maximum

    def tensors(C) -> torch.Tensor:
        out = fns[0](C)
        for f in fns[1:]:
            out = pair(out, f(C))
        return out

    if c is None:
        return tensors if len(fns) > 1 else fns[0]
    if func == "min":
        return lambda C: torch.clamp(tensors(C), max=c)
    return lambda C: torch.clamp(tensors(C), min=c)




def _const(compute: Callable[[], float], text: str) -> float:
    try:
        value = compute()
    except (ZeroDivisionError, ValueError, OverflowError) as exc:
        raise UsageError(f"The constant sub-expression {text} has no real value ({exc}); "
                         "fix the expression.") from None
    if isinstance(value, complex):
        raise UsageError(f"The constant sub-expression {text} is not real; fix the expression.")
    return float(value)
