"""Fitting a feedback controller to an open-loop plan (:mod:`stlsynth.train.plan`): the
plan tracked by time-varying LQR gains (:func:`_lqr_gains`) gives rollouts from the initial
set that the controller is cloned on, with DAgger rounds (:func:`imitate`); the CBF
parameters are then fitted to the fitted controller's trajectories (:func:`tighten`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics.substeps import steps_of
from stlsynth.train.linear_model import control_box, lqr_gains
from stlsynth.train.plan import PLAN_SEED_OFFSET, OpenLoop, Plan, centre

#: Rollouts of each plan from the initial set that the controller is fitted on.
_CLONE_ROLLOUTS = 64
#: Behaviour-cloning steps of :func:`imitate` (all DAgger rounds together).
_CLONE_STEPS = 1000
#: ... times this for a plan of the closed-loop search (:func:`imitate`).
_CLOSED_LOOP_CLONING = 4
#: Rounds of DAgger in :func:`imitate`'s behaviour cloning.
_DAGGER_ROUNDS = 4
#: DAgger labels the fit's states within this distance (state-scale units) of the plan's.
_DAGGER_RADIUS = 1.0
#: Scenarios whose trajectories :func:`tighten` fits the CBF parameters to.
_TIGHTEN_SAMPLES = 256


class _Tracking:
    """The plan with time-varying linear feedback, in the bounded controls:
    ``u[k] + K[k] (x - ref[k])`` for ``x [N, n]``, clipped to the box ``[lo, hi]`` that the
    dynamics' bound reaches coordinatewise (``u [H, m]``, ``ref [H+1, n]``, gains
    ``K [H, m, n]``). Gains in the raw controls would vanish wherever the plan saturates."""

    def __init__(self, dyn, raw: Tensor, ref: Tensor, K: Tensor):
        self.u, self.ref, self.K = dyn.bound(raw), ref, K
        self.lo, self.hi = control_box(dyn, raw)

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


def roughness(dyn, raw: Tensor) -> float:
    """Mean ``|u[k+1] - u[k]|`` of the bounded controls of ``raw [H, m]``, in half ranges
    of the bound's box: 0 for a constant control, 2 for one jumping between its bounds at
    every step (how hard a plan is for a feedback controller to follow)."""
    lo, hi = control_box(dyn, raw)
    u = dyn.bound(raw) / (0.5 * (hi - lo))
    return float((u[1:] - u[:-1]).abs().mean())


def _lqr_gains(dyn, raw: Tensor, ref: Tensor, p: dict[str, Tensor], scale: Tensor
               ) -> Tensor:
    """Time-varying LQR gains ``K [H, m, n]`` along the plan ``raw [H, m]`` with its
    rollout ``ref [H+1, n]`` (parameters ``p {name: [1]}``; :func:`~stlsynth.train.
    linear_model.lqr_gains`): state cost ``diag(1 / scale^2)``, control cost
    ``diag(1 / half-range^2)`` of the bound's box. A plan replayed open loop drifts off on
    an unstable system (a pendulum held up); its tracking controller does not, so its
    rollouts are data that a feedback controller can be fitted to."""
    lo, hi = control_box(dyn, raw)
    return lqr_gains(dyn, dyn.bound(raw).detach().unsqueeze(0), ref.unsqueeze(0), p, scale,
                     0.5 * (hi - lo))[0]


def imitate(prob, theta: Tensor, plan: Plan, *, steps: int | None = None,
            track_steps: int = 100, lr: float = 0.05) -> Tensor:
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

    ``steps`` None: ``_CLONE_STEPS``, times ``_CLOSED_LOOP_CLONING`` for a closed-loop
    plan (``plan.ref``, an unstable plant's): its fit must reproduce the expert's gains
    along the whole path, not only its actions (pendulum_settle_300's first plan: 0% of
    256 scenarios satisfied after 1000 steps, 100% after 4000; the expert itself: 100%).

    Returns the fit, after a round of phase 1 or after phase 2, with the highest mean exact
    robustness over its closed-loop rollouts from those initial states.
    """
    if steps is None:
        steps = _CLONE_STEPS * (_CLOSED_LOOP_CLONING if plan.ref is not None else 1)
    dyn, H = prob.dynamics, prob.spec.horizon
    n = _CLONE_ROLLOUTS
    seed = prob.opts.seed + PLAN_SEED_OFFSET
    x0, p = sample_scenarios(prob.spec, dyn, 0, n, seed=seed + 1, dtype=prob.dtype,
                             device=prob.device)
    raw = plan.raw.to(prob.dtype)
    with torch.no_grad():
        xc, pc = centre(prob, 1, seed)
        ref = (plan.ref.to(prob.dtype).unsqueeze(0) if plan.ref is not None  # [1, H+1, n]
               else rollout(dyn, OpenLoop(dyn.n_states, raw.unsqueeze(0)), xc, pc, H))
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
                             seed=prob.opts.seed + PLAN_SEED_OFFSET + 2, dtype=prob.dtype,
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
