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

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics.substeps import steps_of

#: Seed offset of the planner's draws (population, initial states of the cloning data).
_PLAN_SEED_OFFSET = 4_513
#: Rollouts of each plan from the initial set that the controller is fitted on.
_CLONE_ROLLOUTS = 64
#: Rounds of DAgger in :func:`imitate`'s behaviour cloning.
_DAGGER_ROUNDS = 4
#: DAgger labels the fit's states within this distance (state-scale units) of the plan's.
_DAGGER_RADIUS = 1.0
#: Scenarios whose trajectories :func:`tighten` fits the CBF parameters to.
_TIGHTEN_SAMPLES = 256
#: Scenarios whose mean is the initial set's centre.
_CENTRE_SAMPLES = 256
#: The plan search's budget in simulated steps per iteration (population times horizon)
#: when ``plan_population`` is None.
_PLAN_STEPS = 12_800
#: Steps of the plan search between two resamplings of its worse half.
_RESAMPLE_EVERY = 50
#: The Gaussian noise (raw control units) added to a resampled member's parent.
_RESAMPLE_NOISE = 0.5


def population_size(o, horizon: int) -> int:
    """``plan_population``, or (None) ``_PLAN_STEPS / horizon`` clipped to [64, 512]."""
    if o.plan_population is not None:
        return int(o.plan_population)
    return max(64, min(512, _PLAN_STEPS // max(horizon, 1)))


@dataclass(frozen=True)
class Plan:
    """One open-loop plan: raw controls ``raw [H, m]``, the exact robustness ``rob`` of
    its rollout from the initial set's centre, and where it came from (``source``:
    ``search`` for :func:`find_plans`, ``milp`` for :func:`milp_plan`)."""

    raw: Tensor
    rob: float
    source: str = "search"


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

    ``population`` (None: :func:`population_size`) raw sequences ``[population, H, m]``
    from :func:`_initial_population` each ascend the smooth J (the CBF at its initial
    parameters) of their rollout from the initial set's centre with Adam, for at most
    ``iters`` steps; each member keeps its best iterate by exact robustness. Every
    ``_RESAMPLE_EVERY`` steps the worse half of the population is replaced by the best
    iterates of the best eighth plus Gaussian noise (``_RESAMPLE_NOISE`` in raw units) and
    Adam restarts: gradient ascent alone settles where a pendulum swings but never comes
    up, or a path grazes the stones, and the ascent from near the best iterates finds what
    it missed. The search stops early at such a boundary once ``count`` members reach the
    margin ``rho`` and the best robustness has stopped rising. Plans are taken best first,
    skipping one whose trajectory lies within 5% of the state scale (root mean square over
    steps) of a plan already taken. Seeded by ``seed``.
    """
    o, H, dyn = prob.opts, prob.spec.horizon, prob.dynamics
    seed = o.seed + _PLAN_SEED_OFFSET
    population = population_size(o, H) if population is None else population
    m = dyn.n_controls
    gen = torch.Generator().manual_seed(seed)
    x0, p = _centre(prob, population, seed)
    U = _initial_population(population, H, m, gen, prob.dtype, prob.device)
    U.requires_grad_(True)
    phi = prob.phi_layout.views(prob.initial_flat(0)[1])
    opt = torch.optim.Adam([U], lr=lr)
    best_rob = torch.full((population,), -torch.inf, dtype=torch.float64, device=prob.device)
    best_U = U.detach().clone()
    best_traj: Tensor | None = None
    last_top = -torch.inf
    with torch.enable_grad():
        for i in range(iters + 1):
            traj = rollout(dyn, _OpenLoop(dyn.n_states, U), x0, p, H,
                           substeps=prob.spec.substeps)
            with torch.no_grad():
                rob = prob.rob_fn(traj).double()
                better = rob > best_rob
                best_rob = torch.where(better, rob, best_rob)
                best_U[better] = U.detach()[better]
                if best_traj is None:
                    best_traj = traj.detach().clone()
                else:
                    best_traj[better] = traj.detach()[better]
            if i == iters:
                break
            if i and i % _RESAMPLE_EVERY == 0 and population > 1:
                top = float(best_rob.max())
                if (int((best_rob >= o.rho).sum()) >= count
                        and top - last_top <= 0.01 * abs(top)):
                    break
                last_top = top
                with torch.no_grad():
                    order = torch.argsort(best_rob, descending=True)
                    elite = order[: max(1, population // 8)]
                    worse = order[population - population // 2:]
                    pick = elite[torch.randint(len(elite), (len(worse),), generator=gen)]
                    noise = torch.randn((len(worse), H, m), generator=gen, dtype=torch.float64)
                    U[worse] = best_U[pick] + _RESAMPLE_NOISE * noise.to(U)
                opt = torch.optim.Adam([U], lr=lr)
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


class _Tracking:
    """The plan with time-varying linear feedback, in the bounded controls:
    ``u[k] + K[k] (x - ref[k])`` for ``x [N, n]``, clipped to the box ``[lo, hi]`` that the
    dynamics' bound reaches coordinatewise (``u [H, m]``, ``ref [H+1, n]``, gains
    ``K [H, m, n]``). Gains in the raw controls would vanish wherever the plan saturates."""

    def __init__(self, dyn, raw: Tensor, ref: Tensor, K: Tensor):
        self.u, self.ref, self.K = dyn.bound(raw), ref, K
        self.lo, self.hi = _control_box(dyn, raw)

    def __call__(self, x: Tensor, k: int) -> Tensor:
        """Bounded controls ``[N, m]`` at states ``x [N, n]``, step ``k``."""
        u = self.u[k] + (x - self.ref[k]) @ self.K[k].T
        return torch.maximum(torch.minimum(u, self.hi), self.lo)

    def rollout(self, dyn, x0: Tensor, p: dict[str, Tensor], H: int) -> Tensor:
        """Trajectories ``[N, H+1, n]`` of the tracking controller from ``x0 [N, n]``."""
        xs = [x0]
        for k in range(H):
            xs.append(dyn.step(xs[-1], self(xs[-1], k), p, k))
        return torch.stack(xs, 1)


def _control_box(dyn, raw: Tensor) -> tuple[Tensor, Tensor]:
    """The coordinatewise range ``lo, hi [m]`` of the dynamics' bounded controls (the bound
    at raw controls of -30 and 30, like ``raw [H, m]``)."""
    ends = dyn.bound(torch.stack([torch.full_like(raw[0], -30.0),
                                  torch.full_like(raw[0], 30.0)]))  # [2, m]
    return ends.amin(0), ends.amax(0)


def roughness(dyn, raw: Tensor) -> float:
    """Mean ``|u[k+1] - u[k]|`` of the bounded controls of ``raw [H, m]``, in half ranges
    of the bound's box: 0 for a constant control, 2 for one jumping between its bounds at
    every step (how hard a plan is for a feedback controller to follow)."""
    lo, hi = _control_box(dyn, raw)
    u = dyn.bound(raw) / (0.5 * (hi - lo))
    return float((u[1:] - u[:-1]).abs().mean())


def _lqr_gains(dyn, raw: Tensor, ref: Tensor, p: dict[str, Tensor], scale: Tensor
               ) -> Tensor:
    """Time-varying LQR gains ``K [H, m, n]`` along the plan ``raw [H, m]`` with its
    rollout ``ref [H+1, n]`` (parameters ``p {name: [1]}``): the dynamics linearised in the
    state and the bounded control, state cost ``diag(1 / scale^2)``, control cost
    ``diag(1 / half-range^2)`` of the bound's box. A plan replayed open loop drifts off on
    an unstable system (a pendulum held up); its tracking controller does not, so its
    rollouts are data that a feedback controller can be fitted to."""
    H, n = raw.shape[0], ref.shape[-1]
    dt = torch.float64
    u = dyn.bound(raw).detach()
    A, B = [], []
    for k in range(H):
        def f(x, v, k=k):
            return dyn.step(x.unsqueeze(0), v.unsqueeze(0), p, k)[0]
        Ak, Bk = torch.autograd.functional.jacobian(f, (ref[k].detach(), u[k]))
        A.append(Ak.to(dt))
        B.append(Bk.to(dt))
    Q = torch.diag(1.0 / scale.to(dt) ** 2)
    lo, hi = _control_box(dyn, raw)
    half = (0.5 * (hi - lo)).to(dt)
    R = torch.diag(1.0 / torch.where(half > 0, half, torch.ones_like(half)) ** 2)
    P = Q.clone()
    K = torch.zeros((H, raw.shape[-1], n), dtype=dt, device=raw.device)
    for k in reversed(range(H)):
        BtP = B[k].T @ P
        K[k] = -torch.linalg.solve(R + BtP @ B[k], BtP @ A[k])
        P = Q + A[k].T @ P @ (A[k] + B[k] @ K[k])
        P = 0.5 * (P + P.T)
    ok = torch.isfinite(K).all()
    return (K if ok else torch.zeros_like(K)).to(raw.dtype)


def imitate(prob, theta: Tensor, plan: Plan, *, steps: int = 1000, track_steps: int = 100,
            lr: float = 0.05) -> Tensor:
    """Flat trainer parameters ``[P]``, from ``theta [P]``, fitted to ``plan`` in two
    phases, each by Adam:

    1. ``steps`` steps of behaviour cloning of the plan's tracking controller
       (:class:`_Tracking`, LQR gains from :func:`_lqr_gains`) in ``_DAGGER_ROUNDS``
       rounds (DAgger): the controller's bounded controls match the expert's at the states
       of the expert's own rollouts from ``_CLONE_ROLLOUTS`` seeded initial states, and
       after each round also at the states the fitted controller itself visits (mean
       squared error, in units of the plan's control spread). Replayed open loop, a plan
       drifts off on an unstable system, and a fit to data from one distribution drifts off
       it in closed loop; the expert labels whatever states the fit reaches;
    2. ``track_steps`` steps of tracking: the controller's own closed-loop rollouts from
       those initial states follow the plan's rollout from the centre (mean squared state
       error over the steps, in units of the state scale).

    Returns the fit, after a round of phase 1 or after phase 2, with the highest mean exact
    robustness over its closed-loop rollouts from those initial states.
    """
    dyn, H = prob.dynamics, prob.spec.horizon
    n = _CLONE_ROLLOUTS
    seed = prob.opts.seed + _PLAN_SEED_OFFSET
    x0, p = sample_scenarios(prob.spec, dyn, 0, n, seed=seed + 1, dtype=prob.dtype,
                             device=prob.device)
    raw = plan.raw.to(prob.dtype)
    with torch.no_grad():
        xc, pc = _centre(prob, 1, seed)
        ref = rollout(dyn, _OpenLoop(dyn.n_states, raw.unsqueeze(0)), xc, pc, H)  # [1, H+1, n]
        target = dyn.bound(raw)  # [H, m]
    scale = prob.in_scale if prob.in_scale is not None else ref[0].std(0)
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    expert = _Tracking(dyn, raw, ref[0], _lqr_gains(dyn, raw, ref[0], pc, scale))
    unit = target.std(0).clamp_min(1e-3 * (target.abs().amax(0) + 1e-6))
    ks = torch.arange(H, device=prob.device).repeat(n)

    def labelled(traj: Tensor) -> tuple[Tensor, Tensor]:
        """States ``[n H, s]`` of rollouts ``traj [n, H+1, s]`` and the expert's bounded
        controls there ``[n H, m]`` (rollout-major)."""
        with torch.no_grad():
            u = torch.stack([expert(traj[:, k], k) for k in range(H)], 1)  # [n, H, m]
            return traj[:, :H].reshape(n * H, -1), u.reshape(n * H, -1)

    def closed_loop(flat: Tensor) -> tuple[float, Tensor]:
        """Mean exact robustness of ``flat``'s rollouts from ``x0``, and the rollouts (their
        steps; the robustness judges the spec's substeps too)."""
        K = prob.spec.substeps
        with torch.no_grad():
            own = rollout(dyn, prob.controller, x0, p, H,
                          controller_params=prob.theta_layout.views(prob.plain(flat)),
                          substeps=K)
            r = prob.rob_fn(own).double().mean()
        return (float(r) if torch.isfinite(r) else -float("inf")), steps_of(own, K)

    with torch.no_grad():
        data = [(*labelled(expert.rollout(dyn, x0, p, H)), ks)]
    th = theta.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([th], lr=lr)
    fits = []

    def descend(loss: Tensor) -> None:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if torch.isfinite(th.grad).all():
            opt.step()

    with torch.enable_grad():
        for r in range(_DAGGER_ROUNDS):
            xs = torch.cat([d[0] for d in data])
            tgt = torch.cat([d[1] for d in data])
            kk = torch.cat([d[2] for d in data])
            for _ in range(steps // _DAGGER_ROUNDS):
                out = dyn.bound(prob.controller(xs, kk, prob.theta_layout.views(prob.plain(th))))
                descend((((out - tgt) / unit) ** 2).mean())
            score, own = closed_loop(th)
            fits.append((score, th.detach().clone()))
            if r == _DAGGER_ROUNDS - 1:
                break
            # Only states near the plan: far from it the linearised expert is no expert.
            near = (((own - ref) / scale) ** 2).sum(-1)[:, :H].reshape(-1) <= _DAGGER_RADIUS ** 2
            xs_new, tgt_new = labelled(own)
            data.append((xs_new[near], tgt_new[near], ks[near]))
        for _ in range(track_steps):
            own = rollout(dyn, prob.controller, x0, p, H,
                          controller_params=prob.theta_layout.views(prob.plain(th)))
            descend((((own - ref) / scale) ** 2).mean())
    if track_steps:
        fits.append((closed_loop(th)[0], th.detach().clone()))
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
                       controller_params=prob.theta_layout.views(prob.plain(theta)),
                       substeps=prob.spec.substeps)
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


def milp_margin_floor(mode: str, searched: list[Plan]) -> float | None:
    """The least margin the planner's first solve may return under ``plan_milp`` ``mode``,
    given the searched plans (best first): under ``best`` its plan leads only if it beats
    the best searched one, whose robustness ``r > 0`` its kept plan (``milp._KEEP`` of the
    greatest margin) exceeds only from a margin of ``r / _KEEP``; asking for that lets the
    solver prune what could not lead (stepping_stones seed 1: r* 0.013 -> 0.140 within the
    same nodes; docs/training.md). None (no floor) for the other modes, or where no searched
    plan has positive robustness (a negative floor prunes almost nothing)."""
    from stlsynth.train import milp

    if mode != "best" or not searched or not searched[0].rob > 0:
        return None
    return searched[0].rob / milp._KEEP


def milp_plan(prob, r_min: float | None = None) -> Plan | None:
    """The mixed-integer planner's plan (:mod:`stlsynth.train.milp`) from the initial set's
    centre, or None where the problem is not linear with piecewise-affine predicates or no
    plan is found (with ``r_min``: none of margin at least ``r_min``). The predicates'
    states are kept within their geometry's hull widened by its width on each side
    (:meth:`~stlsynth.train.problem.Problem.geometry`). Long horizons plan over receding
    windows (:func:`milp_window`; the plan's source names the window, ``milp_window40``;
    each window seeks margins of at least ``rho`` first, and ``r_min`` is not used)."""
    from stlsynth.spec import nnf
    from stlsynth.train import milp

    dyn, H = prob.dynamics, prob.spec.horizon
    seed = prob.opts.seed + _PLAN_SEED_OFFSET
    xc, pc = _centre(prob, 1, seed)
    lo, hi = _control_box(dyn, torch.zeros((1, dyn.n_controls), dtype=prob.dtype,
                                           device=prob.device))
    spread = prob.in_scale if prob.in_scale is not None else torch.ones(dyn.n_states)
    model = milp.linear_model(dyn, xc[0].cpu(), {k: v.cpu() for k, v in pc.items()}, H,
                              lo.cpu(), hi.cpu(), spread.cpu(),
                              torch.Generator().manual_seed(seed + 3))
    if model is None:
        return None
    x0, _ = sample_scenarios(prob.spec, dyn, 0, _CENTRE_SAMPLES, seed=seed,
                             dtype=torch.float64, device="cpu")
    g_lo, g_hi = prob.geometry(x0)
    width = torch.clamp(g_hi - g_lo, min=1e-3)
    box_lo = torch.nan_to_num(g_lo - width, nan=-torch.inf).numpy()
    box_hi = torch.nan_to_num(g_hi + width, nan=torch.inf).numpy()
    window = milp_window(prob.opts.plan_window, H)
    args = (nnf.resolve(prob.spec), model, xc[0].double().cpu().numpy(),
            lo.double().cpu().numpy(), hi.double().cpu().numpy(), box_lo, box_hi)
    res = (milp.plan(*args, r_min) if window is None
           else milp.plan_receding(*args, window, floor=prob.opts.rho))
    if res is None:
        return None
    raw = milp.invert_bound(dyn, torch.as_tensor(res.u))
    if raw is None:
        return None
    raw = raw.to(dtype=prob.dtype, device=prob.device)
    with torch.no_grad():
        traj = rollout(dyn, _OpenLoop(dyn.n_states, raw.unsqueeze(0)), xc, pc, H,
                       substeps=prob.spec.substeps)
        rob = float(prob.rob_fn(traj).double()[0])
    source = "milp" if window is None else f"milp_window{window}"
    return Plan(raw, rob, source) if math.isfinite(rob) else None


def milp_window(option: int | None, horizon: int) -> int | None:
    """The receding window of the mixed-integer planner (:func:`~stlsynth.train.milp.
    plan_receding`) under ``plan_window`` ``option`` at ``horizon``, or None for one
    program over the whole horizon: None (the default) gives ``milp.WINDOW`` above
    ``milp.LONG_HORIZON`` steps, 0 never a window, N a window of N steps where the horizon
    exceeds N."""
    from stlsynth.train import milp

    if option is None:
        return milp.WINDOW if horizon > milp.LONG_HORIZON else None
    return option if 0 < option < horizon else None
