"""Two sets of suite runs side by side: an A/B of one default change on the same problems,
seeds and machine (``suite.py --runs A`` with ``--option KEY=VALUE``, and ``--runs B``).

    python benchmarks/suite_ab.py RUNS_A RUNS_B [--label-a old] [--label-b new]
        [--problems a,b] [--seeds 0,1,2] [--md out.md] [--json out.json]

Per (problem, seed) found in both: satisfied fraction, -VaR_0.99, E[performance], the run's
own certificate (read from its model file) and wall time, A / B. Then the counts: runs at
>= 99% satisfied, runs certified, and, over the runs certified in both, on how many B has
the higher E[performance] and the higher -VaR_0.99 (the suite's problems have different
scales, so no cross-problem means).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from suite import ALL_PROBLEMS, parse_problems, run_name  # noqa: E402


def _record(runs: Path, problem: str, seed: int) -> dict | None:
    """A run's scores plus ``certified`` (its model's certificate), or None if absent."""
    from stlsynth.modelfile import load_model

    file = runs / f"{run_name(problem, 'default', seed)}.json"
    if not file.is_file():
        return None
    r = json.loads(file.read_text())
    model = Path(r["model"])
    model = model if model.is_file() else runs / model.name
    r["certified"] = bool(load_model(model).metrics.get("certificate", {}).get("holds"))
    return r


def compare(a: Path, b: Path, problems: list[str], seeds: list[int]) -> list[dict]:
    """Pairs ``{"problem", "seed", "a": record, "b": record}`` present in both."""
    out = []
    for p in problems:
        for s in seeds:
            ra, rb = _record(a, p, s), _record(b, p, s)
            if ra is not None and rb is not None:
                out.append({"problem": p, "seed": s, "a": ra, "b": rb})
    return out


def markdown(pairs: list[dict], la: str, lb: str) -> str:
    """The per-run table and the summary lines."""
    keys = ("satisfied", "neg_var_0.99", "E_performance", "certified", "wall_s")
    lines = [f"| problem | seed | satisfied {la} / {lb} | -VaR_0.99 {la} / {lb} | "
             f"E[perf] {la} / {lb} | certified {la} / {lb} | wall s {la} / {lb} |",
             "|---|---|---|---|---|---|---|"]

    def cell(k, r):
        v = r[k]
        return {"satisfied": f"{100 * v:.2f}%", "certified": "yes" if v else "**no**",
                "wall_s": f"{v:.0f}"}.get(k, f"{v:.3f}")

    for q in pairs:
        cells = [f"{cell(k, q['a'])} / {cell(k, q['b'])}" for k in keys]
        lines.append(f"| {q['problem']} | {q['seed']} | " + " | ".join(cells) + " |")
    n = len(pairs)
    both = [q for q in pairs if q["a"]["certified"] and q["b"]["certified"]]

    def count(side, test):
        return sum(test(q[side]) for q in pairs)

    lines += ["", f"- runs at >= 99% satisfied: {la} {count('a', _ok)} of {n}, "
                  f"{lb} {count('b', _ok)} of {n}",
              f"- certified: {la} {count('a', _cert)} of {n}, {lb} {count('b', _cert)} of {n}",
              f"- certified in both: {len(both)}; {lb} has the higher E[perf] on "
              f"{sum(q['b']['E_performance'] > q['a']['E_performance'] for q in both)}, "
              f"the higher -VaR_0.99 on "
              f"{sum(q['b']['neg_var_0.99'] > q['a']['neg_var_0.99'] for q in both)}"]
    return "\n".join(lines) + "\n"


def _ok(r: dict) -> bool:
    return r["satisfied"] >= 0.99


def _cert(r: dict) -> bool:
    return r["certified"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--label-a", default="A")
    ap.add_argument("--label-b", default="B")
    ap.add_argument("--problems", default=",".join(ALL_PROBLEMS))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    problems = parse_problems(args.problems)
    if problems is None:
        return 2
    for d in (args.a, args.b):
        if not d.is_dir():
            print(f"No runs directory {d}: give the --runs folders of two suite.py runs.",
                  file=sys.stderr)
            return 2
    pairs = compare(args.a, args.b, problems, [int(s) for s in args.seeds.split(",") if s])
    text = markdown(pairs, args.label_a, args.label_b)
    print(text)
    if args.md:
        args.md.write_text(text)
    if args.json:
        keep = ("satisfied", "neg_var_0.99", "E_performance", "E_robustness", "certified",
                "wall_s", "best_iteration", "first_feasible_iteration", "options")
        slim = [{"problem": q["problem"], "seed": q["seed"],
                 args.label_a: {k: q["a"].get(k) for k in keep},
                 args.label_b: {k: q["b"].get(k) for k in keep}} for q in pairs]
        args.json.write_text(json.dumps(slim, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
