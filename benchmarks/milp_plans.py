"""The mixed-integer planner against the gradient search, on every linear suite problem.

    python benchmarks/milp_plans.py [--problems a,b] [--seed 0] [--no-search]

For each suite problem whose dynamics are linear and predicates piecewise affine (the
others are listed as not applicable), one torch thread, default training options:

- the planner (:func:`stlsynth.train.plan.milp_plan`): wall time, its margin r* and the
  exact robustness of its plan rolled out from the initial set's centre through the real
  dynamics (an independent check of the encoding), and the plan's roughness (mean change
  of the bounded control per step, in half ranges: 0 constant, 2 bang-bang);
- the gradient search (:func:`stlsynth.train.plan.find_plans`, as training runs it; skip
  with ``--no-search``): wall time, its best plan's robustness and roughness;
- the planner as ``--plan-milp best`` asks it in training, floored at the margin from which
  its plan would beat the search's best (:func:`stlsynth.train.plan.milp_margin_floor`;
  needs the search): wall time, its margin r* ("none" where no plan reaches the floor) and
  whether its plan leads the candidates.
"""

from __future__ import annotations

import argparse
import time

import suite  # benchmarks/suite.py: the problems and their rho
import torch
from rich.console import Console
from rich.table import Table

from stlsynth.spec import load_spec
from stlsynth.train import Problem, make_options, milp
from stlsynth.train import fit as plan_fit
from stlsynth.train import plan as P


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default=",".join(suite.PROBLEMS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-search", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    table = Table(title=f"open-loop plans from the initial set's centre (seed {args.seed})")
    for col in ("problem", "rho", "milp s", "r*", "milp plan rob", "roughness",
                "search s", "search best rob", "roughness ", "floored s", "floored r*",
                "leads"):
        table.add_column(col, justify="right")
    results = {}
    orig = milp.plan

    def recorded(*a, **k):
        res = orig(*a, **k)
        results["last"] = res
        return res

    milp.plan = recorded
    for name in args.problems.split(","):
        path, rho, _ = suite.PROBLEMS[name]
        spec = load_spec(path)
        prob = Problem(spec, make_options(spec, None, rho=rho, seed=args.seed))
        results.clear()
        t = time.perf_counter()
        best = P.milp_plan(prob)
        t_milp = time.perf_counter() - t
        res = results.get("last")
        row = [name, f"{rho:g}"]
        if best is None or res is None:
            row += ["n/a", "-", "-", "-"]
        else:
            row += [f"{t_milp:.1f}", f"{res.r_best:.3f}", f"{best.rob:.3f}",
                    f"{plan_fit.roughness(prob.dynamics, best.raw):.3f}"]
        if args.no_search:
            row += ["-"] * 6
        else:
            t = time.perf_counter()
            plans = P.find_plans(prob, prob.opts.restarts - 1, population=None,
                                 iters=prob.opts.plan_iters)
            t_search = time.perf_counter() - t
            row += [f"{t_search:.1f}", f"{plans[0].rob:.3f}" if plans else "-",
                    f"{plan_fit.roughness(prob.dynamics, plans[0].raw):.3f}" if plans else "-"]
            results.clear()
            t = time.perf_counter()
            floored = P.milp_plan(prob, P.milp_margin_floor("best", plans))
            t_floor = time.perf_counter() - t
            res = results.get("last")
            leads = floored is not None and (not plans or floored.rob > plans[0].rob)
            row += [f"{t_floor:.1f}", f"{res.r_best:.3f}" if floored and res else "none",
                    "yes" if leads else "no"]
        table.add_row(*row)
        Console().print(f"{name}: done", style="dim")
    Console(width=200).print(table)


if __name__ == "__main__":
    main()
