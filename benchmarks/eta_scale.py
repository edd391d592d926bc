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


def log_arity(node) -> float:
    """A of an NNF node: an ``&`` of k operands adds log k, ``G[a,b]`` log(b - a + 1), an
    until (release) log(b + 1) (log 2) for its inner minimum (maximum's dual); ``|`` and
    ``F`` add nothing (their forms are not softmins)."""
    from stlsynth.spec import nnf

    if isinstance(node, nnf.Atom | nnf.Const):
        return 0.0
    if isinstance(node, nnf.And):
        return math.log(len(node.args)) + max(log_arity(c) for c in node.args)
    if isinstance(node, nnf.Or):
        return max(log_arity(c) for c in node.args)
    if isinstance(node, nnf.Always):
        return math.log(node.b - node.a + 1) + log_arity(node.arg)
    if isinstance(node, nnf.Eventually):
        return log_arity(node.arg)
    if isinstance(node, nnf.Until):
        return math.log(node.b + 1) + max(log_arity(node.left), log_arity(node.right))
    if isinstance(node, nnf.Release):
        return math.log(2) + max(log_arity(node.left), log_arity(node.right))
    raise nnf.unhandled(node, "log_arity")


def main(argv: list[str] | None = None) -> int:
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
        a, c = log_arity(prob.node), robustness_ceiling(prob)
        eta = a / c
        lam = math.sqrt(eta - 1) if eta > 1 else 0.0
        print(f"| {name} | {rho:g} | {a:.2f} | {c:.4g} | {eta:.1f} | {lam:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
