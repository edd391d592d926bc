"""The risk figure: histogram of robustness with the -VaR / -CVaR lines of each beta.

Drawn from the report's streaming histogram (no stored samples), so it works for any N.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stlsynth.plots.common import ROBUSTNESS, VIOLATED, check_plot_path, new_figure, save_figure

if TYPE_CHECKING:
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


def plot_risk(report: RiskReport, path: str | Path) -> Path:
    """Write the robustness histogram with -VaR (solid) and -CVaR (dashed) lines to ``path``
    (.png/.pdf/.svg); returns the path."""
    path = check_plot_path(path)
    hist = report.accumulator.hist
    edges, counts = rebinned(hist.edges(), hist.counts)
    fig = new_figure(8.0, 4.8)
    ax = fig.add_subplot(1, 1, 1)
    centers = 0.5 * (edges[:-1] + edges[1:])
    colors = np.where(centers < 0, VIOLATED, ROBUSTNESS)
    ax.bar(edges[:-1], counts / report.n, width=np.diff(edges), align="edge", color=colors,
           alpha=0.55, linewidth=0)
    ax.set_yscale("log")
    ax.axvline(0.0, color="black", linewidth=0.8)
    for i, level in enumerate(report.levels):
        color = _PALETTE[i % len(_PALETTE)]
        ax.axvline(level.rob_var, color=color, linestyle="-", linewidth=1.4,
                   label=f"-VaR {level.beta:g} = {level.rob_var:.4g}")
        ax.axvline(level.rob_cvar, color=color, linestyle="--", linewidth=1.4,
                   label=f"-CVaR {level.beta:g} = {level.rob_cvar:.4g}")
    ax.set_xlabel("robustness")
    ax.set_ylabel("fraction of scenarios")
    ax.set_title(f"robustness of {report.n:,} scenarios (seed {report.seed}); "
                 f"P(violation) = {report.violation.p:.3g}")
    ax.legend(fontsize="small", ncols=2 if len(report.levels) > 2 else 1)
    return save_figure(fig, path)
