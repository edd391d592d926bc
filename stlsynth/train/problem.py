"""The training problem, built once: dynamics, controller, CBF, performance and exact
robustness over flat parameter vectors (:class:`FlatLayout`), and the seeded validation."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from stlsynth.controller import Controller
from stlsynth.dynamics.registry import make as make_dynamics
from stlsynth.errors import UsageError, arg
from stlsynth.rollout import CHUNK, resolve_device, rollout
from stlsynth.sampling import sample_batch, sample_scenarios
from stlsynth.semantics import satisfied
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.reward import performance
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.semantics.substeps import steps_of
from stlsynth.spec import nnf
from stlsynth.spec.ceiling import check_reachable, robustness_ceiling
from stlsynth.spec.model import Spec
from stlsynth.train.options import TrainOptions

#: Seed offset of the scenarios that set the tail method's scales.
_SCALE_SEED_OFFSET = 3_571


@dataclass(frozen=True)
class FlatLayout:
    """Names, shapes and offsets of parameters packed into one flat vector."""

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    offsets: tuple[int, ...]
    size: int

    @classmethod
    def of(cls, named: Mapping[str, Tensor]) -> FlatLayout:
        names, shapes, offsets, off = [], [], [], 0
        for name, p in named.items():
            names.append(name)
            shapes.append(tuple(p.shape))
            offsets.append(off)
            off += p.numel()
        return cls(tuple(names), tuple(shapes), tuple(offsets), off)

    def flatten(self, named: Mapping[str, Tensor]) -> Tensor:
        """``{name: tensor}`` -> ``[size]``."""
        return torch.cat([named[n].detach().reshape(-1) for n in self.names])

    def views(self, flat: Tensor) -> dict[str, Tensor]:
        """``[*lead, size]`` -> ``{name: [*lead, *shape]}`` (views)."""
        lead = flat.shape[:-1]
        return {n: flat[..., o:o + math.prod(s)].reshape((*lead, *s))
                for n, s, o in zip(self.names, self.shapes, self.offsets, strict=True)}


# --------------------------------------------------------------------------- the problem


class Scales(NamedTuple):
    """:meth:`Problem.scales`: ``perf`` and ``J`` are the norms of the gradients of mean
    performance and mean J at the initial parameters; ``J_value`` the spread of J."""

    perf: float
    J: float
    J_value: float


def _scale_output(ctrl: Controller, factor: float) -> None:
    """Multiply the controller's output layer (weights and bias) by ``factor`` in place, so
    a fresh controller starts with raw outputs near 0, where every bound responds."""
    if factor != 1.0:
        with torch.no_grad():
            last = ctrl.layers[-1]
            last.weight.mul_(factor)
            last.bias.mul_(factor)


class _Explorer:
    """The stand-in controller of the exploratory rollouts: raw controls ``[N, m]`` drawn
    uniformly from [-2, 2] at every step from ``gen`` (whatever the state)."""

    def __init__(self, n_states: int, n_controls: int, n: int, gen: torch.Generator):
        self.n_states, self.n_controls, self.n, self.gen = n_states, n_controls, n, gen

    def __call__(self, x: Tensor, k: int, params=None) -> Tensor:
        raw = torch.rand((self.n, self.n_controls), generator=self.gen, dtype=torch.float64)
        return (4.0 * raw - 2.0).to(x)


def _k_init(o: TrainOptions) -> dict:
    """``{"k_init": ...}`` when the options set it (else the semantics' default applies)."""
    return {} if o.k_init is None else {"k_init": float(o.k_init)}


class Problem:
    """Everything an iteration needs, built once: dynamics, controller, CBF, objectives."""

    def __init__(self, spec: Spec, opts: TrainOptions):
        if spec.dynamics is None:
            raise UsageError("The spec has no dynamics line (it is a monitoring spec), so "
                             "there is nothing to train. Add e.g. `dynamics unicycle`.")
        if spec.reward is None:
            raise UsageError("The spec declares no reward, so training has no performance "
                             "objective. Add e.g. `reward 10*exp(-(x^2+y^2)) discount 0.9 "
                             "over [1, 20]`.")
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
                                     dtype=self.dtype).to(self.device)
        _scale_output(self.controller, opts.init_out_scale)
        self.cbf_config = {"weights": opts.weights or spec.weights,
                           "per_operator_lambda": opts.per_operator_lambda}
        self.cbf = SmoothCBF(spec, lam_init=opts.lam_init, beta_init=opts.beta_init,
                             **_k_init(opts),
                             generator=gen, **self.cbf_config).to(self.device, self.dtype)
        self.perf_fn = performance(spec)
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
            J = self.evaluate(self.plain(th), phi, x0, p)[1]
            g = (torch.autograd.grad(J.sum(), th, allow_unused=True)[0] if J.requires_grad
                 else None)
            used = g is not None and bool((g != 0).any())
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
            from stlsynth.train.plan import imitate, tighten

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
        _scale_output(ctrl, o.init_out_scale)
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
        traj = rollout(self.dynamics, self.controller, x0, p, self.spec.horizon,
                       controller_params=self.theta_layout.views(theta), substeps=K)
        return (self.perf_fn(steps_of(traj, K)), self.cbf(traj, params=self.phi_layout.views(phi)),
                traj)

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
        from stlsynth.spec import nnf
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



def validate(prob: Problem, theta: Tensor, phi: Tensor, n: int, seed: int,
             chunk: int = CHUNK) -> dict[str, float]:
    """The columns of the paper's Table I on ``n`` seeded scenarios: E[performance]
    (the spec's reward window), E[J], E[robustness], satisfied fraction, plus low quantiles."""
    perfs, js, robs = [], [], []
    with torch.no_grad():
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x0, p = sample_scenarios(prob.spec, prob.dynamics, a, b, seed=seed,
                                     dtype=prob.dtype, device=prob.device)
            perf, J, traj = prob.evaluate(theta, phi, x0, p)
            perfs.append(perf)
            js.append(J)
            robs.append(prob.rob_fn(traj))
    if not perfs:
        return {}
    perf, J, rob = torch.cat(perfs).double(), torch.cat(js).double(), torch.cat(robs).double()
    q = prob.opts.quantile
    return {"samples": n, "seed": seed, "E_performance": perf.mean().item(),
            "E_J": J.mean().item(), "E_robustness": rob.mean().item(),
            "satisfied": satisfied(rob).double().mean().item(),
            f"J_q{q:g}": torch.quantile(J, q).item(),
            "robustness_q0.05": torch.quantile(rob, 0.05).item(),
            "robustness_min": rob.min().item()}


def feasible_stat(prob: Problem, J: Tensor, rob: Tensor) -> float:
    """The statistic keep-best and the multi-start compare with ``rho`` on the validation
    set (``J``, exact ``rob`` ``[n]``): for ``tail`` the robustness that the certification
    would state on these samples (:func:`certified_bound`), else the decision statistic of
    J."""
    o = prob.opts
    if o.method == "tail":
        return certified_bound(rob, o.beta, o.confidence)[0]
    if o.decide == "quantile":
        return torch.quantile(J.double(), o.quantile).item()
    return J.double().mean().item()




def certified_bound(rob: Tensor, beta: float, confidence: float) -> tuple[float, int, int]:
    """``(r, m, n)``: with probability >= ``confidence`` over the draw of the ``n`` samples
    ``rob [n]``, P(robustness >= r) >= ``beta``, where ``r`` is the m-th smallest robustness
    and m the risk module's distribution-free rank (:func:`~stlsynth.risk.var_upper_rank`,
    the VaR upper bound of the losses ``-rob``). ``r = -inf`` (m = 0) when ``n`` is below
    :func:`~stlsynth.risk.samples_needed`."""
    from stlsynth.risk import var_upper_rank

    n = int(rob.numel())
    m = var_upper_rank(n, beta, confidence) or 0
    if m == 0:
        return -math.inf, 0, n
    return float(torch.kthvalue(rob.double().reshape(-1).cpu(), m).values), m, n


def check_training_memory(n_states: int, n_controls: int, hidden, horizon: int,
                          o: TrainOptions, device, item_bytes: int) -> None:
    """:class:`UsageError` before anything is allocated when training would need more
    memory than ``device`` has available (the shared :func:`stlsynth.checks.check_memory`):
    the controller with gradients and Adam's moments applied to the larger of the batch and
    the validation set over every step of the rollout, and the per-sample parameter copies
    ``[2N, P]`` of ``method="paper"``."""
    from stlsynth.checks import check_memory, controller_bytes

    rows = max(o.batch, o.val_samples) * (horizon + 1)
    need = controller_bytes(n_states, n_controls, hidden, rows, item_bytes, grad=True)
    if o.method == "paper":
        need += 8 * o.batch * controller_bytes(n_states, n_controls, hidden, 0, item_bytes)
    check_memory(need, f"Training a controller with hidden sizes {list(hidden)} on batches "
                 f"of {o.batch}", f"Choose smaller {arg('hidden')} layer sizes (e.g. two layers "
                 f"of 16) or a smaller {arg('batch')}.", device)


def certification_samples(o: TrainOptions) -> int:
    """The certification run's size: ``certify_samples``, or (None) ten times the
    order-statistic sample size of ``(beta, confidence)`` (:func:`~stlsynth.risk.
    samples_needed`, the smallest n whose largest loss bounds VaR_beta), at least 10000."""
    from stlsynth.risk import samples_needed

    if o.certify_samples is not None:
        return int(o.certify_samples)
    return max(10_000, 10 * samples_needed(o.beta, o.confidence))


def certify(prob: Problem, theta: Tensor, phi: Tensor, feasible_found: bool = True,
            chunk: int = CHUNK, returned: int | None = None, iterations: int | None = None
            ) -> dict:
    """Whether ``P(robustness >= rho) >= beta`` holds, at ``confidence``, on fresh scenarios
    (seed ``certify_seed``, distinct from training and validation).

    The statement is distribution-free: with n samples and m the risk module's rank
    (:func:`~stlsynth.risk.var_upper_rank`), the m-th smallest exact robustness ``r`` is,
    with probability >= confidence, a value that robustness reaches with probability >= beta;
    the requirement is certified when ``r >= rho``. ``returned``: the iteration of the
    iterate being certified, named in the statement when none was feasible;
    ``iterations``: the training's budget, named there (None: ``iters``).

    Returns plain data: ``holds`` (bool), ``bound`` (r), ``rank`` (m), ``samples``, ``seed``,
    ``rho``, ``beta``, ``confidence``, ``below_rho`` (how many of the n samples have
    robustness < rho), ``statement`` (one sentence).
    """
    o = prob.opts
    n = certification_samples(o)
    robs, Js = [], []
    with torch.no_grad():
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x0, p = sample_scenarios(prob.spec, prob.dynamics, a, b, seed=o.certify_seed,
                                     dtype=prob.dtype, device=prob.device)
            _, J, traj = prob.evaluate(theta, phi, x0, p)
            robs.append(prob.rob_fn(traj))
            Js.append(J)
    rob = torch.cat(robs).double()
    r, m, _ = certified_bound(rob, o.beta, o.confidence)
    holds = bool(math.isfinite(r) and r >= o.rho)
    req = f"P(robustness >= {o.rho:g}) >= {o.beta:g}"
    below = int((rob < o.rho).sum())
    if holds:
        text = (f"Certified: {req} holds with confidence {o.confidence:g} ({n} fresh "
                f"scenarios, seed {o.certify_seed}: the smallest robustness but {m - 1} is "
                f"{r:.4f} >= {o.rho:g}).")
    else:
        plans = prob._plans
        planned = ("" if not plans else f" ({len(plans)} from open-loop plans, the best with "
                   f"robustness {plans[0].rob:.4f} from the initial set's centre)")
        iters = o.iters if iterations is None else iterations
        again = ("" if prob.escalated_eta is None else
                 f", then {o.restarts} more with every eta started at "
                 f"{prob.escalated_eta:.3g} (A / ceiling; none of the first met it)")
        tried = (f"{o.restarts} start(s){planned}{again}, {iters} iterations, method "
                 f"{o.method}, batch {o.batch}")
        found = ("" if feasible_found else " No iterate met it on the validation set "
                 "during training either" + ("." if returned is None else
                 f"; the controller returned is the best effort there (iteration "
                 f"{returned}: the best performance among the iterates satisfying the spec "
                 f"at {o.beta:g} without the margin, else the one closest to it)."))
        gap = float((rob - torch.cat(Js).double()).mean())
        etas = prob.etas(phi)
        loose = ("" if not (gap > o.rho and etas) else
                 f" The smooth bound J that training raises averages {gap:.3g} below the "
                 f"exact robustness here, more than rho (eta = {min(etas):.3g}): a larger "
                 "initial eta tightens it (--lam-init L, or lam_init, gives eta = L^2 + 1; "
                 "docs/training.md).")
        top = robustness_ceiling(nnf.resolve(prob.spec))
        ceiling = ("" if not math.isfinite(top) else f" (No trajectory of this formula can "
                   f"have robustness above {top:.4g}, whatever the controller.)")
        text = (f"NOT certified: {req} at confidence {o.confidence:g} needs the robustness "
                f"of all but {max(m - 1, 0)} of {n} fresh scenarios (seed {o.certify_seed}) to "
                f"be >= {o.rho:g}; the smallest such value is {r:.4f} ({below} of {n} below "
                f"{o.rho:g}).{found} Tried: "
                f"{tried}. A smaller rho or beta, more iterations, a larger batch or larger "
                f"hidden layers may reach it.{loose}{ceiling}")
    return {"holds": holds, "bound": r, "rank": m, "samples": n, "seed": o.certify_seed,
            "rho": o.rho, "beta": o.beta, "confidence": o.confidence, "below_rho": below,
            "feasible_found": feasible_found, "statement": text}
