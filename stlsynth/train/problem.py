"""The training problem, built once: dynamics, controller, CBF, performance and exact
robustness over flat parameter vectors (:class:`FlatLayout`), and the seeded validation."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from stlsynth.controller import Controller, scale_output
from stlsynth.dynamics.registry import make as make_dynamics
from stlsynth.errors import UsageError
from stlsynth.rollout import resolve_device, rollout
from stlsynth.sampling import sample_batch, sample_scenarios
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.reward import performance
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.semantics.substeps import steps_of
from stlsynth.spec import nnf
from stlsynth.spec.ceiling import check_reachable
from stlsynth.spec.model import Spec
from stlsynth.train.layout import FlatLayout
from stlsynth.train.option_checks import check_training_memory
from stlsynth.train.options import TrainOptions, feedforward_steps

#: Seed offset of the scenarios that set the tail method's scales.
_SCALE_SEED_OFFSET = 3_571


# --------------------------------------------------------------------------- the problem


class Scales(NamedTuple):
    """:meth:`Problem.scales`: ``perf`` and ``J`` are the norms of the gradients of mean
    performance and mean J at the initial parameters; ``J_value`` the spread of J."""

    perf: float
    J: float
    J_value: float


class _Explorer:
    """The stand-in controller of the exploratory rollouts: raw controls ``[N, m]`` drawn
    uniformly from [-2, 2] at every step from ``gen`` (whatever the state)."""

    def __init__(self, n_states: int, n_controls: int, n: int, gen: torch.Generator):
        self.n_states, self.n_controls, self.n, self.gen = n_states, n_controls, n, gen

    def __call__(self, x: Tensor, k: int, params=None) -> Tensor:
        raw = torch.rand((self.n, self.n_controls), generator=self.gen, dtype=torch.float64)
        return (4.0 * raw - 2.0).to(x)


def _no_reward(traj: Tensor) -> Tensor:
    """The performance of a spec without a reward: 0 for each trajectory ``[..., T+1, n]``."""
    return traj.new_zeros(traj.shape[:-2])


def _k_init(o: TrainOptions) -> dict:
    """``{"k_init": ...}`` when the options set it (else the semantics' default applies)."""
    return {} if o.k_init is None else {"k_init": float(o.k_init)}


class Problem:
    """Everything an iteration needs, built once: dynamics, controller, CBF, objectives."""

    def __init__(self, spec: Spec, opts: TrainOptions):
        if spec.dynamics is None:
            raise UsageError("The spec has no dynamics line (it is a monitoring spec), so "
                             "there is nothing to train. Add e.g. `dynamics unicycle`.")
        check_reachable(spec, opts.rho)
        base_dir = Path(spec.filename).parent if spec.filename else None
        self.spec, self.opts = spec, opts
        self.device = resolve_device(opts.device)
        self.dtype = torch.float64 if opts.dtype == "float64" else torch.float32
        self.dynamics = make_dynamics(spec.dynamics, base_dir)
        hidden = opts.hidden or tuple(getattr(self.dynamics, "default_hidden", (16,)))
        check_training_memory(self.dynamics.n_states, self.dynamics.n_controls, hidden,
                              spec.horizon, opts, self.device,
                              torch.empty((), dtype=self.dtype).element_size())
        gen = torch.Generator().manual_seed(opts.seed)
        self.controller = Controller(self.dynamics.n_states, self.dynamics.n_controls, hidden,
                                     opts.activation, time_scale=(
                                         opts.time_scale if opts.time_scale is not None
                                         else 1.0 / max(spec.horizon, 1)),
                                     generator=gen, init_scale=opts.init_scale,
                                     feedforward=feedforward_steps(opts, spec.horizon),
                                     dtype=self.dtype).to(self.device)
        scale_output(self.controller, opts.init_out_scale)
        self.cbf_config = {"weights": opts.weights or spec.weights,
                           "per_operator_lambda": opts.per_operator_lambda}
        self.cbf = SmoothCBF(spec, lam_init=opts.lam_init, beta_init=opts.beta_init,
                             **_k_init(opts),
                             generator=gen, **self.cbf_config).to(self.device, self.dtype)
        # No reward line: pure satisfaction, the performance is 0 (the constraint alone).
        self.perf_fn = performance(spec) if spec.reward is not None else _no_reward
        self.rob_fn = exact_robustness(spec)
        self.theta_layout = FlatLayout.of(dict(self.controller.named_parameters()))
        self.phi_layout = FlatLayout.of(dict(self.cbf.named_parameters()))
        self.gen = torch.Generator().manual_seed(opts.seed + 1)
        self._init_ctrl = {k: v.detach().clone() for k, v in self.controller.named_parameters()}
        self._init_cbf = {k: v.detach().clone() for k, v in self.cbf.named_parameters()}
        self._scales: Scales | None = None
        self._plans: list | None = None
        self.escalated_eta: float | None = None  # every eta's start after an escalation
        self.in_shift: Tensor | None = None
        self.in_scale: Tensor | None = None
        if opts.normalize:
            self.in_shift, self.in_scale = self._input_normalisation()
            theta, phi = self.initial_flat(0)
            self.load_flat(self.plain(theta), phi)  # the module: the plain initial controller
        self._check_controller_matters()

    def _check_controller_matters(self) -> None:
        """:class:`UsageError` when the smooth J cannot depend on the controller (``spec
        true``, ``1 > 0``, a predicate on step 0 only): there would be nothing to learn."""
        x0, p = sample_scenarios(self.spec, self.dynamics, 0, 4, seed=self.opts.seed,
                                 dtype=self.dtype, device=self.device)
        theta, phi = self.initial_flat(0)
        with torch.enable_grad():
            th = theta.clone().requires_grad_(True)
            perf, J, _ = self.evaluate(self.plain(th), phi, x0, p)
            g = (torch.autograd.grad(J.sum(), th, allow_unused=True)[0] if J.requires_grad
                 else None)
            used = g is not None and bool((g != 0).any())
        #: the reward does not depend on the trajectory (``reward 0``, or none): the early
        #: stop ends training at the first feasible validation (:mod:`~stlsynth.train.
        #: early_stop`)
        self.constant_reward = not perf.requires_grad
        if not used:
            raise UsageError("The spec does not depend on the controller: its robustness is "
                             "the same whatever the controller does (e.g. `spec true`, "
                             "`1 > 0`, or predicates on step 0 only, which the initial state "
                             "alone decides), so there is nothing to train. Constrain states "
                             "at steps >= 1, e.g. `F[1,10] in(Goal)`.")

    def initial_flat(self, start: int, plan: bool = False) -> tuple[Tensor, Tensor]:
        """Flat initial ``(theta, phi)`` of multi-start candidate ``start`` (0: the modules'
        own initialisation from ``seed``); with ``plan``, candidate ``start >= 1`` begins
        from plan ``start - 1`` where the search found one (:meth:`has_plan`): a controller
        fitted to it, and CBF parameters fitted to that controller."""
        if start == 0:
            return (self.theta_layout.flatten(dict(self._init_ctrl)),
                    self._escalated(self.phi_layout.flatten(dict(self._init_cbf))))
        theta, phi = self._random_flat(start)
        phi = self._escalated(phi)
        if plan and self.has_plan(start):
            from stlsynth.train.fit import imitate, tighten

            theta = imitate(self, theta, self.plans()[start - 1])
            phi = tighten(self, theta, phi)
        return theta, phi

    def escalate(self, eta: float) -> None:
        """Start every eta of the candidates (and of the plan search) at ``eta`` from now on
        (the loop's second multi-start round): the plans and the step's scales are found
        again at it."""
        self.escalated_eta = float(eta)
        self._plans = None
        self._scales = None

    def _escalated(self, phi: Tensor) -> Tensor:
        """``phi [Q]`` with every lambda set to ``sqrt(escalated_eta - 1)`` (a copy; ``phi``
        itself before an escalation)."""
        if self.escalated_eta is None:
            return phi
        phi = phi.clone()
        lam = math.sqrt(self.escalated_eta - 1)
        for name, view in self.phi_layout.views(phi).items():
            if name.startswith("lam"):
                view.fill_(lam)
        return phi

    def etas(self, phi: Tensor) -> list[float]:
        """Every eta (``lam^2 + 1``) of flat CBF parameters ``phi [Q]``, in layout order
        (one per lambda: one, or one per conjunctive operator)."""
        return [float(x) ** 2 + 1 for k, v in self.phi_layout.views(phi).items()
                if k.startswith("lam") for x in v.flatten().tolist()]

    def has_plan(self, start: int) -> bool:
        """Whether the plan search found a plan for multi-start candidate ``start``."""
        return 1 <= start <= len(self.plans())

    def plans(self) -> list:
        """The open-loop plans of the ``plan`` warm start, one per multi-start candidate
        after the first (found once, :func:`~stlsynth.train.plan.find_plans`; with
        ``plan_milp``, :func:`~stlsynth.train.plan.milp_plan`'s may lead)."""
        if self._plans is None:
            from stlsynth.train.plan import find_plans, milp_margin_floor, milp_plan

            o, count = self.opts, self.opts.restarts - 1
            plans = (find_plans(self, count, population=o.plan_population,
                                iters=o.plan_iters) if count else [])
            if count and (o.plan_milp in ("best", "first") or (
                    o.plan_milp == "fallback" and (not plans or plans[0].rob < o.rho))):
                best = milp_plan(self, milp_margin_floor(o.plan_milp, plans))
                if best is not None and (o.plan_milp == "first" or not plans
                                         or best.rob > plans[0].rob):
                    plans = [best, *plans[:count - 1]]
            self._plans = plans
        return self._plans

    def _random_flat(self, start: int) -> tuple[Tensor, Tensor]:
        """Flat ``(theta, phi)`` of a fresh initialisation seeded by ``seed`` and ``start``."""
        o = self.opts
        gen = torch.Generator().manual_seed(o.seed + 1_000_003 * start)
        ctrl = Controller.from_config(self.controller.config(), dtype=self.dtype)
        ctrl.reset_parameters(gen, o.init_scale)
        scale_output(ctrl, o.init_out_scale)
        cbf = SmoothCBF(self.spec, lam_init=o.lam_init, beta_init=o.beta_init,
                        **_k_init(o), generator=gen,
                        **self.cbf_config)
        return (self.theta_layout.flatten(dict(ctrl.named_parameters())).to(self.device),
                self.phi_layout.flatten(dict(cbf.named_parameters())).to(self.device,
                                                                         self.dtype))

    def evaluate(self, theta: Tensor, phi: Tensor, x0: Tensor, p: Mapping[str, Tensor]
                 ) -> tuple[Tensor, Tensor, Tensor]:
        """``perf [N]``, ``J [N]``, ``traj [N, H+1, n]`` from scenarios ``x0 [N, n]``, ``p``
        with flat controller parameters ``theta`` (plain: the controller's own, as in a model
        file) and CBF parameters ``phi``, shared (``[P]``, ``[Q]``) or per sample
        (``[N, P]``, ``[N, Q]``). With the spec's ``substeps K``, ``traj`` is the refined
        ``[N, H*K+1, n]`` that ``cbf`` and ``rob_fn`` judge; the reward sees the steps."""
        K = self.spec.substeps
        views = self.theta_layout.views(theta)
        if getattr(self.perf_fn, "needs_controls", False):  # a reward naming controls
            traj, U = rollout(self.dynamics, self.controller, x0, p, self.spec.horizon,
                              controller_params=views, with_controls=True, substeps=K)
            perf = self.perf_fn(steps_of(traj, K), U)
        else:
            traj = rollout(self.dynamics, self.controller, x0, p, self.spec.horizon,
                           controller_params=views, substeps=K)
            perf = self.perf_fn(steps_of(traj, K))
        return perf, self.cbf(traj, params=self.phi_layout.views(phi)), traj

    def plain(self, theta: Tensor) -> Tensor:
        """The controller's own flat parameters ``[*lead, P]`` from the trainer's.

        With ``normalize`` the trainer's first layer acts on normalised states
        ``(x - shift) / scale``; it is folded into the plain first layer
        (``W = W' / scale``, ``b = b' - W' (shift / scale)``), exactly and differentiably, so
        the controller (and the model file) needs no normalisation of its own. The identity
        without ``normalize``.
        """
        if self.in_shift is None:
            return theta
        n = self.dynamics.n_states
        views = self.theta_layout.views(theta)
        W, b = views["layers.0.weight"], views["layers.0.bias"]
        Wx = W[..., :n] / self.in_scale
        views["layers.0.weight"] = torch.cat([Wx, W[..., n:]], -1)
        views["layers.0.bias"] = b - (Wx * self.in_shift).sum(-1)
        lead = theta.shape[:-1]
        return torch.cat([views[k].reshape(*lead, -1) for k in self.theta_layout.names], -1)

    def _input_normalisation(self) -> tuple[Tensor, Tensor]:
        """``(shift, scale)`` per state: the mean and standard deviation of the states over
        every step of seeded exploratory rollouts (the initial set, then raw controls drawn
        uniformly from [-2, 2] at every step through the dynamics' own bound), so the
        scale reflects the states the closed loop can reach, not the initial controller's
        (which may barely move, or saturate); a state that does not vary keeps scale 1.

        The scale of a state is at most ``normalize_cap`` times the width of the spec's
        geometry along it (:meth:`geometry`): over a long horizon a random walk wanders
        far beyond where the spec looks (an integrator's 100 steps spread x over +-100 when
        the patrol's boxes span 5), and a controller whose first layer sees the workspace
        as a speck cannot tell its boxes apart (docs/training.md, "Where it failed")."""
        n = max(self.opts.batch, 256)
        seed = self.opts.seed + _SCALE_SEED_OFFSET
        x0, p = sample_scenarios(self.spec, self.dynamics, 0, n, seed=seed, dtype=self.dtype,
                                 device=self.device)
        explorer = _Explorer(self.dynamics.n_states, self.dynamics.n_controls, n,
                             torch.Generator().manual_seed(seed))
        with torch.no_grad():
            traj = rollout(self.dynamics, explorer, x0, p, self.spec.horizon)
        flat = traj.double().reshape(-1, traj.shape[-1])
        shift, sd = flat.mean(0), flat.std(0)
        ok = torch.isfinite(sd) & (sd > 1e-9 * (shift.abs() + 1))
        scale = torch.where(ok, sd, torch.ones_like(sd))
        shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
        if self.opts.normalize_cap > 0:
            lo, hi = self.geometry(traj[:, 0].double())
            cap = self.opts.normalize_cap * (hi - lo)
            scale = torch.where(torch.isfinite(cap) & (cap > 0), torch.minimum(scale, cap),
                                scale)
        return shift.to(self.dtype), scale.to(self.dtype)

    def geometry(self, x0: Tensor) -> tuple[Tensor, Tensor]:
        """Per state, the hull ``lo, hi [n]`` (float64) of the spec's thresholds along it
        (:func:`stlsynth.spec.affine.thresholds`: ``x >= 4`` gives 4) and of the initial
        states ``x0 [N, n]``; NaN for a state no predicate thresholds alone."""
        from stlsynth.spec.affine import thresholds

        lo = torch.full((x0.shape[-1],), math.nan, dtype=torch.float64)
        hi = lo.clone()
        start_lo, start_hi = x0.double().amin(0).cpu(), x0.double().amax(0).cpu()
        for i, ts in enumerate(thresholds(nnf.resolve(self.spec))):
            if ts:
                lo[i] = min(min(ts), float(start_lo[i]))
                hi[i] = max(max(ts), float(start_hi[i]))
        return lo.to(x0.device), hi.to(x0.device)

    def scales(self) -> Scales:
        """The units in which the ``tail`` method weighs reward against the constraint, from
        ``batch`` seeded scenarios at the initial parameters (:class:`Scales`): the gradient
        norms of mean performance and mean J with respect to the parameters (so that at
        weight 1 each pulls the parameters equally hard, whatever the problem's units and
        however small its initial set), and the spread of J (the unit of the constraint's
        violation in the dual step). Each is floored so none is 0."""
        if self._scales is None:
            n = max(self.opts.batch, 100)
            x0, p = sample_scenarios(self.spec, self.dynamics, 0, n,
                                     seed=self.opts.seed + _SCALE_SEED_OFFSET,
                                     dtype=self.dtype, device=self.device)
            theta, phi = self.initial_flat(0)
            with torch.enable_grad():
                th = theta.clone().requires_grad_(True)
                ph = phi.clone().requires_grad_(True)
                perf, J, _ = self.evaluate(self.plain(th), ph, x0, p)
                norms = []
                for v in (perf, J):
                    if not v.requires_grad:  # a constant reward: no gradient, the floor
                        norms.append(0.0)
                        continue
                    g = torch.autograd.grad(v.mean(), (th, ph), allow_unused=True,
                                            retain_graph=True, materialize_grads=True)
                    norms.append(float(torch.cat(g).double().norm()))
            sd, mag = float(J.detach().double().std()), float(J.detach().double().abs().mean())
            spread = sd if sd > 1e-3 * (mag + 1e-12) and sd > 1e-12 else max(mag, 1.0)
            fin = [g if math.isfinite(g) and g > 1e-12 else 1.0 for g in norms]
            self._scales = Scales(fin[0], fin[1], spread)
        return self._scales

    def draw(self, n: int) -> tuple[Tensor, dict[str, Tensor]]:
        return sample_batch(self.spec, self.dynamics, n, self.gen, dtype=self.dtype,
                            device=self.device)

    def load_flat(self, theta: Tensor, phi: Tensor) -> None:
        """Copy plain flat vectors into the controller and CBF modules."""
        with torch.no_grad():
            for name, v in self.theta_layout.views(theta).items():
                self.controller.get_parameter(name).copy_(v)
            for name, v in self.phi_layout.views(phi).items():
                self.cbf.get_parameter(name).copy_(v)
