"""``stlsynth check`` (validate a spec, summarise it) and ``stlsynth eval`` (robustness of
recorded traces). ``check`` never imports torch."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from stlsynth.cli.app import app
from stlsynth.cli.common import (
    DynamicsOpt,
    TrustPluginsOpt,
    console,
    emit_json,
    handle_errors,
    refuse_inapplicable,
)
from stlsynth.errors import printable
from stlsynth.spec.model import WEIGHT_FORMS

_YES, _NO = Text("yes", style="green"), Text("no", style="red")


class _Table(Table):
    """A rich table whose plain-string cells and title are shown as written, never as markup
    (spec text is full of brackets)."""

    def __init__(self, *args, title: str | None = None, caption: str | None = None, **kwargs):
        widest = max(len(title or ""), len(caption or ""))  # neither wraps in a slim table
        kwargs.setdefault("min_width", min(widest + 4, console.width))
        super().__init__(*args, title=None if title is None else escape(printable(title)),
                         caption=None if caption is None else escape(printable(caption)),
                         **kwargs)

    def add_row(self, *cells, **kwargs) -> None:
        super().add_row(*(Text(printable(c)) if isinstance(c, str) else c for c in cells),
                        **kwargs)


SpecArg = Annotated[Path, typer.Argument(help="Spec file (.stl).", show_default=False)]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")]


@app.command()
def check(spec: SpecArg, json: JsonOpt = False) -> None:
    """Parse and validate SPEC; print what it states (all errors at once, exit 2)."""
    with handle_errors():
        from stlsynth.spec import load_spec
        from stlsynth.summary import spec_summary

        summary = spec_summary(load_spec(spec))
        if json:
            emit_json(summary)
            return
        console.print(_check_table(summary))
        console.print(_layout_table(summary))


def _check_table(s: dict) -> Table:
    table = _Table(title=f"{s['file']}: OK", show_header=False, title_justify="left")
    table.add_column(style="bold cyan", no_wrap=True)
    table.add_column(overflow="fold")
    if s["dynamics"] is not None:
        table.add_row("dynamics", s["dynamics"])
        table.add_row("states", ", ".join(s["states"]))
        table.add_row("controls", ", ".join(s["controls"]))
    else:
        table.add_row("signals", ", ".join(s["states"]))
    table.add_row("horizon", f"{s['horizon']} (the formula looks at steps 0..{s['needed_steps']})")
    if "substeps" in s:  # issue 30
        table.add_row("substeps", f"{s['substeps']['count']}: {s['substeps']['path']}")
    for r in s["regions"]:
        text = f"inside {r['inside']} >= 0"
        if r["outside"] is not None:
            text += f"\noutside {r['outside']} >= 0"
        table.add_row(f"region {r['name']}", text)
    for item in s["init"]:
        table.add_row("init", item["short"])
    for p in s["params"]:
        table.add_row("param", f"{p['name']} ~ U[{p['lo']!r}, {p['hi']!r}] per trajectory")
    for name, value in s["fixed_params"].items():
        table.add_row("param", f"{name} = {value!r}")
    for name, value in s["default_params"].items():
        table.add_row("param", f"{name} = {value!r} (plugin default)")
    if s["reward"] is not None:
        r = s["reward"]
        table.add_row("reward", f"sum over steps {r['start']}..{r['end']} of "
                                f"{r['discount']!r}^k * ({r['expr']})")
    elif s["dynamics"] is not None:
        table.add_row("reward", "none (simulate and risk work; stlsynth train needs one)")
    for name, text in s["formulas"].items():  # each named formula once
        table.add_row(f"formula {name}", text)
    table.add_row("spec" if s["formulas"] else "formula", s["formula_named"])
    top = s["robustness_ceiling"]
    table.add_row("robustness", "unbounded above" if top is None else
                  f"at most {top:.4g} on any trajectory (set by {s['ceiling_set_by']}); "
                  "a --rho above it can never be met")
    if (rho := s.get("required_rho")) is not None:
        table.add_row("requirement", f"P(robustness >= {rho:g}) >= beta (require rho; --rho "
                                     "overrides)" + ("; above the ceiling: can never be met"
                                                     if top is not None and rho > top else ""))
    table.add_row("weights", f"{s['weights']}: {WEIGHT_FORMS[s['weights']].formula}")
    table.add_row("CBF parameters", f"{s['n_cbf_params']} ({s['n_beta']} beta weights)")
    return table


def _layout_table(s: dict) -> Table:
    table = _Table(title="smooth CBF parameters", title_justify="left")
    table.add_column("name", style="cyan", no_wrap=True)
    table.add_column("size", justify="right")
    table.add_column("what it weighs", overflow="fold")
    for entry in s["cbf_layout"]:
        table.add_row(entry["name"], str(entry["size"]), entry["description"])
    return table


@app.command("eval")
def eval_(
    spec: SpecArg,
    traces: Annotated[Path, typer.Argument(help="Trajectories: .npy [N, steps, states] or .csv "
                                                "with one column per state (and an optional "
                                                "trace/id column).", show_default=False)],
    json: JsonOpt = False,
    smooth: Annotated[bool, typer.Option("--smooth", help="Also report the smooth CBF value "
                                                          "(default parameters).")] = False,
    model: Annotated[Path | None, typer.Option("--model", help="Take the smooth CBF's "
                                               "parameters from this trained model (implies "
                                               "--smooth).")] = None,
    rows: Annotated[int | None, typer.Option("--rows", min=0, help="Traces shown in the table "
                                              "(default 20; not with --json).")] = None,
    dynamics_opt: DynamicsOpt = None,
    trust_plugins: TrustPluginsOpt = False,
) -> None:
    """Exact robustness of recorded trajectories; satisfied means robustness >= 0."""
    with handle_errors():
        from stlsynth.evaluate import evaluate_traces

        if json:
            refuse_inapplicable({"--rows": rows}, "--json output (it lists every trace)")
        if model is None:
            refuse_inapplicable({"--dynamics": dynamics_opt,
                                 "--trust-plugins": trust_plugins or None},
                                "eval without --model (no model file is loaded)")

        res = evaluate_traces(spec, traces, smooth=smooth, model_path=model,
                              dynamics=dynamics_opt, trust_plugins=trust_plugins)
        if json:
            emit_json(res.to_json())
            return
        console.print(_eval_table(res, 20 if rows is None else rows))
        rob = res.robustness
        console.print(f"satisfied {res.satisfied} of {res.n} "
                      f"({100 * res.satisfied / res.n:.1f}%); robustness min {rob.min():.6g}, "
                      f"mean {rob.mean():.6g}, max {rob.max():.6g}", markup=False)
        if res.smooth is not None:
            console.print(f"smooth CBF ({printable(res.smooth_source)}): mean "
                          f"{res.smooth.mean():.6g}",
                          markup=False)


def _eval_table(res, rows: int) -> Table:
    from stlsynth.semantics import satisfied

    shown = min(rows, res.n)
    title = f"{res.spec.filename}: robustness of {res.n} trace{'s' if res.n != 1 else ''}"
    caption = (f"first {shown} of {res.n} shown; --rows N or --json for more"
               if shown < res.n else None)
    table = _Table(title=title, caption=caption, title_justify="left")
    table.add_column("trace", style="cyan")
    table.add_column("robustness", justify="right")
    if res.smooth is not None:
        table.add_column("smooth", justify="right")
    table.add_column("satisfied", justify="center")
    for i in range(shown):
        r = float(res.robustness[i])
        cells = [res.ids[i], f"{r:.6g}"]
        if res.smooth is not None:
            cells.append(f"{float(res.smooth[i]):.6g}")
        table.add_row(*cells, _YES if satisfied(r) else _NO)
    return table
