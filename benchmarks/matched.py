"""Matched-tail comparisons: ask the default trainer for the tail robustness a reference
controller has, and compare performance at that tail.

    python benchmarks/matched.py [--seeds 0-2] [--runs benchmarks/matched_runs]
        [--figure docs/figures/matched.png] [--json docs/matched.json]
        [--only unicycle_vs_ppo] [--iters N]

Each comparison is one ``stlsynth sweep`` (:func:`stlsynth.sweep.run_sweep`: train with the
default options and ``--rho R --beta B``, then ``risk`` on 1e6 scenarios) whose requirement is
the reference's own -VaR_B:

* the paper's quadrotor (Table I / III: E[perf] 24.30, -VaR_0.99 0.406): rho 0.406, beta 0.99;
* the paper's unicycle at rho 0.5 (E[perf] 33.35, -VaR_0.95 0.540): rho 0.54, beta 0.95;
* PPO on the unicycle (REFERENCE.md: E[perf] 35.5 with a 1% quantile of 0.71 after 6 minutes;
  this repository's own PPO runs, ``docs/rl_baseline_runs/unicycle_seed*.json``, drawn as
  well): rho 0.71, beta 0.99.

``--iters N`` trains each with an iteration budget of N instead of the default (every
other option at its default; the step-size schedule spans the N iterations): how much
time the comparison needs. ``--only`` runs some comparisons (comma-separated names).
Finished runs in ``--runs`` are reused (the sweep resumes). Prints a table, writes the JSON
and a picture (E[perf] against -VaR_B: stlsynth's runs, the references).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: name -> (spec, rho, beta, reference label, reference E[perf], reference -VaR_beta)
COMPARISONS = {
    "quadrotor_vs_paper": ("specs/quadrotor.stl", 0.406, 0.99, "paper, quadrotor rho 0.1",
                           24.3024, 0.406),
    "unicycle_vs_paper_rho0.5": ("specs/unicycle.stl", 0.54, 0.95, "paper, unicycle rho 0.5",
                                 33.3528, 0.540),
    "unicycle_vs_ppo": ("specs/unicycle.stl", 0.71, 0.99, "PPO (REFERENCE.md, 6 min)", 35.5,
                        0.71),
}


def ppo_points(problem: str) -> list[dict]:
    """This repository's PPO evaluations (``rl_baseline.py``): E[perf], -VaR_0.99, time."""
    pts = []
    for f in sorted((ROOT / "docs" / "rl_baseline_runs").glob(f"{problem}_seed*.json")):
        d = json.loads(f.read_text())
        pts += [{"E_performance": p["E_performance"], "rob_var": p["rob_var_0.99"],
                 "train_s": p["train_s"], "seed": d["seed"], "file": f.name}
                for p in d["points"] if p["satisfied"] >= 0.99]
    return pts


def main(argv: list[str] | None = None) -> int:
    from stlsynth.sweep import run_sweep

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-2")
    ap.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "matched_runs")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "matched.png")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "matched.json")
    ap.add_argument("--only", default=",".join(COMPARISONS),
                    help="comma-separated comparisons: " + ", ".join(COMPARISONS))
    ap.add_argument("--iters", type=int, default=None,
                    help="iteration budget of every training (default: the trainer's)")
    a = ap.parse_args(argv)
    only = [n.strip() for n in a.only.split(",") if n.strip()]
    unknown = [n for n in only if n not in COMPARISONS]
    if unknown or not only:
        ap.error(f"--only: unknown comparison {unknown or a.only!r}; choose from "
                 + ", ".join(COMPARISONS))
    if a.iters is not None and a.iters < 1:
        ap.error("--iters must be >= 1")
    options = {} if a.iters is None else {"iters": a.iters}
    out = {}
    for name in only:
        spec, rho, beta, ref, ref_perf, ref_var = COMPARISONS[name]
        res = run_sweep(ROOT / spec, [rho], a.seeds, a.runs / name, beta=[beta], jobs=1,
                        var_beta=beta, plot=False, train_options=options)
        sweep = json.loads(Path(res.files["json"]).read_text())
        runs = [{k: r[k] for k in ("seed", "E_performance", "E_robustness", "satisfied",
                                   "rob_var", "rob_cvar", "violation_p", "train_seconds",
                                   "risk_n")} for r in sweep["runs"]]
        out[name] = {"spec": spec, "rho": rho, "beta": beta, "iters": a.iters, "reference": ref,
                     "reference_E_performance": ref_perf, "reference_neg_var": ref_var,
                     "runs": runs,
                     "dominates": [r["E_performance"] > ref_perf and r["rob_var"] >= ref_var
                                   for r in runs]}
    a.json.write_text(json.dumps(out, indent=1) + "\n")
    print("| comparison | reference (E[perf], -VaR) | seed | E[perf] | -VaR_beta | E[rob] | "
          "violations | train s | dominates |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, c in out.items():
        for r, dom in zip(c["runs"], c["dominates"], strict=True):
            print(f"| {name} (rho {c['rho']}, beta {c['beta']}) | {c['reference']}: "
                  f"{c['reference_E_performance']:.2f}, {c['reference_neg_var']:.3f} | "
                  f"{r['seed']} | {r['E_performance']:.2f} | {r['rob_var']:.3f} | "
                  f"{r['E_robustness']:.3f} | {r['violation_p']:.2g} | "
                  f"{r['train_seconds']:.0f} | {'yes' if dom else 'no'} |")
    _figure(out, a.figure)
    print(f"-> {a.json}, {a.figure}")
    return 0


def _figure(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(out), figsize=(5.2 * len(out), 4.4), squeeze=False)
    for ax, (name, c) in zip(axes[0], out.items(), strict=True):
        xs = [r["rob_var"] for r in c["runs"]]
        ys = [r["E_performance"] for r in c["runs"]]
        budget = "" if c["iters"] is None else f" --iters {c['iters']}"
        ax.scatter(xs, ys, color="tab:blue", zorder=3,
                   label=f"stlsynth --rho {c['rho']} --beta {c['beta']}{budget} (seeds)")
        ax.scatter([c["reference_neg_var"]], [c["reference_E_performance"]], color="tab:red",
                   marker="*", s=160, zorder=3, label=c["reference"])
        if name == "unicycle_vs_ppo":
            pts = ppo_points("unicycle")
            ax.scatter([p["rob_var"] for p in pts], [p["E_performance"] for p in pts],
                       color="tab:orange", marker="x", zorder=2,
                       label="PPO runs here (1e5 scenarios; 100% satisfied; wall s)")
            for p in pts:
                ax.annotate(f"{p['train_s']:.0f} s", (p["rob_var"], p["E_performance"]),
                            fontsize=6, textcoords="offset points", xytext=(4, -8),
                            color="tab:orange")
        allx = xs + [c["reference_neg_var"]] + [p["rob_var"] for p in (
            ppo_points("unicycle") if name == "unicycle_vs_ppo" else [])]
        ally = ys + [c["reference_E_performance"]] + [p["E_performance"] for p in (
            ppo_points("unicycle") if name == "unicycle_vs_ppo" else [])]
        for lim, vals in ((ax.set_xlim, allx), (ax.set_ylim, ally)):
            lo, hi = min(vals), max(vals)
            pad = 0.12 * (hi - lo or 1.0)
            lim(lo - pad, hi + pad)
        ax.axvline(c["reference_neg_var"], color="grey", lw=0.8, ls=":")
        ax.axhline(c["reference_E_performance"], color="grey", lw=0.8, ls=":")
        ax.set_xlabel(f"-VaR_{c['beta']:g} of robustness (1e6 scenarios)")
        ax.set_ylabel("E[performance]")
        ax.set_title(name.replace("_", " "), fontsize=10)
        ax.legend(fontsize=7, loc="best", framealpha=0.9)
        ax.grid(alpha=0.3)
    fig.suptitle("Matched tail: more performance at the reference's tail robustness "
                 "(up and right of the star dominates)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    from stlsynth.outputs import atomic_write

    with atomic_write(path, "a comparison picture") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
