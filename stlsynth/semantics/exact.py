"""Exact (min/max) STL robustness over whole batches of trajectories.

The formula is normalised once (:mod:`stlsynth.semantics.nnf`) and lowered once into a
closure over a trajectory tensor ``[..., T+1, n]``. Every node is evaluated on exactly the
steps its parent needs (:func:`~stlsynth.semantics.nnf.child_ranges`), as a signal
``[..., L]`` with time last; temporal windows are ``unfold`` views reduced by
``amin``/``amax``; until / release use running minima / maxima over the window. No Python
loop runs over trajectories or time steps.

Semantics: discrete time, inclusive intervals, evaluated at step 0; the paper's until
(``right`` at some ``t' in t+[a,b]``, ``left`` on every step of ``[t, t')``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

from stlsynth.semantics import nnf
from stlsynth.semantics.expr import Columns, Window, lower_columns
from stlsynth.semantics.inputs import check_traj
from stlsynth.semantics.substeps import judged, substeps_of, too_short
from stlsynth.spec.model import Region

SignalFn = Callable[[torch.Tensor], torch.Tensor]
NodeFn = Callable[[Columns], torch.Tensor]  # state columns of X[..., T+1, n] -> [..., L]


def exact_robustness(spec_or_formula, *, states=None, consts: Mapping[str, float] | None = None,
                     regions: Mapping[str, Region] | None = None,
                     compile: bool = False) -> SignalFn:
    """Lower a spec's formula to ``fn(traj[..., T+1, n]) -> [...]``, robustness at step 0.

    Args:
        spec_or_formula: a checked :class:`~stlsynth.spec.model.Spec`, an AST formula or a
            core :mod:`~stlsynth.semantics.nnf` node.
        states, consts, regions: the names a bare formula uses (ignored for a Spec).
        compile: run the lowered function under ``torch.compile`` (compiled once per input
            shape/dtype/device and cached; falls back to eager if compilation fails).

    The returned function accepts any float dtype on any device and raises
    :class:`~stlsynth.errors.UsageError` for a wrong last dimension or too few steps; its
    ``horizon`` attribute is the last step the formula looks at (traces need one more step).
    For a spec with ``substeps K`` (its ``substeps`` attribute) it judges refined
    trajectories ``[..., H*K+1, n]`` and ``horizon`` is a refined index
    (:mod:`stlsynth.semantics.substeps`).
    """
    K = substeps_of(spec_or_formula)
    problem = judged(nnf.resolve(spec_or_formula, states, consts, regions), spec_or_formula)
    need = nnf.horizon(problem.node)
    root = _Lowering(problem).run(problem.node, 0, 0)

    def fn(X: torch.Tensor) -> torch.Tensor:
        return root(Columns(X))

    if compile:
        fn = _compiled(fn)
    n = len(problem.states)

    def robustness(traj: torch.Tensor) -> torch.Tensor:
        if K > 1 and hasattr(traj, "shape") and len(traj.shape) >= 2 \
                and traj.shape[-2] < need + 1:
            raise too_short(traj.shape[-2], need, K, "The spec")
        return fn(check_traj(traj, n, need))[..., 0]

    robustness.horizon = need
    robustness.substeps = K
    return robustness


def robustness_signal(spec_or_formula, *, states=None,
                      consts: Mapping[str, float] | None = None,
                      regions: Mapping[str, Region] | None = None) -> SignalFn:
    """Lower to ``fn(traj[..., T+1, n]) -> [..., T+1-h]``: robustness at every step ``t``
    with ``t + h <= T``, where ``h`` is the formula's horizon (the last step it looks at).
    For a spec with ``substeps K``, over refined trajectories and refined indices."""
    problem = judged(nnf.resolve(spec_or_formula, states, consts, regions), spec_or_formula)
    need = nnf.horizon(problem.node)
    lowering = _Lowering(problem)
    by_length: dict[int, SignalFn] = {}
    n = len(problem.states)

    def signal(traj: torch.Tensor) -> torch.Tensor:
        traj = check_traj(traj, n, need)
        last = traj.shape[-2] - 1 - need
        if last not in by_length:
            by_length[last] = lowering.run(problem.node, 0, last)
        return by_length[last](Columns(traj))

    signal.horizon = need
    return signal


class _Lowering:
    """Node + step range -> closure ``Columns(X[..., T+1, n]) -> signal[..., hi-lo+1]``."""

    def __init__(self, problem: nnf.Problem):
        self.states, self.consts = problem.states, problem.consts

    def run(self, node: nnf.Node, lo: int, hi: int) -> NodeFn:
        kids = [self.run(c, *r) for c, r in zip(nnf.children(node), nnf.child_ranges(node, lo, hi),
                                                strict=True)]
        if isinstance(node, nnf.Atom):
            f = lower_columns(node.expr, self.states, self.consts)
            return lambda C: f(Window(C, lo, hi))
        if isinstance(node, nnf.Const):
            value = node.value
            return lambda C: Window(C, lo, hi).full(value)
        if isinstance(node, nnf.And | nnf.Or):
            return _reduce(kids, torch.minimum if isinstance(node, nnf.And) else torch.maximum)
        if isinstance(node, nnf.Always | nnf.Eventually):
            (g,) = kids
            width = node.b - node.a + 1
            if width == 1:
                return g
            red = torch.amin if isinstance(node, nnf.Always) else torch.amax
            if lo == hi:
                return lambda C: red(g(C), -1, keepdim=True)
            return lambda C: red(g(C).unfold(-1, width, 1), -1)
        if isinstance(node, nnf.Until):
            return _until(node.a, node.b, *kids, torch.cummin, torch.minimum, torch.amax,
                          torch.maximum)
        if isinstance(node, nnf.Release):
            return _until(node.a, node.b, *kids, torch.cummax, torch.maximum, torch.amin,
                          torch.minimum)
        raise nnf.unhandled(node, "exact robustness (semantics/exact.py)")


def _reduce(fns: list[NodeFn], pair) -> NodeFn:
    def reduced(C: Columns) -> torch.Tensor:
        out = fns[0](C)
        for f in fns[1:]:
            out = pair(out, f(C))
        return out

    return reduced


def _until(a: int, b: int, left: NodeFn, right: NodeFn, cum, inner, outer, outer_pair
           ) -> NodeFn:
    """Until (cum=cummin, inner=min, outer=max) or release (the duals).

    ``out[t] = outer_{k=a..b} inner(right[t+k], cum_{j<k} left[t+j])``; at ``k = 0`` the
    left prefix is empty and only ``right[t]`` counts.
    """

    def until(C: Columns) -> torch.Tensor:
        lw = left(C).unfold(-1, b, 1)                  # [..., L, b]: left at t+0 .. t+b-1
        prefix = cum(lw, -1).values                    # prefix[..., j]: over t .. t+j
        rw = right(C).unfold(-1, b - a + 1, 1)         # [..., L, b-a+1]: right at t+a .. t+b
        if a >= 1:
            return outer(inner(rw, prefix[..., a - 1:]), -1)
        rest = outer(inner(rw[..., 1:], prefix), -1)
        return outer_pair(rw[..., 0], rest)

    return until


def _compiled(fn: SignalFn) -> SignalFn:
    """``torch.compile`` with a cached compiled function and a permanent eager fallback."""
    state: dict[str, SignalFn | None] = {"compiled": None, "failed": False}

    def run(X: torch.Tensor) -> torch.Tensor:
        if not state["failed"]:
            try:
                if state["compiled"] is None:
                    state["compiled"] = torch.compile(fn, dynamic=False)
                return state["compiled"](X)
            except Exception:  # noqa: BLE001 - any compiler failure: use eager from now on
                state["failed"] = True
        return fn(X)

    return run
