"""The mergeable accumulator: an exact summary of a stream of robustness values."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from stlsynth.errors import UsageError
from stlsynth.risk.exact import _scaled_to_float, exact_sum
from stlsynth.risk.histogram import StreamingHistogram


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
