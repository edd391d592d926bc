"""The chunk check: refuse a chunk (times workers) whose buffers would not fit in the memory
available, before any work (estimates from :mod:`stlsynth.checks`)."""

from __future__ import annotations

from stlsynth.checks import bytes_per_scenario, memory_available  # noqa: F401 (re-exported)
from stlsynth.errors import UsageError, arg

_MEMORY_FRACTION = 0.7  # of the memory available, at most, for the simulation buffers


def check_chunk(chunk: int, per_scenario: int, workers: int, capacity: int,
                available: int | None, device: str = "cpu") -> None:
    """Refuse a chunk (times workers) whose buffers would not fit in the memory available."""
    if available is None:
        return
    from stlsynth.rollout import ALIGN, padded_rows

    padded = padded_rows(chunk)
    tail_bytes = 4 * 8 * capacity  # top-k buffer (up to 2K) and its partition copy
    need = workers * (padded * per_scenario + tail_bytes) + tail_bytes
    budget = int(_MEMORY_FRACTION * available)
    if need <= budget:
        return
    per_worker = (budget - tail_bytes) // workers - tail_bytes
    fit = (per_worker // per_scenario) // ALIGN * ALIGN
    hint = (f"Use {arg('chunk', fit)} or smaller" if fit >= ALIGN else
            f"Lower {arg('workers')}, the betas' tail (a larger smallest beta) or {arg('n')}")
    gib = 2.0**30
    raise UsageError(f"{arg('chunk', chunk)} with {workers} worker(s) needs about "
                     f"{need / gib:.2f} GiB on {device} ({per_scenario} bytes per scenario, "
                     f"plus {tail_bytes / gib:.2f} GiB for the {capacity} kept losses) but "
                     f"only {available / gib:.2f} GiB are available. {hint}.")
