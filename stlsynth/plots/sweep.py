"""The sweep figure: E[performance] against -VaR_beta and against E[robustness], one point
per run (colour: rho), the best run of each rho joined (the front a user picks from)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from stlsynth.plots.common import new_figure, save_figure


def sweep_figure(rows: Sequence[Mapping], title: str | None = None):
    """The figure :func:`plot_sweep` writes (rows as in ``sweep.json``)."""
    from matplotlib import colormaps

    from stlsynth.sweep import best_per_rho

    fig = new_figure(11.0, 4.6)
    axes = fig.subplots(1, 2, sharey=True)
    rhos = sorted({r["rho"] for r in rows})
    cmap = colormaps["viridis"]
    colour = {rho: cmap(i / max(len(rhos) - 1, 1)) for i, rho in enumerate(rhos)}
    front = best_per_rho(rows)
    var_beta = rows[0]["var_beta"] if rows else 0.95
    for ax, key, label in ((axes[0], "rob_var", f"-VaR$_{{{var_beta:g}}}$ (robustness)"),
                           (axes[1], "E_robustness", "E[robustness]")):
        for rho in rhos:
            pts = [r for r in rows if r["rho"] == rho]
            ax.scatter([r[key] for r in pts], [r["E_performance"] for r in pts], s=36,
                       color=colour[rho], alpha=0.75, label=f"rho {rho:g}", zorder=3)
        ax.plot([r[key] for r in front], [r["E_performance"] for r in front], "-",
                color="0.3", lw=1.2, zorder=2, label="best per rho")
        for r in front:
            ax.annotate(f"{r['rho']:g}", (r[key], r["E_performance"]), fontsize=8,
                        xytext=(4, 4), textcoords="offset points")
        ax.axvline(0.0, color="0.75", lw=0.8, ls=":")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("E[performance]")
    axes[1].legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=8, frameon=False)
    n_seeds = len({r["seed"] for r in rows})
    fig.suptitle(title or f"rho trade-off: {len(rows)} runs ({len(rhos)} rho x {n_seeds} "
                          "seeds); dotted: robustness 0", fontsize=10)
    return fig


def plot_sweep(rows: Sequence[Mapping], path: str | Path, title: str | None = None) -> Path:
    """Write the sweep figure to ``path`` (png/pdf/svg)."""
    return save_figure(sweep_figure(rows, title), path)
