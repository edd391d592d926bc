"""Order statistics of N samples: which largest loss is VaR_beta (:func:`tail_size`), which
bounds the true VaR with a given confidence (:func:`var_upper_rank`, :func:`samples_needed`),
how many an accumulator keeps (:func:`tail_capacity`), and the exact binomial interval
(:func:`clopper_pearson`). Needs numpy and scipy only."""

from __future__ import annotations

import math
from collections.abc import Iterable

from stlsynth.errors import UsageError, arg
from stlsynth.risk.exact import _exact_beta
from stlsynth.risk.options import MAX_SCENARIOS


def _open_unit(value: float, what: str, example: str) -> float:
    """``value`` as a float strictly inside (0, 1), else :class:`UsageError` naming ``what``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be a number in (0, 1); got {value!r}.") from None
    if not (0.0 < x < 1.0) or math.isnan(x):
        raise UsageError(f"{what} must lie strictly between 0 and 1 (e.g. {example}); "
                         f"got {value!r}.")
    return x


def check_beta(beta: float, what: str = "beta") -> float:
    """``beta`` as a float in (0, 1), else :class:`UsageError` naming keyword ``what``."""
    return _open_unit(beta, arg(what), "0.99")


def check_confidence(confidence: float) -> float:
    """``confidence`` as a float in (0, 1), else :class:`UsageError`."""
    return _open_unit(confidence, arg("confidence"), "0.95")


def tail_size(n: int, beta: float) -> int:
    """``k = N - ceil(beta N) + 1``: VaR_beta is the k-th largest of N losses.

    Raises :class:`UsageError` when ``(1 - beta) N < 1`` (fewer than one tail sample).
    """
    b = _exact_beta(check_beta(beta))
    if (1 - b) * n < 1:
        need = math.ceil(1 / (1 - b))
        raise UsageError(f"beta={beta} needs at least {need} scenarios (N (1 - beta) >= 1, "
                         f"one sample beyond VaR); got N={n}. Use {arg('n', need)} or more, or "
                         "a smaller beta.")
    return n - math.ceil(b * n) + 1


def var_upper_rank(n: int, beta: float, confidence: float) -> int | None:
    """The rank m (1 = largest) of the loss that bounds VaR_beta from above with probability
    >= ``confidence``: the largest m with ``P(Binomial(N, 1 - beta) < m) <= 1 - confidence``.

    Distribution-free: if fewer than m of N samples reach the true VaR, the m-th largest
    sample lies below it; that happens with probability ``P(Bin(N, P(L >= VaR)) < m)``, at
    most the value above. None when no m qualifies (N below :func:`samples_needed`).
    """
    from scipy.stats import binom

    delta = 1.0 - check_confidence(confidence)
    p = float(1 - _exact_beta(check_beta(beta)))
    if not 1 <= n <= MAX_SCENARIOS:
        raise UsageError(f"{arg('n')} must lie in [1, 2**53] for the binomial bound; got {n}.")
    m = int(binom.ppf(delta, n, p))  # smallest x with cdf(x) >= delta
    m = max(m - 1, 0)
    while m < n and binom.cdf(m, n, p) <= delta:  # largest m with cdf(m - 1) <= delta
        m += 1
    while m >= 1 and binom.cdf(m - 1, n, p) > delta:
        m -= 1
    return m if m >= 1 else None


def samples_needed(beta: float, confidence: float) -> int:
    """The smallest N for which the VaR_beta upper bound at ``confidence`` exists
    (``beta**N <= 1 - confidence``: the largest sample bounds VaR with that confidence);
    the same binomial test as :func:`var_upper_rank`."""
    from scipy.stats import binom

    delta = 1.0 - check_confidence(confidence)
    p = float(1 - _exact_beta(check_beta(beta)))

    def exists(n: int) -> bool:
        return binom.cdf(0, n, p) <= delta

    if p >= 1.0:  # beta below 2**-53 (1e-17): 1 - beta rounds to 1, one sample suffices
        return 1
    n = max(1, math.ceil(math.log(delta) / math.log1p(-p)))
    while n > 1 and exists(n - 1):
        n -= 1
    while not exists(n):
        n += 1
    return n


def tail_capacity(n: int, betas: Iterable[float], confidence: float) -> int:
    """How many of the largest losses an accumulator must keep for ``betas`` (VaR, CVaR and
    the confidence bound) with N samples."""
    cap = 1
    for beta in betas:
        cap = max(cap, tail_size(n, beta), var_upper_rank(n, beta, confidence) or 1)
    return min(cap, n)


def clopper_pearson(k: int, n: int, confidence: float) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval for a binomial proportion k / n."""
    from scipy.stats import binomtest

    if n < 1:
        raise UsageError("a proportion needs at least one sample.")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=check_confidence(confidence),
                                                method="exact")
    return float(ci.low), float(ci.high)
