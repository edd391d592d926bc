"""End-to-end risk of the unicycle model: ``stlsynth.risk.estimate_risk`` (sampling, rollout,
exact robustness, streaming top-k risk) against the same sampling and rollout followed by a
plain numpy robustness of the formula and a ``numpy.sort`` of all N losses, in the same run.

    python benchmarks/bench_risk.py [--n 1e6] [--big 1e7] [--workers 1] [--threads 1]
                                    [--model models/unicycle.pt] [--skip-big]
    python benchmarks/bench_risk.py --ray-scaling [--ray-n 1e7]
    python benchmarks/bench_risk.py --base REF [--n 1e6] [--rounds 3]

``--base REF`` (a git commit, branch or tag of this repository) times, in the same run and
one process per measurement, ``estimate_risk`` from REF's ``stlsynth`` (``git archive``
into a temporary folder, imported through ``PYTHONPATH``) against this tree's, alternating
the two ``--rounds`` times and keeping each one's best scenarios per CPU-second; prints the
ratio and whether the two risk reports hold bitwise the same numbers (everything but the
timings).

``--compiled`` times, in one process on one thread, today's path (sampling, eager rollout and
exact robustness per chunk, as ``estimate_risk`` runs them) against the same per-chunk
function under ``torch.compile`` (compile time reported separately), and checks how far the
two robustness values differ.

``--ray-scaling`` runs ``estimate_risk(..., ray="local")`` on a fresh local Ray instance with
1 and then 2 CPUs (each in its own subprocess) for ``--ray-n`` scenarios and reports the
speed-up, the Ray start-up (``ray.init``) and the first-task overhead (worker processes
starting and importing torch), and checks that both give bitwise the same numbers.

Each measurement runs in its own subprocess, so its peak RSS (``resource.getrusage``) is its
own; timings exclude imports and a 1e4-scenario warm-up. Prints times, scenarios per second,
the ratio, peak RSS, and checks that both agree on VaR/CVaR. ``--big`` repeats stlsynth alone
at N = 1e7 to show the bounded memory (goal: < 1 GB), and runs the accumulator alone on
``--acc-n`` (1e8) synthetic values (time excludes drawing them). Uses a trained model from
``models/`` when there is one, else a freshly initialised controller (same cost per
scenario).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BETAS = (0.95, 0.98, 0.99, 0.999)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _model_path(arg: str | None, tmp: Path) -> Path:
    if arg:
        return Path(arg)
    found = sorted(p for p in (ROOT / "models").glob("unicycle*.pt"))
    if found:
        return found[0]
    from stlsynth.dynamics.registry import make
    from stlsynth.modelfile import save_model
    from stlsynth.simulate import fresh_controller
    from stlsynth.spec import load_spec

    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    return save_model(tmp / "unicycle-fresh.pt", spec=spec,
                      controller=fresh_controller(make(spec.dynamics), seed=0))


def numpy_robustness(traj):
    """The unicycle formula by hand in numpy: traj ``[N, 21, 3]`` -> ``[N]``."""
    import numpy as np
    from handwritten import unicycle_barriers

    b1, b2, b3 = unicycle_barriers(traj, exp=np.exp)
    return np.minimum(np.maximum(b1.max(1), b2.max(1)), b3.min(1))


def sort_risk(rob, betas=BETAS):
    """VaR/CVaR of -rob from one full sort: {beta: (VaR, CVaR)}."""
    import numpy as np

    loss = np.sort(-rob.astype(np.float64))
    n = loss.size
    out = {}
    for b in betas:
        j = math.ceil(round(b * n, 9))
        var = loss[j - 1]
        out[b] = (float(var), float(loss[loss >= var].mean()))
    return out


def child_stlsynth(model: str, n: int, workers: int, chunk: int) -> dict:
    from stlsynth.risk import estimate_risk

    estimate_risk(model, n=10_000, betas=(0.95,), chunk=chunk)  # warm-up
    t, c = time.perf_counter(), time.process_time()
    rep = estimate_risk(model, n=n, betas=BETAS, chunk=chunk, workers=workers)
    sec = time.perf_counter() - t
    return {"seconds": sec, "cpu_s": time.process_time() - c, "rss_mb": _peak_rss_mb(),
            "risk": {lv.beta: (lv.var, lv.cvar) for lv in rep.levels},
            "digest": _digest(rep)}


def _digest(rep) -> str:
    """The numbers of a risk report (JSON), without its timings and where it ran."""
    numbers = {k: v for k, v in rep.to_dict().items()
               if k not in ("seconds", "scenarios_per_second", "workers", "backend")}
    return json.dumps(numbers, sort_keys=True)


def child_baseline(model: str, n: int, chunk: int) -> dict:
    import numpy as np
    import torch

    from stlsynth.modelfile import load_model
    from stlsynth.rollout import rollout
    from stlsynth.sampling import sample_scenarios

    m = load_model(model)

    def run(count: int) -> np.ndarray:
        robs = []
        with torch.no_grad():
            for a in range(0, count, chunk):
                b = min(a + chunk, count)
                x0, p = sample_scenarios(m.spec, m.dynamics, a, b, seed=0)
                traj = rollout(m.dynamics, m.controller, x0, p, m.spec.horizon)
                robs.append(numpy_robustness(traj.numpy()))
        return np.concatenate(robs)

    sort_risk(run(10_000), (0.95,))  # warm-up
    t = time.perf_counter()
    risk = sort_risk(run(n))
    sec = time.perf_counter() - t
    return {"seconds": sec, "rss_mb": _peak_rss_mb(), "risk": risk}


def child_accumulator(n: int, chunk: int) -> dict:
    """The statistics alone on N synthetic Gaussian robustness values (no simulation)."""
    import numpy as np

    from stlsynth.risk import RiskAccumulator, tail_capacity, var_cvar

    rng = np.random.default_rng(0)
    acc = RiskAccumulator(tail_capacity(n, BETAS, 0.95))
    gen = 0.0
    t = time.perf_counter()
    for a in range(0, n, chunk):
        g = time.perf_counter()
        rob = rng.normal(size=min(chunk, n - a))
        gen += time.perf_counter() - g
        acc.update(rob)
    levels = var_cvar(acc, BETAS, 0.95)
    sec = time.perf_counter() - t - gen
    return {"seconds": sec, "rss_mb": _peak_rss_mb(),
            "risk": {lv.beta: (lv.var, lv.cvar) for lv in levels}}


def child_ray(model: str, n: int, cpus: int, chunk: int) -> dict:
    """Risk on a fresh local Ray instance with ``cpus`` CPUs: start-up, warm-up, run."""
    from stlsynth.distributed import connect
    from stlsynth.risk import estimate_risk

    t = time.perf_counter()
    cluster = connect("local", num_cpus=cpus)
    t_init = time.perf_counter() - t
    t = time.perf_counter()
    estimate_risk(model, n=cpus * chunk, betas=(0.95,), chunk=chunk, workers=cpus,
                  ray="auto")  # every worker process starts and imports torch
    t_warm = time.perf_counter() - t
    t = time.perf_counter()
    rep = estimate_risk(model, n=n, betas=BETAS, chunk=chunk, workers=cpus, ray="auto")
    sec = time.perf_counter() - t
    return {"seconds": sec, "init_s": t_init, "warm_s": t_warm, "cpus": cluster.cpus,
            "digest": _digest(rep), "rss_mb": _peak_rss_mb()}


def compiled_vs_eager(model: str, n: int, chunk: int) -> None:
    """Scenarios per second of the eager and the compiled rollout + robustness per chunk."""
    import torch

    from stlsynth.modelfile import load_model
    from stlsynth.rollout import rollout
    from stlsynth.sampling import sample_scenarios
    from stlsynth.semantics.exact import exact_robustness

    torch.set_num_threads(1)
    m = load_model(model)
    rob = exact_robustness(m.spec)

    def per_chunk(x0, p):
        return rob(rollout(m.dynamics, m.controller, x0, p, m.spec.horizon))

    t = time.perf_counter()
    compiled = torch.compile(per_chunk, dynamic=False)
    with torch.no_grad():
        x0, p = sample_scenarios(m.spec, m.dynamics, 0, chunk, seed=0)
        first = compiled(x0, p)
        compile_s = time.perf_counter() - t
        diff = float((first - per_chunk(x0, p)).abs().max())
        out, cpu = {}, {}
        for name, fn in (("eager", per_chunk), ("compiled", compiled)):
            t, c = time.perf_counter(), time.process_time()
            for a in range(0, n - n % chunk, chunk):
                x0, p = sample_scenarios(m.spec, m.dynamics, a, a + chunk, seed=0)
                fn(x0, p)
            out[name] = (n - n % chunk) / (time.perf_counter() - t)
            cpu[name] = (n - n % chunk) / (time.process_time() - c)
    print(f"model: {model}; one thread; N={n:.0e} in chunks of {chunk}")
    print(f"eager (today's path): {out['eager']:,.0f} scenarios/s wall, "
          f"{cpu['eager']:,.0f} per CPU-second")
    print(f"torch.compile:        {out['compiled']:,.0f} scenarios/s wall, "
          f"{cpu['compiled']:,.0f} per CPU-second (compile {compile_s:.1f} s); ratio "
          f"{cpu['compiled'] / cpu['eager']:.2f}x; largest robustness difference {diff:.1e}")


def ray_scaling(model: str, n: int, chunk: int) -> None:
    runs = {k: _spawn(["--child", "ray", "--model", model, "--n", str(n), "--ray-cpus",
                       str(k), "--chunk", str(chunk)], 1) for k in (1, 2)}
    print(f"model: {model}; risk --ray on a local Ray instance, N={n:.0e}, chunk {chunk}")
    print(f"{'CPUs':>5s}{'ray.init s':>12s}{'first task s':>14s}{'run s':>9s}{'scen/s':>12s}")
    for k, r in runs.items():
        print(f"{k:5d}{r['init_s']:12.2f}{r['warm_s']:14.2f}{r['seconds']:9.2f}"
              f"{n / r['seconds']:12,.0f}")
    print(f"speed-up 2 vs 1 CPU: {runs[1]['seconds'] / runs[2]['seconds']:.2f}x "
          f"(goal >= 1.7x); same numbers: {runs[1]['digest'] == runs[2]['digest']}")


def vs_base(ref: str, model: str, n: int, chunk: int, rounds: int, tmp: Path) -> None:
    """This tree's ``estimate_risk`` against REF's, alternating, in one run."""
    import os

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", ref], check=True,
                            capture_output=True, text=True).stdout.strip()
    base = tmp / "base"
    base.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "stlsynth"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
    trees = {f"{ref} ({commit})": str(base), "this tree": str(ROOT)}
    args = ["--child", "stlsynth", "--model", model, "--n", str(n), "--chunk", str(chunk)]
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(rounds):
        for name, path in trees.items():
            env = {**os.environ, "PYTHONPATH": path}
            runs[name].append(_spawn(args, 1, env))
    print(f"model: {model}; one process, one torch thread; N={n:.0e}, chunk {chunk}; "
          f"best of {rounds} alternating rounds")
    rate, median = {}, {}
    for name, rs in runs.items():
        rates = sorted(n / r["cpu_s"] for r in rs)
        rate[name], median[name] = rates[-1], rates[len(rates) // 2]
        print(f"{name:28s}{rate[name]:12,.0f} scenarios per CPU-second, best (median "
              f"{median[name]:,.0f}; rounds: " + ", ".join(f"{n / r['cpu_s']:,.0f}" for r in rs)
              + ")")
    old, new = rate.values()
    m_old, m_new = median.values()
    digests = {r["digest"] for rs in runs.values() for r in rs}
    print(f"ratio this tree / {ref}: {new / old:.2f}x best, {m_new / m_old:.2f}x median; "
          f"bitwise the same risk numbers: {len(digests) == 1}")


def _spawn(args: list[str], threads: int, env: dict | None = None) -> dict:
    cmd = [sys.executable, __file__, "--threads", str(threads), *args]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="1e6")
    ap.add_argument("--big", default="1e7")
    ap.add_argument("--skip-big", action="store_true")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--chunk", type=int, default=65536)
    ap.add_argument("--model", default=None)
    ap.add_argument("--acc-n", default="1e8", help="N for the accumulator-only run")
    ap.add_argument("--child", choices=["stlsynth", "baseline", "accumulator", "ray"],
                    default=None)
    ap.add_argument("--ray-scaling", action="store_true", help="1 vs 2 Ray CPUs only")
    ap.add_argument("--compiled", action="store_true", help="eager vs torch.compile only")
    ap.add_argument("--ray-n", default="1e7")
    ap.add_argument("--base", default=None, help="a git ref: its estimate_risk vs this tree's")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds for --base")
    ap.add_argument("--ray-cpus", type=int, default=1)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    n = int(float(a.n))
    if a.child == "stlsynth":
        print(json.dumps(child_stlsynth(a.model, n, a.workers, a.chunk)))
        return
    if a.child == "baseline":
        print(json.dumps(child_baseline(a.model, n, a.chunk)))
        return
    if a.child == "accumulator":
        print(json.dumps(child_accumulator(n, a.chunk)))
        return
    if a.child == "ray":
        print(json.dumps(child_ray(a.model, n, a.ray_cpus, a.chunk)))
        return
    if a.compiled:
        with tempfile.TemporaryDirectory() as tmp:
            compiled_vs_eager(str(_model_path(a.model, Path(tmp))), n, a.chunk)
        return
    if a.base:
        with tempfile.TemporaryDirectory() as tmp:
            vs_base(a.base, str(_model_path(a.model, Path(tmp))), n, a.chunk, a.rounds,
                    Path(tmp))
        return
    if a.ray_scaling:
        with tempfile.TemporaryDirectory() as tmp:
            ray_scaling(str(_model_path(a.model, Path(tmp))), int(float(a.ray_n)), a.chunk)
        return

    with tempfile.TemporaryDirectory() as tmp:
        model = str(_model_path(a.model, Path(tmp)))
        common = ["--model", model, "--chunk", str(a.chunk)]
        ours = _spawn(["--child", "stlsynth", "--n", str(n), "--workers", str(a.workers),
                       *common], a.threads)
        base = _spawn(["--child", "baseline", "--n", str(n), *common], a.threads)
        big_n = int(float(a.big))
        big = None if a.skip_big else _spawn(["--child", "stlsynth", "--n", str(big_n),
                                              "--workers", str(a.workers), *common], a.threads)
        acc_n = int(float(a.acc_n))
        accu = None if a.skip_big else _spawn(["--child", "accumulator", "--n", str(acc_n),
                                               "--chunk", str(a.chunk)], a.threads)
    print(f"model: {model}; torch threads per process: {a.threads}; workers: {a.workers}")
    print(f"{'':28s}{'seconds':>10s}{'scen/s':>12s}{'peak RSS MB':>14s}")
    print(f"stlsynth risk, N={n:.0e}: {n / ours['cpu_s']:,.0f} scenarios per CPU-second "
          "(the per-core rate, insensitive to other jobs on the machine)")
    rows = [(f"stlsynth risk, N={n:.0e}", ours, n), (f"rollout+numpy+sort, N={n:.0e}", base, n)]
    if big is not None:
        rows.append((f"stlsynth risk, N={big_n:.0e}", big, big_n))
        rows.append((f"accumulator only, N={acc_n:.0e}", accu, acc_n))
    for name, r, count in rows:
        print(f"{name:28s}{r['seconds']:10.2f}{count / r['seconds']:12,.0f}{r['rss_mb']:14.0f}")
    print(f"speed ratio baseline/stlsynth at N={n:.0e}: {base['seconds'] / ours['seconds']:.2f}")
    worst = 0.0
    for b in BETAS:
        (v1, c1), (v2, c2) = ours["risk"][str(b)], base["risk"][str(b)]
        worst = max(worst, abs(v1 - v2), abs(c1 - c2))
        print(f"beta {b}: VaR {v1:.6f} vs {v2:.6f}; CVaR {c1:.6f} vs {c2:.6f}")
    print(f"largest VaR/CVaR difference between the two: {worst:.2e}")


if __name__ == "__main__":
    main()
