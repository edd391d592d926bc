"""The refine stage: the method's constrained ascent from the kept candidate (or, without
a multi-start, from the initial iterate) to the end of the budget, or until the early stop
(:mod:`~stlsynth.train.early_stop`) ends it; a run whose requirement has not held by then
but is still progressing gets the rule's one extension of the budget."""

from __future__ import annotations

from stlsynth.train.ascent import Iterate, Run, ascend


def refine(run: Run, it: Iterate) -> Iterate:
    """``it`` stepped until the clock reaches its total (the observer's callbacks after
    every step, the learning-rate schedule from ``clock.refine_start``), then through the
    extension the observer grants there, if any (``clock.total`` grows by it)."""
    clock = run.clock
    it = ascend(run, it, clock.total)
    if clock.iteration >= clock.total and (extra := run.observer.extension(run)):
        clock.total += extra
        it = ascend(run, it, clock.total)
    return it
