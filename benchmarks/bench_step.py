"""The default training step of suite problems against an earlier revision's smooth
semantics, in the same run.

    python benchmarks/bench_step.py [--against 7223f60] [--problems door_puzzle,patrol]
                                    [--reps 6] [--models DIR] [--json out.json]

For each problem (a name of ``benchmarks/suite.py``'s table, with its rho) the default
options' ``tail`` step (batch 1000, one plain backward pass) is built twice: once as it is,
once with the smooth CBF module of ``--against`` (``git show REV:stlsynth/semantics/
smooth.py``, imported beside this checkout's other modules, loaded with the same parameter
values). Both steps take the same arguments; they are timed round-robin (``--reps`` rounds
of three steps each, medians), and the largest difference of their outputs is printed, so
a speed-up that changed the numbers beyond rounding shows (also relative to each output's
largest entry: Adam's second moment holds squared gradients, large in absolute terms).
The step is taken at the first iterate (an untrained controller, whose trajectories may fly
far away) and, with ``--models DIR``, also at a trained one:
``DIR/<problem>__default__s0.pt`` (a suite run's model file), whose trajectories are what
most of a training run sees. Needs git (a checkout). One thread; numbers are of this
machine and this run only.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import suite  # benchmarks/suite.py: the problems and their rho
import torch

from stlsynth.modelfile import load_model
from stlsynth.spec import load_spec
from stlsynth.train.method import make_step
from stlsynth.train.options import make_options
from stlsynth.train.problem import Problem

ROOT = Path(__file__).resolve().parents[1]
#: The last revision before the operands-first and/or reductions.
BEFORE = "7223f60"


def smooth_at(rev: str):
    """The ``stlsynth.semantics.smooth`` module of git revision ``rev``, as a separate module."""
    text = subprocess.run(["git", "show", f"{rev}:stlsynth/semantics/smooth.py"], cwd=ROOT,
                          check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"smooth_{rev}.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(f"smooth_{rev}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load_trained(prob: Problem, model: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The flat parameters of a trained model file, in ``prob``'s layout (its input
    normalisation dropped: a model file holds the plain controller)."""
    m = load_model(model)
    prob.controller.load_state_dict(m.controller.state_dict())
    prob.cbf.load_state_dict(m.cbf.state_dict())
    prob.in_shift = prob.in_scale = None
    theta = prob.theta_layout.flatten(dict(prob.controller.named_parameters())).detach()
    return theta, prob.phi_layout.flatten(dict(prob.cbf.named_parameters())).detach()


def step_args(theta: torch.Tensor, phi: torch.Tensor, x0: torch.Tensor, p: dict) -> tuple:
    """The arguments of a default training step (:func:`make_step`) at the flat parameters
    ``theta [P]``, ``phi [Q]`` on the batch ``x0 [N, n]``, ``p {name: [N]}``: zero optimiser
    moments, unit step scales, the batch's first scenario as the validation one."""
    P, Q = theta.numel(), phi.numel()
    zeros = [torch.zeros(n, dtype=theta.dtype) for n in (P, P, P + Q, P + Q)]
    return (theta, phi, *zeros, torch.tensor(1.0), torch.tensor(1.0), x0, p, x0[:1],
            {k: v[:1] for k, v in p.items()})


def bench(name: str, old_smooth, reps: int, model: Path | None = None) -> dict:
    """Median ms per step of both, and the largest output difference, at the first iterate
    or (``model``) a trained one."""
    path, rho, _ = suite.ALL_PROBLEMS[name]
    spec = load_spec(path)
    opts = make_options(spec, None, rho=rho)
    now = Problem(spec, opts)
    then = Problem(spec, opts)
    if model is not None:
        theta, phi = _load_trained(now, model)
        _load_trained(then, model)
    else:
        theta, phi = now.initial_flat(0)
    old = old_smooth.SmoothCBF(spec, lam_init=opts.lam_init, beta_init=opts.beta_init,
                               **then.cbf_config)
    old.load_state_dict(then.cbf.state_dict())
    then.cbf = old
    steps = {"now": make_step(now), "before": make_step(then)}
    args = step_args(theta, phi, *now.draw(opts.batch))
    outs = {k: s(*args) for k, s in steps.items()}
    pairs = list(zip(outs["now"][:6], outs["before"][:6], strict=True))
    diff = max(float((a - b).abs().max()) for a, b in pairs)
    # each output's largest difference over its largest entry: the second moment v holds
    # squared gradients (1e6 where a gradient is 1e3), whose float32 ulp is 0.06
    rel = max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) for a, b in pairs)
    times: dict[str, list[float]] = {k: [] for k in steps}
    for _ in range(reps):
        for k, s in steps.items():
            t0 = time.perf_counter()
            for _ in range(3):
                s(*args)
            times[k].append((time.perf_counter() - t0) / 3 * 1000)
    now_ms, before_ms = statistics.median(times["now"]), statistics.median(times["before"])
    return {"problem": name, "horizon": spec.horizon, "iterate": "trained" if model else "first",
            "ms_now": now_ms, "ms_before": before_ms,
            "speedup": before_ms / now_ms, "max_abs_diff": diff, "max_rel_diff": rel}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default=BEFORE, help="git revision of the baseline")
    ap.add_argument("--problems", default="di_reach_avoid,di_two_goals,door_puzzle,"
                    "multitarget,stepping_stones,sequencing,patrol,quadrotor_gate")
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--models", type=Path, help="also time the step at DIR/<problem>"
                    "__default__s0.pt's parameters (a trained iterate)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(1)
    old = smooth_at(a.against)
    rows = []
    print(f"training step (batch 1000, 1 thread): this checkout vs smooth.py of {a.against}")
    for name in a.problems.split(","):
        models = [None]
        if a.models is not None and (a.models / f"{name}__default__s0.pt").exists():
            models.append(a.models / f"{name}__default__s0.pt")
        for model in models:
            r = bench(name, old, a.reps, model)
            rows.append(r)
            print(f"{name:>22}  H={r['horizon']:<4} {r['iterate']:>7}  now {r['ms_now']:7.1f} ms"
                  f"   before {r['ms_before']:7.1f} ms   {r['speedup']:.2f}x   max|diff| "
                  f"{r['max_abs_diff']:.1e} (relative {r['max_rel_diff']:.1e})", flush=True)
    if a.json:
        a.json.write_text(json.dumps({"against": a.against, "rows": rows}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
