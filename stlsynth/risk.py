"""Risk of a trained controller: VaR and CVaR of the loss ``L = -robustness``, exactly, over
millions of scenarios in bounded memory.

Definitions (the paper's section II, applied to the empirical distribution of N samples):

* ``VaR_beta(L) = inf{z : #(L_i <= z) / N >= beta}``: the ``j``-th smallest loss with
  ``j = ceil(beta N)``, i.e. the ``k``-th largest with ``k = N - j + 1``.
* ``CVaR_beta(L) = mean{L_i : L_i >= VaR_beta}``: every sample tied with VaR counts, so the
  mean may run over more than ``k`` samples.

``beta N`` is computed in exact decimal arithmetic on the shortest repr of ``beta``
(``0.95 * 100`` is 95, not 94.99...). Sums are exact (see :func:`exact_sum`), so means are the
correctly rounded float64 of the true mean, independent of the order the samples came in.

Only the ``K`` largest losses are needed (``K`` from the smallest beta and the confidence bound,
see :func:`tail_capacity`), so :class:`RiskAccumulator` keeps a running top-K plus exact counts,
sums, extremes and a fixed-rule histogram. Accumulators merge exactly: chunk sizes, worker
counts and merge order do not change a single bit of the result.

The statistics core (this part of the module) needs numpy and scipy only; the end-to-end
estimator :func:`estimate_risk` imports torch lazily.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import ModelFileError, UsageError

DEFAULT_BETAS: tuple[float, ...] = (0.95, 0.98, 0.99, 0.999)

# Every finite float64 is an integer multiple of 2**-1074; exact sums are Python ints in
# these units.
_SUM_SHIFT = 1074
_SUB_CHUNK = 1 << 24  # per bincount: sum < 2**24 * 2**27 = 2**51, exact in float64
_LOW_BITS = 26
_LOW_MASK = (1 << _LOW_BITS) - 1
_FRAC_MASK = (1 << 52) - 1


# ------------------------------------------------------------------------------------------
# Exact arithmetic helpers
# ------------------------------------------------------------------------------------------

def exact_sum(values: np.ndarray) -> int:
    """The exact sum of finite float64 ``values[...]``, as an int in units of ``2**-1074``.

    Each value is read from its bits as ``sign * M * 2**(E - 1075)`` (integer mantissa
    ``M < 2**53``); mantissas are summed per (sign, exponent) in a 27-bit and a 26-bit half
    with float64 ``bincount`` (exact: every partial sum is an integer below ``2**53``), and
    the at most 4096 partial sums are combined as Python ints.
    """
    x = np.ascontiguousarray(values, dtype=np.float64).ravel()
    total = 0
    for start in range(0, x.size, _SUB_CHUNK):
        bits = x[start:start + _SUB_CHUNK].view(np.int64)
        key = (bits >> 52) & 0xFFF  # sign bit * 2048 + biased exponent
        frac = bits & _FRAC_MASK
        count = np.bincount(key, minlength=4096)
        s_hi = np.bincount(key, weights=(frac >> _LOW_BITS).astype(np.float64), minlength=4096)
        s_lo = np.bincount(key, weights=(frac & _LOW_MASK).astype(np.float64), minlength=4096)
        for j in np.flatnonzero(count):
            biased = int(j) & 0x7FF
            mant = (int(s_hi[j]) << _LOW_BITS) + int(s_lo[j])
            if biased:  # normal numbers carry the implicit leading bit
                mant += int(count[j]) << 52
            part = mant << (max(biased, 1) - 1)  # subnormals share exponent 1's scale
            total += -part if j >= 2048 else part
    return total


def _scaled_to_float(scaled: int, count: int = 1) -> float:
    """``scaled * 2**-1074 / count``, correctly rounded to float64."""
    return scaled / (count << _SUM_SHIFT)


def _exact_beta(beta: float) -> Fraction:
    """``beta`` as the decimal it was written as (shortest repr), exactly."""
    return Fraction(repr(float(beta)))


def check_beta(beta: float) -> float:
    """``beta`` as a float in (0, 1), else :class:`UsageError`."""
    try:
        b = float(beta)
    except (TypeError, ValueError):
        raise UsageError(f"beta must be a number in (0, 1); got {beta!r}.") from None
    if not (0.0 < b < 1.0) or math.isnan(b):
        raise UsageError(f"beta must lie strictly between 0 and 1 (e.g. 0.99); got {beta!r}.")
    return b


def check_confidence(confidence: float) -> float:
    """``confidence`` as a float in (0, 1), else :class:`UsageError`."""
    try:
        c = float(confidence)
    except (TypeError, ValueError):
        raise UsageError(f"confidence must be a number in (0, 1); got {confidence!r}.") from None
    if not (0.0 < c < 1.0) or math.isnan(c):
        raise UsageError("confidence must lie strictly between 0 and 1 (e.g. 0.95); "
                         f"got {confidence!r}.")
    return c


def tail_size(n: int, beta: float) -> int:
    """``k = N - ceil(beta N) + 1``: VaR_beta is the k-th largest of N losses.

    Raises :class:`UsageError` when ``(1 - beta) N < 1`` (fewer than one tail sample).
    """
    b = _exact_beta(check_beta(beta))
    if (1 - b) * n < 1:
        need = math.ceil(1 / (1 - b))
        raise UsageError(f"beta={beta} needs at least {need} scenarios (N (1 - beta) >= 1, one "
                         f"sample beyond VaR); got N={n}. Use --n {need} or more, or a "
                         "smaller beta.")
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
    m = int(binom.ppf(delta, n, p))  # smallest x with cdf(x) >= delta
    m = max(m - 1, 0)
    while m < n and binom.cdf(m, n, p) <= delta:  # largest m with cdf(m - 1) <= delta
        m += 1
    while m >= 1 and binom.cdf(m - 1, n, p) > delta:
        m -= 1
    return m if m >= 1 else None


def samples_needed(beta: float, confidence: float) -> int:
    """The smallest N for which the VaR_beta upper bound at ``confidence`` exists
    (``beta**N <= 1 - confidence``: the largest sample bounds VaR with that confidence)."""
    b = check_beta(beta)
    delta = 1.0 - check_confidence(confidence)
    n = max(1, math.ceil(math.log(delta) / math.log(b)))
    while n > 1 and b ** (n - 1) <= delta:
        n -= 1
    while b ** n > delta:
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


# ------------------------------------------------------------------------------------------
# Streaming histogram (fixed rule: bins depend only on the global min and max)
# ------------------------------------------------------------------------------------------

_HIST_SPAN = 1024  # at most this many bins
_HIST_EMIN = -60   # finest bin width 2**-60


def _bin_index(x: np.ndarray | float, e: int) -> np.ndarray:
    return np.floor(np.ldexp(np.asarray(x, dtype=np.float64), -e)).astype(np.int64)


def _hist_exponent(lo: float, hi: float) -> int:
    """The smallest e >= -60 with bins of width ``2**e`` spanning [lo, hi] in <= 1024 bins
    and indices below 2**52. A function of (lo, hi) only, non-decreasing as [lo, hi] grows."""
    spread = hi - lo
    big = max(abs(lo), abs(hi))
    e = _HIST_EMIN
    if spread > 0:
        e = max(e, math.floor(math.log2(spread / _HIST_SPAN)) - 1)
    if big > 0:
        e = max(e, math.frexp(big)[1] - 52)

    def fits(ex: int) -> bool:
        return int(_bin_index(hi, ex) - _bin_index(lo, ex)) + 1 <= _HIST_SPAN

    while not fits(e):
        e += 1
    return e


@dataclass
class StreamingHistogram:
    """Counts of robustness values in bins ``[i 2**e, (i+1) 2**e)``, ``i = lo_index + j``.

    The bin width is the finest power of two that spans the data seen so far in <= 1024 bins,
    a function of the global min and max only; coarsening merges whole bins, so histograms of
    disjoint parts merge exactly into the histogram of the whole.
    """

    exponent: int = _HIST_EMIN
    lo_index: int = 0
    counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def width(self) -> float:
        return math.ldexp(1.0, self.exponent)

    def edges(self) -> np.ndarray:
        """Bin edges ``[len(counts) + 1]``."""
        idx = np.arange(self.lo_index, self.lo_index + self.counts.size + 1, dtype=np.float64)
        return np.ldexp(idx, self.exponent)

    def _coarsened(self, exponent: int) -> tuple[int, np.ndarray]:
        """(first index, counts) at the coarser width ``2**exponent``."""
        shift = exponent - self.exponent
        if self.counts.size == 0 or shift == 0:
            return self.lo_index, self.counts
        idx = np.arange(self.lo_index, self.lo_index + self.counts.size, dtype=np.int64) >> shift
        first = int(idx[0])
        out = np.zeros(int(idx[-1]) - first + 1, dtype=np.int64)
        np.add.at(out, idx - first, self.counts)
        return first, out

    def _place(self, parts: Sequence[StreamingHistogram], lo: float, hi: float) -> None:
        e = _hist_exponent(lo, hi)
        lo_i = int(_bin_index(lo, e))
        out = np.zeros(int(_bin_index(hi, e)) - lo_i + 1, dtype=np.int64)
        for part in parts:
            first, counts = part._coarsened(e)
            if counts.size:
                out[first - lo_i:first - lo_i + counts.size] += counts
        self.exponent, self.lo_index, self.counts = e, lo_i, out

    def add(self, values: np.ndarray, lo: float, hi: float) -> None:
        """Count finite ``values[M]``; ``lo``/``hi`` are the global min/max including them."""
        if values.size == 0:
            return
        e = _hist_exponent(lo, hi)
        idx = _bin_index(values, e)
        first = int(idx.min())
        new = StreamingHistogram(e, first, np.bincount(idx - first).astype(np.int64))
        self._place([self, new], lo, hi)

    def merged(self, other: StreamingHistogram, lo: float, hi: float) -> StreamingHistogram:
        """The histogram of both parts (``lo``/``hi``: the min/max over both)."""
        out = StreamingHistogram()
        if math.isinf(lo):
            return out
        out._place([self, other], lo, hi)
        return out


# ------------------------------------------------------------------------------------------
# The mergeable accumulator
# ------------------------------------------------------------------------------------------

class RiskAccumulator:
    """Exact, mergeable summary of a stream of robustness values.

    Keeps the largest ``capacity`` losses ``L = -robustness`` (a float64 buffer pruned with
    ``np.partition`` whenever it grows past twice the capacity), the exact count of discarded
    losses tied with the pruning threshold, exact counts (samples, violations
    ``robustness < 0``, non-finite values), the exact sum, the min and max robustness, and a
    :class:`StreamingHistogram`. Memory is O(capacity).

    Invariant after any prune: every discarded loss is ``<= thresh``, ``ties`` of them equal
    it, and the buffer holds at least ``capacity`` losses, all ``>= thresh``.

    Args:
        capacity: losses to keep; :func:`tail_capacity` says how many a report needs.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise UsageError(f"accumulator capacity must be >= 1; got {capacity}.")
        self.capacity = int(capacity)
        self.n = 0
        self.n_violations = 0
        self.n_nonfinite = 0
        self.sum_scaled = 0
        self.min_rob = math.inf
        self.max_rob = -math.inf
        self.thresh = -math.inf
        self.ties = 0
        self._parts: list[np.ndarray] = []
        self._buffered = 0
        self.hist = StreamingHistogram()

    # -- building ------------------------------------------------------------------------

    def update(self, robustness: Any) -> RiskAccumulator:
        """Add robustness values ``[M]`` (numpy array, tensor or sequence); returns self.

        Non-finite values are only counted (:attr:`n_nonfinite`); report functions refuse
        an accumulator that has any.
        """
        if hasattr(robustness, "detach"):
            robustness = robustness.detach().cpu().numpy()
        rob = np.asarray(robustness, dtype=np.float64).ravel()
        finite = np.isfinite(rob)
        if not finite.all():
            self.n_nonfinite += int(rob.size - np.count_nonzero(finite))
            rob = rob[finite]
        if rob.size == 0:
            return self
        self.n += int(rob.size)
        self.n_violations += int(np.count_nonzero(rob < 0))
        self.sum_scaled += exact_sum(rob)
        lo, hi = float(rob.min()), float(rob.max())
        self.min_rob = min(self.min_rob, lo)
        self.max_rob = max(self.max_rob, hi)
        self.hist.add(rob, self.min_rob, self.max_rob)
        loss = -rob
        if self.thresh > -math.inf:
            loss = loss[loss >= self.thresh]
        self._push(loss)
        return self

    def _push(self, loss: np.ndarray) -> None:
        if loss.size:
            self._parts.append(loss)
            self._buffered += int(loss.size)
        if self._buffered > 2 * self.capacity:
            self._prune()

    def _prune(self) -> None:
        """Keep exactly the ``capacity`` largest losses, counting discarded ties."""
        buf = np.concatenate(self._parts) if len(self._parts) != 1 else self._parts[0]
        if buf.size > self.capacity or (buf.size and self.thresh > -math.inf):
            cut = max(buf.size - self.capacity, 0)
            part = np.partition(buf, cut)
            new_thresh = float(part[cut])
            dropped_ties = int(np.count_nonzero(part[:cut] == new_thresh))
            self.ties = dropped_ties + (self.ties if new_thresh == self.thresh else 0)
            self.thresh = new_thresh
            buf = part[cut:]
        self._parts = [buf] if buf.size else []
        self._buffered = int(buf.size)

    def merge(self, other: RiskAccumulator) -> RiskAccumulator:
        """A new accumulator summarising both (exact; associative and commutative)."""
        if other.capacity != self.capacity:
            raise UsageError(f"cannot merge risk accumulators of capacity {self.capacity} and "
                             f"{other.capacity}: build all parts with the same N, betas and "
                             "confidence.")
        out = RiskAccumulator(self.capacity)
        out.n = self.n + other.n
        out.n_violations = self.n_violations + other.n_violations
        out.n_nonfinite = self.n_nonfinite + other.n_nonfinite
        out.sum_scaled = self.sum_scaled + other.sum_scaled
        out.min_rob = min(self.min_rob, other.min_rob)
        out.max_rob = max(self.max_rob, other.max_rob)
        out.hist = self.hist.merged(other.hist, out.min_rob, out.max_rob)
        out.thresh = max(self.thresh, other.thresh)
        out.ties = sum(a.ties for a in (self, other) if a.thresh == out.thresh)
        for acc in (self, other):
            for part in acc._parts:
                out._push(part[part >= out.thresh] if acc.thresh < out.thresh else part)
        return out

    @classmethod
    def merge_all(cls, parts: Sequence[RiskAccumulator]) -> RiskAccumulator:
        """Merge a non-empty sequence of accumulators."""
        if not parts:
            raise UsageError("nothing to merge: no partial risk results.")
        out = parts[0]
        for part in parts[1:]:
            out = out.merge(part)
        return out

    # -- reading -------------------------------------------------------------------------

    def tail(self) -> np.ndarray:
        """The kept largest losses, sorted descending ``[<= capacity]``."""
        self._prune()
        buf = self._parts[0] if self._parts else np.zeros(0)
        return np.sort(buf)[::-1]

    def mean(self) -> float:
        """Mean robustness (correctly rounded)."""
        return _scaled_to_float(self.sum_scaled, self.n) if self.n else math.nan

    def state(self) -> tuple:
        """Everything that defines the summary (for equality checks)."""
        tail = self.tail().tobytes()
        return (tail, self.capacity, self.n, self.n_violations, self.n_nonfinite, self.sum_scaled,
                self.min_rob, self.max_rob, self.thresh, self.ties,
                self.hist.exponent, self.hist.lo_index, self.hist.counts.tobytes())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RiskAccumulator) and self.state() == other.state()

    __hash__ = None  # type: ignore[assignment]

    def __getstate__(self) -> dict:
        self._prune()
        return self.__dict__.copy()

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)


# ------------------------------------------------------------------------------------------
# Risk measures from an accumulator
# ------------------------------------------------------------------------------------------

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
                            var_upper_rank=m, n_needed=samples_needed(beta, confidence)))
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
