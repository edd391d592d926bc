"""``stlsynth sweep`` on 2 cores: one training alone against the 4 rho x 3 seeds sweep with
``--jobs 2`` (goal: about the time of 6 trainings), then the same sweep again (resume: no
training redone).

    python benchmarks/bench_sweep.py [--iters 300] [--risk-n 1e5] [--compile]

Each run trains the unicycle spec (compile off unless ``--compile``: every spawned process
would pay the compile again) and runs risk on ``--risk-n`` scenarios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--risk-n", default="1e5")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--compile", action="store_true")
    a = ap.parse_args()
    from stlsynth.sweep import run_sweep

    spec = ROOT / "specs" / "unicycle.stl"
    opts = {"iters": a.iters, "compile": a.compile}
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        run_sweep(spec, "0.3", "0", Path(tmp) / "one", train_options=opts, risk_n=a.risk_n,
                  jobs=1, plot=False)
        one = time.perf_counter() - t
        t = time.perf_counter()
        res = run_sweep(spec, "0.1,0.2,0.3,0.5", "0-2", Path(tmp) / "all", train_options=opts,
                        risk_n=a.risk_n, jobs=a.jobs)
        full = time.perf_counter() - t
        t = time.perf_counter()
        again = run_sweep(spec, "0.1,0.2,0.3,0.5", "0-2", Path(tmp) / "all",
                          train_options=opts, risk_n=a.risk_n, jobs=a.jobs)
        resume = time.perf_counter() - t
    print(f"one run (train {a.iters} iters + risk {float(a.risk_n):.0e}): {one:.1f} s")
    print(f"sweep 4 rho x 3 seeds, --jobs {a.jobs}: {full:.1f} s = {full / one:.1f} runs' time "
          f"(goal about {12 / a.jobs:.0f})")
    print(f"resume of the finished sweep: {resume:.1f} s, kept {len(again.kept)} of "
          f"{len(res.rows)} runs")


if __name__ == "__main__":
    main()
