"""The risk figure: histogram of robustness with the -VaR / -CVaR lines of each beta.

Drawn from the report's streaming histogram (no stored samples), so it works for any N.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stlsynth.plots.common import ROBUSTNESS, VIOLATED, check_plot_path, new_figure, save_figure

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from stlsynth.risk import RiskReport

_MAX_BARS = 120
_PALETTE = ("#1f3b73", "#9467bd", "#ff7f0e", "#8c564b", "#17becf", "#e377c2")


def rebinned(edges: np.ndarray, counts: np.ndarray, max_bars: int = _MAX_BARS
             ) -> tuple[np.ndarray, np.ndarray]:
    """Merge groups of ``2**j`` adjacent bins (exactly) until at most ``max_bars`` remain:
    ``edges [B+1]``, ``counts [B]`` -> coarser ``(edges, counts)``."""
    factor = 1
    while -(-counts.size // factor) > max_bars:
        factor *= 2
    if factor == 1:
        return edges, counts
    pad = -counts.size % factor
    grouped = np.concatenate((counts, np.zeros(pad, dtype=counts.dtype)))
    grouped = grouped.reshape(-1, factor).sum(axis=1)
    width = edges[1] - edges[0]
    new_edges = edges[0] + width * factor * np.arange(grouped.size + 1)
    return new_edges, grouped


def default_title(report: RiskReport) -> str:
    """The model file's name, N and seed, and P(violation) with its interval (two lines)."""
    name = Path(report.model).name if report.model else "in-memory model"
    v = report.violation
    return (f"{name}: robustness of {report.n:,} scenarios (seed {report.seed})\n"
            f"P(robustness < 0) = {v.p:.3g} [{v.ci_low:.3g}, {v.ci_high:.3g}] "
            f"({v.confidence:g} Clopper-Pearson; {v.count:,} of {v.n:,})")


def risk_figure(report: RiskReport, title: str | None = None) -> Figure:
    """The figure :func:`plot_risk` writes: bars (fraction of scenarios per robustness
    bin, log scale; red below 0), per beta one colour with -VaR solid and -CVaR dashed,
    and a legend outside the axes (right) listing each line with its value; title
    :func:`default_title` unless given."""
    from matplotlib.lines import Line2D

    hist = report.accumulator.hist
    edges, counts = rebinned(hist.edges(), hist.counts)
    fig = new_figure(10.0, 5.0)
    ax = fig.add_subplot(1, 1, 1)
    centers = 0.5 * (edges[:-1] + edges[1:])
    colors = np.where(centers < 0, VIOLATED, ROBUSTNESS)
    ax.bar(edges[:-1], counts / report.n, width=np.diff(edges), align="edge", color=colors,
           alpha=0.45, linewidth=0)
    ax.set_yscale("log")
    ax.axvline(0.0, color="black", linewidth=0.8)
    handles = [Line2D([], [], color="black", linewidth=0.8, label="robustness = 0")]
    for i, level in enumerate(report.levels):
        color = _PALETTE[i % len(_PALETTE)]
        for value, style, what in ((level.rob_var, "-", "-VaR"),
                                   (level.rob_cvar, "--", "-CVaR")):
            ax.axvline(value, color=color, linestyle=style, linewidth=1.6)
            handles.append(Line2D([], [], color=color, linestyle=style, linewidth=1.6,
                                  label=f"\N{GREEK SMALL LETTER BETA} {level.beta:g}: "
                                        f"{what} = {value:.4g}"))
    ax.set_xlabel("robustness")
    ax.set_ylabel("fraction of scenarios")
    ax.set_title(default_title(report) if title is None else title)
    # outside the axes, right of the top: it covers no bars (constrained layout makes room)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0,
              fontsize="small", handlelength=2.4, frameon=False)
    return fig


def plot_risk(report: RiskReport, path: str | Path, title: str | None = None) -> Path:
    """Write :func:`risk_figure` (robustness histogram with -VaR solid and -CVaR dashed
    lines per beta) to ``path`` (.png/.pdf/.svg); returns the path."""
    path = check_plot_path(path)
    return save_figure(risk_figure(report, title), path)
