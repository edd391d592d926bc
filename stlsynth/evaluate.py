"""Robustness of recorded trajectories (what ``stlsynth eval`` computes).

    >>> res = evaluate_traces("specs/monitor_example.stl", "specs/monitor_example.csv")
    >>> res.satisfied, res.n, res.robustness[:2]

Exact robustness is the classic min/max semantics at step 0; ``satisfied`` counts
``robustness >= 0`` (the convention of ``simulate`` and ``risk``). With ``smooth`` (or a
model) the smooth CBF value of the paper's Algorithm 1 is reported too; it never exceeds
the exact robustness.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stlsynth.checks import check_finite_scores
from stlsynth.errors import UsageError, arg
from stlsynth.spec import format_formula, load_spec
from stlsynth.spec.model import Spec
from stlsynth.traces import read_traces


@dataclass(frozen=True)
class EvalResult:
    """Per-trace values (float64 ``[N]``), trace labels and the satisfied count."""

    spec: Spec
    ids: tuple[str, ...]
    robustness: np.ndarray
    smooth: np.ndarray | None
    satisfied: int
    smooth_source: str | None = None

    @property
    def n(self) -> int:
        return int(self.robustness.shape[0])

    def to_json(self) -> dict:
        """``{"robustness": [...], "satisfied": k, "n": N}`` (+ ``"smooth"``, ``"ids"``)."""
        out = {"robustness": self.robustness.tolist(), "satisfied": self.satisfied,
               "n": self.n, "ids": list(self.ids)}
        if self.smooth is not None:
            out["smooth"] = self.smooth.tolist()
            out["smooth_parameters"] = self.smooth_source
        return out


def _chunked(fn, data: np.ndarray) -> np.ndarray:
    """``fn`` over ``data [N, ...]`` in chunks of :data:`stlsynth.rollout.CHUNK` rows (the
    one chunk size that bounds peak memory everywhere)."""
    import torch

    from stlsynth.rollout import CHUNK

    out = []
    with torch.no_grad():
        for start in range(0, data.shape[0], CHUNK):
            chunk = torch.from_numpy(np.ascontiguousarray(data[start:start + CHUNK]))
            out.append(fn(chunk).detach().double().numpy())
    return np.concatenate(out)


def _model_cbf(spec: Spec, model_path: str | Path, load_options: dict | None = None):
    from stlsynth.modelfile import load_model

    model = load_model(model_path, **(load_options or {}))
    if model.cbf is None:
        raise UsageError(f'Model file "{model_path}" stores no CBF parameters; evaluate with '
                         f"{arg('smooth')} alone for the default ones.")
    if model.spec.states != spec.states:
        raise UsageError(f'Model file "{model_path}" was trained over the states '
                         f"{', '.join(model.spec.states)} ({model.spec.dynamics}), but this spec "
                         f"has {', '.join(spec.states)}. Give the spec the model was trained on.")
    if model.spec.formula != spec.formula:
        raise UsageError(f'Model file "{model_path}" was trained for the formula '
                         f'"{format_formula(model.spec.formula)}", not this spec\'s '
                         f'"{format_formula(spec.formula)}". Give the spec the model was trained '
                         "on.")
    differ = spec_differences(model.spec, spec)
    if differ:
        raise UsageError(f'Model file "{model_path}" was trained on a spec whose '
                         f"{' and '.join(differ)} differ from this spec's (the formula text is "
                         "the same), so its CBF parameters belong to another problem. Give the "
                         "spec the model was trained on.")
    return model.cbf


def spec_differences(a: Spec, b: Spec) -> list[str]:
    """What of the formula's meaning differs between specs ``a`` and ``b`` (the smooth CBF
    depends on all of it): ``"regions E1, E3"``, ``"weights"``, ``"horizon"``, ...; empty when
    they agree."""
    out = []
    names = sorted(n for n in set(a.regions) | set(b.regions)
                   if a.regions.get(n) != b.regions.get(n))
    if names:
        out.append(f"region{'s' if len(names) > 1 else ''} {', '.join(names)}")
    if a.weights != b.weights:
        out.append(f"weights ({a.weights} vs {b.weights})")
    if a.horizon != b.horizon:
        out.append(f"horizon ({a.horizon} vs {b.horizon})")
    if a.states != b.states:
        out.append("states")
    return out


def evaluate(spec: Spec, traces: np.ndarray, *, ids: tuple[str, ...] | None = None,
             smooth: bool = False, model_path: str | Path | None = None,
             dynamics: str | None = None, trust_plugins: bool = False) -> EvalResult:
    """Exact (and optionally smooth) robustness of ``traces`` float ``[N, steps, n]``.

    Args:
        spec: the checked spec.
        traces: trajectories, states in ``spec.states`` order, at least
            ``spec.needed_steps + 1`` steps; with the spec's ``substeps K``, judged on
            straight lines between the recorded steps.
        ids: a label per trace (default ``0..N-1``).
        smooth: also compute the smooth CBF with default parameters (beta ones, lambda
            from the seeded draw).
        model_path: take the smooth CBF's parameters from this trained model (implies
            ``smooth``).
        dynamics, trust_plugins: how that model's plugin may load
            (:func:`stlsynth.modelfile.load_model`).
    """
    from stlsynth.semantics import nnf, satisfied
    from stlsynth.semantics.exact import exact_robustness

    data = np.asarray(traces, dtype=np.float64)
    if spec.substeps > 1:  # recorded steps only: straight lines between them
        import torch

        from stlsynth.semantics.substeps import refine_linear

        data = refine_linear(torch.from_numpy(data), spec.substeps).numpy()
    rob = _chunked(exact_robustness(spec), data)
    smooth_values, source = None, None
    if smooth or model_path is not None:
        from stlsynth.semantics.smooth import SmoothCBF

        if model_path is not None:
            cbf = _model_cbf(spec, model_path, {"dynamics": dynamics,
                                                "trust_plugins": trust_plugins})
            source = f"model {model_path}"
        else:
            cbf, source = SmoothCBF(spec), "default (beta = 1, lambda from seed 0)"
        cbf = cbf.double().eval()
        smooth_values = _chunked(cbf, data)
    labels = ids if ids is not None else tuple(str(i) for i in range(data.shape[0]))
    constant = nnf.constant_value(spec) is not None  # spec true / false: +-inf is right
    for what, values in (("robustness", rob), ("smooth CBF value", smooth_values)):
        if values is not None:
            check_finite_scores(values, what, "trace", labels, infinite_ok=constant)
    return EvalResult(spec, labels, rob, smooth_values, int(satisfied(rob).sum()), source)


#: Options added after model files were first written, with the value that reproduces
#: what a file recorded before the option existed was trained with.
LEGACY_OPTIONS = {"warm_start": "random", "plan_milp": "off", "normalize_cap": 0.0,
                  "escalate": False, "plan_warmup": 0, "plan_first_perf_weight": 0.1,
                  "early_stop": 0, "extend": 0.0}


def training_options(options: dict) -> dict:
    """Training options as recorded in a model file (``TrainedModel.options``) as
    :class:`stlsynth.train.TrainOptions` keywords (lists back to tuples; keys this
    stlsynth does not know are dropped; a recorded set without an option of
    :data:`LEGACY_OPTIONS` gets the value that reproduces its run)."""
    from dataclasses import fields

    from stlsynth.train import TrainOptions

    names = {f.name for f in fields(TrainOptions)}
    out = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()
           if k in names}
    if out:
        out = {**{k: v for k, v in LEGACY_OPTIONS.items() if k not in out}, **out}
    return out


def validate_model(model, n: int = 10_000, seed: int = 2_147_483_647, *,
                   device: str = "cpu") -> dict[str, float]:
    """The paper's Table I columns of a trained model on ``n`` seeded scenarios, computed
    as training's own validation does (:func:`stlsynth.train.validate`) with the model's
    controller and CBF parameters and its recorded options: ``samples``, ``seed``,
    ``E_performance``, ``E_J``, ``E_robustness``, ``satisfied`` (fraction), ``J_q<q>``,
    ``robustness_q0.05``, ``robustness_min`` and ``seconds``.

    Args:
        model: a :class:`~stlsynth.modelfile.TrainedModel` or a model file path (loaded
            with :func:`~stlsynth.modelfile.load_model`'s defaults: no plugin code).
        n: scenarios (scenario i depends only on ``(seed, i)``).
        seed: scenario seed (default: the one training's final validation uses).
        device: ``cpu`` or ``cuda[:N]``.
    """
    import time

    from stlsynth.checks import check_count, check_seed
    from stlsynth.modelfile import TrainedModel, load_model
    from stlsynth.train import Problem, make_options, validate

    n, seed = check_count(n, "n"), check_seed(seed)
    if not isinstance(model, TrainedModel):
        model = load_model(model)
    if model.cbf is None:
        raise UsageError(f'Model "{model.path}" stores no CBF parameters, so its J cannot be '
                         "validated; give a model written by stlsynth train.")
    opts = {**training_options(model.options), "compile": False, "device": device}
    prob = Problem(model.spec, make_options(model.spec, **opts))
    theta = prob.theta_layout.flatten(dict(model.controller.named_parameters()))
    phi = prob.phi_layout.flatten(dict(model.cbf.named_parameters()))
    t0 = time.perf_counter()
    metrics = validate(prob, theta, phi, n, seed)
    metrics["seconds"] = time.perf_counter() - t0
    return metrics


def evaluate_traces(spec_path: str | Path, traces_path: str | Path, *, smooth: bool = False,
                    model_path: str | Path | None = None, dynamics: str | None = None,
                    trust_plugins: bool = False) -> EvalResult:
    """Load a spec and a trace file (.npy or .csv) and evaluate them (see :func:`evaluate`)."""
    spec = load_spec(spec_path)
    traces = read_traces(traces_path, spec)
    return evaluate(spec, traces.data, ids=traces.ids, smooth=smooth, model_path=model_path,
                    dynamics=dynamics, trust_plugins=trust_plugins)
