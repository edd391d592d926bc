"""``stlsynth sweep``: train over a rho (and beta) grid and seeds, judge every model's risk,
and draw the trade-off front (docs/scale.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from stlsynth.cli.app import app
from stlsynth.cli.cmd_risk import RayFlagCommand, _ProgressBar
from stlsynth.cli.common import QuietOpt, console, emit_json, err_console, handle_errors


@app.command(cls=RayFlagCommand)
def sweep(
    spec_path: Annotated[Path, typer.Argument(metavar="SPEC", help="The spec file (.stl).")],
    out: Annotated[Path, typer.Option(help="Sweep folder: models, sweep.json, sweep.csv, "
                                           "sweep.png; rerun to resume.")],
    rho: Annotated[str, typer.Option(help="Margins to sweep, e.g. 0.1,0.2,0.3,0.5.")]
    = "0.1,0.2,0.3,0.5",
    seed: Annotated[str, typer.Option(help="Training seeds: a range 0-2 or a list 0,3.")]
    = "0-2",
    beta: Annotated[str | None, typer.Option(help="Training risk levels to sweep, e.g. "
                                                  "0.9,0.95 (the trainer's --beta; default: "
                                                  "its default).")] = None,
    iters: Annotated[int | None, typer.Option(help="Training iterations per run "
                                                   "(default: the preset's).")] = None,
    preset: Annotated[str | None, typer.Option(help="Training preset, default or "
                                                     "paper (default: default).")]
    = None,
    option: Annotated[list[str] | None, typer.Option(
        "--option", help="Any other training option as NAME=VALUE (repeat), e.g. "
        "--option batch=100 --option compile=false.")] = None,
    jobs: Annotated[int | None, typer.Option(help="Parallel local runs, one torch thread "
                                                  "each (default: the CPUs).")] = None,
    ray: Annotated[str | None, typer.Option(
        "--ray", metavar="[ADDRESS]", help="Run every training as a Ray task: auto (the "
        "default), an address, or local. Needs the ray extra.")] = None,
    risk_n: Annotated[str, typer.Option(help="Risk scenarios per model.")] = "1e6",
    var_beta: Annotated[float, typer.Option(help="The -VaR level of the table and picture.")]
    = 0.95,
    risk_seed: Annotated[int, typer.Option(help="Scenario seed of the risk runs.")] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="Print sweep.json's content.")]
    = False,
    quiet: QuietOpt = False,
) -> None:
    """Train every (rho, seed[, beta]), run risk on each model, and draw the trade-off."""
    with handle_errors(own=_OWN):
        from stlsynth.sweep import check_train_options, run_sweep

        opts = check_train_options(option or [])
        if iters is not None:
            opts["iters"] = iters
        with _ProgressBar(err_console.is_terminal and not quiet, "sweep runs", "runs") as bar:
            result = run_sweep(spec_path, rho, seed, out, beta=beta, preset=preset,
                               train_options=opts, jobs=jobs, ray=ray, risk_n=risk_n,
                               var_beta=var_beta, risk_seed=risk_seed,
                               progress=None if bar is None else
                               (lambda done, total, row: bar(done, total)))
        if json_out:
            import json

            emit_json(json.loads(Path(result.files["json"]).read_text()))
            return
        _print(result)


#: The sweep's own option names; any other training option is passed as --option NAME=VALUE.
_OWN = frozenset({"out", "rho", "seed", "beta", "iters", "preset", "jobs", "ray", "risk_n",
                  "var_beta", "risk_seed", "quiet"})


def _print(result) -> None:
    from rich.markup import escape
    from rich.table import Table

    rows = result.rows
    front = {r["run"] for r in result.front()}
    vb = rows[0]["var_beta"] if rows else 0.95
    t = Table(title=escape(f"sweep: {len(rows)} runs in {result.out}"))
    cols = ["run", "rho", "seed"] + (["beta"] if any(r["beta"] is not None for r in rows)
                                     else [])
    cols += ["E[perf]", "E[rob]", "satisfied", f"-VaR {vb:g}", f"-CVaR {vb:g}", "train s",
             "front"]
    for c in cols:
        t.add_column(escape(c), justify="left" if c == "run" else "right")
    for r in rows:
        cells = [escape(r["run"]), f"{r['rho']:g}", str(r["seed"])]
        if "beta" in cols:
            cells.append("" if r["beta"] is None else f"{r['beta']:g}")
        cells += [f"{r['E_performance']:.4f}", f"{r['E_robustness']:.4f}",
                  f"{r['satisfied']:.4f}", f"{r['rob_var']:.4f}", f"{r['rob_cvar']:.4f}",
                  f"{r['train_seconds']:.1f}", "*" if r["run"] in front else ""]
        t.add_row(*cells)
    console.print(t)
    if result.kept:
        console.print(f"kept {len(result.kept)} finished run(s) from an earlier sweep",
                      style="dim")
    for kind, path in result.files.items():
        console.print(f"{kind}: {escape(path)}", highlight=False)
