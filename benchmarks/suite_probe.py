"""Which path the ``plan`` warm start takes on each suite run: train the first multi-start
candidate for its ``restart_iters`` iterations with the default options and report what
the candidate boundary sees on the validation set (feasible, satisfied fraction).

    PYTHONPATH=$PWD python benchmarks/suite_probe.py [--problems a,b] [--seeds 0,1,2]

One JSON line per run on stdout: ``problem``, ``seed``, ``feasible``, ``val_satisfied``,
``val_stat`` and ``plans`` (whether candidates 1.. begin from plans).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from suite import ALL_PROBLEMS, PROBLEMS  # noqa: E402


def probe(problem: str, seed: int) -> dict:
    """The first candidate's validation at its boundary, for one suite run."""
    from stlsynth.spec import load_spec
    from stlsynth.train import make_options, train

    path, rho, _ = ALL_PROBLEMS[problem]
    spec = load_spec(path)
    o = make_options(spec, None, rho=rho, seed=seed)
    seen: list[dict] = []  # the last progress record: the candidate's final validation
    train(spec, rho=rho, seed=seed, iters=o.restart_iters, validation_samples=1,
          certify_samples=0, early_stop=0, progress=seen.append,
          progress_every=o.restart_iters)
    v = seen[-1]
    feasible = v["val_stat"] >= rho
    return {"problem": problem, "seed": seed, "feasible": feasible,
            "val_satisfied": v["val_satisfied"], "val_stat": v["val_stat"],
            "plans": o.warm_start == "plan" and not feasible and v["val_satisfied"] < o.beta}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--seeds", default="0,1,2")
    a = ap.parse_args()
    torch.set_num_threads(1)
    for p in a.problems.split(","):
        for s in a.seeds.split(","):
            print(json.dumps(probe(p, int(s))), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
