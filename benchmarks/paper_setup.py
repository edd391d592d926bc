"""reproduce_paper.py, stage 0: what to run. The rows (the paper's numbers for each), the
command line, and the paths and options of a row."""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from stlsynth.evaluate import training_options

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


_PAPER_ROWS = {  # Table I / III numbers of each example
    "unicycle_rho0.3": dict(
        paper=dict(tau=1e2, net="[4,5,2,2] tanh", iters=40000, runtime_s=1048,
                   E_performance=35.3430, E_J=0.6108, E_robustness=0.6109),
        paper_risk={0.95: (0.246, 0.132), 0.98: (0.133, 0.036), 0.99: (0.059, -0.027),
                    0.999: (-0.133, -0.191)}),
    "unicycle_rho0.5": dict(
        paper=dict(tau=1e2, net="[4,5,2,2] tanh", iters=40000, runtime_s=1067,
                   E_performance=33.3528, E_J=0.8456, E_robustness=0.8518),
        paper_risk={0.95: (0.540, 0.417), 0.98: (0.421, 0.311), 0.99: (0.336, 0.239),
                    0.999: (0.121, 0.067)}),
    "quadrotor_rho0.1": dict(
        paper=dict(tau=5e4, net="[7,10,3,3] tanh", iters=10000, runtime_s=155,
                   E_performance=24.3024, E_J=0.6729, E_robustness=0.7516),
        paper_risk={0.95: (0.527, 0.455), 0.98: (0.452, 0.395), 0.99: (0.406, 0.360),
                    0.999: (0.305, 0.284)}),
}
# The shipped rows: what the default command makes (``<row>``, method tail) and the paper's
# Algorithm 2 (``<row>_paper``, --method paper), each with the paper's numbers.
ROWS: dict[str, Row] = {r.name: r for r in (
    Row("unicycle_rho0.3", "specs/unicycle.stl", 0.3, "Fig. 3b", "Fig. 1b", "Fig. 5a",
        method="tail", **_PAPER_ROWS["unicycle_rho0.3"]),
    Row("unicycle_rho0.5", "specs/unicycle.stl", 0.5, "Fig. 3c", "Fig. 1a", method="tail",
        **_PAPER_ROWS["unicycle_rho0.5"]),
    Row("quadrotor_rho0.1", "specs/quadrotor.stl", 0.1, "Fig. 4a-d", "Fig. 2", "Fig. 5b",
        method="tail", **_PAPER_ROWS["quadrotor_rho0.1"]),
    Row("unicycle_rho0.3_paper", "specs/unicycle.stl", 0.3, "Fig. 3b", "Fig. 1b", "Fig. 5a",
        **_PAPER_ROWS["unicycle_rho0.3"]),
    Row("unicycle_rho0.5_paper", "specs/unicycle.stl", 0.5, "Fig. 3c", "Fig. 1a",
        **_PAPER_ROWS["unicycle_rho0.5"]),
    Row("quadrotor_rho0.1_paper", "specs/quadrotor.stl", 0.1, "Fig. 4a-d", "Fig. 2", "Fig. 5b",
        **_PAPER_ROWS["quadrotor_rho0.1"]),
    Row("unicycle_rho0.3_lagrangian", "specs/unicycle.stl", 0.3, method="lagrangian",
        base="unicycle_rho0.3_paper", overrides={"multiplier": 1.0}),
    Row("unicycle_rho0.3_lagrangian_w10", "specs/unicycle.stl", 0.3, method="lagrangian",
        base="unicycle_rho0.3_paper", overrides={"multiplier": 10.0}),
    Row("unicycle_rho0.3_lagrangian_w100", "specs/unicycle.stl", 0.3, method="lagrangian",
        base="unicycle_rho0.3_paper", overrides={"multiplier": 100.0}),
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
    """Training options of a row and where they came from, with this run's overrides
    applied: a ``--method paper`` or baseline row keeps the options recorded in its model
    file; a default-command row takes today's library defaults with the row's rho and the
    recorded seed and iterations (so it is what ``stlsynth train SPEC --rho R`` makes now)."""
    from stlsynth.modelfile import load_model
    from stlsynth.spec import load_spec
    from stlsynth.train import make_options

    src_row = ROWS[row.base] if row.base else row
    # this run's model of the row, else the shipped one (--quick and --out keep the options
    # of the shipped models and reduce only the budget)
    recorded = next((p for p in (model_path(src_row, s), ROOT / "models" / f"{src_row.name}.pt")
                     if p.is_file()), model_path(src_row, s))
    default_row = row.base is None and row.method != "paper"
    if recorded.is_file() and not default_row:
        opts = training_options(load_model(recorded).options)
        source = f"recorded in {rel(recorded)}"
    elif recorded.is_file():
        # a default-command row: today's library defaults, the recorded seed and budget
        old = training_options(load_model(recorded).options)
        opts = asdict(make_options(load_spec(ROOT / row.spec), rho=src_row.rho))
        opts.update(seed=old["seed"], iters=old["iters"])
        source = f"library defaults (seed and iterations recorded in {rel(recorded)})"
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


