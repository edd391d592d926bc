"""A torque-limited pendulum, angle 0 upright (a swing-up problem).

States ``(theta, omega)`` (angle from upright in rad, not wrapped; hanging down is
``theta = pi``); raw output ``a`` bounded to the torque ``u = 4 tanh(a)`` in ``[-4, 4]``,
less than half of ``m g l`` (9.81 at the nominal mass), so the pendulum must swing to come
up. Semi-implicit Euler with ``DT = 0.1``, ``l = 1``, damping ``B = 0.05``::

    omega+ = omega + DT (g/l sin(theta) - B omega + u / (m l^2))
    theta+ = theta + DT omega+

Between the steps (:meth:`Pendulum.substates`): K sub-steps of the same scheme with
``DT / K``, the j-th shifted by the share ``j/K`` of the gap between the K-th and the
step's own next state, so the path is close to the continuous pendulum and meets both steps.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from stlsynth.dynamics.base import Dynamics, ParamInfo, columns, fractions

if TYPE_CHECKING:
    from torch import Tensor

G = 9.81
DT = 0.1
B = 0.05
#: The torque bound, |u| <= U_MAX.
U_MAX = 4.0


class Pendulum(Dynamics):
    """Torque-limited pendulum (|u| <= 4 < m g l), angle 0 upright, DT = 0.1."""

    name = "pendulum"
    state_names = ("theta", "omega")
    control_names = ("u",)
    params = {"mass": ParamInfo(default=1.0, lo=0.9, hi=1.1, doc="bob mass (kg), l = 1 m")}
    position_states = ("theta", "omega")
    default_hidden = (16,)
    doc = "torque |u| <= 4, theta = 0 upright; semi-implicit Euler, DT = 0.1"

    def bound(self, raw: Tensor) -> Tensor:
        """Raw ``[N, 1]`` -> torque ``4 tanh(raw)`` ``[N, 1]``."""
        import torch

        return U_MAX * torch.tanh(raw)

    def step(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int) -> Tensor:
        """State ``[N, 2]``, torque ``[N, 1]``, ``{"mass": [N]}`` -> ``[N, 2]``."""
        import torch

        theta, omega = x[:, 0], x[:, 1]
        acc = G * torch.sin(theta) - B * omega + u[:, 0] / p["mass"]
        omega = omega + DT * acc
        return columns(theta + DT * omega, omega)

    def substates(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int, K: int
                  ) -> Tensor:
        """The K - 1 states ``[K-1, N, 2]`` at fractions ``j/K`` of step k under the held
        torque: semi-implicit Euler sub-steps of ``DT/K``, with the share ``j/K`` of the last
        sub-step's gap to :meth:`step` added (the path ends at the step's state)."""
        import torch

        h = DT / K
        theta, omega = x[:, 0], x[:, 1]
        path = []
        for _ in range(K):
            acc = G * torch.sin(theta) - B * omega + u[:, 0] / p["mass"]
            omega = omega + h * acc
            theta = theta + h * omega
            path.append(torch.stack((theta, omega), -1))
        gap = self.step(x, u, p, k) - path[-1]
        return torch.stack(path[:-1]) + fractions(K, x) * gap
