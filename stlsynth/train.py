"""Risk-aware training of a neural controller (the paper's Algorithm 2) and its baseline.

One iteration, all of it batched (no Python loop over samples):

1. draw ``batch`` scenarios ``(x0, params)`` (fresh each iteration, or once);
2. one forward pass of ``2 * batch`` closed-loop rollouts with the controller and CBF
   parameters *expanded along the batch* (``[2N, *shape]`` per parameter) and one backward
   pass of ``sum(perf[:N]) + sum(J[N:])``: rows ``0..N-1`` hold every sample's gradient of
   the performance (w.r.t. theta), rows ``N..2N-1`` every sample's gradient of the smooth
   CBF ``J`` (w.r.t. theta, lambda and every beta);
3. reduce them to one performance gradient ``d1`` and one STL gradient ``d2``
   (``max``: the sample with the largest norm, the paper's rule; ``mean``; ``violators``:
   the mean over the samples whose ``J`` is below ``rho``);
4. form the candidate Adam updates: performance, STL, performance slowed by ``tau``;
5. pick one with the paper's switching rule against the margin ``rho``, judged on
   ``decide``: ``sample`` (one fresh initial state, the paper), or a statistic of the
   batch's ``J`` values (``quantile`` / ``mean``).

The whole iteration (rollouts, gradients, moments, candidates, decision) is one function,
run under ``torch.compile`` when ``compile=True`` (compiled once per process and option set;
eager fallback if compilation fails). Parameters live in two flat vectors (``theta`` for the
controller, ``phi`` for the CBF) whose named views feed :class:`~stlsynth.controller.
Controller` and :class:`~stlsynth.semantics.smooth.SmoothCBF` through their per-sample
functional forms.

``method="lagrangian"``: the naive objective of eq. (9), ``perf + w * J`` with a fixed
multiplier ``w`` (``multiplier``), one Adam optimiser, same budget: the baseline the paper
argues against.

``method="primal-dual"``: the same Lagrangian direction ``mean(G1) + w_t * mean(G2)`` (G2
with the CBF parameters), one Adam optimiser, but the multiplier is adapted each iteration by
dual ascent on the margin, ``w_{t+1} = clamp(w_t + dual_lr * (rho - s_t), 0, multiplier_max)``
with ``s_t`` the switching rule's decision statistic (e.g. the ``quantile`` of the batch's J):
``w`` grows while the statistic is below ``rho`` and shrinks when it is above. ``w`` is
training state (carried through the step, checkpoints and the log).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from stlsynth.controller import Controller
from stlsynth.dynamics.registry import make as make_dynamics
from stlsynth.errors import TrainingError, UsageError, did_you_mean
from stlsynth.outputs import check_output_path, write_error
from stlsynth.rollout import resolve_device, rollout
from stlsynth.sampling import sample_batch, sample_scenarios
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.reward import performance
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec.model import Spec

METHODS = ("paper", "lagrangian", "primal-dual")
GRADS = ("max", "mean", "violators")
DECIDE = ("sample", "quantile", "mean")
BRANCHES = ("perf", "stl", "slow")  # the paper's lines 12 (both improved), 14 (STL), 16 (slow)

#: Seed offset of the fixed validation set used during training (keep-best, progress).
_VAL_SEED_OFFSET = 7_919
#: Default seed of the final validation samples (independent of the training seed).
FINAL_VALIDATION_SEED = 2_147_483_647


@dataclass(frozen=True)
class TrainOptions:
    """Every training option (defaults: what reached the best results, docs/training.md).

    Attributes:
        rho: robustness margin on the smooth CBF J.
        tau: slow-down of the performance step while the margin holds.
        iters: iterations.
        batch: sampled initial states per iteration (the set I-hat).
        fresh_batch: draw the batch afresh each iteration (False: once, at the start).
        lr, lr_stl: step sizes of the performance and STL updates (lr_stl None: lr).
        betas, betas_stl: Adam decay rates of the two moment buffers (betas_stl None: betas).
        eps: added to the second moment under the square root.
        bias_correction: Adam's bias correction (the authors' code has none).
        reset_every: zero both moment buffers every so many iterations (0: never).
        grad_perf, grad_stl: reduction of per-sample gradients: max | mean | violators.
        decide: what the switching rule judges: sample | quantile | mean.
        decide_samples: fresh initial states for ``decide="sample"`` (the paper: 1).
        quantile: the quantile of the batch's J for ``decide="quantile"``.
        revert_margin: when the validation statistic falls below ``rho - revert_margin``
            (a collapse), go back to the best feasible iterate and zero the moment buffers
            (None: never).
        restarts, restart_iters: multi-start: the first ``restarts * restart_iters``
            iterations train ``restarts`` differently seeded initialisations for
            ``restart_iters`` each; the rest continues the best of them (feasible on the
            validation set, then highest performance). ``restarts=1``: a single start.
        cbf_every_step: update the CBF parameters (lambda, betas) with the STL gradient in
            every iteration, whatever the branch (they only tighten the lower bound J of the
            robustness; the paper updates them in the STL branch only).
        keep_best: return the best validated feasible iterate (the decision statistic on the
            validation set >= rho, highest mean performance); False: the last iterate.
        val_every, val_samples: validation period (iterations) and size during training.
        hidden, activation, init_scale, time_scale: the controller (hidden None: the
            plugin's ``default_hidden``; init U[-init_scale, init_scale]; time input
            ``k * time_scale``, None: ``1 / horizon`` so it stays in [0, 1), the authors
            feed the raw step index, ``time_scale=1``).
        weights: weighted-average form (None: the spec's), per_operator_lambda.
        beta_init, lam_init: initial CBF parameters (lam_init None: U[-1, 1]).
        method: ``paper`` (Algorithm 2), ``lagrangian`` (eq. 9, fixed multiplier) or
            ``primal-dual`` (eq. 9 with the multiplier adapted by dual ascent on the margin).
        multiplier: the Lagrangian's fixed multiplier, or primal-dual's initial one (None:
            :data:`DEFAULT_MULTIPLIER` of the method).
        dual_lr, multiplier_max: primal-dual's dual step size and the multiplier's cap.
        seed: seeds initialisation and every draw.
        device: cpu | cuda | cuda:N.  compile: use torch.compile.  dtype: float32 | float64.
        validation_samples, validation_seed: the final validation.
    """

    rho: float = 0.3
    tau: float = 10.0
    iters: int = 40000
    batch: int = 60
    fresh_batch: bool = True
    lr: float = 0.05
    lr_stl: float | None = None
    betas: tuple[float, float] = (0.95, 0.95)
    betas_stl: tuple[float, float] | None = None
    eps: float = 1e-7
    bias_correction: bool = True
    reset_every: int = 1000
    grad_perf: str = "mean"
    grad_stl: str = "violators"
    decide: str = "quantile"
    decide_samples: int = 1
    quantile: float = 0.03
    keep_best: bool = True
    revert_margin: float | None = None
    restarts: int = 4
    restart_iters: int = 2500
    cbf_every_step: bool = True
    val_every: int = 100
    val_samples: int = 1000
    hidden: tuple[int, ...] | None = None
    activation: str = "tanh"
    init_scale: float = 1.0
    time_scale: float | None = None
    weights: str | None = None
    per_operator_lambda: bool = False
    beta_init: float = 1.0
    lam_init: float | None = None
    method: str = "primal-dual"
    multiplier: float | None = None
    dual_lr: float = 1.0
    multiplier_max: float = 1000.0
    seed: int = 0
    device: str = "cpu"
    compile: bool = True
    dtype: str = "float32"
    validation_samples: int = 10000
    validation_seed: int = FINAL_VALIDATION_SEED


#: ``--preset paper``: Algorithm 2 as printed, with the authors' settings (REFERENCE.md).
PAPER_PRESETS: dict[str, dict[str, Any]] = {
    "unicycle": dict(method="paper", tau=100.0, batch=60, lr=0.1, betas=(0.95, 0.95),
                     bias_correction=False, reset_every=1000, grad_perf="max", grad_stl="max",
                     decide="sample", decide_samples=1, keep_best=False, cbf_every_step=False,
                     init_scale=1.0, time_scale=1.0, restarts=1, iters=40000),
    "quadrotor": dict(method="paper", tau=5e4, batch=20, lr=0.01, betas=(0.99, 0.99),
                      betas_stl=(0.5, 0.5), bias_correction=False, reset_every=400,
                      grad_perf="max", grad_stl="max", decide="sample", decide_samples=1,
                      keep_best=False, cbf_every_step=False, time_scale=1.0, restarts=1,
                      iters=10000),
}
_PAPER_GENERIC = dict(PAPER_PRESETS["unicycle"])
PRESETS = ("default", "paper")
#: ``multiplier=None``: the (initial) multiplier per method.
DEFAULT_MULTIPLIER = {"paper": 0.0, "lagrangian": 1.0, "primal-dual": 10.0}


def initial_multiplier(o: TrainOptions) -> float:
    """The multiplier ``w`` at iteration 0 (the Lagrangian's fixed one)."""
    return DEFAULT_MULTIPLIER[o.method] if o.multiplier is None else float(o.multiplier)


def make_options(spec: Spec | None = None, preset: str | None = None, **overrides: Any
                 ) -> TrainOptions:
    """Options from a preset (``default`` or ``paper``, the latter per dynamics) plus overrides.

    Raises:
        UsageError: an unknown preset, option name or option value.
    """
    names = {f.name for f in fields(TrainOptions)}
    unknown = [k for k in overrides if k not in names]
    if unknown:
        raise UsageError(f'Unknown training option "{unknown[0]}".'
                         f"{did_you_mean(unknown[0], names)} Options: {', '.join(sorted(names))}.")
    base: dict[str, Any] = {}
    if preset not in (None, "default"):
        if preset != "paper":
            raise UsageError(f'Unknown preset "{preset}".{did_you_mean(preset, PRESETS)} '
                             f"Choose one of: {', '.join(PRESETS)}.")
        dyn = spec.dynamics if spec is not None else None
        base = dict(PAPER_PRESETS.get(dyn or "", _PAPER_GENERIC))
    opts = TrainOptions(**{**base, **{k: v for k, v in overrides.items() if v is not None}})
    check_options(opts)
    return opts


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise UsageError(f'Invalid {name} "{value}".{did_you_mean(str(value), allowed)} '
                         f"Must be one of: {', '.join(allowed)}.")


def check_options(o: TrainOptions) -> None:
    """:class:`UsageError` naming the first bad option value."""
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise UsageError(msg)

    _choice("method", o.method, METHODS)
    _choice("grad_perf", o.grad_perf, GRADS)
    _choice("grad_stl", o.grad_stl, GRADS)
    _choice("decide", o.decide, DECIDE)
    _choice("dtype", o.dtype, ("float32", "float64"))
    need(math.isfinite(o.rho), f"--rho must be a finite number, got {o.rho}.")
    need(math.isfinite(o.tau) and o.tau >= 1, f"--tau must be >= 1 (the slow step is the "
         f"performance step divided by tau), got {o.tau}.")
    need(o.iters >= 0, f"--iters must be >= 0, got {o.iters}.")
    need(o.batch >= 1, f"--batch must be >= 1, got {o.batch}.")
    for name in ("lr", "lr_stl"):
        v = getattr(o, name)
        need(v is None or (math.isfinite(v) and v > 0), f"--{name.replace('_', '-')} must be a "
             f"positive number, got {v}.")
    for name in ("betas", "betas_stl"):
        v = getattr(o, name)
        need(v is None or (len(v) == 2 and all(0 <= b < 1 for b in v)),
             f"--{name.replace('_', '-')} must be two decay rates in [0, 1), got {v}.")
    need(o.eps > 0, f"--eps must be positive, got {o.eps}.")
    need(o.reset_every >= 0, f"--reset-every must be >= 0 (0: never), got {o.reset_every}.")
    need(0 < o.quantile < 1, f"--quantile must be in (0, 1), got {o.quantile}.")
    need(o.decide_samples >= 1, f"--decide-samples must be >= 1, got {o.decide_samples}.")
    need(o.revert_margin is None or (math.isfinite(o.revert_margin) and o.revert_margin >= 0),
         f"--revert-margin must be a non-negative number, got {o.revert_margin}.")
    need(o.restarts >= 1 and o.restart_iters >= 1, "--restarts and --restart-iters must be "
         ">= 1 (--restarts 1: a single start).")
    need(o.val_every >= 1 and o.val_samples >= 1, "--val-every and --val-samples must be >= 1.")
    need(o.validation_samples >= 0, "--validation-samples must be >= 0.")
    need(o.init_scale > 0, f"--init-scale must be positive, got {o.init_scale}.")
    need(o.time_scale is None or (math.isfinite(o.time_scale) and o.time_scale > 0),
         f"--time-scale must be positive, got {o.time_scale}.")
    need(isinstance(o.seed, int) and o.seed >= 0, f"--seed must be a non-negative integer, "
         f"got {o.seed!r}.")
    need(o.multiplier is None or (math.isfinite(o.multiplier) and o.multiplier >= 0),
         f"--multiplier must be a non-negative number, got {o.multiplier}.")
    need(math.isfinite(o.dual_lr) and o.dual_lr >= 0,
         f"--dual-lr must be a non-negative number, got {o.dual_lr}.")
    need(math.isfinite(o.multiplier_max) and o.multiplier_max >= initial_multiplier(o),
         f"--multiplier-max must be a number >= the initial multiplier "
         f"{initial_multiplier(o)}, got {o.multiplier_max}.")
    if o.hidden is not None:
        need(len(o.hidden) >= 1 and all(int(h) == h and h >= 1 for h in o.hidden),
             f"--hidden must be positive layer sizes such as 5 or 16,16, got {o.hidden}.")


# --------------------------------------------------------------------------- flat params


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
        base_dir = Path(spec.filename).parent if spec.filename else None
        self.spec, self.opts = spec, opts
        self.device = resolve_device(opts.device)
        self.dtype = torch.float64 if opts.dtype == "float64" else torch.float32
        self.dynamics = make_dynamics(spec.dynamics, base_dir)
        hidden = opts.hidden or tuple(getattr(self.dynamics, "default_hidden", (16,)))
        gen = torch.Generator().manual_seed(opts.seed)
        self.controller = Controller(self.dynamics.n_states, self.dynamics.n_controls, hidden,
                                     opts.activation, time_scale=(
                                         opts.time_scale if opts.time_scale is not None
                                         else 1.0 / max(spec.horizon, 1)),
                                     generator=gen, init_scale=opts.init_scale,
                                     dtype=self.dtype).to(self.device)
        self.cbf_config = {"weights": opts.weights or spec.weights,
                           "per_operator_lambda": opts.per_operator_lambda}
        self.cbf = SmoothCBF(spec, lam_init=opts.lam_init, beta_init=opts.beta_init,
                             generator=gen, **self.cbf_config).to(self.device, self.dtype)
        self.perf_fn = performance(spec)
        self.rob_fn = exact_robustness(spec)
        self.theta_layout = FlatLayout.of(dict(self.controller.named_parameters()))
        self.phi_layout = FlatLayout.of(dict(self.cbf.named_parameters()))
        self.gen = torch.Generator().manual_seed(opts.seed + 1)
        self._init_ctrl = {k: v.detach().clone() for k, v in self.controller.named_parameters()}
        self._init_cbf = {k: v.detach().clone() for k, v in self.cbf.named_parameters()}

    def initial_flat(self, start: int) -> tuple[Tensor, Tensor]:
        """Flat initial ``(theta, phi)`` of multi-start candidate ``start`` (0: the modules'
        own initialisation from ``seed``)."""
        if start == 0:
            return (self.theta_layout.flatten(dict(self._init_ctrl)),
                    self.phi_layout.flatten(dict(self._init_cbf)))
        o = self.opts
        gen = torch.Generator().manual_seed(o.seed + 1_000_003 * start)
        ctrl = Controller.from_config(self.controller.config(), dtype=self.dtype)
        ctrl.reset_parameters(gen, o.init_scale)
        cbf = SmoothCBF(self.spec, lam_init=o.lam_init, beta_init=o.beta_init, generator=gen,
                        **self.cbf_config)
        return (self.theta_layout.flatten(dict(ctrl.named_parameters())).to(self.device),
                self.phi_layout.flatten(dict(cbf.named_parameters())).to(self.device,
                                                                         self.dtype))

    # per-sample forward: flat [M, P], [M, Q] -> perf [M], J [M], traj
    def evaluate(self, theta: Tensor, phi: Tensor, x0: Tensor, p: Mapping[str, Tensor]
                 ) -> tuple[Tensor, Tensor, Tensor]:
        traj = rollout(self.dynamics, self.controller, x0, p, self.spec.horizon,
                       controller_params=self.theta_layout.views(theta))
        return self.perf_fn(traj), self.cbf(traj, params=self.phi_layout.views(phi)), traj

    def draw(self, n: int) -> tuple[Tensor, dict[str, Tensor]]:
        return sample_batch(self.spec, self.dynamics, n, self.gen, dtype=self.dtype,
                            device=self.device)

    def load_flat(self, theta: Tensor, phi: Tensor) -> None:
        """Copy flat vectors into the controller and CBF modules."""
        with torch.no_grad():
            for name, v in self.theta_layout.views(theta).items():
                self.controller.get_parameter(name).copy_(v)
            for name, v in self.phi_layout.views(phi).items():
                self.cbf.get_parameter(name).copy_(v)


# --------------------------------------------------------------------------- one iteration


def _reduce(G: Tensor, how: str, mask: Tensor) -> Tensor:
    """Per-sample gradients ``[N, D]`` -> ``[D]`` (max-norm sample, mean, or masked mean)."""
    if how == "max":
        return G[G.norm(dim=1).argmax()]
    if how == "mean":
        return G.mean(0)
    w = mask.to(G.dtype)
    return (G * w[:, None]).sum(0) / w.sum().clamp_min(1.0)


def _statistic(j: Tensor, how: str, q: float) -> Tensor:
    if how == "mean":
        return j.mean()
    if how == "quantile":
        return torch.quantile(j, q)
    return j.min()  # decide="sample": J of the fresh decision state(s); the worst of them


def switching_rule(j_now: Tensor, j_after_perf: Tensor, rho: float) -> Tensor:
    """The paper's Algorithm 2, lines 10-17, as a branch index (0-dim long tensor).

    ``j_now``: the decision statistic of J at the current parameters; ``j_after_perf``: the
    same after the candidate performance update. Below the margin (``j_now <= rho``): 0
    (take the performance update) if it does not lower the statistic, else 1 (the STL
    update); above the margin: 2 (the performance update slowed by tau).
    """
    return torch.where(j_now <= rho, torch.where(j_after_perf >= j_now, 0, 1), 2)


def make_step(prob: Problem) -> Callable[..., tuple]:
    """The iteration function (pure: tensors in, tensors out; compilable)."""
    o = prob.opts
    P, Q = prob.theta_layout.size, prob.phi_layout.size
    b1, b2 = o.betas
    s1, s2 = o.betas_stl or o.betas
    lr, lr_stl, tau, rho, eps = o.lr, o.lr_stl or o.lr, o.tau, o.rho, o.eps

    def adam(m, v, d, beta1, beta2, t):
        m = beta1 * m + (1 - beta1) * d
        v = beta2 * v + (1 - beta2) * d * d
        if o.bias_correction:
            step = (m / (1 - beta1 ** t)) / torch.sqrt(v / (1 - beta2 ** t) + eps)
        else:
            step = m / torch.sqrt(v + eps)
        return m, v, step

    def per_sample(theta, phi, x0, p):
        n = x0.shape[0]
        TH = theta.detach().unsqueeze(0).expand(2 * n, P).clone().requires_grad_(True)
        PH = phi.detach().unsqueeze(0).expand(2 * n, Q).clone().requires_grad_(True)
        x2 = torch.cat([x0, x0])
        p2 = {k: torch.cat([v, v]) for k, v in p.items()}
        with torch.enable_grad():
            perf, J, _ = prob.evaluate(TH, PH, x2, p2)
            gt, gp = torch.autograd.grad(perf[:n].sum() + J[n:].sum(), (TH, PH))
        G1 = gt[:n]
        G2 = torch.cat([gt[n:], gp[n:]], 1)
        return G1, G2, perf[:n].detach(), J[n:].detach()

    def J_at(theta, phi, x0, p):
        n = x0.shape[0]
        return prob.evaluate(theta.unsqueeze(0).expand(n, P), phi.unsqueeze(0).expand(n, Q),
                             x0, p)[1]

    def step(theta, phi, m1, v1, m2, v2, w, t, x0, p, xd, pd):
        G1, G2, perf, J = per_sample(theta, phi, x0, p)
        ok = torch.isfinite(G1).all() & torch.isfinite(G2).all() & torch.isfinite(perf).all() \
            & torch.isfinite(J).all()
        viol = J < rho
        if o.method != "lagrangian":
            if o.decide == "sample":
                x_dec, p_dec, j0 = xd, pd, J_at(theta, phi, xd, pd)
            else:
                x_dec, p_dec, j0 = x0, p, J
            s0 = _statistic(j0, o.decide, o.quantile)
        if o.method != "paper":
            d = torch.cat([G1.mean(0), G1.new_zeros(Q)]) + w * G2.mean(0)
            m2, v2, st = adam(m2, v2, d, b1, b2, t)
            new_theta, new_phi = theta + lr * st[:P], phi + lr * st[P:]
            branch = torch.zeros((), dtype=torch.long)
            if o.method == "primal-dual":
                w = (w + o.dual_lr * (rho - s0)).clamp(0.0, o.multiplier_max)
        else:
            d1 = _reduce(G1, o.grad_perf, viol)
            d2 = _reduce(G2, o.grad_stl, viol)
            m1, v1, st1 = adam(m1, v1, d1, b1, b2, t)
            m2, v2, st2 = adam(m2, v2, d2, s1, s2, t)
            th_perf = theta + lr * st1
            th_slow = theta + (lr / tau) * st1
            th_stl, ph_stl = theta + lr_stl * st2[:P], phi + lr_stl * st2[P:]
            s_perf = _statistic(J_at(th_perf, phi, x_dec, p_dec), o.decide, o.quantile)
            branch = switching_rule(s0, s_perf, rho)
            new_theta = torch.where(branch == 0, th_perf, torch.where(branch == 1, th_stl,
                                                                       th_slow))
            new_phi = ph_stl if o.cbf_every_step else torch.where(branch == 1, ph_stl, phi)
        ok = ok & torch.isfinite(new_theta).all() & torch.isfinite(new_phi).all()
        return (new_theta, new_phi, m1, v1, m2, v2, w, branch, ok, perf.mean(), J.mean(),
                viol.to(J.dtype).mean())

    return step


_STEP_CACHE: dict[tuple, Callable] = {}
#: Why torch.compile fell back to eager in this process (newest last), for diagnostics.
_COMPILE_FAILURES: list[str] = []


def compiled_step(prob: Problem) -> tuple[Callable, bool]:
    """``torch.compile`` of :func:`make_step`, cached per spec text and options (the
    compiler's own on-disk cache makes a new process fast too); eager on failure."""
    o = prob.opts
    key = (prob.spec.source, replace(o, seed=0, iters=0, validation_samples=0,
                                     validation_seed=0, val_every=1, keep_best=False))
    eager = make_step(prob)
    if not o.compile:
        return eager, False
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = torch.compile(eager, dynamic=False)
    comp = _STEP_CACHE[key]
    state = {"failed": False}

    def status() -> str:
        return f"failed, eager: {_COMPILE_FAILURES[-1]}" if state["failed"] else "compiled"

    def run(*args):
        if not state["failed"]:
            try:
                return comp(*args)
            except Exception as exc:  # noqa: BLE001 - any compiler failure: eager from now on
                state["failed"] = True
                _COMPILE_FAILURES.append(f"{type(exc).__name__}: {str(exc)[:300]}")
        return eager(*args)

    run.status = status  # type: ignore[attr-defined]
    return run, True


# --------------------------------------------------------------------------- validation


def validate(prob: Problem, theta: Tensor, phi: Tensor, n: int, seed: int,
             chunk: int = 2**15) -> dict[str, float]:
    """The columns of the paper's Table I on ``n`` seeded scenarios: E[performance]
    (the spec's reward window), E[J], E[robustness], satisfied fraction, plus low quantiles."""
    perfs, js, robs = [], [], []
    with torch.no_grad():
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x0, p = sample_scenarios(prob.spec, prob.dynamics, a, b, seed=seed,
                                     dtype=prob.dtype, device=prob.device)
            m = b - a
            perf, J, traj = prob.evaluate(theta.expand(m, -1), phi.expand(m, -1), x0, p)
            perfs.append(perf)
            js.append(J)
            robs.append(prob.rob_fn(traj))
    if not perfs:
        return {}
    perf, J, rob = torch.cat(perfs).double(), torch.cat(js).double(), torch.cat(robs).double()
    q = prob.opts.quantile
    return {"samples": n, "seed": seed, "E_performance": perf.mean().item(),
            "E_J": J.mean().item(), "E_robustness": rob.mean().item(),
            "satisfied": (rob > 0).double().mean().item(),
            f"J_q{q:g}": torch.quantile(J, q).item(),
            "robustness_q0.05": torch.quantile(rob, 0.05).item(),
            "robustness_min": rob.min().item()}


def _feasible_stat(prob: Problem, J: Tensor) -> float:
    o = prob.opts
    if o.decide == "quantile":
        return torch.quantile(J.double(), o.quantile).item()
    return J.double().mean().item()


# --------------------------------------------------------------------------- results


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        controller, cbf: the trained modules (the returned iterate).
        metrics: the final validation (Table I columns) plus runtime and iterations.
        options: the options used (plain data).
        iterations: iterations run in total (resumed runs included).
        best_iteration: the iterate returned (the last one unless ``keep_best``).
        branches: how often each branch was taken (perf / stl / slow).
        runtime_s: wall time of the training loop (this process).
        interrupted: stopped early by Ctrl-C (the model was still written).
        out: the model file written (or None).
    """

    controller: Controller
    cbf: SmoothCBF
    metrics: dict
    options: dict
    iterations: int
    best_iteration: int
    branches: dict
    runtime_s: float
    interrupted: bool = False
    out: Path | None = None
    history: list = field(default_factory=list)


def _plain_options(o: TrainOptions) -> dict:
    d = asdict(o)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


class _Log:
    """JSONL training log (``.jsonl``) or CSV (``.csv``), one row per logged iteration."""

    def __init__(self, path: Path | None, header: dict, append: bool):
        self.path, self.fh, self.csv_cols = path, None, None
        if path is None:
            return
        check_output_path(path, (".jsonl", ".csv"), "a training log")
        self.csv = path.suffix.lower() == ".csv"
        exists = append and path.exists()
        try:
            self.fh = path.open("a" if exists else "w", encoding="utf-8")
        except OSError as exc:
            raise write_error(path, "a training log", exc) from None
        if not exists and not self.csv:
            self.write_raw({"type": "header", **header})

    def write_raw(self, rec: dict) -> None:
        self.fh.write(json.dumps(rec) + "\n")
        self.fh.flush()

    def write(self, rec: dict) -> None:
        if self.fh is None:
            return
        if not self.csv:
            self.write_raw({"type": "iter", **rec})
            return
        flat = {k: v for k, v in rec.items() if not isinstance(v, dict | list)}
        for k, v in rec.get("params", {}).items():
            vals = v if isinstance(v, list) else [v]
            for i, x in enumerate(vals):
                flat[f"{k}[{i}]" if isinstance(v, list) else k] = x
        for k, v in rec.get("branches", {}).items():
            flat[f"branch_{k}"] = v
        if self.csv_cols is None:
            self.csv_cols = list(flat)
            if self.fh.tell() == 0:
                self.fh.write(",".join(self.csv_cols) + "\n")
        self.fh.write(",".join("" if flat.get(c) is None else str(flat.get(c))
                               for c in self.csv_cols) + "\n")
        self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


# --------------------------------------------------------------------------- train


def train(spec: Spec, *, preset: str | None = None, out: str | Path | None = None,
          log: str | Path | None = None, log_every: int = 100, checkpoint: str | Path | None = None,
          checkpoint_every: int = 0, resume: str | Path | None = None,
          progress: Callable[[dict], None] | None = None, progress_every: int = 100,
          **options: Any) -> TrainResult:
    """Train a controller (and its CBF parameters) for ``spec``.

    Args:
        spec: a checked control spec (dynamics and reward declared).
        preset: ``default`` or ``paper`` (Algorithm 2 as printed with the authors' settings
            for the unicycle / quadrotor); explicit ``options`` override it.
        out: model file to write at the end (also on Ctrl-C; the last good model on NaN).
        log: training log, ``.jsonl`` (header + one record per logged iteration) or ``.csv``.
        log_every: iterations between log records.
        checkpoint, checkpoint_every: write a resumable checkpoint (a model file with the
            optimiser and RNG state) to ``checkpoint`` every so many iterations (0: never).
        resume: continue from a checkpoint; the result is the same as an uninterrupted run.
        progress: called with a dict of live metrics every ``progress_every`` iterations.
        **options: fields of :class:`TrainOptions`.

    Returns:
        A :class:`TrainResult` (final validation on ``validation_samples`` fresh samples).

    Raises:
        UsageError: bad options or paths. TrainingError: NaN/inf (last good model kept).
    """
    for name, v in (("log_every", log_every), ("progress_every", progress_every)):
        if not isinstance(v, int) or v < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be a positive integer, got {v!r}.")
    if not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise UsageError(f"--checkpoint-every must be >= 0 (0: never), got {checkpoint_every!r}.")
    if checkpoint_every and checkpoint is None:
        raise UsageError("--checkpoint-every needs a checkpoint path (checkpoint=...).")
    state = None
    if resume is not None:
        state, saved = _load_checkpoint(resume, spec)
        options = {**saved, **{k: v for k, v in options.items() if k == "iters"}}
        preset = None
    opts = make_options(spec, preset, **options)
    if opts.method == "lagrangian" and opts.keep_best is True and "keep_best" not in options:
        opts = replace(opts, keep_best=False)
    # Every output path is checked before any work, so a typo never costs a training run.
    for p, suffixes, what in ((out, None, "a model file"),
                              (checkpoint, None, "a checkpoint"),
                              (log, (".jsonl", ".csv"), "a training log")):
        if p is not None:
            check_output_path(p, suffixes, what)
    prob = Problem(spec, opts)
    return _Trainer(prob, state).run(out=Path(out) if out else None,
                                     log=Path(log) if log else None, log_every=log_every,
                                     checkpoint=Path(checkpoint) if checkpoint else None,
                                     checkpoint_every=checkpoint_every, progress=progress,
                                     progress_every=progress_every)


class _Trainer:
    def __init__(self, prob: Problem, state: dict | None):
        self.prob = prob
        o = prob.opts
        dev, dt = prob.device, prob.dtype
        zeros = dict(device=dev, dtype=dt)
        P, Q = prob.theta_layout.size, prob.phi_layout.size
        self.theta = prob.theta_layout.flatten(dict(prob.controller.named_parameters()))
        self.phi = prob.phi_layout.flatten(dict(prob.cbf.named_parameters()))
        D2 = P + Q
        self.m1, self.v1 = torch.zeros(P, **zeros), torch.zeros(P, **zeros)
        self.m2, self.v2 = torch.zeros(D2, **zeros), torch.zeros(D2, **zeros)
        self.w = torch.tensor(initial_multiplier(o), **zeros)  # the multiplier (0-dim)
        self.t, self.it = 0, 0
        self.branches = dict.fromkeys(BRANCHES, 0)
        self.best: tuple | None = None  # (perf, iteration, theta, phi)
        self.cand: dict | None = None  # best multi-start candidate so far (score + state)
        self.reverts = 0
        self.runtime_before = 0.0
        self.history: list[dict] = []
        self.fixed: tuple | None = None
        if not o.fresh_batch:
            self.fixed = prob.draw(o.batch)
        if state is not None:
            self._restore(state)
        self.val = sample_scenarios(prob.spec, prob.dynamics, 0, o.val_samples,
                                    seed=o.seed + _VAL_SEED_OFFSET, dtype=dt, device=dev)

    # ----------------------------------------------------------------- state
    def snapshot(self) -> dict:
        s = {"theta": self.theta.cpu(), "phi": self.phi.cpu(), "m1": self.m1.cpu(),
             "v1": self.v1.cpu(), "m2": self.m2.cpu(), "v2": self.v2.cpu(), "w": self.w.cpu(),
             "t": self.t,
             "iteration": self.it, "branches": dict(self.branches),
             "rng": self.prob.gen.get_state(), "runtime_s": self.runtime_before,
             "reverts": self.reverts,
             "best": None}
        if self.best is not None:
            s["best"] = {"perf": self.best[0], "iteration": self.best[1],
                         "theta": self.best[2].cpu(), "phi": self.best[3].cpu()}
        if self.cand is not None:
            s["cand"] = {k: (v.cpu() if isinstance(v, Tensor) else v)
                         for k, v in self.cand.items()}
        if self.fixed is not None:
            s["fixed_x0"] = self.fixed[0].cpu()
            s["fixed_params"] = {k: v.cpu() for k, v in self.fixed[1].items()}
        return s

    def _restore(self, s: dict) -> None:
        dev = self.prob.device
        for k in ("theta", "phi", "m1", "v1", "m2", "v2", "w"):
            if k in s:  # "w": checkpoints of older versions have none (the initial one)
                setattr(self, k, s[k].to(dev))
        self.t, self.it = int(s["t"]), int(s["iteration"])
        self.branches = {k: int(v) for k, v in s["branches"].items()}
        self.prob.gen.set_state(s["rng"])
        self.runtime_before = float(s["runtime_s"])
        self.reverts = int(s.get("reverts", 0))
        b = s.get("best")
        if b is not None:
            self.best = (float(b["perf"]), int(b["iteration"]), b["theta"].to(dev),
                         b["phi"].to(dev))
        if s.get("cand") is not None:
            self.cand = {k: (v.to(dev) if isinstance(v, Tensor) else v)
                         for k, v in s["cand"].items()}
        if "fixed_x0" in s:
            self.fixed = (s["fixed_x0"].to(dev), {k: v.to(dev)
                                                  for k, v in s["fixed_params"].items()})

    def returned(self) -> tuple[Tensor, Tensor, int]:
        if self.prob.opts.keep_best and self.best is not None:
            return self.best[2], self.best[3], self.best[1]
        return self.theta, self.phi, self.it

    def save(self, path: Path, metrics: dict, with_state: bool) -> None:
        from stlsynth.modelfile import save_model

        prob = self.prob
        theta, phi, best_it = self.returned()
        prob.load_flat(theta, phi)
        extra = {"best_iteration": best_it, "iterations": self.it,
                 "branches": dict(self.branches)}
        if with_state:
            extra["train_state"] = self.snapshot()
        save_model(path, spec=prob.spec, controller=prob.controller, cbf=prob.cbf,
                   cbf_config=prob.cbf_config, options=_plain_options(prob.opts),
                   seed=prob.opts.seed, metrics=metrics, extra=extra)

    def _multistart(self) -> None:
        """At a candidate boundary: score the candidate that ends, start the next one, or
        (after the last) continue from the best."""
        o = self.prob.opts
        R, K = o.restart_iters, o.restarts
        if K <= 1 or self.it == 0 or self.it % R or self.it > K * R:
            return
        v = self._validate_small()
        feasible = v["val_stat"] >= o.rho
        score = [1.0 if feasible else 0.0,
                 v["val_performance"] if feasible else v["val_stat"]]
        if self.cand is None or score > self.cand["score"]:
            self.cand = {"score": score, "start": self.it // R - 1, "theta": self.theta.clone(),
                         "phi": self.phi.clone(), "m1": self.m1.clone(), "v1": self.v1.clone(),
                         "m2": self.m2.clone(), "v2": self.v2.clone(), "w": self.w.clone(),
                         "t": self.t}
        if self.it < K * R:
            self.theta, self.phi = self.prob.initial_flat(self.it // R)
            for buf in (self.m1, self.v1, self.m2, self.v2):
                buf.zero_()
            self.w.fill_(initial_multiplier(self.prob.opts))
            self.t = 0
        else:
            c = self.cand
            self.theta, self.phi = c["theta"].clone(), c["phi"].clone()
            self.m1, self.v1, self.m2, self.v2, self.w = (c[k].clone() for k in (
                "m1", "v1", "m2", "v2", "w"))
            self.t = int(c["t"])

    # ----------------------------------------------------------------- loop
    def _validate_small(self) -> dict:
        prob = self.prob
        x0, p = self.val
        n = x0.shape[0]
        with torch.no_grad():
            perf, J, traj = prob.evaluate(self.theta.expand(n, -1), self.phi.expand(n, -1),
                                          x0, p)
            rob = prob.rob_fn(traj)
        return {"val_performance": perf.double().mean().item(),
                "val_J": J.double().mean().item(), "val_stat": _feasible_stat(prob, J),
                "val_robustness": rob.double().mean().item(),
                "val_satisfied": (rob > 0).double().mean().item()}

    def _params_record(self) -> dict:
        views = self.prob.phi_layout.views(self.phi)
        return {k: v.tolist() for k, v in views.items()}

    def run(self, *, out, log, log_every, checkpoint, checkpoint_every, progress,
            progress_every) -> TrainResult:
        prob, o = self.prob, self.prob.opts
        step, _ = compiled_step(prob)
        header = {"spec": prob.spec.filename, "options": _plain_options(o),
                  "cbf_params": [dict(d, value=None) for d in prob.cbf.describe()],
                  "controller_params": self.prob.theta_layout.size}
        logger = _Log(log, header, append=self.it > 0)
        since = dict.fromkeys(BRANCHES, 0)
        t_start = time.perf_counter()
        interrupted = False
        last_val: dict = {}
        dec_n = o.decide_samples
        try:
            while self.it < o.iters:
                self._multistart()
                if o.reset_every and self.it % o.reset_every == 0:
                    for buf in (self.m1, self.v1, self.m2, self.v2):
                        buf.zero_()
                    self.t = 0
                x0, p = self.fixed if self.fixed is not None else prob.draw(o.batch)
                xd, pd = prob.draw(dec_n) if o.decide == "sample" else (x0[:1], _first(p))
                self.t += 1
                (theta, phi, m1, v1, m2, v2, w, branch, ok, perf_m, J_m, viol) = step(
                    self.theta, self.phi, self.m1, self.v1, self.m2, self.v2, self.w,
                    torch.tensor(float(self.t), dtype=prob.dtype), x0, p, xd, pd)
                if not bool(ok):
                    raise _NonFinite(self.it)
                self.theta, self.phi = theta, phi
                self.m1, self.v1, self.m2, self.v2, self.w = m1, v1, m2, v2, w
                self.it += 1
                b = BRANCHES[int(branch)] if o.method == "paper" else o.method
                self.branches[b] = self.branches.get(b, 0) + 1
                since[b] = since.get(b, 0) + 1
                due_val = self.it % o.val_every == 0 or self.it == o.iters
                due_log = self.it % log_every == 0 or self.it == o.iters
                due_prog = progress is not None and (self.it % progress_every == 0
                                                     or self.it == o.iters)
                if due_val or due_log or due_prog:
                    last_val = self._validate_small()
                    if not math.isfinite(last_val["val_J"]):
                        raise _NonFinite(self.it)
                    if (o.revert_margin is not None and self.best is not None
                            and last_val["val_stat"] < o.rho - o.revert_margin):
                        self.theta, self.phi = self.best[2].clone(), self.best[3].clone()
                        for buf in (self.m1, self.v1, self.m2, self.v2):
                            buf.zero_()
                        self.t = 0
                        self.reverts += 1
                    elif (o.keep_best and last_val["val_stat"] >= o.rho
                            and (self.best is None or last_val["val_performance"] > self.best[0])):
                        self.best = (last_val["val_performance"], self.it, self.theta.clone(),
                                     self.phi.clone())
                if due_log or due_prog:
                    eta = prob.phi_layout.views(self.phi)
                    lam = [v for k, v in eta.items() if k.startswith("lam")]
                    rec = {"iteration": self.it, "time_s": round(self.runtime_before +
                                                                 time.perf_counter() - t_start, 4),
                           "batch_performance": perf_m.item(), "batch_J": J_m.item(),
                           "batch_below_rho": viol.item(), "branch": b,
                           "multiplier": self.w.item(),
                           "branches": dict(since),
                           "eta": [float(x) ** 2 + 1 for x in torch.stack(lam).tolist()]
                           if lam else [], **last_val}
                    if due_log:
                        rec["params"] = self._params_record()
                        self.history.append(rec)
                        logger.write(rec)
                    if due_prog:
                        progress({**rec, "iters": o.iters, "iters_done": self.it})
                    since = dict.fromkeys(BRANCHES, 0)
                if checkpoint is not None and checkpoint_every and self.it % checkpoint_every == 0:
                    self.runtime_before += time.perf_counter() - t_start
                    t_start = time.perf_counter()
                    self.save(checkpoint, {}, with_state=True)
        except KeyboardInterrupt:
            interrupted = True
        except _NonFinite as exc:
            self.runtime_before += time.perf_counter() - t_start
            logger.close()
            where = ""
            if out is not None:
                self.save(out, {"stopped": "non-finite", "iteration": exc.iteration},
                          with_state=True)
                where = f' The last good model (iteration {self.returned()[2]}) was written ' \
                        f'to "{out}".'
            raise TrainingError(
                f"Training stopped at iteration {exc.iteration + 1}: a gradient, loss or "
                f"parameter became NaN or infinite.{where} Lower --lr / --lr-stl, use "
                "--dtype float64, or check the spec's barriers and reward for overflow "
                "(e.g. exp of a large number).") from None
        finally:
            logger.close()
        runtime = self.runtime_before + time.perf_counter() - t_start
        self.runtime_before = runtime
        theta, phi, best_it = self.returned()
        prob.load_flat(theta, phi)
        metrics = validate(prob, theta, phi, o.validation_samples, o.validation_seed)
        metrics.update({"runtime_s": runtime, "iterations": self.it, "best_iteration": best_it,
                        "interrupted": interrupted, "reverts": self.reverts,
                        "compile": step.status() if hasattr(step, "status") else "eager"})
        if out is not None:
            self.save(out, metrics, with_state=interrupted)
        return TrainResult(controller=prob.controller, cbf=prob.cbf, metrics=metrics,
                           options=_plain_options(o), iterations=self.it,
                           best_iteration=best_it, branches=dict(self.branches),
                           runtime_s=runtime, interrupted=interrupted, out=out,
                           history=self.history)


class _NonFinite(Exception):
    def __init__(self, iteration: int):
        super().__init__(iteration)
        self.iteration = iteration


def _first(p: Mapping[str, Tensor]) -> dict[str, Tensor]:
    return {k: v[:1] for k, v in p.items()}


def _load_checkpoint(path: str | Path, spec: Spec) -> tuple[dict, dict]:
    from stlsynth.errors import ModelFileError
    from stlsynth.modelfile import load_model

    model = load_model(path)
    state = (model.extra or {}).get("train_state")
    if state is None:
        raise ModelFileError(f'"{path}" is a model file without training state, so it cannot '
                             "be resumed. Give a checkpoint written with --checkpoint-every "
                             "(or one written on Ctrl-C).")
    if model.spec.source != spec.source:
        raise UsageError(f'Checkpoint "{path}" was trained on a different spec. Resume with '
                         "the same spec file, or start a new run.")
    saved = {k: (tuple(v) if isinstance(v, list) else v) for k, v in model.options.items()}
    return state, saved
