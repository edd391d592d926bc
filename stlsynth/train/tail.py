"""``method="tail"`` (the default): maximise the mean performance subject to a constraint on
the ``beta``-tail of the smooth robustness J over the batch,

    maximise   mean_i perf_i
    subject to T_beta(J) >= rho,   T_beta(J) = mean of the k smallest J_i
                                   (k = N - ceil(beta N) + 1, so T_beta(J) = -CVaR_beta(-J)),

which is sound for the user's requirement ``P(robustness >= rho) >= beta``: J is a lower
bound of the exact robustness, and ``-CVaR_beta`` a lower bound of ``-VaR_beta``. The
constraint is handled by a primal-dual (augmented-Lagrangian style) scheme with the
multiplier ``w`` as training state:

    c      = (rho - T_beta(J)) / v_J                     (the normalised violation)
    w'     = clamp(w + dual_lr * c, 0, multiplier_max)   (dual ascent)
    ascent = grad( mean(perf) / s_perf + w' * A(J) / s_J + kappa * mean(J) / s_J )

``A(J)`` is the mean J of the samples the constraint pushes (``tail_set``): with ``hinge``
(the default) the k worst and every sample below rho, so while much of the batch violates
the requirement all of its violators move (the direction of the hinge penalty
``mean(max(rho - J, 0))``), and once at most k do, exactly the CVaR tail ``T_beta(J)``;
``cvar``: always the k worst. A gradient from only the k worst of a batch that is far from
the requirement is a minimax step on a handful of scenarios, which wanders (on several
suite problems it drove every trajectory out of the workspace).

(``kappa`` = ``robustness_weight``, default 0: an optional secondary reward for margin
beyond the requirement, in the same normalised units as the performance.)

During the robustness-first phase (``first`` true, see :mod:`~stlsynth.train.loop`) the
ascent direction is ``grad(A(J) / s_J + eps * mean(perf) / s_perf)`` with
``eps = first_perf_weight`` (default 0.1; ``plan_first_perf_weight``, default 0, for a
candidate fitted to a plan, ``first_weight``) and the multiplier is held, so it does not grow
while the performance plays a minor part and the balance starts from ``multiplier`` when
the phase ends. The small performance term keeps the controller where its bounded outputs
still respond: with J alone (``eps = 0``) the ascent on several suite problems drove the
outputs into saturation at the first iterations (every trajectory leaving the workspace
at full acceleration), where the bound's gradient vanishes and training stalls.

One scalar, one plain backward pass over the whole batch (no per-sample gradients), then
one Adam step on ``(theta, phi)``. ``s_perf`` and ``s_J`` are the norms of the gradients of
mean performance and mean J at the initial parameters, ``v_J`` the spread (standard
deviation) of J over the same seeded batch
(:meth:`~stlsynth.train.problem.Problem.scales`), so the reward and J pull on comparable
scales whatever the problem's units. (Spreads as weights, the earlier choice, made J
dominate thousands-fold on problems with a small initial set, where J barely varies
across scenarios.)
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from stlsynth.train.method import StepOut, adam, all_finite
from stlsynth.train.problem import Problem


def tail_count(n: int, beta: float) -> int:
    """``k``: the number of worst samples the tail mean of ``n`` J values runs over (the
    risk module's :func:`~stlsynth.risk.tail_size`: VaR_beta is the k-th largest loss)."""
    from stlsynth.risk import tail_size

    return tail_size(n, beta)


def tail_mean(J: Tensor, k: int) -> Tensor:
    """Mean of the ``k`` smallest entries of ``J [N]`` (0-dim; differentiable: each of them
    gets gradient 1/k)."""
    return -torch.topk(-J, k, sorted=False).values.mean()


def active_mean(J: Tensor, k: int, rho: float) -> Tensor:
    """Mean of the entries of ``J [N]`` that are among its ``k`` smallest or below ``rho``
    (0-dim; differentiable; ties with the k-th smallest count in)."""
    kth = torch.kthvalue(J.detach(), k).values
    mask = ((J.detach() <= kth) | (J.detach() < rho)).to(J.dtype)
    return (J * mask).sum() / mask.sum()


def build(prob: Problem) -> Callable[..., StepOut]:
    """The tail-constrained step (see :mod:`stlsynth.train.method` for the signature)."""
    o = prob.opts
    P = prob.theta_layout.size
    k = tail_count(o.batch, o.beta)
    s_perf, s_J, v_J = prob.scales()
    rho, b1, b2 = o.rho, o.betas[0], o.betas[1]

    def step(theta, phi, m1, v1, m2, v2, w, t, x0, p, xd, pd, first=False, lr_scale=1.0,
             first_weight=o.first_perf_weight) -> StepOut:
        with torch.enable_grad():
            th = theta.detach().requires_grad_(True)
            ph = phi.detach().requires_grad_(True)
            perf, J, _ = prob.evaluate(prob.plain(th), ph, x0, p)
            tail = tail_mean(J, k)
            push = active_mean(J, k, rho) if o.tail_set == "hinge" else tail
            c = (rho - tail.detach()) / v_J
            if not first:  # dual ascent; held during the robustness-first phase
                w = (w + o.dual_lr * c).clamp(0.0, o.multiplier_max)
                objective = (perf.mean() / s_perf + w * push / s_J
                             + o.robustness_weight * J.mean() / s_J)
            else:
                objective = push / s_J + first_weight * perf.mean() / s_perf
            gt, gp = torch.autograd.grad(objective, (th, ph), allow_unused=True,
                                         materialize_grads=True)
        d = torch.cat([gt, gp])
        m2, v2, st = adam(o, m2, v2, d, b1, b2, t)
        lr = o.lr * lr_scale
        new_theta, new_phi = theta + lr * st[:P], phi + lr * st[P:]
        perf, J = perf.detach(), J.detach()
        ok = all_finite(d, perf, J, new_theta, new_phi)
        zero = torch.zeros((), dtype=torch.long)
        return StepOut(new_theta, new_phi, m1, v1, m2, v2, w, zero, ok, perf.mean(), J.mean(),
                       (J < rho).to(J.dtype).mean(), tail.detach())

    return step
