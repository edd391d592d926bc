"""``method="lagrangian"``: equation (9) with a fixed multiplier, ``perf + w * J``, one Adam
optimiser: the baseline the paper argues against."""

from __future__ import annotations

from collections.abc import Callable

import torch

from stlsynth.train.method import StepOut, adam, all_finite
from stlsynth.train.problem import Problem


def lagrangian_update(prob: Problem, theta, phi, m2, v2, w, t, x0, p):
    """One Adam step along ``grad(mean(perf) + w * mean(J))`` w.r.t. ``(theta, phi)``, one
    plain backward pass over the batch (the mean of the per-sample gradients, without
    computing them one by one): ``(theta, phi, m2, v2, perf, J, ok)``."""
    o = prob.opts
    P = prob.theta_layout.size
    with torch.enable_grad():
        th = theta.detach().requires_grad_(True)
        ph = phi.detach().requires_grad_(True)
        perf, J, _ = prob.evaluate(prob.plain(th), ph, x0, p)
        gt, gp = torch.autograd.grad(perf.mean() + w * J.mean(), (th, ph), allow_unused=True,
                                         materialize_grads=True)
    d = torch.cat([gt, gp])
    m2, v2, st = adam(o, m2, v2, d, o.betas[0], o.betas[1], t)
    new_theta, new_phi = theta + o.lr * st[:P], phi + o.lr * st[P:]
    perf, J = perf.detach(), J.detach()
    return new_theta, new_phi, m2, v2, perf, J, all_finite(d, perf, J, new_theta, new_phi)


def build(prob: Problem) -> Callable[..., StepOut]:
    """The Lagrangian step (see :mod:`stlsynth.train.method` for the signature)."""
    rho = prob.opts.rho

    def step(theta, phi, m1, v1, m2, v2, w, t, x0, p, xd, pd) -> StepOut:
        theta, phi, m2, v2, perf, J, ok = lagrangian_update(prob, theta, phi, m2, v2, w, t,
                                                            x0, p)
        zero = torch.zeros((), dtype=torch.long)
        return StepOut(theta, phi, m1, v1, m2, v2, w, zero, ok, perf.mean(), J.mean(),
                       (J < rho).to(J.dtype).mean(), J.mean())

    return step
