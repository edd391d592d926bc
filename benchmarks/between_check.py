"""Does a controller's path cross what its spec avoids between two steps? (issue 30)

A check independent of the STL semantics: it reads the boxes out of the spec's formula (a
top-level ``G[0,H]`` over ``!Box`` conjuncts: boxes the whole path must avoid; over a
disjunction of boxes: a union the whole path must stay in), simulates fresh scenarios with
the model's controller step by step, and samples every segment densely with the plugin's
intermediate states under the held control (straight lines for a plugin without them).
It counts the trajectories whose sampled path is strictly inside an avoided box (or strictly
outside every box of a kept-in union), at a step and anywhere on the path.

    python benchmarks/between_check.py MODEL.pt [MODEL2.pt ...] [--n 10000] [--dense 50]
        [--seed 424242] [--json out.json]

A box is a conjunction of four comparisons of two states with numbers,
``x >= a & x <= b & y >= c & y <= d`` (named formulas are inlined by the checker); a spec
with none is reported as such.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from stlsynth.dynamics.base import intermediate_states  # noqa: E402
from stlsynth.modelfile import load_model  # noqa: E402
from stlsynth.sampling import sample_scenarios  # noqa: E402
from stlsynth.spec import ast  # noqa: E402

Box = dict[str, tuple[float, float]]  # state name -> (lo, hi)


def _number(e) -> float | None:
    if isinstance(e, ast.Num):
        return float(e.value)
    if isinstance(e, ast.Neg) and isinstance(e.arg, ast.Num):
        return -float(e.arg.value)
    return None


def box_of(f) -> Box | None:
    """``x >= a & x <= b & ...`` (every state bounded on both sides) -> {state: (a, b)}."""
    if not isinstance(f, ast.And):
        return None
    lo: dict[str, float] = {}
    hi: dict[str, float] = {}
    for c in f.args:
        if not (isinstance(c, ast.Compare) and isinstance(c.left, ast.Name)):
            return None
        v = _number(c.right)
        if v is None:
            return None
        (lo if c.op in (">", ">=") else hi)[c.left.id] = v
    if not lo or set(lo) != set(hi):
        return None
    return {k: (lo[k], hi[k]) for k in lo}


def _conjuncts(f) -> list:
    return [a for c in f.args for a in _conjuncts(c)] if isinstance(f, ast.And) else [f]


def geometry(spec) -> tuple[list[Box], list[list[Box]]]:
    """``(avoided boxes, kept-in unions)`` of the conjuncts ``G[0,H] ...`` of the formula."""
    avoid: list[Box] = []
    keep: list[list[Box]] = []
    for c in _conjuncts(spec.formula):
        if not (isinstance(c, ast.Always) and c.a == 0 and c.b >= spec.horizon):
            continue
        for item in _conjuncts(c.arg):
            if isinstance(item, ast.Not) and (b := box_of(item.arg)) is not None:
                avoid.append(b)
            elif isinstance(item, ast.Or):
                union = [box_of(a) for a in item.args]
                if union and all(u is not None for u in union):
                    keep.append(union)
    return avoid, keep


def _inside(states: torch.Tensor, box: Box, index: dict[str, int]) -> torch.Tensor:
    """Strictly inside ``box``: ``states [..., n] -> bool [...]``."""
    ok = torch.ones(states.shape[:-1], dtype=torch.bool)
    for name, (lo, hi) in box.items():
        v = states[..., index[name]]
        ok &= (v > lo) & (v < hi)
    return ok


def check(model_path: Path, n: int, dense: int, seed: int) -> dict:
    """Simulate ``n`` scenarios of a model and count the trajectories that break the spec's
    avoided boxes / kept-in unions at a step, and anywhere on the densely sampled path."""
    model = load_model(model_path)
    spec, dyn, ctrl = model.spec, model.dynamics, model.controller.double()
    avoid, keep = geometry(spec)
    index = spec.state_index
    x, p = sample_scenarios(spec, dyn, 0, n, seed=seed, dtype=torch.float64)
    bad_step = torch.zeros(n, dtype=torch.bool)
    bad_path = torch.zeros(n, dtype=torch.bool)

    def judge(states: torch.Tensor) -> torch.Tensor:
        hit = torch.zeros(states.shape[0], dtype=torch.bool)
        for b in avoid:
            hit |= _inside(states, b, index)
        for union in keep:
            in_any = torch.zeros(states.shape[0], dtype=torch.bool)
            for b in union:   # a kept-in union: outside means outside every closed box
                closed = torch.ones(states.shape[0], dtype=torch.bool)
                for name, (lo, hi) in b.items():
                    v = states[:, index[name]]
                    closed &= (v >= lo) & (v <= hi)
                in_any |= closed
            hit |= ~in_any
        return hit

    with torch.no_grad():
        bad_step |= judge(x)
        for k in range(spec.horizon):
            u = dyn.bound(ctrl(x, k))
            nxt = dyn.step(x, u, p, k)
            for s in intermediate_states(dyn, x, u, p, k, dense, nxt):
                bad_path |= judge(s)
            bad_step |= judge(nxt)
            x = nxt
    bad_path |= bad_step
    return {"model": str(model_path), "spec": spec.filename, "substeps": spec.substeps,
            "n": n, "seed": seed, "states_per_step": dense,
            "intermediate_states": ("plugin substates()" if hasattr(dyn, "substates")
                                    else "straight lines"),
            "avoided_boxes": len(avoid), "kept_in_unions": len(keep),
            "entering_at_a_step": int(bad_step.sum()),
            "entering_on_the_path": int(bad_path.sum()),
            "entering_only_between_steps": int((bad_path & ~bad_step).sum())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--dense", type=int, default=50, help="states sampled per step")
    ap.add_argument("--seed", type=int, default=424_242)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = [check(m, a.n, a.dense, a.seed) for m in a.models]
    for r in rows:
        print(f"{r['model']}: substeps {r['substeps']}, {r['avoided_boxes']} avoided box(es), "
              f"{r['kept_in_unions']} kept-in union(s); of {r['n']} trajectories "
              f"{r['entering_at_a_step']} break them at a step, {r['entering_on_the_path']} on "
              f"the path ({r['states_per_step']} states per step, {r['intermediate_states']}), "
              f"{r['entering_only_between_steps']} only between steps")
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
