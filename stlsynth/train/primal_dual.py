"""``method="primal-dual"``: the Lagrangian direction of eq. (9) with the multiplier adapted
by dual ascent on the margin, ``w <- clamp(w + dual_lr * (rho - s), 0, multiplier_max)``,
``s`` the decision statistic of the batch's J (e.g. its ``quantile``)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from stlsynth.train.lagrangian import lagrangian_update
from stlsynth.train.method import J_at, StepOut, statistic
from stlsynth.train.problem import Problem


def build(prob: Problem) -> Callable[..., StepOut]:
    """The primal-dual step (see :mod:`stlsynth.train.method` for the signature)."""
    o = prob.opts
    rho = o.rho

    def step(theta, phi, m1, v1, m2, v2, w, t, x0, p, xd, pd) -> StepOut:
        j_dec = J_at(prob, theta, phi, xd, pd) if o.decide == "sample" else None
        new_theta, new_phi, m2, v2, perf, J, ok = lagrangian_update(prob, theta, phi, m2, v2,
                                                                    w, t, x0, p)
        s0 = statistic(J if j_dec is None else j_dec, o.decide, o.quantile)
        w = (w + o.dual_lr * (rho - s0)).clamp(0.0, o.multiplier_max)
        zero = torch.zeros((), dtype=torch.long)
        return StepOut(new_theta, new_phi, m1, v1, m2, v2, w, zero, ok, perf.mean(), J.mean(),
                       (J < rho).to(J.dtype).mean(), s0)

    return step
