"""Risk measures read from a :class:`~stlsynth.risk.accumulator.RiskAccumulator`: VaR/CVaR
with the VaR upper confidence bound (:func:`var_cvar`) and the violation probability
(:func:`violation`). A new measure is one function and one result type here, plus its field
in :class:`~stlsynth.risk.report.RiskReport` (see docs/risk.md)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from stlsynth.errors import UsageError
from stlsynth.risk.accumulator import RiskAccumulator
from stlsynth.risk.bounds import (
    check_beta,
    check_confidence,
    clopper_pearson,
    samples_needed,
    tail_size,
    var_upper_rank,
)
from stlsynth.risk.exact import _scaled_to_float, exact_sum

DEFAULT_BETAS: tuple[float, ...] = (0.95, 0.98, 0.99, 0.999)


@dataclass(frozen=True)
class BetaRisk:
    """Risk at one level beta (losses ``L = -robustness``).

    Attributes:
        beta: the level.
        tail: k = N - ceil(beta N) + 1 (VaR is the k-th largest loss).
        var, cvar: VaR_beta(L), CVaR_beta(L).
        rob_var, rob_cvar: -VaR and -CVaR, lower bounds on robustness (the paper's Table III).
        tail_count: how many samples the CVaR mean runs over (>= tail; more on ties).
        var_upper: upper confidence bound on the true VaR_beta at ``confidence`` (None when
            N < ``n_needed``); ``-var_upper`` is a robustness lower bound that holds with
            probability >= beta, with confidence ``confidence``.
        var_upper_rank: which largest loss that is (1 = the largest).
        rob_var_bound: ``-var_upper``: with confidence ``confidence``, the true
            P(robustness >= rob_var_bound) is at least beta (None without the bound).
        n_needed: the smallest N for which the bound exists.
    """

    beta: float
    tail: int
    var: float
    cvar: float
    rob_var: float
    rob_cvar: float
    tail_count: int
    var_upper: float | None
    var_upper_rank: int | None
    rob_var_bound: float | None
    n_needed: int


def _require_usable(acc: RiskAccumulator) -> None:
    if acc.n_nonfinite:
        raise UsageError(f"{acc.n_nonfinite} of {acc.n + acc.n_nonfinite} scenarios gave a "
                         "NaN or infinite robustness, so no risk can be computed: the "
                         "controller or the dynamics diverge. Check the model with "
                         "`stlsynth simulate` and retrain or fix the dynamics plugin.")
    if acc.n == 0:
        raise UsageError("no robustness values: simulate at least one scenario.")


def var_cvar(acc: RiskAccumulator, betas: Iterable[float] = DEFAULT_BETAS,
             confidence: float = 0.95) -> list[BetaRisk]:
    """VaR, CVaR, -VaR, -CVaR and the VaR upper confidence bound for each beta.

    Raises :class:`UsageError` for a beta outside (0, 1), N too small for a beta, or a
    capacity too small for the asked betas (build the accumulator with
    :func:`tail_capacity`).
    """
    _require_usable(acc)
    confidence = check_confidence(confidence)
    tail = acc.tail()
    out = []
    for beta in betas:
        beta = check_beta(beta)
        k = tail_size(acc.n, beta)
        m = var_upper_rank(acc.n, beta, confidence)
        need = max(k, m or 0)
        if need > tail.size:
            raise UsageError(f"this risk summary keeps only the {tail.size} largest losses but "
                             f"beta={beta} at confidence {confidence} needs {need}; build it "
                             "with tail_capacity(N, betas, confidence).")
        var = float(tail[k - 1])
        above = tail[tail >= var]
        ties = acc.ties if var == acc.thresh else 0
        count = int(above.size) + ties
        total = exact_sum(above) + ties * exact_sum(np.array([var]))
        cvar = _scaled_to_float(total, count)
        upper = float(tail[m - 1]) if m else None
        out.append(BetaRisk(beta=beta, tail=k, var=var, cvar=cvar, rob_var=-var,
                            rob_cvar=-cvar, tail_count=count, var_upper=upper,
                            var_upper_rank=m, rob_var_bound=None if upper is None else -upper,
                            n_needed=samples_needed(beta, confidence)))
    return out


@dataclass(frozen=True)
class Violation:
    """P(robustness < 0): the count, the estimate and its Clopper-Pearson interval."""

    count: int
    n: int
    p: float
    ci_low: float
    ci_high: float
    confidence: float


def violation(acc: RiskAccumulator, confidence: float = 0.95) -> Violation:
    """The violation probability of the accumulated samples with an exact interval."""
    _require_usable(acc)
    lo, hi = clopper_pearson(acc.n_violations, acc.n, confidence)
    return Violation(acc.n_violations, acc.n, acc.n_violations / acc.n, lo, hi,
                     float(confidence))
