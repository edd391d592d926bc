"""Between the steps: a spec's ``substeps K`` line, as the semantics see it.

Discrete-time STL judges a trajectory at its steps only, so a controller can cross an
obstacle between two steps. With ``substeps K`` every state predicate is judged also at the
``K - 1`` intermediate states of every step: the semantics of the spec are the ordinary
ones on the *refined trajectory* ``[..., H*K+1, n]``, whose index ``k*K + j`` is the state
at fraction ``j/K`` of step ``k`` (``j = 0``: step ``k`` itself, so ``fine[..., ::K, :]``
are the steps), with every interval bound written in steps scaled by ``K``:

* ``G[a,b] phi`` covers the refined states ``a*K .. b*K``: the path from step ``a`` to
  step ``b``, both included, and not the states between ``b`` and ``b + 1`` (they belong
  to an interval that reaches step ``b + 1``). So ``G[0,H] !in(O)`` keeps the whole path
  out of ``O``.
* ``F[a,b] phi`` counts an intermediate state as a visit. It must: ``!F[a,b] in(O)`` is
  ``G[a,b] !in(O)``, and avoidance written either way has to stay strict between the steps.
  An intermediate state is a true state of the closed loop (the plugin's, or the straight
  line), so a path through the goal does visit it.
* ``l U[a,b] r``: ``r`` at a refined index of ``a*K .. b*K``, ``l`` at every refined index
  before it (strict, like ``G``).

Robustness is at step 0 (refined index 0). Where the states come from: the plugin's optional
``substates`` method (:func:`stlsynth.dynamics.base.intermediate_states`) in ``simulate``,
``risk`` and training; recorded traces (``eval``) are refined by :func:`refine_linear`.
Without the line (``K = 1``) nothing here changes anything.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

from stlsynth.errors import UsageError
from stlsynth.spec import nnf
from stlsynth.spec.model import Spec

if TYPE_CHECKING:
    import torch


def substeps_of(spec_or_formula) -> int:
    """``spec.substeps`` for a checked Spec; 1 for a bare formula or core node."""
    return spec_or_formula.substeps if isinstance(spec_or_formula, Spec) else 1


#: Every interval bound times K (:func:`stlsynth.spec.nnf.scale_intervals`; the checker uses
#: it too, for the horizon a refined formula needs).
scale = nnf.scale_intervals


def judged(problem: nnf.Problem, spec_or_formula) -> nnf.Problem:
    """The problem the lowerings judge: ``problem`` with its intervals scaled by the spec's
    ``substeps`` (unchanged, the same object, without the line)."""
    K = substeps_of(spec_or_formula)
    return problem if K == 1 else replace(problem, node=scale(problem.node, K))


def smooth_node(node: nnf.Node, K: int) -> nnf.Node:
    """The formula whose :func:`~stlsynth.semantics.layout.param_layout` is the smooth CBF's
    under ``substeps K`` (:mod:`stlsynth.semantics.smooth_refined`): ``F`` and ``U`` keep
    their bounds in steps (their weights pick step rows: ``b-a+1`` of them, as without the
    line), a release's bounds are scaled by ``K`` (it is lowered on the refined rows: ``bK+1``
    weights). ``K = 1`` returns ``node`` itself."""
    if K == 1 or isinstance(node, nnf.Atom | nnf.Const):
        return node
    if isinstance(node, nnf.And | nnf.Or):
        return replace(node, args=tuple(smooth_node(c, K) for c in node.args))
    if isinstance(node, nnf.Always | nnf.Eventually):
        return replace(node, arg=smooth_node(node.arg, K))
    if isinstance(node, nnf.Until):
        return replace(node, left=smooth_node(node.left, K), right=smooth_node(node.right, K))
    if isinstance(node, nnf.Release):
        return replace(node, a=node.a * K, b=node.b * K, left=smooth_node(node.left, K),
                       right=smooth_node(node.right, K))
    raise nnf.unhandled(node, "substeps.smooth_node")


def refine_linear(traj: torch.Tensor, K: int) -> torch.Tensor:
    """Straight lines between consecutive steps: ``traj [..., T+1, n] -> [..., T*K+1, n]``
    with ``fine[..., k*K + j, :] = traj[k] + (j/K) (traj[k+1] - traj[k])``. ``K = 1``
    returns ``traj`` itself."""
    import torch

    if K == 1:
        return traj
    if traj.shape[-2] < 1:
        raise UsageError("Cannot refine a trajectory with no steps.")
    a, b = traj[..., :-1, None, :], traj[..., 1:, None, :]          # [..., T, 1, n]
    w = torch.arange(K, dtype=traj.dtype, device=traj.device) / K   # [K]: 0, 1/K, ..
    mid = torch.lerp(a, b, w[:, None]).flatten(-3, -2)              # [..., T*K, n]
    return torch.cat([mid, traj[..., -1:, :]], -2)


def steps_of(fine: torch.Tensor, K: int) -> torch.Tensor:
    """The steps ``[..., H+1, n]`` of a refined trajectory ``fine [..., H*K+1, n]`` (a
    view; ``fine`` itself for ``K = 1``)."""
    return fine if K == 1 else fine[..., ::K, :]


def judges_refined(fn) -> bool:
    """Whether a lowered function (:func:`~stlsynth.semantics.exact.exact_robustness`,
    :class:`~stlsynth.semantics.smooth.SmoothCBF`) takes refined trajectories: its
    ``substeps`` attribute is above 1."""
    return getattr(fn, "substeps", 1) > 1


def too_short(traj_steps: int, need: int, K: int, what: str) -> UsageError:
    """The error for a trajectory of ``traj_steps`` rows handed to the lowering of a spec
    with ``substeps K`` that looks at refined index ``need``."""
    return UsageError(
        f"{what} declares substeps {K}, so its semantics judge refined trajectories "
        f"[N, H*{K}+1, n] (the steps and {K - 1} intermediate states per step), at least "
        f"{need + 1} rows here, but got {traj_steps}. Refine step trajectories with "
        f"stlsynth.rollout.rollout(..., substeps={K}) (the plugin's intermediate states) or "
        f"stlsynth.semantics.substeps.refine_linear(traj, {K}) (straight lines).")
