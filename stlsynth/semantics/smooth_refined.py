"""The smooth CBF of a spec with ``substeps K > 1``: step-level windows on the refined path.

The exact semantics of ``substeps K`` (:mod:`stlsynth.semantics.substeps`) are the ordinary
ones on the refined trajectory ``X [..., H*K+1, n]`` with every interval bound scaled by
``K``. Lowering the scaled formula as it stands (what :class:`~stlsynth.semantics.smooth.
SmoothCBF` did first) evaluates every predicate at all ``H*K+1`` rows and reduces windows
``K`` times as wide, with ``(b-a)K+1`` weights per ``F`` / ``U``: training cost 5-6x the plain
run's on the suite's many-predicate problems. This lowering keeps the smooth value a sound
lower bound of that exact robustness (every step below is <= its exact counterpart and
monotone) while working at step granularity wherever soundness allows:

* **Existential choices at the steps only.** ``F[a,b] phi`` at row ``t`` is the form over
  ``phi(t + jK)``, ``j = a..b`` (``b-a+1`` weights, as without substeps), and the candidates
  of ``l U[a,b] r`` are the rows ``t + kK`` (``k = a..b``): a max over a subset of the rows is
  at most the max over all of them. So for training a visit that happens only between two
  steps does not count (the exact semantics, which certify, count it).
* **Universal reductions by cells.** Cell ``c`` is the rows ``cK .. cK+K-1`` (step ``c`` and
  its ``K-1`` intermediate states). ``G[a,b] phi`` at a step row ``t = sK`` is the softmin of
  the cell bounds of ``phi`` over cells ``s+a .. s+b-1`` and ``phi`` at the row ``(s+b)K``
  (a ``before_next`` G: cells ``s+a .. s+b``), ``b-a+1`` operands; the left operand of an
  until enters its prefix softmin by cells likewise. The cell bound of a node:

  - a predicate: its exact minimum over the cell's ``K`` rows. One that reads a single state
    monotonically (``x >= 8``, ``2*y - 1 <= 0``: :func:`monotone_in`) is evaluated once per
    cell, at that state's cell minimum or maximum (shared by every such predicate); any
    other at every row, then ``amin``;
  - ``&``: the softmin of its operands' cell bounds; ``|``: the node's form over them
    (<= the max of the operands' cell minima <= the cell minimum of the max);
  - a temporal node: the softmin (with the asking operator's eta) of its values at the
    cell's rows; nested softmins with one eta compose exactly, so there this is the flat
    softmin over the rows.

  So a state formula's ``&`` / ``|`` run on ``H+1`` cells, not ``H*K+1`` rows; the price is
  that ``|`` picks one disjunct per cell (a path that rounds an avoided box's corner within
  one step must keep one face's side for the whole step).
* What does not start at a step row (operators nested under a temporal operator evaluated at
  every row, and every release, whose universal candidate ranges over all rows) is lowered on
  the rows with the scaled bounds, the existential windows taking every ``K``-th row.

Signals are ``[..., L]`` over the refined rows ``lo, lo+s, .., hi`` (``s`` is ``1``, or
``K`` with ``lo`` a multiple of ``K``: the step rows), cell bounds ``[..., c_hi-c_lo+1]``
over cells ``c_lo .. c_hi``. Parameters (:func:`~stlsynth.semantics.substeps.smooth_node`):
``F`` / ``U`` keep their plain ``b-a+1`` weights, a release has ``bK+1``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from stlsynth.semantics import nnf, sliding
from stlsynth.semantics.expr import Columns, lower_columns
from stlsynth.semantics.layout import ParamSlot
from stlsynth.spec import ast
from stlsynth.spec.model import WEIGHT_FORMS

SmoothFn = Callable[[Columns, dict[str, Any]], torch.Tensor]


class _Rows:
    """Rows ``lo, lo+s, .., hi`` of the columns of a refined trajectory: ``[..., L]``."""

    __slots__ = ("cols", "lo", "hi", "s")

    def __init__(self, cols: Columns, lo: int, hi: int, s: int):
        self.cols, self.lo, self.hi, self.s = cols, lo, hi, s

    def __getitem__(self, i: int) -> torch.Tensor:
        if self.s == 1:
            return self.cols[i][..., self.lo:self.hi + 1]
        # step rows: one contiguous copy per column and range (a strided view would cost
        # every predicate reading it a slow kernel, and a full-length gradient each)
        key = ("rows", i, self.lo, self.hi, self.s)
        out = self.cols._cache.get(key)
        if out is None:
            out = self.cols._cache[key] = \
                self.cols[i][..., self.lo:self.hi + 1:self.s].contiguous()
        return out

    def full(self, value: float) -> torch.Tensor:
        X = self.cols.X
        return X.new_full((*X.shape[:-2], (self.hi - self.lo) // self.s + 1), value)


class _Column:
    """One state column given as a tensor (a cell minimum or maximum), for a predicate
    that reads only that column (:func:`monotone_in`)."""

    __slots__ = ("i", "col")

    def __init__(self, i: int, col: torch.Tensor):
        self.i, self.col = i, col

    def __getitem__(self, i: int) -> torch.Tensor:
        if i != self.i:
            raise AssertionError(f"a one-column predicate read column {i}, not {self.i}")
        return self.col

    def full(self, value: float) -> torch.Tensor:
        return self.col.new_full(self.col.shape, value)


def monotone_in(expr: ast.Expr, states) -> tuple[int, int] | None:
    """``(i, +1 / -1)`` when ``expr`` reads only state ``i`` and is non-decreasing (+1) or
    non-increasing (-1) in it, built from that state and number literals by ``+``, ``-``,
    unary minus and ``*`` / ``/`` by a literal (each step is monotone also in floating
    point, rounding being monotone); None otherwise."""
    index = {name: i for i, name in enumerate(states)}
    used: set[int] = set()

    def literal(e) -> float | None:
        if isinstance(e, ast.Num):
            return float(e.value)
        if isinstance(e, ast.Neg):
            v = literal(e.arg)
            return None if v is None else -v
        return None

    def sign(e) -> int | None:          # 0: a literal
        if literal(e) is not None:
            return 0
        if isinstance(e, ast.Name):
            if e.id not in index:
                return None
            used.add(index[e.id])
            return 1
        if isinstance(e, ast.Neg):
            s = sign(e.arg)
            return None if s is None else -s
        if isinstance(e, ast.BinOp) and e.op in "+-":
            sl, sr = sign(e.left), sign(e.right)
            if sl is None or sr is None:
                return None
            sr = -sr if e.op == "-" else sr
            if sl and sr and sl != sr:
                return None
            return sl or sr
        if isinstance(e, ast.BinOp) and e.op in "*/":
            lit_r = literal(e.right)
            if lit_r is not None and lit_r != 0:
                s = sign(e.left)
                return None if s is None else s * (1 if lit_r > 0 else -1)
            lit_l = literal(e.left)
            if e.op == "*" and lit_l is not None and lit_l != 0:
                s = sign(e.right)
                return None if s is None else s * (1 if lit_l > 0 else -1)
        return None

    s = sign(expr)
    if not s or len(used) != 1:
        return None
    return used.pop(), s


def _cell_extreme(C: Columns, i: int, c_lo: int, c_hi: int, K: int, low: bool
                  ) -> torch.Tensor:
    """The minimum (``low``) or maximum of column ``i`` over each cell ``c_lo .. c_hi``:
    ``[..., c_hi-c_lo+1]``, made once per evaluation (every predicate on that column shares
    it, and so does the backward pass)."""
    key = ("cell", i, c_lo, c_hi, K, low)
    out = C._cache.get(key)
    if out is None:
        cells = C[i][..., c_lo * K:c_hi * K + K].unflatten(-1, (c_hi - c_lo + 1, K))
        out = C._cache[key] = cells.amin(-1) if low else cells.amax(-1)
    return out


def _temporal(node: nnf.Node) -> bool:
    return isinstance(node, nnf.Always | nnf.Eventually | nnf.Until | nnf.Release)


class RefinedLowering:
    """Node + refined rows ``lo..hi`` by ``s`` -> closure ``(Columns(X), P) -> [..., L]``
    (``node`` unscaled: bounds in steps; the module docstring says what each node does)."""

    def __init__(self, problem: nnf.Problem, slots: tuple[ParamSlot, ...], form: str, K: int):
        self.states, self.consts, self.form, self.K = problem.states, problem.consts, form, K
        self.lam_of = {s.path: s.name for s in slots if s.kind == "lambda" and s.path is not None}
        self.beta_of = {s.path: s.name for s in slots if s.kind == "beta"}
        self.k_of = {s.path: s.name for s in slots if s.kind == "sharpness"}

    # ------------------------------------------------------------------ helpers

    def _disj(self, node, path):
        from stlsynth.semantics.smooth import disjoin, never_infinite

        beta, kname, form = self.beta_of.get(path), self.k_of.get(path), self.form
        finite = never_infinite(node)

        def disj(v, P, dim=-1):
            return disjoin(v, P[beta], form, P[kname] if kname is not None else None, dim,
                           finite)
        return disj

    def _lam(self, path) -> str:
        return self.lam_of.get(path, "lam")

    # ------------------------------------------------------------------ rows

    def run(self, node: nnf.Node, lo: int, hi: int, s: int, path: tuple[int, ...]) -> SmoothFn:
        """``node`` at the refined rows ``lo, lo+s, .., hi`` -> ``[..., (hi-lo)//s + 1]``."""
        from stlsynth.semantics.smooth import (
            _blocked,
            _release,
            _release_valued,
            _until,
            never_infinite,
            softmin,
        )

        K = self.K
        if lo == hi and lo % K == 0:
            s = K                      # one step row: its operands may stay on step rows
        aligned = s == K
        if isinstance(node, nnf.Atom):
            f = lower_columns(node.expr, self.states, self.consts)
            return lambda C, P: f(_Rows(C, lo, hi, s))
        if isinstance(node, nnf.Const):
            value = node.value
            return lambda C, P: _Rows(C, lo, hi, s).full(value)
        lam = self._lam(path)
        if isinstance(node, nnf.And | nnf.Or):
            kids = [self.run(c, lo, hi, s, (*path, j)) for j, c in enumerate(node.args)]

            def stacked(C, P):
                return torch.stack([k(C, P) for k in kids], 0)       # [c, ..., L]
            if isinstance(node, nnf.And):
                return lambda C, P: softmin(stacked(C, P), P[lam][1], P[lam][1], 0)
            disj = self._disj(node, path)
            return lambda C, P: disj(stacked(C, P), P, 0)
        a, b = node.a, node.b
        if isinstance(node, nnf.Eventually):
            disj = self._disj(node, path)
            width = b - a + 1
            if aligned:                # steps t+a .. t+b of step rows t: the plain windows
                g = self.run(node.arg, lo + a * K, hi + b * K, K, (*path, 0))
                windows = ((lambda C, P: g(C, P).unsqueeze(-2)) if lo == hi
                           else (lambda C, P: g(C, P).unfold(-1, width, 1)))

                def direct(C, P):
                    return disj(windows(C, P), P)
                if never_infinite(node) and sliding.usable(width, (hi - lo) // K + 1):
                    return _blocked(node, width, g, direct, self.form, lam,
                                    self.beta_of.get(path), self.k_of.get(path))
                return direct
            g = self.run(node.arg, lo + a * K, hi + b * K, 1, (*path, 0))
            wide = (b - a) * K + 1
            return lambda C, P: disj(g(C, P).unfold(-1, wide, 1)[..., ::K], P)
        if isinstance(node, nnf.Always):
            if aligned:
                return self._always_cells(node, lo, hi, path, lam)
            last = (b + 1) * K - 1 if node.before_next else b * K
            wide = last - a * K + 1
            g = self.run(node.arg, lo + a * K, hi + last, 1, (*path, 0))
            return lambda C, P: softmin(g(C, P).unfold(-1, wide, 1), *P[lam])
        if isinstance(node, nnf.Until):
            disj = self._disj(node, path)
            right = self.run(node.right, lo + a * K, hi + b * K, s, (*path, 1))
            if aligned:                # the plain until over cells: prefix k = cells < k
                left = self.cells(node.left, lo // K, hi // K + b - 1, (*path, 0), lam)
                return _until(a, b, left, right, lam, disj)
            left = self.run(node.left, lo, hi + b * K - 1, 1, (*path, 0))
            return _until_rows(a, b, K, left, right, lam, disj)
        if isinstance(node, nnf.Release):
            A, B = a * K, b * K        # on the rows, with the scaled bounds
            left = self.run(node.left, lo, hi + B - 1, 1, (*path, 0))
            right = self.run(node.right, lo + A, hi + B, 1, (*path, 1))
            if WEIGHT_FORMS[self.form].sharpness:
                rel = _release_valued(A, B, left, right, lam, self.beta_of[path],
                                      self.k_of[path], self.form)
            else:
                rel = _release(A, B, left, right, lam, self.beta_of[path], self.form)
            if s == 1:
                return rel
            return lambda C, P: rel(C, P)[..., ::K]
        raise TypeError(f"The refined smooth semantics has no lowering for "
                        f"{type(node).__name__}; add it to "
                        "stlsynth.semantics.smooth_refined.RefinedLowering.run.")

    def _always_cells(self, node: nnf.Always, lo: int, hi: int, path, lam: str) -> SmoothFn:
        """``G[a,b]`` at step rows: softmin over cells ``s+a .. s+b-1`` and the row of step
        ``s+b`` (``before_next``: cells ``s+a .. s+b``) -> ``[..., L]``."""
        from stlsynth.semantics.smooth import softmin

        K, a, b = self.K, node.a, node.b
        n_cells = b - a + (1 if node.before_next else 0)
        c_lo, c_hi = lo // K, hi // K
        row = None if node.before_next else self.run(node.arg, lo + b * K, hi + b * K, K,
                                                     (*path, 0))
        if n_cells == 0:
            return row
        cells = self.cells(node.arg, c_lo + a, c_hi + a + n_cells - 1, (*path, 0), lam)

        def always(C, P):
            v = cells(C, P).unfold(-1, n_cells, 1)                   # [..., L, n_cells]
            if row is not None:
                v = torch.cat([v, row(C, P).unsqueeze(-1)], -1)      # [..., L, n_cells+1]
            return softmin(v, *P[lam])
        return always

    # ------------------------------------------------------------------ cells

    def cells(self, node: nnf.Node, c_lo: int, c_hi: int, path: tuple[int, ...], lam: str
              ) -> SmoothFn:
        """A lower bound of the minimum of ``node`` over each cell ``c_lo .. c_hi`` (rows
        ``cK .. cK+K-1``) -> ``[..., c_hi-c_lo+1]``; ``lam``: the eta of the universal
        operator asking (for a temporal node's softmin over its rows)."""
        from stlsynth.semantics.smooth import softmin

        K, n = self.K, c_hi - c_lo + 1
        if isinstance(node, nnf.Atom):
            f = lower_columns(node.expr, self.states, self.consts)
            mono = monotone_in(node.expr, self.states)
            if mono is not None:       # f(cell min / max of its column): the same value
                i, up = mono

                def one_column(C, P):
                    return f(_Column(i, _cell_extreme(C, i, c_lo, c_hi, K, up > 0)))
                return one_column

            def atom(C, P):
                v = f(_Rows(C, c_lo * K, c_hi * K + K - 1, 1))         # [..., n*K]
                return v.unflatten(-1, (n, K)).amin(-1)              # exact cell minimum
            return atom
        if isinstance(node, nnf.Const):
            value = node.value
            return lambda C, P: _Rows(C, c_lo, c_hi, 1).full(value)
        if isinstance(node, nnf.And | nnf.Or):
            own = self._lam(path)
            kids = [self.cells(c, c_lo, c_hi, (*path, j), lam) for j, c in enumerate(node.args)]

            def stacked(C, P):
                return torch.stack([k(C, P) for k in kids], 0)       # [c, ..., n]
            if isinstance(node, nnf.And):
                return lambda C, P: softmin(stacked(C, P), P[own][1], P[own][1], 0)
            disj = self._disj(node, path)
            return lambda C, P: disj(stacked(C, P), P, 0)
        if _temporal(node):
            rows = self.run(node, c_lo * K, c_hi * K + K - 1, 1, path)

            def temporal(C, P):
                return softmin(rows(C, P).unflatten(-1, (n, K)), *P[lam])
            return temporal
        raise TypeError(f"The refined smooth semantics has no cell bound for "
                        f"{type(node).__name__}; add it to "
                        "stlsynth.semantics.smooth_refined.RefinedLowering.cells.")


def _until_rows(a: int, b: int, K: int, left: SmoothFn, right: SmoothFn, lam: str,
                disj: Callable[[torch.Tensor, dict[str, Any]], torch.Tensor]) -> SmoothFn:
    """``l U[a,b] r`` at every row ``t`` (``left [..., L + bK - 1]`` from ``t``, ``right
    [..., L + (b-a)K]`` from ``t + aK``): the form over candidates ``k = a..b`` of the
    softmin of ``r(t + kK)`` and ``l`` at the rows ``t .. t+kK-1``."""
    def until(C, P):
        eta3, eta2 = P[lam]
        rw = right(C, P).unfold(-1, (b - a) * K + 1, 1)[..., ::K] * -eta3   # [..., L, b-a+1]
        lw = left(C, P).unfold(-1, b * K, 1) * -eta3                         # [..., L, bK]
        prefix = torch.logcumsumexp(lw, -1)[..., K - 1::K]                   # k = 1..b
        return disj(sliding.until_choices(rw, prefix, a) / -eta3, P)

    return until
