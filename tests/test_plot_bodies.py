"""Pictures of several bodies and long horizons (issue 31 items 2 and 6): a plugin's
position groups drawn in one panel, each body in its own colour, a relation between bodies
drawn as its value over the steps; step dots thinned."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlsynth.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "specs" / "two_robots.stl"


@pytest.fixture(scope="module")
def result():
    from stlsynth.simulate import simulate

    return simulate(SPEC, n=40, seed=0)


def test_the_example_plugin_declares_two_bodies(result):
    d = result.dynamics.describe()
    assert d["position_groups"] == [["x1", "y1"], ["x2", "y2"]]
    assert type(result.dynamics).plot_groups() == (("x1", "y1"), ("x2", "y2"))


def test_bodies_share_one_panel_and_the_distance_gets_its_own(result):
    from matplotlib.collections import LineCollection

    from stlsynth.plots.trajectories import _Scene, trajectory_figure

    scene = _Scene(result, None)
    assert scene.group_of == {"goal1": 0, "goal2": 1}  # each goal on its robot's positions
    assert [label for label, _ in scene.between] == ["apart"]
    assert scene.caption == ""  # no "other states at the initial set's centre: x2 = 6"
    fig = trajectory_figure(result)
    main, side = fig.axes[0], fig.axes[1]
    lines = [c for c in main.collections if isinstance(c, LineCollection)]
    drawn = sum(len(c.get_segments()) for c in lines)
    assert drawn == 2 * 40  # both robots' paths
    assert main.get_xlabel() == "x1, x2"
    # the side panel: (x1 - x2)^2 + (y1 - y2)^2 - 1 at every step of every trajectory
    T = result.trajectories
    want = (T[..., 0] - T[..., 2]) ** 2 + (T[..., 1] - T[..., 3]) ** 2 - 1
    segs = [c for c in side.collections if isinstance(c, LineCollection)]
    got = np.concatenate([np.stack(c.get_segments())[..., 1] for c in segs])
    assert np.allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-4)
    assert "between bodies" in side.get_title()


def test_a_body_colour_map_per_body(result):
    from stlsynth.plots.trajectories import _Scene

    scene = _Scene(result, None)
    assert len(scene.body_colors) == 2
    sat = np.flatnonzero(scene.sat)
    if sat.size:
        assert scene.body_colors[0][sat[0]] != scene.body_colors[1][sat[0]]


@pytest.mark.parametrize("groups, fault", [
    ('(("x1", "y1"), ("x2",))', "same length, 2 or 3"),
    ('(("x1", "y1"), ("x2", "q"))', "q, not in state_names"),
])
def test_position_groups_are_validated(tmp_path, groups, fault):
    from stlsynth.dynamics.registry import lookup

    text = (ROOT / "specs" / "two_robots.py").read_text().replace(
        'position_groups = (("x1", "y1"), ("x2", "y2"))', f"position_groups = {groups}")
    (tmp_path / "bad.py").write_text(text)
    with pytest.raises(UsageError, match=fault.replace("(", r"\(")):
        lookup("bad.py:TwoRobots", tmp_path)


def test_step_dots_thin_out_at_long_horizons():
    from stlsynth.plots.trajectories import DOT_STEPS, DOT_TRAJ, dot_subset

    sat = np.ones(1000, dtype=bool)
    sat[::97] = False
    rows, stride = dot_subset(sat, 100)
    assert len(rows) == DOT_TRAJ and stride == 3 and 100 // stride <= DOT_STEPS
    assert set(np.flatnonzero(~sat)) <= set(rows)  # the violating ones keep their dots
    rows, stride = dot_subset(sat[:20], 20)
    assert len(rows) == 20 and stride == 1  # short and few: every dot
