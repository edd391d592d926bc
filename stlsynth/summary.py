"""A checked spec as plain data, for ``stlsynth check`` (table or ``--json``). No torch.

It lives above the spec layer because it also reports what the dynamics plugin and the
smooth CBF's parameter layout say; the spec layer imports neither."""

from __future__ import annotations

import math

from stlsynth.spec.model import BallSet, BoxSet, Spec
from stlsynth.spec.printer import format_expr, format_formula, format_number


def describe_init(item: BoxSet | BallSet, digits: int | None = None) -> str:
    """``x in [0.6, 1.4], y = 0`` or ``ball(x, y) center [0, 0] radius 0.5``; numbers exact
    (they read back as spec text) unless ``digits`` significant digits are asked for."""
    def num(v: float) -> str:
        return format_number(v) if digits is None else f"{v:.{digits}g}"

    if isinstance(item, BoxSet):
        return ", ".join(
            f"{n} = {num(lo)}" if lo == hi else f"{n} in [{num(lo)}, {num(hi)}]"
            for n, lo, hi in zip(item.names, item.lo, item.hi, strict=True))
    kind = "sphere" if item.surface else "ball"
    center = ", ".join(num(c) for c in item.center)
    return f"{kind}({', '.join(item.names)}) center [{center}] radius {num(item.radius)}"


def _init_data(item: BoxSet | BallSet) -> dict:
    if isinstance(item, BoxSet):
        data = {"kind": "box", "names": list(item.names), "lo": list(item.lo),
                "hi": list(item.hi)}
    else:
        data = {"kind": "sphere" if item.surface else "ball", "names": list(item.names),
                "center": list(item.center), "radius": item.radius}
    return {"text": describe_init(item), "short": describe_init(item, 6), **data}


def substeps_text(spec: Spec, plugin=None) -> str:
    """Where a spec's ``substeps K`` intermediate states come from, in one sentence:
    ``plugin`` (a class or instance; looked up from the spec when None) gives them with
    its ``substates`` method, or they lie on straight lines between the steps."""
    from stlsynth.dynamics.base import has_substates

    K = spec.substeps
    judged = f"every predicate judged also at {K - 1} intermediate states per step"
    if spec.dynamics is None:
        return f"{judged}, on straight lines between the recorded steps"
    if plugin is None:
        from pathlib import Path

        from stlsynth.dynamics.registry import lookup

        plugin = lookup(spec.dynamics, Path(spec.filename).parent if spec.filename else None)
    if has_substates(plugin):
        return f"{judged}, from the plugin's substates() (the held control)"
    return (f"{judged}, by linear interpolation between the steps (the plugin has no "
            "substates() method; docs/dynamics.md, \"Between the steps\")")


def spec_summary(spec: Spec) -> dict:
    """Everything ``stlsynth check`` reports, as JSON-ready data.

    Keys: file, dynamics, states, controls, horizon, needed_steps, formula (named formulas
    written out), formula_named (with their names), formulas (name -> body, with the names
    of the formulas it uses),
    robustness_ceiling (no trajectory's robustness exceeds it; None: unbounded),
    ceiling_set_by (the sub-formula that sets it), regions, init
    ([{text, short, kind, names, lo/hi or center/radius}]),
    params, fixed_params, default_params (plugin parameters the spec leaves at their
    nominal value), reward, weights, required_rho (the spec's ``require rho``, or None),
    cbf_layout ([{name, size, description}]), n_beta, n_cbf_params; with a ``substeps K``
    line also substeps ({count, path}).
    """
    from stlsynth.semantics.layout import cbf_layout
    from stlsynth.spec import nnf
    from stlsynth.spec.ceiling import ceiling_and_source

    controls: list[str] = []
    defaults: dict[str, float] = {}
    if spec.dynamics is not None:
        from pathlib import Path

        from stlsynth.dynamics.registry import lookup

        base = Path(spec.filename).parent if spec.filename else None
        cls = lookup(spec.dynamics, base)
        controls = list(cls.control_names)
        named = {p.name for p in spec.params} | set(spec.fixed_params)
        defaults = {k: v.default for k, v in cls.params.items() if k not in named}
    layout = [{"name": n, "size": s, "description": d}
              for n, s, d in cbf_layout(spec, with_names=True)]
    reward = None
    if spec.reward is not None:
        r = spec.reward
        reward = {"expr": format_expr(r.expr), "discount": r.discount, "start": r.start,
                  "end": r.end}
    top, source = ceiling_and_source(nnf.resolve(spec))
    extra = ({"substeps": {"count": spec.substeps, "path": substeps_text(spec)}}
             if spec.substeps > 1 else {})
    return {
        "file": spec.filename,
        "dynamics": spec.dynamics,
        "states": list(spec.states),
        "controls": controls,
        "horizon": spec.horizon,
        "needed_steps": spec.needed_steps,
        "formula": format_formula(spec.formula),
        "formula_named": format_formula(spec.formula, spec.formulas),
        "formulas": {name: format_formula(body, spec.formulas)
                     for name, body in spec.formulas.items()},
        "robustness_ceiling": float(f"{top:.12g}") if math.isfinite(top) else None,
        "ceiling_set_by": source.label if math.isfinite(top) else None,
        "regions": [{"name": r.name, "inside": format_expr(r.inside),
                     "outside": None if r.outside is None else format_expr(r.outside)}
                    for r in spec.regions.values()],
        "init": [_init_data(i) for i in spec.init],
        "params": [{"name": p.name, "lo": p.lo, "hi": p.hi} for p in spec.params],
        "fixed_params": dict(spec.fixed_params),
        "default_params": defaults,
        "reward": reward,
        "weights": spec.weights,
        "required_rho": spec.rho,
        "cbf_layout": layout,
        "n_beta": sum(e["size"] for e in layout if e["name"].startswith("beta")),
        "n_cbf_params": sum(e["size"] for e in layout),
        **extra,
    }
