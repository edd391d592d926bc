"""Pictures framed on the trajectories (issue 34 item 4) and obstacles written as
disjunctions drawn as obstacles (issue 31 item 7)."""

from __future__ import annotations

import numpy as np

from stlsynth.simulate import simulate
from stlsynth.spec import spec_from_text

HOLE = """dynamics double_integrator
horizon 10
init x in [0, 0.5], y in [0, 0.5], vx = 0, vy = 0
formula safe = abs(x - 2.5) > 1.5 | abs(y - 3.5) > 1.5
region goal = 1 - (x - 6)^2 - (y - 6)^2
spec G[0, 10] safe & F[5, 10] in(goal)
"""

PENDULUM = """dynamics pendulum
horizon 45
init theta in [2.8, 3.4], omega in [-0.2, 0.2]
region up = cos(theta) - cos(0.3)
spec F[20, 40] G[0, 5] in(up)
"""


def test_a_hole_in_an_allowed_region_is_drawn_as_the_obstacle():
    from stlsynth.plots.trajectories import OBSTACLE, is_hole, trajectory_figure

    fig = trajectory_figure(simulate(spec_from_text(HOLE), n=8))
    (ax,) = fig.axes[:1]
    labels = {t.get_text(): t for t in ax.texts}
    assert "!safe (avoid)" in labels and "safe" not in labels
    assert labels["!safe (avoid)"].get_color() == OBSTACLE
    x, y = labels["!safe (avoid)"].get_position()
    assert 1 < x < 4 and 2 < y < 5  # inside the box the formula keeps out
    a = np.linspace(-1, 1, 21)
    A, B = np.meshgrid(a, a, indexing="ij")
    assert is_hole(np.maximum(abs(A) - 0.5, abs(B) - 0.5))       # a box cut out
    assert not is_hole(0.5 - np.maximum(abs(A), abs(B)))         # a box itself
    assert not is_hole(A)                                        # a half-plane


def test_a_periodic_region_does_not_stretch_the_frame():
    from stlsynth.plots.trajectories import _Scene

    res = simulate(spec_from_text(PENDULUM), n=20)
    scene = _Scene(res, None)
    theta, omega = res.trajectories[..., 0], res.trajectories[..., 1]
    span = omega.max() - omega.min()
    # omega framed on the trajectories (the band is unbounded in omega)
    assert scene.lo[1] >= omega.min() - 0.2 * span and scene.hi[1] <= omega.max() + 0.2 * span
    # theta reaches over to the nearest lobe of the band (|theta| <= 0.3), not to 2 pi
    assert -1.0 < scene.lo[0] < 0.3 and scene.hi[0] <= theta.max() + 0.5
