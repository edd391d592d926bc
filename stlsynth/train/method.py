"""What a training method is: the one module the methods import from and the loop looks
them up in (:data:`REGISTRY`), the :class:`StepOut` every method's step returns, the
shared pieces of one iteration (Adam moments, per-sample gradients, the decision
statistic) and the ``torch.compile`` wrapper.

A method is a builder ``build(prob) -> step`` (:class:`Method`), registered by name as
``"module:function"`` and imported when first used, so this module imports no method.

A step is a pure function of tensors (compilable)::

    step(theta [P], phi [Q], m1 [P], v1 [P], m2 [P+Q], v2 [P+Q], w [], t [],
         x0 [N, n], p {name: [N]}, xd [M, n], pd {name: [M]}) -> StepOut

``theta`` / ``phi``: the flat controller / CBF parameters; ``m*``, ``v*``: Adam moments;
``w``: the multiplier; ``t``: the moment step count; ``x0, p``: the batch; ``xd, pd``: the
decision scenarios of ``decide="sample"``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, NamedTuple, Protocol

import torch
from torch import Tensor

if TYPE_CHECKING:
    from stlsynth.train.problem import Problem


class StepOut(NamedTuple):
    """What one iteration returns (new state first, then diagnostics; 0-dim tensors)."""

    theta: Tensor
    phi: Tensor
    m1: Tensor
    v1: Tensor
    m2: Tensor
    v2: Tensor
    w: Tensor
    branch: Tensor  #: long; the paper's branch (0 perf, 1 STL, 2 slow), else 0
    ok: Tensor  #: bool; every gradient, value and new parameter finite
    perf_mean: Tensor  #: mean performance of the batch
    J_mean: Tensor  #: mean smooth J of the batch
    below_rho: Tensor  #: fraction of the batch with J < rho
    stat: Tensor  #: the method's constraint statistic (decision statistic / tail mean of J)


def adam(o, m: Tensor, v: Tensor, d: Tensor, beta1: float, beta2: float, t: Tensor
         ) -> tuple[Tensor, Tensor, Tensor]:
    """One Adam moment update (ascent direction ``d``): ``(m, v, step)``, bias-corrected when
    ``o.bias_correction`` (the authors' code: ``m / sqrt(v + eps)``)."""
    m = beta1 * m + (1 - beta1) * d
    v = beta2 * v + (1 - beta2) * d * d
    if o.bias_correction:
        step = (m / (1 - beta1 ** t)) / torch.sqrt(v / (1 - beta2 ** t) + o.eps)
    else:
        step = m / torch.sqrt(v + o.eps)
    return m, v, step


def per_sample_grads(prob: Problem, theta: Tensor, phi: Tensor, x0: Tensor, p: dict
                     ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every sample's gradients with one backward pass: parameters expanded along a doubled
    batch, ``sum(perf[:N]) + sum(J[N:])`` differentiated.

    Returns ``G1 [N, P]`` (d perf / d theta), ``G2 [N, P+Q]`` (d J / d (theta, phi)),
    ``perf [N]``, ``J [N]`` (detached).
    """
    P, Q = prob.theta_layout.size, prob.phi_layout.size
    n = x0.shape[0]
    TH = theta.detach().unsqueeze(0).expand(2 * n, P).clone().requires_grad_(True)
    PH = phi.detach().unsqueeze(0).expand(2 * n, Q).clone().requires_grad_(True)
    x2 = torch.cat([x0, x0])
    p2 = {k: torch.cat([v, v]) for k, v in p.items()}
    with torch.enable_grad():
        perf, J, _ = prob.evaluate(prob.plain(TH), PH, x2, p2)
        gt, gp = torch.autograd.grad(perf[:n].sum() + J[n:].sum(), (TH, PH))
    G1 = gt[:n]
    G2 = torch.cat([gt[n:], gp[n:]], 1)
    return G1, G2, perf[:n].detach(), J[n:].detach()


def J_at(prob: Problem, theta: Tensor, phi: Tensor, x0: Tensor, p: dict) -> Tensor:
    """Smooth J ``[N]`` of the shared (trainer's) parameters on scenarios ``x0 [N, n]``."""
    n = x0.shape[0]
    return prob.evaluate(prob.plain(theta).unsqueeze(0).expand(n, -1),
                         phi.unsqueeze(0).expand(n, -1),
                         x0, p)[1]


def statistic(j: Tensor, how: str, q: float) -> Tensor:
    """The decision statistic of J values ``[N]``: mean, the ``q`` quantile, or the minimum
    (``decide="sample"``: J of the fresh decision state(s), the worst of them)."""
    if how == "mean":
        return j.mean()
    if how == "quantile":
        return torch.quantile(j, q)
    return j.min()


def all_finite(*ts: Tensor) -> Tensor:
    """0-dim bool: every element of every tensor is finite."""
    ok = torch.ones((), dtype=torch.bool)
    for t in ts:
        ok = ok & torch.isfinite(t).all()
    return ok


class Method(Protocol):
    """A training method: builds the pure step function of a problem (the signature in
    this module's docstring), once per problem (and again after an escalation)."""

    def __call__(self, prob: Problem) -> Callable[..., StepOut]: ...


#: Method name -> ``"module:builder"`` (:class:`Method`); the names are
#: :data:`~stlsynth.train.options.METHODS` (which must not import torch).
REGISTRY: dict[str, str] = {
    "tail": "stlsynth.train.tail:build",
    "paper": "stlsynth.train.paper:build",
    "lagrangian": "stlsynth.train.lagrangian:build",
    "primal-dual": "stlsynth.train.primal_dual:build",
}


def method(name: str) -> Method:
    """The builder registered as ``name``."""
    module, fn = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), fn)


def make_step(prob: Problem) -> Callable[..., StepOut]:
    """The iteration function of ``prob.opts.method`` (pure: tensors in, tensors out)."""
    return method(prob.opts.method)(prob)


_STEP_CACHE: dict[tuple, Callable] = {}
#: Why torch.compile fell back to eager in this process (newest last), for diagnostics.
_COMPILE_FAILURES: list[str] = []


def step_key(prob: Problem) -> tuple:
    """What :func:`compiled_step`'s cache tells problems apart by: the spec text, the
    options that shape the step (the seed included: it decides the controller's input
    normalisation and the ``tail`` step's scales, which the compiled closure holds) and an
    escalated eta. Two problems with equal keys build equal steps."""
    o = prob.opts
    return (prob.spec.source, replace(o, iters=0, validation_samples=0, validation_seed=0,
                                      val_every=1, keep_best=False), prob.escalated_eta)


def compiled_step(prob: Problem) -> tuple[Callable, bool]:
    """``torch.compile`` of :func:`make_step`, cached per :func:`step_key` (the
    compiler's own on-disk cache makes a new process fast too); eager on failure."""
    o = prob.opts
    key = step_key(prob)
    eager = make_step(prob)
    if not o.compile:
        return eager, False
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = torch.compile(eager, dynamic=False)
    comp = _STEP_CACHE[key]
    state = {"failed": False}

    def status() -> str:
        return f"failed, eager: {_COMPILE_FAILURES[-1]}" if state["failed"] else "compiled"

    def run(*args, **kwargs):
        if not state["failed"]:
            try:
                return comp(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - any compiler failure: eager from now on
                state["failed"] = True
                _COMPILE_FAILURES.append(f"{type(exc).__name__}: {str(exc)[:300]}")
        return eager(*args, **kwargs)

    run.status = status  # type: ignore[attr-defined]
    return run, True
