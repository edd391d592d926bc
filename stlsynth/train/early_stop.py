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

P = 0 turns it off. The state (the best performance at each recent validation) is saved
with a checkpoint, so a resumed run stops where the uninterrupted one does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from stlsynth.train.observer import KeepBest
from stlsynth.train.options import TrainOptions


@dataclass
class EarlyStop:
    """The early stop's rule and state: ``patience`` (validations; 0: off), ``tol``,
    ``constant`` (the reward is constant), ``bests`` (the best feasible performance at each
    validation since the multi-start, the last ``patience + 1``) and ``stopped_at``."""

    patience: int
    tol: float
    constant: bool = False
    bests: list = field(default_factory=list)
    stopped_at: int | None = None

    @classmethod
    def of(cls, o: TrainOptions, constant: bool) -> EarlyStop:
        return cls(o.early_stop if o.keep_best else 0, o.early_stop_tol, constant)

    @property
    def active(self) -> bool:
        return self.patience > 0

    def update(self, keep: KeepBest, iteration: int, refining: bool) -> bool:
        """After a validation at ``iteration`` (``refining``: past the multi-start) and
        keep-best's update: whether training stops here."""
        if keep.best is None:
            self.bests.clear()
            return False
        if self.constant:
            self.stopped_at = iteration
            return True
        if not refining:
            return False
        self.bests = [*self.bests, keep.best.score][-(self.patience + 1):]
        if len(self.bests) <= self.patience:
            return False
        rise, now = self.bests[-1] - self.bests[0], self.bests[-1]
        if rise <= self.tol * abs(now):
            self.stopped_at = iteration
            return True
        return False

    def record(self, stopped: bool) -> dict:
        """Plain data for the metrics and the model file: the rule and what it did."""
        rule = ("off" if not self.active else
                "constant reward: stop at the first validation meeting the requirement"
                if self.constant else
                f"stop once the requirement holds on validation and the best feasible "
                f"performance rose by at most {self.tol:g} x |best| over {self.patience} "
                "validations (after the multi-start)")
        return {"patience": self.patience, "tol": self.tol, "constant_reward": self.constant,
                "rule": rule, "stopped": bool(stopped), "stopped_at": self.stopped_at}

    def to_dict(self) -> dict:
        return {"bests": list(self.bests), "stopped_at": self.stopped_at}

    def restore(self, s: dict | None) -> None:
        if s:
            self.bests = [float(b) for b in s.get("bests", [])]
            self.stopped_at = s.get("stopped_at")
