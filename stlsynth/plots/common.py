"""Shared figure plumbing: headless figures, saving with clear errors, the colour scheme."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from stlsynth.outputs import atomic_write, check_output_path

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Colour scheme shared by every stlsynth figure.
SATISFIED_CMAP = "Greens"      # satisfying trajectories, darker = better performance
VIOLATED = "#d62728"           # violating trajectories
INIT = "#1f3b73"               # the initial set
REGION_COLORS = ("#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
PERFORMANCE = "#1f77b4"        # performance curves (training plots)
ROBUSTNESS = "#2ca02c"         # robustness curves
SUFFIXES = (".png", ".pdf", ".svg")


def new_figure(width: float = 7.0, height: float = 6.0) -> Figure:
    """A figure with an Agg canvas (no GUI, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def check_plot_path(path: str | Path, inputs: Iterable[str | Path | None] = ()) -> Path:
    """The path if a figure can be written there (and it is none of ``inputs``);
    :class:`UsageError` otherwise."""
    return check_output_path(path, SUFFIXES, "a plot", inputs)


def save_figure(fig: Figure, path: str | Path, dpi: int = 130) -> Path:
    """Write ``fig`` to ``path`` atomically (png/pdf/svg by suffix)."""
    p = check_plot_path(path)
    with atomic_write(p, "a plot") as fh:
        fig.savefig(fh, dpi=dpi, format=p.suffix.lower().lstrip("."))
    return p
