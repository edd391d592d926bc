"""Reproduce the paper's results end to end: Table I, Table III and the figures.

    python benchmarks/reproduce_paper.py                 # retrain all rows, then tables/figures
    python benchmarks/reproduce_paper.py --skip-train    # use the models in models/ as they are
    python benchmarks/reproduce_paper.py --quick         # reduced budget, writes docs/quick/
    python benchmarks/reproduce_paper.py --only quadrotor_rho0.1 --skip-train

Rows: the three of the paper's Table I (``unicycle_rho0.3``, ``unicycle_rho0.5``,
``quadrotor_rho0.1``, models ``models/<row>.pt``) and the Lagrangian baseline of eq. (9) on the
unicycle with multipliers 1, 10 and 100 (``unicycle_rho0.3_lagrangian``, ``..._w10``,
``..._w100``: same options, seed and budget as ``unicycle_rho0.3`` but
``method="lagrangian"``; models ``<out>/baselines/<row>.pt``).

For every row: train (:func:`stlsynth.train.train`) with the options and seed recorded in the
existing model file (the library defaults with the row's rho when there is none), validate on
``--n-val`` fresh seeded samples (:func:`stlsynth.train.validate`, Table I columns), estimate
the risk on ``--n-risk`` scenarios (:func:`stlsynth.risk.estimate_risk`, Table III), and draw
the figures (closed-loop trajectories after training and, for each dynamics, with the
untrained initial controller of the run; the training curves and beta weights from the
training log; the risk histogram). Writes ``<out>/results.md`` (paper vs stlsynth),
``<out>/results.json`` (the same numbers, machine-readable, read by
``tests/test_shipped_models.py``), ``<out>/figures/*.png`` and ``<out>/logs/<row>.jsonl``.

``--quick`` reduces the budget (iterations, samples) and writes models, logs, tables and
figures under ``docs/quick/`` (or ``--out``), so it never touches ``models/`` or the real
results. Progress goes to stderr; errors end with a one-paragraph message and exit status 2.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import platform
import shlex
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from stlsynth.evaluate import training_options, validate_model

ROOT = Path(__file__).resolve().parent.parent
BETAS = (0.95, 0.98, 0.99, 0.999)


@dataclass(frozen=True)
class Row:
    """One row of the comparison and the paper's numbers for it (its Tables I and III)."""

    name: str
    spec: str
    rho: float
    figure: str = ""            # the paper's trajectory figure for this row
    tradeoff_figure: str = ""   # the paper's training-curve figure
    betas_figure: str = ""      # the paper's beta-evolution figure
    method: str = "paper"
    base: str | None = None     # baseline rows copy this row's options
    overrides: dict = field(default_factory=dict)   # ... and change these
    paper: dict = field(default_factory=dict)       # Table I
    paper_risk: dict = field(default_factory=dict)  # Table III: beta -> (-VaR, -CVaR)

    @property
    def shipped(self) -> bool:
        return self.base is None


ROWS: dict[str, Row] = {r.name: r for r in (
    Row("unicycle_rho0.3", "specs/unicycle.stl", 0.3, "Fig. 3b", "Fig. 1b", "Fig. 5a",
        paper=dict(tau=1e2, net="[4,5,2,2] tanh", iters=40000, runtime_s=1048,
                   E_performance=35.3430, E_J=0.6108, E_robustness=0.6109),
        paper_risk={0.95: (0.246, 0.132), 0.98: (0.133, 0.036), 0.99: (0.059, -0.027),
                    0.999: (-0.133, -0.191)}),
    Row("unicycle_rho0.5", "specs/unicycle.stl", 0.5, "Fig. 3c", "Fig. 1a",
        paper=dict(tau=1e2, net="[4,5,2,2] tanh", iters=40000, runtime_s=1067,
                   E_performance=33.3528, E_J=0.8456, E_robustness=0.8518),
        paper_risk={0.95: (0.540, 0.417), 0.98: (0.421, 0.311), 0.99: (0.336, 0.239),
                    0.999: (0.121, 0.067)}),
    Row("quadrotor_rho0.1", "specs/quadrotor.stl", 0.1, "Fig. 4a-d", "Fig. 2", "Fig. 5b",
        paper=dict(tau=5e4, net="[7,10,3,3] tanh", iters=10000, runtime_s=155,
                   E_performance=24.3024, E_J=0.6729, E_robustness=0.7516),
        paper_risk={0.95: (0.527, 0.455), 0.98: (0.452, 0.395), 0.99: (0.406, 0.360),
                    0.999: (0.305, 0.284)}),
    Row("unicycle_rho0.3_lagrangian", "specs/unicycle.stl", 0.3, method="lagrangian",
        base="unicycle_rho0.3", overrides={"multiplier": 1.0}),
    Row("unicycle_rho0.3_lagrangian_w10", "specs/unicycle.stl", 0.3, method="lagrangian",
        base="unicycle_rho0.3", overrides={"multiplier": 10.0}),
    Row("unicycle_rho0.3_lagrangian_w100", "specs/unicycle.stl", 0.3, method="lagrangian",
        base="unicycle_rho0.3", overrides={"multiplier": 100.0}),
)}
UNTRAINED_FIGURE = {"unicycle": "Fig. 3a", "quadrotor": "Fig. 4e"}


# ------------------------------------------------------------------------------- settings

@dataclass
class Settings:
    """What one run of the script does (from the command line)."""

    out: Path
    models: Path
    quick: bool
    skip_train: bool
    only: tuple[str, ...]
    seed: int | None
    iters: int | None
    n_val: int
    n_risk: int
    n_traj: int
    betas: tuple[float, ...]
    risk_seed: int
    traj_seed: int
    workers: int
    compile: bool | None
    log_every: int
    argv: list[str]
    logs: dict[str, Path] = field(default_factory=dict)


def parse_args(argv: list[str] | None) -> Settings:
    ap = argparse.ArgumentParser(
        prog="reproduce_paper.py", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="reduced budget (iterations, samples); writes under docs/quick/")
    ap.add_argument("--skip-train", action="store_true",
                    help="use the existing model files as they are (regenerate tables/figures)")
    ap.add_argument("--only", action="append", default=None, metavar="ROW",
                    help=f"run only these rows (repeat or comma-separate): {', '.join(ROWS)}")
    ap.add_argument("--seed", type=int, default=None,
                    help="training seed for every row (default: the one recorded in the model)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default docs/, with --quick docs/quick/)")
    ap.add_argument("--models", type=Path, default=None,
                    help="folder of the Table I models (default models/, with --quick "
                         "<out>/models/)")
    ap.add_argument("--iters", type=int, default=None,
                    help="training iterations (default: recorded; --quick: 1000)")
    ap.add_argument("--n-val", type=float, default=None,
                    help="validation samples (default 1e4; --quick 2000)")
    ap.add_argument("--n-risk", type=float, default=None,
                    help="risk scenarios (default 1e6; --quick 2e4)")
    ap.add_argument("--n-traj", type=int, default=500, help="trajectories per figure")
    ap.add_argument("--beta", type=float, action="append", default=None,
                    help=f"risk level (repeat); default {' '.join(map(str, BETAS))}")
    ap.add_argument("--risk-seed", type=int, default=0, help="scenario seed of the risk runs")
    ap.add_argument("--traj-seed", type=int, default=0, help="scenario seed of the figures")
    ap.add_argument("--workers", type=int, default=1, help="processes of the risk runs")
    ap.add_argument("--compile", dest="compile", action="store_true", default=None,
                    help="train with torch.compile (default: recorded; --quick: off)")
    ap.add_argument("--no-compile", dest="compile", action="store_false")
    ap.add_argument("--log-every", type=int, default=None,
                    help="iterations between training-log records (default 100; --quick 20)")
    ap.add_argument("--log", action="append", default=None, metavar="ROW=PATH",
                    help="the JSONL training log of a row's model (e.g. written by stlsynth "
                         "train --log); copied to <out>/logs/ when its options match the model")
    a = ap.parse_args(argv)
    logs = {}
    for item in a.log or []:
        name, sep, path = item.partition("=")
        if not sep or not path:
            from stlsynth.errors import UsageError

            raise UsageError(f'--log needs ROW=PATH, e.g. --log unicycle_rho0.3=run.jsonl; got '
                             f'"{item}".')
        logs[name.strip()] = Path(path)
    only: list[str] = []
    for item in a.only or []:
        only += [s.strip() for s in item.split(",") if s.strip()]
    out = a.out or ROOT / ("docs/quick" if a.quick else "docs")
    models = a.models or (out / "models" if a.quick else ROOT / "models")
    compile_ = a.compile if a.compile is not None else (False if a.quick else None)
    return Settings(
        out=out, models=models, quick=a.quick, skip_train=a.skip_train,
        only=tuple(only), seed=a.seed, iters=a.iters if a.iters is not None
        else (1000 if a.quick else None),
        n_val=_count(a.n_val, 2000 if a.quick else 10_000, "--n-val"),
        n_risk=_count(a.n_risk, 20_000 if a.quick else 1_000_000, "--n-risk"),
        n_traj=a.n_traj, betas=tuple(a.beta) if a.beta else BETAS, risk_seed=a.risk_seed,
        traj_seed=a.traj_seed, workers=a.workers, compile=compile_,
        log_every=a.log_every or (20 if a.quick else 100),
        argv=list(sys.argv[1:] if argv is None else argv), logs=logs)


def _count(value: float | None, default: int, what: str) -> int:
    from stlsynth.errors import UsageError

    if value is None:
        return default
    if value != int(value) or value < 1:
        raise UsageError(f"{what} must be a positive whole number such as 10000 or 1e4; got "
                         f"{value:g}.")
    return int(value)


def select_rows(only: tuple[str, ...]) -> list[Row]:
    """The rows to run, in table order; :class:`UsageError` for an unknown name."""
    from stlsynth.errors import UsageError, did_you_mean

    for name in only:
        if name not in ROWS:
            raise UsageError(f'Unknown row "{name}".{did_you_mean(name, ROWS)} Choose from: '
                             f"{', '.join(ROWS)}.")
    return [r for r in ROWS.values() if not only or r.name in only]


# ------------------------------------------------------------------------------- helpers

def machine() -> dict:
    """nproc, CPU model, memory and package versions of this machine."""
    import numpy as np
    import torch

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    mem = None
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        pass
    from stlsynth import __version__

    return {"nproc": nproc, "cpu": cpu, "memory_gib": round(mem, 1) if mem else None,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__, "stlsynth": __version__,
            "platform": platform.platform()}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def rel(path: Path) -> str:
    """``path`` relative to the repository root when inside it (for tables and JSON)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def model_path(row: Row, s: Settings) -> Path:
    return (s.models if row.shipped else s.out / "baselines") / f"{row.name}.pt"


def log_candidates(row: Row, s: Settings) -> list[Path]:
    """Where a row's training log may be: this run's logs, else beside the model file."""
    m = model_path(row, s)
    return [s.out / "logs" / f"{row.name}.jsonl", m.with_suffix(".jsonl"),
            m.with_name(m.stem + ".log.jsonl")]


def row_options(row: Row, s: Settings) -> tuple[dict, str]:
    """Training options of a row and where they came from (the recorded model file, or the
    library defaults with the row's rho), with this run's overrides applied."""
    from stlsynth.modelfile import load_model
    from stlsynth.spec import load_spec
    from stlsynth.train import make_options

    src_row = ROWS[row.base] if row.base else row
    # this run's model of the row, else the shipped one (--quick and --out keep the options
    # of the shipped models and reduce only the budget)
    recorded = next((p for p in (model_path(src_row, s), ROOT / "models" / f"{src_row.name}.pt")
                     if p.is_file()), model_path(src_row, s))
    if recorded.is_file():
        opts = training_options(load_model(recorded).options)
        source = f"recorded in {rel(recorded)}"
    else:
        opts = asdict(make_options(load_spec(ROOT / row.spec), rho=src_row.rho))
        source = "library defaults"
    opts["rho"] = src_row.rho
    opts["method"] = row.method
    opts.update(row.overrides)
    if s.seed is not None:
        opts["seed"] = s.seed
    if s.iters is not None:
        opts["iters"] = s.iters
    if s.compile is not None:
        opts["compile"] = s.compile
    opts["validation_samples"] = s.n_val
    return training_options(opts), source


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


# ------------------------------------------------------------------------------- tables

def _f(x: float | None, d: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{d}f}"


def _cmp(mine: float, paper: float, d: int = 4) -> str:
    diff = mine - paper
    return f"meets ({diff:+.{d}f})" if diff >= 0 else f"**behind** ({diff:+.{d}f})"


def _net(entry: dict) -> str:
    from stlsynth.dynamics.registry import make

    dyn = make(entry["dynamics"])
    sizes = [dyn.n_states + 1, *entry["hidden"], dyn.n_controls, dyn.n_controls]
    return f"[{','.join(map(str, sizes))}] {entry['activation']}"


def _runtime(entry: dict) -> float | None:
    m = entry.get("recorded_metrics") or {}
    return m.get("runtime_s")


def _iters(entry: dict) -> int | None:
    m = entry.get("recorded_metrics") or {}
    return m.get("iterations", entry["options"].get("iters"))


def table_one(entries: list[dict]) -> list[str]:
    lines = [
        "| example | rho | source | net | iters | training time | E[perf] | E[J] | "
        "E[robustness] | satisfied | vs paper |",
        "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        v, p = e["validation"], e.get("paper")
        label = e["dynamics"] + (f" (Lagrangian, w = {e['options'].get('multiplier', 1.0):g})"
                                 if e["method"] == "lagrangian" else "")
        if p:
            lines.append(f"| {label} | {e['rho']:g} | paper | {p['net']} | {p['iters']} | "
                         f"{p['runtime_s']} s | {p['E_performance']:.4f} | {p['E_J']:.4f} | "
                         f"{p['E_robustness']:.4f} | not given | |")
        verdict = ""
        if p:
            verdict = (f"perf {_cmp(v['E_performance'], p['E_performance'], 2)}; "
                       f"rob {_cmp(v['E_robustness'], p['E_robustness'])}")
        rt = _runtime(e)
        rt_text = "n/a" if rt is None else f"{rt:.0f} s"
        if rt and p:
            ratio = p["runtime_s"] / rt
            rt_text += f" ({ratio:.1f}x faster)" if ratio >= 1 else f" ({1 / ratio:.1f}x slower)"
        lines.append(f"| {label} | {e['rho']:g} | stlsynth | {_net(e)} | {_iters(e)} | "
                     f"{rt_text} | {v['E_performance']:.4f} | "
                     f"{v['E_J']:.4f} | {v['E_robustness']:.4f} | {v['satisfied']:.2%} | "
                     f"{verdict} |")
    return lines


def table_three(e: dict) -> list[str]:
    lines = [f"**{e['name']}** ({e['risk']['n']:,} scenarios, seed {e['risk']['seed']}, "
             f"{e['risk']['seconds']:.1f} s)", "",
             "| beta | paper -VaR | stlsynth -VaR | paper -CVaR | stlsynth -CVaR | "
             f"-VaR bound ({e['risk']['confidence']:g} conf.) | vs paper (-VaR / -CVaR) |",
             "|---|---|---|---|---|---|---|"]
    paper = e.get("paper_risk") or {}
    for lv in e["risk"]["levels"]:
        pr = paper.get(str(lv["beta"]))
        pv, pc = (pr["rob_var"], pr["rob_cvar"]) if pr else (None, None)
        verdict = (f"{_cmp(lv['rob_var'], pv, 3)} / {_cmp(lv['rob_cvar'], pc, 3)}"
                   if pr else "")
        lines.append(f"| {lv['beta']:g} | {_f(pv, 3)} | {lv['rob_var']:.3f} | {_f(pc, 3)} | "
                     f"{lv['rob_cvar']:.3f} | {_f(lv['rob_var_bound'], 3)} | {verdict} |")
    viol = e["risk"]["violation"]
    lines += ["", f"P(robustness < 0) = {viol['p']:.3g} ({viol['count']:,} of {viol['n']:,}; "
              f"{viol['confidence']:g} Clopper-Pearson [{viol['ci_low']:.3g}, "
              f"{viol['ci_high']:.3g}]); robustness mean {e['risk']['robustness_mean']:.4f}, "
              f"min {e['risk']['robustness_min']:.4f}."]
    return lines


def _compare(base: dict, lag: dict) -> tuple[str, bool]:
    """How a baseline compares with Algorithm 2: a phrase, and whether it matches or beats
    Algorithm 2 on both safety (-VaR at every beta, violation probability) and performance."""
    b_levels = {x["beta"]: x["rob_var"] for x in base["risk"]["levels"]}
    l_levels = {x["beta"]: x["rob_var"] for x in lag["risk"]["levels"]}
    common = [b for b in b_levels if b in l_levels]
    worse = [b for b in common if l_levels[b] < b_levels[b]]
    bp, lp = base["risk"]["violation"]["p"], lag["risk"]["violation"]["p"]
    dperf = lag["validation"]["E_performance"] - base["validation"]["E_performance"]
    if len(worse) == len(common) and lp >= bp:
        safety = "less safe at every beta"
    elif not worse and lp <= bp:
        safety = "at least as safe at every beta"
    else:
        safety = (f"less safe at beta {', '.join(f'{b:g}' for b in worse)}, not at the others"
                  if worse else "as safe by -VaR but with a higher violation probability")
    matches = not worse and lp <= bp and dperf >= 0
    return f"{safety}, E[perf] {dperf:+.2f}", matches


def lagrangian_verdict(base: dict, lags: list[dict]) -> list[str]:
    """What the baselines show, from the numbers: does some fixed multiplier match Algorithm 2
    on safety and performance at once (then the paper's claim fails on this run)?"""
    bv = base["validation"]
    rho = base["rho"]
    qkey = next((k for k in bv if k.startswith("J_q")), None)
    cols = [base] + lags
    head = ["Algorithm 2"] + [f"Lagrangian, w = {e['options'].get('multiplier', 1.0):g}"
                              for e in lags]
    lines = [
        f"Same options, seed and budget ({_iters(base)} iterations) as {base['name']}, but the "
        "fixed-multiplier objective E[perf] + w * E[J] of eq. (9), one Adam optimiser; the "
        "returned iterate is chosen by the same keep-best rule.", "",
        "| | " + " | ".join(head) + " |", "|---" * (len(cols) + 1) + "|"]

    def row(label: str, fn) -> None:
        lines.append(f"| {label} | " + " | ".join(fn(e) for e in cols) + " |")

    row("E[perf]", lambda e: f"{e['validation']['E_performance']:.3f}")
    row(f"E[J] (margin rho = {rho:g})", lambda e: f"{e['validation']['E_J']:.4f}")
    if qkey and all(qkey in e["validation"] for e in cols):
        row(qkey.replace("J_q", "J quantile "), lambda e: f"{e['validation'][qkey]:.4f}")
    row("E[robustness]", lambda e: f"{e['validation']['E_robustness']:.4f}")
    row("satisfied", lambda e: f"{e['validation']['satisfied']:.2%}")
    row(f"P(violation), {base['risk']['n']:,} scenarios",
        lambda e: f"{e['risk']['violation']['p']:.3g}")
    for i, lv in enumerate(base["risk"]["levels"]):
        row(f"-VaR {lv['beta']:g} / -CVaR {lv['beta']:g}",
            lambda e, i=i: f"{e['risk']['levels'][i]['rob_var']:.3f} / "
                           f"{e['risk']['levels'][i]['rob_cvar']:.3f}")
    verdicts = [(e, *_compare(base, e)) for e in lags]
    summary = "; ".join(f"w = {e['options'].get('multiplier', 1.0):g}: {text}"
                        for e, text, _ in verdicts)
    winners = [e for e, _, m in verdicts if m]
    if winners:
        ws = ", ".join(f"{e['options'].get('multiplier', 1.0):g}" for e in winners)
        verdict = (f"**The paper's claim does not hold on this run**: the Lagrangian with "
                   f"w = {ws} is at least as safe at every beta and at least as performant "
                   f"as Algorithm 2 ({summary}).")
    else:
        verdict = ("**The paper's claim holds on this run**: no fixed multiplier tried gives "
                   "a controller at least as safe (-VaR at every beta, violation probability) "
                   f"and at least as performant as Algorithm 2 ({summary}).")
    caveat = ("One seed per row, on stlsynth's trainer (multi-start, keep-best and Adam "
              "shared by both methods), not the authors' code.")
    return lines + ["", verdict + " " + caveat]


def command_line(s: Settings) -> str:
    return " ".join(["python benchmarks/reproduce_paper.py", *map(shlex.quote, s.argv)])


def write_markdown(s: Settings, mach: dict, entries: list[dict], started: str,
                   seconds: float) -> Path:
    by = {e["name"]: e for e in entries}
    cmd = command_line(s)
    L = ["# stlsynth vs the paper: Table I, Table III and the figures", "",
         "Generated by `benchmarks/reproduce_paper.py` (do not edit by hand; rerun it). "
         "Paper: Hashemi et al., *Risk-Awareness in Learning Neural Controllers for Temporal "
         "Logic Objectives*; its numbers are quoted from its Table I and Table III.", ""]
    if s.quick:
        L += ["> **Quick run**: reduced budget (iterations and samples); these numbers are a "
              "smoke test of the pipeline, not the reproduction.", ""]
    earlier = {}
    for e in entries:
        made = e.get("made_by") or {}
        if made and made["command"] != cmd:
            earlier.setdefault((made["command"], made["generated"]), []).append(e["name"])
    L += ["## How this was made", "",
          f"- command: `{cmd}` ({started}, {seconds:.0f} s in all)"]
    L += [f"- rows {', '.join(names)} kept from an earlier run: `{c}` ({when})"
          for (c, when), names in earlier.items()]
    L += [
          f"- machine: {mach['nproc']} cores (`nproc`), {mach['cpu']}, "
          f"{mach['memory_gib']} GiB; {mach['platform']}",
          f"- software: stlsynth {mach['stlsynth']}, torch {mach['torch']} "
          f"({mach['torch_threads']} threads), numpy {mach['numpy']}, "
          f"Python {mach['python']}",
          f"- validation: {s.n_val:,} fresh seeded samples per model (the library's final "
          "validation seed, independent of training); risk: "
          f"{s.n_risk:,} scenarios, seed {s.risk_seed}; figures: {s.n_traj} trajectories, "
          f"seed {s.traj_seed}",
          "- E[perf] is the discounted reward over steps 1..20 (the spec's `over [1, 20]`, as "
          "in the authors' code; the paper's eq. (2) says 0..H). Satisfied: robustness > 0.",
          ""]
    L += ["Each row on its own, with the CLI:", "", "```"]
    for e in entries:
        src = e["model"]
        L.append(train_command(e))
        L.append(f"stlsynth risk {src} --n {s.n_risk} --seed {s.risk_seed}")
        L.append(f"stlsynth simulate {src} --n {s.n_traj} --seed {s.traj_seed} --plot "
                 f"{e['name']}.png")
    L += ["```", ""]
    L += ["## Table I: training and validation", ""] + table_one(entries) + [""]
    if any(not e["trained_here"] for e in entries):
        L += ["Training times of models used as they are (`--skip-train`) are the ones recorded "
              "in the model files.", ""]
    L += ["Training times: wall-clock, stlsynth on the machine above (when other jobs share "
          "its cores they are upper bounds), the paper's on the authors' machine (MATLAB). "
          "Multi-start runs spend their first restarts x restart_iters iterations on several "
          "initialisations and return the best validated iterate (keep-best); see the "
          "options in `results.json`.", ""]
    L += ["## Table III: risk (lower bounds on robustness)", "",
          "-VaR_beta: at least a fraction beta of the scenarios have robustness >= -VaR; "
          "-CVaR: the mean robustness of the worst (1 - beta) fraction. The bound column is "
          "distribution-free: with the stated confidence, the *true* P(robustness >= bound) "
          "is at least beta.", ""]
    for e in entries:
        L += table_three(e) + [""]
    lags = [e for e in entries if e.get("baseline_of") == "unicycle_rho0.3"]
    if lags and "unicycle_rho0.3" in by:
        L += ["## The Lagrangian baseline (eq. 9) against Algorithm 2", ""]
        L += lagrangian_verdict(by["unicycle_rho0.3"], lags)
        L += [""]
    L += ["## Figures", ""]
    out_dir = s.out.resolve()
    for e in entries:
        f = e["figures"]
        for kind, caption in (
                ("untrained", f"{e['dynamics']}, untrained controller "
                 f"({UNTRAINED_FIGURE.get(e['dynamics'], '')})"),
                ("trajectories", f"{e['name']} after training "
                 f"({ROWS[e['name']].figure or 'baseline'})"),
                ("tradeoff", f"{e['name']}: performance vs robustness over training "
                 f"({ROWS[e['name']].tradeoff_figure or 'baseline'}; log axis)"),
                ("betas", f"{e['name']}: disjunction weights over training "
                 f"({ROWS[e['name']].betas_figure or 'not in the paper'})"),
                ("risk", f"{e['name']}: robustness histogram of the risk run with -VaR/-CVaR"),
                ("distributions", "unicycle, rho 0.3 vs 0.5: distributions of performance "
                 "and robustness (Fig. 6)")):
            if kind == "distributions" and e["name"] != "unicycle_rho0.5":
                continue
            restarts = int(e["options"].get("restarts", 1) or 1)
            if kind in ("tradeoff", "betas") and restarts > 1:
                r_it = int(e["options"]["restart_iters"])
                caption += (f". Iterations 1..{restarts * r_it} are {restarts} starts of "
                            f"{r_it} iterations each (multi-start); the best one continues")
            best = (e.get("recorded_metrics") or {}).get("best_iteration")
            if kind == "tradeoff" and best is not None and best != _iters(e):
                caption += (f". The model is the iterate of iteration {best} (keep-best: the "
                            "best validated one that keeps the margin), not the last")
            if kind in f:
                L += [f"**{caption}**", "",
                      f"![{caption}]({os.path.relpath(ROOT / f[kind], out_dir)})", ""]
            elif f"{kind}_missing" in f:
                L += [f"**{caption}**: not drawn: {f[kind + '_missing']}.", ""]
    L += ["## Where stlsynth stands", ""] + standing(entries) + [""]
    path = s.out / "results.md"
    path.write_text("\n".join(L), encoding="utf-8")
    return path


def standing(entries: list[dict]) -> list[str]:
    """One bullet per row: which paper numbers stlsynth meets and where it is behind."""
    out = []
    for e in entries:
        p, v = e.get("paper"), e["validation"]
        if not p:
            continue
        behind = [k for k, mine, ref in (
            ("E[perf]", v["E_performance"], p["E_performance"]),
            ("E[robustness]", v["E_robustness"], p["E_robustness"])) if mine < ref]
        pr = e.get("paper_risk") or {}
        rb = [f"-VaR {lv['beta']:g}" for lv in e["risk"]["levels"]
              if str(lv["beta"]) in pr and lv["rob_var"] < pr[str(lv["beta"])]["rob_var"]]
        rb += [f"-CVaR {lv['beta']:g}" for lv in e["risk"]["levels"]
               if str(lv["beta"]) in pr and lv["rob_cvar"] < pr[str(lv["beta"])]["rob_cvar"]]
        if not behind and not rb:
            out.append(f"- {e['name']}: meets or beats every paper number of Table I and "
                       "Table III.")
        else:
            n_all = 2 + 2 * sum(str(lv["beta"]) in pr for lv in e["risk"]["levels"])
            rest = "; meets the rest." if len(behind + rb) < n_all else " (every number compared)."
            out.append(f"- {e['name']}: **behind the paper** on {', '.join(behind + rb)}{rest}")
    return out


def train_command(e: dict) -> str:
    """The ``stlsynth train`` command line for a row's options (those the CLI exposes and
    that differ from the library defaults)."""
    from stlsynth.train import TrainOptions

    defaults = TrainOptions()
    opts = training_options(e["options"])
    flags = {"fresh_batch": ("--fresh-batch", "--fixed-batch"),
             "bias_correction": ("--bias-correction", "--no-bias-correction"),
             "keep_best": ("--keep-best", "--keep-last"), "compile": ("--compile",
                                                                      "--no-compile")}
    cli = {"rho", "tau", "iters", "batch", "lr", "lr_stl", "betas", "betas_stl", "reset_every",
           "grad_perf", "grad_stl", "decide", "quantile", "hidden", "activation", "weights",
           "method", "multiplier", "seed", "device", "dtype", "validation_samples"}
    parts = ["stlsynth", "train", e["spec"]]
    other = []
    for k in sorted(opts):
        v, d = opts[k], getattr(defaults, k)
        if v == d and k not in ("rho", "seed", "iters"):
            continue
        if k in flags:
            parts.append(flags[k][0] if v else flags[k][1])
        elif k in cli and v is not None:
            text = ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) \
                if isinstance(v, tuple) else (f"{v:g}" if isinstance(v, float) else str(v))
            parts += [f"--{k.replace('_', '-')}", text]
        else:
            other.append(f"{k}={v!r}")
    parts += ["--out", e["model"], "--log", f"{Path(e['model']).stem}.jsonl"]
    line = " ".join(shlex.quote(p) for p in parts)
    return line + (f"   # library-only options: {', '.join(other)}" if other else "")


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
