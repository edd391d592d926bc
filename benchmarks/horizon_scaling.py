"""How training cost and success grow with the horizon (issue 29 item 4): one task family at
horizons 50, 100, 200, 500, 1000, default options, one torch thread.

    python benchmarks/horizon_scaling.py [--families reach_avoid,patrol]
        [--horizons 50,100,200,500,1000] [--seeds 0] [--iters N] [--option KEY=VALUE ...]
        [--runs DIR] [--json docs/horizon_scaling.json]
        [--figure docs/figures/horizon_scaling.png] [--report-only]

Families (spec text generated for each horizon H):

* ``reach_avoid``: benchmarks/suite/di_reach_avoid.stl's task (the same start, goal,
  obstacle and 10 time units) at the double integrator's time step ``dt = 10 / H``: H = 10
  is the suite's problem, H = 100 its ten times finer step, H = 1000 a hundred times. The
  goal window ``F[H/10, H]`` and the velocity cost per unit time (``0.01 dt``) keep their
  physical meaning.
* ``patrol``: benchmarks/suite/long/patrol_200.stl's task (boxes A and B each visited in
  every 20-step window, never the wall between them, step 1) over H steps: more windows.

Every (family, H, seed) trains in a child process (so its peak memory is its own) with the
problem's rho and ``threads=1`` (plus ``--iters`` and ``--option``), and writes
``<runs>/<family>_H<H>_s<seed>.json``; finished runs are reused. Reported per run: wall time
of the ``train`` call (plans, certification and the final validation included), ms per
iteration (training loop time / iterations), memory: the child's peak resident set size
(``resource.getrusage``) and its growth over the RSS before ``train`` (allocator and
validation chunks included, so mostly a constant), on CUDA ``torch.cuda.
max_memory_allocated``, and the MiB that autograd saves for one iteration's backward pass
(:func:`saved_tensors_mb`: the part that grows with H), the first
validated iteration meeting the requirement (None: never), the satisfied fraction of the
final validation, the certificate (holds, bound) and whether plans were used and from where.
The JSON collects the runs; the picture draws wall time, ms per iteration and the saved
MiB against H (log-log), a filled marker where every seed was certified.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from suite import parse_options  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: The requirement's margin of both families (as their suite problems).
RHO = 0.05
FAMILIES = ("reach_avoid", "patrol")

_HEAD = """dynamics double_integrator
horizon {H}
init x in [{lo}, {hi}], y in [{lo}, {hi}], vx = 0, vy = 0
param drag = 0
param dt = {dt!r}
"""


def spec_text(family: str, H: int) -> str:
    """The family's spec at horizon ``H`` (see the module docstring)."""
    if family == "reach_avoid":
        if H % 10:
            raise SystemExit(f"reach_avoid needs a horizon divisible by 10, got {H}")
        dt = 10.0 / H
        return (_HEAD.format(H=H, lo=0.1, hi=0.3, dt=dt)
                + "formula goal = x >= 6 & x <= 8 & y >= 6 & y <= 8\n"
                "formula obstacle = x >= 2.5 & x <= 4.5 & y >= 2.5 & y <= 4.5\n"
                f"reward -{0.01 * dt!r}*(vx^2 + vy^2) over [0, {H}]\n"
                f"spec F[{H // 10},{H}] goal & G[0,{H}] !obstacle\n")
    if family == "patrol":
        if H <= 20:
            raise SystemExit(f"patrol needs a horizon above its 20-step window, got {H}")
        return (_HEAD.format(H=H, lo=0.4, hi=0.6, dt=1.0)
                + "formula A = x >= 0 & x <= 1 & y >= 0 & y <= 1\n"
                "formula B = x >= 4 & x <= 5 & y >= 0 & y <= 1\n"
                "formula wall = x >= 2 & x <= 3 & y >= -1.5 & y <= 1.5\n"
                f"reward -0.01*(vx^2 + vy^2) over [0, {H}]\n"
                f"spec G[0,{H - 20}] F[0,20] A & G[0,{H - 20}] F[0,20] B & G[0,{H}] !wall\n")
    raise SystemExit(f"unknown family {family!r}; choose from {', '.join(FAMILIES)}")


def run_name(family: str, H: int, seed: int) -> str:
    return f"{family}_H{H}_s{seed}"


def _rss_mb() -> float:
    """This process's peak resident set size in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def saved_tensors_mb(spec, options: dict) -> float:
    """MiB that autograd saves for the backward pass of one training forward pass (the
    controller's rollout of a batch and its smooth J), counted by
    ``torch.autograd.graph.saved_tensors_hooks``: the part of an iteration's memory that
    grows with the horizon, free of the allocator's and the process's own."""
    import torch

    from stlsynth.train import Problem, make_options

    opts = make_options(spec, None, **{**options, "certify_samples": 0})
    prob = Problem(spec, opts)
    x0, p = prob.draw(opts.batch)
    theta, phi = prob.initial_flat(0)
    total = [0]
    seen: set[int] = set()

    def pack(t):
        key = t.untyped_storage().data_ptr()
        if key not in seen:
            seen.add(key)
            total[0] += t.untyped_storage().nbytes()
        return t

    th = theta.clone().requires_grad_(True)
    with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        perf, J, _ = prob.evaluate(prob.plain(th), phi, x0, p)
        (J.mean() + perf.mean()).backward()
    return total[0] / 2**20


def run_one(family: str, H: int, seed: int, iters: int | None, extra: dict, runs: Path
            ) -> dict:
    """Train one run in this process; write and return its record."""
    import torch

    from stlsynth.spec import spec_from_text
    from stlsynth.train import train

    spec = spec_from_text(spec_text(family, H), filename=f"{run_name(family, H, seed)}.stl")
    options = {"rho": RHO, "seed": seed, "threads": 1, **({} if iters is None
                                                          else {"iters": iters}), **extra}
    base = _rss_mb()
    t0 = time.perf_counter()
    result = train(spec, **options)
    wall = time.perf_counter() - t0
    m = result.metrics
    cert = m.get("certificate") or {}
    ms = m.get("multistart") or {}
    cuda = (torch.cuda.max_memory_allocated() / 2**20
            if torch.cuda.is_available() and str(options.get("device", "cpu")).startswith("cuda")
            else None)
    record = {
        "family": family, "horizon": H, "seed": seed, "rho": RHO, "options": options,
        "wall_s": wall, "train_runtime_s": result.runtime_s, "iterations": result.iterations,
        "ms_per_iteration": 1000.0 * result.runtime_s / max(result.iterations, 1),
        "peak_rss_mb": _rss_mb(), "rss_growth_mb": _rss_mb() - base, "cuda_peak_mb": cuda,
        "saved_tensors_mb": saved_tensors_mb(spec, options),
        "memory_measure": "peak RSS of the child (resource.getrusage ru_maxrss) and the "
                          "tensors autograd saves for one iteration's backward pass",
        "first_feasible_iteration": m.get("first_feasible_iteration"),
        "best_iteration": result.best_iteration, "satisfied": m.get("satisfied"),
        "E_robustness": m.get("E_robustness"), "certified": cert.get("holds"),
        "certificate_bound": cert.get("bound"), "plans_used": ms.get("plans_used"),
        "plan_sources": ms.get("plan_sources"), "plan_robustness": ms.get("plan_robustness"),
        "long_horizon": m.get("long_horizon"),
    }
    (runs / f"{run_name(family, H, seed)}.json").write_text(json.dumps(record, indent=1))
    return record


def _child(args, family: str, H: int, seed: int) -> str:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", f"{family},{H},{seed}",
           "--runs", str(args.runs)]
    if args.iters is not None:
        cmd += ["--iters", str(args.iters)]
    for item in args.option:
        cmd += ["--option", item]
    log = args.runs / f"{run_name(family, H, seed)}.log"
    with open(log, "w") as fh:
        rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
    return f"{run_name(family, H, seed)}: {'ok' if rc == 0 else f'FAILED (exit {rc}, {log})'}"


def figure(records: list[dict], path: Path) -> None:
    """Wall time and ms per iteration against the horizon, one line per family (means over
    seeds; filled markers: every seed certified)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for fam in sorted({r["family"] for r in records}):
        rs = [r for r in records if r["family"] == fam]
        hs = sorted({r["horizon"] for r in rs})
        for ax, key in zip(axes, ("wall_s", "ms_per_iteration", "saved_tensors_mb"),
                           strict=True):
            ys = [sum(r[key] for r in rs if r["horizon"] == h)
                  / sum(1 for r in rs if r["horizon"] == h) for h in hs]
            line, = ax.plot(hs, ys, "-", label=fam)
            for h, y in zip(hs, ys, strict=True):
                ok = all(r["certified"] for r in rs if r["horizon"] == h)
                ax.plot([h], [y], "o", color=line.get_color(),
                        markerfacecolor=line.get_color() if ok else "white")
    iters = sorted({r["iterations"] for r in records})
    hs = sorted({r["horizon"] for r in records})
    for ax, label in zip(axes, ("wall time of train (s)", "ms per iteration",
                                "autograd-saved MiB per iteration"), strict=True):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(hs, [str(h) for h in hs])
        ax.minorticks_off()
        ax.set_xlabel("horizon H (steps)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(title="filled: certified")
    fig.suptitle(f"Training cost against the horizon (iterations {', '.join(map(str, iters))}; "
                 "one torch thread)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--horizons", default="50,100,200,500,1000")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--iters", type=int, default=None, help="training iterations (default: "
                    "the trainer's)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="a training option for every run (repeatable; use its own --runs)")
    ap.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "horizon_runs")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "horizon_scaling.json")
    ap.add_argument("--figure", type=Path,
                    default=ROOT / "docs" / "figures" / "horizon_scaling.png")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # "family,H,seed" in this process
    a = ap.parse_args(argv)
    a.runs.mkdir(parents=True, exist_ok=True)
    if a.one:
        fam, h, s = a.one.split(",")
        run_one(fam, int(h), int(s), a.iters, parse_options(a.option), a.runs)
        return 0
    families = [f for f in a.families.split(",") if f]
    for f in families:
        spec_text(f, 100)  # an unknown family: a clear message before anything runs
    horizons = [int(h) for h in a.horizons.split(",") if h]
    seeds = [int(s) for s in a.seeds.split(",") if s]
    runs = [(f, h, s) for f in families for h in horizons for s in seeds]
    if not a.report_only:
        for f, h, s in runs:
            if not (a.runs / f"{run_name(f, h, s)}.json").exists():
                print(_child(a, f, h, s), flush=True)
    records = [json.loads(p.read_text()) for p in
               (a.runs / f"{run_name(*r)}.json" for r in runs) if p.exists()]
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(records, indent=1))
    for r in records:
        print(f"{r['family']:12s} H={r['horizon']:5d} seed {r['seed']}: {r['wall_s']:7.1f} s, "
              f"{r['ms_per_iteration']:7.1f} ms/it, +{r['rss_growth_mb']:.0f} MiB, first "
              f"feasible {r['first_feasible_iteration']}, satisfied {r['satisfied']}, "
              f"certified {r['certified']}")
    if records:
        figure(records, a.figure)
    print(f"{len(records)} runs -> {a.json}, {a.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
