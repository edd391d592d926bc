"""Exact robustness of specs/unicycle.stl, lowered from the AST, against a hand-written
vectorised torch expression of the same formula, measured in the same run.

    python benchmarks/bench_robustness.py [--quick] [--compile] [--threads 2] [--repeat 3]

Prints, per batch size (1e4, 1e5, 1e6; ``--quick``: 1e4, 1e5), the median time of each,
their ratio and the peak extra resident memory during one call relative to the input array
(RSS sampled from /proc every millisecond by a thread, since tracemalloc cannot see torch).
``--compile`` adds both under ``torch.compile`` (the compile itself is not timed).
"""

from __future__ import annotations

import argparse
import ctypes
import statistics
import threading
import time
from pathlib import Path

import torch
from handwritten import unicycle_barriers  # benchmarks/, on sys.path when run as a script

from stlsynth.semantics.exact import exact_robustness
from stlsynth.spec import load_spec

SPEC = Path(__file__).resolve().parents[1] / "specs" / "unicycle.stl"


def hand_written(traj: torch.Tensor) -> torch.Tensor:
    """min(max(max_{k=1..10} b1, max_{k=1..10} b2), min_{k=1..20} b3_out) (REFERENCE.md)."""
    b1, b2, b3 = unicycle_barriers(traj)
    return torch.minimum(torch.maximum(b1.amax(1), b2.amax(1)), b3.amin(1))


def _fixed_mmap_threshold() -> None:
    """Make glibc return big freed blocks to the OS at once (a fixed mmap threshold), so
    RSS growth during a call reflects that call's own peak."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 16)  # M_MMAP_THRESHOLD = 64 KiB
    except OSError:
        pass


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def peak_extra_memory(fn, arg) -> int:
    """Largest RSS increase (bytes) seen while ``fn(arg)`` runs (result kept alive)."""
    base, peak, done = _rss(), [0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], _rss() - base)
            time.sleep(0.001)

    th = threading.Thread(target=sample)
    th.start()
    out = fn(arg)
    peak[0] = max(peak[0], _rss() - base)
    done.set()
    th.join()
    del out
    return peak[0]


def median_times(variants, arg, repeat: int) -> dict[str, float]:
    """Median seconds per variant, measured round-robin (fair under a varying load)."""
    times: dict[str, list[float]] = {name: [] for name, _ in variants}
    for _, fn in variants:
        fn(arg)  # warm-up (and compile)
    for _ in range(repeat):
        for name, fn in variants:
            t = time.perf_counter()
            fn(arg)
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(ts) for name, ts in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 1e4 and 1e5 trajectories")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile paths")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    _fixed_mmap_threshold()
    spec = load_spec(SPEC)
    ours = exact_robustness(spec)
    variants = [("stlsynth", ours), ("hand-written", hand_written)]
    if a.compile:
        variants += [("stlsynth compiled", exact_robustness(spec, compile=True)),
                     ("hand compiled", torch.compile(hand_written, dynamic=False))]
    sizes = [10_000, 100_000] if a.quick else [10_000, 100_000, 1_000_000]
    print(f"torch {torch.__version__}, {a.threads} threads, float32, median of {a.repeat}")
    print(f"formula: {spec.source.strip().splitlines()[-1].strip()}")
    gen = torch.Generator().manual_seed(0)
    for n in sizes:
        traj = torch.rand(n, spec.horizon + 1, len(spec.states), generator=gen) * 10
        torch.testing.assert_close(ours(traj), hand_written(traj))
        times = median_times(variants, traj, a.repeat)
        mem = peak_extra_memory(ours, traj) / traj.nbytes
        hand_mem = peak_extra_memory(hand_written, traj) / traj.nbytes
        cells = "  ".join(f"{name} {t * 1e3:8.2f} ms" for name, t in times.items())
        ratio = times["stlsynth"] / times["hand-written"]
        extra = ""
        if a.compile:
            extra = (f"  compiled ratio "
                     f"{times['stlsynth compiled'] / times['hand compiled']:.2f}")
        print(f"N={n:>9,}  {cells}  ratio {ratio:.2f}{extra}  "
              f"peak extra memory {mem:.2f}x input (hand-written {hand_mem:.2f}x)")


if __name__ == "__main__":
    main()
