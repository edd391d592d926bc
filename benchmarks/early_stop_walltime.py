"""What the default early stop does to a run's wall time and result: each problem trained
twice in this process, seed 0, ``threads=1``, default options, with the early stop (the
default) and without it (``early_stop=0``), measured back to back on the same host.

    python benchmarks/early_stop_walltime.py [--problems a,b,c] [--seed 0] [--out F.json]

Per problem: wall time and iterations each way, the first feasible iteration and its time,
the final validation's satisfied fraction and E[performance], and the certificate. A
problem name ending in ``:noreward`` trains the spec with its reward line removed (pure
satisfaction). Timings on a shared machine are noisy: compare only the two runs of a row.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(problem: str, seed: int, early: bool) -> dict:
    import re

    from suite import ALL_PROBLEMS

    from stlsynth.spec import load_spec, spec_from_text
    from stlsynth.train import train

    name, _, variant = problem.partition(":")
    path, rho, _ = ALL_PROBLEMS[name]
    spec = load_spec(path)
    if variant == "noreward":
        spec = spec_from_text(re.sub(r"(?m)^reward .*$", "", Path(path).read_text()),
                              str(path))
    opts = {"rho": rho, "seed": seed, "threads": 1, **({} if early else {"early_stop": 0})}
    t0 = time.perf_counter()
    r = train(spec, **opts)
    cert = r.metrics.get("certificate") or {}
    return {"wall_s": round(time.perf_counter() - t0, 1), "iterations": r.iterations,
            "best_iteration": r.best_iteration, "first_feasible": r.metrics["first_feasible"],
            "early_stop": r.metrics["early_stop"]["stopped_at"],
            "satisfied": r.metrics["satisfied"], "E_performance": r.metrics["E_performance"],
            "certified": cert.get("holds"), "bound": cert.get("bound")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default="di_reach_avoid,nonlinear_reach_avoid,di_dwell,"
                    "di_reach_avoid:noreward")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    rows = {}
    for p in a.problems.split(","):
        rows[p] = {"early_stop": run(p, a.seed, True), "off": run(p, a.seed, False)}
        on, off = rows[p]["early_stop"], rows[p]["off"]
        print(f"{p}: {on['wall_s']} s / {on['iterations']} it (stop) vs {off['wall_s']} s / "
              f"{off['iterations']} it (off); first feasible {on['first_feasible']}; "
              f"certified {on['certified']} / {off['certified']}; E_perf "
              f"{on['E_performance']:.4f} / {off['E_performance']:.4f}", flush=True)
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
