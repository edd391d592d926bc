"""A planar double integrator, step 1 (the stlpy benchmarks' linear system).

States ``(x, y, vx, vy)``; raw controller outputs ``(a1, a2)`` bounded to the accelerations
``(ax, ay) = 0.5 tanh(a)`` in ``[-0.5, 0.5]``. With ``drag`` (``d``) damping the velocity::

    x+ = x + vx        y+ = y + vy
    vx+ = (1-d) vx + ax    vy+ = (1-d) vy + ay

(explicit Euler with step 1: the position moves with the old velocity).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from stlsynth.dynamics.base import Dynamics, ParamInfo, columns

if TYPE_CHECKING:
    from torch import Tensor

#: The acceleration bound, |ax|, |ay| <= A_MAX.
A_MAX = 0.5


class DoubleIntegrator(Dynamics):
    """Planar double integrator, |ax|, |ay| <= 0.5, step 1."""

    name = "double_integrator"
    state_names = ("x", "y", "vx", "vy")
    control_names = ("ax", "ay")
    params = {"drag": ParamInfo(default=0.0, lo=0.0, hi=0.05,
                                doc="velocity damping: (1-drag) multiplies vx, vy")}
    position_states = ("x", "y")
    default_hidden = (16,)
    doc = "x+ = x + v, v+ = (1-drag) v + a, |a| <= 0.5 per axis; step 1"

    def bound(self, raw: Tensor) -> Tensor:
        """Raw ``[N, 2]`` -> accelerations ``0.5 tanh(raw)`` ``[N, 2]``."""
        import torch

        return A_MAX * torch.tanh(raw)

    def step(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int) -> Tensor:
        """State ``[N, 4]``, accelerations ``[N, 2]``, ``{"drag": [N]}`` -> ``[N, 4]``."""
        import torch

        pos, vel = x[:, :2], x[:, 2:]
        keep = (1.0 - p["drag"]).unsqueeze(1)
        return columns(*(pos + vel).unbind(1), *torch.addcmul(u, keep, vel).unbind(1))
