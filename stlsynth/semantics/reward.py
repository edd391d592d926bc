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
    """The spec's reward expression lowered to ``r(X[..., n + m]) -> [...]`` (the states,
    then the ``m = len(reward.controls)`` controls; ``m = 0`` for a reward over the states
    only), and its declaration.

    Raises:
        UsageError: the spec declares no reward.
    """
    reward = spec.reward
    if reward is None:
        raise UsageError("The spec declares no reward, so there is no performance objective; "
                         "add a line such as `reward 10*exp(-(x^2 + y^2)) discount 0.9 "
                         "over [1, 20]`.")
    # a state of the same name shadows a control (spec/check.py): keep it out of reach
    controls = tuple(c if c not in spec.states else "\0" + c for c in reward.controls)
    r = lower_expr(reward.expr, spec.states + controls,
                   {**ast.BUILTIN_CONSTANTS, **dict(spec.consts)})
    return r, reward


def _need_controls(spec: Spec, reward: Reward) -> UsageError:
    return UsageError(f"This reward names the controls of dynamics \"{spec.dynamics}\" "
                      f"({', '.join(reward.controls)}), so it needs the controls applied at "
                      "each step as well as the states; trajectories of states alone (such as "
                      "recorded traces) cannot be priced by it. Pass the controls "
                      "[..., steps - 1, m] (simulate and train do), or write the reward over "
                      "the states only.")


def _with_controls(spec: Spec, reward: Reward, X: torch.Tensor, U: torch.Tensor | None
                   ) -> torch.Tensor:
    """``X [..., T+1, n]`` and the applied controls ``U [..., T, m]`` -> ``[..., T+1, n+m]``
    (no control is applied at the last step ``T``: zeros there)."""
    m = len(reward.controls)
    if U is None:
        raise _need_controls(spec, reward)
    if not isinstance(U, torch.Tensor) or tuple(U.shape) != (*X.shape[:-2], X.shape[-2] - 1, m):
        shape = list(U.shape) if isinstance(U, torch.Tensor) else type(U).__name__
        raise UsageError(f"Controls must have shape {[*X.shape[:-2], X.shape[-2] - 1, m]} (one "
                         f"row per applied step, columns {', '.join(reward.controls)}) for "
                         f"trajectories of shape {list(X.shape)}; got {shape}.")
    U = U.to(dtype=X.dtype, device=X.device)
    last = U.new_zeros((*U.shape[:-2], 1, m))
    return torch.cat((X, torch.cat((U, last), dim=-2)), dim=-1)


def performance(spec: Spec) -> Callable[..., torch.Tensor]:
    """``fn(traj[..., T+1, n], controls=None) -> [...]`` =
    ``sum_{k=start..end} discount**k * r(x_k, u_k)``.

    ``controls [..., T, m]`` are the bounded controls applied at steps ``0..T-1``, needed
    when the reward names them (``fn.needs_controls``), ignored otherwise; the control at
    step ``T`` reads 0 (none is applied after the last step).

    The window and discount come from the spec's ``reward`` declaration (REFERENCE.md: the
    authors' code sums steps 1..20, the paper's eq. (2) says 0..H; the spec states which).

    Raises:
        UsageError: the spec declares no reward, a trajectory is too short / mis-shaped,
            or the reward names controls and ``controls`` is missing or mis-shaped.
    """
    r, reward = _lowered_reward(spec)
    start, end, discount = reward.start, reward.end, float(reward.discount)
    n = len(spec.states)
    cache: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}

    def perf(traj: torch.Tensor, controls: torch.Tensor | None = None) -> torch.Tensor:
        traj = check_traj(traj, n, end, "the reward window")
        if reward.controls:
            traj = _with_controls(spec, reward, traj, controls)
        key = (traj.dtype, traj.device)
        if key not in cache:
            k = torch.arange(start, end + 1, dtype=torch.float64)
            cache[key] = (discount ** k).to(dtype=traj.dtype, device=traj.device)
        return (r(traj[..., start:end + 1, :]) * cache[key]).sum(-1)

    perf.needs_controls = bool(reward.controls)
    return perf


def step_reward(spec: Spec) -> Callable[..., torch.Tensor]:
    """``fn(x[..., n], k, u=None) -> [...]`` = ``discount**k * r(x, u)`` for ``k`` in the
    reward window, zeros outside it: the step-``k`` term of :func:`performance`, so summing
    ``fn(traj[..., k, :], k, u_k)`` over ``k = 0..H`` gives ``performance(spec)(traj, U)``
    (for step-by-step consumers such as :mod:`stlsynth.gym`). ``u [..., m]`` is the control
    applied at step ``k`` (zeros at ``k = H``), needed when the reward names controls
    (``fn.needs_controls``).

    Raises:
        UsageError: the spec declares no reward, ``x`` has the wrong last dimension, or the
            reward names controls and ``u`` is missing.
    """
    r, reward = _lowered_reward(spec)
    start, end, discount = reward.start, reward.end, float(reward.discount)
    n = len(spec.states)

    def term(x: torch.Tensor, k: int, u: torch.Tensor | None = None) -> torch.Tensor:
        if x.shape[-1] != n:
            raise UsageError(f"States have {x.shape[-1]} columns but the spec has {n} "
                             f"({', '.join(spec.states)}); shape {list(x.shape)}.")
        if not start <= k <= end:
            return x.new_zeros(x.shape[:-1])
        if reward.controls:
            if u is None:
                raise _need_controls(spec, reward)
            x = torch.cat((x, u.to(dtype=x.dtype, device=x.device).expand(
                *x.shape[:-1], len(reward.controls))), dim=-1)
        return r(x) * discount**k

    term.needs_controls = bool(reward.controls)
    return term
