"""Warm starts from open-loop plans (``warm_start="plan"``): exploration for the multi-start.

Gradient ascent on a closed-loop controller from a random initialisation finds the local
optimum nearest to it: a path between two goals, a controller that barely moves when five
disjunctive targets pull in different directions, a pendulum held at its torque limit. A
population of open-loop control sequences is a far cheaper place to search: every member
is independent, so hundreds are optimised at once from diverse starts (uniform noise and
piecewise-constant "bang" sequences), and the best few distinct ones, judged by the exact
robustness, become multi-start candidates: a fresh controller is fitted to each plan's
controls along its own rollouts from the initial set (behaviour cloning), then trained as
usual. Two things make that training keep what the plan found (both measured on the
suite, docs/training.md): the CBF parameters are first fitted to the fitted controller's
trajectories (:func:`tighten`: the smooth J of a controller the plan made nearly
satisfying can sit far below its exact robustness, and ascending that loose bound leads
away from it), and the candidate trains at a fifth of the step size (``plan_lr_scale``),
since full-size Adam steps throw a delicate fitted controller off its plan within a few
iterations. The multi-start's validation decides which candidate continues, so a plan
that does not help costs only its candidate's iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios

#: Seed offset of the planner's draws (population, initial states of the cloning data).
_PLAN_SEED_OFFSET = 4_513
#: Rollouts of each plan from the initial set that the controller is fitted on.
_CLONE_ROLLOUTS = 64
#: Scenarios whose trajectories :func:`tighten` fits the CBF parameters to.
_TIGHTEN_SAMPLES = 256
#: Scenarios whose mean is the initial set's centre.
_CENTRE_SAMPLES = 256
#: The plan search's budget in simulated steps per iteration (population times horizon)
#: when ``plan_population`` is None.
_PLAN_STEPS = 12_800


def population_size(o, horizon: int) -> int:
    """``plan_population``, or (None) ``_PLAN_STEPS / horizon`` clipped to [64, 512]."""
    if o.plan_population is not None:
        return int(o.plan_population)
    return max(64, min(512, _PLAN_STEPS // max(horizon, 1)))


@dataclass(frozen=True)
class Plan:
    """One open-loop plan: raw controls ``raw [H, m]`` and the exact robustness ``rob`` of
    its rollout from the initial set's centre."""

    raw: Tensor
    rob: float


class _OpenLoop:
    """A stand-in controller that plays raw controls ``U [N, H, m]`` whatever the state."""

    def __init__(self, n_states: int, U: Tensor):
        self.n_states, self.n_controls, self.U = n_states, U.shape[-1], U

    def __call__(self, x: Tensor, k: int, params=None) -> Tensor:
        return self.U[:, k]


def _centre(prob, n: int, seed: int) -> tuple[Tensor, dict[str, Tensor]]:
    """The mean initial state and parameters of ``_CENTRE_SAMPLES`` scenarios drawn with
    ``seed``, repeated ``n`` times: ``x0 [n, s]``, ``{name: [n]}``."""
    x0, p = sample_scenarios(prob.spec, prob.dynamics, 0, _CENTRE_SAMPLES, seed=seed,
                             dtype=prob.dtype, device=prob.device)
    x0 = x0.mean(0, keepdim=True).expand(n, -1).contiguous()
    return x0, {k: v.mean().expand(n).contiguous() for k, v in p.items()}


def _initial_population(n: int, H: int, m: int, gen: torch.Generator, dtype, device
                        ) -> Tensor:
    """``[n, H, m]`` raw sequences: the first half uniform in [-2, 2] at every step, the
    second half piecewise constant (blocks of 3 to 15 steps, one uniform value each)."""
    U = 4.0 * torch.rand((n, H, m), generator=gen, dtype=torch.float64) - 2.0
    half = n // 2
    if half and H > 1:
        length = torch.randint(3, 16, (half, 1, 1), generator=gen)
        block = torch.arange(H).view(1, H, 1) // length  # [half, H, 1]
        values = 4.0 * torch.rand((half, H, m), generator=gen, dtype=torch.float64) - 2.0
        U[n - half:] = torch.gather(values, 1, block.expand(half, H, m))
    return U.to(dtype=dtype, device=device)


def find_plans(prob, count: int, *, population: int | None, iters: int, lr: float = 0.05
               ) -> list[Plan]:
    """Up to ``count`` distinct open-loop plans, best exact robustness first.

    ``population`` (None: :func:`population_size`) raw sequences from
    :func:`_initial_population` each ascend the smooth J
    (the CBF at its initial parameters) of their rollout from the initial set's centre with
    Adam for ``iters`` steps; each member keeps its best iterate by exact robustness. Plans
    are taken best first, skipping one whose trajectory lies within 5% of the state scale
    (root mean square over steps) of a plan already taken. Seeded by ``seed``.
    """
    o, H, dyn = prob.opts, prob.spec.horizon, prob.dynamics
    seed = o.seed + _PLAN_SEED_OFFSET
    population = population_size(o, H) if population is None else population
    gen = torch.Generator().manual_seed(seed)
    x0, p = _centre(prob, population, seed)
    U = _initial_population(population, H, dyn.n_controls, gen, prob.dtype, prob.device)
    U.requires_grad_(True)
    phi = prob.phi_layout.views(prob.initial_flat(0)[1])
    opt = torch.optim.Adam([U], lr=lr)
    best_rob = torch.full((population,), -torch.inf, dtype=torch.float64, device=prob.device)
    best_U = U.detach().clone()
    best_traj = None
    with torch.enable_grad():
        for i in range(iters + 1):
            traj = rollout(dyn, _OpenLoop(dyn.n_states, U), x0, p, H)
            with torch.no_grad():
                rob = prob.rob_fn(traj).double()
                better = rob > best_rob
                best_rob = torch.where(better, rob, best_rob)
                best_U[better] = U.detach()[better]
                best_traj = traj.detach().clone() if best_traj is None else best_traj
                best_traj[better] = traj.detach()[better]
            if i == iters:
                break
            J = prob.cbf(traj, params=phi)
            opt.zero_grad(set_to_none=True)
            (-J.sum()).backward()
            if not torch.isfinite(U.grad).all():
                U.grad = torch.nan_to_num(U.grad, nan=0.0, posinf=0.0, neginf=0.0)
            opt.step()
    scale = prob.in_scale if prob.in_scale is not None else best_traj.flatten(0, 1).std(0)
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    order = torch.argsort(best_rob, descending=True)
    chosen: list[int] = []
    for j in order.tolist():
        if not torch.isfinite(best_rob[j]):
            break
        z = best_traj[j] / scale
        if all(((z - best_traj[c] / scale) ** 2).sum(-1).mean().sqrt() > 0.05 for c in chosen):
            chosen.append(j)
        if len(chosen) == count:
            break
    return [Plan(best_U[j].detach(), float(best_rob[j])) for j in chosen]


def imitate(prob, theta: Tensor, plan: Plan, *, steps: int = 300, track_steps: int = 100,
            lr: float = 0.02) -> Tensor:
    """Flat trainer parameters ``[P]``, from ``theta [P]``, fitted to ``plan`` in two
    phases, each by Adam:

    1. ``steps`` steps of behaviour cloning: the controller's bounded controls match the
       plan's along the plan's open-loop rollouts from ``_CLONE_ROLLOUTS`` seeded initial
       states (mean squared error, in units of the plan's control spread);
    2. ``track_steps`` steps of tracking: the controller's own closed-loop rollouts from
       those initial states follow the plan's rollout from the centre (mean squared state
       error over the steps, in units of the state scale), which teaches the feedback that
       open-loop data cannot (an unstable system drifts off a replayed plan).

    Returns the fit after phase 1 or after phase 2, whichever has the higher mean exact
    robustness over its closed-loop rollouts from those initial states (tracking a plan
    through a long rollout can also settle in a poor local optimum).
    """
    dyn, H = prob.dynamics, prob.spec.horizon
    n = _CLONE_ROLLOUTS
    seed = prob.opts.seed + _PLAN_SEED_OFFSET
    x0, p = sample_scenarios(prob.spec, dyn, 0, n, seed=seed + 1, dtype=prob.dtype,
                             device=prob.device)
    raw = plan.raw.to(prob.dtype)
    with torch.no_grad():
        traj = rollout(dyn, _OpenLoop(dyn.n_states, raw.unsqueeze(0).expand(n, -1, -1)),
                       x0, p, H)
        xc, pc = _centre(prob, 1, seed)
        ref = rollout(dyn, _OpenLoop(dyn.n_states, raw.unsqueeze(0)), xc, pc, H)  # [1, H+1, n]
        target = dyn.bound(raw)  # [H, m]
    scale = prob.in_scale if prob.in_scale is not None else ref[0].std(0)
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    xs = traj[:, :H].reshape(n * H, -1)
    ks = torch.arange(H, device=prob.device).repeat(n)
    tgt = target.repeat(n, 1)
    unit = target.std(0).clamp_min(1e-3 * (target.abs().amax(0) + 1e-6))
    th = theta.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([th], lr=lr)

    def closed_loop_rob(flat: Tensor) -> float:
        with torch.no_grad():
            own = rollout(dyn, prob.controller, x0, p, H,
                          controller_params=prob.theta_layout.views(prob.plain(flat)))
            r = prob.rob_fn(own).double().mean()
        return float(r) if torch.isfinite(r) else -float("inf")

    fits = []
    with torch.enable_grad():
        for i in range(steps + track_steps):
            if i == steps:
                fits.append((closed_loop_rob(th), th.detach().clone()))
            views = prob.theta_layout.views(prob.plain(th))
            if i < steps:
                out = dyn.bound(prob.controller(xs, ks, views))
                loss = (((out - tgt) / unit) ** 2).mean()
            else:
                own = rollout(dyn, prob.controller, x0, p, H, controller_params=views)
                loss = (((own - ref) / scale) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if torch.isfinite(th.grad).all():
                opt.step()
    fits.append((closed_loop_rob(th), th.detach().clone()))
    return max(fits, key=lambda f: f[0])[1]


def tighten(prob, theta: Tensor, phi: Tensor, *, steps: int = 100, lr: float = 0.1
            ) -> Tensor:
    """CBF parameters ``[Q]``, from ``phi [Q]``, that maximise the mean smooth J of the
    closed-loop trajectories of flat trainer parameters ``theta [P]`` (``_TIGHTEN_SAMPLES``
    seeded scenarios, simulated once) by Adam for ``steps`` steps. J stays a lower bound of the
    exact robustness for every value of the CBF parameters, so this only tightens it."""
    x0, p = sample_scenarios(prob.spec, prob.dynamics, 0, _TIGHTEN_SAMPLES,
                             seed=prob.opts.seed + _PLAN_SEED_OFFSET + 2, dtype=prob.dtype,
                             device=prob.device)
    with torch.no_grad():
        traj = rollout(prob.dynamics, prob.controller, x0, p, prob.spec.horizon,
                       controller_params=prob.theta_layout.views(prob.plain(theta)))
    ph = phi.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([ph], lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            J = prob.cbf(traj, params=prob.phi_layout.views(ph))
            opt.zero_grad(set_to_none=True)
            (-J.mean()).backward()
            if not torch.isfinite(ph.grad).all():
                break
            opt.step()
    out = ph.detach()
    return out if torch.isfinite(out).all() else phi
