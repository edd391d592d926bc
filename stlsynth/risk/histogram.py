"""Streaming histogram with a fixed rule: bins depend only on the global min and max, so
histograms of disjoint parts merge exactly."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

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
