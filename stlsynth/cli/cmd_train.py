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
from stlsynth.cli.common import console, emit_json, err_console, handle_errors, output_file
from stlsynth.errors import UsageError
from stlsynth.train.options import BOOL_FLAGS, GROUPS, METHOD_DEFAULTS, OPTION_HELP, TrainOptions

#: Options that take a comma-separated list on the command line.
_LISTS = {"betas": "pair", "betas_stl": "pair", "hidden": "hidden"}


def _pair(text: str, name: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f'--{name} needs two decay rates such as "0.95,0.95", got "{text}".'
                         ) from None
    return (a, b)


#: The first help panel: the requirement and the outputs (the command's own options join it).
_FIRST = "Requirement and outputs"
_PANEL = {name: (_FIRST if group == "Requirement" else group)
          for group, names in GROUPS.items() for name in names}


def _shown_default(name: str, default: Any) -> str:
    """The default as ``--help`` shows it (with the per-sample methods' own, if any)."""
    text = ("none" if default is None else ",".join(map(str, default))
            if isinstance(default, tuple) else str(default).lower()
            if isinstance(default, bool) else str(default))
    other = METHOD_DEFAULTS["paper"].get(name)
    if other is not None and other != default:
        shown = str(other).lower() if isinstance(other, bool) else str(other)
        text += f"; paper, lagrangian, primal-dual: {shown}"
    return text


def _option_params() -> list[inspect.Parameter]:
    """One keyword parameter per :class:`TrainOptions` field, default None (= not given),
    in the help panel of its group (``GROUPS``), with the option's default shown."""
    hints = typing.get_type_hints(TrainOptions)
    out = []
    order = {n: i for i, n in enumerate(n for names in GROUPS.values() for n in names)}
    for f in sorted(fields(TrainOptions), key=lambda f: order[f.name]):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
        base = args[0]
        if f.name in _LISTS:
            base = str
        elif typing.get_origin(base) is not None:
            raise TypeError(f"no CLI type for option {f.name}: {hint}")
        decl = (BOOL_FLAGS[f.name],) if base is bool else (f"--{f.name.replace('_', '-')}",)
        default = "max(1000, 10 / (1 - beta))" if f.name == "batch" else f.default
        opt = typer.Option(*decl, help=OPTION_HELP[f.name], rich_help_panel=_PANEL[f.name],
                           show_default=_shown_default(f.name, default))
        out.append(inspect.Parameter(f"opt_{f.name}", inspect.Parameter.KEYWORD_ONLY,
                                     default=None, annotation=Annotated[base | None, opt]))
    return out


_LOGS = "Logs, plots, checkpoints"
_LOG_NAMES = ("log", "log_every", "plot", "checkpoint_every", "checkpoint", "resume")


def _train(
    spec_path: Annotated[Path, typer.Argument(metavar="SPEC", help="The spec file (.stl).")],
    *,
    preset: Annotated[str | None, typer.Option(
        rich_help_panel=_FIRST, help="default | paper (Algorithm 2 as printed, the authors' "
        "settings).")] = None,
    out: Annotated[Path | None, typer.Option(
        rich_help_panel=_FIRST, help="Model file to write (default: <spec>_rho<rho>.pt).",
        parser=output_file)
    ] = None,
    log: Annotated[Path | None, typer.Option(
        rich_help_panel=_LOGS, help="Training log (.jsonl or .csv).",
        parser=output_file)] = None,
    log_every: Annotated[int, typer.Option(
        rich_help_panel=_LOGS, help="Iterations between log records.")] = 100,
    plot: Annotated[Path | None, typer.Option(
        rich_help_panel=_LOGS, help="Folder for the training figures.")] = None,
    checkpoint_every: Annotated[int, typer.Option(
        rich_help_panel=_LOGS, help="Write a resumable checkpoint every N iterations (0: "
        "never).")] = 0,
    checkpoint: Annotated[Path | None, typer.Option(
        rich_help_panel=_LOGS, help="Checkpoint file (default: <out>.ckpt.pt).",
        parser=output_file)] = None,
    resume: Annotated[Path | None, typer.Option(
        rich_help_panel=_LOGS, help="Continue from a checkpoint.")] = None,
    strict: Annotated[bool, typer.Option(
        "--strict", rich_help_panel=_FIRST, help="Exit with status 1 when the requirement "
        "P(robustness >= rho) >= beta is not certified.")] = False,
    json_out: Annotated[bool, typer.Option(
        "--json", rich_help_panel=_FIRST, help="Print the final summary as JSON.")] = False,
    quiet: Annotated[bool, typer.Option(
        "--quiet", rich_help_panel=_FIRST, help="No progress bar.")] = False,
    **given: Any,
) -> None:
    """Train a controller for SPEC so that P(robustness >= rho) >= beta, and certify it."""
    with handle_errors():
        from stlsynth.controller import parse_hidden
        from stlsynth.outputs import check_outputs, in_folder
        from stlsynth.plots.training import FIGURES
        from stlsynth.spec import load_spec
        from stlsynth.train import train as run
        from stlsynth.train.guard import spec_files, train_outputs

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
            from stlsynth.spec.requirement import required_rho
            from stlsynth.train import make_options

            make_options(spec, preset, **opts)
            opts["rho"] = required_rho(spec, opts.get("rho"))  # --rho, else "require rho"
        if out is None:
            tag = f"_rho{opts.get('rho', TrainOptions.rho):g}" if resume is None else "_resumed"
            out = Path(f"{spec_path.stem}{tag}.pt")
        if checkpoint is None and checkpoint_every:
            checkpoint = out.with_name(out.stem + ".ckpt.pt")
        check_outputs([*train_outputs(out, checkpoint, log),
                       *in_folder(plot, FIGURES, "a training plot", (".png",))],
                      inputs=(spec_path, *spec_files(spec), resume))
        result = _run_with_progress(run, spec, opts, preset=preset, out=out, log=log,
                                    log_every=log_every, checkpoint=checkpoint,
                                    checkpoint_every=checkpoint_every, resume=resume,
                                    quiet=quiet or json_out)
        cert = result.metrics.get("certificate")
        summary = {"out": str(result.out), "iterations": result.iterations,
                   "best_iteration": result.best_iteration, "interrupted": result.interrupted,
                   "branches": result.branches, "runtime_s": result.runtime_s,
                   "requirement_met": None if cert is None else cert["holds"],
                   "first_feasible": result.metrics.get("first_feasible"),
                   "early_stop": result.metrics.get("early_stop"),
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
_OWN = [p for p in _SIG.parameters.values() if p.kind != p.VAR_KEYWORD]
_OPTS = _option_params()
_EARLY = sum(len(GROUPS[g]) for g in ("Requirement", "Budget"))  # their panels first
_train.__signature__ = _SIG.replace(parameters=(  # type: ignore[attr-defined]
    [p for p in _OWN if p.name not in _LOG_NAMES] + _OPTS[:_EARLY]
    + [p for p in _OWN if p.name in _LOG_NAMES] + _OPTS[_EARLY:]))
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
    first = esc.get("first_round_starts", ms["starts"])
    return (f"{first} start{'s' if first != 1 else ''} met no requirement, so "
            f"{ms['starts']} more ran with every eta started at {esc['eta']:.3g} (A / ceiling, "
            f"from iteration {esc['iteration']}); continued from {where} of round "
            f"{ms.get('continued_round', 1)}")


def _early_stop_text(es: dict) -> str:
    """The summary's early-stop row: what the rule did, then the rule."""
    if not es["patience"]:
        return "off"
    grew = ("" if not es.get("extended_by") else
            f"the budget grew by {es['extended_by']} iterations at iteration "
            f"{es['extended_at']} (no validated iterate met the requirement yet, its best "
            "statistic still rising); ")
    if es["stopped"] and es.get("reason") == "stalled":
        done = f"stopped at iteration {es['stopped_at']}: the validated statistic stalled"
    elif es["stopped"]:
        done = f"stopped at iteration {es['stopped_at']}"
    else:
        done = "did not stop"
    return f"{grew}{done} ({es['rule']})"


def _first_phase_text(s: dict, rf: dict) -> str:
    """The summary's robustness-first row: when the phase ended, or why it matters that it
    did not (the reward weighed little throughout)."""
    if rf["ended"]:
        return (f"ended at iteration {rf['ended_at']}: the batch's smooth tail J met rho; "
                "from then the multiplier balances the reward against it")
    if (s.get("early_stop") or {}).get("constant_reward"):
        return "never ended (the batch's smooth tail J stayed below rho; the reward is constant)"
    w = rf["first_weight"]
    text = ("never ended: the batch's smooth tail J stayed below rho, so " + (
        "the reward did not count (the continued candidate began from a plan: "
        "--plan-first-perf-weight 0)" if w == 0 else
        f"the reward weighed only {w:g} against J throughout"))
    first = (s.get("first_feasible") or {}).get("iteration")
    if first is not None:
        text += (f"; the exact requirement held on validation from iteration {first}: J, "
                 "the smooth lower bound that training constrains, is looser than the "
                 "margin here (docs/training.md, \"Robustness first\")")
    return text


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
    first = s.get("first_feasible") or {}
    t.add_row("first feasible", "none (no validated iterate met the requirement)"
              if first.get("iteration") is None else
              f"iteration {first['iteration']} at {first['time_s']:.1f} s")
    es = s.get("early_stop")
    if es:
        t.add_row("early stop", escape(_early_stop_text(es)))
    rf = m.get("robustness_first")
    if rf and rf.get("on"):
        t.add_row("robustness-first", escape(_first_phase_text(s, rf)))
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
