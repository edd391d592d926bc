"""Ray backend for ``risk --ray`` and ``sweep --ray``: the only module that imports ray.

Ray is an optional extra (``pip install -e ".[ray]"``); without it :func:`connect` raises
one :class:`~stlsynth.errors.UsageError` naming the extra, and nothing else in stlsynth
imports ray (importing the CLI never does).

Risk: [0, N) is split into the same chunk-aligned ranges as local ``workers``
(:func:`stlsynth.risk.workers.split_ranges`); the model file's bytes go into the object
store once (``ray.put``) and every task gets the reference; each task (one CPU, one torch
thread) simulates its range a chunk at a time and returns its
:class:`~stlsynth.risk.accumulator.RiskAccumulator` (memory bounded by the chunk and
:data:`~stlsynth.risk.workers.MAX_TASK_SCENARIOS`, whatever N is); the driver merges them
as they finish (exact in any order, so it holds one summary). A task whose worker dies is
retried by Ray (``max_retries``); a retry recomputes the same range from the same seed, so
the answer is unchanged, bitwise.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stlsynth.errors import UsageError, arg

#: How to install what ``--ray`` needs.
EXTRA = 'pip install -e ".[ray]"'
#: Ray retries a task whose worker process died this many times.
MAX_RETRIES = 3


def import_ray() -> Any:
    """The ``ray`` module, or :class:`UsageError` naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise UsageError(f"{arg('ray')} needs Ray, which is not installed here. Install the "
                         f'extra: {EXTRA} (or pip install "stlsynth[ray]").') from None
    return ray


@dataclass(frozen=True)
class Cluster:
    """A connected Ray instance: its address, its CPUs, and whether this process started
    it (a local instance) and how long connecting took."""

    address: str
    cpus: int
    started_here: bool
    connect_seconds: float


def connect(address: str, num_cpus: int | None = None) -> Cluster:
    """Connect to Ray: ``"auto"`` (a running cluster, else a new local instance), an address
    (``host:port`` or ``ray://host:10001``; it must answer), or ``"local"`` (a new local
    instance with ``num_cpus``, default all). Reuses an instance this process already has."""
    if not isinstance(address, str) or not address.strip():
        raise UsageError(f"{arg('ray')} must be auto, local or a Ray address such as "
                         f"ray://head:10001; got {address!r}.")
    ray = import_ray()
    t0 = time.perf_counter()
    started = False
    if address not in ("auto", "local"):
        _probe(address)  # also when this process already has an instance: never ignored
    if not ray.is_initialized():
        with _signals_kept():
            started = _init(ray, address, num_cpus)
    cpus = int(ray.cluster_resources().get("CPU", 1)) or 1
    return Cluster(address, cpus, started, time.perf_counter() - t0)


@contextlib.contextmanager
def _signals_kept():
    """Restore this process's SIGINT / SIGTERM handlers after ``ray.init``, which installs
    its own SIGTERM handler (a stack dump and abort, exit 134, instead of the caller's
    handling: ``train``'s clean stop, or the default exit). Only in the main thread, the
    one that can set handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    kept = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in kept.items():
            if handler is not None and signal.getsignal(sig) is not handler:
                signal.signal(sig, handler)


#: Seconds :func:`_probe` waits for a Ray address to accept a connection.
CONNECT_TIMEOUT = 10.0


def _probe(address: str, timeout: float = CONNECT_TIMEOUT) -> None:
    """:class:`UsageError` unless ``address`` (``host:port`` or ``ray://host:port``) is a
    host that resolves and accepts a TCP connection within ``timeout`` seconds: ``ray.init``
    retries an unreachable address for ever (and ignores SIGTERM while it does)."""
    import socket

    where = address.removeprefix("ray://")
    host, sep, port_text = where.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_text)
        if not sep or not host or not 0 < port < 65536:
            raise ValueError
    except ValueError:
        raise UsageError(f"{arg('ray')} must be auto, local or a Ray address as host:port or "
                         f'ray://host:port (such as ray://head:10001); got "{address}".'
                         ) from None
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise UsageError(f'Cannot reach a Ray cluster at "{address}": connecting to {host} '
                         f"port {port} failed ({reason}). Start one (ray start --head), check "
                         "the address, or use auto or local.") from None


def _init(ray, address: str, num_cpus: int | None) -> bool:
    """``ray.init`` for :func:`connect`'s ``address``; whether it started a local instance."""
    started = False
    opts: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False,
                                configure_logging=False)
    if address == "local":
        ray.init(num_cpus=num_cpus, **opts)
        started = True
    elif address == "auto":
        try:
            ray.init(address="auto", **opts)
        except (ConnectionError, RuntimeError, ValueError):
            ray.init(num_cpus=num_cpus, **opts)  # none running: start one here
            started = True
    else:
        try:
            ray.init(address=address, **opts)
        except Exception as exc:  # noqa: BLE001 - any failure to reach it is the address
            raise UsageError(f'Cannot reach a Ray cluster at "{address}": '
                             f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}. "
                             "Start one (ray start --head) or use auto or local."
                             ) from None
    return started


# ------------------------------------------------------------------------------------------
# risk
# ------------------------------------------------------------------------------------------

def _model_file(data: bytes) -> tuple[str, str]:
    """This worker's copy of the model file ``data`` (written once per digest)."""
    digest = hashlib.sha256(data).hexdigest()
    path = Path(tempfile.gettempdir()) / f"stlsynth-ray-{os.getuid()}" / f"{digest}.pt"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.part")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return str(path), digest


def _risk_range(data: bytes, load_options: dict, seed: int, chunk: int, device: str,
                dtype: str, capacity: int, start: int, stop: int) -> Any:
    """One Ray task: the accumulator of scenarios ``start .. stop-1``."""
    from stlsynth.risk.workers import worker_runner

    path, digest = _model_file(data)
    runner = worker_runner(path, load_options, seed, chunk, device, dtype, capacity, key=digest)
    return runner.run(start, stop)


def risk_on_ray(cluster: Cluster, trained: Any, n: int, seed: int, chunk: int, workers: int,
                device: str, dtype: str, capacity: int,
                progress: Callable[[int, int], None] | None) -> Any:
    """Scenarios [0, n) as Ray tasks over the ranges ``split_ranges(n, chunk, workers)``;
    bitwise the accumulator of a local run."""
    ray = import_ray()
    from stlsynth.risk.accumulator import RiskAccumulator
    from stlsynth.risk.workers import model_file_for_workers, split_ranges

    ranges = split_ranges(n, chunk, workers)
    with tempfile.TemporaryDirectory(prefix="stlsynth-risk-") as tmp:
        path, load_options = model_file_for_workers(trained, tmp)
        data = Path(path).read_bytes()
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_risk_range)
    ref = ray.put(data)  # once, through the object store
    futures = [remote.remote(ref, load_options, seed, chunk, device, dtype, capacity, a, b)
               for a, b in ranges]
    if hasattr(progress, "set_tasks"):
        progress.set_tasks(len(ranges))
    return _gather(ray, futures, ranges, RiskAccumulator(capacity), progress, n)


def _gather(ray: Any, futures: Sequence[Any], ranges: Sequence[tuple[int, int]], acc: Any,
            progress: Callable[[int, int], None] | None, n: int) -> Any:
    """Wait for ``futures`` and merge each result as it arrives (exact in any order, so
    the driver holds one summary); cancel the rest on any failure."""
    index = {f: i for i, f in enumerate(futures)}
    pending = list(futures)
    done = 0
    try:
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for f in finished:
                i = index[f]
                acc = acc.merge(ray.get(f))
                done += ranges[i][1] - ranges[i][0]
                if progress is not None:
                    progress(done, n)
    except BaseException as exc:
        for f in pending:
            ray.cancel(f, force=True)
        if isinstance(exc, ray.exceptions.RayTaskError):
            cause = exc.cause if getattr(exc, "cause", None) is not None else exc
            if isinstance(cause, UsageError):
                raise cause from None
            raise UsageError(f"A Ray task failed: {type(cause).__name__}: "
                             f"{str(cause).splitlines()[0][:300]}.") from None
        raise
    return acc


def run_tasks(fn: Callable[..., Any], args: Sequence[tuple],
              on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """``fn(*a)`` for every ``a`` in ``args`` as Ray tasks (one CPU each, retried by Ray when
    a worker dies) on the instance :func:`connect` joined; ``on_done(i, result)`` as each
    finishes; the results in order."""
    ray = import_ray()
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(fn)
    futures = [remote.remote(*a) for a in args]
    index = {f: i for i, f in enumerate(futures)}
    out: list[Any] = [None] * len(futures)
    pending = list(futures)
    try:
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for f in finished:
                i = index[f]
                out[i] = ray.get(f)
                if on_done is not None:
                    on_done(i, out[i])
    except BaseException:
        for f in pending:
            ray.cancel(f, force=True)
        raise
    return out
