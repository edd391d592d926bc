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

from stlsynth.errors import UsageError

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


def check_beta(beta: float) -> float:
    """``beta`` as a float in (0, 1), else :class:`UsageError`."""
    return _open_unit(beta, "beta", "0.99")


def check_confidence(confidence: float) -> float:
    """``confidence`` as a float in (0, 1), else :class:`UsageError`."""
    return _open_unit(confidence, "confidence", "0.95")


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
    (``beta**N <= 1 - confidence``: the largest sample bounds VaR with that confidence);
    the same binomial test as :func:`var_upper_rank`."""
    from scipy.stats import binom

    delta = 1.0 - check_confidence(confidence)
    p = float(1 - _exact_beta(check_beta(beta)))

    def exists(n: int) -> bool:
        return binom.cdf(0, n, p) <= delta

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
    spread = hi / _HIST_SPAN - lo / _HIST_SPAN  # no overflow even for +-1.7e308
    big = max(abs(lo), abs(hi))
    e = _HIST_EMIN
    if spread > 0:
        e = max(e, math.floor(math.log2(spread)) - 1)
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


# ------------------------------------------------------------------------------------------
# End-to-end estimation: sample, simulate, robustness, accumulate (torch imported lazily)
# ------------------------------------------------------------------------------------------

#: Default scenarios per chunk (one sampling block of :mod:`stlsynth.sampling`).
DEFAULT_CHUNK = 2**16
#: Every simulated batch is padded to a multiple of this many rows, so each scenario runs
#: through the same vectorised kernels whatever the chunk size (a batch whose length is not
#: a multiple of the SIMD width finishes in a scalar loop whose ``exp``/``tanh`` may differ
#: from the vector path in the last bit).
ALIGN = 1024
_MEMORY_FRACTION = 0.7  # of the memory available, at most, for the simulation buffers

ProgressFn = Callable[[int, int], None]


def parse_count(value: Any, what: str = "--n") -> int:
    """A positive scenario count from an int, an integral float or a string such as
    ``"1e6"`` or ``"1_000_000"``; :class:`UsageError` for 1.5, 0, negatives or junk."""
    if isinstance(value, bool):
        raise UsageError(f"{what} must be a positive whole number; got {value!r}.")
    if isinstance(value, int):
        n = value
    else:
        try:
            f = Fraction(str(value).strip().replace("_", ""))
        except (ValueError, ZeroDivisionError):
            f = None
        if f is None:
            raise UsageError(f"{what} must be a whole number such as 1000000 or 1e6; got "
                             f"{value!r}.")
        if f.denominator != 1:
            raise UsageError(f"{what} must be a whole number of scenarios; got {value!r}.")
        n = int(f)
    if n < 1:
        raise UsageError(f"{what} must be at least 1; got {value!r}.")
    return n


def _node_count(node: Any) -> int:
    """Nodes in an AST (formula or expression) tree."""
    fields = getattr(node, "__dataclass_fields__", None)
    if fields is None:
        return 0
    total = 1
    for name in fields:
        if name == "pos":
            continue
        value = getattr(node, name)
        for item in value if isinstance(value, tuple) else (value,):
            total += _node_count(item)
    return total


def bytes_per_scenario(spec: Any, dtype_bytes: int = 4) -> int:
    """A generous estimate of the peak simulation and robustness memory of one scenario:
    the states, their stacked trajectory and copies, and two live signals ``[H+1]`` per
    formula node. Measured on the unicycle: about 750 bytes (float32) and 1300 bytes
    (float64) per scenario; this gives 3900 and 7700."""
    steps = spec.horizon + 1
    return int(dtype_bytes * steps * (4 * len(spec.states) + 2 * _node_count(spec.formula)
                                      + 16))


def memory_available(device: Any = "cpu") -> int | None:
    """Bytes available for new allocations on ``device`` (``MemAvailable`` of
    ``/proc/meminfo`` on the CPU), or None where unknown."""
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        free, _total = torch.cuda.mem_get_info(dev)
        return int(free)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_chunk(chunk: int, per_scenario: int, workers: int, capacity: int,
                available: int | None, device: str = "cpu") -> None:
    """Refuse a chunk (times workers) whose buffers would not fit in the memory available."""
    if available is None:
        return
    padded = -(-chunk // ALIGN) * ALIGN
    tail_bytes = 4 * 8 * capacity  # top-k buffer (up to 2K) and its partition copy
    need = workers * (padded * per_scenario + tail_bytes) + tail_bytes
    budget = int(_MEMORY_FRACTION * available)
    if need <= budget:
        return
    per_worker = (budget - tail_bytes) // workers - tail_bytes
    fit = (per_worker // per_scenario) // ALIGN * ALIGN
    hint = (f"Use --chunk {fit} or smaller" if fit >= ALIGN else
            "Lower --workers, the betas' tail (a larger smallest beta) or N")
    gib = 2.0**30
    raise UsageError(f"--chunk {chunk} with {workers} worker(s) needs about {need / gib:.2f} GiB "
                     f"on {device} ({per_scenario} bytes per scenario, plus "
                     f"{tail_bytes / gib:.2f} GiB for the {capacity} kept losses) but only "
                     f"{available / gib:.2f} GiB are available. {hint}.")


def check_workers(workers: Any) -> int:
    """A worker count >= 1, else :class:`UsageError`."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UsageError(f"--workers must be a whole number >= 1; got {workers!r}.")
    return workers


def _parse_dtype(dtype: Any) -> Any:
    import torch

    names = {"float32": torch.float32, "float64": torch.float64}
    if isinstance(dtype, torch.dtype) and dtype in names.values():
        return dtype
    if isinstance(dtype, str) and dtype in names:
        return names[dtype]
    raise UsageError(f'Unknown dtype "{dtype}". Use float32 or float64.')


class _Runner:
    """Simulates scenario ranges of one model and accumulates their robustness."""

    def __init__(self, model: Any, seed: int, chunk: int, device: Any, dtype: Any,
                 capacity: int):
        import copy

        import torch

        from stlsynth.rollout import check_dynamics
        from stlsynth.semantics.exact import exact_robustness

        self.spec, self.dynamics = model.spec, model.dynamics
        self.controller = copy.deepcopy(model.controller).to(device=device, dtype=dtype).eval()
        # A faulty plugin is named as such (method, step) before the long loop starts.
        check_dynamics(self.spec, self.dynamics, self.controller, device=device, dtype=dtype)
        self.robustness = exact_robustness(self.spec)
        self.seed, self.chunk, self.dtype = seed, chunk, dtype
        self.device = torch.device(device)
        self.capacity = capacity

    def chunk_robustness(self, start: int, stop: int) -> np.ndarray:
        """Exact robustness ``[stop - start]`` (float64) of scenarios ``start .. stop-1``."""
        import torch

        from stlsynth.rollout import rollout
        from stlsynth.sampling import sample_scenarios

        x0, params = sample_scenarios(self.spec, self.dynamics, start, stop, seed=self.seed,
                                      dtype=self.dtype, device=self.device)
        m = stop - start
        pad = -m % ALIGN
        if pad:
            x0 = torch.cat((x0, x0[:1].expand(pad, -1)))
            params = {k: torch.cat((v, v[:1].expand(pad))) for k, v in params.items()}
        with torch.no_grad():
            traj = rollout(self.dynamics, self.controller, x0, params, self.spec.horizon)
            rob = self.robustness(traj)[:m]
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
        """The accumulator of scenarios ``start .. stop-1``, simulated ``chunk`` at a time.

        On the CPU this runs on one torch thread (restored afterwards): with several, torch
        splits each batch at sizes that depend on the batch length, and a split that is not a
        multiple of the SIMD width puts some scenarios through a scalar loop whose
        ``exp``/``tanh`` can differ in the last bit. Use ``workers`` for parallelism.
        """
        import torch

        acc = RiskAccumulator(self.capacity)
        threads = torch.get_num_threads()
        if self.device.type == "cpu":
            torch.set_num_threads(1)
        try:
            for a in range(start, stop, self.chunk):
                b = min(a + self.chunk, stop)
                acc.update(self.chunk_robustness(a, b))
                if progress is not None:
                    progress(done + b - start, total if total is not None else stop - start)
        finally:
            torch.set_num_threads(threads)
        return acc


_WORKER: _Runner | None = None


def _init_worker(path: str, load_options: dict, seed: int, chunk: int, device: str, dtype: str,
                 capacity: int) -> None:
    import torch

    from stlsynth.modelfile import load_model

    global _WORKER
    torch.set_num_threads(1)
    _WORKER = _Runner(load_model(path, **load_options), seed, chunk, device,
                      _parse_dtype(dtype), capacity)


def _work(start: int, stop: int) -> RiskAccumulator:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(start, stop)


def _split(n: int, chunk: int, workers: int) -> list[tuple[int, int]]:
    """Chunk-aligned scenario ranges covering [0, n), about four per worker."""
    n_chunks = -(-n // chunk)
    per_task = max(1, -(-n_chunks // (4 * workers)))
    step = per_task * chunk
    return [(a, min(a + step, n)) for a in range(0, n, step)]


@dataclass(frozen=True)
class RiskReport:
    """What :func:`estimate_risk` found; :meth:`to_dict` for JSON.

    Attributes:
        levels: one :class:`BetaRisk` per requested beta, in the order asked.
        violation: P(robustness < 0) with its Clopper-Pearson interval.
        mean_robustness, min_robustness, max_robustness: over all N scenarios.
        n, seed, confidence, chunk, workers, device, dtype, seconds: what was run.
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
            "dtype": self.dtype, "seconds": self.seconds,
            "scenarios_per_second": self.n / self.seconds if self.seconds > 0 else None,
            "histogram": {"bin_width": hist.width, "edges_start": float(hist.edges()[0]),
                          "counts": hist.counts.tolist()},
        }


def _load(model: Any) -> Any:
    from stlsynth.modelfile import TrainedModel, load_model

    if isinstance(model, TrainedModel):
        return model
    if isinstance(model, str | Path):
        return load_model(model)
    raise UsageError(f"estimate_risk needs a model file path or a TrainedModel; got "
                     f"{type(model).__name__}.")


def estimate_risk(model: Any, n: Any = 1_000_000, betas: Iterable[float] = DEFAULT_BETAS,
                  seed: int = 0, confidence: float = 0.95, chunk: int = DEFAULT_CHUNK,
                  workers: int = 1, device: Any = "cpu", dtype: Any = "float32",
                  progress: ProgressFn | None = None) -> RiskReport:
    """Risk of a trained controller over scenarios ``0 .. N-1`` (the paper's problem (ii)).

    Each scenario (initial state and uncertain parameters) depends only on ``(seed, i)``;
    scenarios are simulated ``chunk`` at a time without gradients (batches padded to a
    multiple of :data:`ALIGN`), their exact robustness is added to a
    :class:`RiskAccumulator`, and ``workers > 1`` splits [0, N) over that many local
    processes (spawned, one torch thread each) and merges their summaries. The result is
    bitwise the same for any chunk size and worker count on the CPU (one torch thread per
    process); memory is O(chunk + tail).

    Args:
        model: a model file path or a loaded :class:`~stlsynth.modelfile.TrainedModel`.
        n: scenarios N (an int, or text such as ``"1e6"``).
        betas: the levels beta in (0, 1); each needs ``N (1 - beta) >= 1``.
        seed: scenario seed.
        confidence: level of the VaR upper bound and of the violation interval.
        chunk: scenarios simulated at once (per worker).
        workers: local processes.
        device: ``cpu`` or ``cuda[:N]``.
        dtype: ``float32`` (default: fast; chunk-independent thanks to the padding) or
            ``float64``.
        progress: called as ``progress(done, N)`` after every chunk (every task with workers).

    Raises:
        UsageError: bad N, beta, confidence, chunk, workers, device or dtype; a chunk too
            large for the memory; NaN/inf robustness.
        ModelFileError: a missing, damaged or unsafe model file.
    """
    import time

    import torch

    from stlsynth.rollout import resolve_device
    from stlsynth.spec import format_formula

    t0 = time.perf_counter()
    n = parse_count(n)
    betas = tuple(check_beta(b) for b in betas)
    if not betas:
        raise UsageError("Give at least one beta (e.g. --beta 0.99).")
    confidence = check_confidence(confidence)
    for beta in betas:
        tail_size(n, beta)
    chunk = parse_count(chunk, "--chunk")
    workers = check_workers(workers)
    dev = resolve_device(device)
    tdtype = _parse_dtype(dtype)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise UsageError(f"--seed must be a non-negative whole number; got {seed!r}.")
    trained = _load(model)
    capacity = tail_capacity(n, betas, confidence)
    itemsize = torch.empty(0, dtype=tdtype).element_size()
    per = bytes_per_scenario(trained.spec, itemsize)
    chunk = min(chunk, n)
    workers = min(workers, -(-n // chunk))
    check_chunk(chunk, per, workers, capacity, memory_available(dev), str(dev))

    if workers == 1:
        acc = _Runner(trained, seed, chunk, dev, tdtype, capacity).run(0, n, progress, n)
    else:
        acc = _run_workers(trained, n, seed, chunk, workers, str(dev), str(tdtype)[6:],
                           capacity, progress)
    levels = tuple(var_cvar(acc, betas, confidence))
    seconds = time.perf_counter() - t0
    return RiskReport(
        levels=levels, violation=violation(acc, confidence), mean_robustness=acc.mean(),
        min_robustness=acc.min_rob, max_robustness=acc.max_rob, n=n, seed=seed,
        confidence=confidence, chunk=chunk, workers=workers, device=str(dev),
        dtype=str(tdtype)[6:], seconds=seconds,
        model=str(trained.path) if trained.path is not None else None,
        dynamics=trained.spec.dynamics, formula=format_formula(trained.spec.formula),
        accumulator=acc)


def _run_workers(trained: Any, n: int, seed: int, chunk: int, workers: int, device: str,
                 dtype: str, capacity: int, progress: ProgressFn | None) -> RiskAccumulator:
    """Scenarios [0, n) over ``workers`` spawned processes, merged in range order."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from stlsynth.modelfile import save_model

    tasks = _split(n, chunk, workers)
    with tempfile.TemporaryDirectory(prefix="stlsynth-risk-") as tmp:
        load_options = getattr(trained, "load_options", {})  # as the model was loaded here
        if trained.path is not None and Path(trained.path).is_file():
            path = str(trained.path)
        else:  # an in-memory model: hand it to the workers through a model file
            path = str(save_model(Path(tmp) / "model.pt", spec=trained.spec,
                                  controller=trained.controller))
            load_options = {"trust_plugins": True}  # its plugin was vetted when it was built
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(path, load_options, seed, chunk, device, dtype,
                                           capacity)) as pool:
            futures = [pool.submit(_work, a, b) for a, b in tasks]
            acc = RiskAccumulator(capacity)
            done = 0
            try:
                for (a, b), fut in zip(tasks, futures, strict=True):
                    acc = acc.merge(fut.result())  # merged as they come: O(K) held here
                    done += b - a
                    if progress is not None:
                        progress(done, n)
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    return acc
