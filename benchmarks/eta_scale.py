"""The scale rule of docs/training.md's first look ("Small margins"): for every suite,
paper and held-out problem, A (the largest sum of log(arity) of the softmins on a path
from the root to a predicate), the formula's robustness ceiling, A / ceiling (the initial
eta that puts the softmins' worst-case looseness at the ceiling) and the ``lam_init`` that
gives it (eta = lam^2 + 1).

    PYTHONPATH=$PWD python benchmarks/eta_scale.py [--problems a,b]

Then, per problem: ``suite.py --problems P --option lam_init=<lam_init> --runs DIR``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from suite import ALL_PROBLEMS, parse_problems  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    from stlsynth.semantics.smooth import scale_eta, softmin_depth
    from stlsynth.spec import load_spec, nnf
    from stlsynth.spec.ceiling import robustness_ceiling

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default=",".join(ALL_PROBLEMS))
    args = ap.parse_args(argv)
    names = parse_problems(args.problems)
    if names is None:
        return 2
    print("| problem | rho | A | ceiling | A / ceiling | lam_init |\n|---|---|---|---|---|---|")
    for name in names:
        path, rho, _ = ALL_PROBLEMS[name]
        prob = nnf.resolve(load_spec(path))
        a, c, eta = softmin_depth(prob.node), robustness_ceiling(prob), scale_eta(prob)
        lam = math.sqrt(eta - 1) if eta > 1 else 0.0
        print(f"| {name} | {rho:g} | {a:.2f} | {c:.4g} | {eta:.1f} | {lam:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
