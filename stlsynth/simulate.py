"""Simulate a trained model, or a spec with a freshly initialised controller (Fig. 3a).

    >>> res = simulate("models/unicycle.pt", n=500, seed=0)
    >>> res.summary["satisfied_fraction"], res.trajectories.shape    # (..., (500, 21, 3))
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from stlsynth.checks import (
    check_count,
    check_finite_scores,
    check_memory,
    check_seed,
    controller_bytes,
    parse_dtype,
)
from stlsynth.controller import Controller
from stlsynth.dynamics.base import Dynamics
from stlsynth.errors import UsageError, arg
from stlsynth.modelfile import TrainedModel, load_model_or_spec
from stlsynth.outputs import atomic_write, check_output_path
from stlsynth.rollout import CHUNK, resolve_device, simulate_chunks
from stlsynth.spec.model import Spec


@dataclass
class SimulationResult:
    """Closed-loop trajectories and their scores.

    Attributes:
        spec, dynamics: what was simulated: the checked spec and the plugin instance.
        trajectories: ``[N, H+1, n]`` float array, columns ``spec.states``.
        robustness: ``[N]`` exact robustness at step 0.
        performance: ``[N]`` discounted reward over the spec's window (None without reward).
        satisfied: ``[N]`` bool, ``robustness >= 0``.
        x0, params: the sampled initial states ``[N, n]`` and parameters ``{name: [N]}``.
        summary: plain-data digest (fractions, means, minima, what was simulated).
        paths: with the spec's ``substeps K > 1``, the refined trajectories
            ``[N, H*K+1, n]`` the semantics judged (steps and intermediate states); else None.
    """

    spec: Spec
    dynamics: Dynamics
    trajectories: np.ndarray
    robustness: np.ndarray
    performance: np.ndarray | None
    satisfied: np.ndarray
    x0: np.ndarray
    params: dict[str, np.ndarray]
    summary: dict = field(default_factory=dict)
    paths: np.ndarray | None = None


def fresh_controller(dynamics: Dynamics, hidden: tuple[int, ...] | None = None,
                     activation: str = "tanh", seed: int = 0) -> Controller:
    """An untrained controller with the plugin's default hidden sizes, seeded by ``seed``."""
    return Controller(dynamics.n_states, dynamics.n_controls,
                      tuple(hidden) if hidden else tuple(dynamics.default_hidden), activation,
                      generator=torch.Generator().manual_seed(check_seed(seed)))


def simulate(model_or_spec: TrainedModel | Spec | str | Path, n: int = 500, seed: int = 0,
             device: str | torch.device = "cpu", *, hidden: tuple[int, ...] | None = None,
             activation: str | None = None, controller_seed: int | None = None,
             chunk_size: int = CHUNK, dtype: torch.dtype | str | None = None,
             dynamics: str | None = None, trust_plugins: bool = False) -> SimulationResult:
    """Sample ``n`` scenarios (seeded) and simulate them in closed loop.

    Args:
        model_or_spec: a model file / :class:`TrainedModel` (its trained controller), or a
            spec file / :class:`Spec` (a fresh controller: ``hidden`` (default: the plugin's),
            ``activation`` (default tanh), initialised from ``controller_seed``, default
            ``seed``; these three are refused for a model, whose controller is fixed).
        n: number of trajectories.
        seed: scenario seed (scenario i depends only on (seed, i)).
        device: ``cpu`` or ``cuda[:N]``.
        dtype: simulation dtype (default: the model's, float32 for a fresh controller).
        dynamics, trust_plugins: how a model file's plugin may load
            (:func:`stlsynth.modelfile.load_model`); ``dynamics`` is refused for a spec.
    """
    n = check_count(n, arg("n"))
    dev = resolve_device(device)
    dtype = parse_dtype(dtype) if dtype is not None else None
    obj = load_model_or_spec(model_or_spec, dynamics=dynamics, trust_plugins=trust_plugins)
    from stlsynth.dynamics.registry import make
    from stlsynth.semantics import satisfied
    from stlsynth.semantics.exact import exact_robustness
    from stlsynth.semantics.reward import performance

    if isinstance(obj, TrainedModel):
        given = [k for k, v in (("hidden", hidden), ("activation", activation),
                                ("controller_seed", controller_seed)) if v is not None]
        if given:
            raise UsageError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} "
                             "only to a spec's fresh controller; a model file's controller is "
                             f"the trained one. Leave out {', '.join(given)}, or simulate the "
                             "spec file instead.")
        spec, plugin, controller = obj.spec, obj.dynamics, obj.controller
        source = {"kind": "model", "path": str(obj.path) if obj.path else None}
    else:
        spec = obj
        if dynamics is not None:
            raise UsageError("dynamics applies only to a model file; a spec file names its "
                             'plugin on its own "dynamics" line. Edit that line instead.')
        if spec.dynamics is None:
            raise UsageError("This spec declares signals, not dynamics, so there is nothing to "
                             "simulate. Use stlsynth eval on recorded traces instead.")
        base = Path(spec.filename).parent if spec.filename else None
        plugin = make(spec.dynamics, base)
        cseed = seed if controller_seed is None else controller_seed
        layers = tuple(hidden) if hidden else tuple(plugin.default_hidden)
        item = torch.empty((), dtype=dtype or torch.float32).element_size()
        check_memory(controller_bytes(plugin.n_states, plugin.n_controls, layers,
                                      min(n, chunk_size), item),
                     f"A controller with hidden sizes {list(layers)} simulating "
                     f"{min(n, chunk_size):,} trajectories at once", "Choose smaller hidden "
                     f"sizes (e.g. {arg('hidden', '16,16')}) or a smaller {arg('n')}.", dev)
        controller = fresh_controller(plugin, layers, activation or "tanh", cseed)
        source = {"kind": "spec (untrained controller)", "path": spec.filename,
                  "controller_seed": cseed, "hidden": list(controller.hidden)}
    controller = controller.to(device=dev, dtype=dtype or next(controller.parameters()).dtype)
    _check_memory(spec, n, chunk_size, next(controller.parameters()).dtype)
    rob_fn = exact_robustness(spec)
    perf_fn = performance(spec) if spec.reward is not None else None
    trajs, robs, perfs, x0s, pars, fines = [], [], [], [], [], []
    scores = {"robustness": rob_fn} if perf_fn is None else {"robustness": rob_fn,
                                                              "performance": perf_fn}
    for ch in simulate_chunks(spec, plugin, controller, n, seed=seed, chunk_size=chunk_size,
                              scores=scores):  # the runner risk uses: the same robustness
        trajs.append(ch.traj.cpu())
        if ch.fine is not None:
            fines.append(ch.fine.cpu())
        robs.append(ch.scores["robustness"].cpu())
        if perf_fn is not None:
            perfs.append(ch.scores["performance"].cpu())
        x0s.append(ch.x0.cpu())
        pars.append({k: v.cpu() for k, v in ch.params.items()})
    rob = torch.cat(robs).double().numpy()
    _check_finite(spec, trajs, rob)
    perf = torch.cat(perfs).double().numpy() if perf_fn is not None else None
    if perf is not None:
        check_finite_scores(perf, "performance")
    sat = satisfied(rob)
    summary = {
        "source": source, "dynamics": spec.dynamics, "n": n, "seed": seed,
        "horizon": spec.horizon, "device": str(dev),
        "satisfied_fraction": float(sat.mean()), "violations": int((~sat).sum()),
        "robustness_mean": float(rob.mean()), "robustness_min": float(rob.min()),
        "robustness_max": float(rob.max()),
        "performance_mean": float(perf.mean()) if perf is not None else None,
        "performance_min": float(perf.min()) if perf is not None else None,
        "reward_window": ([spec.reward.start, spec.reward.end]
                          if spec.reward is not None else None),
    }
    if spec.substeps > 1:
        from stlsynth.summary import substeps_text

        summary["substeps"] = {"count": spec.substeps, "path": substeps_text(spec, plugin)}
    return SimulationResult(
        spec=spec, dynamics=plugin, trajectories=torch.cat(trajs).numpy(), robustness=rob,
        performance=perf, satisfied=sat, x0=torch.cat(x0s).numpy(),
        params={k: torch.cat([p[k] for p in pars]).numpy() for k in pars[0]}, summary=summary,
        paths=torch.cat(fines).numpy() if fines else None)


def _check_memory(spec: Spec, n: int, chunk_size: int, dtype: torch.dtype) -> None:
    """Refuse ``n`` whose kept trajectories (every one is returned) would not fit in RAM."""
    from stlsynth.checks import bytes_per_scenario, memory_available
    from stlsynth.rollout import ALIGN, padded_rows

    item = torch.empty((), dtype=dtype).element_size()
    # trajectories twice (chunks + their concatenation), x0 and parameters, scores (float64)
    rows = spec.horizon + 2 + (spec.horizon * spec.substeps + 1 if spec.substeps > 1 else 0)
    per_traj = 2 * item * rows * len(spec.states) + 8 * (len(spec.params) + 4)
    batch = padded_rows(min(n, chunk_size)) * bytes_per_scenario(spec, item)  # padded rows
    need = n * per_traj + batch
    available = memory_available("cpu")
    if available is None or need <= 0.8 * available:
        return
    gib = 2.0**30
    if ALIGN * bytes_per_scenario(spec, item) + per_traj > 0.8 * available:
        raise UsageError(f"A horizon of {spec.horizon:,} steps needs about "
                         f"{(ALIGN * bytes_per_scenario(spec, item) + per_traj) / gib:.1f} GiB "
                         f"even for one trajectory (every batch is simulated as {ALIGN} rows), "
                         f"but only {available / gib:.1f} GiB are available. Shorten the "
                         "spec's horizon.")
    fit = max(int((0.8 * available - batch) // per_traj), 1)
    raise UsageError(f"{arg('n', n)} keeps every trajectory in memory, about "
                     f"{need / gib:.1f} GiB, but only {available / gib:.1f} GiB are available. "
                     f"Use {arg('n', fit)} or fewer; for "
                     "statistics over many scenarios use stlsynth risk, which keeps none.")


def _check_finite(spec: Spec, trajs: list[torch.Tensor], rob: np.ndarray) -> None:
    """Refuse trajectories with NaN/inf states or robustness, naming the first one."""
    first, count, start = None, 0, 0
    for t in trajs:
        nonfinite = ~torch.isfinite(t)
        count += int(nonfinite.any(2).any(1).sum())
        if first is None and bool(nonfinite.any()):
            i, k, j = (int(v) for v in nonfinite.nonzero()[0])
            first = (start + i, k, spec.states[j])
        start += t.shape[0]
    if first is not None:
        raise UsageError(f"{count} of {start} trajectories reached a NaN or infinite state (first: "
                         f'trajectory {first[0]} at step {first[1]}, state "{first[2]}"). The '
                         "dynamics plugin's step is undefined there; bound its inputs or fix "
                         "the step.")
    from stlsynth.semantics.nnf import constant_value

    check_finite_scores(rob, "robustness", infinite_ok=constant_value(spec) is not None)


#: The trajectory files :func:`save_trajectories` writes.
SAVE_SUFFIXES = (".npy", ".csv")


def check_save_path(path: str | Path, inputs: Iterable[str | Path | None] = ()) -> Path:
    """The path if trajectories can be saved there (``.npy``/``.csv``, writable folder,
    none of ``inputs``)."""
    return check_output_path(path, SAVE_SUFFIXES, "trajectories", inputs)


def save_trajectories(result: SimulationResult, path: str | Path) -> Path:
    """Write ``result.trajectories`` as ``.npy`` ``[N, H+1, n]`` or ``.csv`` (columns
    ``trace, step, <states>``), the formats ``stlsynth eval`` reads."""
    p = check_save_path(path, (result.summary.get("source", {}).get("path"),))
    with atomic_write(p, "trajectories") as fh:
        _write_trajectories(result, p.suffix.lower(), fh)
    return p


def _write_trajectories(result: SimulationResult, suffix: str, fh) -> None:
    traj = result.trajectories
    if suffix == ".npy":
        np.save(fh, traj)
    else:
        n, t, s = traj.shape
        trace = np.repeat(np.arange(n), t)
        step = np.tile(np.arange(t), n)
        table = np.column_stack((trace, step, traj.reshape(n * t, s)))
        header = ",".join(("trace", "step", *result.spec.states))
        fmt = ["%d", "%d"] + ["%.9g"] * s
        np.savetxt(fh, table, delimiter=",", header=header, comments="", fmt=fmt)
