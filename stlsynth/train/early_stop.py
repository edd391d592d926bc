"""The early stop, a callback of the observer: training ends once the work is done.

The rule (``early_stop`` = P validations, ``early_stop_tol`` = tol; docs/training.md):

* with ``keep_best`` only (keep-last returns the last iterate, which a stop would change);
* **a reward that varies**: at a validation after the multi-start, stop when an iterate
  has met the requirement on the validation set and the best such iterate's validated
  performance rose by at most ``tol * |best|`` over the last P validations;
* **a constant reward** (``reward 0``, or no reward line): stop at the first validation at
  which an iterate meets the requirement, multi-start included. Keep-best keeps the first
  feasible iterate whatever follows (no later one can have a strictly higher constant
  performance, nor a later candidate a higher score), so the returned controller, its
  margin and its certificate are those of the full run.

The other side of the same rule, **the budget's extension** (``extend`` = e): a run whose
work is not done but still progressing does not stop at an arbitrary budget. When the
budget ends with no validated iterate meeting the requirement, and the best validated
statistic so far rose over the last P validations (after the multi-start), the budget grows
once by ``ceil(e * iters)`` iterations. During the extension the run also ends when that
statistic stalls (no rise over P validations); once an iterate meets the requirement the
rule above applies. A run that met the requirement, or whose statistic had stalled, ends at
its budget as before, so the extension changes no run that finds a feasible iterate in
time.

P = 0 turns both off. The state (the best performance, or statistic, at each recent
validation, and the extension) is saved with a checkpoint, so a resumed run stops, and
extends, where the uninterrupted one does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from stlsynth.train.observer import KeepBest
from stlsynth.train.options import TrainOptions


@dataclass
class EarlyStop:
    """The early stop's rule and state: ``patience`` (validations; 0: off), ``tol``,
    ``constant`` (the reward is constant), ``bests`` (the best feasible performance at each
    validation since the multi-start, the last ``patience + 1``), ``stopped_at`` and
    ``reason`` (``plateau``, ``constant`` or ``stalled``); the extension's ``extend_iters``
    (the most it adds; 0: never), ``stats`` (while none is feasible, the best validated
    statistic at each validation since the multi-start, the last ``patience + 1``) and
    ``extended_at`` (the iteration it added ``extend_iters`` at; None: not yet)."""

    patience: int
    tol: float
    constant: bool = False
    bests: list = field(default_factory=list)
    stopped_at: int | None = None
    reason: str | None = None
    extend_iters: int = 0
    stats: list = field(default_factory=list)
    extended_at: int | None = None

    @classmethod
    def of(cls, o: TrainOptions, constant: bool) -> EarlyStop:
        patience = o.early_stop if o.keep_best else 0
        extend = math.ceil(o.extend * o.iters) if patience else 0
        return cls(patience, o.early_stop_tol, constant, extend_iters=extend)

    @property
    def active(self) -> bool:
        return self.patience > 0

    @property
    def extended_by(self) -> int:
        """The iterations the extension added (0: none)."""
        return 0 if self.extended_at is None else self.extend_iters

    def update(self, keep: KeepBest, iteration: int, refining: bool, stat: float) -> bool:
        """After a validation at ``iteration`` (``refining``: past the multi-start; ``stat``:
        its validated statistic) and keep-best's update: whether training stops here."""
        if keep.best is None:
            self.bests.clear()
            if refining and self.extend_iters:
                best = max(stat, self.stats[-1]) if self.stats else stat
                self.stats = [*self.stats, best][-(self.patience + 1):]
                if self.extended_by and not self._rising():
                    return self._stop(iteration, "stalled")
            return False
        if self.constant:
            return self._stop(iteration, "constant")
        if not refining:
            return False
        self.bests = [*self.bests, keep.best.score][-(self.patience + 1):]
        if len(self.bests) <= self.patience:
            return False
        rise, now = self.bests[-1] - self.bests[0], self.bests[-1]
        if rise <= self.tol * abs(now):
            return self._stop(iteration, "plateau")
        return False

    def _stop(self, iteration: int, reason: str) -> bool:
        self.stopped_at, self.reason = iteration, reason
        return True

    def _rising(self) -> bool:
        """The best validated statistic rose over the last ``patience`` validations."""
        return len(self.stats) > self.patience and self.stats[-1] > self.stats[0]

    def extension(self, keep: KeepBest, iteration: int) -> int:
        """At the budget's end (``iteration``): the iterations to add, once (0: none)."""
        if (self.extend_iters and self.extended_at is None and keep.best is None
                and self._rising()):
            self.extended_at = iteration
            return self.extend_iters
        return 0

    def record(self, stopped: bool) -> dict:
        """Plain data for the metrics and the model file: the rule and what it did."""
        rule = ("off" if not self.active else
                "constant reward: stop at the first validation meeting the requirement"
                if self.constant else
                f"stop once the requirement holds on validation and the best feasible "
                f"performance rose by at most {self.tol:g} x |best| over {self.patience} "
                "validations (after the multi-start)")
        if self.extend_iters:
            rule += (f"; with no validated iterate meeting the requirement at the budget's end "
                     f"and the best validated statistic still rising over {self.patience} "
                     f"validations, up to {self.extend_iters} more iterations (ending if it "
                     f"stalls for {self.patience})")
        return {"patience": self.patience, "tol": self.tol, "constant_reward": self.constant,
                "rule": rule, "stopped": bool(stopped), "stopped_at": self.stopped_at,
                "reason": self.reason if stopped else None,
                "extend_iters": self.extend_iters, "extended_by": self.extended_by,
                "extended_at": self.extended_at}

    def to_dict(self) -> dict:
        return {"bests": list(self.bests), "stopped_at": self.stopped_at,
                "reason": self.reason, "stats": list(self.stats),
                "extended_at": self.extended_at}

    def restore(self, s: dict | None) -> None:
        if s:
            self.bests = [float(b) for b in s.get("bests", [])]
            self.stopped_at, self.reason = s.get("stopped_at"), s.get("reason")
            self.stats = [float(b) for b in s.get("stats", [])]
            self.extended_at = s.get("extended_at")
