"""Training a neural controller for an STL spec (the paper's Algorithm 2 and its successors),
as a pipeline of four stages (docs/training.md):

* :mod:`~stlsynth.train.explore` -- the multi-start's candidates (random starts, plans),
  the escalated second round;
* :mod:`~stlsynth.train.select` -- scoring the candidates and keeping one;
* :mod:`~stlsynth.train.refine` -- the method's constrained ascent to the budget's end;
* :mod:`~stlsynth.train.certify` -- validation and the certificate;
* :mod:`~stlsynth.train.loop` -- :func:`train`, the four calls, checkpoints and resume
  (:mod:`~stlsynth.train.checkpoint`), Ctrl-C and NaN handling.

Around them: :mod:`~stlsynth.train.ascent` (the iterate, the clock, the iteration loop),
:mod:`~stlsynth.train.observer` (the callbacks: validation, keep-best, log, progress,
checkpoints) and :mod:`~stlsynth.train.early_stop`; :mod:`~stlsynth.train.options`
(:class:`TrainOptions`, presets; :mod:`~stlsynth.train.flags` its groups and help,
:mod:`~stlsynth.train.option_checks` its checks); :mod:`~stlsynth.train.problem` (rollout +
smooth J + reward over flat parameters, :mod:`~stlsynth.train.layout`);
:mod:`~stlsynth.train.method` (what a method is: the registry, :class:`StepOut`, the shared
pieces of a step) and one module per method (:mod:`~stlsynth.train.tail`,
:mod:`~stlsynth.train.paper`, :mod:`~stlsynth.train.lagrangian`,
:mod:`~stlsynth.train.primal_dual`); :mod:`~stlsynth.train.log` (the JSONL / CSV log).
"""

from __future__ import annotations

import importlib
from typing import Any

# Names -> the module that defines them, imported on first use: ``stlsynth.train.options``
# (which the CLI reads to build its flags) must not pull in torch.
_NAMES: dict[str, str] = {
    **dict.fromkeys(("TrainLog",), "log"),
    **dict.fromkeys(("TrainResult", "train"), "loop"),
    **dict.fromkeys(("BRANCHES", "DECIDE", "DEFAULT_MULTIPLIER", "FINAL_VALIDATION_SEED",
                     "GRADS", "METHODS", "PAPER_PRESETS", "PRESETS", "TrainOptions",
                     "check_options", "initial_multiplier", "make_options", "plain_options"),
                    "options"),
    **dict.fromkeys(("reduce_grads", "switching_rule"), "paper"),
    **dict.fromkeys(("Problem",), "problem"),
    **dict.fromkeys(("FlatLayout",), "layout"),
    **dict.fromkeys(("validate", "quick_validate", "certify_result"), "certify"),
    **dict.fromkeys(("REGISTRY", "StepOut", "compiled_step", "make_step"), "method"),
}

__all__ = sorted(_NAMES)


def __getattr__(name: str) -> Any:
    if name in _NAMES:
        value = getattr(importlib.import_module(f"stlsynth.train.{_NAMES[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'stlsynth.train' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(__all__) | set(globals()))
