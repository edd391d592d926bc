"""The README's "three seeds of the default command" table, from ``results.json`` files of
:mod:`reproduce_paper` runs that retrained the default rows with one seed each:

    python benchmarks/reproduce_paper.py --only unicycle_rho0.3,unicycle_rho0.5,quadrotor_rho0.1
    python benchmarks/reproduce_paper.py --only ... --seed 1 --out docs/seeds/s1 \\
        --models docs/seeds/s1/models
    python benchmarks/paper_seeds.py docs/results.json docs/seeds/s1/results.json \\
        docs/seeds/s2/results.json [--readme README.md]

Prints the Markdown table (one line per row and seed, then the paper's Table I / III values)
and, with ``--readme FILE`` (README.md, docs/training.md), writes it between the
``<!-- seeds -->`` markers of that file. Every number is
read from the files: the training wall time and the certification recorded in the model,
the validation (1e4 fresh samples) and the risk run (1e6 scenarios) of the script.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROWS = ("unicycle_rho0.3", "unicycle_rho0.5", "quadrotor_rho0.1")
BETAS = ("0.95", "0.99", "0.999")
HEADER = ("| row | seed | wall | E[perf] | E[robustness] | satisfied | -VaR 0.95 / 0.99 / 0.999 "
          "| violations in 1e6 | certified (bound at 0.99) |\n"
          "|---|---|---|---|---|---|---|---|---|")


def _levels(risk: dict) -> dict[str, float]:
    return {f"{lv['beta']:g}": lv["rob_var"] for lv in risk["levels"]}


def table(files: list[Path]) -> str:
    """The Markdown table of the rows :data:`ROWS` in ``files`` (results.json of
    reproduce_paper runs), grouped by row, seeds in file order, the paper's values last."""
    loaded = [json.loads(f.read_text(encoding="utf-8"))["rows"] for f in files]
    lines = [HEADER]
    for name in ROWS:
        paper = None
        for rows in loaded:
            e = rows.get(name)
            if e is None:
                continue
            paper = e
            rec, val, risk = e["recorded_metrics"], e["validation"], e["risk"]
            lv = _levels(risk)
            cert = rec.get("certificate") or {}
            ok = ("yes" if cert.get("holds") else "NO") + (
                f" ({cert['bound']:.3f})" if "bound" in cert else "")
            lines.append(
                f"| {name} | {e['seed']} | {rec.get('runtime_s', float('nan')):.0f} s | "
                f"{val['E_performance']:.2f} | {val['E_robustness']:.3f} | "
                f"{100 * val['satisfied']:.2f}% | "
                + " / ".join(f"{lv[b]:.3f}" for b in BETAS)
                + f" | {risk['violation']['count']} | {ok} |")
        if paper is not None:
            p, pr = paper["paper"], paper["paper_risk"]
            lines.append(f"| {name} | paper (Tables I, III) | | {p['E_performance']:.2f} | "
                         f"{p['E_robustness']:.3f} | | "
                         + " / ".join(f"{pr[b]['rob_var']:.3f}" for b in BETAS) + " | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", nargs="+", type=Path, help="results.json files, one per seed")
    ap.add_argument("--readme", type=Path, default=None,
                    help="write the table between the <!-- seeds --> markers of this file")
    a = ap.parse_args(argv)
    missing = [str(f) for f in a.results if not f.is_file()]
    if missing:
        print(f"error: no such results file: {missing[0]}", file=sys.stderr)
        return 2
    text = table(a.results)
    print(text)
    if a.readme is not None:
        doc = a.readme.read_text(encoding="utf-8")
        begin, end = "<!-- seeds -->", "<!-- /seeds -->"
        if begin not in doc or end not in doc:
            print(f"error: {a.readme} has no {begin} ... {end} markers", file=sys.stderr)
            return 2
        doc = doc[:doc.index(begin)] + begin + "\n" + text + "\n" + doc[doc.index(end):]
        a.readme.write_text(doc, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
