"""What :func:`~stlsynth.risk.estimate.estimate_risk` found, as one frozen record."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from stlsynth.risk.accumulator import RiskAccumulator
from stlsynth.risk.measures import BetaRisk, Violation


@dataclass(frozen=True)
class RiskReport:
    """What :func:`estimate_risk` found; :meth:`to_dict` for JSON.

    Attributes:
        levels: one :class:`BetaRisk` per requested beta, in the order asked.
        violation: P(robustness < 0) with its Clopper-Pearson interval.
        mean_robustness, min_robustness, max_robustness: over all N scenarios.
        n, seed, confidence, chunk, workers, device, dtype, seconds: what was run.
        backend: ``"local"`` (this process or spawned workers) or ``"ray"``.
        model, dynamics, formula: where the controller came from and what it is judged on.
        accumulator: the merged summary (tail, counts, histogram), e.g. for plots.
    """

    levels: tuple[BetaRisk, ...]
    violation: Violation
    mean_robustness: float
    min_robustness: float
    max_robustness: float
    n: int
    seed: int
    confidence: float
    chunk: int
    workers: int
    device: str
    dtype: str
    seconds: float
    model: str | None
    dynamics: str | None
    formula: str
    accumulator: RiskAccumulator = field(repr=False, compare=False)
    backend: str = "local"

    def to_dict(self) -> dict:
        """Plain data (JSON-ready) with everything but the accumulator; the histogram as
        ``{"bin_width", "edges_start", "counts"}``."""
        hist = self.accumulator.hist
        return {
            "model": self.model, "dynamics": self.dynamics, "formula": self.formula,
            "n": self.n, "seed": self.seed, "confidence": self.confidence,
            "levels": [asdict(level) for level in self.levels],
            "violation": asdict(self.violation),
            "satisfied_fraction": 1.0 - self.violation.p,
            "robustness_mean": self.mean_robustness,
            "robustness_min": self.min_robustness,
            "robustness_max": self.max_robustness,
            "chunk": self.chunk, "workers": self.workers, "device": self.device,
            "dtype": self.dtype, "backend": self.backend, "seconds": self.seconds,
            "scenarios_per_second": self.n / self.seconds if self.seconds > 0 else None,
            "histogram": {"bin_width": hist.width, "edges_start": float(hist.edges()[0]),
                          "counts": hist.counts.tolist()},
        }
