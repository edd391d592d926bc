"""Training as a pipeline of four stages (docs/training.md)::

    explore  -> the multi-start's candidates (random starts, plans), scored as they end
    (escalate, explore again: a second round at a larger eta, when none met rho)
    select   -> the kept candidate continues
    refine   -> the method's constrained ascent to the budget's end (or the early stop)
    certify  -> final validation and the certificate of the returned iterate

Each stage is a function of plain dataclasses (:class:`~stlsynth.train.ascent.Iterate`,
:class:`~stlsynth.train.select.SearchState`, :class:`~stlsynth.train.observer.KeepBest`,
:class:`~stlsynth.train.ascent.Clock`); validation, keep-best, the log, progress,
checkpoints and the early stop are callbacks of one observer. :func:`train` reads as
those calls, plus checkpoints and resume (bit-for-bit), Ctrl-C and NaN handling.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from stlsynth.controller import Controller
from stlsynth.errors import TrainingError, UsageError, arg
from stlsynth.outputs import check_outputs
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec.model import Spec
from stlsynth.train.ascent import (
    Clock,
    Iterate,
    NonFinite,
    Run,
    first_phase_record,
    initial_iterate,
)
from stlsynth.train.certify import certify_result
from stlsynth.train.checkpoint import clock_dict, load_checkpoint, restore
from stlsynth.train.early_stop import EarlyStop
from stlsynth.train.explore import escalate, escalation_eta, explore
from stlsynth.train.guard import (
    check_call,
    check_plugin,
    resume_options,
    spec_files,
    train_outputs,
)
from stlsynth.train.log import TrainLog
from stlsynth.train.method import compiled_step
from stlsynth.train.observer import KeepBest, Observer
from stlsynth.train.options import _VAL_SEED_OFFSET, make_options, plain_options
from stlsynth.train.problem import Problem
from stlsynth.train.refine import refine
from stlsynth.train.select import SearchState, select


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        controller, cbf: the trained modules (the returned iterate).
        metrics: the final validation (Table I columns), the ``certificate``
            (:func:`~stlsynth.train.certify.certify`), the final ``multiplier``, runtime,
            iterations, ``first_feasible`` (the first validated iteration meeting the
            requirement on the validation set and the time it took, None if none did) and
            ``early_stop`` (its rule and whether it stopped the run).
        options: the options used (plain data).
        iterations: iterations run in total (resumed runs included).
        best_iteration: the iterate returned (the last one unless ``keep_best``: the best
            feasible one, or with none feasible the best effort).
        branches: how often each branch was taken (perf / stl / slow for ``paper``; the
            method's name for the others).
        runtime_s: wall time of the training loop (this process).
        interrupted: stopped early by Ctrl-C or SIGTERM (the model was still written).
        out: the model file written (or None).
    """

    controller: Controller
    cbf: SmoothCBF
    metrics: dict
    options: dict
    iterations: int
    best_iteration: int
    branches: dict
    runtime_s: float
    interrupted: bool = False
    out: Path | None = None
    history: list = field(default_factory=list)


def train(spec: Spec, *, preset: str | None = None, out: str | Path | None = None,
          log: str | Path | None = None, log_every: int = 100, checkpoint: str | Path | None = None,
          checkpoint_every: int = 0, resume: str | Path | None = None,
          progress: Callable[[dict], None] | None = None, progress_every: int = 100,
          **options: Any) -> TrainResult:
    """Train a controller (and its CBF parameters) for ``spec``: explore, select, refine,
    certify.

    Args:
        spec: a checked control spec (dynamics declared; without a reward line: pure
            satisfaction, the performance is 0 and the requirement is the objective).
        preset: ``default`` or ``paper`` (Algorithm 2 as printed with the authors' settings
            for the unicycle / quadrotor); explicit ``options`` override it.
        out: model file to write at the end (also on Ctrl-C; the last good model on NaN).
        log: training log, ``.jsonl`` (header + one record per logged iteration) or ``.csv``.
        log_every: iterations between log records.
        checkpoint, checkpoint_every: write a resumable checkpoint (a model file with the
            optimiser and RNG state) to ``checkpoint`` every so many iterations (0: never).
        resume: continue from a checkpoint; the result is the same as an uninterrupted run.
        progress: called with a dict of live metrics every ``progress_every`` iterations.
        **options: fields of :class:`~stlsynth.train.options.TrainOptions`.

    Returns:
        A :class:`TrainResult` (final validation on ``validation_samples`` fresh samples).

    Raises:
        UsageError: bad options or paths. TrainingError: NaN/inf (last good model kept).
    """
    check_call(spec, dict(out=out, log=log, checkpoint=checkpoint, resume=resume), options)
    for name, v in (("log_every", log_every), ("progress_every", progress_every)):
        if not isinstance(v, int) or v < 1:
            raise UsageError(f"{arg(name)} must be a positive integer, got {v!r}.")
    if not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise UsageError(f"{arg('checkpoint_every')} must be >= 0 (0: never), got "
                         f"{checkpoint_every!r}.")
    if checkpoint_every and checkpoint is None:
        raise UsageError(f"{arg('checkpoint_every')} needs a {arg('checkpoint')} path to write "
                         "the checkpoints to.")
    state = None
    if resume is not None:
        state, saved = load_checkpoint(resume, spec)
        options = resume_options(resume, saved, options, int(state["iteration"]), preset)
        preset = None
    elif options.get("rho") is None and spec.rho is not None:
        options = {**options, "rho": spec.rho}  # the spec's "require rho R" line
    opts = make_options(spec, preset, **options)
    if opts.method == "lagrangian" and opts.keep_best is True and "keep_best" not in options:
        opts = replace(opts, keep_best=False)
    # Every output path is checked before any work, so a typo never costs a training run.
    check_outputs(train_outputs(out, checkpoint, log), inputs=(*spec_files(spec), resume))
    check_plugin(spec)
    threads = torch.get_num_threads()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    try:
        return _pipeline(Problem(spec, opts), state, out=Path(out) if out else None,
                         log=Path(log) if log else None, log_every=log_every,
                         checkpoint=Path(checkpoint) if checkpoint else None,
                         checkpoint_every=checkpoint_every, progress=progress,
                         progress_every=progress_every)
    finally:
        torch.set_num_threads(threads)


def _pipeline(prob: Problem, state: dict | None, *, out: Path | None, log: Path | None,
              checkpoint: Path | None, **callbacks: Any) -> TrainResult:
    """The stages' states (fresh, or restored from ``state``), the observer, then
    explore, select, refine and certify; the model file written at the end."""
    o, dev = prob.opts, prob.device
    it = initial_iterate(prob)
    clock, search, keep = Clock(), SearchState(), KeepBest()
    if not o.fresh_batch:
        clock.fixed = prob.draw(o.batch)
    stop = EarlyStop.of(o, prob.constant_reward)
    if state is not None:
        it, clock, search, keep = restore(prob, state, clock)
        stop.restore(state.get("early_stop"))
    clock.set_budget(o, search.round_begin, search.ended_at)
    clock.total += stop.extended_by  # a checkpoint written after the budget's extension
    val = sample_scenarios(prob.spec, prob.dynamics, 0, o.val_samples,
                           seed=o.seed + _VAL_SEED_OFFSET, dtype=prob.dtype, device=dev)

    def save(path: Path, metrics: dict, with_state: bool, it: Iterate) -> None:
        theta, phi, best_it = keep.returned(o, it, clock.iteration)
        extra = {"best_iteration": best_it, "iterations": clock.iteration,
                 "branches": dict(clock.branches)}
        if with_state:
            extra["train_state"] = {**it.to_dict(), **search.to_dict(), **keep.to_dict(),
                                    **clock_dict(prob, clock, obs.runtime_before),
                                    "early_stop": stop.to_dict()}
        _save(prob, path, theta, phi, metrics, extra)

    header = {"spec": prob.spec.filename, "options": plain_options(o),
              "cbf_params": [dict(d, value=None) for d in prob.cbf.describe()],
              "controller_params": prob.theta_layout.size}
    obs = Observer(o, keep, TrainLog(log, header, append=clock.iteration > 0),
                   checkpoint=checkpoint, save=lambda p, cur: save(p, {}, True, cur),
                   early_stop=stop if stop.active else None, runtime_before=clock.runtime_s,
                   **callbacks)
    obs.stopped = stop.stopped_at is not None  # a checkpoint written as the run stopped
    run = Run(prob, compiled_step(prob)[0], val, clock, obs, it)
    interrupted = False
    obs.start()
    try:
        search, it, ended = explore(run, search, it)
        if ended and (eta := escalation_eta(prob, search)) is not None:
            search, it = escalate(run, search, eta)
            run.step = compiled_step(prob)[0]  # its scales at the escalated eta
            search, it, ended = explore(run, search, it)
        if ended:
            it = select(search)
        it = refine(run, it)
    except KeyboardInterrupt:
        interrupted, it = True, run.current
    except NonFinite as exc:
        obs.close()
        where = ""
        if out is not None:
            save(out, {"stopped": "non-finite", "iteration": exc.iteration}, True, run.current)
            where = (f" The last good model (iteration "
                     f"{keep.returned(o, run.current, clock.iteration)[2]}) was written to "
                     f"\"{out}\".")
        raise TrainingError(
            f"Training stopped at iteration {exc.iteration + 1}: a gradient, loss or "
            f"parameter became NaN or infinite.{where} Lower {arg('lr')} / "
            f"{arg('lr_stl')}, use {arg('dtype', 'float64')}, or check the spec's barriers "
            "and reward for overflow (e.g. exp of a large number).") from None
    finally:
        obs.close()
    clock.runtime_s = runtime = obs.runtime()
    theta, phi, best_it = keep.returned(o, it, clock.iteration)
    metrics = certify_result(prob, theta, phi, search=search, keep=keep, clock=clock,
                             returned=best_it, multiplier=it.w.item(), runtime_s=runtime,
                             interrupted=interrupted, early_stop=stop.record(obs.stopped),
                             compile=getattr(run.step, "status", lambda: "eager")(),
                             first_phase=first_phase_record(o, it))
    if out is not None:
        save(out, metrics, interrupted, it)
    return TrainResult(controller=prob.controller, cbf=prob.cbf, metrics=metrics,
                       options=plain_options(o), iterations=clock.iteration,
                       best_iteration=best_it, branches=dict(clock.branches),
                       runtime_s=runtime, interrupted=interrupted, out=out,
                       history=obs.history)


def _save(prob: Problem, path: Path, theta, phi, metrics: dict, extra: dict) -> None:
    from stlsynth.modelfile import save_model

    prob.load_flat(prob.plain(theta), phi)
    save_model(path, spec=prob.spec, controller=prob.controller, cbf=prob.cbf,
               cbf_config=prob.cbf_config, options=plain_options(prob.opts),
               seed=prob.opts.seed, metrics=metrics, extra=extra)
