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
trajectories (:func:`~stlsynth.train.fit.tighten`: the smooth J of a controller the plan made nearly
satisfying can sit far below its exact robustness, and ascending that loose bound leads
away from it), and the candidate trains at a fifth of the step size (``plan_lr_scale``),
since full-size Adam steps throw a delicate fitted controller off its plan within a few
iterations. The multi-start's validation decides which candidate continues, so a plan
that does not help costs only its candidate's iterations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios
from stlsynth.train.linear_model import coarse_model, control_box, invert_bound
from stlsynth.train.options import LONG_HORIZON

#: Seed offset of the planner's draws (population, initial states of the cloning data).
PLAN_SEED_OFFSET = 4_513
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
    """One plan: raw controls ``raw [H, m]``, the exact robustness ``rob`` of its rollout
    from the initial set's centre, and where it came from (``source``: ``search`` for
    :func:`find_plans`, ``search_closed_loop`` for its closed-loop search with its path
    ``ref``, ``milp...`` for :func:`milp_plan`)."""

    raw: Tensor
    rob: float
    source: str = "search"
    #: The closed-loop search's path ``[H+1, n]`` from the centre (None: the open-loop
    #: replay of ``raw`` is the path).
    ref: Tensor | None = None


class OpenLoop:
    """A stand-in controller that plays raw controls ``U [N, H, m]`` whatever the state."""

    def __init__(self, n_states: int, U: Tensor):
        self.n_states, self.n_controls, self.U = n_states, U.shape[-1], U

    def __call__(self, x: Tensor, k: int, params=None) -> Tensor:
        return self.U[:, k]


def centre(prob, n: int, seed: int) -> tuple[Tensor, dict[str, Tensor]]:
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
    """Up to ``count`` distinct plans, best exact robustness first.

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

    In closed loop (:func:`~stlsynth.train.closed_loop.plan_feedback`; unstable plants at
    long horizons) each member tracks its own path, the horizon is climbed in stages, and a
    plan carries its path (:mod:`stlsynth.train.closed_loop`).
    """
    o, H, dyn = prob.opts, prob.spec.horizon, prob.dynamics
    seed = o.seed + PLAN_SEED_OFFSET
    population = population_size(o, H) if population is None else population
    m = dyn.n_controls
    gen = torch.Generator().manual_seed(seed)
    x0, p = centre(prob, population, seed)
    U = _initial_population(population, H, m, gen, prob.dtype, prob.device)
    U.requires_grad_(True)
    phi = prob.phi_layout.views(prob.initial_flat(0)[1])
    opt = torch.optim.Adam([U], lr=lr)
    best_rob = torch.full((population,), -torch.inf, dtype=torch.float64, device=prob.device)
    best_U = U.detach().clone()
    best_traj: Tensor | None = None
    last_top = -torch.inf
    from stlsynth.train.closed_loop import Loop, plan_feedback

    fb = Loop(prob, U, p) if plan_feedback(prob, seed + 5) else None
    with torch.enable_grad():
        for i in range(iters + 1):
            if fb is not None and i % _RESAMPLE_EVERY == 0:
                if fb.stage_at(i, iters):  # every member resumes its best iterate
                    best_rob = fb.restart_stage(U, best_U, best_rob)
                    opt = torch.optim.Adam([U], lr=lr)
                fb.relinearise(x0)
            ctrl = fb.controller() if fb is not None else OpenLoop(dyn.n_states, U)
            traj = rollout(fb.dyn if fb is not None else dyn, ctrl, x0, p, H,
                           substeps=prob.spec.substeps)
            whole, traj = traj, (fb.held(traj) if fb is not None else traj)
            with torch.no_grad():
                rob = prob.rob_fn(traj).double()
                better = rob > best_rob
                best_rob = torch.where(better, rob, best_rob)
                best_U[better] = U.detach()[better]
                if fb is not None:
                    fb.keep(better)
                    fb.keep_whole(rob if fb.last_stage else prob.rob_fn(whole).double(), whole)
                if best_traj is None:
                    best_traj = traj.detach().clone()
                else:
                    best_traj[better] = traj.detach()[better]
            if i == iters:
                break
            if i and i % _RESAMPLE_EVERY == 0 and population > 1:
                top = float(best_rob.max())
                if ((fb is None or fb.last_stage) and int((best_rob >= o.rho).sum()) >= count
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
                    if fb is not None:
                        fb.inherit(worse, pick)
                opt = torch.optim.Adam([U], lr=lr)
            J = prob.cbf(traj, params=phi)
            opt.zero_grad(set_to_none=True)
            (-J.sum()).backward()
            if not torch.isfinite(U.grad).all():
                U.grad = torch.nan_to_num(U.grad, nan=0.0, posinf=0.0, neginf=0.0)
            opt.step()
    if fb is not None:  # the plans: the best iterates on the whole path, of every stage
        best_rob, best_U, best_traj = fb.whole_rob, fb.whole_U, fb.whole_traj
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
    if fb is None:
        return [Plan(best_U[j].detach(), float(best_rob[j])) for j in chosen]
    found = [fb.plan(x0, j) for j in chosen]
    return [Plan(q[0], q[1], "search_closed_loop", ref=q[2]) for q in found if q is not None]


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


#: Above ``LONG_HORIZON`` steps the mixed-integer planner first plans at a coarse time step
#: that resolves the formula's shortest interval with this many steps (:func:`coarse_step`).
RESOLVE = 20


def coarse_step(node, horizon: int) -> int:
    """The mixed-integer planner's coarse time step ``c`` (controls held ``c`` steps) for
    the formula ``node`` at ``horizon``: ``shortest interval // RESOLVE`` above
    ``LONG_HORIZON`` steps, at least 1 (the real step: a 200-step patrol whose recurrence
    window is 20 steps has ``c = 1``; the same patrol at a five times finer step, window
    100, has ``c = 5`` and the same program)."""
    from stlsynth.spec import nnf

    spans, todo = [], [node]
    while todo:
        n = todo.pop()
        if getattr(n, "b", None) is not None and n.b > n.a:
            spans.append(n.b - n.a)
        todo.extend(nnf.children(n))
    if horizon <= LONG_HORIZON or not spans:
        return 1
    return max(1, min(spans) // RESOLVE)


def milp_plan(prob, r_min: float | None = None) -> Plan | None:
    """The mixed-integer planner's plan (:mod:`stlsynth.train.milp`) from the initial set's
    centre, or None where the problem is not linear with piecewise-affine predicates or no
    plan is found (with ``r_min``: none of margin at least ``r_min``). The predicates'
    states are kept within their geometry's hull widened by its width on each side
    (:meth:`~stlsynth.train.problem.Problem.geometry`).

    Long horizons (above ``LONG_HORIZON``, ``plan_window`` unset) plan first at a coarse
    time step where the formula's intervals allow one (:func:`coarse_step`): each control
    held for ``c`` steps, the formula over every ``c``-th step
    (:func:`~stlsynth.spec.nnf.coarsen_intervals`), source ``milp_coarse<c>``: the same
    physical task at a fine time step gets the same program as at the coarse one. Where
    that plan misses ``rho`` on the real steps, at the real step; the better is returned.
    Programs of more than ``LONG_HORIZON`` steps are solved over receding windows
    (:func:`milp_window`; source ``..._window40``; each window seeks margins of at least
    ``rho`` first, and ``r_min`` is not used). Every plan is scored by the exact
    robustness of its rollout under the real dynamics at every step."""
    from stlsynth.spec import nnf

    H, o = prob.spec.horizon, prob.opts
    c = coarse_step(nnf.resolve(prob.spec).node, H) if o.plan_window is None else 1
    coarse = _milp(prob, c, milp_window(None, -(-H // c)), None) if c > 1 else None
    if coarse is not None and coarse.rob >= o.rho:
        return coarse
    fine = _milp(prob, 1, milp_window(o.plan_window, H), r_min)
    found = [p for p in (coarse, fine) if p is not None]
    return max(found, key=lambda p: p.rob) if found else None


def _milp(prob, c: int, window: int | None, r_min: float | None) -> Plan | None:
    """:func:`milp_plan`'s plan at time step ``c`` (controls held ``c`` steps; 1: the real
    step) over ``window`` (None: one program)."""
    from stlsynth.spec import nnf
    from stlsynth.train import milp

    dyn, H = prob.dynamics, prob.spec.horizon
    Hc = -(-H // c)
    problem = nnf.resolve(prob.spec)
    if c > 1:
        problem = replace(problem, node=nnf.coarsen_intervals(problem.node, c))
        if nnf.horizon(problem.node) > Hc:
            return None
    seed = prob.opts.seed + PLAN_SEED_OFFSET
    xc, pc = centre(prob, 1, seed)
    lo, hi = control_box(dyn, torch.zeros((1, dyn.n_controls), dtype=prob.dtype,
                                           device=prob.device))
    spread = prob.in_scale if prob.in_scale is not None else torch.ones(dyn.n_states)
    model, between = coarse_model(dyn, xc[0].cpu(), {k: v.cpu() for k, v in pc.items()},
                                  H, c, lo.cpu(), hi.cpu(), spread.cpu(), seed + 3)
    if model is None:
        return None
    x0, _ = sample_scenarios(prob.spec, dyn, 0, _CENTRE_SAMPLES, seed=seed,
                             dtype=torch.float64, device="cpu")
    g_lo, g_hi = prob.geometry(x0)
    width = torch.clamp(g_hi - g_lo, min=1e-3)
    box_lo = torch.nan_to_num(g_lo - width, nan=-torch.inf).numpy()
    box_hi = torch.nan_to_num(g_hi + width, nan=torch.inf).numpy()
    args = (problem, model, xc[0].double().cpu().numpy(),
            lo.double().cpu().numpy(), hi.double().cpu().numpy(), box_lo, box_hi)
    res = (milp.plan(*args, r_min, between=between) if window is None
           else milp.plan_receding(*args, window, floor=prob.opts.rho, between=between))
    if res is None:
        return None
    raw = invert_bound(dyn, torch.as_tensor(res.u))
    if raw is None:
        return None
    raw = raw.repeat_interleave(c, 0)[:H].to(dtype=prob.dtype, device=prob.device)
    with torch.no_grad():
        traj = rollout(dyn, OpenLoop(dyn.n_states, raw.unsqueeze(0)), xc, pc, H,
                       substeps=prob.spec.substeps)
        rob = float(prob.rob_fn(traj).double()[0])
    source = (f"milp_coarse{c}" if c > 1 else "milp") + \
        (f"_window{window}" if window is not None else "")
    return Plan(raw, rob, source) if math.isfinite(rob) else None


def milp_window(option: int | None, horizon: int) -> int | None:
    """The receding window of the mixed-integer planner (:func:`~stlsynth.train.milp.
    plan_receding`) under ``plan_window`` ``option`` at ``horizon``, or None for one
    program over the whole horizon: None (the default) gives ``milp.WINDOW`` above
    ``options.LONG_HORIZON`` steps, 0 never a window, N a window of N steps where the horizon
    exceeds N."""
    from stlsynth.train import milp

    if option is None:
        return milp.WINDOW if horizon > LONG_HORIZON else None
    return option if 0 < option < horizon else None
