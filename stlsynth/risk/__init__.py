"""Risk of a trained controller: VaR and CVaR of the loss ``L = -robustness``, exactly, over
millions of scenarios in bounded memory.

Definitions (the paper's section II, applied to the empirical distribution of N samples):

* ``VaR_beta(L) = inf{z : #(L_i <= z) / N >= beta}``: the ``j``-th smallest loss with
  ``j = ceil(beta N)``, i.e. the ``k``-th largest with ``k = N - j + 1``.
* ``CVaR_beta(L) = mean{L_i : L_i >= VaR_beta}``: every sample tied with VaR counts, so the
  mean may run over more than ``k`` samples.

One module per concept:

* :mod:`.exact`: exact sums (:func:`exact_sum`) and beta as the decimal written;
* :mod:`.bounds`: order statistics and binomial bounds (:func:`tail_size`,
  :func:`var_upper_rank`, :func:`samples_needed`, :func:`tail_capacity`,
  :func:`clopper_pearson`);
* :mod:`.histogram`: :class:`StreamingHistogram`;
* :mod:`.accumulator`: :class:`RiskAccumulator`, the exact mergeable summary;
* :mod:`.measures`: the risk measures read from it (:func:`var_cvar`, :func:`violation`);
* :mod:`.report`: :class:`RiskReport`;
* :mod:`.options`, :mod:`.memory`: argument and memory checks;
* :mod:`.runner`, :mod:`.workers`: simulation of scenario ranges, locally in parallel;
* :mod:`.estimate`: :func:`estimate_risk`, end to end (Ray: :mod:`stlsynth.distributed`).

Importing this package needs numpy and scipy only; torch is imported on first simulation.
"""

from __future__ import annotations

from typing import Any

from stlsynth.risk.accumulator import RiskAccumulator
from stlsynth.risk.bounds import (
    check_beta,
    check_confidence,
    clopper_pearson,
    samples_needed,
    tail_capacity,
    tail_size,
    var_upper_rank,
)
from stlsynth.risk.estimate import estimate_risk
from stlsynth.risk.exact import exact_sum
from stlsynth.risk.histogram import StreamingHistogram
from stlsynth.risk.measures import DEFAULT_BETAS, BetaRisk, Violation, var_cvar, violation
from stlsynth.risk.memory import bytes_per_scenario, check_chunk, memory_available
from stlsynth.risk.options import (
    MAX_SCENARIOS,
    check_seed,
    check_workers,
    parse_count,
    parse_dtype,
)
from stlsynth.risk.report import RiskReport
from stlsynth.risk.runner import ProgressFn
from stlsynth.risk.workers import split_ranges

__all__ = [
    "ALIGN", "DEFAULT_BETAS", "DEFAULT_CHUNK", "MAX_SCENARIOS", "BetaRisk", "ProgressFn",
    "RiskAccumulator", "RiskReport", "StreamingHistogram", "Violation", "bytes_per_scenario",
    "check_beta", "check_chunk", "check_confidence", "check_seed", "check_workers",
    "clopper_pearson", "estimate_risk", "exact_sum", "memory_available", "parse_count",
    "parse_dtype", "samples_needed", "split_ranges", "tail_capacity", "tail_size", "var_cvar",
    "var_upper_rank", "violation",
]


def __getattr__(name: str) -> Any:
    # The simulation constants live with the chunk runner (torch); imported on first use.
    if name in ("ALIGN", "DEFAULT_CHUNK"):
        import importlib

        rollout = importlib.import_module("stlsynth.rollout")  # not stlsynth.rollout()
        return rollout.ALIGN if name == "ALIGN" else rollout.CHUNK
    raise AttributeError(f"module 'stlsynth.risk' has no attribute {name!r}")
