"""The closed-loop plan search (``plan_feedback``; :func:`~stlsynth.train.plan.find_plans`
with :class:`Loop`): on an unstable plant at a long horizon no open-loop sequence from the
centre stays a plan (a pendulum held up amplifies any error by about 1e40 over 300 steps),
so each member of the population tracks its own path with time-varying LQR gains
(:class:`Feedback`, :func:`~stlsynth.train.linear_model.lqr_gains`), relinearised at every
restart of the search (every 50 steps), and offsets keep its controls there. The search
also climbs the horizon in ``_STAGES`` equal stages of its iterations: stage s judges (J
and the exact robustness alike) the path up to step ``(s + 1) H / _STAGES``, after which
the reference rests at the nearest equilibrium (:meth:`Loop.equilibrium`), which the gains
then hold; every member resumes its best iterate at each stage. A pendulum that must swing
up and hold the top for 240 steps scores a path that falls after a short hold no better
than hanging still, so without the stages the search settles hanging. The early stop
applies in the last stage, which judges the whole path. A plan is its best iterate on the
whole path, of any stage: its controls (raw, :func:`~stlsynth.train.linear_model.
invert_bound`) and its path as the reference (``Plan.ref``) that the fit tracks instead of
an open-loop replay.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios
from stlsynth.train.linear_model import control_box, invert_bound, jacobians, lqr_gains
from stlsynth.train.options import LONG_HORIZON


class PreBounded:
    """A plugin whose controls arrive bounded (``bound`` is the identity; everything else
    is the plugin's): what :func:`rollout` needs for a controller that returns bounded
    controls, like :class:`Feedback`."""

    def __init__(self, dyn):
        self._dyn = dyn

    def bound(self, u: Tensor) -> Tensor:
        return u

    def __getattr__(self, name):
        return getattr(self._dyn, name)


class Feedback:
    """The closed-loop plan search's population controller: bounded controls
    ``clip(bound(U[:, k]) + D[:, k] + K[:, k] (x - ref[:, k]))`` for raw sequences
    ``U [N, H, m]``, offsets ``D [N, H, m]``, references ``ref [N, H+1, n]`` and gains
    ``K [N, H, m, n]``, clipped to ``[lo, hi]`` (within the bound's box): each member tracks its own
    last path, so a change of ``U`` moves the path without the open loop's blow-up."""

    def __init__(self, dyn, U: Tensor, D: Tensor, ref: Tensor, K: Tensor, lo: Tensor,
                 hi: Tensor):
        self.dyn, self.U, self.D, self.ref, self.K, self.lo, self.hi = dyn, U, D, ref, K, lo, hi
        self.n_states, self.n_controls = dyn.n_states, dyn.n_controls

    def __call__(self, x: Tensor, k: int, params=None) -> Tensor:
        u = self.dyn.bound(self.U[:, k]) + self.D[:, k] + torch.einsum(
            "nmj,nj->nm", self.K[:, k], x - self.ref[:, k])
        return torch.maximum(torch.minimum(u, self.hi), self.lo)


#: The closed-loop plan search (:func:`plan_feedback`) is used where a perturbation of the
#: state can grow by more than this over the horizon (the largest spectral radius of a
#: step's Jacobian, to the power H).
_FEEDBACK_GROWTH = 1e6
#: The closed-loop search's curriculum: stage s of this many judges the path up to step
#: ``(s + 1) H / _STAGES``, held there after (:meth:`Loop.held`).
_STAGES = 4
#: Seeded states at which :func:`step_growth` linearises the plant.
_GROWTH_SAMPLES = 64


def step_growth(prob, seed: int) -> float:
    """The log of the largest spectral radius of a step's state Jacobian (:func:`~stlsynth.
    train.linear_model.jacobians`) over ``_GROWTH_SAMPLES`` seeded states uniform in the
    spec's geometry (:meth:`~stlsynth.train.problem.Problem.geometry`: its thresholds and
    the initial set; the initial set's range along a state no predicate bounds), controls
    uniform in the bound's box, the scenarios' parameters (all drawn with ``seed``), at
    step 0: how fast the open
    loop can amplify an error per step (a pendulum near upright: 0.31 at DT = 0.1, a factor
    1.36 per step; a double integrator or a unicycle: 0)."""
    dyn, n = prob.dynamics, _GROWTH_SAMPLES
    x0, p = sample_scenarios(prob.spec, dyn, 0, n, seed=seed, dtype=torch.float64,
                             device=prob.device)
    g_lo, g_hi = prob.geometry(x0)
    lo = torch.where(torch.isnan(g_lo), x0.amin(0), g_lo)
    hi = torch.where(torch.isnan(g_hi), x0.amax(0), g_hi)
    gen = torch.Generator().manual_seed(seed)
    x = lo + (hi - lo) * torch.rand((n, dyn.n_states), generator=gen, dtype=torch.float64
                                    ).to(lo.device)
    u_lo, u_hi = control_box(dyn, torch.zeros((1, dyn.n_controls), dtype=torch.float64))
    u = u_lo + (u_hi - u_lo) * torch.rand((n, dyn.n_controls), generator=gen,
                                          dtype=torch.float64).to(u_lo.device)
    A, _ = jacobians(dyn, x.to(prob.dtype), u.to(prob.dtype),
                     {k: v.to(prob.dtype) for k, v in p.items()}, 0)
    radius = torch.linalg.eigvals(A).abs().amax(-1)
    radius = radius[torch.isfinite(radius)]
    return float(radius.max().log()) if radius.numel() else 0.0


def plan_feedback(prob, seed: int) -> bool:
    """Whether the plan search runs in closed loop (``plan_feedback``; None: above
    ``LONG_HORIZON`` steps where :func:`step_growth` over the horizon exceeds
    ``_FEEDBACK_GROWTH``: a pendulum near upright can amplify an error by 1e40 over 300
    steps, so no open-loop sequence from the centre stays a plan, while a double
    integrator's errors grow only linearly)."""
    o, H = prob.opts, prob.spec.horizon
    if o.plan_feedback is not None:
        return bool(o.plan_feedback)
    return H > LONG_HORIZON and H * step_growth(prob, seed) > math.log(_FEEDBACK_GROWTH)


class Loop:
    """The closed-loop search's state (:func:`~stlsynth.train.plan.find_plans`): each
    member's offsets ``D [N, H, m]``, reference ``ref [N, H+1, n]`` and gains
    ``K [N, H, m, n]`` of :class:`Feedback`, now and at its best iterate, for raw sequences
    ``U [N, H, m]`` and parameters ``p {name: [N]}``. Replaced, never changed in place (the
    last rollout's graph holds them)."""

    def __init__(self, prob, U: Tensor, p: dict[str, Tensor]):
        self.prob, self.U, self.p = prob, U, p
        self.dyn = PreBounded(prob.dynamics)
        N, H, m = U.shape
        n = prob.dynamics.n_states
        lo, hi = control_box(prob.dynamics, U[0].detach())
        # The box less 1e-3 of its half width: a bound's saturated end has no raw control.
        mid, half = 0.5 * (hi + lo), 0.5 * (hi - lo) * (1 - 1e-3)
        self.lo, self.hi = mid - half, mid + half
        self.D = U.new_zeros((N, H, m))
        self.ref = U.new_zeros((N, H + 1, n))
        self.K = U.new_zeros((N, H, m, n))
        self.best = [self.D.clone(), self.ref.clone(), self.K.clone()]
        scale = prob.in_scale if prob.in_scale is not None else torch.ones(n)
        self.scale = torch.where(scale > 0, scale, torch.ones_like(scale)).to(U.device)
        self.stage, self.last_stage = -1, False
        self.whole_rob = torch.full((N,), -torch.inf, dtype=torch.float64, device=U.device)
        self.whole_U, self.whole_traj = U.detach().clone(), None
        self.whole = [t.clone() for t in self.best]

    def restart_stage(self, U: Tensor, best_U: Tensor, best_rob: Tensor) -> Tensor:
        """A new stage: every member back at its best iterate of the last (``U`` set to
        ``best_U`` in place, the state to its best); returns the stage's best robustness,
        none yet (``-inf`` like ``best_rob``). Without this, a stage's members drift where
        it does not judge them (after its held step) and the next stage starts there."""
        with torch.no_grad():
            U.copy_(best_U)
        self.D, self.ref, self.K = (b.clone() for b in self.best)
        return torch.full_like(best_rob, -torch.inf)

    def keep_whole(self, rob: Tensor, traj: Tensor) -> None:
        """Keep each member's best iterate judged on the whole path: robustness ``rob [N]``
        of the whole rollout ``traj [N, T, n]`` (what the plans are taken from)."""
        better = rob > self.whole_rob
        self.whole_rob = torch.where(better, rob, self.whole_rob)
        self.whole_U[better] = self.U.detach()[better]
        for b, cur in zip(self.whole, (self.D, self.ref, self.K), strict=True):
            b[better] = cur[better]
        if self.whole_traj is None:
            self.whole_traj = traj.detach().clone()
        else:
            self.whole_traj[better] = traj.detach()[better]

    def stage_at(self, i: int, iters: int) -> bool:
        """Enter the curriculum's stage at iteration ``i`` of ``iters``; whether it is new."""
        stage = min(_STAGES - 1, i * _STAGES // max(iters, 1))
        new, self.stage = stage != self.stage, stage
        self.last_stage = stage == _STAGES - 1
        return new

    def held(self, traj: Tensor, K: int | None = None) -> Tensor:
        """``traj [N, T, n]`` (``K`` rows a step; None: the spec's substeps) judged at the
        current stage: its states after step ``(stage + 1) H / _STAGES`` replaced by that
        step's (the last stage: unchanged)."""
        H = self.prob.spec.horizon
        K = self.prob.spec.substeps if K is None else K
        row = ((self.stage + 1) * H // _STAGES) * K
        if row >= traj.shape[1] - 1:
            return traj
        return torch.cat([traj[:, :row + 1],
                          traj[:, row:row + 1].expand(-1, traj.shape[1] - row - 1, -1)], 1)

    def controller(self, rows: slice | Tensor = slice(None), whole: bool = False
                   ) -> Feedback:
        """The population's controller (``rows`` of it; ``whole``: at the best iterates
        on the whole path)."""
        D, ref, K = self.whole if whole else (self.D, self.ref, self.K)
        U = self.whole_U if whole else self.U
        return Feedback(self.prob.dynamics, U[rows], D[rows], ref[rows], K[rows], self.lo,
                         self.hi)

    def relinearise(self, x0: Tensor) -> None:
        """Each member's path from ``x0 [N, n]`` under its controller becomes its
        reference, with LQR gains along it and offsets that keep its controls."""
        dyn, H = self.prob.dynamics, self.prob.spec.horizon
        with torch.no_grad():
            traj, u = rollout(self.dyn, self.controller(), x0, self.p, H, with_controls=True)
            h = (self.stage + 1) * H // _STAGES
            if h < H:  # after the judged steps: rest at the nearest equilibrium
                xe, ue = self.equilibrium(traj[:, h], u[:, h - 1], h)
                traj = torch.cat([traj[:, :h + 1], xe.unsqueeze(1).expand(-1, H - h, -1)], 1)
                u = torch.cat([u[:, :h], ue.unsqueeze(1).expand(-1, H - h, -1)], 1)
            self.D = u - dyn.bound(self.U)
            self.ref = traj
            self.K = lqr_gains(dyn, u, traj, self.p, self.scale, 0.5 * (self.hi - self.lo))

    def equilibrium(self, x: Tensor, u: Tensor, k: int, iters: int = 20
                    ) -> tuple[Tensor, Tensor]:
        """States ``[N, n]`` and controls ``[N, m]`` near ``x, u`` where the step at ``k``
        stays put (Gauss-Newton on ``f(x, u) - x`` plus 1e-2 of the distance to ``x`` in
        state-scale units; controls kept in the box)."""
        dyn, w = self.prob.dynamics, 1e-2
        n, m = x.shape[-1], u.shape[-1]
        xa, ua, anchor = x.double(), u.double(), x.double()
        s = self.scale.double()
        eye = torch.eye(n, dtype=torch.float64).expand(x.shape[0], n, n)
        p = {k_: v.double() for k_, v in self.p.items()}
        for _ in range(iters):
            A, B = jacobians(dyn, xa, ua, p, k)
            r1 = (dyn.step(xa, ua, p, k) - xa) / s
            r2 = w * (xa - anchor) / s
            J = torch.cat([torch.cat([(A - eye) / s.view(1, n, 1), B / s.view(1, n, 1)], 2),
                           torch.cat([w * eye / s.view(1, n, 1),
                                      torch.zeros((x.shape[0], n, m), dtype=torch.float64)],
                                     2)], 1)  # [N, 2n, n+m]
            r = torch.cat([r1, r2], 1).unsqueeze(-1)
            dz = torch.linalg.lstsq(J, r).solution[..., 0]
            if not torch.isfinite(dz).all():
                break
            xa = xa - dz[:, :n]
            ua = torch.maximum(torch.minimum(ua - dz[:, n:], self.hi.double()), self.lo.double())
        return xa.to(x.dtype), ua.to(u.dtype)

    def keep(self, better: Tensor) -> None:
        """The members ``better [N]`` (bool) have a new best iterate: keep their state."""
        for b, cur in zip(self.best, (self.D, self.ref, self.K), strict=True):
            b[better] = cur[better]

    def inherit(self, worse: Tensor, pick: Tensor) -> None:
        """Members ``worse`` restart from the best iterates of members ``pick``."""
        new = []
        for b, cur in zip(self.best, (self.D, self.ref, self.K), strict=True):
            cur = cur.clone()
            cur[worse] = b[pick]
            new.append(cur)
        self.D, self.ref, self.K = new

    def plan(self, x0: Tensor, j: int) -> tuple[Tensor, float, Tensor] | None:
        """Member ``j``'s best iterate on the whole path as a :class:`Plan` (its path from
        ``x0``'s row, scored afresh), or None where its controls have no raw controls."""
        prob, H = self.prob, self.prob.spec.horizon
        with torch.no_grad():
            ctrl = self.controller(slice(j, j + 1), whole=True)
            traj, u = rollout(self.dyn, ctrl, x0[j:j + 1], {k: v[j:j + 1] for k, v in
                                                             self.p.items()}, H,
                              with_controls=True)
            rob = float(prob.rob_fn(rollout(self.dyn, ctrl, x0[j:j + 1], {
                k: v[j:j + 1] for k, v in self.p.items()}, H, substeps=prob.spec.substeps)
            ).double()[0])
        raw = invert_bound(prob.dynamics, u[0])
        if raw is None or not math.isfinite(rob):
            return None
        return raw.to(prob.dtype), rob, traj[0]
