"""A few closed-loop trajectories played step by step over the spec's regions (a .gif, or
an .mp4 where ffmpeg is installed): every body moving at once, a dot at its current state,
its path so far behind it; the regions, initial set and colours of
:func:`~stlsynth.plots.trajectories.plot_trajectories`' main panel."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stlsynth.errors import UsageError, arg
from stlsynth.outputs import atomic_write, check_output_path, write_error

if TYPE_CHECKING:
    from stlsynth.simulate import SimulationResult

SUFFIXES = (".gif", ".mp4")


def check_animation_path(path: str | Path, inputs=()) -> Path:
    """The path if an animation can be written there: .gif (Pillow, which matplotlib
    needs anyway) or .mp4 (needs ffmpeg on the PATH); :class:`UsageError` otherwise."""
    p = check_output_path(path, SUFFIXES, "an animation", inputs)
    if p.suffix.lower() == ".mp4":
        from matplotlib import animation

        if not animation.writers.is_available("ffmpeg"):
            raise UsageError(f'Writing "{p}" as .mp4 needs ffmpeg, which is not on the PATH. '
                             "Install ffmpeg, or write a .gif instead.")
    return p


def _check_count(value, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise UsageError(f"{arg(name)} must be a whole number in [{low}, {high}]; got "
                         f"{value!r}.")
    return value


def animate_trajectories(result: SimulationResult, path: str | Path, *, fps: int = 8,
                         count: int = 8, title: str | None = None) -> Path:
    """Write an animation of ``count`` of ``result``'s trajectories (every violating one
    first, as the picture picks them), one frame per step ``0..H`` at ``fps`` frames per
    second, to ``path`` (.gif or .mp4), atomically.

    Raises:
        UsageError: a bad path, ``fps`` or ``count``; fewer than two position states.
    """
    from matplotlib import animation

    from stlsynth.plots.common import INIT, new_figure
    from stlsynth.plots.trajectories import _contours_2d, _init_outline_2d, _Scene

    p = check_animation_path(path)
    fps = _check_count(fps, "fps", 1, 60)
    count = _check_count(count, "animate_n", 1, 200)
    scene = _Scene(result, count)
    if len(scene.idx) < 2:
        raise UsageError("An animation draws positions in a plane, but this plugin declares "
                         "one position state; use --plot (position against step) instead.")
    steps = scene.traj.shape[1]
    ratio = float((scene.hi[1] - scene.lo[1]) / (scene.hi[0] - scene.lo[0]))
    fig = new_figure(7, 1.0 + 6 * min(max(ratio, 0.4), 1.25))
    ax = fig.add_subplot(1, 1, 1)
    _contours_2d(ax, scene, (0, 1))
    for b in range(len(scene.bodies)):
        _init_outline_2d(ax, scene, (0, 1), b)
    ax.set_xlim(scene.lo[0], scene.hi[0])
    ax.set_ylim(scene.lo[1], scene.hi[1])
    ax.set_xlabel(", ".join(g[0] for g in scene.groups))
    ax.set_ylabel(", ".join(g[1] for g in scene.groups))
    if 0.25 <= ratio <= 4:
        ax.set_aspect("equal", adjustable="box")
    name = Path(result.summary["source"].get("path") or "").name or "simulation"
    head = title if title is not None else f"{name}: {len(scene.traj)} trajectories"
    paths, dots = [], []
    for b, body in enumerate(scene.bodies):
        for i in range(len(body)):
            color = scene.body_colors[b][i]
            (line,) = ax.plot([], [], color=color, linewidth=1.4, alpha=0.9,
                              linestyle="--" if b and not scene.sat[i] else "-")
            (dot,) = ax.plot([], [], "o", color=color, markersize=5, markeredgecolor=INIT,
                             markeredgewidth=0.6)
            paths.append((line, body[i]))
            dots.append((dot, body[i]))
    heading = ax.set_title("")

    def frame(k: int):
        for line, xy in paths:
            line.set_data(xy[:k + 1, 0], xy[:k + 1, 1])
        for dot, xy in dots:
            dot.set_data(xy[k:k + 1, 0], xy[k:k + 1, 1])
        heading.set_text(f"{head}   step {k} of {steps - 1}")
        return [a for a, _ in paths] + [d for d, _ in dots] + [heading]

    anim = animation.FuncAnimation(fig, frame, frames=np.arange(steps), blit=False)
    writer = (animation.PillowWriter(fps=fps) if p.suffix.lower() == ".gif"
              else animation.FFMpegWriter(fps=fps))
    with tempfile.TemporaryDirectory(prefix="stlsynth-anim-") as tmp:
        out = Path(tmp) / f"animation{p.suffix.lower()}"
        try:
            anim.save(out, writer=writer, dpi=100)
        except OSError as exc:
            raise write_error(p, "an animation", exc) from None
        with atomic_write(p, "an animation") as fh, out.open("rb") as src:
            shutil.copyfileobj(src, fh)
    return p
