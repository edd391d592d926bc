"""End to end ``stlsynth risk MODEL --n N`` against the library call it makes, in the same run.

    python benchmarks/bench_startup.py [--model models/unicycle_rho0.3.pt] [--n 1e6]
                                       [--workers 1,2] [--rounds 3]

For each worker count, three measurements, each in a fresh process, ``--rounds`` times
(keeping each one's best):

* ``cli``: the wall time of ``python -m stlsynth risk MODEL --n N --workers W --json``
  (interpreter start, imports, model load, the estimate, the report);
* ``estimate``: ``stlsynth.risk.estimate_risk(MODEL, n=N, workers=W)`` timed inside a
  process that has already imported it (the estimate's own time, the issue's baseline);
* ``imports``: ``python -c "import stlsynth.cli, torch"`` and, apart, ``scipy.stats`` and
  ``matplotlib.pyplot`` (what a command would pay if it imported them).

Prints each, the ratio ``cli / estimate`` (goal: under 2 with one worker) and the
speed-up of ``cli`` with W workers over one. Timings on a shared or busy machine are noisy:
rerun on an idle one before quoting a number.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_ESTIMATE = """
import json, sys, time
from stlsynth.risk import estimate_risk
t = time.perf_counter()
estimate_risk(sys.argv[1], n=sys.argv[2], workers=int(sys.argv[3]))
print(json.dumps({"estimate": time.perf_counter() - t}))
"""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _wall(cmd: list[str]) -> tuple[float, str]:
    t = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=ROOT)
    wall = time.perf_counter() - t
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr}")
    return wall, out.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="models/unicycle_rho0.3.pt")
    ap.add_argument("--n", default="1e6")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    py = sys.executable
    counts = [int(w) for w in args.workers.split(",")]
    best: dict[str, float] = {}

    def keep(key: str, value: float) -> None:
        best[key] = min(best.get(key, float("inf")), value)

    for _ in range(args.rounds):
        keep("imports cli+torch", _wall([py, "-c", "import stlsynth.cli, torch"])[0])
        keep("import scipy.stats", _wall([py, "-c", "import scipy.stats"])[0])
        keep("import matplotlib.pyplot", _wall([py, "-c", "import matplotlib.pyplot"])[0])
        keep("python alone", _wall([py, "-c", "pass"])[0])
        for w in counts:
            keep(f"cli w={w}", _wall([py, "-m", "stlsynth", "risk", args.model, "--n", args.n,
                                      "--workers", str(w), "--json"])[0])
            out = _wall([py, "-c", _ESTIMATE, args.model, args.n, str(w)])[1]
            keep(f"estimate w={w}", json.loads(out.strip().splitlines()[-1])["estimate"])
    for key, value in best.items():
        print(f"{key:28s} {value:7.2f} s")
    for w in counts:
        print(f"cli / estimate, w={w}:        {best[f'cli w={w}'] / best[f'estimate w={w}']:.2f}"
              f"  (goal < 2 for w=1)")
    for w in counts[1:]:
        print(f"cli speed-up w={w} over w={counts[0]}:  "
              f"{best[f'cli w={counts[0]}'] / best[f'cli w={w}']:.2f}")


if __name__ == "__main__":
    main()
