"""The default training against the previous default's step, in the same run (unicycle).

    python benchmarks/bench_train.py [--rho 0.3] [--seed 0] [--baseline-iters 300]
                                     [--compile-baseline] [--json out.json]

1. ``stlsynth.train.train(spec, rho=...)`` with default options (the ``tail`` method, eager,
   batch 1000): wall time of the whole call (set-up, multi-start, validation, the final
   validation and certification included), ms per iteration of the loop, and the first
   validated iteration at which the requirement P(robustness >= rho) >= beta held on the
   validation set (the statistic keep-best uses).
2. The previous default's step (``primal-dual`` on per-sample gradients: parameters expanded
   to ``[2N, P]``, batch 60, then averaged), rebuilt from the same pieces
   (:func:`stlsynth.train.method.per_sample_grads`, the same Adam), timed eagerly (and with
   ``torch.compile`` under ``--compile-baseline``, compile time reported apart).

Ratios are per iteration and per scenario-gradient (one scenario's gradient costs the
baseline 1/60 of its step, the default 1/1000 of its own). Run it on a core of its own
(e.g. ``taskset -c 1``; one thread); numbers are of this machine and this run only.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from stlsynth.spec import load_spec
from stlsynth.train import Problem, make_options, train
from stlsynth.train.ascent import initial_iterate
from stlsynth.train.method import adam, per_sample_grads, statistic


def previous_default_step(prob: Problem):
    """The step ``method="primal-dual"`` had before this version: per-sample gradients
    ``G1 [N, P]``, ``G2 [N, P+Q]`` from the expanded batch, averaged, one Adam step, the dual
    update on the batch's J quantile."""
    o = prob.opts
    P, Q = prob.theta_layout.size, prob.phi_layout.size

    def step(theta, phi, m2, v2, w, t, x0, p):
        G1, G2, perf, J = per_sample_grads(prob, theta, phi, x0, p)
        d = torch.cat([G1.mean(0), G1.new_zeros(Q)]) + w * G2.mean(0)
        m2, v2, st = adam(o, m2, v2, d, o.betas[0], o.betas[1], t)
        s0 = statistic(J, o.decide, o.quantile)
        w = (w + o.dual_lr * (o.rho - s0)).clamp(0.0, o.multiplier_max)
        return theta + o.lr * st[:P], phi + o.lr * st[P:], m2, v2, w

    return step


def time_baseline(spec, iters: int, compiled: bool) -> tuple[float, float]:
    """``(seconds per iteration, compile seconds)`` of the previous default step."""
    prob = Problem(spec, make_options(spec, method="primal-dual", batch=60, compile=False))
    tr = initial_iterate(prob)
    step = previous_default_step(prob)
    if compiled:
        step = torch.compile(step, dynamic=False)
    state = [tr.theta, tr.phi, tr.m2, tr.v2, tr.w]
    t0 = time.perf_counter()
    state = list(step(*state, torch.tensor(1.0), *prob.draw(60)))
    compile_s = time.perf_counter() - t0 if compiled else 0.0
    t0 = time.perf_counter()
    for i in range(iters):
        state = list(step(*state, torch.tensor(float(i + 2)), *prob.draw(60)))
    return (time.perf_counter() - t0) / iters, compile_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rho", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-iters", type=int, default=300)
    ap.add_argument("--compile-baseline", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    spec = load_spec("specs/unicycle.stl")
    reached: list[int] = []

    def progress(d: dict) -> None:
        if not reached and d["val_stat"] >= args.rho:
            reached.append(d["iteration"])

    t0 = time.perf_counter()
    r = train(spec, rho=args.rho, seed=args.seed, progress=progress)
    wall = time.perf_counter() - t0
    o = make_options(spec)
    ms_default = 1e3 * r.runtime_s / r.iterations
    base, base_compile = time_baseline(spec, args.baseline_iters, False)
    rows = {"default_wall_s": wall, "default_loop_s": r.runtime_s,
            "default_iterations": r.iterations, "default_batch": o.batch,
            "default_ms_per_iter": ms_default,
            "iterations_to_requirement": reached[0] if reached else None,
            "certified": r.metrics["certificate"]["holds"],
            "certificate": r.metrics["certificate"]["statement"],
            "E_performance": r.metrics["E_performance"],
            "E_robustness": r.metrics["E_robustness"],
            "baseline_ms_per_iter_eager": 1e3 * base}
    if args.compile_baseline:
        cbase, ccomp = time_baseline(spec, args.baseline_iters, True)
        rows.update(baseline_ms_per_iter_compiled=1e3 * cbase, baseline_compile_s=ccomp)
    print(f"unicycle rho {args.rho}, seed {args.seed}, torch {torch.__version__}, 1 thread")
    print(f"default train(): {wall:.1f} s wall ({r.iterations} iterations of batch {o.batch}, "
          f"{ms_default:.1f} ms/iteration), requirement first met on validation at iteration "
          f"{rows['iterations_to_requirement']}; {rows['certificate']}")
    print(f"previous default step (primal-dual, per-sample, batch 60), eager: {1e3 * base:.1f} "
          f"ms/iteration: the default's step costs {ms_default / (1e3 * base):.2f}x per "
          f"iteration and {(ms_default / o.batch) / (1e3 * base / 60):.3f}x per scenario")
    if args.compile_baseline:
        print(f"previous default step compiled: {rows['baseline_ms_per_iter_compiled']:.2f} "
              f"ms/iteration after a {rows['baseline_compile_s']:.0f} s compile")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
