"""``stlsynth risk``: VaR/CVaR of a trained model over many seeded scenarios (Table III)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperCommand

from stlsynth.cli.app import app
from stlsynth.cli.common import (
    DynamicsOpt,
    QuietOpt,
    TrustPluginsOpt,
    console,
    emit_json,
    err_console,
    handle_errors,
    output_file,
)


class RayFlagCommand(TyperCommand):
    """A command whose ``--ray`` may come without a value, meaning ``--ray auto``."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:
        args = list(args)
        for i, arg in enumerate(args):
            if arg == "--":
                break
            if arg == "--ray" and (i + 1 == len(args) or args[i + 1].startswith("-")):
                args.insert(i + 1, "auto")
        return super().parse_args(ctx, args)


@app.command(cls=RayFlagCommand)
def risk(
    model: Annotated[Path, typer.Argument(help="A model file written by stlsynth train.")],
    n: Annotated[str, typer.Option("--n", help="Scenarios to simulate, e.g. 1e6.")] = "1e6",
    beta: Annotated[list[float] | None, typer.Option(
        "--beta", help="Level beta in (0, 1); repeat for several. Default: 0.95, 0.98, 0.99, "
        "0.999 (the paper's Table III).")] = None,
    confidence: Annotated[float, typer.Option(
        help="Confidence of the VaR upper bound and the violation interval.")] = 0.95,
    seed: Annotated[int, typer.Option(help="Scenario seed (scenario i depends only on "
                                           "(seed, i)).")] = 0,
    chunk: Annotated[str, typer.Option(help="Scenarios simulated at once (per worker), "
                                       "rounded up to a multiple of 1024 (every batch is "
                                       "padded to one).")]
    = "65536",
    workers: Annotated[int | None, typer.Option(
        help="Processes (default 1; with --ray, the cluster's CPUs); the same result for any "
        "count.")] = None,
    ray: Annotated[str | None, typer.Option(
        "--ray", metavar="[ADDRESS]", help="Run the scenario ranges as Ray tasks: auto (the "
        "default: a running cluster, else a local instance), an address (host:port or "
        "ray://host:10001), or local (a new local instance). Needs the ray extra. Same "
        "result as without.")] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    dtype: Annotated[str, typer.Option(help="float32 or float64 simulation.")] = "float32",
    json_out: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    plot: Annotated[Path | None, typer.Option(help="Write a robustness histogram with the "
                                              "VaR/CVaR lines (.png/.pdf/.svg).",
                                              parser=output_file)] = None,
    dynamics_opt: DynamicsOpt = None,
    trust_plugins: TrustPluginsOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Risk of a trained controller: VaR and CVaR of -robustness, exactly, in bounded memory."""
    with handle_errors():
        from stlsynth.outputs import Output, check_outputs
        from stlsynth.plots.common import SUFFIXES
        from stlsynth.risk import DEFAULT_BETAS, estimate_risk

        check_outputs([Output(plot, "the plot", SUFFIXES)], inputs=(model,))
        if dynamics_opt is not None or trust_plugins:
            from stlsynth.modelfile import load_model

            model = load_model(model, dynamics=dynamics_opt, trust_plugins=trust_plugins)
        with _ProgressBar(enabled=err_console.is_terminal and not quiet) as progress:
            report = estimate_risk(model, n=n, betas=tuple(beta) if beta else DEFAULT_BETAS,
                                   seed=seed, confidence=confidence, chunk=chunk,
                                   workers=workers, device=device, dtype=dtype,
                                   progress=progress, ray=ray)
        out = report.to_dict()
        if plot is not None:
            from stlsynth.plots.risk import plot_risk

            out["plot"] = str(plot_risk(report, plot))
        if json_out:
            emit_json(out)
            return
        _print_report(out)


class _ProgressBar:
    """A rich progress bar on stderr (only on a terminal) fed by ``progress(done, total)``:
    scenarios done, scenarios per second and, for parallel runs (``set_tasks``), tasks."""

    def __init__(self, enabled: bool, label: str = "simulating", unit: str = "scenarios"):
        self.enabled, self.label, self.unit = enabled, label, unit
        self.bar = None
        self.task = None
        self.tasks: int | None = None
        self.tasks_done = 0

    def set_tasks(self, count: int) -> None:
        self.tasks = count

    def __enter__(self):
        if not self.enabled:
            return None
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(TextColumn(self.label), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[rate]}"), TextColumn("{task.fields[tasks]}"),
                            TimeRemainingColumn(), console=err_console, transient=True)
        self.bar.start()
        return self

    def __call__(self, done: int, total: int) -> None:
        if self.task is None:
            self.task = self.bar.add_task("risk", total=total, rate="", tasks="")
        tasks = ""
        if self.tasks is not None:
            self.tasks_done += 1
            tasks = f"tasks {self.tasks_done}/{self.tasks}"
        speed = self.bar.tasks[0].speed
        self.bar.update(self.task, completed=done, tasks=tasks,
                        rate=f"{speed:,.0f} {self.unit}/s" if speed else "")

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()


def _num(x: float | None, digits: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _print_report(r: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    from stlsynth.errors import printable

    conf = r["confidence"]
    t = Table(title=escape(printable(f"risk of {r['model'] or 'model'}: {r['n']:,} scenarios, "
                          f"seed {r['seed']}")))
    for col in ("beta", "VaR", "CVaR", "-VaR", "-CVaR", f"VaR upper ({conf:g})"):
        t.add_column(col, justify="right")
    for lv in r["levels"]:
        upper = (_num(lv["var_upper"]) if lv["var_upper"] is not None
                 else f"n/a (needs N >= {lv['n_needed']:,})")
        t.add_row(f"{lv['beta']:g}", _num(lv["var"]), _num(lv["cvar"]), _num(lv["rob_var"]),
                  _num(lv["rob_cvar"]), upper)
    console.print(t)
    v = r["violation"]
    s = Table(show_header=False, box=None, padding=(0, 2))
    s.add_column(style="bold")
    s.add_column()
    s.add_row("P(robustness < 0)", escape(f"{v['p']:.6g}  [{v['ci_low']:.6g}, "
                                          f"{v['ci_high']:.6g}] ({v['confidence']:g} "
                                          f"Clopper-Pearson; {v['count']:,} of {v['n']:,})"))
    s.add_row("robustness mean / min / max", f"{r['robustness_mean']:.4f} / "
              f"{r['robustness_min']:.4f} / {r['robustness_max']:.4f}")
    s.add_row("spec", escape(f"{r['dynamics']}: {r['formula']}"))
    s.add_row("run", f"{r['seconds']:.2f} s on {r['device']} ({r['dtype']}, chunk "
              f"{r['chunk']:,}, {r['workers']} worker(s), "
              f"{r['scenarios_per_second']:,.0f} scenarios/s)")
    if "plot" in r:
        s.add_row("plot", escape(printable(r["plot"])))
    console.print(s)
    console.print("-VaR and -CVaR are lower bounds on robustness: P(robustness >= -VaR) >= "
                  "beta. The VaR upper bound holds for the true distribution with the stated "
                  "confidence.", style="dim", highlight=False)
