"""Validation of trajectory tensors handed to the semantics (shared by every lowering)."""

from __future__ import annotations

import torch

from stlsynth.errors import UsageError


def check_traj(traj, n_states: int, last_step: int, what: str = "the formula") -> torch.Tensor:
    """Return ``traj`` as a float tensor ``[..., T+1, n_states]`` with ``T >= last_step``.

    NumPy arrays are converted (no copy when possible). Raises :class:`UsageError` naming
    the fault: not an array, wrong last dimension, too few steps, a non-float dtype.
    """
    if not isinstance(traj, torch.Tensor):
        try:
            traj = torch.as_tensor(traj)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise UsageError(f"Trajectories must be a tensor [N, steps, states]; got "
                             f"{type(traj).__name__} ({exc}).") from None
    if traj.ndim < 2:
        raise UsageError(f"Trajectories must have shape [N, steps, {n_states}] (or "
                         f"[steps, {n_states}]); got shape {list(traj.shape)}.")
    if traj.shape[-1] != n_states:
        raise UsageError(f"Trajectories have {traj.shape[-1]} state columns but the spec has "
                         f"{n_states}; the last dimension must hold the states in declared "
                         f"order (shape {list(traj.shape)}).")
    if traj.shape[-2] < last_step + 1:
        raise UsageError(f"Trajectories have {traj.shape[-2]} steps but {what} looks at step "
                         f"{last_step}, so at least {last_step + 1} steps (0..{last_step}) "
                         "are needed; simulate a longer horizon or shorten the intervals.")
    if not traj.is_floating_point():
        raise UsageError(f"Trajectories must be floating point (float32 or float64); got "
                         f"{traj.dtype}. Convert them, e.g. traj.double().")
    return traj
