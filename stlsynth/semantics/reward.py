"""The performance objective: a discounted reward summed over a step window (eq. 2)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from stlsynth.errors import UsageError
from stlsynth.semantics.expr import lower_expr
from stlsynth.semantics.inputs import check_traj
from stlsynth.spec import ast
from stlsynth.spec.model import Spec


def performance(spec: Spec) -> Callable[[torch.Tensor], torch.Tensor]:
    """``fn(traj[..., T+1, n]) -> [...]`` = ``sum_{k=start..end} discount**k * r(x_k)``.

    The window and discount come from the spec's ``reward`` declaration (REFERENCE.md: the
    authors' code sums steps 1..20, the paper's eq. (2) says 0..H; the spec states which).

    Raises:
        UsageError: the spec declares no reward, or a trajectory is too short / mis-shaped.
    """
    reward = spec.reward
    if reward is None:
        raise UsageError("The spec declares no reward, so there is no performance objective; "
                         "add a line such as `reward 10*exp(-(x^2 + y^2)) discount 0.9 "
                         "over [1, 20]`.")
    r = lower_expr(reward.expr, spec.states, {**ast.BUILTIN_CONSTANTS, **dict(spec.consts)})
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
