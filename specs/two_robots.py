"""Two planar robots (single integrators), an example plugin with two bodies.

States ``(x1, y1, x2, y2)``; raw controller outputs bounded to the velocities
``(vx1, vy1, vx2, vy2) = 0.8 tanh(raw)``, step 1::

    x1+ = x1 + vx1    y1+ = y1 + vy1    x2+ = x2 + vx2    y2+ = y2 + vy2

``position_groups`` declares the two bodies, so ``stlsynth simulate --plot`` draws both in
one panel, each in its own colour. Used by ``specs/two_robots.stl`` (the README's picture).
"""

from __future__ import annotations

from stlsynth.dynamics.base import Dynamics

#: The speed bound per axis and step.
V_MAX = 0.8


class TwoRobots(Dynamics):
    """Two planar single integrators, |v| <= 0.8 per axis, step 1."""

    name = "two_robots"
    state_names = ("x1", "y1", "x2", "y2")
    control_names = ("vx1", "vy1", "vx2", "vy2")
    params = {}
    position_groups = (("x1", "y1"), ("x2", "y2"))
    default_hidden = (32, 32)
    doc = "two robots p+ = p + v, |v| <= 0.8 per axis; step 1"

    def bound(self, raw):
        """Raw ``[N, 4]`` -> velocities ``0.8 tanh(raw)`` ``[N, 4]``."""
        import torch

        return V_MAX * torch.tanh(raw)

    def step(self, x, u, p, k):
        """States ``[N, 4]``, velocities ``[N, 4]`` -> next states ``[N, 4]``."""
        return x + u
