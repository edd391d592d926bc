"""``simulate --animate run.gif`` (issue 31 item 3): a few trajectories step by step,
every body at once, frame rate and count as options, written atomically."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.errors import UsageError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def result():
    from stlsynth.simulate import simulate

    return simulate(ROOT / "specs" / "two_robots.stl", n=12, seed=1)


def test_a_gif_has_one_frame_per_step_at_the_frame_rate(result, tmp_path):
    from PIL import Image

    from stlsynth.plots.animation import animate_trajectories

    out = animate_trajectories(result, tmp_path / "run.gif", fps=5, count=3)
    with Image.open(out) as im:
        assert im.n_frames == result.spec.horizon + 1
        assert im.info["duration"] == 200  # ms per frame at 5 fps
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.gif"]  # no temporary left


def test_the_old_file_survives_a_failed_write(result, tmp_path, monkeypatch):
    from matplotlib import animation

    from stlsynth.plots.animation import animate_trajectories

    target = tmp_path / "run.gif"
    target.write_bytes(b"old")

    def broken(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(animation.Animation, "save", broken)
    with pytest.raises(UsageError, match="disk full"):
        animate_trajectories(result, target)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.gif"]


@pytest.mark.parametrize("kw, fault", [({"fps": 0}, "--fps"), ({"count": 0}, "--animate-n"),
                                       ({"fps": 2.5}, "--fps")])
def test_bad_options_are_refused(result, tmp_path, kw, fault):
    from stlsynth.plots.animation import animate_trajectories

    with pytest.raises(UsageError) as e:
        animate_trajectories(result, tmp_path / "a.gif", **kw)
    assert fault.lstrip("-").replace("-", "_") in e.value.message or fault in e.value.message


def test_mp4_needs_ffmpeg(tmp_path, monkeypatch):
    from matplotlib import animation

    from stlsynth.plots.animation import check_animation_path

    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    with pytest.raises(UsageError, match="needs ffmpeg"):
        check_animation_path(tmp_path / "a.mp4")


def test_cli_animate_checks_the_path_before_simulating(tmp_path):
    res = CliRunner().invoke(app, ["simulate", str(ROOT / "specs" / "two_robots.stl"), "--n",
                                   "5", "--animate", str(tmp_path / "a.avi")])
    assert res.exit_code == 2 and ".gif" in res.output
    out = tmp_path / "a.gif"
    res = CliRunner().invoke(app, ["simulate", str(ROOT / "specs" / "two_robots.stl"), "--n",
                                   "5", "--animate", str(out), "--fps", "4", "--animate-n",
                                   "2", "--json"])
    assert res.exit_code == 0, res.output
    assert out.stat().st_size > 0 and '"animation"' in res.output
