"""The paper's quadrotor (section V-B), exact zero-order hold with ``T = 0.05``.

States ``(x, y, z, vx, vy, vz)``; raw outputs ``(a1, a2, a3)`` bounded to
``u1 = 0.1 tanh(0.1 a1)``, ``u2 = 0.1 tanh(0.1 a2)`` (in ``[-0.1, 0.1]``) and
``u3 = g - 2 tanh(0.1 a3)`` (in ``[7.81, 11.81]``), ``g = 9.81``. Accelerations
``acc = (g tan u1, -g tan u2, g - u3)`` are held over the step; with ``d`` (``delta``)
multiplying every state::

    position+ = (1+d) position + T velocity + T^2/2 acc
    velocity+ = (1+d) velocity + T acc

(The paper prints the first-order terms only; the authors' code integrates the exact ZOH.)
The state at fraction ``s`` of a step is the same hold over ``s T`` with ``s d``
(:meth:`Quadrotor.substates`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from stlsynth.dynamics.base import Dynamics, ParamInfo, columns, fractions

if TYPE_CHECKING:
    from torch import Tensor

G = 9.81
T = 0.05


class Quadrotor(Dynamics):
    """Quadrotor, linearised about hover, exact zero-order hold (T = 0.05 s)."""

    name = "quadrotor"
    state_names = ("x", "y", "z", "vx", "vy", "vz")
    control_names = ("u1", "u2", "u3")
    params = {"delta": ParamInfo(default=0.0, lo=-0.01, hi=0.01,
                                 doc="model error: (1+delta) multiplies every state")}
    position_states = ("x", "y", "z")
    default_hidden = (10,)
    doc = "tilt and thrust inputs; exact zero-order hold, T = 0.05"

    def bound(self, raw: Tensor) -> Tensor:
        """Raw ``[N, 3]`` -> ``(u1, u2, u3)`` ``[N, 3]``."""
        import torch

        t = torch.tanh(0.1 * raw)
        return columns(0.1 * t[:, 0], 0.1 * t[:, 1], G - 2.0 * t[:, 2])

    def step(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int) -> Tensor:
        """State ``[N, 6]``, controls ``[N, 3]``, ``{"delta": [N]}`` -> next state ``[N, 6]``."""
        import torch

        acc = columns(G * torch.tan(u[:, 0]), -G * torch.tan(u[:, 1]), G - u[:, 2])
        vel = x[:, 3:6]
        drift = columns(*(T * vel + (0.5 * T * T) * acc).unbind(1), *(T * acc).unbind(1))
        return torch.addcmul(drift, (1.0 + p["delta"]).unsqueeze(1), x)

    def substates(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int, K: int
                  ) -> Tensor:
        """The K - 1 states ``[K-1, N, 6]`` at fractions ``s = j/K`` of step k: the held
        accelerations over ``s T``, ``(1 + s delta)`` the model error so far."""
        import torch

        s = fractions(K, x)                                          # [K-1, 1, 1]
        acc = columns(G * torch.tan(u[:, 0]), -G * torch.tan(u[:, 1]), G - u[:, 2])
        t = s * T
        drift = torch.cat((t * x[:, 3:6] + (0.5 * t * t) * acc, t * acc), -1)
        return drift + (1.0 + s * p["delta"].unsqueeze(1)) * x
