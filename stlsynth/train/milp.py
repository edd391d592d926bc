"""A mixed-integer planner for linear problems (``plan_milp``): the plan of greatest
robustness, then the smoothest plan near it.

Where the dynamics are affine in the state and the bounded control (checked numerically
at every step, :func:`~stlsynth.train.linear_model.linear_model`) and every predicate is
piecewise affine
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

from stlsynth.spec import nnf
from stlsynth.spec.ceiling import robustness_ceiling
from stlsynth.train.linear_model import Between, LinearModel
from stlsynth.train.milp_encode import Encoder, Program, Unsupported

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
#: The same guard for each window of :func:`plan_receding` (all its tries): a window's
#: solves take 5-30 s here; a guard shared by all windows would drop the whole plan of a
#: long mission (a 1000-step patrol has 50 windows) however well each window went.
_WINDOW_TIME_LIMIT = 120.0
#: Horizons above ``options.LONG_HORIZON`` plan over receding windows of :data:`WINDOW`
#: steps (:func:`plan_receding`; ``plan_window`` None): patrol_200's whole program (1206
#: binaries) reaches the time guard with margin -1, the H = 100 patrol's (606) solves in
#: about 40 s.
WINDOW = 40
#: Node limits of a window's two solves (a 40-step window of patrol_200, 246 binaries:
#: about 9 s and 8 s on this shared machine), and of its further tries at a margin floor
#: where the one before kept no plan at that floor (:func:`_window`; patrol_fine_1000's
#: coarse windows, judged between their steps too: seed 0, none of margin 0.05 within 300
#: nodes, 0.35-0.40 within 3000, about 15 s a window; seed 1's first window, 0.048 kept
#: within 300, 0.278 within 3000; at a floor of 0.05, the optimum 0.5 within 10000).
_WINDOW_NODES = (300, 100)
_WINDOW_RETRY_NODES = ((3000, 100), (10000, 100))
#: A window's first solve seeks a margin of at most this fraction of the formula's bound:
#: the search for the greatest margin is what the node limits cut short (the bound is
#: seldom proved), while a plan at half of it is found and is proved best at once.
_WINDOW_CAP = 0.5
#: A committed predicate counts as met down to this relative tolerance below the windows'
#: margin (the solver's states meet its rows to about 1e-9).
_COMMIT_TOL = 1e-6
#: Dynamics that are not affine but nearly so over the control box and the states' spread
#: (the quadrotor's ``g tan(u)``, tilt within 0.1 rad: 1.5e-4) are planned with their
#: tangent model when its relative error stays below this; the plan is only a warm start,
#: scored on the true dynamics before it is used (the unicycle's and the pendulum's
#: Central-difference step of the tangent model, relative to the states' spread and the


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


def plan(problem: nnf.Problem, model: LinearModel, x0: np.ndarray, lo: np.ndarray,
         hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, r_min: float | None = None,
         *, prefix: np.ndarray | None = None, u_prev: np.ndarray | None = None,
         end: int | None = None, threshold: float = 0.0, time_limit: float = _TIME_LIMIT,
          nodes: tuple[int, int] = (_NODES_BEST, _NODES_SMOOTH), r_cap: float = 1.0,
         keep_min: float = -math.inf, r_top: float = math.inf,
         between: Between | None = None) -> MilpResult | None:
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
    bound on the margin sought under ``r_cap``. ``between``: ``model`` is a coarse one, and
    the real-step states between its steps are variables too (affine in the step's state
    and control under ``between.fine``), where what the formula requires at every step of
    a range holds as well (:class:`~stlsynth.train.milp_encode.Encoder`).
    The result's ``u [end - s, m]`` and ``x [end - s + 1, n]`` are the window's."""
    t0 = time.perf_counter()
    H, n, m = model.B.shape
    s = 0 if prefix is None else len(prefix)
    stop = H if end is None else min(end, H)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * _SHRINK
    prog = Program()
    X: list[list[int] | None] = [None] * s
    X.append([prog.var(float(x0[i]), float(x0[i])) for i in range(n)])
    for _ in range(s, stop):
        X.append([prog.var(float(box_lo[i]), float(box_hi[i])) for i in range(n)])
    U = [[prog.var(float(mid[j] - half[j]), float(mid[j] + half[j])) for j in range(m)]
         for _ in range(s, stop)]
    for t in range(s, stop):
        _affine_step(prog, model, t, X[t], U[t - s], X[t + 1])
    inside = _between_states(prog, between, X, U, s, stop, box_lo, box_hi)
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
    enc = Encoder(prog, problem, X, r, box_lo, box_hi, r_hi, fixed=prefix,
                  threshold=threshold, end=end, between=inside)
    try:
        top = enc.node(problem.node, 0)
    except Unsupported:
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


def _affine_step(prog: Program, model: LinearModel, k: int, x: list[int], u: list[int],
                 nxt: list[int]) -> None:
    """Rows ``nxt = A[k] x + B[k] u + c[k]`` (variable indices ``x``, ``nxt [n]``,
    ``u [m]``)."""
    n, m = model.B.shape[1:]
    for i in range(n):
        terms = {nxt[i]: 1.0}
        for a in range(n):
            terms[x[a]] = terms.get(x[a], 0.0) - float(model.A[k, i, a])
        for j in range(m):
            terms[u[j]] = -float(model.B[k, i, j])
        prog.row(terms, float(model.c[k, i]), float(model.c[k, i]))


def _between_states(prog: Program, between: Between | None, X: list, U: list, s: int,
                    stop: int, box_lo: np.ndarray, box_hi: np.ndarray
                    ) -> list[list[list[int]]] | None:
    """The variables of the real-step states strictly between the coarse steps ``t`` and
    ``t+1``, ``t = s..stop-1`` (empty lists before ``s``), chained from ``X[t]`` under the
    held control ``U[t-s]``; None without ``between``."""
    if between is None:
        return None
    H, n = between.fine.B.shape[:2]
    out: list[list[list[int]]] = [[] for _ in range(s)]
    for t in range(s, stop):
        prev, seg = X[t], []
        for j in range(1, between.c):
            if t * between.c + j >= H:
                break
            x = [prog.var(float(box_lo[i]), float(box_hi[i])) for i in range(n)]
            _affine_step(prog, between.fine, t * between.c + j - 1, prev, U[t - s], x)
            seg.append(x)
            prev = x
        out.append(seg)
    return out


def _window(try_plan, floors: list[float]) -> MilpResult | None:
    """One window's plan, ``try_plan(r_min, nodes, seconds left)`` being :func:`plan` on
    it: at each margin floor (the highest first) with the node limits
    :data:`_WINDOW_NODES`, then each of :data:`_WINDOW_RETRY_NODES`, until a plan keeps at
    least the floor (the smoothing solve may give up to ``1 - _KEEP`` of the first's
    margin: patrol_fine_1000 seed 1's first window, 0.06 within 300 nodes, kept 0.048 below
    its floor 0.05); the best plan found at a floor otherwise; below every floor, any plan.
    None where none is found within :data:`_WINDOW_TIME_LIMIT`."""
    t0 = time.perf_counter()
    for r_min in [*sorted(set(floors), reverse=True), None]:
        best = None
        for nodes in (_WINDOW_NODES, *_WINDOW_RETRY_NODES) if r_min is not None else \
                (_WINDOW_NODES,):
            left = _WINDOW_TIME_LIMIT - (time.perf_counter() - t0)
            if left <= 1.0:
                return best
            res = try_plan(r_min, nodes, left)
            if res is not None and (best is None or res.r > best.r):
                best = res
            if best is not None and best.r >= r_min:
                break
        if best is not None:
            return best
    return None


def plan_receding(problem: nnf.Problem, model: LinearModel, x0: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, window: int,
                  floor: float | None = None, between: Between | None = None
                  ) -> MilpResult | None:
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
    smoothest near it), with the node limits :data:`_WINDOW_NODES`, and at a floor where
    they find no plan that keeps it, again with more nodes (:func:`_window`); the
    wall-clock guard :data:`_WINDOW_TIME_LIMIT` applies to each window. Returns the whole
    plan (``u [H, m]``, ``x [H+1, n]``), ``r`` and ``r_best`` the least over the
    windows, the windows' statuses (``between``: as in :func:`plan`); None when a window
    finds no plan (its committed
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
                  threshold=0.0 if held is None else held, r_cap=_WINDOW_CAP,
                  keep_min=-math.inf if held is None else held, r_top=limit)
        floors = [f for f in (held, floor) if f is not None]
        res = _window(lambda r_min, nodes, left, kw=kw: plan(
            problem, model, xs[-1], lo, hi, box_lo, box_hi, r_min, time_limit=left,
            nodes=nodes, between=between, **kw), floors)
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
