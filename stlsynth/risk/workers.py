"""Parallel risk: [0, N) split into chunk-aligned scenario ranges (:func:`split_ranges`), each
range's :class:`RiskAccumulator` computed in another process (local spawned processes here;
Ray tasks in :mod:`stlsynth.distributed`), merged into one as they finish. The merge is
exact, associative and commutative, so the answer is bitwise that of one process whatever
order the ranges finish in, and the driver holds O(tail) memory (not one summary per
finished range)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stlsynth.risk.accumulator import RiskAccumulator
from stlsynth.risk.options import parse_dtype
from stlsynth.risk.runner import ProgressFn, _Runner

#: The most scenarios in one task's range (rounded down to whole chunks, at least one): a
#: task keeps at most about 32 bytes per scenario of its range for the tail, so this bounds
#: the memory of every task, whatever N is (128 MiB at 2**22).
MAX_TASK_SCENARIOS = 2**22


def split_ranges(n: int, chunk: int, workers: int) -> list[tuple[int, int]]:
    """Chunk-aligned scenario ranges covering [0, n): about four per worker, each at most
    :data:`MAX_TASK_SCENARIOS` long (so more for a large N)."""
    n_chunks = -(-n // chunk)
    per_task = max(1, min(-(-n_chunks // (4 * workers)), MAX_TASK_SCENARIOS // chunk))
    step = per_task * chunk
    return [(a, min(a + step, n)) for a in range(0, n, step)]


_split = split_ranges  # the name the tests and older callers use

#: The runner of this worker process, keyed by what built it (one model per process).
_WORKER: dict[tuple, _Runner] = {}


def worker_runner(path: str, load_options: dict, seed: int, chunk: int, device: str,
                  dtype: str, capacity: int, key: Any = None) -> _Runner:
    """This process's runner for the model file at ``path``, loaded with ``load_options``
    (``dynamics``/``trust_plugins``, as the caller loaded it), built once per ``key``
    (default: the path) and the other arguments, on one torch thread."""
    import torch

    from stlsynth.modelfile import load_model

    ident = (key if key is not None else path, seed, chunk, device, dtype, capacity)
    if ident not in _WORKER:
        torch.set_num_threads(1)
        _WORKER.clear()
        _WORKER[ident] = _Runner(load_model(path, **load_options), seed, chunk, device,
                                 parse_dtype(dtype), capacity)
    return _WORKER[ident]


def _init_worker(*args: Any) -> None:
    worker_runner(*args)


def _work(start: int, stop: int) -> RiskAccumulator:
    assert len(_WORKER) == 1, "worker not initialised"
    return next(iter(_WORKER.values())).run(start, stop)


def model_file_for_workers(trained: Any, tmp: str | Path) -> tuple[str, dict]:
    """The model file other processes load and how to load it: ``trained``'s own file with
    the options it was loaded with, or (an in-memory model) one written into ``tmp``, whose
    plugin was vetted when the model was built."""
    from stlsynth.modelfile import save_model

    if trained.path is not None and Path(trained.path).is_file():
        return str(trained.path), dict(getattr(trained, "load_options", {}) or {})
    path = save_model(Path(tmp) / "model.pt", spec=trained.spec, controller=trained.controller)
    return str(path), {"trust_plugins": True}


def start_method(device: str) -> str:
    """How worker processes start: forked on Linux for the CPU (a child inherits the
    imported torch and stlsynth, so it starts in milliseconds, not the seconds a fresh
    interpreter spends importing them), spawned elsewhere (CUDA cannot be forked; macOS
    and Windows do not fork safely). Each worker sets one torch thread, so no OpenMP pool
    of the parent is used in a child; the results are the same either way."""
    import multiprocessing
    import sys

    if (sys.platform == "linux" and str(device).startswith("cpu")
            and "fork" in multiprocessing.get_all_start_methods()):
        return "fork"
    return "spawn"


def _run_workers(trained: Any, n: int, seed: int, chunk: int, workers: int, device: str,
                 dtype: str, capacity: int, progress: ProgressFn | None) -> RiskAccumulator:
    """Scenarios [0, n) over ``workers`` processes (:func:`start_method`), merged as they
    finish."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor, as_completed

    tasks = split_ranges(n, chunk, workers)
    with tempfile.TemporaryDirectory(prefix="stlsynth-risk-") as tmp:
        path, load_options = model_file_for_workers(trained, tmp)
        ctx = multiprocessing.get_context(start_method(device))
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(path, load_options, seed, chunk, device, dtype,
                                           capacity)) as pool:
            futures = {pool.submit(_work, a, b): b - a for a, b in tasks}
            if hasattr(progress, "set_tasks"):
                progress.set_tasks(len(tasks))
            acc = RiskAccumulator(capacity)
            done = 0
            try:
                for fut in as_completed(futures):
                    acc = acc.merge(fut.result())  # exact in any order: O(K) held here
                    done += futures[fut]
                    if progress is not None:
                        progress(done, n)
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    return acc
