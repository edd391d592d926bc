"""Order statistics of N samples: which largest loss is VaR_beta (:func:`tail_size`), which
bounds the true VaR with a given confidence (:func:`var_upper_rank`, :func:`samples_needed`),
how many an accumulator keeps (:func:`tail_capacity`), and the exact binomial interval
(:func:`clopper_pearson`). Pure Python up to :data:`FAST_LIMIT` samples (a command that
needs one binomial bound should not pay for importing scipy.stats); scipy.special beyond."""

from __future__ import annotations

import math
from collections.abc import Iterable

from stlsynth.errors import UsageError, arg
from stlsynth.risk.exact import _exact_beta
from stlsynth.risk.options import MAX_SCENARIOS

#: Up to this many samples the binomial tails are computed here (relative error below
#: 1e-10, checked against scipy in tests/test_risk_stats.py); beyond it by scipy.special.
FAST_LIMIT = 10**7
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _stirlerr(z: float) -> float:
    """``log Gamma(z) - ((z - 1/2) log z - z + log(2 pi)/2)``, the Stirling series' rest."""
    if z <= 15:
        return math.lgamma(z) - (z - 0.5) * math.log(z) + z - _HALF_LOG_2PI
    zz = z * z
    return (1 / 12 - (1 / 360 - (1 / 1260 - (1 / 1680 - 1 / (1188 * zz)) / zz) / zz) / zz) / z


def _bd0(x: float, m: float) -> float:
    """``x log(x / m) + m - x`` without cancellation near ``x = m`` (Loader, 2000)."""
    if abs(x - m) < 0.1 * (x + m):
        v = (x - m) / (x + m)
        s, ej, v2, j = (x - m) * v, 2 * x * v, v * v, 1
        while True:
            ej *= v2
            s1 = s + ej / (2 * j + 1)
            if s1 == s:
                return s
            s, j = s1, j + 1
    return x * math.log(x / m) + m - x


def _binom_pmf(k: int, n: int, p: float, q: float) -> float:
    """``P(Binomial(n, p) = k)``, ``q = 1 - p`` given apart (Loader's saddle-point form)."""
    if k == 0:
        return math.exp(n * (math.log1p(-p) if p < 0.5 else math.log(q)))
    if k == n:
        return math.exp(n * (math.log1p(-q) if q < 0.5 else math.log(p)))
    lc = _stirlerr(n) - _stirlerr(k) - _stirlerr(n - k) - _bd0(k, n * p) - _bd0(n - k, n * q)
    return math.exp(lc) * math.sqrt(n / (2 * math.pi * k * (n - k)))


def _binom_cdf(k: int, n: int, p: float) -> float:
    """``P(Binomial(n, p) <= k)``: the pmf summed outward from ``k`` over the smaller tail
    (the terms fall geometrically; a few standard deviations of them)."""
    if k < 0:
        return 0.0
    if k >= n or p <= 0.0:
        return 1.0
    if p >= 1.0:  # every draw succeeds (1 - beta rounds to 1 for beta below 1e-16)
        return 0.0
    if n > FAST_LIMIT:
        from scipy.special import bdtr

        return float(bdtr(k, n, p))
    q = 1.0 - p
    if k < n * p:  # the lower tail: k, k-1, ..., 0
        term = total = _binom_pmf(k, n, p, q)
        for j in range(k, 0, -1):
            term *= j * q / ((n - j + 1) * p)
            total += term
            if term <= 1e-20 * total:
                break
        return total
    term = total = _binom_pmf(k + 1, n, p, q)  # the upper tail: k+1, ..., n
    for j in range(k + 1, n):
        term *= (n - j) * p / ((j + 1) * q)
        total += term
        if term <= 1e-20 * total:
            break
    return 1.0 - total


def _root(f, target: float, rising: bool) -> float:
    """The ``x`` in (0, 1) with ``f(x) = target`` for monotone ``f`` (bisection, geometric
    while the bracket spans more than a factor 4, so small roots keep their digits)."""
    lo, hi = 0.0, 1.0
    for _ in range(2000):
        mid = math.sqrt(lo * hi) if lo > 0 and hi > 4 * lo else 0.5 * (lo + hi)
        if mid <= lo or mid >= hi or hi - lo <= 1e-16 * hi:
            break
        if (f(mid) < target) == rising:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi) if lo > 0 else hi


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
    from statistics import NormalDist

    delta = 1.0 - check_confidence(confidence)
    p = float(1 - _exact_beta(check_beta(beta)))
    if not 1 <= n <= MAX_SCENARIOS:
        raise UsageError(f"{arg('n')} must lie in [1, 2**53] for the binomial bound; got {n}.")
    # start near the delta-quantile (normal approximation), then step to the exact rank
    m = int(n * p + NormalDist().inv_cdf(delta) * math.sqrt(n * p * (1 - p)))
    m = min(max(m, 0), n)
    while m < n and _binom_cdf(m, n, p) <= delta:  # largest m with cdf(m - 1) <= delta
        m += 1
    while m >= 1 and _binom_cdf(m - 1, n, p) > delta:
        m -= 1
    return m if m >= 1 else None


def samples_needed(beta: float, confidence: float) -> int:
    """The smallest N for which the VaR_beta upper bound at ``confidence`` exists
    (``beta**N <= 1 - confidence``: the largest sample bounds VaR with that confidence);
    the same binomial test as :func:`var_upper_rank`."""
    delta = 1.0 - check_confidence(confidence)
    p = float(1 - _exact_beta(check_beta(beta)))

    def exists(n: int) -> bool:
        return _binom_cdf(0, n, p) <= delta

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
    if n < 1:
        raise UsageError("a proportion needs at least one sample.")
    half = (1.0 - check_confidence(confidence)) / 2
    k, n = int(k), int(n)
    if 2 * k > n:  # solve on the side near 0, where floats are dense
        lo, hi = clopper_pearson(n - k, n, confidence)
        return 1.0 - hi, 1.0 - lo
    if n > FAST_LIMIT:
        from scipy.special import betaincinv

        lo = float(betaincinv(k, n - k + 1, half)) if k else 0.0
        return lo, float(betaincinv(k + 1, n - k, 1.0 - half))
    # lo: P(Bin(n, lo) >= k) = half; hi: P(Bin(n, hi) <= k) = half
    lo = _root(lambda x: 1.0 - _binom_cdf(k - 1, n, x), half, True) if k else 0.0
    if k == 0:  # P(Bin(n, x) = 0) = (1 - x)^n: in closed form
        return lo, -math.expm1(math.log(half) / n)
    return lo, _root(lambda x: _binom_cdf(k, n, x), half, False)
