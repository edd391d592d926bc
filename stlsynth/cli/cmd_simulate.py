"""``stlsynth simulate`` and ``stlsynth dynamics``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from stlsynth.cli.app import app
from stlsynth.cli.common import (
    DynamicsOpt,
    TrustPluginsOpt,
    console,
    emit_json,
    handle_errors,
    output_file,
    refuse_inapplicable,
)


@app.command()
def simulate(
    target: Annotated[Path, typer.Argument(help="A model file (.pt) or a spec file (.stl); a "
                                           "spec runs a freshly initialised controller.")],
    n: Annotated[str, typer.Option("--n", help="Number of trajectories, e.g. 500 or 1e3.")]
    = "500",
    seed: Annotated[int, typer.Option(help="Scenario seed (and controller seed for a spec).")]
    = 0,
    plot: Annotated[Path | None, typer.Option(help="Write a figure (.png/.pdf/.svg).",
                                              parser=output_file)] = None,
    save: Annotated[Path | None, typer.Option(help="Write trajectories (.npy [N, H+1, n] or "
                                              ".csv), readable by stlsynth eval.",
                                              parser=output_file)] = None,
    animate: Annotated[Path | None, typer.Option(
        help="Write an animation of a few trajectories played step by step (.gif, or .mp4 "
        "where ffmpeg is installed).", parser=output_file)] = None,
    fps: Annotated[int, typer.Option(help="Frames (steps) per second of --animate.")] = 8,
    animate_n: Annotated[int, typer.Option(help="Trajectories in the --animate animation "
                                           "(violating ones first).")] = 8,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    hidden: Annotated[str | None, typer.Option(help="Hidden sizes of the fresh controller "
                                               "(spec only), e.g. 5 or 16,16.")] = None,
    activation: Annotated[str | None, typer.Option(help="Activation of the fresh controller "
                                                   "(spec only; default tanh).")] = None,
    dynamics_opt: DynamicsOpt = None,
    trust_plugins: TrustPluginsOpt = False,
) -> None:
    """Simulate a trained model (or a spec with an untrained controller) in closed loop."""
    with handle_errors():
        from stlsynth.controller import parse_hidden
        from stlsynth.modelfile import is_model_file
        from stlsynth.outputs import Output, check_outputs
        from stlsynth.plots.animation import SUFFIXES as ANIMATION_SUFFIXES
        from stlsynth.plots.common import SUFFIXES
        from stlsynth.simulate import SAVE_SUFFIXES, save_trajectories
        from stlsynth.simulate import simulate as run

        model_only = {"--dynamics": dynamics_opt, "--trust-plugins": trust_plugins or None}
        spec_only = {"--hidden": hidden, "--activation": activation}
        refuse_inapplicable(spec_only if is_model_file(target) else model_only,
                            "a model file" if is_model_file(target) else "a spec file")
        check_outputs([Output(plot, "the plot", SUFFIXES),
                       Output(save, "the trajectories", SAVE_SUFFIXES),
                       Output(animate, "an animation", ANIMATION_SUFFIXES)], inputs=(target,))
        if animate is not None:
            from stlsynth.plots.animation import check_animation_path

            check_animation_path(animate, inputs=(target,))
        res = run(target, n=n, seed=seed, device=device,
                  hidden=parse_hidden(hidden) if hidden else None, activation=activation,
                  dynamics=dynamics_opt, trust_plugins=trust_plugins)
        s = dict(res.summary)
        from stlsynth.between import between_steps
        from stlsynth.cli.between import note
        note(s, between_steps(res.spec, res.trajectories))  # issue 30: the path between steps
        if save is not None:
            s["saved"] = str(save_trajectories(res, save))
        if plot is not None:
            from stlsynth.plots.trajectories import plot_trajectories

            s["plot"] = str(plot_trajectories(res, plot))
        if animate is not None:
            from stlsynth.plots.animation import animate_trajectories

            s["animation"] = str(animate_trajectories(res, animate, fps=fps, count=animate_n))
        if json_out:
            emit_json(s)
            return
        _print_summary(s)


def _print_summary(s: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    from stlsynth.errors import printable

    title = f"simulate: {s['source']['kind']} {s['source'].get('path') or ''}".strip()
    t = Table(title=escape(printable(title)), show_header=False)
    t.add_column(style="bold")
    t.add_column()
    t.add_row("dynamics", escape(printable(str(s["dynamics"]))))
    t.add_row("trajectories", f"{s['n']} (seed {s['seed']}, horizon {s['horizon']})")
    if "substeps" in s:  # issue 30
        t.add_row("substeps", escape(f"{s['substeps']['count']}: {s['substeps']['path']}"))
    t.add_row("satisfied", f"{s['satisfied_fraction']:.2%} ({s['violations']} violating)")
    t.add_row("robustness mean / min", f"{s['robustness_mean']:.4f} / {s['robustness_min']:.4f}")
    if s["performance_mean"] is not None:
        a, b = s["reward_window"]
        t.add_row("performance mean", f"{s['performance_mean']:.4f} (reward over steps {a}..{b})")
    for key in ("saved", "plot", "animation"):
        if key in s:
            t.add_row(key, escape(printable(s[key])))
    console.print(t)


@app.command()
def dynamics(
    json_out: Annotated[bool, typer.Option("--json", help="Print the list as JSON.")] = False,
) -> None:
    """List the dynamics plugins: states, controls, uncertain parameters."""
    with handle_errors():
        from stlsynth.dynamics.registry import describe_all

        infos = describe_all()
        if json_out:
            emit_json(infos)
            return
        from rich.markup import escape

        from stlsynth.errors import printable

        for i, d in enumerate(infos):
            status = "[red]cannot load[/]" if "error" in d else escape(printable(d["doc"]))
            console.print(("\n" if i else "") + f"[bold]{escape(printable(d['name']))}[/]: "
                          f"{status}", soft_wrap=False)
            console.print(_plugin_rows(d))


def _plugin_rows(d: dict):
    """A plugin's states, controls, parameters and default hidden sizes (or its load error)
    as an indented two-column grid (readable at 80 columns)."""
    from rich.markup import escape as _escape
    from rich.table import Table

    from stlsynth.errors import printable

    def escape(text: str) -> str:
        return _escape(printable(text))

    t = Table(show_header=False, box=None, padding=(0, 2), pad_edge=True)
    t.add_column(style="cyan", no_wrap=True)
    t.add_column(overflow="fold")
    if "error" in d:
        t.add_row("error", escape(d["error"]))
        return t
    t.add_row("states", escape(", ".join(d["states"])))
    t.add_row("controls", escape(", ".join(d["controls"])))
    for k, v in d["params"].items():
        t.add_row("parameter", escape(f"{k} in [{v['lo']:g}, {v['hi']:g}], default "
                                      f"{v['default']:g}"))
    t.add_row("hidden", escape(f"{d['default_hidden']} (default controller layers)"))
    return t
