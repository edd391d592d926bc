"""A mixed-integer planner for linear problems (``plan_milp``): the plan of greatest
robustness, then the smoothest plan near it.

Where the dynamics are affine in the state and the bounded control (checked numerically
at every step, :func:`linear_model`) and every predicate is piecewise affine
(:func:`stlsynth.spec.affine.piecewise`), the best open-loop plan from the initial set's
centre is a mixed-integer linear program (the encoding of Raman et al. 2014 and stlpy,
here with one margin ``r``): each affine leaf of a predicate at a step gets a binary ``z``
with ``leaf(x_t) >= r`` when ``z = 1`` (big-M, from a box around the spec's geometry);
conjunctions, ``G`` and the until's prefix bound a [0, 1] value from above by each
operand, disjunctions and ``F`` by the sum of their operands, and the formula's value is 1.
The formula then holds with margin ``r`` under the binaries that are 1, so the largest
``r`` is the largest exact robustness. HiGHS (scipy.optimize.milp) solves it twice: the
greatest margin ``r*``, then the least total variation of the controls among plans whose
margin is at least ``_KEEP`` of it. The gradient search of :mod:`stlsynth.train.plan`
returns bang-bang sequences where a long horizon leaves the ascent many equivalent ways
to fail (the patrol, docs/training.md "Where it failed"); a smooth plan that places every
visit is what a feedback controller can be fitted to.

Solves are bounded by node counts (deterministic) and a wall-clock guard.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from stlsynth.spec import nnf
from stlsynth.spec.affine import Affine, MinMax, piecewise
from stlsynth.spec.ceiling import robustness_ceiling

#: The fraction of the control box the plan may use: the bound's inverse (raw controls)
#: stays finite, and the fitted controller has room to correct.
_SHRINK = 0.95
#: The second solve keeps plans whose margin is at least this fraction of the best one.
_KEEP = 0.8
#: Branch-and-bound nodes of the first solve (the greatest margin) and of the second (the
#: smoothest plan near it): deterministic limits. With 300 for the first, di_two_goals'
#: margin stays at -0.76 (3000: 0.5, the optimum; benchmarks/milp_plans.py).
_NODES_BEST = 3_000
_NODES_SMOOTH = 300
#: A wall-clock guard in seconds over both solves (only a pathological problem reaches it;
#: then the plan depends on the machine's speed).
_TIME_LIMIT = 300.0
#: Horizons above this plan over receding windows of :data:`WINDOW` steps
#: (:func:`plan_receding`; ``plan_window`` None): patrol_200's whole program (1206 binaries)
#: reaches the time guard with margin -1, the H = 100 patrol's (606) solves in about 40 s.
LONG_HORIZON = 150
WINDOW = 40
#: Node limits of a window's two solves (a 40-step window of patrol_200, 246 binaries:
#: about 9 s and 8 s on this shared machine).
_WINDOW_NODES = (300, 100)
#: A window's first solve seeks a margin of at most this fraction of the formula's bound:
#: the search for the greatest margin is what the node limits cut short (the bound is
#: seldom proved), while a plan at half of it is found and is proved best at once.
_WINDOW_CAP = 0.5
#: A committed predicate counts as met down to this relative tolerance below the windows'
#: margin (the solver's states meet its rows to about 1e-9).
_COMMIT_TOL = 1e-6
#: The relative error up to which a step counts as affine.
_AFFINE_TOL = 1e-6
#: Dynamics that are not affine but nearly so over the control box and the states' spread
#: (the quadrotor's ``g tan(u)``, tilt within 0.1 rad: 1.5e-4) are planned with their
#: tangent model when its relative error stays below this; the plan is only a warm start,
#: scored on the true dynamics before it is used (the unicycle's and the pendulum's
#: errors are 0.2-1: no model).
_NEAR_AFFINE_TOL = 1e-3
#: Central-difference step of the tangent model, relative to the states' spread and the
#: control box's half width.
_TANGENT_STEP = 1e-4


@dataclass(frozen=True)
class LinearModel:
    """``x[t+1] = A[t] x[t] + B[t] u[t] + c[t]`` with bounded controls ``u``:
    ``A [H, n, n]``, ``B [H, n, m]``, ``c [H, n]`` (float64 numpy)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class MilpResult:
    """The planner's plan: bounded controls ``u [H, m]``, the states ``x [H+1, n]`` the
    model predicts, the margin ``r`` of the plan, the first solve's ``r_best`` and the
    solver's word on each solve (``status``)."""

    u: np.ndarray
    x: np.ndarray
    r: float
    r_best: float
    status: tuple[str, ...]
    seconds: float


def linear_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, lo: Tensor, hi: Tensor,
                 spread: Tensor, gen: torch.Generator) -> LinearModel | None:
    """The affine model of ``dyn`` at every step ``k < H`` (parameters ``p {name: [1]}``):
    finite differences of unit steps from ``x0 [n]`` and the control box's middle
    (``lo, hi [m]``), checked at 8 random points per step (states ``x0 + spread * N(0, 1)``,
    ``spread [n]``; controls uniform in the box) to a relative ``1e-6``. Where that check
    fails, the tangent model there (:func:`tangent_model`) if the dynamics are nearly
    affine; else None."""
    exact = _unit_model(dyn, x0, p, H, lo, hi, spread, gen)
    if exact is not False:
        return exact
    return tangent_model(dyn, x0, p, H, lo, hi, spread, gen)


def tangent_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, lo: Tensor, hi: Tensor,
                  spread: Tensor, gen: torch.Generator) -> LinearModel | None:
    """The tangent model of ``dyn`` at ``x0 [n]`` and the control box's middle (central
    differences of steps :data:`_TANGENT_STEP` times the states' ``spread`` and the box's
    half width), or None where its relative error at 8 random points per step (as in
    :func:`linear_model`) exceeds :data:`_NEAR_AFFINE_TOL`."""
    n, m = x0.shape[-1], lo.shape[-1]
    dt = torch.float64
    x0, lo, hi, spread = x0.to(dt), lo.to(dt), hi.to(dt), spread.to(dt)
    mid = 0.5 * (lo + hi)
    h = _TANGENT_STEP * torch.cat([spread, 0.5 * (hi - lo)]).clamp_min(1e-12)
    base = torch.cat([x0, mid])
    A, B, c = np.zeros((H, n, n)), np.zeros((H, n, m)), np.zeros((H, n))
    q = n + m
    for k in range(H):
        rx = x0 + spread * torch.randn((8, n), generator=gen, dtype=dt)
        ru = lo + (hi - lo) * torch.rand((8, m), generator=gen, dtype=dt)
        z = torch.cat([base.unsqueeze(0), base + torch.diag(h), base - torch.diag(h),
                       torch.cat([rx, ru], 1)])
        f = _steps(dyn, z, n, p, k)
        if f is None or not bool(torch.isfinite(f).all()):
            return None
        J = ((f[1:1 + q] - f[1 + q:1 + 2 * q]) / (2 * h[:, None])).T   # [n, n+m]
        off = f[0] - J @ base
        pred = z[1 + 2 * q:] @ J.T + off
        if bool(((pred - f[1 + 2 * q:]).abs() > _NEAR_AFFINE_TOL
                 * (1 + f[1 + 2 * q:].abs())).any()):
            return None
        A[k], B[k], c[k] = J[:, :n].numpy(), J[:, n:].numpy(), off.numpy()
    return LinearModel(A, B, c)


def _steps(dyn, z: Tensor, n: int, p: dict[str, Tensor], k: int) -> Tensor | None:
    """``dyn.step`` at the rows of ``z [N, n+m]`` (states, then controls), float64; None
    where the plugin fails on them (one that cannot take float64 or this batch)."""
    N = z.shape[0]
    pk = {name: v.reshape(-1)[:1].to(z.dtype).expand(N).contiguous() for name, v in p.items()}
    try:
        with torch.no_grad():
            return dyn.step(z[:, :n].contiguous(), z[:, n:].contiguous(), pk, k).to(z.dtype)
    except Exception:  # noqa: BLE001 - any plugin failure: no model
        return None


def _unit_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, lo: Tensor, hi: Tensor,
                spread: Tensor, gen: torch.Generator) -> LinearModel | None | bool:
    """:func:`linear_model`'s exact check: the model, None (the plugin fails or is not
    finite: no model at all) or False (finite but not affine: try the tangent model)."""
    n, m = x0.shape[-1], lo.shape[-1]
    dt = torch.float64
    x0, lo, hi, spread = x0.to(dt), lo.to(dt), hi.to(dt), spread.to(dt)
    mid = 0.5 * (lo + hi)
    eye = torch.eye(n + m, dtype=dt)
    A, B, c = np.zeros((H, n, n)), np.zeros((H, n, m)), np.zeros((H, n))
    for k in range(H):
        rx = x0 + spread * torch.randn((8, n), generator=gen, dtype=dt)
        ru = lo + (hi - lo) * torch.rand((8, m), generator=gen, dtype=dt)
        base = torch.cat([x0, mid])
        z = torch.cat([base.unsqueeze(0), base + eye, torch.cat([rx, ru], 1)])
        f = _steps(dyn, z, n, p, k)
        if f is None:
            return None
        if not torch.isfinite(f).all():
            return False   # e.g. tan beyond the box's unit steps: the tangent model may do
        J = (f[1:1 + n + m] - f[0]).T  # [n, n+m]
        off = f[0] - J @ base
        pred = z[1 + n + m:] @ J.T + off
        err = (pred - f[1 + n + m:]).abs()
        if bool((err > _AFFINE_TOL * (1 + f[1 + n + m:].abs())).any()):
            return False
        A[k], B[k], c[k] = J[:, :n].numpy(), J[:, n:].numpy(), off.numpy()
    return LinearModel(A, B, c)


class _Unsupported(Exception):
    pass


def _range(a: Affine, box_lo: np.ndarray, box_hi: np.ndarray) -> tuple[float, float]:
    """The least and greatest value of ``a`` over the box ``[box_lo, box_hi] [n]``."""
    lo = hi = a.const
    for i, c in enumerate(a.coef):
        if c:
            ends = (c * box_lo[i], c * box_hi[i])
            lo, hi = lo + min(ends), hi + max(ends)
    return lo, hi


class _Program:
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
        return milp(objective, integrality=np.array(self.integer),
                    bounds=Bounds(np.array(self.lb), np.array(self.ub)),
                    constraints=LinearConstraint(A, np.array(self.row_lb),
                                                 np.array(self.row_ub)),
                    options={"node_limit": nodes, "time_limit": time_limit,
                             "disp": False})


#: A Boolean value of the encoding: a variable's index, or a constant.
_Value = int | bool


class _Encoder:
    """The formula's satisfaction with margin ``r`` over the state variables ``X[t][i]``.

    A receding window (:func:`plan_receding`) encodes only steps ``start..end``: a node at a
    step after ``end`` is true (the future is left to later windows: STL looks only
    forward), and a leaf at a step before ``start`` is a constant, whether the committed
    state ``fixed[t] [n]`` meets it with margin ``threshold``."""

    def __init__(self, prog: _Program, problem: nnf.Problem, X: list[list[int] | None],
                 r: int, box_lo: np.ndarray, box_hi: np.ndarray, r_hi: float,
                 fixed: np.ndarray | None = None, threshold: float = 0.0,
                 end: int | None = None):
        self.prog, self.problem, self.X, self.r = prog, problem, X, r
        self.box_lo, self.box_hi, self.r_hi = box_lo, box_hi, r_hi
        self.fixed, self.threshold = fixed, threshold
        self.start = 0 if fixed is None else len(fixed)
        self.end = end  # None: the whole horizon, a step beyond it is not encodable
        self.memo: dict[tuple[int, int], _Value] = {}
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

    def leaves(self, group: list[Affine], t: int) -> _Value:
        """One binary ``z`` with ``a(x_t) >= r`` for every ``a`` of ``group`` when
        ``z = 1`` (a box is one binary, not four); before the window, a constant."""
        if t < self.start:
            x = self.fixed[t]
            return all(a.const + float(np.dot(a.coef, x)) >= self.threshold for a in group)
        z = self.prog.var(0.0, 1.0, integer=True)
        for a in group:
            coef = np.array(a.coef)
            used = np.nonzero(coef)[0]
            low = _range(a, self.box_lo, self.box_hi)[0]
            if not math.isfinite(low):
                raise _Unsupported
            M = self.r_hi - low + 1.0
            terms = {self.X[t][i]: float(coef[i]) for i in used}
            terms[self.r] = -1.0
            terms[z] = -M
            self.prog.row(terms, -a.const - M, math.inf)
        return z

    def pw(self, p, t: int) -> _Value:
        if isinstance(p, Affine):
            return self.leaves([p], t)
        if p.op == "min" and all(isinstance(a, Affine) for a in p.args):
            return self.leaves(list(p.args), t)
        vals = [self.pw(a, t) for a in p.args]
        return self.all_(vals) if p.op == "min" else self.any_(vals)

    def _until(self, nd: nnf.Until | nnf.Release, t: int) -> _Value:
        """Until: ``max_k min(right[t+k], left[t+j] for j < k)``; release: the dual. The
        prefix over ``left`` is built once per ``t``."""
        inner, outer = ((self.all_, self.any_) if isinstance(nd, nnf.Until)
                        else (self.any_, self.all_))
        prefix: _Value = isinstance(nd, nnf.Until)  # the empty prefix: true / false
        out = []
        for k in range(nd.b + 1):
            if k >= nd.a:
                out.append(inner([self.node(nd.right, t + k), prefix]))
            prefix = inner([prefix, self.node(nd.left, t + k)])
        return outer(out)

    def conjunction(self, nd: nnf.And, t: int) -> _Value:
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
                return self.all_([self.node(a, t) for a in nd.args])
        return self.leaves(group, t)

    def node(self, nd: nnf.Node, t: int) -> _Value:
        key = (id(nd), t)
        if key not in self.memo:
            self.keep.append(nd)
            self.memo[key] = self._node(nd, t)
        return self.memo[key]

    def _node(self, nd: nnf.Node, t: int) -> _Value:
        if self.end is not None and t > self.end:
            return True
        if t >= len(self.X):
            raise _Unsupported
        if isinstance(nd, nnf.Atom):
            p = piecewise(nd.expr, self.problem.states, self.problem.consts)
            if p is None:
                raise _Unsupported
            return self.pw(p, t)
        if isinstance(nd, nnf.Const):
            return nd.value > 0
        if isinstance(nd, nnf.And):
            return self.conjunction(nd, t)
        if isinstance(nd, nnf.Or):
            return self.any_([self.node(a, t) for a in nd.args])
        if isinstance(nd, nnf.Always):
            return self.all_([self.node(nd.arg, t + k) for k in range(nd.a, nd.b + 1)])
        if isinstance(nd, nnf.Eventually):
            return self.any_([self.node(nd.arg, t + k) for k in range(nd.a, nd.b + 1)])
        if isinstance(nd, nnf.Until | nnf.Release):
            return self._until(nd, t)
        raise _Unsupported


def plan(problem: nnf.Problem, model: LinearModel, x0: np.ndarray, lo: np.ndarray,
         hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, r_min: float | None = None,
         *, prefix: np.ndarray | None = None, u_prev: np.ndarray | None = None,
         end: int | None = None, threshold: float = 0.0, time_limit: float = _TIME_LIMIT,
          nodes: tuple[int, int] = (_NODES_BEST, _NODES_SMOOTH), r_cap: float = 1.0,
         keep_min: float = -math.inf, r_top: float = math.inf) -> MilpResult | None:
    """The plan from ``x0 [n]`` under ``model`` with bounded controls in ``[lo, hi] [m]``
    shrunk by ``_SHRINK`` about their middle, states of the predicates kept in
    ``[box_lo, box_hi] [n]`` (inf where free); None when the formula is not encodable or no
    plan is found. ``r_min``: the first solve seeks only plans of margin at least that (a
    lower bound on ``r``, so branches that cannot reach it are pruned); None at once where
    the formula's bound on ``r`` is below it.

    One window of :func:`plan_receding`: ``prefix [s, n]`` the committed states of steps
    ``0..s-1`` (``x0`` is step ``s``'s, ``u_prev [m]`` step ``s-1``'s control), ``end`` the
    window's last step (None: the horizon), ``threshold`` the margin at which the committed
    states' predicates count as met, ``time_limit`` the wall-clock guard of both solves,
    ``nodes`` their branch-and-bound node limits, ``r_cap`` the fraction of the formula's
    bound on ``r`` that the first solve seeks at most (below 1 it seeks the margin alone,
    without the total variation's tie-break, and so stops once a plan reaches the cap: no
    gap left to close; the tie-break kept the solver proving the smoothest of the plans at
    the bound until its node limit), ``keep_min`` a margin that the second solve keeps
    where the first reached it (above ``_KEEP`` of the first's), ``r_top`` a further
    bound on the margin sought under ``r_cap``.
    The result's ``u [end - s, m]`` and ``x [end - s + 1, n]`` are the window's."""
    t0 = time.perf_counter()
    H, n, m = model.B.shape
    s = 0 if prefix is None else len(prefix)
    stop = H if end is None else min(end, H)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * _SHRINK
    prog = _Program()
    X: list[list[int] | None] = [None] * s
    X.append([prog.var(float(x0[i]), float(x0[i])) for i in range(n)])
    for _ in range(s, stop):
        X.append([prog.var(float(box_lo[i]), float(box_hi[i])) for i in range(n)])
    U = [[prog.var(float(mid[j] - half[j]), float(mid[j] + half[j])) for j in range(m)]
         for _ in range(s, stop)]
    for t in range(s, stop):
        for i in range(n):
            terms = {X[t + 1][i]: 1.0}
            for a in range(n):
                terms[X[t][a]] = terms.get(X[t][a], 0.0) - float(model.A[t, i, a])
            for j in range(m):
                terms[U[t - s][j]] = -float(model.B[t, i, j])
            prog.row(terms, float(model.c[t, i]), float(model.c[t, i]))
    D = []  # |u[t+1] - u[t]| in half ranges
    if u_prev is not None and U:  # the step from the committed control into the window
        D.append([])
        for j in range(m):
            d = prog.var(0.0, math.inf)
            w = 1.0 / max(half[j], 1e-12)
            prog.row({d: 1.0, U[0][j]: -w}, -w * float(u_prev[j]), math.inf)
            prog.row({d: 1.0, U[0][j]: w}, w * float(u_prev[j]), math.inf)
            D[-1].append(d)
    for t in range(len(U) - 1):
        D.append([])
        for j in range(m):
            d = prog.var(0.0, math.inf)
            w = 1.0 / max(half[j], 1e-12)
            prog.row({d: 1.0, U[t + 1][j]: -w, U[t][j]: w}, 0.0, math.inf)
            prog.row({d: 1.0, U[t + 1][j]: w, U[t][j]: -w}, 0.0, math.inf)
            D[-1].append(d)
    finite = np.isfinite(box_lo) & np.isfinite(box_hi)
    r_hi = float(np.max(np.where(finite, box_hi - box_lo, 0.0), initial=1.0))
    # interval propagation only: the program itself is the joint bound (spec.ceiling)
    r_up = min(r_hi, robustness_ceiling(problem, box_lo, box_hi, lp=False))
    if r_min is not None and r_min > r_up:
        return None
    if r_cap < 1.0:
        r_up = min(r_up * r_cap, r_top)
    r = prog.var(-r_hi if r_min is None else max(-r_hi, r_min), r_up)
    enc = _Encoder(prog, problem, X, r, box_lo, box_hi, r_hi, fixed=prefix,
                   threshold=threshold, end=end)
    try:
        top = enc.node(problem.node, 0)
    except _Unsupported:
        return None
    if top is False:
        return None
    if top is not True:
        prog.lb[top] = 1.0
    nv = len(prog.lb)
    tv = np.zeros(nv)
    for row in D:
        for d in row:
            tv[d] = 1.0
    statuses = []
    # 1. the greatest margin (total variation only breaks ties)
    c1 = (1e-4 * tv / max(1, len(D) * m)) if r_cap >= 1.0 else np.zeros(nv)
    c1[r] -= 1.0
    res = prog.solve(c1, nodes[0], time_limit)
    statuses.append(f"{res.message} {time.perf_counter() - t0:.1f}s")
    if res.x is None:
        return None
    r_best = float(res.x[r])
    best = res.x
    # 2. the smoothest plan with at least _KEEP of that margin
    keep = _KEEP * r_best if r_best > 0 else r_best - 0.05 * r_hi
    keep = max(keep, min(keep_min, r_best))
    prog.lb[r] = keep
    left = max(1.0, time_limit - (time.perf_counter() - t0))
    res2 = prog.solve(tv, nodes[1], left)
    statuses.append(f"{res2.message} {time.perf_counter() - t0:.1f}s")
    if res2.x is not None:
        best = res2.x
    x = np.array([[best[v] for v in row] for row in X[s:]])
    u = np.array([[best[v] for v in row] for row in U])
    return MilpResult(u, x, float(best[r]), r_best, tuple(statuses),
                      time.perf_counter() - t0)


def plan_receding(problem: nnf.Problem, model: LinearModel, x0: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, window: int,
                  floor: float | None = None) -> MilpResult | None:
    """:func:`plan` over receding windows, for horizons whose whole program is too large
    (patrol_200: 1206 binaries, the first solve stops at the time guard with margin -1).

    Each window encodes steps ``s..s+window`` (about ``window / H`` of the binaries; later
    steps are left true), from the committed state at ``s``; its first ``window / 2``
    steps are committed (all of them in the last window), and the next window starts
    there. A window's first solve seeks only margins of at least the windows' margin so
    far, else of at least ``floor``, else any (the pruning is what finds a plan within the
    node limits; patrol_200's first 40-step window: margin 0.37 in 300 nodes, against 0.07
    in 3000 without it for 60 steps), and its second solve keeps the windows' margin (at
    most the formula's ceiling, which bounds the margin sought too) where the first reached it
    (without that, patrol_200's margin fell from 0.30 in the first window to 0.06 in the
    last). Predicates at committed steps are constants, met when
    their margin reaches the least margin of the windows so far (what those windows
    guaranteed). Every window's
    solves are the same two (greatest margin up to :data:`_WINDOW_CAP` of its bound, then
    smoothest near it), with the node limits :data:`_WINDOW_NODES`; the wall-clock guard
    :data:`_TIME_LIMIT` is shared by all windows. Returns the whole plan (``u [H, m]``,
    ``x [H+1, n]``), ``r`` and ``r_best`` the least over the
    windows, the windows' statuses; None when a window finds no plan (its committed
    prefix cannot meet the formula, or the solver finds none)."""
    t0 = time.perf_counter()
    H, n, m = model.B.shape
    commit = max(1, window // 2)
    # A window that leaves a deadline to later ones can reach margins the whole formula
    # cannot (di_reach_avoid_fine: 1.84 against its ceiling 1, racing off to the state
    # box's edge, where the next window could not stop): margins sought and kept capped.
    limit = robustness_ceiling(problem)
    xs = [np.asarray(x0, dtype=float)]
    us: list[np.ndarray] = []
    r_all, r_best_all = math.inf, math.inf
    statuses: list[str] = []
    s = 0
    while s < H:
        end = min(H, s + window)
        held = (min(r_all, limit) - _COMMIT_TOL * (1 + abs(r_all)) if math.isfinite(r_all)
                else None)
        kw = dict(prefix=np.array(xs[:-1]).reshape(len(xs) - 1, n) if s else None,
                  u_prev=us[-1] if us else None, end=end,
                  threshold=0.0 if held is None else held,
                  nodes=_WINDOW_NODES, r_cap=_WINDOW_CAP,
                  keep_min=-math.inf if held is None else held, r_top=limit)
        res = None
        floors = [f for f in (held, floor) if f is not None]
        for r_min in [*sorted(set(floors), reverse=True), None]:
            left = _TIME_LIMIT - (time.perf_counter() - t0)
            if left <= 1.0:
                return None
            res = plan(problem, model, xs[-1], lo, hi, box_lo, box_hi, r_min,
                       time_limit=left, **kw)
            if res is not None:
                break
        if res is None:
            return None
        take = len(res.u) if end == H else min(commit, len(res.u))
        us.extend(res.u[:take])
        xs.extend(res.x[1:take + 1])
        r_all, r_best_all = min(r_all, res.r), min(r_best_all, res.r_best)
        statuses.append(f"[{s},{end}] r {res.r:.3f}: " + "; ".join(res.status))
        s += take
    return MilpResult(np.array(us), np.array(xs), r_all, r_best_all, tuple(statuses),
                      time.perf_counter() - t0)


def invert_bound(dyn, u: Tensor, steps: int = 200) -> Tensor | None:
    """Raw controls ``[H, m]`` whose bound is ``u [H, m]`` (L-BFGS from 0), or None when
    the bound does not reach ``u`` to 1e-5 of its scale."""
    raw = torch.zeros_like(u, dtype=torch.float64, requires_grad=True)
    target = u.to(torch.float64)
    opt = torch.optim.LBFGS([raw], lr=1.0, max_iter=steps, tolerance_grad=1e-14,
                            tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((dyn.bound(raw) - target) ** 2).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    with torch.no_grad():
        err = (dyn.bound(raw) - target).abs().max()
        unit = target.abs().max() + 1e-12
    if not torch.isfinite(raw).all() or float(err) > 1e-5 * float(unit):
        return None
    return raw.detach()
