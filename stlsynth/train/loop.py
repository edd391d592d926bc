"""The training loop: multi-start, keep-best, moment resets, validation during training,
checkpoints and resume (bit-for-bit), the log, Ctrl-C and NaN handling; :func:`train`."""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from stlsynth.controller import Controller
from stlsynth.errors import TrainingError, UsageError, arg
from stlsynth.outputs import check_outputs
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics import satisfied
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec.model import Spec
from stlsynth.train.guard import (
    check_call,
    check_plugin,
    resume_options,
    spec_files,
    train_outputs,
)
from stlsynth.train.log import TrainLog
from stlsynth.train.options import (
    _VAL_SEED_OFFSET,
    BRANCHES,
    initial_multiplier,
    make_options,
    plain_options,
)
from stlsynth.train.problem import Problem, certify, feasible_stat, validate
from stlsynth.train.step import compiled_step


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        controller, cbf: the trained modules (the returned iterate).
        metrics: the final validation (Table I columns), the ``certificate``
            (:func:`~stlsynth.train.problem.certify`), the final ``multiplier``, runtime,
            iterations and ``first_feasible_iteration`` (the first validated iteration
            meeting the requirement on the validation set, None if none did).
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



# --------------------------------------------------------------------------- train


def train(spec: Spec, *, preset: str | None = None, out: str | Path | None = None,
          log: str | Path | None = None, log_every: int = 100, checkpoint: str | Path | None = None,
          checkpoint_every: int = 0, resume: str | Path | None = None,
          progress: Callable[[dict], None] | None = None, progress_every: int = 100,
          **options: Any) -> TrainResult:
    """Train a controller (and its CBF parameters) for ``spec``.

    Args:
        spec: a checked control spec (dynamics and reward declared).
        preset: ``default`` or ``paper`` (Algorithm 2 as printed with the authors' settings
            for the unicycle / quadrotor); explicit ``options`` override it.
        out: model file to write at the end (also on Ctrl-C; the last good model on NaN).
        log: training log, ``.jsonl`` (header + one record per logged iteration) or ``.csv``.
        log_every: iterations between log records.
        checkpoint, checkpoint_every: write a resumable checkpoint (a model file with the
            optimiser and RNG state) to ``checkpoint`` every so many iterations (0: never).
        resume: continue from a checkpoint; the result is the same as an uninterrupted run.
        progress: called with a dict of live metrics every ``progress_every`` iterations.
        **options: fields of :class:`TrainOptions`.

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
        state, saved = _load_checkpoint(resume, spec)
        options = resume_options(resume, saved, options, int(state["iteration"]), preset)
        preset = None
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
        prob = Problem(spec, opts)
        return _Trainer(prob, state).run(out=Path(out) if out else None,
                                         log=Path(log) if log else None,
                                         log_every=log_every,
                                         checkpoint=Path(checkpoint) if checkpoint else None,
                                         checkpoint_every=checkpoint_every, progress=progress,
                                         progress_every=progress_every)
    finally:
        torch.set_num_threads(threads)


class _Trainer:
    def __init__(self, prob: Problem, state: dict | None):
        self.prob = prob
        o = prob.opts
        dev, dt = prob.device, prob.dtype
        zeros = dict(device=dev, dtype=dt)
        P, Q = prob.theta_layout.size, prob.phi_layout.size
        self.theta = prob.theta_layout.flatten(dict(prob.controller.named_parameters()))
        self.phi = prob.phi_layout.flatten(dict(prob.cbf.named_parameters()))
        D2 = P + Q
        self.m1, self.v1 = torch.zeros(P, **zeros), torch.zeros(P, **zeros)
        self.m2, self.v2 = torch.zeros(D2, **zeros), torch.zeros(D2, **zeros)
        self.w = torch.tensor(initial_multiplier(o), **zeros)  # the multiplier (0-dim)
        self.t, self.it = 0, 0
        self.perf_on = not o.robustness_first
        self.lr_base = 1.0  # the candidate's step-size factor (plan_lr_scale when planned)
        self.use_plans: bool | None = None  # decided when the first candidate ends
        self.planned = False  # the current candidate began from a plan
        self.rounds = 1  # multi-start rounds (2 after an escalation)
        self.escalation: dict | None = None  # when and to which eta (plain data)
        self.branches = dict.fromkeys(BRANCHES, 0)
        self.best: tuple | None = None  # (perf, iteration, theta, phi)
        self.effort: tuple | None = None  # (score, iteration, theta, phi): the best effort
        self.first_feasible: int | None = None  # the first validated iteration meeting rho
        self.cand: dict | None = None  # best multi-start candidate so far (score + state)
        self.runtime_before = 0.0
        self.history: list[dict] = []
        self.fixed: tuple | None = None
        if not o.fresh_batch:
            self.fixed = prob.draw(o.batch)
        if state is not None:
            self._restore(state)
        self.val = sample_scenarios(prob.spec, prob.dynamics, 0, o.val_samples,
                                    seed=o.seed + _VAL_SEED_OFFSET, dtype=dt, device=dev)

    # ----------------------------------------------------------------- state
    def snapshot(self) -> dict:
        s = {"theta": self.theta.cpu(), "phi": self.phi.cpu(), "m1": self.m1.cpu(),
             "v1": self.v1.cpu(), "m2": self.m2.cpu(), "v2": self.v2.cpu(), "w": self.w.cpu(),
             "t": self.t, "perf_on": self.perf_on, "lr_base": self.lr_base,
             "use_plans": self.use_plans, "planned": self.planned, "rounds": self.rounds,
             "escalation": self.escalation, "iteration": self.it, "branches": dict(self.branches),
             "rng": self.prob.gen.get_state(), "runtime_s": self.runtime_before,
             "best": None, "effort": None, "first_feasible": self.first_feasible}
        for key, kept in (("best", self.best), ("effort", self.effort)):
            if kept is not None:
                s[key] = {"perf": kept[0], "iteration": kept[1], "theta": kept[2].cpu(),
                          "phi": kept[3].cpu()}  # "perf": the score (a pair for effort)
        if self.cand is not None:
            s["cand"] = {k: (v.cpu() if isinstance(v, Tensor) else v)
                         for k, v in self.cand.items()}
        if self.fixed is not None:
            s["fixed_x0"] = self.fixed[0].cpu()
            s["fixed_params"] = {k: v.cpu() for k, v in self.fixed[1].items()}
        return s

    def _restore(self, s: dict) -> None:
        dev = self.prob.device
        for k in ("theta", "phi", "m1", "v1", "m2", "v2", "w"):
            setattr(self, k, s[k].to(dev))
        self.t, self.it = int(s["t"]), int(s["iteration"])
        self.perf_on = bool(s["perf_on"])
        self.lr_base = float(s.get("lr_base", 1.0))
        self.use_plans = s.get("use_plans")
        self.planned = bool(s.get("planned", False))
        self.rounds = int(s.get("rounds", 1))
        self.escalation = s.get("escalation")
        if self.escalation is not None:
            self.prob.escalate(self.escalation["eta"])
        self.branches = {k: int(v) for k, v in s["branches"].items()}
        self.prob.gen.set_state(s["rng"])
        self.runtime_before = float(s["runtime_s"])
        self.first_feasible = s.get("first_feasible")
        for key in ("best", "effort"):
            b = s.get(key)
            if b is not None:
                score = (float(b["perf"]) if key == "best"
                         else tuple(float(x) for x in b["perf"]))
                setattr(self, key, (score, int(b["iteration"]), b["theta"].to(dev),
                                    b["phi"].to(dev)))
        if s.get("cand") is not None:
            self.cand = {k: (v.to(dev) if isinstance(v, Tensor) else v)
                         for k, v in s["cand"].items()}
        if "fixed_x0" in s:
            self.fixed = (s["fixed_x0"].to(dev), {k: v.to(dev)
                                                  for k, v in s["fixed_params"].items()})

    def returned(self) -> tuple[Tensor, Tensor, int]:
        """``(theta, phi, iteration)`` of the iterate to return: with ``keep_best`` the
        best feasible one, else (none feasible) the best effort (:meth:`_track`);
        without it, or before any validation, the current one."""
        kept = self.best if self.best is not None else self.effort
        if self.prob.opts.keep_best and kept is not None:
            return kept[2], kept[3], kept[1]
        return self.theta, self.phi, self.it

    def save(self, path: Path, metrics: dict, with_state: bool) -> None:
        from stlsynth.modelfile import save_model

        prob = self.prob
        theta, phi, best_it = self.returned()
        theta = prob.plain(theta)
        prob.load_flat(theta, phi)
        extra = {"best_iteration": best_it, "iterations": self.it,
                 "branches": dict(self.branches)}
        if with_state:
            extra["train_state"] = self.snapshot()
        save_model(path, spec=prob.spec, controller=prob.controller, cbf=prob.cbf,
                   cbf_config=prob.cbf_config, options=plain_options(prob.opts),
                   seed=prob.opts.seed, metrics=metrics, extra=extra)

    def total_iters(self) -> int:
        """``iters``, plus ``restarts * restart_iters`` after an escalation (the second
        multi-start round), so the training after the multi-start is as long either way."""
        o = self.prob.opts
        return o.iters + (self.rounds - 1) * o.restarts * o.restart_iters

    def _multistart(self) -> bool:
        """At a candidate boundary: score the candidate that ends, start the next one, or
        (after the last) continue from the best. With ``warm_start="plan"`` the candidates
        after the first begin from open-loop plans when the first one neither meets the
        requirement on the validation set nor satisfies the spec (robustness >= 0) on a
        ``beta`` fraction of it: gradient ascent has not found the satisfying behaviour,
        so explore. Otherwise (it satisfies and lacks only margin, which more gradient
        steps give) they start from random initialisations, as with ``random``.

        After the last candidate of the first round, when none met the requirement,
        :meth:`_escalation_eta` may start a second round (the same candidates, plans found
        afresh, every eta started higher); the best candidate of both rounds continues.
        Returns whether it did (the step's scales are then found again)."""
        o = self.prob.opts
        R, K = o.restart_iters, o.restarts
        end = self.rounds * K * R
        if K <= 1 or self.it == 0 or self.it % R or self.it > end:
            return False
        v = self._validate_small()
        feasible = v["val_stat"] >= o.rho
        score = [1.0 if feasible else 0.0,
                 v["val_performance"] if feasible else v["val_stat"]]
        if self.cand is None or score > self.cand["score"]:
            self.cand = {"score": score, "start": (self.it // R - 1) % K,
                         "round": self.rounds, "planned": self.planned,
                         "eta": max(self.prob.etas(self.phi), default=math.inf),
                         "theta": self.theta.clone(),
                         "phi": self.phi.clone(), "m1": self.m1.clone(), "v1": self.v1.clone(),
                         "m2": self.m2.clone(), "v2": self.v2.clone(), "w": self.w.clone(),
                         "t": self.t, "perf_on": self.perf_on, "lr_base": self.lr_base}
        if self.use_plans is None:
            self.use_plans = (o.warm_start == "plan" and not feasible
                              and v["val_satisfied"] < o.beta)
        eta = self._escalation_eta() if self.it == end else None
        if eta is not None:
            self.rounds += 1
            end += K * R
            self.escalation = {"iteration": self.it, "eta": eta,
                               "first_round_plans_used": bool(self.use_plans)}
            self.prob.escalate(eta)
            self.use_plans = None  # decided again when the round's first candidate ends
        if self.it < end:
            start = (self.it // R) % K
            self.theta, self.phi = self.prob.initial_flat(start, plan=bool(self.use_plans))
            self.planned = bool(self.use_plans) and self.prob.has_plan(start)
            self.lr_base = o.plan_lr_scale if self.planned else 1.0
            for buf in (self.m1, self.v1, self.m2, self.v2):
                buf.zero_()
            self.w.fill_(initial_multiplier(self.prob.opts))
            self.t = 0
            self.perf_on = not o.robustness_first
            if self.planned:  # the fit itself may beat what its training makes of it
                self._track(self._validate_small())
        else:
            c = self.cand
            self.theta, self.phi = c["theta"].clone(), c["phi"].clone()
            self.m1, self.v1, self.m2, self.v2, self.w = (c[k].clone() for k in (
                "m1", "v1", "m2", "v2", "w"))
            self.t = int(c["t"])
            self.perf_on = bool(c["perf_on"])
            self.lr_base = float(c["lr_base"])
            self.planned = bool(c.get("planned", False))
        return eta is not None

    def _escalation_eta(self) -> float | None:
        """The eta a second multi-start round starts at, or None for no second round.

        :func:`~stlsynth.semantics.smooth.scale_eta` (A / ceiling, the eta at which the
        softmins' worst-case looseness is the formula's robustness ceiling), only with
        ``escalate``, without a given ``lam_init``, in the first round, when no candidate
        met the requirement and the kept one's largest eta is still below it: training
        has not tightened the bound to the formula's scale by itself (at the default
        start, 1 to 2, a formula with margins small against the number of minima it takes
        has J far looser than any margin it can have); and only where that eta is above
        the default draw's range."""
        from stlsynth.semantics.smooth import scale_eta
        from stlsynth.spec import nnf

        o, c = self.prob.opts, self.cand
        if not o.escalate or o.lam_init is not None or self.rounds > 1:
            return None
        if c is None or c["score"][0] > 0:
            return None
        eta = scale_eta(nnf.resolve(self.prob.spec))
        if eta <= _DRAW_ETA_MAX or not c.get("eta", math.inf) < eta:
            return None
        return eta

    def _multistart_record(self) -> dict:
        """Plain data on the multi-start: the warm start asked for, whether candidates 1..
        began from open-loop plans (and the plans' exact robustness from the initial set's
        centre, and their source: ``search`` or ``milp``), and the candidate that continued
        (0 is the first, random one)."""
        o, plans, c = self.prob.opts, self.prob._plans, self.cand
        return {"warm_start": o.warm_start, "starts": o.restarts,
                "plans_used": bool(self.use_plans),
                "plan_robustness": None if plans is None else [p.rob for p in plans],
                "plan_sources": None if plans is None else [p.source for p in plans],
                "continued": None if c is None else int(c["start"]),
                "continued_from_plan": bool(c is not None and c.get("planned", False)),
                "rounds": self.rounds, "continued_round": None if c is None else
                int(c.get("round", 1)), "escalation": self.escalation}

    # ----------------------------------------------------------------- loop
    def _tail_controls(self) -> dict:
        """The tail step's ``first`` (the robustness-first phase), ``lr_scale`` (the
        candidate's factor, times the warm-up over a planned candidate's first
        ``plan_warmup`` steps, times the schedule after the multi-start) and
        ``first_weight`` (``plan_first_perf_weight`` for a planned candidate)."""
        o = self.prob.opts
        scale = self.lr_base
        if self.planned and o.plan_warmup:
            scale *= min(1.0, self.t / o.plan_warmup)
        start = self.rounds * o.restarts * o.restart_iters if o.restarts > 1 else 0
        total = self.total_iters()
        if o.lr_schedule == "cosine" and self.it >= start and total > start:
            frac = (self.it - start) / (total - start)
            scale *= o.lr_final + (1 - o.lr_final) * 0.5 * (1 + math.cos(math.pi * frac))
        return {"first": not self.perf_on, "lr_scale": scale,
                "first_weight": o.plan_first_perf_weight if self.planned
                else o.first_perf_weight}

    def _validate_small(self) -> dict:
        prob = self.prob
        x0, p = self.val
        with torch.no_grad():
            perf, J, traj = prob.evaluate(prob.plain(self.theta), self.phi, x0, p)
            rob = prob.rob_fn(traj)
        return {"val_performance": perf.double().mean().item(),
                "val_J": J.double().mean().item(), "val_stat": feasible_stat(prob, J, rob),
                "val_robustness": rob.double().mean().item(),
                "val_satisfied": satisfied(rob).double().mean().item()}

    def _track(self, v: dict) -> None:
        """Keep-best's bookkeeping after a validation ``v`` of the current iterate: the
        first feasible iteration, the best feasible iterate (highest performance), and
        while there is none the best effort: among the iterates whose validated statistic
        is >= 0 (the spec itself holds at ``beta``, short of the margin) the one with the
        highest performance, else the highest statistic."""
        o = self.prob.opts
        feasible = v["val_stat"] >= o.rho
        if self.first_feasible is None and feasible:
            self.first_feasible = self.it
        if (o.keep_best and feasible
                and (self.best is None or v["val_performance"] > self.best[0])):
            self.best = (v["val_performance"], self.it, self.theta.clone(), self.phi.clone())
        score = self._effort_score(v)
        if (o.keep_best and self.best is None and math.isfinite(v["val_stat"])
                and (self.effort is None or score > self.effort[0])):
            self.effort = (score, self.it, self.theta.clone(), self.phi.clone())

    @staticmethod
    def _effort_score(v: dict) -> tuple[float, float]:
        """The best effort's order: satisfying at ``beta`` first, then performance there,
        else the validated statistic (``v`` from :meth:`_validate_small`)."""
        if v["val_stat"] >= 0:
            return (1.0, v["val_performance"])
        return (0.0, v["val_stat"])

    def _params_record(self) -> dict:
        views = self.prob.phi_layout.views(self.phi)
        return {k: v.tolist() for k, v in views.items()}

    def run(self, *, out, log, log_every, checkpoint, checkpoint_every, progress,
            progress_every) -> TrainResult:
        prob, o = self.prob, self.prob.opts
        step, _ = compiled_step(prob)
        header = {"spec": prob.spec.filename, "options": plain_options(o),
                  "cbf_params": [dict(d, value=None) for d in prob.cbf.describe()],
                  "controller_params": self.prob.theta_layout.size}
        logger = TrainLog(log, header, append=self.it > 0)  # opened at its first record
        since = dict.fromkeys(BRANCHES, 0)
        t_start = time.perf_counter()
        interrupted = False
        last_val: dict = {}
        dec_n = o.decide_samples
        stop = _StopRequest()
        try:
            while self.it < self.total_iters():
                if stop.requested:
                    raise KeyboardInterrupt
                if self._multistart():
                    step, _ = compiled_step(prob)  # its scales at the escalated eta
                if o.reset_every and self.it % o.reset_every == 0:
                    for buf in (self.m1, self.v1, self.m2, self.v2):
                        buf.zero_()
                    self.t = 0
                x0, p = self.fixed if self.fixed is not None else prob.draw(o.batch)
                xd, pd = prob.draw(dec_n) if o.decide == "sample" else (x0[:1], _first(p))
                self.t += 1
                extra = self._tail_controls() if o.method == "tail" else {}
                so = step(self.theta, self.phi, self.m1, self.v1, self.m2, self.v2, self.w,
                          torch.tensor(float(self.t), dtype=prob.dtype), x0, p, xd, pd,
                          **extra)
                if not bool(so.ok):
                    raise _NonFinite(self.it)
                self.theta, self.phi = so.theta, so.phi
                self.m1, self.v1, self.m2, self.v2, self.w = so.m1, so.v1, so.m2, so.v2, so.w
                if not self.perf_on and float(so.stat) >= o.rho:
                    self.perf_on = True  # the robustness-first phase ends
                self.it += 1
                b = BRANCHES[int(so.branch)] if o.method == "paper" else o.method
                self.branches[b] = self.branches.get(b, 0) + 1
                since[b] = since.get(b, 0) + 1
                last = self.it == self.total_iters()
                due_val = self.it % o.val_every == 0 or last
                due_log = self.it % log_every == 0 or last
                due_prog = progress is not None and (self.it % progress_every == 0 or last)
                if due_val or due_log or due_prog:
                    last_val = self._validate_small()
                    if not math.isfinite(last_val["val_J"]):
                        raise _NonFinite(self.it)
                    self._track(last_val)
                if due_log or due_prog:
                    rec = {"iteration": self.it, "time_s": round(self.runtime_before +
                                                                 time.perf_counter() - t_start, 4),
                           "batch_performance": so.perf_mean.item(),
                           "batch_J": so.J_mean.item(),
                           "batch_below_rho": so.below_rho.item(), "branch": b,
                           "multiplier": self.w.item(),
                           "branches": dict(since),
                           "eta": prob.etas(self.phi), **last_val}
                    if due_log:
                        rec["params"] = self._params_record()
                        self.history.append(rec)
                        logger.write(rec)
                    if due_prog:
                        progress({**rec, "iters": self.total_iters(), "iters_done": self.it})
                    since = dict.fromkeys(BRANCHES, 0)
                if checkpoint is not None and checkpoint_every and self.it % checkpoint_every == 0:
                    self.runtime_before += time.perf_counter() - t_start
                    t_start = time.perf_counter()
                    self.save(checkpoint, {}, with_state=True)
        except KeyboardInterrupt:
            interrupted = True
            stop.restore()
        except _NonFinite as exc:
            self.runtime_before += time.perf_counter() - t_start
            logger.close()
            where = ""
            if out is not None:
                self.save(out, {"stopped": "non-finite", "iteration": exc.iteration},
                          with_state=True)
                where = f' The last good model (iteration {self.returned()[2]}) was written ' \
                        f'to "{out}".'
            raise TrainingError(
                f"Training stopped at iteration {exc.iteration + 1}: a gradient, loss or "
                f"parameter became NaN or infinite.{where} Lower {arg('lr')} / "
                f"{arg('lr_stl')}, use {arg('dtype', 'float64')}, or check the spec's barriers "
                "and reward for overflow (e.g. exp of a large number).") from None
        finally:
            stop.restore()
            logger.close()
        runtime = self.runtime_before + time.perf_counter() - t_start
        self.runtime_before = runtime
        theta, phi, best_it = self.returned()
        theta = prob.plain(theta)
        prob.load_flat(theta, phi)
        metrics = validate(prob, theta, phi, o.validation_samples, o.validation_seed)
        if o.certify_samples != 0:
            metrics["certificate"] = certify(prob, theta, phi, feasible_found=(
                self.best is not None or not o.keep_best), returned=best_it,
                iterations=self.total_iters())
        metrics["multistart"] = self._multistart_record()
        metrics.update({"multiplier": self.w.item(), "runtime_s": runtime,
                        "iterations": self.it, "best_iteration": best_it,
                        "first_feasible_iteration": self.first_feasible,
                        "interrupted": interrupted,
                        "compile": step.status() if hasattr(step, "status") else "eager"})
        if out is not None:
            self.save(out, metrics, with_state=interrupted)
        return TrainResult(controller=prob.controller, cbf=prob.cbf, metrics=metrics,
                           options=plain_options(o), iterations=self.it,
                           best_iteration=best_it, branches=dict(self.branches),
                           runtime_s=runtime, interrupted=interrupted, out=out,
                           history=self.history)


#: The largest eta of the default initial draw (lam ~ U[-1, 1], eta = lam^2 + 1).
_DRAW_ETA_MAX = 2.0


class _StopRequest:
    """SIGINT and SIGTERM while training: the first one asks the loop to stop after the
    current iteration (also when it arrives inside a torch.compile, which must not be torn
    down mid-way); the model is still written. A second one interrupts at once. The previous
    handlers come back with :meth:`restore` (a no-op outside the main thread)."""

    def __init__(self) -> None:
        self.requested = False
        self.saved: dict[int, Any] = {}
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.saved[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)
        self.saved = {}


class _NonFinite(Exception):
    def __init__(self, iteration: int):
        super().__init__(iteration)
        self.iteration = iteration


def _first(p: Mapping[str, Tensor]) -> dict[str, Tensor]:
    return {k: v[:1] for k, v in p.items()}


def _load_checkpoint(path: str | Path, spec: Spec) -> tuple[dict, dict]:
    from stlsynth.errors import ModelFileError
    from stlsynth.modelfile import load_model

    model = load_model(path)
    state = (model.extra or {}).get("train_state")
    if state is None:
        raise ModelFileError(f'"{path}" is a model file without training state, so it cannot '
                             "be resumed. Give a checkpoint written with "
                             f"{arg('checkpoint_every')} (or one written on Ctrl-C).")
    if model.spec.source != spec.source:
        raise UsageError(f'Checkpoint "{path}" was trained on a different spec. Resume with '
                         "the same spec file, or start a new run.")
    from stlsynth.evaluate import training_options

    return state, training_options(model.options)
