"""stlsynth: STL specifications to trained neural controllers with quantified risk.

The flow, one public function per step::

    spec = load_spec("specs/unicycle.stl")                 # parse + check (no torch)
    rob = exact_robustness(spec)(traj)                      # [N, T+1, n] -> [N]
    cbf = SmoothCBF(spec)                                   # the paper's Algorithm 1
    result = train_controller(spec, rho=0.3, out="m.pt")    # P(rob >= rho) >= beta
    sim = simulate_controller("m.pt", n=500)                # closed-loop trajectories
    ev = evaluate_robustness(spec, traces)                  # robustness of recorded traces
    report = estimate_risk("m.pt", n=1_000_000)             # VaR / CVaR (Table III)

No public function shares its name with a submodule: ``stlsynth.train``,
``stlsynth.simulate``, ``stlsynth.evaluate`` and ``stlsynth.rollout`` are always the
modules (whether or not they were imported before), and the functions are
:func:`train_controller`, :func:`simulate_controller`, :func:`evaluate_robustness` and
:func:`closed_loop_rollout`. Every public name and where it lives is :data:`PUBLIC`.

Names that need torch are imported on first use, so ``import stlsynth`` stays light.
"""

from __future__ import annotations

import importlib
import importlib.util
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

#: Public name -> ``"module:attribute"`` it stands for (imported on first use).
PUBLIC: dict[str, str] = {
    # the flow
    "exact_robustness": "stlsynth.semantics.exact:exact_robustness",
    "robustness_signal": "stlsynth.semantics.exact:robustness_signal",
    "satisfied": "stlsynth.semantics:satisfied",
    "SmoothCBF": "stlsynth.semantics.smooth:SmoothCBF",
    "performance": "stlsynth.semantics.reward:performance",
    "train_controller": "stlsynth.train:train",
    "simulate_controller": "stlsynth.simulate:simulate",
    "closed_loop_rollout": "stlsynth.rollout:rollout",
    "evaluate_robustness": "stlsynth.evaluate:evaluate",
    "evaluate_traces": "stlsynth.evaluate:evaluate_traces",
    "validate_model": "stlsynth.evaluate:validate_model",
    "estimate_risk": "stlsynth.risk:estimate_risk",
    "RiskAccumulator": "stlsynth.risk:RiskAccumulator",
    "save_model": "stlsynth.modelfile:save_model",
    "load_model": "stlsynth.modelfile:load_model",
    "load_model_or_spec": "stlsynth.modelfile:load_model_or_spec",
    # what a library user and a plugin author need
    "Spec": "stlsynth.spec.model:Spec",
    "Controller": "stlsynth.controller:Controller",
    "Dynamics": "stlsynth.dynamics.base:Dynamics",
    "ParamInfo": "stlsynth.dynamics.base:ParamInfo",
    "register_dynamics": "stlsynth.dynamics.registry:register",
    "TrainOptions": "stlsynth.train:TrainOptions",
    "TrainResult": "stlsynth.train:TrainResult",
    "TrainedModel": "stlsynth.modelfile:TrainedModel",
    "SimulationResult": "stlsynth.simulate:SimulationResult",
    "EvalResult": "stlsynth.evaluate:EvalResult",
    "RiskReport": "stlsynth.risk:RiskReport",
}

__all__ = [
    "ModelFileError", "SpecError", "SpecSyntaxError", "StlsynthError", "TrainingError",
    "UsageError", "check_spec", "format_formula", "load_spec", "parse_spec", "spec_from_text",
    "__version__", *PUBLIC,
]


def __getattr__(name: str) -> Any:
    if name in PUBLIC:
        module, attr = PUBLIC[name].split(":")
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    if importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f"{__name__}.{name}")  # a submodule, as after import
    raise AttributeError(f"module 'stlsynth' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
