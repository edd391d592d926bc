"""The refine stage: the method's constrained ascent from the kept candidate (or, without
a multi-start, from the initial iterate) to the end of the budget, or until the early stop
(:mod:`~stlsynth.train.early_stop`) ends it."""

from __future__ import annotations

from stlsynth.train.ascent import Iterate, Run, ascend


def refine(run: Run, it: Iterate) -> Iterate:
    """``it`` stepped until the clock reaches its total (the observer's callbacks after
    every step, the learning-rate schedule from ``clock.refine_start``)."""
    return ascend(run, it, run.clock.total)
