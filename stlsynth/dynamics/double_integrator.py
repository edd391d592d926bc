"""A planar double integrator, step 1 (the stlpy benchmarks' linear system).

States ``(x, y, vx, vy)``; raw controller outputs ``(a1, a2)`` bounded to the accelerations
``(ax, ay) = 0.5 tanh(a)`` in ``[-0.5, 0.5]``. With ``drag`` (``d``) damping the velocity
and the time step ``dt`` (default 1)::

    x+ = x + dt vx        y+ = y + dt vy
    vx+ = (1-d) vx + dt ax    vy+ = (1-d) vy + dt ay

(explicit Euler: the position moves with the old velocity). ``param dt = 0.1`` is the same
physical task at a ten times finer step (ten times the steps for the same time). Within a
step the position moves along that velocity and the velocity changes at a constant rate, so
the state at fraction ``s`` of the step is ``x + s dt vx``, ``vx + s (dt ax - d vx)``: the
straight line between the steps is exact for this model (:meth:`DoubleIntegrator.substates`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from stlsynth.dynamics.base import Dynamics, ParamInfo, columns, fractions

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
                                doc="velocity damping: (1-drag) multiplies vx, vy"),
              "dt": ParamInfo(default=1.0, lo=1.0, hi=1.0,
                              doc="time step (fix it with `param dt = 0.1`)")}
    position_states = ("x", "y")
    default_hidden = (16,)
    doc = "x+ = x + dt v, v+ = (1-drag) v + dt a, |a| <= 0.5 per axis; dt = 1 by default"

    def bound(self, raw: Tensor) -> Tensor:
        """Raw ``[N, 2]`` -> accelerations ``0.5 tanh(raw)`` ``[N, 2]``."""
        import torch

        return A_MAX * torch.tanh(raw)

    def step(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int) -> Tensor:
        """State ``[N, 4]``, accelerations ``[N, 2]``, ``{"drag": [N], "dt": [N]}`` (``dt``
        absent: 1) -> ``[N, 4]``."""
        import torch

        pos, vel = x[:, :2], x[:, 2:]
        keep = (1.0 - p["drag"]).unsqueeze(1)
        dt = p.get("dt")
        if dt is None:
            return columns(*(pos + vel).unbind(1), *torch.addcmul(u, keep, vel).unbind(1))
        dt = dt.unsqueeze(1)
        return columns(*torch.addcmul(pos, dt, vel).unbind(1),
                       *torch.addcmul(dt * u, keep, vel).unbind(1))

    def substates(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int, K: int
                  ) -> Tensor:
        """The K - 1 states ``[K-1, N, 4]`` at fractions ``s = j/K`` of step k under the held
        accelerations: ``pos + s dt vel``, ``vel + s (dt u - drag vel)``."""
        import torch

        s = fractions(K, x)                                          # [K-1, 1, 1]
        pos, vel = x[:, :2], x[:, 2:]
        dt = p.get("dt")
        dt = 1.0 if dt is None else dt.unsqueeze(1)
        dv = dt * u - p["drag"].unsqueeze(1) * vel
        return torch.cat((pos + s * (dt * vel), vel + s * dv), -1)
