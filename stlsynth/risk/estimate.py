"""End to end: sample, simulate, exact robustness, accumulate, measure (torch imported
lazily)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from stlsynth.errors import UsageError, arg
from stlsynth.risk import memory
from stlsynth.risk.bounds import check_beta, check_confidence, tail_capacity, tail_size
from stlsynth.risk.measures import DEFAULT_BETAS, var_cvar, violation
from stlsynth.risk.options import check_seed, check_workers, parse_count, parse_dtype
from stlsynth.risk.report import RiskReport
from stlsynth.risk.runner import ProgressFn, _Runner
from stlsynth.risk.workers import _run_workers


def _load(model: Any) -> Any:
    from stlsynth.modelfile import TrainedModel, load_model

    if isinstance(model, TrainedModel):
        return model
    if isinstance(model, str | Path):
        return load_model(model)
    raise UsageError(f"{arg('model')} must be a model file path or a TrainedModel; got "
                     f"{type(model).__name__}.")


def estimate_risk(model: Any, n: Any = 1_000_000, betas: Iterable[float] = DEFAULT_BETAS,
                  seed: int = 0, confidence: float = 0.95, chunk: Any = None,
                  workers: int | None = None, device: Any = "cpu", dtype: Any = "float32",
                  progress: ProgressFn | None = None, ray: str | None = None) -> RiskReport:
    """Risk of a trained controller over scenarios ``0 .. N-1`` (the paper's problem (ii)).

    Each scenario (initial state and uncertain parameters) depends only on ``(seed, i)``;
    scenarios are simulated ``chunk`` at a time without gradients by
    :class:`~stlsynth.rollout.ChunkRunner` (batches padded to a multiple of ``ALIGN``, one
    torch thread per process), their exact robustness is added to a
    :class:`RiskAccumulator`, and ``workers > 1`` splits [0, N) into chunk-aligned ranges
    over that many local processes (spawned) and merges their summaries as they finish;
    ``ray`` runs the same ranges as Ray tasks (:mod:`stlsynth.distributed`). The result is
    bitwise the same for any chunk size, worker count and backend on the CPU; memory is
    O(chunk + tail) per process.

    Args:
        model: a model file path or a loaded :class:`~stlsynth.modelfile.TrainedModel`.
        n: scenarios N (an int, or text such as ``"1e6"``), at most 2**53.
        betas: the levels beta in (0, 1); each needs ``N (1 - beta) >= 1``.
        seed: scenario seed.
        confidence: level of the VaR upper bound and of the violation interval.
        chunk: scenarios simulated at once (per process), rounded up to
            :func:`~stlsynth.rollout.padded_rows` (the report's ``chunk`` is what ran);
            default :data:`stlsynth.rollout.CHUNK`.
        workers: processes (default 1 locally; with ``ray``, the cluster's CPUs).
        device: ``cpu`` or ``cuda[:N]``.
        dtype: ``float32`` (default: fast; chunk-independent thanks to the padding) or
            ``float64``.
        progress: called as ``progress(done, N)`` after every chunk (every task with
            workers or Ray); if it has a ``set_tasks(count)`` method, that is called first
            with the number of tasks.
        ray: run on Ray: ``"auto"`` (a running cluster), an address such as
            ``"ray://head:10001"``, or ``"local"`` (a local instance); needs the ``ray`` extra.

    Raises:
        UsageError: bad N, beta, confidence, chunk, workers, device or dtype (an
            message naming the keyword, the CLI its flag); a chunk too
            large for the memory; NaN/inf robustness; Ray missing or unreachable.
        ModelFileError: a missing, damaged or unsafe model file.
    """
    import time

    import torch

    from stlsynth.rollout import CHUNK, padded_rows, resolve_device
    from stlsynth.spec import format_formula

    t0 = time.perf_counter()
    n = parse_count(n)
    if isinstance(betas, str | bytes) or not isinstance(betas, Iterable):
        raise UsageError(f"{arg('betas')} must be a sequence of levels in (0, 1) such as "
                         f"(0.95, 0.99); got {betas!r}. For one level, give ({betas!r},).")
    betas = tuple(check_beta(b) for b in betas)
    if not betas:
        raise UsageError("Give at least one beta (a level in (0, 1), e.g. 0.99).")
    confidence = check_confidence(confidence)
    for beta in betas:
        tail_size(n, beta)
    chunk = parse_count(CHUNK if chunk is None else chunk, "chunk")
    if workers is not None:
        workers = check_workers(workers)
    dev = resolve_device(device)
    tdtype = parse_dtype(dtype)
    dtype_name = str(tdtype).removeprefix("torch.")
    seed = check_seed(seed)
    cluster = None
    if ray is not None:
        from stlsynth.distributed import connect

        cluster = connect(ray)
        if workers is None:
            workers = cluster.cpus
    workers = workers or 1
    trained = _load(model)
    capacity = tail_capacity(n, betas, confidence)
    itemsize = torch.empty(0, dtype=tdtype).element_size()
    per = memory.bytes_per_scenario(trained.spec, itemsize)
    asked = min(chunk, n)  # the check pads it too, and names the value given
    chunk = min(padded_rows(chunk), n)  # a smaller chunk is padded to as many rows anyway
    workers = min(workers, -(-n // chunk))
    # Ray tasks run one at a time per worker process, on other machines: check one.
    check_workers_here = 1 if cluster is not None else workers
    memory.check_chunk(asked, per, check_workers_here, capacity, memory.memory_available(dev),
                       str(dev))

    if cluster is not None:
        from stlsynth.distributed import risk_on_ray

        acc = risk_on_ray(cluster, trained, n, seed, chunk, workers, str(dev), dtype_name,
                          capacity, progress)
    elif workers == 1:
        acc = _Runner(trained, seed, chunk, dev, tdtype, capacity).run(0, n, progress, n)
    else:
        acc = _run_workers(trained, n, seed, chunk, workers, str(dev), dtype_name, capacity,
                           progress)
    levels = tuple(var_cvar(acc, betas, confidence))
    seconds = time.perf_counter() - t0
    return RiskReport(
        levels=levels, violation=violation(acc, confidence), mean_robustness=acc.mean(),
        min_robustness=acc.min_rob, max_robustness=acc.max_rob, n=n, seed=seed,
        confidence=confidence, chunk=chunk, workers=workers, device=str(dev),
        dtype=dtype_name, seconds=seconds,
        model=str(trained.path) if trained.path is not None else None,
        dynamics=trained.spec.dynamics, formula=format_formula(trained.spec.formula),
        accumulator=acc, backend="ray" if cluster is not None else "local")
