"""One process's share of a risk run: scenarios ``start .. stop-1`` simulated a chunk at a
time by :class:`stlsynth.rollout.ChunkRunner` (the runner ``simulate`` uses too) and
accumulated."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from stlsynth.errors import UsageError
from stlsynth.risk.accumulator import RiskAccumulator

ProgressFn = Callable[[int, int], None]


class _Runner:
    """Exact robustness of scenario ranges of one model, accumulated.

    Args:
        model: a loaded :class:`~stlsynth.modelfile.TrainedModel`.
        seed, chunk, device, dtype: as in :func:`~stlsynth.risk.estimate.estimate_risk`.
        capacity: of every :class:`RiskAccumulator` it returns.
    """

    def __init__(self, model: Any, seed: int, chunk: int, device: Any, dtype: Any,
                 capacity: int):
        from stlsynth.rollout import ChunkRunner
        from stlsynth.semantics.exact import exact_robustness

        self.spec = model.spec
        # A faulty plugin is named as such (method, step) before the long loop starts.
        self.sim = ChunkRunner(model.spec, model.dynamics, model.controller, seed=seed,
                               chunk_size=chunk, device=device, dtype=dtype,
                               scores={"robustness": exact_robustness(model.spec)})
        self.seed, self.chunk, self.capacity = seed, chunk, capacity

    def chunk_robustness(self, start: int, stop: int) -> np.ndarray:
        """Exact robustness ``[stop - start]`` (float64) of scenarios ``start .. stop-1``."""
        import torch

        rob = self.sim.chunk(start, stop).scores["robustness"]
        out = rob.detach().to("cpu", torch.float64).numpy()
        bad = np.flatnonzero(~np.isfinite(out))
        if bad.size:
            raise UsageError(f"Scenario {start + int(bad[0])} (seed {self.seed}) and "
                             f"{bad.size - 1} more of scenarios {start}..{stop - 1} give a NaN "
                             "or infinite robustness, so no risk can be computed: the "
                             "controller or the dynamics diverge there. Check the model with "
                             "`stlsynth simulate`, then retrain or fix the dynamics plugin.")
        return out

    def run(self, start: int, stop: int, progress: ProgressFn | None = None,
            total: int | None = None, done: int = 0) -> RiskAccumulator:
        """The accumulator of scenarios ``start .. stop-1``, simulated ``chunk`` at a time
        (on one torch thread per process on the CPU: see ``ChunkRunner``; use workers for
        parallelism)."""
        acc = RiskAccumulator(self.capacity)
        for a in range(start, stop, self.chunk):
            b = min(a + self.chunk, stop)
            acc.update(self.chunk_robustness(a, b))
            if progress is not None:
                progress(done + b - start, total if total is not None else stop - start)
        return acc
