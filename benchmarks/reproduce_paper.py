"""Reproduce the paper's results end to end: Table I, Table III and the figures.

    python benchmarks/reproduce_paper.py                 # retrain all rows, then tables/figures
    python benchmarks/reproduce_paper.py --skip-train    # use the models in models/ as they are
    python benchmarks/reproduce_paper.py --quick         # reduced budget, writes docs/quick/
    python benchmarks/reproduce_paper.py --only quadrotor_rho0.1 --skip-train

Rows: the three of the paper's Table I trained by the default command (``unicycle_rho0.3``,
``unicycle_rho0.5``, ``quadrotor_rho0.1``: ``stlsynth train SPEC --rho R``, method tail), the
same three with the paper's Algorithm 2 (``<row>_paper``, ``--method paper``), models
``models/<row>.pt``, and the Lagrangian baseline of eq. (9) on the unicycle with multipliers
1, 10 and 100 (``unicycle_rho0.3_lagrangian``, ``..._w10``, ``..._w100``: same options, seed
and budget as ``unicycle_rho0.3_paper`` but ``method="lagrangian"``; models
``<out>/baselines/<row>.pt``).

For every row: train (:func:`stlsynth.train.train`) with the options and seed recorded in the
existing model file (the library defaults with the row's rho when there is none), validate on
``--n-val`` fresh seeded samples (:func:`stlsynth.validate_model`, Table I columns), estimate
the risk on ``--n-risk`` scenarios (:func:`stlsynth.risk.estimate_risk`, Table III), and draw
the figures (closed-loop trajectories after training and, for each dynamics, with the
untrained initial controller of the run; the training curves and beta weights from the
training log; the risk histogram). Writes ``<out>/results.md`` (paper vs stlsynth),
``<out>/results.json`` (the same numbers, machine-readable, read by
``tests/test_shipped_models.py``), ``<out>/figures/*.png`` and ``<out>/logs/<row>.jsonl``.

``--quick`` reduces the budget (iterations, samples) and writes models, logs, tables and
figures under ``docs/quick/`` (or ``--out``), so it never touches ``models/`` or the real
results. Progress goes to stderr; errors end with a one-paragraph message and exit status 2.

The script is split by stage: ``paper_setup.py`` (the rows, the command line, a row's paths
and options), this file (train, validate, risk and figures per row; the driver) and
``paper_report.py`` (the tables and ``results.md``).
"""
from __future__ import annotations

import datetime as dt
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the stage modules beside it

from paper_report import command_line, write_markdown  # noqa: E402
from paper_setup import (  # noqa: E402
    ROOT,
    ROWS,
    UNTRAINED_FIGURE,
    Row,
    Settings,
    log_candidates,
    machine,
    model_path,
    parse_args,
    rel,
    row_options,
    select_rows,
    sha256,
)

from stlsynth.evaluate import training_options, validate_model  # noqa: E402

# ------------------------------------------------------------------------------- stages

class Reporter:
    """Progress lines and bars on stderr (rich)."""

    def __init__(self) -> None:
        from rich.console import Console

        self.console = Console(stderr=True, soft_wrap=True)

    def info(self, text: str) -> None:
        """One line of rich markup (values are escaped by the caller)."""
        self.console.print(text, highlight=False)

    def train_progress(self, name: str):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        bar = Progress(TextColumn(f"[bold]train {name}"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn(), TimeRemainingColumn(),
                       TextColumn("{task.fields[info]}"), console=self.console)
        task = bar.add_task(name, total=None, info="compiling / first iterations...")

        def update(d: dict) -> None:
            bar.update(task, total=d["iters"], completed=d["iteration"],
                       info=f"perf {d['val_performance']:.2f}  J {d['val_J']:.3f}  "
                            f"rob {d['val_robustness']:.3f}  {d['branch']}")

        return bar, update

    def risk_progress(self, name: str):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        bar = Progress(TextColumn(f"[bold]risk {name}"), BarColumn(), MofNCompleteColumn(),
                       console=self.console, transient=True)
        task = bar.add_task(name, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, total=total, completed=done)

        return bar, update


def train_row(row: Row, s: Settings, rep: Reporter) -> dict:
    """Train one row into its model file and log; returns what the tables need of it."""
    from stlsynth.spec import load_spec
    from stlsynth.train import train

    opts, source = row_options(row, s)
    spec = load_spec(ROOT / row.spec)
    out = model_path(row, s)
    out.parent.mkdir(parents=True, exist_ok=True)
    (s.out / "logs").mkdir(parents=True, exist_ok=True)
    log = s.out / "logs" / f"{row.name}.jsonl"
    rep.info(f"[bold]{row.name}[/]: training {opts['iters']} iterations, seed {opts['seed']} "
             f"(options {source}) -> {rel(out)}")
    bar, update = rep.train_progress(row.name)
    with bar:
        res = train(spec, out=out, log=log, log_every=s.log_every, progress=update,
                    progress_every=max(1, min(s.log_every, 500)), **opts)
    return {"options_source": source, "trained_here": True, "log": rel(log),
            "train_runtime_s": res.runtime_s}


def load_row_model(row: Row, s: Settings):
    from stlsynth.modelfile import load_model

    missing_model_check(row, s)
    return load_model(model_path(row, s))


def missing_model_check(row: Row, s: Settings) -> None:
    """:class:`UsageError` naming the fix when a row's model file does not exist."""
    from stlsynth.errors import UsageError

    path = model_path(row, s)
    if not path.is_file():
        how = (f"--only {row.name} without --skip-train" if row.shipped or not s.skip_train
               else f"--only {row.name} (without --skip-train) to train the baseline")
        raise UsageError(f'Model file "{rel(path)}" of row {row.name} does not exist, so '
                         f"--skip-train has nothing to evaluate. Run {how}, or point --models "
                         "at the folder that holds it.")


def initial_model(row: Row, model):
    """The run's untrained starting point (same seed and options as the training): a
    :class:`TrainedModel` holding the freshly initialised controller of
    :class:`stlsynth.train.Problem`."""
    from stlsynth.modelfile import TrainedModel
    from stlsynth.train import Problem, make_options

    opts = training_options(model.options)
    opts.update(compile=False, device="cpu")
    prob = Problem(model.spec, make_options(model.spec, **opts))
    return TrainedModel(spec=model.spec, dynamics=prob.dynamics, controller=prob.controller,
                        cbf=prob.cbf, options=model.options, seed=model.seed)


def read_matching_log(row: Row, s: Settings, model) -> tuple[Path | None, dict, list, str]:
    """The training log of this model, or None with the reason: its header must record the
    model's options (seed included) and iteration count, and its record of the model's iterate
    the model's CBF parameters."""
    from stlsynth.errors import StlsynthError
    from stlsynth.plots.training import read_log

    tried = []
    given = s.logs.get(row.name)
    for cand in ([given] if given else []) + log_candidates(row, s):
        if not cand.is_file():
            continue
        try:
            header, records = read_log(cand)
        except StlsynthError as exc:
            tried.append(f"{rel(cand)}: {exc.message}")
            continue
        logged = training_options(header.get("options", {}))
        mine = training_options(model.options)
        keys = [k for k in mine if k not in ("validation_samples", "compile", "device")]
        differ = [k for k in keys if logged.get(k) != mine[k]]
        if records[-1]["iteration"] != model.extra.get("iterations", records[-1]["iteration"]):
            differ.append("iterations")
        if not differ:
            differ = _params_differ(model, records)
        if not differ:
            if given is not None and cand == given:  # keep it with the results
                dest = s.out / "logs" / f"{row.name}.jsonl"
                dest.parent.mkdir(parents=True, exist_ok=True)
                if given.resolve() != dest.resolve():
                    shutil.copyfile(given, dest)
                cand = dest
            return cand, header, records, ""
        if cand == given:
            from stlsynth.errors import UsageError

            raise UsageError(f'--log {row.name}: "{given}" is the log of another run than '
                             f"{rel(model_path(row, s))} (different {', '.join(differ[:4])}). "
                             "Give the log written by the run that made this model.")
        tried.append(f"{rel(cand)} belongs to another run (different {', '.join(differ[:4])})")
    reason = "; ".join(tried) or ("no training log found (looked for " + ", ".join(
        rel(p) for p in log_candidates(row, s)) + ")")
    return None, {}, [], reason


def _params_differ(model, records: list[dict]) -> list[str]:
    """``[]`` if the log's record at the model's iteration (the returned iterate) holds the
    model's CBF parameters (float32 precision), else what differs."""
    import numpy as np

    it = model.extra.get("best_iteration", records[-1]["iteration"])
    rec = next((r for r in records if r["iteration"] == it), None)
    if rec is None or "params" not in rec:
        return [f"no record of iteration {it}, the model's iterate"]
    mine = {k: v.detach().cpu().double().numpy() for k, v in model.cbf.named_parameters()}
    bad = [k for k, v in rec["params"].items()
           if k not in mine or not np.allclose(mine[k], np.asarray(v, dtype=np.float64),
                                                rtol=1e-6, atol=1e-7)]
    return [f"CBF parameters ({', '.join(bad[:3])}) at iteration {it}"] if bad else []


def figures_for_row(row: Row, s: Settings, model, report, rep: Reporter) -> dict:
    """Trajectory, training-curve, beta and risk figures of one row: ``{kind: path}`` plus
    ``{kind}_missing`` reasons."""
    from stlsynth.plots.risk import plot_risk
    from stlsynth.plots.training import plot_betas, plot_tradeoff
    from stlsynth.plots.trajectories import plot_trajectories
    from stlsynth.simulate import simulate

    figdir = s.out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    figs: dict[str, str] = {}
    sim = simulate(model, n=s.n_traj, seed=s.traj_seed)
    label = f"{row.name}, trained" + (f" (cf. paper {row.figure})" if row.figure else "")
    p = plot_trajectories(sim, figdir / f"{row.name}_trajectories.png",
                          title=f"{label}\n{_sim_summary(sim)}")
    figs["trajectories"] = rel(p)
    log, header, records, reason = read_matching_log(row, s, model)
    if log is None:
        figs["tradeoff_missing"] = figs["betas_missing"] = reason
        rep.info(f"  [yellow]no training curves for {row.name}[/]: {reason}")
    else:
        figs["log"] = rel(log)
        p = plot_tradeoff(records, figdir / f"{row.name}_tradeoff.png", title=(
            f"{row.name}: performance vs robustness"
            + (f" (cf. paper {row.tradeoff_figure})" if row.tradeoff_figure else "")))
        figs["tradeoff"] = rel(p)
        if any(not k.startswith("lam") for k in records[0].get("params", {})):
            p = plot_betas(records, figdir / f"{row.name}_betas.png", header, title=(
                f"{row.name}: disjunction weights over training"
                + (f" (cf. paper {row.betas_figure})" if row.betas_figure else "")))
            figs["betas"] = rel(p)
    figs["risk"] = rel(plot_risk(report, figdir / f"{row.name}_risk.png"))
    return figs


def distribution_figure(entries: list[dict], s: Settings) -> str:
    """The paper's Fig. 6: distributions of performance and robustness of the given rows on
    their validation scenarios (``--n-val``, the validation seed)."""
    import numpy as np

    from stlsynth.plots.common import REGION_COLORS, new_figure, save_figure
    from stlsynth.simulate import simulate

    sims = []
    for e in entries:
        seed = int(e["options"].get("validation_seed", 2_147_483_647))
        sims.append((e, simulate(ROOT / e["model"], n=s.n_val, seed=seed)))
    fig = new_figure(11, 4.2)
    for col, (what, label) in enumerate((("performance", "performance (reward over steps "
                                                          "1..20)"),
                                         ("robustness", "robustness"))):
        ax = fig.add_subplot(1, 2, col + 1)
        values = [getattr(sim, what) for _, sim in sims]
        edges = np.histogram_bin_edges(np.concatenate(values), bins=60)
        for i, ((e, _), v) in enumerate(zip(sims, values, strict=True)):
            ax.hist(v, bins=edges, density=True, histtype="stepfilled", alpha=0.35,
                    color=REGION_COLORS[i], label=f"rho = {e['rho']:g} (mean {v.mean():.3f})")
            ax.axvline(float(v.mean()), color=REGION_COLORS[i], linewidth=1.2)
        if what == "robustness":
            ax.axvline(0.0, color="black", linewidth=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("density")
        ax.legend(fontsize="small")
    fig.suptitle(f"unicycle: distributions over {s.n_val:,} validation scenarios "
                 "(cf. paper Fig. 6)")
    return rel(save_figure(fig, s.out / "figures" / "unicycle_distributions.png"))


def untrained_figure(row: Row, s: Settings, model) -> str:
    from stlsynth.plots.trajectories import plot_trajectories
    from stlsynth.simulate import simulate

    dyn = model.spec.dynamics
    sim = simulate(initial_model(row, model), n=s.n_traj, seed=s.traj_seed)
    fig = UNTRAINED_FIGURE.get(dyn, "")
    path = s.out / "figures" / f"{dyn}_untrained_trajectories.png"
    plot_trajectories(sim, path, title=(
        f"{dyn}, untrained controller (initialisation of {row.name}, seed {model.seed})"
        + (f", cf. paper {fig}" if fig else "") + f"\n{_sim_summary(sim)}"))
    return rel(path)


def _sim_summary(sim) -> str:
    s = sim.summary
    return (f"{s['n']} trajectories: {s['satisfied_fraction']:.1%} satisfy, robustness mean "
            f"{s['robustness_mean']:.3f}, min {s['robustness_min']:.3f}")


def run_row(row: Row, s: Settings, rep: Reporter, untrained_done: set) -> dict:
    from stlsynth.risk import estimate_risk
    from stlsynth.spec import format_formula

    entry: dict[str, Any] = {"name": row.name, "spec": row.spec, "rho": row.rho,
                             "method": row.method, "baseline_of": row.base,
                             "paper": row.paper or None,
                             "paper_risk": ({str(b): {"rob_var": v, "rob_cvar": c}
                                             for b, (v, c) in row.paper_risk.items()}
                                            or None)}
    if s.skip_train:
        entry.update(trained_here=False, options_source="used as is (--skip-train)")
    else:
        entry.update(train_row(row, s, rep))
    model = load_row_model(row, s)
    path = model_path(row, s)
    entry.update(model=rel(path), sha256=sha256(path), dynamics=model.spec.dynamics,
                 formula=format_formula(model.spec.formula), seed=model.seed,
                 options=model.options, hidden=list(model.controller.hidden),
                 activation=model.controller.activation,
                 recorded_metrics=model.metrics, extra={k: v for k, v in model.extra.items()
                                                        if k != "train_state"})
    val_seed = int(model.options.get("validation_seed", 2_147_483_647))
    rep.info(f"[bold]{row.name}[/]: validating on {s.n_val:,} samples (seed {val_seed})")
    entry["validation"] = validate_model(model, s.n_val, val_seed)
    rep.info(f"[bold]{row.name}[/]: risk on {s.n_risk:,} scenarios (seed {s.risk_seed})")
    bar, update = rep.risk_progress(row.name)
    with bar:
        report = estimate_risk(path, n=s.n_risk, betas=s.betas, seed=s.risk_seed,
                               workers=s.workers, progress=update)
    risk = report.to_dict()
    risk.pop("histogram")
    entry["risk"] = risk
    rep.info(f"[bold]{row.name}[/]: figures")
    entry["figures"] = figures_for_row(row, s, model, report, rep)
    dyn = model.spec.dynamics
    if row.shipped and dyn not in untrained_done:
        entry["figures"]["untrained"] = untrained_figure(row, s, model)
        untrained_done.add(dyn)
    v, r = entry["validation"], entry["risk"]
    rep.info(f"  E\\[perf] {v['E_performance']:.3f}  E\\[J] {v['E_J']:.4f}  E\\[rob] "
             f"{v['E_robustness']:.4f}  satisfied {v['satisfied']:.2%}  -VaR "
             + " ".join(f"{lv['beta']:g}:{lv['rob_var']:.3f}" for lv in r["levels"]))
    return entry


# ------------------------------------------------------------------------------- main

def run(s: Settings) -> dict:
    """Everything the script does; returns the results.json content."""
    from stlsynth.errors import UsageError

    rows = select_rows(s.only)
    for name, path in s.logs.items():
        select_rows((name,))
        if name not in {r.name for r in rows}:
            raise UsageError(f"--log {name}=... names a row this run does not include.")
        if not path.is_file():
            raise UsageError(f'--log {name}: "{path}" does not exist.')
    if s.skip_train:
        for row in rows:
            missing_model_check(row, s)
    rep = Reporter()
    s.out.mkdir(parents=True, exist_ok=True)
    ignore = s.out / ".gitignore"
    if s.quick and s.out.resolve() == (ROOT / "docs" / "quick").resolve() and not ignore.exists():
        ignore.write_text("# quick runs of benchmarks/reproduce_paper.py: not results\n*\n")
    mach = machine()
    started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    rep.info(f"reproduce_paper: {len(rows)} row(s) -> {rel(s.out)} "
             f"({'quick, ' if s.quick else ''}{'skip-train' if s.skip_train else 'train'}); "
             f"{mach['nproc']} cores, {mach['cpu']}")
    entries: list[dict] = []
    untrained: set[str] = set()
    for row in rows:
        t_row = time.perf_counter()
        entry = run_row(row, s, rep, untrained)
        entry["made_by"] = {"command": command_line(s), "generated": started,
                            "seconds": time.perf_counter() - t_row}
        entries.append(entry)
    names = [e["name"] for e in entries]
    if "unicycle_rho0.3" in names and "unicycle_rho0.5" in names:
        comparison = distribution_figure([e for e in entries if e["name"] in
                                          ("unicycle_rho0.3", "unicycle_rho0.5")], s)
        for e in entries:
            if e["name"] in ("unicycle_rho0.3", "unicycle_rho0.5"):
                e["figures"]["distributions"] = comparison
    seconds = time.perf_counter() - t0
    results = {"format": "stlsynth-results", "version": 1, "generated": started,
               "seconds": seconds, "quick": s.quick, "machine": mach,
               "command": command_line(s),
               "settings": {"n_val": s.n_val, "n_risk": s.n_risk, "betas": list(s.betas),
                            "risk_seed": s.risk_seed, "traj_seed": s.traj_seed,
                            "n_traj": s.n_traj, "workers": s.workers},
               "rows": {e["name"]: e for e in entries}}
    previous = s.out / "results.json"
    if s.only and previous.is_file():  # keep the rows this run did not redo
        try:
            old = json.loads(previous.read_text(encoding="utf-8"))
            kept = {k: v for k, v in old.get("rows", {}).items() if k not in results["rows"]
                    and _same_settings(old.get("settings", {}), results["settings"])}
            results["rows"] = {k: ({**kept, **results["rows"]}).get(k) for k in ROWS
                               if k in kept or k in results["rows"]}
        except (OSError, json.JSONDecodeError):
            pass
    (s.out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n",
                                        encoding="utf-8")
    md = write_markdown(s, mach, list(results["rows"].values()), started, seconds)
    rep.info(f"wrote {rel(md)}, {rel(s.out / 'results.json')} and "
             f"{rel(s.out / 'figures')}/ in {seconds:.0f} s")
    return results


def _same_settings(a: dict, b: dict) -> bool:
    return all(a.get(k) == b.get(k) for k in ("n_val", "n_risk", "betas", "risk_seed"))


def main(argv: list[str] | None = None) -> int:
    from stlsynth.errors import StlsynthError

    try:
        run(parse_args(argv))
    except StlsynthError as exc:
        from rich.console import Console
        from rich.text import Text

        message = Text("error: ", style="bold red") + Text(exc.render())
        Console(stderr=True, soft_wrap=True).print(message)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
