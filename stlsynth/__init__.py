"""stlsynth: STL specifications to trained neural controllers with quantified risk.

The flow, one public function per step::

    spec = load_spec("specs/unicycle.stl")            # parse + check (no torch)
    rob = exact_robustness(spec)(traj)                 # [N, T+1, n] -> [N]
    cbf = SmoothCBF(spec)                              # the paper's Algorithm 1
    result = train(spec, rho=0.3, out="model.pt")      # the paper's Algorithm 2
    sim = simulate("model.pt", n=500)                  # closed-loop trajectories
    report = estimate_risk("model.pt", n=1_000_000)    # VaR / CVaR (Table III)

Names that need torch are imported on first use, so ``import stlsynth`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from stlsynth.errors import (
    ModelFileError,
    SpecError,
    SpecSyntaxError,
    StlsynthError,
    TrainingError,
    UsageError,
)
from stlsynth.spec import check_spec, format_formula, load_spec, parse_spec, spec_from_text

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    "exact_robustness": "stlsynth.semantics.exact",
    "robustness_signal": "stlsynth.semantics.exact",
    "SmoothCBF": "stlsynth.semantics.smooth",
    "performance": "stlsynth.semantics.reward",
    "Controller": "stlsynth.controller",
    "rollout": "stlsynth.rollout",
    "save_model": "stlsynth.modelfile",
    "load_model": "stlsynth.modelfile",
    "simulate": "stlsynth.simulate",
    "train": "stlsynth.train",
    "estimate_risk": "stlsynth.risk",
    "RiskAccumulator": "stlsynth.risk",
    "evaluate": "stlsynth.evaluate",
}

__all__ = [
    "ModelFileError", "SpecError", "SpecSyntaxError", "StlsynthError", "TrainingError",
    "UsageError", "check_spec", "format_formula", "load_spec", "parse_spec", "spec_from_text",
    "__version__", *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'stlsynth' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
