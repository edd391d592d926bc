"""What a plateau early stop would have cost, replayed on the suite's training logs (no
training): for patience P and tolerance tol, a run stops at the first validation t after
the multi-start (t >= 800 + P) where the best feasible validation performance rose by
at most ``tol * (best - first feasible)`` over the last P iterations.

    python benchmarks/early_stop_replay.py RUNS_DIR [RUNS_DIR ...]

``RUNS_DIR``: ``suite.py --runs`` directories (their ``<run>.jsonl`` logs; a later
directory's log of the same run replaces an earlier one's). Per (P, tol): how many runs
would stop early, the share of iterations saved, and the share of the performance gain
made after the requirement was first met (first feasible -> final best, on the
validation set) that stopping would lose (mean and worst run). Runs with no feasible
validated iterate are left out (there is no performance to keep).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

MULTISTART_END = 800  # restarts x restart_iters of the default options


def replay(recs: list[dict], rho: float, patience: int, tol: float) -> tuple | None:
    """``(stop iteration, lost share of the gain)`` of one run's validation records, or
    None without a feasible one."""
    best, first, hist, stop = None, None, {}, None
    for r in recs:
        t = r["iteration"]
        if r["val_stat"] >= rho and (best is None or r["val_performance"] > best):
            best = r["val_performance"]
        if first is None and best is not None:
            first = best
        hist[t] = best
        back = hist.get(t - patience)
        if t >= MULTISTART_END + patience and best is not None and back is not None:
            if best - back <= tol * abs(best - first):
                stop = t
                break
    if best is None:
        return None
    final = max(r["val_performance"] for r in recs if r["val_stat"] >= rho)
    at = stop if stop is not None else recs[-1]["iteration"]
    gain = final - first
    return at, (final - hist[at]) / gain if gain > 0 else 0.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    a = ap.parse_args(argv)
    logs: dict[str, Path] = {}
    for d in a.runs:
        for f in sorted(d.glob("*.jsonl")):
            logs[f.name] = f
    runs = []
    for name, f in sorted(logs.items()):
        lines = f.read_text().splitlines()
        rho = json.loads(lines[0])["options"]["rho"]
        recs = [r for r in map(json.loads, lines[1:]) if r["iteration"] % 100 == 0]
        runs.append((name, rho, recs))
    for patience in (300, 500):
        for tol in (0.0, 0.01, 0.05):
            out = [(name, recs[-1]["iteration"], replay(recs, rho, patience, tol))
                   for name, rho, recs in runs]
            out = [(name, n, r) for name, n, r in out if r is not None]
            if not out:
                continue
            saved = sum(n - r[0] for _, n, r in out) / sum(n for _, n, _ in out)
            early = sum(r[0] < n for _, n, r in out)
            worst = max(out, key=lambda x: x[2][1])
            mean = sum(r[1] for _, _, r in out) / len(out)
            print(f"patience {patience}, tol {tol}: {early} of {len(out)} runs stop early, "
                  f"{saved:.0%} of iterations saved; performance gain lost: mean "
                  f"{mean:.1%}, worst {worst[2][1]:.0%} ({worst[0]}, stopped at {worst[2][0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
