"""``stlsynth train``: learn a controller (the tail-constrained default, the paper's
Algorithm 2, the Lagrangian, primal-dual).

The training options' flags are generated from the fields of
:class:`~stlsynth.train.options.TrainOptions` (help from ``OPTION_HELP``, boolean flag names
from ``BOOL_FLAGS``), so each option is declared once; the command's own options (paths,
output) are written out below.
"""

from __future__ import annotations

import inspect
import typing
from dataclasses import fields
from pathlib import Path
from typing import Annotated, Any

import typer

from stlsynth.cli.app import app
from stlsynth.cli.common import console, emit_json, err_console, handle_errors
from stlsynth.errors import UsageError
from stlsynth.train.options import BOOL_FLAGS, OPTION_HELP, TrainOptions

#: Options that take a comma-separated list on the command line.
_LISTS = {"betas": "pair", "betas_stl": "pair", "hidden": "hidden"}


def _pair(text: str, name: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f'--{name} needs two decay rates such as "0.95,0.95", got "{text}".'
                         ) from None
    return (a, b)


def _option_params() -> list[inspect.Parameter]:
    """One keyword parameter per :class:`TrainOptions` field, default None (= not given)."""
    hints = typing.get_type_hints(TrainOptions)
    out = []
    for f in fields(TrainOptions):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
        base = args[0]
        if f.name in _LISTS:
            base = str
        elif typing.get_origin(base) is not None:
            raise TypeError(f"no CLI type for option {f.name}: {hint}")
        decl = (BOOL_FLAGS[f.name],) if base is bool else (f"--{f.name.replace('_', '-')}",)
        opt = typer.Option(*decl, help=OPTION_HELP[f.name])
        out.append(inspect.Parameter(f"opt_{f.name}", inspect.Parameter.KEYWORD_ONLY,
                                     default=None, annotation=Annotated[base | None, opt]))
    return out


def _train(
    spec_path: Annotated[Path, typer.Argument(metavar="SPEC", help="The spec file (.stl).")],
    *,
    preset: Annotated[str | None, typer.Option(help="default | paper (Algorithm 2 as printed, "
                                               "the authors' settings).")] = None,
    out: Annotated[Path | None, typer.Option(help="Model file to write (default: "
                                             "<spec>_rho<rho>.pt).")] = None,
    log: Annotated[Path | None, typer.Option(help="Training log (.jsonl or .csv).")] = None,
    log_every: Annotated[int, typer.Option(help="Iterations between log records.")] = 100,
    plot: Annotated[Path | None, typer.Option(help="Folder for the training figures.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Write a resumable checkpoint every N "
                                                  "iterations (0: never).")] = 0,
    checkpoint: Annotated[Path | None, typer.Option(help="Checkpoint file (default: "
                                                    "<out>.ckpt.pt).")] = None,
    resume: Annotated[Path | None, typer.Option(help="Continue from a checkpoint.")] = None,
    strict: Annotated[bool, typer.Option(help="Exit with status 1 when the requirement "
                                         "P(robustness >= rho) >= beta is not certified.")]
    = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the final summary as JSON.")]
    = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
    **given: Any,
) -> None:
    """Train a controller for SPEC so that P(robustness >= rho) >= beta, and certify it."""
    with handle_errors():
        from stlsynth.controller import parse_hidden
        from stlsynth.spec import load_spec
        from stlsynth.train import train as run

        opts: dict[str, Any] = {}
        for key, value in given.items():
            name = key.removeprefix("opt_")
            if value is None:
                continue
            if _LISTS.get(name) == "pair":
                value = _pair(value, name.replace("_", "-"))
            elif _LISTS.get(name) == "hidden":
                value = parse_hidden(value)
            opts[name] = value
        spec = load_spec(spec_path)
        if resume is None:  # bad options are refused before the progress bar appears
            from stlsynth.train import make_options

            make_options(spec, preset, **opts)
        if out is None:
            tag = f"_rho{opts.get('rho', TrainOptions.rho):g}" if resume is None else "_resumed"
            out = Path(f"{spec_path.stem}{tag}.pt")
        if checkpoint is None and checkpoint_every:
            checkpoint = out.with_name(out.stem + ".ckpt.pt")
        if plot is not None and plot.exists() and not plot.is_dir():
            raise UsageError(f'--plot needs a folder; "{plot}" is a file.')
        result = _run_with_progress(run, spec, opts, preset=preset, out=out, log=log,
                                    log_every=log_every, checkpoint=checkpoint,
                                    checkpoint_every=checkpoint_every, resume=resume,
                                    quiet=quiet or json_out)
        cert = result.metrics.get("certificate")
        summary = {"out": str(result.out), "iterations": result.iterations,
                   "best_iteration": result.best_iteration, "interrupted": result.interrupted,
                   "branches": result.branches, "runtime_s": result.runtime_s,
                   "requirement_met": None if cert is None else cert["holds"],
                   "certificate": cert, "metrics": result.metrics, "options": result.options}
        from stlsynth.between import after_training
        from stlsynth.cli.between import note
        note(summary, after_training(spec, result.controller))  # issue 30: between steps
        if plot is not None:
            from stlsynth.plots.training import plot_training, read_log

            header, records = ({}, result.history)
            if log is not None and log.suffix.lower() == ".jsonl":
                header, records = read_log(log)
            summary["plots"] = [str(p) for p in plot_training(records, plot, header)]
        if json_out:
            emit_json(summary)
        else:
            _print_summary(summary)
        if result.interrupted:
            raise typer.Exit(130)
        if strict and cert is not None and not cert["holds"]:
            raise typer.Exit(1)


_SIG = inspect.signature(_train, eval_str=True)
_train.__signature__ = _SIG.replace(parameters=[  # type: ignore[attr-defined]
    p for p in _SIG.parameters.values() if p.kind != p.VAR_KEYWORD] + _option_params())
train = app.command("train")(_train)


def _run_with_progress(run, spec, opts, *, quiet: bool, **kw):
    if quiet:
        return run(spec, **kw, **opts)
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    cols = (TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]} it/s"), TimeElapsedColumn(), TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"))
    with Progress(*cols, console=err_console, transient=False) as bar:
        task = bar.add_task("train", total=None, rate="-", info="starting...")
        last = {"t": None, "it": 0}

        def progress(d: dict) -> None:
            import time

            now = time.perf_counter()
            rate = "-"
            if last["t"] is not None and now > last["t"]:
                rate = f"{(d['iteration'] - last['it']) / (now - last['t']):.0f}"
            last.update(t=now, it=d["iteration"])
            info = (f"perf {d['val_performance']:.2f}  rob {d['val_robustness']:.3f}  "
                    f"sat {d['val_satisfied']:.1%}  w {d['multiplier']:.2f}  {d['branch']}")
            bar.update(task, total=d["iters"], completed=d["iteration"], rate=rate, info=info)

        return run(spec, progress=progress, **kw, **opts)


def _multistart_text(ms: dict) -> str:
    """One line on the multi-start record (``metrics["multistart"]``) for the summary."""
    where = f"start {ms['continued']}" + (" (fitted to an open-loop plan)"
                                          if ms.get("continued_from_plan") else "")
    esc = ms.get("escalation")
    if not esc:
        return f"{ms['starts']} starts; continued from {where}"
    return (f"{ms['starts']} starts met no requirement, so {ms['starts']} more ran with every "
            f"eta started at {esc['eta']:.3g} (A / ceiling, from iteration "
            f"{esc['iteration']}); continued from {where} of round "
            f"{ms.get('continued_round', 1)}")


def _print_summary(s: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    m = s["metrics"]
    t = Table(title="train: final validation", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    t.add_row("model file", escape(s["out"]))
    if s["interrupted"]:
        t.add_row("interrupted", "yes; the model holds the iterate below (exit status 130)")
    t.add_row("iterations", f"{s['iterations']} (returned iterate: {s['best_iteration']})")
    t.add_row("runtime", f"{s['runtime_s']:.1f} s ({m.get('compile', 'eager')})")
    t.add_row("branches", ", ".join(f"{k} {v}" for k, v in s["branches"].items() if v))
    if "samples" in m:
        t.add_row("validation samples", f"{m['samples']} (seed {m['seed']})")
        t.add_row("E\\[performance]", f"{m['E_performance']:.4f}")
        t.add_row("E\\[J] / E\\[robustness]", f"{m['E_J']:.4f} / {m['E_robustness']:.4f}")
        t.add_row("satisfied", f"{m['satisfied']:.2%}")
    ms = m.get("multistart")
    if ms and ms.get("starts", 1) > 1 and ms.get("continued") is not None:
        t.add_row("multi-start", escape(_multistart_text(ms)))
    cert = s.get("certificate")
    if cert is not None:
        colour = "green" if cert["holds"] else "red"
        t.add_row("requirement", f"[{colour}]{escape(cert['statement'])}[/]")
    for p in s.get("plots", []):
        t.add_row("plot", escape(p))
    console.print(t)
