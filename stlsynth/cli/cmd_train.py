"""``stlsynth train``: learn a controller (primal-dual, the paper's Algorithm 2, the
Lagrangian)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from stlsynth.cli.app import app
from stlsynth.cli.common import console, emit_json, err_console, handle_errors
from stlsynth.errors import UsageError


def _pair(text: str | None, name: str) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f'--{name} needs two decay rates such as "0.95,0.95", got "{text}".'
                         ) from None
    return (a, b)


@app.command()
def train(
    spec_path: Annotated[Path, typer.Argument(metavar="SPEC", help="The spec file (.stl).")],
    rho: Annotated[float | None, typer.Option(help="Robustness margin on the smooth CBF J.")]
    = None,
    tau: Annotated[float | None, typer.Option(help="Slow-down of the performance step while "
                                               "the margin holds (>= 1).")] = None,
    iters: Annotated[int | None, typer.Option(help="Training iterations.")] = None,
    batch: Annotated[int | None, typer.Option(help="Sampled initial states per iteration.")]
    = None,
    fresh_batch: Annotated[bool | None, typer.Option(
        "--fresh-batch/--fixed-batch", help="Draw the batch afresh each iteration, or once.")]
    = None,
    lr: Annotated[float | None, typer.Option(help="Step size of the performance update.")]
    = None,
    lr_stl: Annotated[float | None, typer.Option(help="Step size of the STL update "
                                                  "(default: --lr).")] = None,
    betas: Annotated[str | None, typer.Option(help='Adam decay rates, e.g. "0.95,0.95".')]
    = None,
    betas_stl: Annotated[str | None, typer.Option(help="Decay rates of the STL moments "
                                                   "(default: --betas).")] = None,
    bias_correction: Annotated[bool | None, typer.Option(
        "--bias-correction/--no-bias-correction", help="Adam's bias correction.")] = None,
    reset_every: Annotated[int | None, typer.Option(help="Zero the moment buffers every N "
                                                    "iterations (0: never).")] = None,
    grad_perf: Annotated[str | None, typer.Option(help="Per-sample performance gradients to "
                                                  "one: max | mean | violators.")] = None,
    grad_stl: Annotated[str | None, typer.Option(help="Per-sample STL gradients to one: "
                                                 "max | mean | violators.")] = None,
    decide: Annotated[str | None, typer.Option(help="What the switching rule judges: sample "
                                               "(the paper) | quantile | mean of the batch.")]
    = None,
    quantile: Annotated[float | None, typer.Option(help="Quantile of J for --decide "
                                                   "quantile.")] = None,
    decide_samples: Annotated[int | None, typer.Option(help="Fresh initial states judged by "
                                                       "--decide sample (worst of them).")]
    = None,
    revert_margin: Annotated[float | None, typer.Option(
        help="Go back to the best feasible iterate when the validation statistic drops "
        "below rho minus this (default: never).")] = None,
    restarts: Annotated[int | None, typer.Option(help="Multi-start: initialisations tried "
                                                 "(1: a single start).")] = None,
    restart_iters: Annotated[int | None, typer.Option(help="Iterations per multi-start "
                                                      "candidate.")] = None,
    val_every: Annotated[int | None, typer.Option(help="Validate (keep-best) every N "
                                                  "iterations.")] = None,
    val_samples: Annotated[int | None, typer.Option(help="Validation samples during "
                                                    "training.")] = None,
    keep_best: Annotated[bool | None, typer.Option(
        "--keep-best/--keep-last", help="Return the best validated feasible iterate, or the "
        "last one.")] = None,
    hidden: Annotated[str | None, typer.Option(help="Hidden sizes, e.g. 5 or 16,16 (default: "
                                               "the plugin's).")] = None,
    activation: Annotated[str | None, typer.Option(help="Hidden activation.")] = None,
    time_scale: Annotated[float | None, typer.Option(help="The controller's time input is "
                                                     "k * this (default 1/horizon; the "
                                                     "authors: 1).")] = None,
    init_scale: Annotated[float | None, typer.Option(help="Initial weights U[-s, s].")] = None,
    cbf_every_step: Annotated[bool | None, typer.Option(
        "--cbf-every-step/--cbf-stl-branch-only", help="Update lambda and the betas in every "
        "iteration, or only in the STL branch (the paper).")] = None,
    weights: Annotated[str | None, typer.Option(help="Weighted-average form: squared | "
                                                "softmax (default: the spec's).")] = None,
    method: Annotated[str | None, typer.Option(help="paper (Algorithm 2) | lagrangian "
                                               "(eq. 9, fixed multiplier) | primal-dual "
                                               "(eq. 9, multiplier by dual ascent).")] = None,
    multiplier: Annotated[float | None, typer.Option(help="The Lagrangian's fixed multiplier "
                                                     "(default 1), primal-dual's initial one "
                                                     "(default 10).")] = None,
    dual_lr: Annotated[float | None, typer.Option(help="primal-dual: step of the multiplier, "
                                                  "w += dual_lr * (rho - statistic).")] = None,
    multiplier_max: Annotated[float | None, typer.Option(help="primal-dual: cap of the "
                                                         "multiplier.")] = None,
    preset: Annotated[str | None, typer.Option(help="default | paper (Algorithm 2 as printed, "
                                               "the authors' settings).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of initialisation and every draw.")]
    = None,
    device: Annotated[str | None, typer.Option(help="cpu | cuda | cuda:N.")] = None,
    compile_: Annotated[bool | None, typer.Option(
        "--compile/--no-compile", help="Use torch.compile for the iteration.")] = None,
    dtype: Annotated[str | None, typer.Option(help="float32 | float64.")] = None,
    validation_samples: Annotated[int | None, typer.Option(
        help="Fresh samples of the final validation.")] = None,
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
    json_out: Annotated[bool, typer.Option("--json", help="Print the final summary as JSON.")]
    = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Train a controller for SPEC: primal-dual (default) or the paper's Algorithm 2."""
    with handle_errors():
        from stlsynth.controller import parse_hidden
        from stlsynth.spec import load_spec
        from stlsynth.train import train as run

        spec = load_spec(spec_path)
        opts = dict(rho=rho, tau=tau, iters=iters, batch=batch, fresh_batch=fresh_batch, lr=lr,
                    lr_stl=lr_stl, betas=_pair(betas, "betas"),
                    betas_stl=_pair(betas_stl, "betas-stl"), bias_correction=bias_correction,
                    reset_every=reset_every, grad_perf=grad_perf, grad_stl=grad_stl,
                    decide=decide, quantile=quantile, keep_best=keep_best,
                    decide_samples=decide_samples, restarts=restarts, revert_margin=revert_margin,
                    restart_iters=restart_iters, val_every=val_every, val_samples=val_samples,
                    hidden=parse_hidden(hidden) if hidden else None, activation=activation,
                    time_scale=time_scale, init_scale=init_scale, cbf_every_step=cbf_every_step,
                    weights=weights, method=method, multiplier=multiplier, dual_lr=dual_lr,
                    multiplier_max=multiplier_max, seed=seed,
                    device=device, compile=compile_, dtype=dtype,
                    validation_samples=validation_samples)
        opts = {k: v for k, v in opts.items() if v is not None}
        if out is None:
            tag = f"_rho{opts.get('rho', 0.3):g}" if resume is None else "_resumed"
            out = Path(f"{spec_path.stem}{tag}.pt")
        if checkpoint is None and checkpoint_every:
            checkpoint = out.with_name(out.stem + ".ckpt.pt")
        if plot is not None and plot.exists() and not plot.is_dir():
            raise UsageError(f'--plot needs a folder; "{plot}" is a file.')
        result = _run_with_progress(run, spec, opts, preset=preset, out=out, log=log,
                                    log_every=log_every, checkpoint=checkpoint,
                                    checkpoint_every=checkpoint_every, resume=resume,
                                    quiet=quiet or json_out)
        summary = {"out": str(result.out), "iterations": result.iterations,
                   "best_iteration": result.best_iteration, "interrupted": result.interrupted,
                   "branches": result.branches, "runtime_s": result.runtime_s,
                   "metrics": result.metrics, "options": result.options}
        if plot is not None:
            from stlsynth.plots.training import plot_training, read_log

            header, records = ({}, result.history)
            if log is not None and log.suffix.lower() == ".jsonl":
                header, records = read_log(log)
            summary["plots"] = [str(p) for p in plot_training(records, plot, header)]
        if json_out:
            emit_json(summary)
            return
        _print_summary(summary)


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
        task = bar.add_task("train", total=None, rate="-", info="compiling...")
        last = {"t": None, "it": 0}

        def progress(d: dict) -> None:
            import time

            now = time.perf_counter()
            rate = "-"
            if last["t"] is not None and now > last["t"]:
                rate = f"{(d['iteration'] - last['it']) / (now - last['t']):.0f}"
            last.update(t=now, it=d["iteration"])
            eta = d["eta"][0] if d.get("eta") else float("nan")
            info = (f"perf {d['val_performance']:.2f}  J {d['val_J']:.3f}  "
                    f"rob {d['val_robustness']:.3f}  eta {eta:.2f}  {d['branch']}")
            bar.update(task, total=d["iters"], completed=d["iteration"], rate=rate, info=info)

        return run(spec, progress=progress, **kw, **opts)


def _print_summary(s: dict) -> None:
    from rich.table import Table

    m = s["metrics"]
    t = Table(title="train: final validation", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    t.add_row("model file", s["out"])
    if s["interrupted"]:
        t.add_row("interrupted", "yes (Ctrl-C); the model holds the iterate below")
    t.add_row("iterations", f"{s['iterations']} (returned iterate: {s['best_iteration']})")
    t.add_row("runtime", f"{s['runtime_s']:.1f} s ({m.get('compile', 'eager')})")
    t.add_row("branches", ", ".join(f"{k} {v}" for k, v in s["branches"].items()))
    if m:
        t.add_row("validation samples", f"{m['samples']} (seed {m['seed']})")
        t.add_row("E\\[performance]", f"{m['E_performance']:.4f}")
        t.add_row("E\\[J] / E\\[robustness]", f"{m['E_J']:.4f} / {m['E_robustness']:.4f}")
        t.add_row("satisfied", f"{m['satisfied']:.2%}")
    for p in s.get("plots", []):
        t.add_row("plot", p)
    console.print(t)
