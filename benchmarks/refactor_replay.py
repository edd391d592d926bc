"""Bit-for-bit replay of the trainer: a handful of short runs that exercise every path of
``stlsynth.train`` (multi-start with random and plan warm starts, the escalation, the
robustness-first phase, keep-best and keep-last, the four methods, a resume from a
mid-run checkpoint), each recorded as a hash of the returned parameters, of the log
records and the key metrics. A refactor of the trainer must reproduce the baseline file
exactly.

    python benchmarks/refactor_replay.py --out NEW.json [--compare BASELINE.json] [--only NAME]

Exit status 1 when ``--compare`` finds a difference (each differing run is printed).
Every run uses ``threads=1``; the whole replay takes a few CPU-minutes. Runs are short
and their numbers mean nothing as results: only their identity counts.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "benchmarks" / "suite"

#: Options every run shares: small validation and certification (the paths, not the
#: numbers, are what the replay checks).
_SMALL = dict(threads=1, val_samples=200, validation_samples=500, certify_samples=1000,
              plan_iters=60, plan_population=64)

#: name -> (spec file, options). Comments: the path each run is there for.
RUNS: dict[str, tuple[Path, dict]] = {
    # multi-start with plans (the first candidate misses rho), robustness-first, keep-best
    "plan_multistart": (SUITE / "di_reach_avoid.stl",
                        dict(rho=0.05, iters=240, restarts=3, restart_iters=40, val_every=20,
                             batch=200, beta=0.95)),
    # random warm start, keep-last, no robustness-first, constant schedule, cvar tail
    "random_keep_last": (SUITE / "di_reach_avoid.stl",
                         dict(rho=0.05, iters=200, restarts=2, restart_iters=40, val_every=25,
                              batch=200, beta=0.95, warm_start="random", keep_best=False,
                              robustness_first=False, lr_schedule="constant",
                              tail_set="cvar")),
    # the escalated second round (no candidate meets rho, eta below A / ceiling)
    "escalation": (SUITE / "di_two_goals.stl",
                   dict(rho=0.05, iters=160, restarts=2, restart_iters=30, val_every=30,
                        batch=200, beta=0.95, plan_milp="off")),
    # a single start, fixed batch, moment resets
    "single_fixed": (SUITE / "di_dwell.stl",
                     dict(rho=0.05, iters=150, restarts=1, val_every=50, batch=100,
                          beta=0.9, fresh_batch=False, reset_every=60, robustness_weight=0.5)),
    "paper": (ROOT / "specs" / "unicycle.stl",
              dict(rho=0.3, method="paper", iters=200, restarts=2, restart_iters=50,
                   val_every=50, compile=False, batch=20)),
    "paper_preset": (ROOT / "specs" / "unicycle.stl",
                     dict(preset="paper", iters=150, val_every=50, compile=False)),
    "lagrangian": (ROOT / "specs" / "unicycle.stl",
                   dict(rho=0.3, method="lagrangian", iters=150, restarts=1, val_every=50,
                        compile=False, batch=20, decide="mean")),
    "primal_dual": (ROOT / "specs" / "unicycle.stl",
                    dict(rho=0.3, method="primal-dual", iters=150, restarts=1, val_every=50,
                         compile=False, batch=20)),
}
#: Runs repeated as resume: (run, checkpoint period, more than half the run so one
#: checkpoint is written): the run is trained once more with that checkpoint, which is
#: then resumed to the end; its parameters and certificate must equal the uninterrupted
#: run's (its multi-start record lacks the plans' robustness, which a resume does not
#: recompute).
RESUMES = {"plan_multistart": 130, "escalation": 130, "paper": 120}


def _hash_tensors(named: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(named):
        t = named[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(t.dtype).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def _plain(x):
    """JSON-safe, floats as their repr (bit-exact comparison)."""
    if isinstance(x, float):
        return repr(x)
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def _record(result) -> dict:
    m = result.metrics
    hist = [{k: v for k, v in r.items() if k != "time_s"} for r in result.history]
    cert = m.get("certificate") or {}
    keep = ("E_performance", "E_J", "E_robustness", "satisfied", "multiplier", "iterations",
            "best_iteration", "first_feasible_iteration", "multistart")
    return {"controller": _hash_tensors(dict(result.controller.state_dict())),
            "cbf": _hash_tensors(dict(result.cbf.state_dict())),
            "history": hashlib.sha256(json.dumps(_plain(hist), sort_keys=True).encode())
            .hexdigest()[:16],
            "branches": result.branches,
            "metrics": _plain({k: m.get(k) for k in keep}),
            "certificate": _plain({k: cert.get(k) for k in ("holds", "bound", "samples")})}


def run_one(name: str, resume_at: int | None = None) -> dict:
    from dataclasses import fields

    from stlsynth.spec import load_spec
    from stlsynth.train import TrainOptions, train

    path, opts = RUNS[name]
    opts = dict(_SMALL, **opts)
    if "early_stop" in {f.name for f in fields(TrainOptions)}:
        opts["early_stop"] = 0  # the replay is of the runs before the early stop existed
    spec = load_spec(path)
    t0 = time.perf_counter()
    if resume_at is None:
        res = train(spec, **opts)
    else:
        with tempfile.TemporaryDirectory() as d:
            ck = Path(d) / "ck.pt"
            train(spec, checkpoint=ck, checkpoint_every=resume_at, **opts)
            res = train(spec, resume=ck)
    rec = _record(res)
    rec["wall_s"] = round(time.perf_counter() - t0, 1)
    return rec


def _within(new, ref) -> bool:
    """``new`` equals ``ref`` on every key ``ref`` has (dicts compared recursively): a
    record may gain keys (a new field of the multi-start record) without the runs
    differing; every value the baseline recorded must be the same."""
    if isinstance(ref, dict):
        return isinstance(new, dict) and all(k in new and _within(new[k], v)
                                             for k, v in ref.items())
    return new == ref


def _added(ref, new, path: str = "") -> list[str]:
    """The dotted keys ``new`` has and ``ref`` lacks."""
    if not isinstance(ref, dict) or not isinstance(new, dict):
        return []
    out = []
    for k, v in new.items():
        name = f"{path}{k}"
        out += [name] if k not in ref else _added(ref[k], v, name + ".")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--only", action="append", help="run only these (repeatable)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    names = [(n, None) for n in RUNS] + [(n, at) for n, at in RESUMES.items()]
    if a.only:
        names = [(n, at) for n, at in names if n in a.only]
    out: dict[str, dict] = {}
    for n, at in names:
        key = n if at is None else f"{n}@resume{at}"
        out[key] = run_one(n, at)
        print(f"{key}: {out[key]['controller']} {out[key]['wall_s']} s", flush=True)
    a.out.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    if a.compare is None:
        return 0
    base = json.loads(a.compare.read_text())
    bad = 0
    for key, rec in out.items():
        ref = base.get(key)
        added = sorted(_added(ref, rec)) if ref is not None else []
        same = ref is not None and all(_within(rec[k], ref[k]) for k in ref if k != "wall_s")
        print(f"{key}: {'identical' if same else 'DIFFERENT'}"
              + (f" (record keys added since the baseline: {', '.join(added)})" if added
                 else ""))
        bad += not same
        if "@resume" in key:
            whole = out.get(key.split("@")[0]) or base[key.split("@")[0]]
            ok = all(rec[k] == whole[k] for k in ("controller", "cbf", "certificate"))
            print(f"{key}: {'equals' if ok else 'DIFFERS FROM'} the uninterrupted run")
            bad += not ok
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
