"""``method="paper"``: the paper's Algorithm 2 (risk-aware switching between a performance
update, an STL update and a slowed performance update), on per-sample gradients."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from stlsynth.train.method import J_at, StepOut, adam, all_finite, per_sample_grads, statistic
from stlsynth.train.options import BRANCHES  # noqa: F401  (the branch names, in order)
from stlsynth.train.problem import Problem


def reduce_grads(G: Tensor, how: str, mask: Tensor) -> Tensor:
    """Per-sample gradients ``[N, D]`` -> ``[D]`` (max-norm sample, mean, or masked mean)."""
    if how == "max":
        return G[G.norm(dim=1).argmax()]
    if how == "mean":
        return G.mean(0)
    w = mask.to(G.dtype)
    return (G * w[:, None]).sum(0) / w.sum().clamp_min(1.0)


def switching_rule(j_now: Tensor, j_after_perf: Tensor, rho: float) -> Tensor:
    """The paper's Algorithm 2, lines 10-17, as a branch index (0-dim long tensor).

    ``j_now``: the decision statistic of J at the current parameters; ``j_after_perf``: the
    same after the candidate performance update. Below the margin (``j_now <= rho``): 0
    (take the performance update) if it does not lower the statistic, else 1 (the STL
    update); above the margin: 2 (the performance update slowed by tau).
    """
    return torch.where(j_now <= rho, torch.where(j_after_perf >= j_now, 0, 1), 2)


def build(prob: Problem) -> Callable[..., StepOut]:
    """The paper's step (see :mod:`stlsynth.train.method` for the signature)."""
    o = prob.opts
    P = prob.theta_layout.size
    b1, b2 = o.betas
    s1, s2 = o.betas_stl or o.betas
    lr, lr_stl, tau, rho = o.lr, o.lr_stl or o.lr, o.tau, o.rho

    def step(theta, phi, m1, v1, m2, v2, w, t, x0, p, xd, pd) -> StepOut:
        G1, G2, perf, J = per_sample_grads(prob, theta, phi, x0, p)
        viol = J < rho
        if o.decide == "sample":
            x_dec, p_dec, j0 = xd, pd, J_at(prob, theta, phi, xd, pd)
        else:
            x_dec, p_dec, j0 = x0, p, J
        s0 = statistic(j0, o.decide, o.quantile)
        d1 = reduce_grads(G1, o.grad_perf, viol)
        d2 = reduce_grads(G2, o.grad_stl, viol)
        m1, v1, st1 = adam(o, m1, v1, d1, b1, b2, t)
        m2, v2, st2 = adam(o, m2, v2, d2, s1, s2, t)
        th_perf = theta + lr * st1
        th_slow = theta + (lr / tau) * st1
        th_stl, ph_stl = theta + lr_stl * st2[:P], phi + lr_stl * st2[P:]
        s_perf = statistic(J_at(prob, th_perf, phi, x_dec, p_dec), o.decide, o.quantile)
        branch = switching_rule(s0, s_perf, rho)
        new_theta = torch.where(branch == 0, th_perf, torch.where(branch == 1, th_stl, th_slow))
        new_phi = ph_stl if o.cbf_every_step else torch.where(branch == 1, ph_stl, phi)
        ok = all_finite(G1, G2, perf, J, new_theta, new_phi)
        return StepOut(new_theta, new_phi, m1, v1, m2, v2, w, branch, ok, perf.mean(), J.mean(),
                       viol.to(J.dtype).mean(), s0)

    return step
