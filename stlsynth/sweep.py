"""The rho (and beta) trade-off: train one controller per grid point and seed through the
public training API, judge each with :func:`~stlsynth.risk.estimate_risk`, and collect the
front a user picks from.

    >>> res = run_sweep("specs/unicycle.stl", rho=(0.1, 0.3), seed=(0, 1), out="sweep/",
    ...                 train_options={"iters": 2000})
    >>> [(r["rho"], r["seed"], r["E_performance"], r["rob_var"]) for r in res.rows]

``out`` holds ``models/<run>.pt`` (the model files, which record their options),
``runs/<run>.json`` (the row of each finished run), ``sweep.json``, ``sweep.csv`` and
``sweep.png``. A sweep started again with the same arguments keeps every finished run whose
model file records the same training options (and whose row names that file's digest) and
redoes only the others: an interrupted sweep resumes. Runs are trained in parallel processes
(``jobs``, one torch thread each) or as Ray tasks (``ray``).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stlsynth.errors import UsageError, arg

#: The columns of ``sweep.csv`` (and the keys of every row in ``sweep.json``), in order.
CSV_COLUMNS = ("run", "rho", "seed", "beta", "E_performance", "E_robustness", "satisfied",
               "var_beta", "rob_var", "rob_cvar", "violation_p", "violation_ci_high",
               "risk_n", "train_seconds", "risk_seconds", "iterations", "model")


def parse_values(text: Any, what: str) -> tuple[float, ...]:
    """``"0.1,0.2,0.3"`` (or a number, or a sequence) as floats; :class:`UsageError`
    naming keyword ``what`` otherwise."""
    items = text if isinstance(text, list | tuple) else str(text).split(",")
    out = []
    for item in items:
        try:
            x = float(item)
        except (TypeError, ValueError):
            x = math.nan
        if not math.isfinite(x):
            raise UsageError(f"{arg(what)} must be a comma-separated list of numbers such as "
                             f"0.1,0.3; got {text!r}.")
        out.append(x)
    if not out or len(set(out)) != len(out):
        raise UsageError(f"{arg(what)} must list at least one value, each once; got "
                         f"{text!r}.")
    return tuple(out)


def parse_seeds(text: Any) -> tuple[int, ...]:
    """``"0-2"`` (inclusive), ``"0,3,5"`` or an int / sequence of ints as seeds."""
    if isinstance(text, int) and not isinstance(text, bool):
        text = str(text)
    items = text if isinstance(text, list | tuple) else str(text).split(",")
    seeds: list[int] = []
    try:
        for item in items:
            s = str(item).strip()
            if "-" in s:
                a, b = s.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo or hi - lo > 10_000:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(s))
    except ValueError:
        seeds = []
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise UsageError(f"{arg('seed')} must be non-negative whole numbers, each once, as a "
                         f"range such as 0-2 or a list such as 0,3,5; got {text!r}.")
    return tuple(seeds)


def _tag(x: float) -> str:
    """``x`` as short as ``:g`` writes it when that is exact, else in full (``repr``)."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


@dataclass(frozen=True)
class SweepRun:
    """One grid point: ``rho``, ``seed`` and (when swept) the training ``beta``."""

    rho: float
    seed: int
    beta: float | None = None

    @property
    def name(self) -> str:
        """``rho0.3_seed0[_beta0.95]``: distinct for distinct runs (every value written in
        full where ``:g`` would round it, so 0.1 and 0.1000001 get two names)."""
        b = "" if self.beta is None else f"_beta{_tag(self.beta)}"
        return f"rho{_tag(self.rho)}_seed{self.seed}{b}"

    def overrides(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rho": self.rho, "seed": self.seed}
        if self.beta is not None:
            out["beta"] = self.beta
        return out


@dataclass
class SweepResult:
    """What :func:`run_sweep` found: one row per run (``CSV_COLUMNS``), in grid order, and
    which runs were kept from an earlier, interrupted sweep."""

    rows: list[dict]
    kept: list[str]
    out: Path
    files: dict[str, str] = field(default_factory=dict)

    def front(self) -> list[dict]:
        """The best run (highest E[performance]) of each rho, by rho."""
        return best_per_rho(self.rows)


def best_per_rho(rows: Iterable[Mapping]) -> list[dict]:
    """The row with the highest ``E_performance`` for each ``rho``, sorted by rho."""
    best: dict[float, dict] = {}
    for r in rows:
        if r["rho"] not in best or r["E_performance"] > best[r["rho"]]["E_performance"]:
            best[r["rho"]] = dict(r)
    return [best[k] for k in sorted(best)]


def _train_module() -> Any:
    import importlib

    return importlib.import_module("stlsynth.train")  # the module, not the function


def _plain(options: Any) -> dict:
    """Training options as JSON-normalised plain data (tuples as lists)."""
    d = dataclasses.asdict(options) if dataclasses.is_dataclass(options) else dict(options)
    return json.loads(json.dumps(d, default=list))


def resolve_options(spec: Any, run: SweepRun, preset: str | None,
                    train_options: Mapping[str, Any]) -> dict:
    """The full training options of ``run`` as the model file will record them."""
    mod = _train_module()
    return _plain(mod.make_options(spec, preset, **{**train_options, **run.overrides()}))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
    tmp.write_text(text)
    os.replace(tmp, path)


def _finished_row(out: Path, run: SweepRun, options: dict) -> dict | None:
    """The row of ``run`` from an earlier sweep, if its model records ``options`` and its
    row names that model's digest; else None (the run is redone)."""
    model, row = out / "models" / f"{run.name}.pt", out / "runs" / f"{run.name}.json"
    if not (model.is_file() and row.is_file()):
        return None
    from stlsynth.errors import StlsynthError
    from stlsynth.modelfile import load_model

    try:
        recorded = load_model(model).options
        data = json.loads(row.read_text())
    except (StlsynthError, OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("row"), dict) or \
            not set(CSV_COLUMNS) <= data["row"].keys():
        return None  # a damaged or foreign record: the run is redone
    if _plain(recorded) != options or data.get("model_sha256") != _digest(model):
        return None
    return data["row"]


def _one_run(spec_path: str, run: SweepRun, preset: str | None, train_options: dict,
             out: str, risk_n: int, risk_betas: tuple[float, ...], var_beta: float,
             risk_seed: int) -> dict:
    """Train ``run`` and judge it (in a worker process or Ray task, one torch thread)."""
    import time

    import torch

    from stlsynth.risk import estimate_risk
    from stlsynth.spec import load_spec

    torch.set_num_threads(1)
    outdir = Path(out)
    model = outdir / "models" / f"{run.name}.pt"
    partial = outdir / "models" / f".{run.name}.partial.pt"
    spec = load_spec(spec_path)
    t0 = time.perf_counter()
    result = _train_module().train(spec, preset=preset, out=partial,
                                   **{**train_options, **run.overrides()})
    if result.interrupted:
        raise KeyboardInterrupt
    os.replace(partial, model)  # only a finished training gets the run's name
    train_s = time.perf_counter() - t0
    rep = estimate_risk(model, n=risk_n, betas=risk_betas, seed=risk_seed)
    level = next(lv for lv in rep.levels if lv.beta == var_beta)
    m = result.metrics
    row = {"run": run.name, "rho": run.rho, "seed": run.seed, "beta": run.beta,
           "E_performance": m.get("E_performance"), "E_robustness": rep.mean_robustness,
           "satisfied": 1.0 - rep.violation.p, "var_beta": var_beta,
           "rob_var": level.rob_var, "rob_cvar": level.rob_cvar,
           "violation_p": rep.violation.p, "violation_ci_high": rep.violation.ci_high,
           "risk_n": rep.n, "train_seconds": train_s, "risk_seconds": rep.seconds,
           "iterations": result.iterations, "model": str(Path("models") / model.name)}
    record = {"row": row, "model_sha256": _digest(model), "train_metrics": m,
              "risk": {k: v for k, v in rep.to_dict().items() if k != "histogram"}}
    _write_atomic(outdir / "runs" / f"{run.name}.json", json.dumps(record, indent=2))
    return row


def _init_process() -> None:
    import torch

    torch.set_num_threads(1)


def run_sweep(spec_path: str | Path, rho: Any, seed: Any, out: str | Path, *,
              beta: Any = None, preset: str | None = None,
              train_options: Mapping[str, Any] | None = None, jobs: int | None = None,
              ray: str | None = None, risk_n: Any = 1_000_000, var_beta: float = 0.95,
              risk_seed: int = 0, progress: Callable[[int, int, dict], None] | None = None,
              plot: bool = True) -> SweepResult:
    """Train and judge every (rho, seed[, beta]) of the grid; resume an interrupted sweep.

    Args:
        spec_path: the spec file.
        rho, seed, beta: the grid (``"0.1,0.3"``, ``"0-2"`` or sequences); ``beta``
            sweeps the trainer's ``beta`` option (None: not swept).
        out: the sweep folder (created; the files of an earlier sweep there are reused).
        preset, train_options: passed to training for every run (any
            :class:`~stlsynth.train.TrainOptions` field but rho, seed and beta).
        jobs: parallel local processes (default: the CPUs here); ignored with ``ray``.
        ray: run each training as a Ray task (see :func:`stlsynth.distributed.connect`).
        risk_n, var_beta, risk_seed: the risk run of each model; the picture and the front
            use -VaR at ``var_beta``.
        progress: called as ``progress(done, total, row)`` after every run.
        plot: write ``sweep.png``.

    Raises:
        UsageError: a bad grid, option or path (before any training starts).
    """
    from stlsynth.outputs import check_outputs
    from stlsynth.risk import DEFAULT_BETAS, check_beta, parse_count
    from stlsynth.spec import load_spec
    from stlsynth.spec.ceiling import check_reachable
    from stlsynth.train.guard import spec_files

    rhos = parse_values(rho, "rho")
    seeds = parse_seeds(seed)
    train_options = dict(train_options or {})
    for name in ("rho", "seed", "beta", "out"):
        if name in train_options:
            raise UsageError(f"The training options must not set {name}: the sweep sets it per "
                             f"run (use {arg('rho')}, {arg('seed')}, {arg('beta')}, "
                             f"{arg('out')}).")
    from stlsynth.train.guard import check_option_types

    check_option_types(train_options)
    mod = _train_module()
    known = {f.name for f in dataclasses.fields(mod.TrainOptions)}
    if beta is not None:
        if "beta" not in known:
            raise UsageError(f"{arg('beta')} sweeps the trainer's beta option, which this "
                             "version of stlsynth train does not have yet (it comes with the "
                             "risk-aware training of issue 8). Sweep rho and seeds only.")
        beta_list: tuple[float | None, ...] = tuple(check_beta(b)
                                                   for b in parse_values(beta, "beta"))
    else:
        beta_list = (None,)
    var_beta = check_beta(var_beta, "var_beta")
    from stlsynth.checks import check_seed

    risk_seed = check_seed(risk_seed, arg("risk_seed"))
    risk_n = parse_count(risk_n, "risk_n")
    risk_betas = tuple(dict.fromkeys((*DEFAULT_BETAS, var_beta)))
    from stlsynth.risk import tail_size

    try:
        tail_size(risk_n, max(risk_betas))
    except UsageError:
        raise UsageError(f"{arg('risk_n', risk_n)} is too few scenarios for the risk level "
                         f"{max(risk_betas)}: give at least one scenario beyond VaR, "
                         f"{arg('risk_n', math.ceil(1 / (1 - max(risk_betas))))} or more."
                         ) from None
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise UsageError(f"{arg('jobs')} must be a whole number >= 1; got {jobs!r}.")
    spec = load_spec(spec_path)
    check_reachable(spec, max(rhos))   # the largest rho is the one that could be out of reach
    grid = [SweepRun(r, s, b) for r in rhos for b in beta_list for s in seeds]
    options = {run: resolve_options(spec, run, preset, train_options) for run in grid}
    outdir = Path(out)
    if outdir.exists() and not outdir.is_dir():
        raise UsageError(f'{arg("out")} "{outdir}" is a file; give a folder.')
    check_outputs(sweep_outputs(outdir, grid, plot), inputs=(spec_path, *spec_files(spec)))
    try:
        (outdir / "models").mkdir(parents=True, exist_ok=True)
        (outdir / "runs").mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f'Cannot create the {arg("out")} folder "{outdir}": '
                         f"{exc.strerror or exc}.") from None

    rows: dict[SweepRun, dict] = {}
    kept = []
    for run in grid:
        row = _finished_row(outdir, run, options[run])
        if row is not None:
            rows[run] = row
            kept.append(run.name)
    todo = [run for run in grid if run not in rows]
    total, done = len(grid), len(rows)
    args = [(str(spec_path), run, preset, train_options, str(outdir), risk_n, risk_betas,
             var_beta, risk_seed) for run in todo]

    def finished(i: int, row: dict) -> None:
        nonlocal done
        rows[todo[i]] = row
        done += 1
        if progress is not None:
            progress(done, total, row)

    if todo and ray is not None:
        from stlsynth.distributed import connect, run_tasks

        connect(ray)
        run_tasks(_one_run, args, on_done=finished)
    elif todo:
        _run_local(args, jobs or os.cpu_count() or 1, finished)
    ordered = [rows[run] for run in grid]
    result = SweepResult(ordered, kept, outdir)
    result.files = write_outputs(result, plot=plot, meta={
        "spec": str(spec_path), "rhos": list(rhos), "seeds": list(seeds),
        "betas": None if beta is None else list(beta_list), "preset": preset,
        "train_options": _plain(train_options), "risk_n": risk_n, "risk_seed": risk_seed,
        "var_beta": var_beta})
    return result


def sweep_outputs(outdir: Path, grid: Sequence[SweepRun], plot: bool) -> list:
    """Every file a sweep of ``grid`` writes into ``outdir``
    (:class:`stlsynth.outputs.Output`, for :func:`stlsynth.outputs.check_outputs`)."""
    from stlsynth.outputs import in_folder

    tables = ["sweep.json", "sweep.csv"] + (["sweep.png"] if plot else [])
    return [*in_folder(outdir, tables, "a sweep table"),
            *in_folder(outdir / "models", [f"{r.name}.pt" for r in grid], "a model file"),
            *in_folder(outdir / "runs", [f"{r.name}.json" for r in grid], "a run record")]


def _run_local(args: Sequence[tuple], jobs: int, finished: Callable[[int, dict], None]) -> None:
    """``_one_run(*a)`` for every ``a``: in this process for one job, else in ``jobs``
    spawned processes (one torch thread each)."""
    if jobs == 1 or len(args) == 1:
        import torch

        threads = torch.get_num_threads()
        try:
            for i, a in enumerate(args):
                finished(i, _one_run(*a))
        finally:
            torch.set_num_threads(threads)
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(args)), mp_context=ctx,
                             initializer=_init_process) as pool:
        futures = {pool.submit(_one_run, *a): i for i, a in enumerate(args)}
        pending = set(futures)
        try:
            while pending:
                ready, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in ready:
                    finished(futures[f], f.result())
        except BaseException:
            # Ctrl-C reached every process; the pool has already handed queued runs to its
            # workers, which would start them: stop the workers (a training they cut short
            # only ever wrote its hidden .partial file, which no resume keeps).
            procs = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in procs:
                proc.terminate()
            raise


def write_outputs(result: SweepResult, plot: bool = True, meta: Mapping | None = None
                  ) -> dict[str, str]:
    """Write ``sweep.json``, ``sweep.csv`` (and ``sweep.png``) into ``result.out``."""
    out = result.out
    doc = {"columns": list(CSV_COLUMNS), **(meta or {}), "runs": result.rows,
           "front": [r["run"] for r in result.front()], "kept_from_earlier": result.kept}
    _write_atomic(out / "sweep.json", json.dumps(doc, indent=2))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in result.rows:
        w.writerow({k: ("" if r.get(k) is None else r[k]) for k in CSV_COLUMNS})
    _write_atomic(out / "sweep.csv", buf.getvalue())
    files = {"json": str(out / "sweep.json"), "csv": str(out / "sweep.csv")}
    if plot:
        from stlsynth.plots.sweep import plot_sweep

        files["plot"] = str(plot_sweep(result.rows, out / "sweep.png"))
    return files


def check_train_options(pairs: Sequence[str]) -> dict[str, Any]:
    """``["iters=200", "compile=false", "hidden=16,16"]`` as training options, each value
    parsed by the type of its :class:`~stlsynth.train.TrainOptions` field."""
    mod = _train_module()
    defaults = {f.name: f for f in dataclasses.fields(mod.TrainOptions)}
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = str(pair).partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise UsageError(f"A training option must be NAME=VALUE, such as iters=2000; got "
                             f"{pair!r}.")
        if key not in defaults:
            from stlsynth.errors import did_you_mean

            raise UsageError(f"Unknown training option {key!r}.{did_you_mean(key, defaults)} "
                             f"Options: {', '.join(sorted(defaults))}.")
        out[key] = _parse_value(key, text.strip(), defaults[key])
    return out


def _parse_value(key: str, text: str, f: dataclasses.Field) -> Any:
    default = f.default if f.default is not dataclasses.MISSING else None
    kind = str(f.type)
    try:
        if text.lower() == "none" and "None" in kind:
            return None
        if "bool" in kind:
            if text.lower() in ("true", "1", "yes", "on"):
                return True
            if text.lower() in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if "tuple" in kind or isinstance(default, tuple):
            cast = int if "int" in kind else float
            return tuple(cast(v) for v in text.split(","))
        if "int" in kind and "float" not in kind:
            return int(text)
        if "float" in kind:
            return float(text)
        return text
    except ValueError:
        raise UsageError(f"Training option {key}={text!r} is not a valid {kind}.") from None
