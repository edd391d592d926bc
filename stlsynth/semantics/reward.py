"""The performance objective: a discounted reward summed over a step window (eq. 2)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from stlsynth.errors import UsageError
from stlsynth.semantics.expr import lower_expr
from stlsynth.semantics.inputs import check_traj
from stlsynth.spec import ast
from stlsynth.spec.model import Reward, Spec


def _lowered_reward(spec: Spec) -> tuple[Callable[[torch.Tensor], torch.Tensor], Reward]:
    """The spec's reward expression lowered to ``r(X[..., n]) -> [...]``, and its declaration.

    Raises:
        UsageError: the spec declares no reward.
    """
    reward = spec.reward
    if reward is None:
        raise UsageError("The spec declares no reward, so there is no performance objective; "
                         "add a line such as `reward 10*exp(-(x^2 + y^2)) discount 0.9 "
                         "over [1, 20]`.")
    r = lower_expr(reward.expr, spec.states, {**ast.BUILTIN_CONSTANTS, **dict(spec.consts)})
    return r, reward


def performance(spec: Spec) -> Callable[[torch.Tensor], torch.Tensor]:
    """``fn(traj[..., T+1, n]) -> [...]`` = ``sum_{k=start..end} discount**k * r(x_k)``.

    The window and discount come from the spec's ``reward`` declaration (REFERENCE.md: the
    authors' code sums steps 1..20, the paper's eq. (2) says 0..H; the spec states which).

    Raises:
        UsageError: the spec declares no reward, or a trajectory is too short / mis-shaped.
    """
    r, reward = _lowered_reward(spec)
    start, end, discount = reward.start, reward.end, float(reward.discount)
    n = len(spec.states)
    cache: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}

    def perf(traj: torch.Tensor) -> torch.Tensor:
        traj = check_traj(traj, n, end, "the reward window")
        key = (traj.dtype, traj.device)
        if key not in cache:
            k = torch.arange(start, end + 1, dtype=torch.float64)
            cache[key] = (discount ** k).to(dtype=traj.dtype, device=traj.device)
        return (r(traj[..., start:end + 1, :]) * cache[key]).sum(-1)

    return perf


def step_reward(spec: Spec) -> Callable[[torch.Tensor, int], torch.Tensor]:
    """``fn(x[..., n], k) -> [...]`` = ``discount**k * r(x)`` for ``k`` in the reward window,
    zeros outside it: the step-``k`` term of :func:`performance`, so summing
    ``fn(traj[..., k, :], k)`` over ``k = 0..H`` gives ``performance(spec)(traj)``
    (for step-by-step consumers such as :mod:`stlsynth.gym`).

    Raises:
        UsageError: the spec declares no reward, or ``x`` has the wrong last dimension.
    """
    r, reward = _lowered_reward(spec)
    start, end, discount = reward.start, reward.end, float(reward.discount)
    n = len(spec.states)

    def term(x: torch.Tensor, k: int) -> torch.Tensor:
        if x.shape[-1] != n:
            raise UsageError(f"States have {x.shape[-1]} columns but the spec has {n} "
                             f"({', '.join(spec.states)}); shape {list(x.shape)}.")
        if not start <= k <= end:
            return x.new_zeros(x.shape[:-1])
        return r(x) * discount**k

    return term
