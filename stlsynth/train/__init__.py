"""Training a neural controller for an STL spec (the paper's Algorithm 2 and its successors).

Modules, one job each:

* :mod:`~stlsynth.train.options` -- :class:`TrainOptions`, presets, checks;
* :mod:`~stlsynth.train.problem` -- rollout + smooth J + reward over flat parameters,
  validation;
* :mod:`~stlsynth.train.step` -- the shared pieces of one iteration and :class:`StepOut`;
* one module per method: :mod:`~stlsynth.train.paper` (Algorithm 2),
  :mod:`~stlsynth.train.lagrangian` (eq. 9, fixed multiplier),
  :mod:`~stlsynth.train.primal_dual` (eq. 9, multiplier by dual ascent);
* :mod:`~stlsynth.train.loop` -- restarts, keep-best, checkpoints, resume, :func:`train`;
* :mod:`~stlsynth.train.log` -- the JSONL / CSV log.
"""

from __future__ import annotations

from stlsynth.train.log import TrainLog
from stlsynth.train.loop import TrainResult, _Trainer, train
from stlsynth.train.options import (
    BRANCHES,
    DECIDE,
    DEFAULT_MULTIPLIER,
    FINAL_VALIDATION_SEED,
    GRADS,
    METHODS,
    PAPER_PRESETS,
    PRESETS,
    TrainOptions,
    check_options,
    initial_multiplier,
    make_options,
    plain_options,
)
from stlsynth.train.paper import reduce_grads, switching_rule
from stlsynth.train.problem import FlatLayout, Problem, validate
from stlsynth.train.step import StepOut, compiled_step, make_step

__all__ = [
    "BRANCHES", "DECIDE", "DEFAULT_MULTIPLIER", "FINAL_VALIDATION_SEED", "GRADS", "METHODS",
    "PAPER_PRESETS", "PRESETS", "FlatLayout", "Problem", "StepOut", "TrainLog", "TrainOptions",
    "TrainResult", "_Trainer", "check_options", "compiled_step", "initial_multiplier",
    "make_options", "make_step", "plain_options", "reduce_grads", "switching_rule", "train",
    "validate",
]
