"""``method="lagrangian"``: equation (9) with a fixed multiplier, ``perf + w * J``, one Adam
optimiser: the baseline the paper argues against."""

from __future__ import annotations

from collections.abc import Callable

import torch

from stlsynth.train.problem import Problem
from stlsynth.train.step import StepOut, adam, all_finite, per_sample_grads


def lagrangian_update(prob: Problem, theta, phi, m2, v2, w, t, x0, p):
    """One Adam step along ``mean(G1) + w * mean(G2)``: ``(theta, phi, m2, v2, perf, J,
    ok)``."""
    o = prob.opts
    P, Q = prob.theta_layout.size, prob.phi_layout.size
    G1, G2, perf, J = per_sample_grads(prob, theta, phi, x0, p)
    d = torch.cat([G1.mean(0), G1.new_zeros(Q)]) + w * G2.mean(0)
    m2, v2, st = adam(o, m2, v2, d, o.betas[0], o.betas[1], t)
    new_theta, new_phi = theta + o.lr * st[:P], phi + o.lr * st[P:]
    return new_theta, new_phi, m2, v2, perf, J, all_finite(G1, G2, perf, J, new_theta, new_phi)


def build(prob: Problem) -> Callable[..., StepOut]:
    """The Lagrangian step (see :mod:`stlsynth.train.step` for the signature)."""
    rho = prob.opts.rho

    def step(theta, phi, m1, v1, m2, v2, w, t, x0, p, xd, pd) -> StepOut:
        theta, phi, m2, v2, perf, J, ok = lagrangian_update(prob, theta, phi, m2, v2, w, t,
                                                            x0, p)
        zero = torch.zeros((), dtype=torch.long)
        return StepOut(theta, phi, m1, v1, m2, v2, w, zero, ok, perf.mean(), J.mean(),
                       (J < rho).to(J.dtype).mean(), J.mean())

    return step
