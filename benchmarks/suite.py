"""The problem suite (issue 10): train every problem with default options, score it on fresh
scenarios, write ``docs/suite.md`` (a table), ``docs/suite.json`` and one picture per problem
(``docs/figures/suite/<problem>.png``).

    python benchmarks/suite.py [--problems a,b|long|heldout] [--seeds 0,1,2] [--iters N]
        [--weights default,boltzmann] [--jobs 2] [--launcher 'taskset -c 1']
        [--runs DIR] [--option KEY=VALUE ...] [--report-only]

Every (problem, weight form, seed) is one run; ``--jobs`` child processes share the runs
(``--launcher`` prefixes each child's command, e.g. a CPU-slot wrapper), and each run
calls the public :func:`stlsynth.train.train` with
the problem's requirement ``rho`` and no other option (plus ``iters`` / ``weights`` when
given), then :func:`stlsynth.simulate.simulate` on ``--n-eval`` fresh scenarios (seed
:data:`EVAL_SEED`, distinct from training and validation) for the scores, and writes
``<runs>/<problem>__<form>__s<seed>.json`` (and the model). Finished runs are reused, so the
report can be rebuilt (``--report-only``) and runs added later. ``--weights default`` is the
spec's ``weights`` line, or the spec-level default when it has none.

Scores per run: satisfied fraction (exact robustness >= 0), -VaR_0.99 of the robustness (its
1% quantile: 99% of scenarios have at least this robustness), E[performance], wall time of
the child (compile included), training iterations and the iteration kept.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "benchmarks" / "suite"
#: Scenario seed of the scoring simulation (training uses seed, seed + 1, validation its own).
EVAL_SEED = 777_000

#: name -> (spec file, the requirement's margin rho, what it tests). rho is part of each
#: problem's statement (robustness scales differ: the quadrotor works in centimetres).
PROBLEMS: dict[str, tuple[Path, float, str]] = {
    "di_reach_avoid": (SUITE / "di_reach_avoid.stl", 0.05, "box obstacle on the straight line"),
    "di_dwell": (SUITE / "di_dwell.stl", 0.05, "dwell 6 steps in one of two boxes, goal"),
    "di_two_goals": (SUITE / "di_two_goals.stl", 0.05, "two goals, four obstacles, H = 25"),
    "door_puzzle": (SUITE / "door_puzzle.stl", 0.05, "stlpy DoorPuzzle, 2 keys, U"),
    "stepping_stones": (SUITE / "stepping_stones.stl", 0.02, "stlpy SteppingStones, 15"),
    "multitarget": (SUITE / "multitarget.stl", 0.05, "stlpy RandomMultitarget, seed 0"),
    "nonlinear_reach_avoid": (SUITE / "nonlinear_reach_avoid.stl", 0.05,
                              "stlpy NonlinearReachAvoid, unicycle"),
    "pendulum_swingup": (SUITE / "pendulum_swingup.stl", 0.02, "swing up and stay, H = 60"),
    "quadrotor_gate": (SUITE / "quadrotor_gate.stl", 0.002, "3-D quadrotor through a gate"),
    "sequencing": (SUITE / "sequencing.stl", 0.05, "A then B, no C before A (U)"),
    "patrol": (SUITE / "patrol.stl", 0.05, "G F patrol of two boxes, H = 100"),
}
#: The paper's problems, for comparing weight forms (not part of the default suite).
PAPER_PROBLEMS: dict[str, tuple[Path, float, str]] = {
    "unicycle": (ROOT / "specs" / "unicycle.stl", 0.3, "the paper's unicycle, rho 0.3"),
    "quadrotor": (ROOT / "specs" / "quadrotor.stl", 0.1, "the paper's quadrotor, rho 0.1"),
    "unicycle_rho0.5": (ROOT / "specs" / "unicycle.stl", 0.5, "the paper's unicycle, rho 0.5"),
}
HELDOUT = SUITE / "heldout"
#: Problems written after the defaults were fixed (round 11), spec and rho fixed before
#: any training and not changed after: how the defaults do on problems nobody tuned them
#: for (docs/suite.md, "Held-out problems"; not part of the default suite).
HELD_OUT: dict[str, tuple[Path, float, str]] = {
    "unicycle_wall": (HELDOUT / "unicycle_wall.stl", 0.05, "unicycle around a box wall"),
    "di_until": (HELDOUT / "di_until.stl", 0.05, "stay left until A, then B (U)"),
    "pendulum_balance": (HELDOUT / "pendulum_balance.stl", 0.02,
                         "keep a pushed pendulum upright, settle it"),
    "quadrotor_hover": (HELDOUT / "quadrotor_hover.stl", 0.002,
                        "fly to a 4 cm box, hover 10 steps (near the reachable limit)"),
    # Round 14, after the eta escalation was written with the hover in view (so the hover
    # no longer measures generality for it): written, rho fixed, before any training.
    "di_slit": (HELDOUT / "di_slit.stl", 0.02, "through a 0.2-wide slit, settle in a goal"),
    "pendulum_tight": (HELDOUT / "pendulum_tight.stl", 0.005,
                       "catch a pushed pendulum, hold it within 0.05 rad"),
    "quadrotor_two_boxes": (HELDOUT / "quadrotor_two_boxes.stl", 0.002,
                            "visit a 5 cm box, then another"),
    "unicycle_gates": (HELDOUT / "unicycle_gates.stl", 0.05,
                       "a gate box, then a goal box, around a rock"),
}
#: The problems whose straight path between two steps can cross what they avoid, with
#: ``substeps 10`` (issue 30): the same rho; compare with their plain rows (not part of the
#: default suite).
SUBSTEPS: dict[str, tuple[Path, float, str]] = {
    f"{name}_substeps": (SUITE / "substeps" / f"{name}.stl", PROBLEMS[name][1],
                         f"{name}, judged also between the steps (substeps 10)")
    for name in ("di_reach_avoid", "door_puzzle", "stepping_stones", "multitarget")
}
LONG = SUITE / "long"
#: Long-horizon problems (issue 29, horizons 200 to 1000), written with their rho before any
#: training on them; not part of the default suite (``--problems long``).
LONG_PROBLEMS: dict[str, tuple[Path, float, str]] = {
    "patrol_200": (LONG / "patrol_200.stl", 0.05, "G F patrol of two boxes over a wall, H = 200"),
    "di_reach_avoid_fine": (LONG / "di_reach_avoid_fine.stl", 0.05,
                            "di_reach_avoid at dt = 0.05, H = 200"),
    "pendulum_settle_300": (LONG / "pendulum_settle_300.stl", 0.02,
                            "swing up in 6 s, hold 0.1 rad for 24 s (F G), H = 300"),
    "quadrotor_stations_200": (LONG / "quadrotor_stations_200.stl", 0.002,
                               "hover at A, then at B, then home, H = 200"),
    "multi_goal_500": (LONG / "multi_goal_500.stl", 0.05,
                       "eight goals in turn, each with a deadline, H = 500"),
    "patrol_fine_1000": (LONG / "patrol_fine_1000.stl", 0.05,
                         "patrol_200 at dt = 0.2, H = 1000"),
}
LONG_HELDOUT = HELDOUT / "long"
#: Long held-out problems (issue 29): written, rho fixed, before any training; for measuring
#: generality at the end (``--problems long_heldout``).
LONG_HELD_OUT: dict[str, tuple[Path, float, str]] = {
    "di_three_box_patrol_300": (LONG_HELDOUT / "di_three_box_patrol_300.stl", 0.05,
                                "three boxes every 30 steps around a pillar, H = 300"),
    "unicycle_tour_250": (LONG_HELDOUT / "unicycle_tour_250.stl", 0.05,
                          "four gates in turn around a rock, H = 250"),
    "quadrotor_station_keep_400": (LONG_HELDOUT / "quadrotor_station_keep_400.stl", 0.002,
                                   "reach a 4 cm box in 2 s, keep station 18 s, H = 400"),
}
ALL_PROBLEMS = {**PROBLEMS, **PAPER_PROBLEMS, **HELD_OUT, **LONG_PROBLEMS, **LONG_HELD_OUT}
#: Names that ``--problems`` expands to a whole group.
GROUPS: dict[str, dict] = {"suite": PROBLEMS, "paper": PAPER_PROBLEMS, "heldout": HELD_OUT,
                           "long": LONG_PROBLEMS, "long_heldout": LONG_HELD_OUT,
                           "substeps": SUBSTEPS}
#: Every problem ``--problems`` may name (the substeps variants only by name or group).
NAMED_PROBLEMS = {**ALL_PROBLEMS, **SUBSTEPS}
COLUMNS = ("satisfied", "neg_var_0.99", "E_performance", "wall_s", "ms_per_iteration",
           "iterations", "first_feasible_iteration", "best_iteration")


def run_name(problem: str, form: str, seed: int) -> str:
    return f"{problem}__{form}__s{seed}"


def parse_problems(text: str) -> list[str] | None:
    """``"a,b"`` -> the named problems of :data:`NAMED_PROBLEMS` (a name of :data:`GROUPS`
    stands for its problems); None (after saying which name is unknown and what the choices
    are, on stderr) if one is not."""
    problems: list[str] = []
    for p in (p for p in text.split(",") if p):
        names = list(GROUPS[p]) if p in GROUPS else [p]
        problems += [q for q in names if q not in problems]
    bad = [p for p in problems if p not in NAMED_PROBLEMS]
    if bad:
        print(f"Unknown problem {bad[0]!r}; choose from {', '.join(NAMED_PROBLEMS)} or a "
              f"group ({', '.join(GROUPS)}).", file=sys.stderr)
        return None
    return problems


def parse_options(items: list[str]) -> dict:
    """``["key=value", ...]`` -> training options (values read as JSON when they parse:
    numbers, true/false; else strings)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--option wants KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def run_one(problem: str, form: str, seed: int, iters: int | None, n_eval: int,
            runs: Path, extra: dict | None = None) -> dict:
    """Train and score one run in this process (``extra``: more training options, the same
    for every run of a ``--runs`` directory); write and return its record."""
    from stlsynth.simulate import simulate
    from stlsynth.spec import load_spec
    from stlsynth.train import train

    path, rho, _ = NAMED_PROBLEMS[problem]
    spec = load_spec(path)
    options: dict = {"rho": rho, "seed": seed}
    if iters is not None:
        options["iters"] = iters
    if form != "default":
        options["weights"] = form
    options.update(extra or {})
    model = runs / f"{run_name(problem, form, seed)}.pt"
    t0 = time.perf_counter()
    result = train(spec, out=model, log=runs / f"{run_name(problem, form, seed)}.jsonl",
                   **options)
    wall = time.perf_counter() - t0
    if result.interrupted:  # Ctrl-C / SIGTERM: no record, so a rerun redoes the run
        raise SystemExit(f"{run_name(problem, form, seed)} interrupted; not recorded")
    sim = simulate(model, n=n_eval, seed=EVAL_SEED)
    rob = sim.robustness.astype(np.float64)
    record = {
        "problem": problem, "form": form, "seed": seed, "rho": rho,
        "weights_used": result.cbf.weights, "iters_option": iters, "n_eval": n_eval,
        "satisfied": float(sim.satisfied.mean()),
        "neg_var_0.99": float(np.quantile(rob, 0.01)),
        "E_robustness": float(rob.mean()),
        "E_performance": float(np.mean(sim.performance)),
        "wall_s": wall, "train_runtime_s": result.runtime_s,
        "iterations": result.iterations, "best_iteration": result.best_iteration,
        "first_feasible_iteration": result.metrics.get("first_feasible_iteration"),
        "model": str(model.resolve()), "options": extra or {},
    }
    (runs / f"{run_name(problem, form, seed)}.json").write_text(json.dumps(record, indent=1))
    return record


def _launch(args, jobs: list[tuple[str, str, int]]) -> str:
    """Run ``jobs`` one after another in one child process (one ``--launcher`` slot)."""
    todo = [j for j in jobs if not (args.runs / f"{run_name(*j)}.json").exists()]
    if not todo:
        return f"{len(jobs)} runs reused"
    cmd = [*args.launcher.split(), sys.executable, str(Path(__file__).resolve()), "--many",
           ";".join(f"{p},{f},{s}" for p, f, s in todo), "--runs", str(args.runs),
           "--n-eval", str(args.n_eval)]
    if args.iters is not None:
        cmd += ["--iters", str(args.iters)]
    for item in args.option:
        cmd += ["--option", item]
    log = args.runs / f"{run_name(*todo[0])}.log"
    with open(log, "w") as fh:
        rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
    names = ", ".join(run_name(*j) for j in todo)
    return f"{names}: {'ok' if rc == 0 else f'FAILED (exit {rc}, see {log})'}"


def load_runs(runs: Path, problems, forms, seeds) -> list[dict]:
    out = []
    for p in problems:
        for f in forms:
            for s in seeds:
                file = runs / f"{run_name(p, f, s)}.json"
                if file.exists():
                    out.append(json.loads(file.read_text()))
    return out


def _value(r: dict, col: str) -> float:
    """A record's column; ``ms_per_iteration`` from its training time and iterations."""
    if col == "ms_per_iteration":
        return 1000.0 * r["train_runtime_s"] / max(r["iterations"], 1)
    return r.get(col, float("nan"))  # first_feasible_iteration: absent before it was recorded


def _fmt(values: list, col: str) -> str:
    if col == "first_feasible_iteration":  # None: no validated iterate met the requirement
        met = [v for v in values if v is not None and not math.isnan(v)]
        never = sum(v is None for v in values)
        if not met:
            return "never" if never else "-"
        return f"{np.mean(met):.0f}" + (f" (never: {never})" if never else "")
    if not values:
        return "-"
    m = float(np.mean(values))
    if col == "satisfied":
        txt = f"{100 * m:.2f}%"
        lo = 100 * min(values)
        return txt if len(values) == 1 else f"{txt} (min {lo:.2f}%)"
    if col in ("wall_s", "iterations", "best_iteration", "ms_per_iteration"):
        return f"{m:.0f}"
    txt = f"{m:.3f}"
    return txt if len(values) == 1 else f"{txt} (min {min(values):.3f})"


def report(records: list[dict], md: Path, js: Path, figures: Path | None,
           plot_form: str | None, table: str = "suite-table") -> None:
    """The table (means over seeds, worst seed in brackets) between the markers
    ``<!-- table -->`` and ``<!-- /table -->`` of ``md`` (appended if absent), the JSON,
    the pictures."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        groups.setdefault((r["problem"], r["form"]), []).append(r)
    lines = ["| problem | rho | form | seeds | satisfied | -VaR_0.99 | E[perf] | wall s | "
             "ms / iter | iters | feasible at | kept iter |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (p, f), rs in groups.items():
        rs.sort(key=lambda r: r["seed"])
        cells = [_fmt([_value(r, c) for r in rs], c) for c in COLUMNS]
        form = f if f != "default" else f"default ({rs[0]['weights_used']})"
        lines.append(f"| {p} | {rs[0]['rho']:g} | {form} | "
                     f"{','.join(str(r['seed']) for r in rs)} | " + " | ".join(cells) + " |")
    md.parent.mkdir(parents=True, exist_ok=True)
    text = md.read_text() if md.exists() else "# The problem suite\n\n"
    begin, end = f"<!-- {table} -->", f"<!-- /{table} -->"
    block = begin + "\n" + "\n".join(lines) + "\n" + end
    if begin in text and end in text:
        text = text[:text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text += "\n" + block + "\n"
    md.write_text(text)
    js.write_text(json.dumps(records, indent=1))
    if figures is None:
        return
    from stlsynth.plots.trajectories import plot_trajectories
    from stlsynth.simulate import simulate

    figures.mkdir(parents=True, exist_ok=True)
    for (p, f), rs in groups.items():
        if plot_form is not None and f != plot_form:
            continue
        r = min(rs, key=lambda r: r["seed"])
        sim = simulate(r["model"], n=500, seed=EVAL_SEED)
        plot_trajectories(sim, figures / f"{p}.png", max_traj=300,
                          title=f"{p} ({r['weights_used']}, seed {r['seed']}): "
                                f"{100 * sim.satisfied.mean():.1f}% of 500 satisfy")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS),
                    help=f"comma list of {', '.join(ALL_PROBLEMS)}, or of the groups "
                         f"{', '.join(GROUPS)}")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--iters", type=int, default=None, help="training iterations (cap)")
    ap.add_argument("--weights", default="default",
                    help="comma list of weight forms to compare (default: the spec's)")
    ap.add_argument("--jobs", type=int, default=1, help="runs at a time")
    ap.add_argument("--launcher", default="", help="command prefix of each run")
    ap.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "suite_runs")
    ap.add_argument("--n-eval", type=int, default=10_000)
    ap.add_argument("--md", type=Path, default=ROOT / "docs" / "suite.md")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "suite.json")
    ap.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures" / "suite")
    ap.add_argument("--plot-form", default="default", help="the form whose runs are drawn")
    ap.add_argument("--table", default="suite-table", help="marker name of the table in --md")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="a training option for every run (repeatable; use its own --runs)")
    ap.add_argument("--many", help=argparse.SUPPRESS)   # "problem,form,seed;..." in this process
    a = ap.parse_args(argv)
    a.runs.mkdir(parents=True, exist_ok=True)
    if a.many:
        for item in a.many.split(";"):
            p, f, s = item.split(",")
            if not (a.runs / f"{run_name(p, f, int(s))}.json").exists():
                run_one(p, f, int(s), a.iters, a.n_eval, a.runs, parse_options(a.option))
                print(f"{run_name(p, f, int(s))} done", flush=True)
        return 0
    problems = parse_problems(a.problems)
    if problems is None:
        return 2
    forms = [f for f in a.weights.split(",") if f]
    seeds = [int(s) for s in a.seeds.split(",") if s]
    if not a.report_only:
        jobs = [(p, f, s) for s in seeds for p in problems for f in forms]
        n = max(1, min(a.jobs, len(jobs)))
        groups = [jobs[i::n] for i in range(n)]      # each group: one child, one slot
        with ThreadPoolExecutor(n) as pool:
            for line in pool.map(lambda g: _launch(a, g), groups):
                print(line, flush=True)
    records = load_runs(a.runs, problems, forms, seeds)
    report(records, a.md, a.json, None if a.no_figures else a.figures, a.plot_form, a.table)
    print(f"{len(records)} runs -> {a.md}, {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
