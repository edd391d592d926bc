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
