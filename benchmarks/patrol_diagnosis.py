"""Why the suite's H = 100 patrol fails: its plans, and what a good plan's fit needs.

    python benchmarks/patrol_diagnosis.py [--seed 0] [--search-steps 800] [--train both]

Two measurements on ``benchmarks/suite/patrol.stl`` (no training), one torch thread:

1. **A good plan's fit against the input scale.** A hand-made plan (acceleration
   ``0.3 cos(2 pi (k + 1/2) / 16)`` in x, none in y: a 16-step oscillation between A and
   B from rest) is cloned by :func:`~stlsynth.train.fit.imitate`, as a planned candidate
   would be, with the controller's input scale of the positions set to the uncapped
   spread of the 100-step exploration (``normalize_cap 0``), to the default (that spread
   capped at twice the spec's geometry), to other values, and with no normalisation.
   Each fit's closed loop is rolled out from 256 seeded scenarios.
2. **The search's plans.** :func:`~stlsynth.train.plan.find_plans` at the default options
   (``--search-steps``): each plan's exact robustness, and how rough its controls are
   (mean absolute change between steps of the bounded control, in units of its half
   range: 0 for a constant control, 2 for one that jumps between its bounds every step),
   against the hand-made plan's, then each plan's fit; the same for the mixed-integer
   planner's plan (:func:`~stlsynth.train.plan.milp_plan`).
3. With ``--train both`` (or ``plan``): a default training (about 16 minutes here) whose
   plan search is replaced by three hand-made oscillations (periods 16, 14 and 18 steps)
   and, with ``both``, whose input scale of x and y is the workspace's (2.5 and 0.5, the
   half ranges of the spec's boxes) instead of the exploration's: what training would do
   with a planner that delivered such plans; ``plan`` keeps the uncapped exploration
   scale (``normalize_cap 0``). Prints the validation over 1e4 fresh scenarios.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios
from stlsynth.spec import load_spec
from stlsynth.train import Problem, make_options
from stlsynth.train import fit as plan_fit
from stlsynth.train import plan as P

SPEC = Path(__file__).parent / "suite" / "patrol.stl"


def problem(seed: int, normalize: bool = True, cap: float | None = None) -> Problem:
    """The patrol training problem at the suite's defaults (rho 0.05); ``cap``: the
    ``normalize_cap`` option (None: its default)."""
    spec = load_spec(SPEC)
    extra = {} if cap is None else {"normalize_cap": cap}
    return Problem(spec, make_options(spec, None, rho=0.05, seed=seed, certify_samples=0,
                                      validation_samples=2000, normalize=normalize, **extra))


def sine_plan(prob: Problem, period: int = 16) -> P.Plan:
    """A hand-made oscillation of ``period`` steps from rest at A to B and back, raw
    controls ``[H, 2]``, with its exact robustness from the initial set's centre."""
    H = prob.spec.horizon
    k = torch.arange(H, dtype=prob.dtype)
    amp = 0.3 * (16 / period) ** 2  # the same stroke, x from 0.5 to about 4.4
    acc = torch.stack([amp * torch.cos(2 * math.pi * (k + 0.5) / period), torch.zeros(H)], 1)
    raw = torch.atanh(acc.clamp(-0.49, 0.49) / 0.5)  # the bound is 0.5 tanh(raw)
    return P.Plan(raw, float(centre_robustness(prob, raw)))


@contextlib.contextmanager
def given_plans(workspace_scale: bool):
    """Training's plan search replaced by :func:`sine_plan` at periods 16, 14 and 18 and,
    with ``workspace_scale``, the input scale of x and y set to 2.5 and 0.5."""
    from stlsynth.train import problem as PR

    norm, plans = PR.Problem._input_normalisation, PR.Problem.plans

    def scaled(self):
        shift, scale = norm(self)
        if workspace_scale:
            scale = scale.clone()
            scale[0], scale[1] = 2.5, 0.5
        return shift, scale

    def made(self):
        if self._plans is None:
            self._plans = [sine_plan(self, T) for T in (16, 14, 18)]
        return self._plans

    PR.Problem._input_normalisation, PR.Problem.plans = scaled, made
    try:
        yield
    finally:
        PR.Problem._input_normalisation, PR.Problem.plans = norm, plans


def centre_robustness(prob: Problem, raw: torch.Tensor) -> float:
    """Exact robustness of the open-loop rollout of ``raw [H, m]`` from the centre."""
    xc, pc = P.centre(prob, 1, prob.opts.seed + P.PLAN_SEED_OFFSET)
    traj = rollout(prob.dynamics, P.OpenLoop(prob.dynamics.n_states, raw.unsqueeze(0)),
                   xc, pc, prob.spec.horizon)
    return float(prob.rob_fn(traj))


def fit(prob: Problem, plan: P.Plan) -> tuple[float, float]:
    """Satisfied fraction and mean exact robustness of ``plan``'s fit in closed loop."""
    theta, _ = prob.initial_flat(1)
    flat = plan_fit.imitate(prob, theta, plan)
    x0, p = sample_scenarios(prob.spec, prob.dynamics, 0, 256, seed=3, dtype=prob.dtype,
                             device=prob.device)
    with torch.no_grad():
        traj = rollout(prob.dynamics, prob.controller, x0, p, prob.spec.horizon,
                       controller_params=prob.theta_layout.views(prob.plain(flat)))
        r = prob.rob_fn(traj).double()
    return float((r >= 0).double().mean()), float(r.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--search-steps", type=int, default=800)
    ap.add_argument("--train", choices=("both", "plan"), default=None,
                    help="also train from hand-made plans (with the workspace's input scale: "
                         "both)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    console = Console()

    table = Table(title="1. the hand-made plan's fit against the input scale of x, y")
    for col in ("input scale of x, y", "satisfied", "mean robustness", "s"):
        table.add_column(col, justify="right")
    base = problem(args.seed)
    plan = sine_plan(base)
    explored = problem(args.seed, cap=0).in_scale.clone()
    capped = base.in_scale
    rows = (("uncapped", None, 0.0), ("default", None, None), ("12", 12.0, 0.0),
            ("2", 2.0, 0.0), ("no normalisation", 0, None))
    for label, scale, cap in rows:
        prob = problem(args.seed, normalize=scale != 0, cap=cap)
        if scale:
            prob.in_scale = torch.cat([torch.full((2,), scale), explored[2:]])
        t = time.perf_counter()
        sat, mean = fit(prob, plan)
        shown = {"uncapped": f"uncapped ({explored[0]:.1f}, {explored[1]:.1f})",
                 "default": f"default ({capped[0]:.1f}, {capped[1]:.1f})"}.get(label, label)
        table.add_row(shown, f"{100 * sat:.1f}%", f"{mean:.3f}", f"{time.perf_counter() - t:.0f}")
    console.print(f"hand-made plan: robustness {plan.rob:.3f} from the centre, roughness "
                  f"{plan_fit.roughness(base.dynamics, plan.raw):.3f}")
    console.print(table)

    t = time.perf_counter()
    plans = P.find_plans(base, base.opts.restarts - 1, population=None,
                         iters=args.search_steps)
    table = Table(title=f"2. the search's plans ({args.search_steps} steps, "
                        f"{time.perf_counter() - t:.0f} s)")
    for col in ("plan", "robustness", "roughness", "fit satisfied", "fit mean robustness"):
        table.add_column(col, justify="right")
    t = time.perf_counter()
    best = P.milp_plan(base)
    named = [(str(i), pl) for i, pl in enumerate(plans)]
    if best is not None:
        named.append((f"milp ({time.perf_counter() - t:.0f} s)", best))
    for name, pl in named:
        sat, mean = fit(base, pl)
        table.add_row(name, f"{pl.rob:.3f}", f"{plan_fit.roughness(base.dynamics, pl.raw):.3f}",
                      f"{100 * sat:.1f}%", f"{mean:.3f}")
    console.print(table)

    if args.train:
        from stlsynth.train import train

        t = time.perf_counter()
        cap = {} if args.train == "both" else {"normalize_cap": 0.0}
        with given_plans(args.train == "both"):
            res = train(load_spec(SPEC), rho=0.05, seed=args.seed, **cap)
        m = res.metrics
        console.print(f"3. training from hand-made plans ({args.train}), seed {args.seed}: "
                      f"{100 * m['satisfied']:.2f}% of {m.get('n', 10_000):,} satisfied, "
                      f"E[perf] {m['E_performance']:.3f}, E[robustness] "
                      f"{m['E_robustness']:.3f}, first feasible at iteration "
                      f"{m['first_feasible_iteration']}, kept {res.best_iteration}, "
                      f"{time.perf_counter() - t:.0f} s", markup=False)


if __name__ == "__main__":
    main()
