"""The paper's unicycle (section V-A), exact discretisation with step 1.

States ``(x, y, theta)``; raw controller outputs ``(a1, a2)`` bounded to
``v = sigmoid(0.5 a1)`` in ``[0, 1]`` and ``w = 0.5 tanh(0.5 a2)`` in ``[-0.5, 0.5]``.
With ``d`` (``delta``) multiplying every state::

    x+     = (1+d) x     + v/w (sin(theta+w) - sin theta)
    y+     = (1+d) y     + v/w (cos theta - cos(theta+w))
    theta+ = (1+d) theta + w

The removable singularity at ``w = 0`` is evaluated as
``v/w (sin(theta+w) - sin theta) = v cos(theta + w/2) sinc(w/2)`` (and likewise for y),
with ``sinc(h) = sin(h)/h`` from a Taylor series near 0: finite values and gradients for
every ``w``. The state at fraction ``s`` of a step is the same formula with ``s v``,
``s w`` and ``s d`` (the arc driven so far; :meth:`Unicycle.substates`), exact for the
continuous model under the held control.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from stlsynth.dynamics.base import Dynamics, ParamInfo, columns, fractions

if TYPE_CHECKING:
    from torch import Tensor

#: Below this |h|, sin(h)/h uses its Taylor series (error < 1e-16 relative in float64).
_SINC_TAYLOR_BELOW = 0.05


def stable_sinc(h: Tensor) -> Tensor:
    """``sin(h)/h`` elementwise (1 at 0), with finite, accurate gradients everywhere."""
    import torch

    h2 = h * h
    small = h2 < _SINC_TAYLOR_BELOW**2
    safe = h + small  # h itself wherever the quotient is kept, never 0 (cheaper than where)
    taylor = 1.0 + h2 * (h2 * (1.0 / 120.0 - h2 * (1.0 / 5040.0)) - 1.0 / 6.0)
    return torch.where(small, taylor, torch.sin(safe) / safe)


class Unicycle(Dynamics):
    """Unicycle with speed and turn-rate inputs, exact discretisation (step 1)."""

    name = "unicycle"
    state_names = ("x", "y", "theta")
    control_names = ("v", "w")
    params = {"delta": ParamInfo(default=0.0, lo=-0.01, hi=0.01,
                                 doc="model error: (1+delta) multiplies every state")}
    position_states = ("x", "y")
    default_hidden = (5,)
    doc = "v in [0, 1], w in [-0.5, 0.5]; exact step-1 discretisation"

    def bound(self, raw: Tensor) -> Tensor:
        """Raw ``[N, 2]`` -> ``[N, 2]`` = ``(sigmoid(0.5 a1), 0.5 tanh(0.5 a2))``."""
        import torch

        return columns(torch.sigmoid(0.5 * raw[:, 0]), 0.5 * torch.tanh(0.5 * raw[:, 1]))

    def step(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int) -> Tensor:
        """State ``[N, 3]``, bounded ``(v, w)`` ``[N, 2]``, ``{"delta": [N]}`` -> ``[N, 3]``."""
        import torch

        theta = x[:, 2]
        v, w = u.unbind(1)
        half = 0.5 * w
        mid = theta + half
        arc = v * stable_sinc(half)
        scale = (1.0 + p["delta"]).unsqueeze(1)
        return torch.addcmul(columns(arc * torch.cos(mid), arc * torch.sin(mid), w), scale, x)

    def substates(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int, K: int
                  ) -> Tensor:
        """The K - 1 states ``[K-1, N, 3]`` at fractions ``s = j/K`` of step k: the arc of
        speed ``v`` and turn rate ``w`` driven for ``s`` of the step, ``(1 + s delta)`` the
        model error so far."""
        import torch

        s = fractions(K, x)[..., 0]                                  # [K-1, 1]
        theta = x[:, 2]
        v, w = u.unbind(1)
        half = (0.5 * s) * w                                         # [K-1, N]
        mid = theta + half
        arc = (s * v) * stable_sinc(half)
        drift = torch.stack((arc * torch.cos(mid), arc * torch.sin(mid), s * w), -1)
        return drift + (1.0 + s * p["delta"]).unsqueeze(-1) * x
