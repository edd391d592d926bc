"""The callbacks of the training loop, one small observer that :func:`~stlsynth.train.
ascent.ascend` calls after every step: validation on the fixed validation set, keep-best
(:class:`KeepBest`), the log, live progress, checkpoints, the early stop
(:class:`~stlsynth.train.early_stop.EarlyStop`) and the stop request of Ctrl-C / SIGTERM
(:class:`StopRequest`)."""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import Tensor

from stlsynth.train.ascent import Iterate, NonFinite, Run
from stlsynth.train.certify import quick_validate
from stlsynth.train.log import TrainLog
from stlsynth.train.options import BRANCHES, TrainOptions


@dataclass
class Kept:
    """An iterate keep-best holds: its ``score`` (the performance; a pair for the best
    effort, :func:`effort_score`), its ``iteration`` and flat ``theta [P]``, ``phi [Q]``."""

    score: Any
    iteration: int
    theta: Tensor
    phi: Tensor


@dataclass
class KeepBest:
    """Keep-best's state: the ``best`` feasible iterate (highest validated performance),
    while there is none the best ``effort``, and the ``first_feasible`` iteration (with
    the run's ``time_s`` then, ``first_feasible_s``)."""

    best: Kept | None = None
    effort: Kept | None = None
    first_feasible: int | None = None
    first_feasible_s: float | None = None

    def track(self, o: TrainOptions, v: dict, it: Iterate, iteration: int,
              time_s: float) -> None:
        """The bookkeeping after a validation ``v`` of the current iterate: the first
        feasible iteration, the best feasible iterate, and while there is none the best
        effort: among the iterates whose validated statistic is >= 0 (the spec itself
        holds at ``beta``, short of the margin) the one with the highest performance, else
        the highest statistic."""
        feasible = v["val_stat"] >= o.rho
        if self.first_feasible is None and feasible:
            self.first_feasible, self.first_feasible_s = iteration, time_s
        if (o.keep_best and feasible
                and (self.best is None or v["val_performance"] > self.best.score)):
            self.best = Kept(v["val_performance"], iteration, it.theta.clone(), it.phi.clone())
        score = effort_score(v)
        if (o.keep_best and self.best is None and math.isfinite(v["val_stat"])
                and (self.effort is None or score > self.effort.score)):
            self.effort = Kept(score, iteration, it.theta.clone(), it.phi.clone())

    def returned(self, o: TrainOptions, it: Iterate, iteration: int
                 ) -> tuple[Tensor, Tensor, int]:
        """``(theta, phi, iteration)`` to return: with ``keep_best`` the best feasible
        iterate, else (none feasible) the best effort; without it, or before any
        validation, the current one."""
        kept = self.best if self.best is not None else self.effort
        if o.keep_best and kept is not None:
            return kept.theta, kept.phi, kept.iteration
        return it.theta, it.phi, iteration

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"first_feasible": self.first_feasible,
                             "first_feasible_s": self.first_feasible_s}
        for key in ("best", "effort"):
            k = getattr(self, key)
            d[key] = None if k is None else {"perf": k.score, "iteration": k.iteration,
                                             "theta": k.theta.cpu(), "phi": k.phi.cpu()}
        return d

    @classmethod
    def from_dict(cls, s: dict, dev) -> KeepBest:
        out = cls(first_feasible=s.get("first_feasible"),
                  first_feasible_s=s.get("first_feasible_s"))
        for key in ("best", "effort"):
            b = s.get(key)
            if b is not None:
                score = (float(b["perf"]) if key == "best"
                         else tuple(float(x) for x in b["perf"]))
                setattr(out, key, Kept(score, int(b["iteration"]), b["theta"].to(dev),
                                       b["phi"].to(dev)))
        return out


def effort_score(v: dict) -> tuple[float, float]:
    """The best effort's order: satisfying at ``beta`` first, then performance there,
    else the validated statistic (``v`` from :func:`~stlsynth.train.certify.
    quick_validate`)."""
    if v["val_stat"] >= 0:
        return (1.0, v["val_performance"])
    return (0.0, v["val_stat"])


class Observer:
    """Called by the ascent after every step (:meth:`after_step`): validates every
    ``val_every`` iterations (and at the last), feeds keep-best and the early stop,
    writes the log every ``log_every``, reports ``progress`` every ``progress_every`` and
    a checkpoint (``snapshot()``, written by ``save``) every ``checkpoint_every``."""

    def __init__(self, o: TrainOptions, keep: KeepBest, logger: TrainLog, *,
                 log_every: int, progress: Callable[[dict], None] | None,
                 progress_every: int, checkpoint: Path | None, checkpoint_every: int,
                 save: Callable[[Path, Iterate], None], early_stop=None,
                 runtime_before: float = 0.0):
        self.o, self.keep, self.logger = o, keep, logger
        self.log_every, self.progress, self.progress_every = log_every, progress, progress_every
        self.checkpoint, self.checkpoint_every, self.save = checkpoint, checkpoint_every, save
        self.early_stop = early_stop
        self.history: list[dict] = []
        self.since = dict.fromkeys(BRANCHES, 0)
        self.runtime_before = runtime_before
        self.t_start = time.perf_counter()
        self.signals = StopRequest()
        self.stopped = False  # the early stop's verdict

    def start(self) -> None:
        """Start the clock of :meth:`runtime` (as the first stage begins)."""
        self.t_start = time.perf_counter()

    def runtime(self) -> float:
        """Wall time of the training loop, earlier processes of a resumed run included."""
        return self.runtime_before + time.perf_counter() - self.t_start

    def stop_requested(self) -> bool:
        return self.signals.requested

    def track(self, run: Run, it: Iterate, scheduled: bool = True) -> dict:
        """Validate the current iterate; the validation. ``scheduled``: a validation every
        run makes (every ``val_every``, a candidate's start), not one only a log or
        progress record asked for: only those feed keep-best and set the clock's
        ``first_feasible``, so neither the returned iterate nor the step size's schedule
        depends on the logging."""
        v = quick_validate(run.prob, run.val, it.theta, it.phi)
        if not math.isfinite(v["val_J"]):
            raise NonFinite(run.clock.iteration)
        if not scheduled:
            return v
        self.keep.track(self.o, v, it, run.clock.iteration, round(self.runtime(), 4))
        clock = run.clock
        if clock.first_feasible is None and v["val_stat"] >= self.o.rho:
            clock.first_feasible = clock.iteration
        return v

    def after_step(self, run: Run, it: Iterate, so, branch: str) -> None:
        o, clock, i = self.o, run.clock, run.clock.iteration
        self.since[branch] = self.since.get(branch, 0) + 1
        last = i == clock.total
        due_val = i % o.val_every == 0 or last
        due_log = i % self.log_every == 0 or last
        due_prog = self.progress is not None and (i % self.progress_every == 0 or last)
        if due_val or due_log or due_prog:
            v = self.track(run, it, scheduled=due_val)
            if self.early_stop is not None and due_val:
                self.stopped = self.early_stop.update(self.keep, i, i > clock.refine_start,
                                                      v["val_stat"])
        if due_log or due_prog:
            rec = {"iteration": i, "time_s": round(self.runtime(), 4),
                   "batch_performance": so.perf_mean.item(), "batch_J": so.J_mean.item(),
                   "batch_below_rho": so.below_rho.item(), "branch": branch,
                   "multiplier": it.w.item(), "branches": dict(self.since),
                   "eta": run.prob.etas(it.phi), **v}
            if due_log:
                rec["params"] = {k: t.tolist()
                                 for k, t in run.prob.phi_layout.views(it.phi).items()}
                self.history.append(rec)
                self.logger.write(rec)
            if due_prog:
                self.progress({**rec, "iters": clock.total, "iters_done": i})
            self.since = dict.fromkeys(BRANCHES, 0)
        if self.checkpoint is not None and self.checkpoint_every and \
                i % self.checkpoint_every == 0:
            self.runtime_before, self.t_start = self.runtime(), time.perf_counter()
            self.save(self.checkpoint, it)

    def extension(self, run: Run) -> int:
        """At the budget's end: the iterations the early stop's rule adds (0: none)."""
        if self.early_stop is None or self.stopped:
            return 0
        return self.early_stop.extension(self.keep, run.clock.iteration)

    def close(self) -> None:
        self.signals.restore()
        self.logger.close()


class StopRequest:
    """SIGINT and SIGTERM while training: the first one asks the loop to stop after the
    current iteration (also when it arrives inside a torch.compile, which must not be torn
    down mid-way); the model is still written. A second one interrupts at once. The previous
    handlers come back with :meth:`restore` (a no-op outside the main thread)."""

    def __init__(self) -> None:
        self.requested = False
        self.saved: dict[int, Any] = {}
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.saved[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)
        self.saved = {}
