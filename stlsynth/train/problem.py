"""The training problem, built once: dynamics, controller, CBF, performance and exact
robustness over flat parameter vectors (:class:`FlatLayout`), and the seeded validation."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from stlsynth.controller import Controller
from stlsynth.dynamics.registry import make as make_dynamics
from stlsynth.errors import UsageError
from stlsynth.rollout import resolve_device, rollout
from stlsynth.sampling import sample_batch, sample_scenarios
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.reward import performance
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec.model import Spec
from stlsynth.train.options import TrainOptions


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


