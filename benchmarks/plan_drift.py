"""Training from a plan's fit: the first steps of the multi-start candidate fitted to plan 1
(the mixed-integer planner's where it applies), with or without the small performance
term of the robustness-first phase and the step-size warm-up (docs/training.md,
"Training from a fit").

    PYTHONPATH=$PWD python benchmarks/plan_drift.py [--problem stepping_stones] [--seed 1]
        [--steps 100] [--every 10]

Prints, per variant, the validated statistic (the certified bound on the validation set,
which keep-best compares with rho) and the mean J every ``--every`` steps, starting at the
fit. Each variant draws the same batches.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from suite import ALL_PROBLEMS, parse_problems  # noqa: E402

#: (plan_first_perf_weight, plan_warmup)
VARIANTS = ((0.1, 0), (0.1, 50), (0.0, 0), (0.0, 50))


#: (problem, seed) -> the plans found once (they do not depend on the variant's options).
_PLANS: dict = {}


def drift(problem: str, seed: int, steps: int, every: int, weight: float, warmup: int
          ) -> list[tuple[int, float, float]]:
    """``[(step, validated statistic, mean J)]`` of candidate 1 trained from its fit."""
    import torch

    from stlsynth.sampling import sample_scenarios
    from stlsynth.spec import load_spec
    from stlsynth.train import Problem, make_options
    from stlsynth.train.ascent import Clock, initial_iterate, tail_controls
    from stlsynth.train.certify import quick_validate
    from stlsynth.train.method import compiled_step
    from stlsynth.train.options import _VAL_SEED_OFFSET

    path, rho, _ = ALL_PROBLEMS[problem]
    spec = load_spec(path)
    opts = make_options(spec, rho=rho, seed=seed, plan_first_perf_weight=weight,
                        plan_warmup=warmup)
    prob = Problem(spec, opts)
    tr, clock = initial_iterate(prob), Clock()
    clock.set_budget(opts)
    val = sample_scenarios(spec, prob.dynamics, 0, opts.val_samples,
                           seed=opts.seed + _VAL_SEED_OFFSET, dtype=prob.dtype)
    prob._plans = _PLANS.get((problem, seed))
    _PLANS[(problem, seed)] = prob.plans()
    tr.theta, tr.phi = prob.initial_flat(1, plan=True)
    tr.planned, tr.lr_base, tr.t = True, opts.plan_lr_scale, 0
    step, _ = compiled_step(prob)
    out = []
    v = quick_validate(prob, val, tr.theta, tr.phi)
    out.append((0, v["val_stat"], v["val_J"]))
    for i in range(1, steps + 1):
        x0, p = prob.draw(opts.batch)
        tr.t += 1
        so = step(tr.theta, tr.phi, tr.m1, tr.v1, tr.m2, tr.v2, tr.w,
                  torch.tensor(float(tr.t), dtype=prob.dtype), x0, p, x0[:1],
                  {k: q[:1] for k, q in p.items()}, **tail_controls(opts, tr, clock))
        tr.theta, tr.phi, tr.m2, tr.v2, tr.w = so.theta, so.phi, so.m2, so.v2, so.w
        if not tr.perf_on and float(so.stat) >= rho:
            tr.perf_on = True
        if i % every == 0:
            v = quick_validate(prob, val, tr.theta, tr.phi)
            out.append((i, v["val_stat"], v["val_J"]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problem", default="stepping_stones")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--every", type=int, default=10)
    a = ap.parse_args(argv)
    if parse_problems(a.problem) is None:
        return 2
    rows = {f"performance weight {e:g}, warm-up {w}": drift(a.problem, a.seed, a.steps,
                                                             a.every, e, w)
            for e, w in VARIANTS}
    steps = [i for i, _, _ in next(iter(rows.values()))]
    print(f"{a.problem} seed {a.seed}, rho {ALL_PROBLEMS[a.problem][1]:g}: validated "
          "statistic / mean J of the candidate fitted to plan 1\n")
    print("| variant | " + " | ".join(f"step {i}" for i in steps) + " |")
    print("|---|" + "---|" * len(steps))
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(f"{s:.3f} / {j:.3f}" for _, s, j in r) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
