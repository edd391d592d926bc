"""Rollout speed: simulation of many scenarios (risk's hot path) and per-sample gradients
(training's hot path), each against a baseline measured in the same run.

    python benchmarks/bench_rollout.py [--n 1000000] [--threads 2] [--repeat 3]

* simulate: ``simulate_chunks`` (sampling + rollout, chunks of 2^16) against one rollout of
  the same scenarios with a plain ``nn.Sequential`` fed ``cat([x, k])`` (the naive form).
* per-sample gradients, 60 scenarios x 20 steps: expanded parameters and one backward pass
  against ``torch.func.vmap(grad(...))`` of a single-sample loss.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from torch import nn

from stlsynth.dynamics.registry import make
from stlsynth.rollout import rollout, simulate_chunks
from stlsynth.sampling import sample_scenarios
from stlsynth.simulate import fresh_controller
from stlsynth.spec import load_spec

SPECS = Path(__file__).resolve().parents[1] / "specs"


def _median(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _naive(ctrl, dyn, x0, p, horizon):
    seq = nn.Sequential(*[m for layer in ctrl.layers for m in (layer, nn.Tanh())][:-1])
    xs = [x0]
    x = x0
    for k in range(horizon):
        raw = seq(torch.cat((x, torch.full((x.shape[0], 1), float(k))), 1))
        x = dyn.step(x, dyn.bound(raw), p, k)
        xs.append(x)
    return torch.stack(xs, 1)


def main() -> None:
    """Parse options and run both problems."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} threads, N = {a.n:.0e}, median of {a.repeat}")
    for name in ("unicycle", "quadrotor"):
        bench(name, a)


def bench(name: str, a: argparse.Namespace) -> None:
    """Both comparisons for one built-in problem."""
    spec = load_spec(SPECS / f"{name}.stl")
    dyn = make(spec.dynamics)
    ctrl = fresh_controller(dyn)

    def ours():
        for _ in simulate_chunks(spec, dyn, ctrl, a.n):
            pass

    def naive():
        x0, p = sample_scenarios(spec, dyn, 0, a.n)
        with torch.no_grad():
            _naive(ctrl, dyn, x0, p, spec.horizon)

    t_ours, t_naive = _median(ours, a.repeat), _median(naive, a.repeat)
    print(f"{name:9s} simulate {a.n:.0e}: simulate_chunks {t_ours:6.2f} s | naive one-shot "
          f"{t_naive:6.2f} s | speed-up x{t_naive / t_ours:.2f}")

    x0, p = sample_scenarios(spec, dyn, 0, 60)

    def expanded():
        cp = ctrl.expanded_params(60)
        loss = rollout(dyn, ctrl, x0, p, spec.horizon, cp)[:, 1:, 0].sum()
        torch.autograd.grad(loss, list(cp.values()))

    names = [n for n, _ in ctrl.named_parameters()]
    params = {n: q.detach() for n, q in ctrl.named_parameters()}

    def one(ps, x, d):
        traj = rollout(dyn, ctrl, x[None], {"delta": d[None]}, spec.horizon, ps)
        return traj[0, 1:, 0].sum()

    g = torch.func.vmap(torch.func.grad(one), in_dims=(None, 0, 0))

    def vmapped():
        g(params, x0, p["delta"])

    t_e, t_v = _median(expanded, 5 * a.repeat), _median(vmapped, 5 * a.repeat)
    print(f"{name:9s} per-sample grads 60x{spec.horizon}: expanded {t_e * 1e3:6.1f} ms | "
          f"vmap(grad) {t_v * 1e3:6.1f} ms | speed-up x{t_v / t_e:.2f}  ({len(names)} tensors)")


if __name__ == "__main__":
    main()
