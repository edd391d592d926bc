"""The far-flung rows of an unweighted sliding window (``G`` inside ``F``): the log-domain
scan (``sliding.scan_logsumexp``) against the direct ``[L, w]`` form it replaced there,
timed round-robin in the same run, with the largest value difference.

    python benchmarks/bench_scan.py [--problems pendulum_settle_300,pendulum_swingup]
                                    [--eta 1,10,30,100] [--reps 5] [--models DIR]
                                    [--json out.json]

Per problem (a name of ``benchmarks/suite.py``'s table), the default options' training
step (batch 1000, one backward pass) is timed at the first iterate, or with ``--models
DIR`` at ``DIR/<problem>__default__s0.pt``'s parameters (a suite run's model file, or any
``stlsynth train`` output so named: an untrained pendulum hangs still, a trained one swings
up, and only then do its logits spread), with its eta multiplied by each ``--eta`` factor
(training raises eta: seed 1 of pendulum_settle_300 had eta 36 at iteration 400, and its
iterations slowed from 0.15 s to 0.5 s as it rose; the rows whose logits then spread
beyond float64's budget of the blocked sums are the ones that change path). ``direct`` is the
same step with the scan swapped back for the direct form. Prints ms per step, the ratio,
which path the rows took, and the largest difference of the step's outputs. One thread;
numbers are of this machine and this run only.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import statistics
import sys
import time
from pathlib import Path

import suite  # benchmarks/suite.py: the problems and their rho
import torch
from bench_step import _load_trained, step_args

from stlsynth.semantics import sliding
from stlsynth.spec import load_spec
from stlsynth.train.method import make_step
from stlsynth.train.options import make_options
from stlsynth.train.problem import Problem


def _direct(z: torch.Tensor, w: int) -> torch.Tensor:
    """The direct form of every window's log-sum-exp, ``[R, L+w-1] -> [R, L]``."""
    return sliding.logsumexp(z.unfold(-1, w, 1), -1)


def _with_eta(prob: Problem, phi: torch.Tensor, factor: float
              ) -> tuple[torch.Tensor, list[float]]:
    """``phi`` with every ``lam`` slot set so that ``eta = lam^2 + 1`` is ``factor`` times
    its value, and the etas it then has."""
    phi, off, etas = phi.clone(), 0, []
    for slot in prob.cbf.slots:
        n = math.prod(slot.shape)
        if slot.kind == "lambda":
            eta = (phi[off:off + n] ** 2 + 1) * factor
            phi[off:off + n] = torch.sqrt(eta - 1)
            etas += eta.tolist()
        off += n
    return phi, etas


def bench(name: str, factors: list[float], reps: int, model: Path | None) -> list[dict]:
    path, rho, _ = suite.ALL_PROBLEMS[name]
    spec = load_spec(path)
    opts = make_options(spec, None, rho=rho)
    prob = Problem(spec, opts)
    theta, phi0 = _load_trained(prob, model) if model else prob.initial_flat(0)
    step = make_step(prob)
    x0, p = prob.draw(opts.batch)
    paths: collections.Counter = collections.Counter()
    real_groups, real_scan = sliding.row_groups, sliding.scan_logsumexp

    def counted(z, w, log_kernel_range, over=None):
        groups = real_groups(z, w, log_kernel_range, over)
        for dtype, rows in groups:
            paths[str(dtype).replace("torch.", "") if dtype else "far"] += (
                z.shape[0] if rows is None else rows.numel())
        return groups

    rows = []
    for factor in factors:
        phi, etas = _with_eta(prob, phi0, factor)
        args = step_args(theta, phi, x0, p)
        outs, times = {}, {"scan": [], "direct": []}
        sliding.row_groups = counted
        try:
            for form, fn in (("scan", real_scan), ("direct", _direct)):
                sliding.scan_logsumexp = fn
                outs[form] = step(*args)
            paths.clear()
            for _ in range(reps):
                for form, fn in (("scan", real_scan), ("direct", _direct)):
                    sliding.scan_logsumexp = fn
                    t0 = time.perf_counter()
                    step(*args)
                    times[form].append((time.perf_counter() - t0) * 1000)
        finally:
            sliding.row_groups, sliding.scan_logsumexp = real_groups, real_scan
        diff = max(float((a - b).abs().max()) for a, b in zip(outs["scan"][:6],
                                                               outs["direct"][:6], strict=True))
        scan_ms, direct_ms = statistics.median(times["scan"]), statistics.median(times["direct"])
        rows.append({"problem": name, "horizon": spec.horizon, "eta_factor": factor,
                     "iterate": str(model) if model else "first",
                     "eta": etas,
                     "paths": {k: v // (2 * reps) for k, v in paths.items()},
                     "ms_scan": scan_ms, "ms_direct": direct_ms,
                     "speedup": direct_ms / scan_ms, "max_abs_diff": diff})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default="pendulum_settle_300,pendulum_swingup")
    ap.add_argument("--eta", default="1,10,30,100", help="factors on the first iterate's eta")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--models", type=Path, help="time at DIR/<problem>__default__s0.pt's "
                    "parameters where it exists (else the first iterate)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    factors = [float(f) for f in a.eta.split(",")]
    out = []
    print("training step (batch 1000, 1 thread): scan vs direct form on the far rows")
    for name in a.problems.split(","):
        model = a.models / f"{name}__default__s0.pt" if a.models else None
        model = model if model is not None and model.exists() else None
        for r in bench(name, factors, a.reps, model):
            out.append(r)
            print(f"{name:>22} H={r['horizon']:<4} {'trained' if model else 'first':>7} "
                  f"eta {r['eta'][0]:<7.1f} rows {r['paths']}"
                  f"  scan {r['ms_scan']:7.1f} ms  direct {r['ms_direct']:7.1f} ms"
                  f"  {r['speedup']:.2f}x  max|diff| {r['max_abs_diff']:.1e}", flush=True)
    if a.json:
        a.json.write_text(json.dumps({"rows": out}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
