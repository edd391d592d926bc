"""Milliseconds per training iteration on the unicycle (batch 60), stlsynth's loop against a
plain eager loop with ``torch.func.vmap(grad)`` per-sample gradients, in the same run, and
the projected time of 40000 iterations (the paper's budget; it took 1048 s).

    python benchmarks/bench_train.py [--iters 2000] [--baseline-iters 200] [--threads 1]

stlsynth's loop is :func:`stlsynth.train.train` itself (validation every 100 iterations
included); the compile time (once per process, cached on disk by the compiler) is reported
apart. The baseline computes the same per-sample gradients with vmap(grad) over a
single-trajectory function, then the same max-norm selection, Adam candidates and
switching rule, eagerly.
"""

from __future__ import annotations

import argparse
import time

import torch

from stlsynth.spec import load_spec
from stlsynth.train import Problem, make_options, switching_rule, train


def vmap_baseline(spec, iters: int, batch: int) -> float:
    """Seconds per iteration of the plain eager vmap(grad) loop."""
    prob = Problem(spec, make_options(spec, "paper", compile=False, batch=batch))
    o = prob.opts
    P = prob.theta_layout.size
    theta = prob.theta_layout.flatten(dict(prob.controller.named_parameters()))
    phi = prob.phi_layout.flatten(dict(prob.cbf.named_parameters()))
    m1, v1 = torch.zeros(P), torch.zeros(P)
    m2, v2 = torch.zeros(P + len(phi)), torch.zeros(P + len(phi))

    def single(th, ph, x, p, which):
        perf, J, _ = prob.evaluate(th[None], ph[None], x[None], {k: v[None] for k, v in
                                                                 p.items()})
        return (perf if which == 0 else J)[0]

    g_perf = torch.func.vmap(torch.func.grad(lambda t, f, x, p: single(t, f, x, p, 0)),
                             in_dims=(None, None, 0, 0))
    g_stl = torch.func.vmap(torch.func.grad(lambda t, f, x, p: single(t, f, x, p, 1),
                                            argnums=(0, 1)), in_dims=(None, None, 0, 0))
    b1, b2 = o.betas
    t0 = time.perf_counter()
    for _ in range(iters):
        x0, p = prob.draw(batch)
        G1 = g_perf(theta, phi, x0, p)
        G2 = torch.cat(g_stl(theta, phi, x0, p), 1)
        d1 = G1[G1.norm(dim=1).argmax()]
        d2 = G2[G2.norm(dim=1).argmax()]
        m1, v1 = b1 * m1 + (1 - b1) * d1, b2 * v1 + (1 - b2) * d1 * d1
        m2, v2 = b1 * m2 + (1 - b1) * d2, b2 * v2 + (1 - b2) * d2 * d2
        s1, s2 = m1 / torch.sqrt(v1 + o.eps), m2 / torch.sqrt(v2 + o.eps)
        xd, pd = prob.draw(1)
        with torch.no_grad():
            j0 = prob.evaluate(theta[None], phi[None], xd, pd)[1][0]
            j1 = prob.evaluate((theta + o.lr * s1)[None], phi[None], xd, pd)[1][0]
        branch = int(switching_rule(j0, j1, o.rho))
        if branch == 0:
            theta = theta + o.lr * s1
        elif branch == 1:
            theta, phi = theta + o.lr * s2[:P], phi + o.lr * s2[P:]
        else:
            theta = theta + o.lr / o.tau * s1
    return (time.perf_counter() - t0) / iters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--baseline-iters", type=int, default=200)
    ap.add_argument("--batch", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    spec = load_spec("specs/unicycle.stl")
    common = dict(batch=args.batch, validation_samples=0, seed=0)

    t = time.perf_counter()
    train(spec, iters=1, compile=True, **common)
    compile_s = time.perf_counter() - t
    rows = []
    r = train(spec, iters=args.iters, compile=True, **common)
    rows.append(("stlsynth train, torch.compile", r.runtime_s / args.iters))
    n_eager = max(args.iters // 10, 50)
    r = train(spec, iters=n_eager, compile=False, **common)
    rows.append(("stlsynth train, eager", r.runtime_s / n_eager))
    rows.append(("plain eager loop, vmap(grad)", vmap_baseline(spec, args.baseline_iters,
                                                               args.batch)))
    base = rows[-1][1]
    print(f"unicycle, batch {args.batch}, {args.threads} thread(s), torch {torch.__version__}")
    print(f"one-off compile (this process, on-disk cache as found): {compile_s:.1f} s")
    print(f"{'loop':34s} {'ms/iter':>9s} {'x faster':>9s} {'40000 iters':>12s}")
    for name, sec in rows:
        print(f"{name:34s} {sec * 1e3:9.2f} {base / sec:9.1f} {sec * 40000:10.0f} s")


if __name__ == "__main__":
    main()
