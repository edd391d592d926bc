"""The iterations every stage runs: :class:`Iterate` (the optimiser's state, what the
method's step maps to its next value), :class:`Clock` (the run's iteration counter and
budget), :class:`Run` (what the stages share) and :func:`ascend`, the loop that steps an
iterate and calls the run's callbacks (:class:`Callbacks`) after each step."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import torch
from torch import Tensor

from stlsynth.train.options import BRANCHES, TrainOptions, initial_multiplier

if TYPE_CHECKING:
    from stlsynth.train.problem import Problem

_TENSORS = ("theta", "phi", "m1", "v1", "m2", "v2", "w")


@dataclass
class Iterate:
    """One point of the ascent with its optimiser state: flat parameters ``theta [P]``,
    ``phi [Q]``, Adam moments ``m1, v1 [P]``, ``m2, v2 [P+Q]``, the multiplier ``w []``,
    the moment step count ``t``; ``perf_on`` (False during the robustness-first phase),
    ``lr_base`` (the candidate's step-size factor), ``planned`` (began from a plan) and
    ``first_ended`` (the iteration whose step ended the robustness-first phase; None: it
    has not ended, or there was none)."""

    theta: Tensor
    phi: Tensor
    m1: Tensor
    v1: Tensor
    m2: Tensor
    v2: Tensor
    w: Tensor
    t: int = 0
    perf_on: bool = True
    lr_base: float = 1.0
    planned: bool = False
    first_ended: int | None = None

    @classmethod
    def start(cls, o: TrainOptions, theta: Tensor, phi: Tensor, *, lr_base: float = 1.0,
              planned: bool = False) -> Iterate:
        """A fresh start at ``(theta, phi)``: zero moments, the initial multiplier."""
        z = dict(device=theta.device, dtype=theta.dtype)
        P, D = theta.numel(), theta.numel() + phi.numel()
        return cls(theta, phi, torch.zeros(P, **z), torch.zeros(P, **z), torch.zeros(D, **z),
                   torch.zeros(D, **z), torch.tensor(initial_multiplier(o), **z),
                   perf_on=not o.robustness_first, lr_base=lr_base, planned=planned)

    def clone(self) -> Iterate:
        return Iterate(*(getattr(self, k).clone() for k in _TENSORS), t=self.t,
                       perf_on=self.perf_on, lr_base=self.lr_base, planned=self.planned,
                       first_ended=self.first_ended)

    def to_dict(self, dev: str | None = "cpu") -> dict[str, Any]:
        """Plain data (tensors moved to ``dev``; checkpoint keys of earlier versions)."""
        d: dict[str, Any] = {k: getattr(self, k).to(dev) for k in _TENSORS}
        return {**d, "t": self.t, "perf_on": self.perf_on, "lr_base": self.lr_base,
                "planned": self.planned, "first_ended": self.first_ended}

    @classmethod
    def from_dict(cls, s: Mapping[str, Any], dev) -> Iterate:
        return cls(*(s[k].to(dev) for k in _TENSORS), t=int(s["t"]),
                   perf_on=bool(s["perf_on"]), lr_base=float(s.get("lr_base", 1.0)),
                   planned=bool(s.get("planned", False)), first_ended=s.get("first_ended"))


@dataclass
class Clock:
    """The run's counters: ``iteration`` (done so far, resumed runs included), the
    ``branches`` taken, ``runtime_s`` of earlier processes, the fixed batch (``fresh_batch``
    off), the budget of the current multi-start round (:func:`budget`), and the first
    iteration that met the requirement at a scheduled validation (every ``val_every``, a
    candidate's start; None: none yet): the step size's schedule waits for it."""

    iteration: int = 0
    branches: dict = field(default_factory=lambda: dict.fromkeys(BRANCHES, 0))
    runtime_s: float = 0.0
    fixed: tuple | None = None
    total: int = 0
    refine_start: int = 0
    first_feasible: int | None = None

    def set_budget(self, o: TrainOptions, round_begin: int = 0,
                   ended_at: int | None = None) -> None:
        """``total``: ``iters`` plus the iterations the multi-start's rounds before the
        current one took (it began at ``round_begin``; so the refinement is as long either
        way); ``refine_start``: where the multi-start ends (0 without one; ``ended_at``
        where an ``until-feasible`` round ended early)."""
        K, R = o.restarts, o.restart_iters
        self.total = o.iters + round_begin
        self.refine_start = (ended_at if ended_at is not None else round_begin + K * R) \
            if K > 1 else 0


class Callbacks(Protocol):
    """What the ascent calls (:class:`~stlsynth.train.observer.Observer` is the one)."""

    stopped: bool  #: the early stop's verdict: end the ascent

    def stop_requested(self) -> bool: ...  # Ctrl-C / SIGTERM arrived

    def after_step(self, run: Run, it: Iterate, so: Any, branch: str) -> None: ...

    def track(self, run: Run, it: Iterate) -> dict: ...  # validate, feed keep-best

    def extension(self, run: Run) -> int: ...  # at the budget's end: iterations to add


@dataclass
class Run:
    """What the stages share: the problem, its compiled step, the fixed validation set
    ``val = (x0 [n, s], params)``, the clock and the observer (callbacks)."""

    prob: Problem
    step: Callable
    val: tuple
    clock: Clock
    observer: Callbacks
    current: Iterate  #: the iterate being stepped (what Ctrl-C and NaN handling keep)


class NonFinite(Exception):
    def __init__(self, iteration: int):
        super().__init__(iteration)
        self.iteration = iteration


def tail_controls(o: TrainOptions, it: Iterate, clock: Clock) -> dict:
    """The tail step's ``first`` (the robustness-first phase), ``lr_scale`` (the
    candidate's factor, times the warm-up over a planned candidate's first
    ``plan_warmup`` steps, times the schedule after the multi-start) and
    ``first_weight`` (``plan_first_perf_weight`` for a planned candidate).

    The cosine schedule anneals from the refinement's start, or from the first scheduled
    validation that met the requirement (``clock.first_feasible``) where that came later:
    until the requirement has held, the step size is not lowered (a run that has not found
    the satisfying behaviour by the multi-start's end needs its full step to find it)."""
    scale = it.lr_base
    if it.planned and o.plan_warmup:
        scale *= min(1.0, it.t / o.plan_warmup)
    if o.lr_schedule == "cosine" and clock.first_feasible is not None:
        start, total = max(clock.refine_start, clock.first_feasible), clock.total
        if clock.iteration >= start and total > start:
            frac = (clock.iteration - start) / (total - start)
            scale *= o.lr_final + (1 - o.lr_final) * 0.5 * (1 + math.cos(math.pi * frac))
    return {"first": not it.perf_on, "lr_scale": scale,
            "first_weight": o.plan_first_perf_weight if it.planned else o.first_perf_weight}


def ascend(run: Run, it: Iterate, until: int) -> Iterate:
    """Step ``it`` with the method's step until the clock reaches ``until`` (or the
    observer asks to stop), calling the observer after every step.

    Raises:
        KeyboardInterrupt: a stop was requested (Ctrl-C, SIGTERM). NonFinite: NaN / inf.
    """
    prob, clock, obs = run.prob, run.clock, run.observer
    o = prob.opts
    run.current = it
    while clock.iteration < until and not obs.stopped:
        if obs.stop_requested():
            raise KeyboardInterrupt
        if o.reset_every and clock.iteration % o.reset_every == 0:
            for buf in (it.m1, it.v1, it.m2, it.v2):
                buf.zero_()
            it.t = 0
        x0, p = clock.fixed if clock.fixed is not None else prob.draw(o.batch)
        xd, pd = prob.draw(o.decide_samples) if o.decide == "sample" else (x0[:1], _first(p))
        it.t += 1
        extra = tail_controls(o, it, clock) if o.method == "tail" else {}
        so = run.step(it.theta, it.phi, it.m1, it.v1, it.m2, it.v2, it.w,
                      torch.tensor(float(it.t), dtype=prob.dtype), x0, p, xd, pd, **extra)
        if not bool(so.ok):
            raise NonFinite(clock.iteration)
        it.theta, it.phi = so.theta, so.phi
        it.m1, it.v1, it.m2, it.v2, it.w = so.m1, so.v1, so.m2, so.v2, so.w
        clock.iteration += 1
        if not it.perf_on and float(so.stat) >= o.rho:
            it.perf_on, it.first_ended = True, clock.iteration  # the robustness-first phase ends
        b = BRANCHES[int(so.branch)] if o.method == "paper" else o.method
        clock.branches[b] = clock.branches.get(b, 0) + 1
        obs.after_step(run, it, so, b)
    return it


def first_phase_record(o: TrainOptions, it: Iterate) -> dict:
    """The robustness-first phase of the refined iterate, as plain data: whether the run
    had one (``tail`` with ``robustness_first``), whether and at which iteration it ended
    (the batch's tail of J first met rho); while it lasts the reward weighs only
    ``first_weight`` against J."""
    on = o.method == "tail" and o.robustness_first
    return {"on": on, "ended": bool(on and it.perf_on),
            "ended_at": it.first_ended if on else None,
            "first_weight": (o.plan_first_perf_weight if it.planned
                             else o.first_perf_weight) if on else None}


def _first(p: Mapping[str, Tensor]) -> dict[str, Tensor]:
    return {k: v[:1] for k, v in p.items()}


def initial_iterate(prob: Problem) -> Iterate:
    """The first iterate: the problem's modules' own parameters, a fresh optimiser."""
    return Iterate.start(prob.opts,
                         prob.theta_layout.flatten(dict(prob.controller.named_parameters())),
                         prob.phi_layout.flatten(dict(prob.cbf.named_parameters())))
