"""Smooth robustness (the paper's CBF) of specs/unicycle.stl, forward + backward, against a
hand-written torch version of the same function, measured in the same run.

    python benchmarks/bench_smooth.py [--quick] [--threads 2] [--repeat 5]

Gradients flow to the trajectories and to every CBF parameter (lambda, three betas), as in
training. Prints per batch size (1e4, 1e5; ``--quick``: 1e4) the median time of each, and
the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from handwritten import unicycle_barriers  # benchmarks/, on sys.path when run as a script

from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec import load_spec

SPEC = Path(__file__).resolve().parents[1] / "specs" / "unicycle.stl"


def hand_written(traj, lam, beta_or, beta1, beta2):
    """softmin(wavg(wavg_k b1, wavg_k b2), softmin_k b3_out) with squared weights."""
    eta = lam * lam + 1
    b1, b2, b3 = unicycle_barriers(traj)
    w1, w2, wo = beta1 ** 2, beta2 ** 2, beta_or ** 2
    reach1 = b1 @ (w1 / w1.sum())
    reach2 = b2 @ (w2 / w2.sum())
    wo = wo / wo.sum()
    reach = wo[0] * reach1 + wo[1] * reach2
    safe = -torch.logsumexp(-eta * b3, 1) / eta
    return -torch.logsumexp(-eta * torch.stack([reach, safe], 1), 1) / eta


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 1e4 trajectories")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    spec = load_spec(SPEC)
    cbf = SmoothCBF(spec, generator=torch.Generator().manual_seed(0))
    params = [cbf.lam, cbf.beta0_or, cbf.beta1_F, cbf.beta2_F]
    print(f"torch {torch.__version__}, {a.threads} threads, float32, forward + backward, "
          f"median of {a.repeat}")
    gen = torch.Generator().manual_seed(0)
    for n in [10_000] if a.quick else [10_000, 100_000]:
        traj = (torch.rand(n, spec.horizon + 1, len(spec.states), generator=gen) * 10
                ).requires_grad_()
        torch.testing.assert_close(cbf(traj), hand_written(traj, *params))

        def ours(traj=traj):
            cbf(traj).sum().backward()

        def hand(traj=traj):
            hand_written(traj, *params).sum().backward()

        variants = {"stlsynth": ours, "hand-written": hand}
        times: dict[str, list[float]] = {k: [] for k in variants}
        for fn in variants.values():
            fn()
        for _ in range(a.repeat):
            for name, fn in variants.items():
                t = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t)
        med = {k: statistics.median(v) for k, v in times.items()}
        cells = "  ".join(f"{k} {v * 1e3:8.2f} ms" for k, v in med.items())
        print(f"N={n:>8,}  {cells}  ratio {med['stlsynth'] / med['hand-written']:.2f}")


if __name__ == "__main__":
    main()
