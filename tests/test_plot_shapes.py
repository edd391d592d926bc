"""Pictures of any spec (issue 10 item 8): every state-only shape the plot can draw, coloured
by its NNF polarity, labelled by name, other states at the initial set's centre."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlsynth.simulate import simulate
from stlsynth.spec import load_spec, spec_from_text

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "benchmarks" / "suite"

DI = """dynamics double_integrator
horizon 8
init x in [0, 0.2], y in [0, 0.2], vx = 0.1, vy in [-0.2, 0]
param drag = 0
formula goal = x >= 6 & x <= 8 & y >= 6 & y <= 8
formula obstacle = x >= 2.5 & x <= 4.5 & y >= 2.5 & y <= 4.5
formula fast = vx >= 3
reward -0.01*(vx^2 + vy^2)
spec F[1,8] goal & G[0,8] (!obstacle & !fast) & G[0,8] (x - 1)^2 + (y - 6)^2 >= 1
"""


def test_roles_follow_the_polarity_of_every_shape():
    from stlsynth.plots.trajectories import shape_roles

    spec = spec_from_text(DI)
    roles = shape_roles(spec.formula, spec.formulas)
    assert roles == {("formula", "goal"): "goal", ("formula", "obstacle"): "obstacle",
                     ("formula", "fast"): "obstacle",
                     ("predicate", "(x - 1)^2 + (y - 6)^2 >= 1"): "goal"}
    # a named formula under an implication's left side, and used both ways
    spec = spec_from_text("signals x, y\nhorizon 5\nformula A = x >= 1\n"
                          "formula B = y <= 0 | y >= 5\n"
                          "spec (A -> G[0,2] !B) & F[0,3] B & !(x > 1 & y > 2)\n")
    assert shape_roles(spec.formula, spec.formulas) == {
        ("formula", "A"): "obstacle", ("formula", "B"): "goal",
        ("predicate", "x > 1 & y > 2"): "obstacle"}


def test_formula_shapes_are_drawn_with_their_roles_and_the_caption(tmp_path):
    from stlsynth.plots.trajectories import OBSTACLE, _Scene, trajectory_figure

    path = tmp_path / "di.stl"
    path.write_text(DI)
    res = simulate(path, n=12)
    scene = _Scene(res, None)
    labels = [name for name, _, _ in scene.regions]
    # the velocity-only "fast" says nothing on the x-y plane: not drawn
    assert labels == ["goal", "obstacle", "(x - 1)^2 + (y - 6)^2 >= 1"]
    assert scene.color("obstacle") == OBSTACLE and scene.color("goal") != OBSTACLE
    assert scene.label("obstacle") == "obstacle (avoid)" and scene.label("goal") == "goal"
    # other states at the initial set's centre (vx fixed 0.1, vy the middle of [-0.2, 0])
    assert scene.ref.tolist() == pytest.approx([0.1, 0.1, 0.1, -0.1])
    assert scene.caption == "other states at the initial set's centre: vx = 0.1, vy = -0.1"
    # the obstacle box is found where it is, and inside it the drawn value is >= 0
    box = scene.centres["obstacle"]
    assert (2.5 <= box).all() and (box <= 4.5).all()
    (_, inside, _), = [r for r in scene.regions if r[0] == "obstacle"]
    assert scene.eval(inside, np.array([[3.0, 3.0], [5.0, 3.0]])).tolist() == \
        pytest.approx([0.5, -0.5])
    fig = trajectory_figure(res)
    assert fig._suptitle.get_text().endswith(scene.caption)
    texts = {t.get_text() for ax in fig.axes for t in ax.texts}
    # the disc the last predicate keeps out is a hole in what it allows: drawn as the
    # obstacle it is (issue 31 item 7)
    assert {"goal", "obstacle (avoid)", "!((x - 1)^2 + (y - 6)^2 >= 1) (avoid)"} <= texts


def test_every_suite_problem_draws_its_shapes():
    """Each suite spec's picture has every shape it names over the drawn plane."""
    from stlsynth.plots.trajectories import _Scene

    want = {"door_puzzle": {"goal", "K1", "K2", "D1", "D2", "O1", "O5"},
            "stepping_stones": {f"S{i}" for i in range(1, 16)},
            "quadrotor_gate": {"wall", "opening", "goal"},
            "pendulum_swingup": {"abs(theta) < 0.2"},
            "nonlinear_reach_avoid": {"goal", "obstacle"}}
    for name, labels in want.items():
        spec = load_spec(SUITE / f"{name}.stl")
        scene = _Scene(simulate(spec, n=4), None)
        assert labels <= {n for n, _, _ in scene.regions}, name
    spec = load_spec(SUITE / "door_puzzle.stl")
    scene = _Scene(simulate(spec, n=4), None)
    assert {"D1", "D2", "O1"} <= scene.avoid and not {"K1", "goal"} & scene.avoid


def test_labels_of_adjacent_shapes_do_not_overlap():
    """door_puzzle's two doors are 1.2 wide side by side: their names are moved apart."""
    from stlsynth.plots.trajectories import Z_LABEL, trajectory_figure

    fig = trajectory_figure(simulate(load_spec(SUITE / "door_puzzle.stl"), n=4))
    renderer = fig.canvas.get_renderer()
    (ax,) = fig.axes
    texts = [t for t in ax.texts if t.get_zorder() == Z_LABEL]
    assert {"D1 (avoid)", "D2 (avoid)"} <= {t.get_text() for t in texts}
    boxes = [t.get_window_extent(renderer) for t in texts]
    overlapping = [(texts[i].get_text(), texts[j].get_text()) for i in range(len(boxes))
                   for j in range(i) if boxes[i].overlaps(boxes[j])]
    assert overlapping == []


def test_label_sits_inside_both_its_shape_and_the_panel():
    """A shape reaching beyond the panel (a wall, a corridor) is labelled inside the panel,
    not at the corner its own deepest point is nearest; a box inside it at its centre."""
    from stlsynth.plots.trajectories import _label_point

    a, b = np.linspace(0, 10, 101), np.linspace(0, 5, 51)
    A, B = np.meshgrid(a, b, indexing="ij")
    cases = {"box": (np.minimum.reduce([A - 2, 4 - A, B - 1, 2 - B]), (3.0, 1.5)),
             "half-plane x >= 8": (A - 8, (9.0, 2.5)),
             "corridor 0.5 <= y <= 1": (np.minimum(B - 0.5, 1 - B), (5.0, 0.75)),
             "everywhere, thin": (np.full_like(A, 0.03), (5.0, 2.5))}
    for name, (v, want) in cases.items():
        i, j = _label_point(a, b, v)
        assert (a[i], b[j]) == pytest.approx(want, abs=0.051), name
        assert v[i, j] >= 0, name
    # a disc centred beyond the corner (12, 7): its deepest point in the panel is the
    # corner (10, 5); the label goes inward, where shape and panel are equally deep
    v = 4.0 - np.hypot(A - 12, B - 7)
    i, j = _label_point(a, b, v)
    depth = min(v[i, j], a[i], 10 - a[i], b[j], 5 - b[j])
    assert depth == pytest.approx(np.minimum(v, np.minimum.outer(
        np.minimum(a, 10 - a), np.minimum(b, 5 - b))).max()) and depth > 0.4


@pytest.mark.parametrize("name", ["quadrotor_gate", "pendulum_swingup"])
def test_suite_labels_lie_inside_their_panels(name):
    """quadrotor_gate's wall fills the y-z panel and its opening runs past the x-y one;
    the pendulum's upright strip is narrower than its name, by the panel's edge: each
    label's centre lies inside its panel, away from the frame, and its text within it."""
    from stlsynth.plots.trajectories import Z_LABEL, trajectory_figure

    fig = trajectory_figure(simulate(load_spec(SUITE / f"{name}.stl"), n=4))
    renderer = fig.canvas.get_renderer()
    seen = 0
    for ax in fig.axes:
        if ax.name == "3d" or not ax.texts:
            continue
        frame = ax.get_window_extent(renderer)
        for t in ax.texts:
            if t.get_zorder() != Z_LABEL:
                continue
            box = t.get_window_extent(renderer)
            cx, cy = (box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2
            assert frame.x0 + 0.02 * frame.width < cx < frame.x1 - 0.02 * frame.width, \
                t.get_text()
            assert frame.y0 + 0.02 * frame.height < cy < frame.y1 - 0.02 * frame.height, \
                t.get_text()
            assert frame.x0 <= box.x0 and box.x1 <= frame.x1, t.get_text()
            seen += 1
    assert seen >= {"quadrotor_gate": 6, "pendulum_swingup": 1}[name]


def test_3d_surfaces_stay_inside_their_panel():
    """mplot3d does not clip: quadrotor_gate's wall and opening (unbounded along some axes)
    are cut at the 3-D panel's box, so no surface point lies outside its axis limits."""
    from stlsynth.plots import trajectories as T

    scene = T._Scene(simulate(load_spec(SUITE / "quadrotor_gate.stl"), n=4), 1000)
    drawn = 0
    for name, inside, _outside in scene.regions:
        surf = T._level_surface(scene, name, inside)             # [theta, phi, 3]
        if surf is None:
            continue
        pts = surf.reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        assert len(pts), name
        assert (pts >= scene.lo).all() and (pts <= scene.hi).all(), name
        drawn += 1
    assert drawn >= 2                                           # the wall, the opening


def test_an_unbounded_shape_does_not_stretch_the_panel():
    """``x <= 2`` has no deepest point: gradient ascent runs off to the left. The panel
    stays near the trajectories and the shapes they meet (it spanned x in [-60, 10]
    before the half-plane was anchored where it meets them)."""
    from stlsynth.plots.trajectories import trajectory_figure

    sim = simulate(load_spec(SUITE / "heldout" / "di_until.stl"), n=4)
    ax = trajectory_figure(sim).axes[0]
    x0, x1 = ax.get_xlim()
    assert x1 - x0 < 25 and x0 > -15


def test_a_ceiling_spanning_the_3d_panel_does_not_break_the_picture(tmp_path):
    """quadrotor_stations_200's `roof = z <= 0.12`: no ray from its centre finds its
    boundary, the level surface is all NaN, and the 3-D panel's label placement raised
    "All-NaN slice encountered" (the suite's report of the long problems)."""
    from stlsynth.plots.trajectories import plot_trajectories

    spec = load_spec(SUITE / "long" / "quadrotor_stations_200.stl")
    out = tmp_path / "q.png"
    plot_trajectories(simulate(spec, n=4), out, max_traj=4)
    assert out.stat().st_size > 0
