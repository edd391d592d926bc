"""What ``substeps 10`` costs and buys (issue 30): train a suite problem and its
``*_substeps`` variant with the same options in one process, one after the other, and
report per run the training time (and its ratio to the plain run's, measured in the same
session), the satisfied fraction and -VaR_0.99 of the robustness on fresh scenarios (judged
by each spec's own semantics, and the plain run's also with the substeps variant's), whether
the requirement is certified, and :mod:`between_check`'s count of trajectories whose densely
sampled path enters an avoided box.

    python benchmarks/substeps_cost.py [--problems di_reach_avoid] [--seed 0] [--iters N]
        [--n-eval 10000] [--runs DIR] [--json out.json]

Timings on a shared machine are noisy; rerun this script on a quiet one for final numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import between_check  # noqa: E402
from suite import EVAL_SEED, PROBLEMS, SUBSTEPS  # noqa: E402


def _scores(model_or_path, n: int, spec=None) -> dict:
    """Satisfied fraction and -VaR_0.99 of ``n`` fresh scenarios (``EVAL_SEED``); with
    ``spec``, the same trajectories judged by that spec (its substeps by straight lines)."""
    from stlsynth.semantics import satisfied
    from stlsynth.simulate import simulate

    sim = simulate(model_or_path, n=n, seed=EVAL_SEED)
    rob = sim.robustness.astype(np.float64)
    if spec is not None:
        import torch

        from stlsynth.semantics.exact import exact_robustness
        from stlsynth.semantics.substeps import refine_linear

        fine = refine_linear(torch.from_numpy(sim.trajectories).double(), spec.substeps)
        rob = exact_robustness(spec)(fine).numpy()
    return {"satisfied": float(satisfied(rob).mean()),
            "neg_var_0.99": float(np.quantile(rob, 0.01))}


def run(problem: str, seed: int, iters: int | None, n_eval: int, runs: Path) -> list[dict]:
    from stlsynth.spec import load_spec
    from stlsynth.train import train

    rows = []
    variant_spec = load_spec(SUBSTEPS[f"{problem}_substeps"][0])
    for name, (path, rho, _) in ((problem, PROBLEMS[problem]),
                                 (f"{problem}_substeps", SUBSTEPS[f"{problem}_substeps"])):
        spec = load_spec(path)
        opts = {"rho": rho, "seed": seed, "threads": 1}
        if iters is not None:
            opts["iters"] = iters
        out = runs / f"{name}__s{seed}.pt"
        result = train(spec, out=out, **opts)
        cert = result.metrics.get("certificate") or {}
        row = {"problem": name, "seed": seed, "rho": rho, "substeps": spec.substeps,
               "train_runtime_s": result.runtime_s, "iterations": result.iterations,
               "certified": cert.get("holds"), "certified_bound": cert.get("bound"),
               **_scores(out, n_eval)}
        if spec.substeps == 1:
            judged = _scores(out, n_eval, variant_spec)
            row["judged_with_substeps_10 (straight lines)"] = judged
        row["between_check"] = between_check.check(out, n_eval, 50, between_check_seed(seed))
        rows.append(row)
    rows[1]["time_ratio_to_plain"] = rows[1]["train_runtime_s"] / rows[0]["train_runtime_s"]
    return rows


def between_check_seed(seed: int) -> int:
    return 424_242 + seed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default="di_reach_avoid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--n-eval", type=int, default=10_000)
    ap.add_argument("--runs", type=Path, default=Path("runs_substeps"))
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    a.runs.mkdir(parents=True, exist_ok=True)
    rows = [r for p in a.problems.split(",") if p for r in run(p, a.seed, a.iters, a.n_eval,
                                                               a.runs)]
    for r in rows:
        bc = r["between_check"]
        print(f"{r['problem']} s{r['seed']}: {r['train_runtime_s']:.1f} s"
              + (f" ({r['time_ratio_to_plain']:.2f}x plain)" if "time_ratio_to_plain" in r else "")
              + f", {r['iterations']} iters, certified {r['certified']}, satisfied "
              f"{r['satisfied']:.2%}, -VaR_0.99 {r['neg_var_0.99']:.3f}; path enters avoided "
              f"boxes in {bc['entering_on_the_path']} of {bc['n']} "
              f"({bc['entering_only_between_steps']} only between steps)")
        if "judged_with_substeps_10 (straight lines)" in r:
            j = r["judged_with_substeps_10 (straight lines)"]
            print(f"    judged with substeps 10: satisfied {j['satisfied']:.2%}, -VaR_0.99 "
                  f"{j['neg_var_0.99']:.3f}")
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
