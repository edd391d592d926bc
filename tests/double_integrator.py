"""A user-style dynamics plugin used by the tests (copied to a temporary file there).

Double integrator: position p, velocity v, acceleration a = tanh(raw) in [-1, 1], step 0.1,
velocity damped by ``1 - drag``.
"""

from stlsynth.dynamics.base import Dynamics, ParamInfo


class DoubleIntegrator(Dynamics):
    """Double integrator with bounded acceleration."""

    name = "double_integrator"
    state_names = ("p", "v")
    control_names = ("a",)
    params = {"drag": ParamInfo(default=0.0, lo=0.0, hi=0.1)}
    position_states = ("p",)
    default_hidden = (8,)

    def bound(self, raw):
        import torch

        return torch.tanh(raw)

    def step(self, x, u, p, k):
        import torch

        dt = 0.1
        v = x[:, 1] * (1.0 - p["drag"])
        return torch.stack((x[:, 0] + dt * v + 0.5 * dt * dt * u[:, 0], v + dt * u[:, 0]), dim=1)
