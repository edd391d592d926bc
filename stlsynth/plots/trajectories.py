"""The paper's Fig. 3 / Fig. 4: closed-loop trajectories over the spec's regions.

Every shape the formula gives a meaning on the drawn position states is drawn as a filled
level set over a grid of the plugin's position states (other states held at the centre of
the initial set, which the title says): declared regions (solid: ``inside = 0``, dashed:
``outside = 0`` where declared), named formulas without temporal operators (boxes written
as conjunctions of linear predicates, half-planes, discs, Boolean combinations: the set
where their exact robustness is >= 0), and such unnamed state-only sub-formulas of the spec.
Each is coloured by its role (:func:`shape_roles`, from the polarity in negation normal
form): a goal where it occurs positively, an obstacle (grey, hatched, "(avoid)") where it
occurs only under negation; labelled by name (unnamed ones by their text).

Satisfying trajectories are green, darker for higher performance; violating ones red,
drawn above them (when few, also above the region outlines, thicker and white-edged; when
the count is capped, every violating one is drawn); the initial set dark blue. With three
position states: a 3-D view (regions as level surfaces, found along rays from each region's
deepest grid point, so star-shaped regions are drawn exactly) plus the X-Y, Y-Z and X-Z
projections (the shadow of each region: max of ``inside`` over the hidden axis).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib import patheffects

from stlsynth.errors import UsageError
from stlsynth.plots.common import (
    INIT,
    REGION_COLORS,
    SATISFIED_CMAP,
    VIOLATED,
    check_plot_path,
    new_figure,
    save_figure,
)
from stlsynth.spec import ast
from stlsynth.spec.model import BallSet, BoxSet

#: Colour of obstacles (shapes that occur only under negation); goals cycle REGION_COLORS.
OBSTACLE = "#4d4d4d"
#: Colour of the dots marking the sampled steps of a trajectory.
STEP_MARK = "#111111"
#: Colour maps of the satisfying trajectories of the second, third... body (the first
#: body's is SATISFIED_CMAP).
BODY_CMAPS = ("Blues", "Purples", "Oranges", "Greys")

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from stlsynth.simulate import SimulationResult


class _Scene:
    """What every panel needs: positions, colours, barrier functions, the plotting box."""

    def __init__(self, result: SimulationResult, max_traj: int | None):
        import matplotlib

        spec = result.spec
        self.spec = spec
        groups = getattr(result.dynamics, "plot_groups", None)
        self.groups = groups() if groups is not None else (result.dynamics.plot_states(),)
        self.pos_names = self.groups[0]
        self.body_idx = [[spec.state_index[s] for s in g] for g in self.groups]
        self.idx = self.body_idx[0]
        keep = drawn_subset(result.satisfied, max_traj)
        self.full = result.trajectories[keep].astype(np.float64)  # [N, T+1, n]
        self.bodies = [self.full[..., i] for i in self.body_idx]  # [N, T+1, d] each
        self.traj = self.bodies[0]
        # the lines: the path the semantics judged (issue 30), else the steps joined
        self.K, self.path_label = path_of(result)
        full_path = (self.full if result.paths is None
                     else result.paths[keep].astype(np.float64))  # [N, T*K+1, n]
        self.body_paths = [full_path[..., i] for i in self.body_idx]
        self.path = self.body_paths[0]
        self.sat = result.satisfied[keep]
        self.x0s = [result.x0[keep][..., i] for i in self.body_idx]
        self.x0 = self.x0s[0]
        self.dot = float(np.clip(600 / len(keep), 0.5, 3.0))  # initial-state marker size
        self.ref = init_centre(spec)
        base = matplotlib.colormaps[SATISFIED_CMAP]
        cmap = matplotlib.colors.ListedColormap(base(np.linspace(0.35, 1.0, 256)))
        perf = result.performance[keep] if result.performance is not None else None
        self.norm = None
        if perf is not None and self.sat.any():
            lo, hi = float(perf[self.sat].min()), float(perf[self.sat].max())
            self.norm = matplotlib.colors.Normalize(lo, hi if hi > lo else lo + 1e-9)
            shade = np.clip(self.norm(perf), 0, 1)
        else:
            shade = np.full(len(keep), 0.55)
        self.cmap = cmap
        self.colors = [cmap(s) if ok else VIOLATED for s, ok in zip(shade, self.sat, strict=True)]
        # each further body in its own colour map (satisfying ones; violating stay red)
        self.body_cmaps = [cmap] + [matplotlib.colors.ListedColormap(
            matplotlib.colormaps[c](np.linspace(0.35, 1.0, 256))) for c in BODY_CMAPS]
        self.body_colors = [[cm(s) if ok else VIOLATED for s, ok in
                             zip(shade, self.sat, strict=True)]
                            for cm in self.body_cmaps[:len(self.groups)]]
        roles = shape_roles(spec.formula, spec.formulas)
        self.group_of: dict[str, int] = {}  # shape -> the body whose positions it reads
        self.between: list[tuple[str, object]] = []  # shapes relating several bodies
        self.regions = self._lower_regions(roles)
        self.avoid = {label for (kind, label), role in roles.items()
                      if role == "obstacle"}
        goals = [name for name, _, _ in self.regions if name not in self.avoid]
        self._colors = {name: (OBSTACLE if name in self.avoid else
                               REGION_COLORS[goals.index(name) % len(REGION_COLORS)])
                        for name, _, _ in self.regions}
        # labels shrink as shapes crowd the panel (10 pt up to 6 shapes, 7 pt from 12)
        self.fontsize = float(np.clip(10 - 0.5 * (len(self.regions) - 6), 7, 10))
        drawn = {n for g in self.groups for n in g}
        hidden = [n for n in spec.states if n not in drawn]
        self.caption = ("other states at the initial set's centre: " + ", ".join(
            f"{n} = {self.ref[spec.state_index[n]]:.3g}" for n in hidden)) if hidden else ""
        self.grids: tuple | None = None
        self.lo, self.hi = self._extent()

    def label(self, name: str) -> str:
        """A shape's label: its name, with "(avoid)" where the formula only excludes it."""
        return f"{name} (avoid)" if name in self.avoid else name

    def color(self, name: str) -> str:
        """A shape's colour: :data:`OBSTACLE` for obstacles, else a region colour."""
        return self._colors[name]

    def _lower_regions(self, roles: dict) -> list[tuple[str, object, object | None]]:
        """``(label, inside, outside)`` of every drawable shape: declared regions, then the
        formula's state-only shapes over the position states (``inside`` maps states
        ``[..., n]`` to a value >= 0 inside)."""
        from stlsynth.semantics.exact import exact_robustness
        from stlsynth.semantics.expr import lower_expr

        spec = self.spec
        consts = dict(spec.consts)
        out = []
        nodes = _shape_nodes(spec.formula, spec.formulas)
        for name, reg in spec.regions.items():
            inside = lower_expr(reg.inside, spec.states, consts)
            outside = (lower_expr(reg.outside, spec.states, consts)
                       if reg.outside is not None else None)
            bodies = self._bodies_of(_states_of(ast.InRegion(name), spec))
            if len(bodies) > 1:
                if ("region", name) in nodes:
                    self.between.append((name, inside))
                continue
            self.group_of[name] = bodies[0] if bodies else 0
            out.append((name, inside, outside))
        for (kind, label) in roles:
            if kind == "region":
                continue
            node = nodes[(kind, label)]
            bodies = self._bodies_of(_states_of(node, spec))
            if not bodies:
                continue      # says nothing about the drawn plane
            rob = exact_robustness(node, states=spec.states, consts=consts,
                                   regions=dict(spec.regions))
            def fn(X, rob=rob):  # states [..., n] -> the shape's value [...]
                return rob(X.unsqueeze(-2))

            if len(bodies) > 1:  # a relation between bodies (a distance): not a shape
                self.between.append((label, fn))
                continue
            self.group_of[label] = bodies[0]
            out.append((label, fn, None))
        return out

    def _bodies_of(self, states: set[str]) -> list[int]:
        """The bodies whose position states ``states`` include."""
        return [b for b, g in enumerate(self.groups) if states & set(g)]

    def eval(self, fn, pts: np.ndarray, body: int = 0) -> np.ndarray:
        """Barrier ``fn`` at position points ``pts [..., d]`` of body ``body`` (other states
        at ``ref``)."""
        import torch

        full = np.broadcast_to(self.ref, (*pts.shape[:-1], self.ref.shape[0])).copy()
        full[..., self.body_idx[body]] = pts
        with torch.no_grad():
            return fn(torch.from_numpy(full)).numpy()

    def _extent(self) -> tuple[np.ndarray, np.ndarray]:
        """The plotting box: framed on the trajectories and initial states, grown to take
        in each bounded region found near them (within four trajectory spans: a goal not
        yet reached); of an unbounded region (a half-plane, a periodic band such as
        ``cos(theta) - cos(0.3)``, unbounded in omega) only a strip half a span deep where
        it is nearest: the rest is drawn only inside the frame."""
        pts = np.concatenate([b.reshape(-1, len(self.idx)) for b in self.bodies] + self.x0s)
        pts = pts[np.isfinite(pts).all(1)]
        if not len(pts):
            raise UsageError("Every trajectory point is NaN or infinite, so there is nothing "
                             "to plot; check the dynamics plugin's step.")
        lo, hi = pts.min(0), pts.max(0)
        span = np.maximum(hi - lo, 0.25 * (hi - lo).max() + 1e-9)
        mid = (lo + hi) / 2
        self.centres: dict[str, np.ndarray] = {}
        d = len(self.idx)
        dirs = np.concatenate((np.eye(d), -np.eye(d), _sphere_dirs(d, 64)))
        grown_lo, grown_hi = lo.copy(), hi.copy()
        for name, inside, _ in self.regions:
            body = self.group_of[name]
            c = self._deepest(inside, mid, span, body)
            if c is None:
                continue
            self.centres[name] = c
            edge = _ray_boundary(self, inside, c, dirs * (8 * span), body)
            if not np.isfinite(edge).all():
                # unbounded: only a strip of it where it meets the line from the
                # trajectories' middle joins the frame (half a span deep), not its extent
                for i in range(d):  # along an axis it is unbounded on: the frame's range
                    near = c.copy()
                    near[i] = np.clip(c[i], lo[i], hi[i])
                    if self.eval(inside, near[None], body)[0] >= 0:
                        c = near
                q = _ray_boundary(self, inside, c, (mid - c)[None], body)[0]
                anchor = mid if not np.isfinite(q).all() else q
                box = np.stack((anchor, anchor + np.clip(c - anchor, -span / 2, span / 2)))
            else:
                box = np.concatenate((edge, c[None]))
            grown_lo = np.minimum(grown_lo, box.min(0))
            grown_hi = np.maximum(grown_hi, box.max(0))
        lo, hi = grown_lo, grown_hi
        pad = 0.08 * np.maximum(hi - lo, 1e-9)
        return lo - pad, hi + pad

    def _deepest(self, fn, mid: np.ndarray, span: np.ndarray, body: int = 0
                 ) -> np.ndarray | None:
        """The point maximising barrier ``fn`` near the trajectories (grid search, then
        gradient ascent in box-normalised coordinates), or None if ``fn < 0`` there."""
        import torch

        d = len(self.idx)
        g = 41 if d <= 2 else 17
        axes = [np.linspace(m - 4 * s, m + 4 * s, g) for m, s in zip(mid, span, strict=True)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
        vals = self.eval(fn, grid, body)
        # the 8 best grid points; among equal values (a band, a half-plane) the nearest
        dist = np.abs((grid - mid) / span).max(1)
        start = grid[np.lexsort((-dist, np.nan_to_num(vals, nan=-np.inf)))[-8:]]
        sc, m0 = torch.from_numpy(span), torch.from_numpy(mid)
        u = ((torch.from_numpy(start) - m0) / sc).requires_grad_()
        ref = torch.from_numpy(self.ref)
        # Adam ascent (lr 0.02), written out: importing torch.optim pulls in torch._dynamo,
        # which cost 1.5 s of every plot
        m, v = torch.zeros_like(u), torch.zeros_like(u)
        b1, b2, lr = 0.9, 0.999, 0.02
        for t in range(1, 301):
            full = ref.expand(len(start), -1).clone()
            full[:, self.body_idx[body]] = m0 + sc * u
            val = fn(full)
            (g,) = torch.autograd.grad(val[torch.isfinite(val)].sum(), u, allow_unused=True)
            if g is None:
                break
            with torch.no_grad():
                m.mul_(b1).add_(g, alpha=1 - b1)
                v.mul_(b2).addcmul_(g, g, value=1 - b2)
                step = lr * (m / (1 - b1**t)) / ((v / (1 - b2**t)).sqrt() + 1e-8)
                u += torch.nan_to_num(step)
        best = (m0 + sc * u).detach().numpy()
        v = self.eval(fn, best, body)
        if not np.isfinite(v).any() or np.nanmax(v) < 0:
            return None
        return best[np.nanargmax(v)]


def drawn_subset(satisfied: np.ndarray, max_traj: int | None) -> np.ndarray:
    """Indices (sorted) of the trajectories to draw, at most ``max_traj`` of
    ``satisfied [N]``: every violating one first (evenly picked if they alone exceed the
    cap), the rest evenly spread over the satisfying ones."""
    n = satisfied.shape[0]
    if max_traj is None or max_traj >= n:
        return np.arange(n)
    bad, good = np.flatnonzero(~satisfied), np.flatnonzero(satisfied)

    def even(idx: np.ndarray, k: int) -> np.ndarray:
        return idx if k >= idx.size else idx[np.linspace(0, idx.size - 1, k).round().astype(int)]

    bad = even(bad, max_traj)
    return np.sort(np.concatenate((bad, even(good, max_traj - bad.size))))


def init_centre(spec) -> np.ndarray:
    """The centre of the initial set, one value per state ``[n]`` (box midpoints, ball
    centres, fixed values)."""
    ref = np.zeros(len(spec.states))
    for item in spec.init:
        centre = (item.center if isinstance(item, BallSet)
                  else [(lo + hi) / 2 for lo, hi in zip(item.lo, item.hi, strict=True)])
        for name, c in zip(item.names, centre, strict=True):
            ref[spec.state_index[name]] = c
    return ref


def _temporal(f) -> bool:
    return isinstance(f, ast.Eventually | ast.Always | ast.Until)


def _state_only(f) -> bool:
    """Whether formula ``f`` has no temporal operator (a set of states)."""
    match f:
        case ast.Not(arg=arg):
            return _state_only(arg)
        case ast.Implies(left=left, right=right):
            return _state_only(left) and _state_only(right)
        case ast.And(args=args) | ast.Or(args=args):
            return all(_state_only(a) for a in args)
        case ast.Compare() | ast.InRegion() | ast.BoolConst():
            return True
        case ast.Eventually() | ast.Always() | ast.Until():
            return False
    raise TypeError(f"_state_only: unknown formula node {type(f).__name__}.")


def _polarity_walk(formula, formulas, visit) -> None:
    """Call ``visit(kind, label, node, positive)`` for every shape of ``formula`` with its
    polarity (after pushing negations down: ``!``, and the left side of ``->``, flip):
    ``("region", R)`` for ``in(R)``, ``("formula", NAME)`` where a state-only sub-formula is
    a named formula's body, ``("predicate", text)`` for a maximal state-only sub-formula
    that contains neither (drawn as a whole)."""
    from stlsynth.spec import format_formula

    named = [(n, b) for n, b in formulas.items() if _state_only(b)]

    def has_named(f) -> bool:
        if isinstance(f, ast.InRegion) or any(f == b for _, b in named):
            return True
        return any(has_named(c) for c in _children(f))

    def walk(f, positive: bool) -> None:
        if _state_only(f):
            for name, body in named:
                if f == body:
                    visit("formula", name, f, positive)
                    return
            if not has_named(f) and not isinstance(f, ast.Not | ast.BoolConst):
                visit("predicate", format_formula(f), f, positive)
                return
        match f:
            case ast.InRegion(region=name):
                visit("region", name, f, positive)
            case ast.Not(arg=arg):
                walk(arg, not positive)
            case ast.Implies(left=left, right=right):
                walk(left, not positive)
                walk(right, positive)
            case ast.And(args=args) | ast.Or(args=args):
                for a in args:
                    walk(a, positive)
            case ast.Eventually(arg=arg) | ast.Always(arg=arg):
                walk(arg, positive)
            case ast.Until(left=left, right=right):
                walk(left, positive)
                walk(right, positive)
            case ast.BoolConst() | ast.Compare():
                pass
            case _:
                raise TypeError(f"_polarity_walk: unknown formula node {type(f).__name__}.")

    walk(formula, True)


def _children(f) -> tuple:
    match f:
        case ast.Not(arg=arg) | ast.Eventually(arg=arg) | ast.Always(arg=arg):
            return (arg,)
        case ast.Implies(left=left, right=right) | ast.Until(left=left, right=right):
            return (left, right)
        case ast.And(args=args) | ast.Or(args=args):
            return tuple(args)
    return ()


def shape_roles(formula, formulas=None) -> dict[tuple[str, str], str]:
    """``(kind, label) -> "goal" | "obstacle"`` for every shape of ``formula`` (see
    :func:`_polarity_walk`; ``formulas``: the spec's named formulas): an obstacle where it
    occurs only under negation, a goal where it occurs positively. The one owner of roles."""
    signs: dict[tuple[str, str], set[bool]] = {}
    _polarity_walk(formula, formulas or {},
                   lambda kind, label, node, positive:
                   signs.setdefault((kind, label), set()).add(positive))
    return {key: "obstacle" if s == {False} else "goal" for key, s in signs.items()}


def _shape_nodes(formula, formulas) -> dict[tuple[str, str], object]:
    nodes: dict[tuple[str, str], object] = {}
    _polarity_walk(formula, formulas, lambda kind, label, node, positive:
                   nodes.setdefault((kind, label), node))
    return nodes


def region_roles(formula) -> dict[str, str]:
    """``"avoid"`` for each region the formula uses only as ``!in(R)``, ``"use"`` otherwise
    (a view of :func:`shape_roles`)."""
    return {label: "avoid" if role == "obstacle" else "use"
            for (kind, label), role in shape_roles(formula).items() if kind == "region"}


def _states_of(f, spec) -> set[str]:
    """State names a formula (with its regions' barriers) reads."""
    found: set[str] = set()

    def expr(e) -> None:
        if isinstance(e, ast.Name):
            if e.id in spec.state_index:
                found.add(e.id)
            return
        for v in (getattr(e, f.name) for f in dataclasses.fields(e)):
            for item in (v if isinstance(v, tuple) else (v,)):
                if dataclasses.is_dataclass(item) and not isinstance(item, type):
                    expr(item)

    def form(g) -> None:
        if isinstance(g, ast.InRegion):
            reg = spec.regions[g.region]
            expr(reg.inside)
            if reg.outside is not None:
                expr(reg.outside)
        elif isinstance(g, ast.Compare):
            expr(g.left)
            expr(g.right)
        for c in _children(g):
            form(c)

    form(f)
    return found


def _sphere_dirs(d: int, n: int) -> np.ndarray:
    """``n`` fixed, roughly even unit directions in ``d`` dimensions (``[n, d]``)."""
    z = np.random.default_rng(0).standard_normal((n, d))
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def _ray_boundary(scene: _Scene, fn, c: np.ndarray, rays: np.ndarray, body: int = 0
                  ) -> np.ndarray:
    """Where ``fn`` first drops below 0 along ``c + r * rays[..., :]`` for r in [0, 1]
    (``rays [..., d]``, positions of body ``body``): points ``[..., d]``, NaN where it
    never does."""
    r = np.linspace(0, 1, 161)
    vals = scene.eval(fn, c + r.reshape(-1, *[1] * (rays.ndim - 1), 1) * rays, body)
    below = ~(vals >= 0)
    first = np.where(below.any(0), below.argmax(0), -1)
    lo_r = np.where(first > 0, r[np.maximum(first - 1, 0)], np.nan)
    hi_r = np.where(first > 0, r[np.maximum(first, 0)], np.nan)
    for _ in range(30):
        mid = (lo_r + hi_r) / 2
        inside = scene.eval(fn, c + np.nan_to_num(mid)[..., None] * rays, body) >= 0
        lo_r, hi_r = np.where(inside, mid, lo_r), np.where(inside, hi_r, mid)
    return c + ((lo_r + hi_r) / 2)[..., None] * rays


_HALO = [patheffects.withStroke(linewidth=3, foreground="white")]
_VIOLATED_EDGE = [patheffects.withStroke(linewidth=2.6, foreground="white")]
#: Draw order (zorder) of the layers of a trajectory panel, bottom to top.
Z_REGION, Z_SATISFIED, Z_VIOLATED_MANY, Z_OUTLINE, Z_VIOLATED, Z_INIT, Z_LABEL = \
    1, 3, 3.5, 4, 4.5, 5, 6


#: Up to this many drawn violating trajectories are emphasised (thicker, opaque, white
#: edge) so a few stay visible in a crowd of green; more would be a striped red mass.
_EMPHASISE_MAX = 50


def _violated_style(scene: _Scene, width: float) -> dict:
    """``linewidth, alpha, path_effects`` of the violating trajectories (``width``: that
    of the satisfying ones)."""
    if (~scene.sat).sum() > _EMPHASISE_MAX:
        return {"linewidth": width, "alpha": 0.85, "path_effects": []}
    return {"linewidth": 1.3, "alpha": 1.0, "path_effects": _VIOLATED_EDGE}


def _violated_zorder(scene: _Scene) -> float:
    """Few violating trajectories go above the region outlines too; a red mass of many
    stays below them (still above the green ones), so the regions remain readable."""
    return Z_VIOLATED if (~scene.sat).sum() <= _EMPHASISE_MAX else Z_VIOLATED_MANY


def path_of(result) -> tuple[int, str]:
    """``(K, legend text)`` of the lines drawn between the steps: the path a spec with
    ``substeps K`` is judged on (the plugin's intermediate states, or straight lines it
    judges), or, without the line, straight lines that only the eye interpolates."""
    from stlsynth.dynamics.base import has_substates

    K = result.spec.substeps
    if K == 1 or result.paths is None:
        return 1, "straight lines between steps\n(the eye's, not judged)"
    how = "plugin substates" if has_substates(result.dynamics) else "straight lines"
    return K, f"judged path between steps\n({how}, substeps {K})"


def _add_lines(ax, scene: _Scene, segs: list[np.ndarray], three_d: bool = False,
               colors: list | None = None, body: int = 0) -> None:
    """Trajectory polylines ``segs[i] [T+1, d]`` (one per drawn trajectory) as two
    collections: satisfying ones, then violating ones on top of them and of the region
    outlines (emphasised when few: :data:`_EMPHASISE_MAX`). ``colors``: one per
    trajectory (default: the first body's); the violating ones of a second or later
    ``body`` are dashed (all violating lines are red)."""
    colors = scene.colors if colors is None else colors
    if three_d:
        from mpl_toolkits.mplot3d.art3d import Line3DCollection as Lines
    else:
        from matplotlib.collections import LineCollection as Lines

    add = ax.add_collection3d if three_d else ax.add_collection
    width = 0.7 if three_d else 0.8
    bad = _violated_style(scene, width)
    for ok, style in ((True, {"linewidths": width, "alpha": 0.85, "zorder": Z_SATISFIED}),
                      (False, {"linewidths": bad["linewidth"], "alpha": bad["alpha"],
                               "path_effects": bad["path_effects"],
                               "linestyles": "dashed" if body else "solid",
                               "zorder": _violated_zorder(scene)})):
        pick = np.flatnonzero(scene.sat == ok)
        if pick.size:
            lines = Lines([segs[i] for i in pick], colors=[colors[i] for i in pick],
                          label="satisfies" if ok else "violates", **style)
            add(lines)


def _region_grids(scene: _Scene) -> tuple[list[np.ndarray], list[tuple]]:
    """Axes and barrier values of every region on one grid over the position box (cached)."""
    if scene.grids is None:
        d = len(scene.idx)
        g = 240 if d <= 2 else 96
        axes = [np.linspace(scene.lo[i], scene.hi[i], g) for i in range(d)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        vals = [(scene.eval(inside, grid, scene.group_of[name]),
                 scene.eval(outside, grid, scene.group_of[name])
                 if outside is not None else None)
                for name, inside, outside in scene.regions]
        scene.grids = (axes, vals)
    return scene.grids


def _contours_2d(ax, scene: _Scene, dims: tuple[int, int]) -> None:
    """Region level sets on the plane of position dims ``dims`` (shadow over the rest)."""
    axes, vals = _region_grids(scene)
    hidden = tuple(i for i in range(len(axes)) if i not in dims)
    a, b = axes[dims[0]], axes[dims[1]]
    for (name, _, _), (vin, vout) in zip(scene.regions, vals, strict=True):
        color = scene.color(name)
        vin = vin.max(axis=hidden) if hidden else vin
        if dims[0] > dims[1]:
            vin = vin.T
        if is_hole(vin) and name not in scene.avoid:
            # allowed everywhere but a bounded hole (an obstacle written as a disjunction,
            # abs(x - a) > r | abs(y - b) > r): the hole is what the formula avoids
            ax.contourf(a, b, vin.T, levels=[-np.inf, 0], colors=[OBSTACLE], alpha=0.15,
                        zorder=Z_REGION, hatches=["///"])
            ax.contour(a, b, vin.T, levels=[0], colors=[OBSTACLE], linewidths=1.5,
                       zorder=Z_OUTLINE)
            j = _label_point(a, b, -vin)
            text = name if name in scene.spec.formulas else f"({name})"
            ax.text(a[j[0]], b[j[1]], f"!{text} (avoid)", color=OBSTACLE, ha="center",
                    va="center", fontsize=scene.fontsize, fontweight="bold", zorder=Z_LABEL,
                    path_effects=_HALO)
        elif (vin >= 0).any():
            avoid = name in scene.avoid
            ax.contourf(a, b, vin.T, levels=[0, np.inf], colors=[color], alpha=0.15,
                        zorder=Z_REGION, **({"hatches": ["///"]} if avoid else {}))
            ax.contour(a, b, vin.T, levels=[0], colors=[color], linewidths=1.5,
                       zorder=Z_OUTLINE)  # above the green bundle: visible in a crowd
            j = _label_point(a, b, vin)
            ax.text(a[j[0]], b[j[1]], scene.label(name), color=color, ha="center",
                    va="center", fontsize=scene.fontsize, fontweight="bold", zorder=Z_LABEL,
                    path_effects=_HALO)
        if vout is not None:
            vout = vout.min(axis=hidden) if hidden else vout
            if dims[0] > dims[1]:
                vout = vout.T
            if (vout < 0).any() and (vout >= 0).any():
                ax.contour(a, b, vout.T, levels=[0], colors=[color], linewidths=1.0,
                           linestyles="dashed", zorder=Z_OUTLINE)


def is_hole(v: np.ndarray) -> bool:
    """Whether a shape with values ``v [I, J]`` on a panel's grid (>= 0 inside) holds
    everywhere but a bounded hole: it holds all along the panel's edge and fails somewhere
    inside (the allowed side of an obstacle, such as ``abs(x - 2.5) > 1.5 |
    abs(y - 3.5) > 1.5``)."""
    edge = np.concatenate((v[0], v[-1], v[:, 0], v[:, -1]))
    return bool((edge >= 0).all() and (v < 0).any())


def _label_point(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> tuple[int, int]:
    """Grid index ``(i, j)`` of a shape's label on a panel with axes ``a [I]``, ``b [J]`` and
    barrier values ``v [I, J]`` (>= 0 inside): the point deepest inside both the shape and
    the panel, ``max min(v, distance to the panel's edge)``; among ties (a box's long
    axis, a shape that fills the panel) the tied point nearest their centroid. The deepest
    point of the shape alone sits on the panel's edge or corner when the shape reaches
    beyond it (a wall, a long corridor), where the label is cut."""
    edge = np.minimum.outer(np.minimum(a - a[0], a[-1] - a), np.minimum(b - b[0], b[-1] - b))
    score = np.minimum(v, edge)
    top = score.max()
    ti, tj = np.nonzero(score >= top - 1e-9 * (1.0 + abs(top)))
    x, y = a[ti], b[tj]
    k = np.argmin((x - x.mean()) ** 2 + (y - y.mean()) ** 2)
    return int(ti[k]), int(tj[k])


def _init_outline_2d(ax, scene: _Scene, dims: tuple[int, int], body: int = 0) -> None:
    from matplotlib.patches import Circle, Rectangle

    names = [scene.groups[body][i] for i in dims]
    for s in scene.spec.init:
        if isinstance(s, BoxSet) and all(n in s.names for n in names):
            i, j = (s.names.index(n) for n in names)
            ax.add_patch(Rectangle((s.lo[i], s.lo[j]), s.hi[i] - s.lo[i], s.hi[j] - s.lo[j],
                                   fill=False, edgecolor=INIT, linewidth=1.2, zorder=Z_OUTLINE))
        elif isinstance(s, BallSet) and all(n in s.names for n in names):
            i, j = (s.names.index(n) for n in names)
            ax.add_patch(Circle((s.center[i], s.center[j]), s.radius, fill=False,
                                edgecolor=INIT, linewidth=1.2, zorder=Z_OUTLINE))
    x0 = scene.x0s[body]
    ax.scatter(x0[:, dims[0]], x0[:, dims[1]], s=scene.dot, color=INIT,
               zorder=Z_INIT, linewidths=0)


#: Step dots are drawn on at most this many trajectories and this many steps of each
#: (evenly thinned past that): 1000 trajectories of 100 steps would paint the band black.
DOT_TRAJ, DOT_STEPS = 30, 40


def dot_subset(satisfied: np.ndarray, steps: int) -> tuple[np.ndarray, int]:
    """Which drawn trajectories get step dots (indices into ``satisfied [N]``, at most
    :data:`DOT_TRAJ`, violating ones first) and the stride between dotted steps (at most
    :data:`DOT_STEPS` dotted steps of ``steps``)."""
    return drawn_subset(satisfied, DOT_TRAJ), max(1, -(-steps // DOT_STEPS))


def _step_marks_2d(ax, scene: _Scene, dims: tuple[int, int], body: int = 0) -> None:
    """A small dark dot at the sampled steps after the first (thinned:
    :func:`dot_subset`): the spec is judged at the steps only, so a segment may cross a
    region's corner that no step enters."""
    rows, stride = dot_subset(scene.sat, scene.traj.shape[1] - 1)
    pts = scene.bodies[body][rows, 1::stride][..., list(dims)].reshape(-1, 2)
    ax.scatter(pts[:, 0], pts[:, 1], s=3, color=STEP_MARK, alpha=0.6, linewidths=0,
               zorder=Z_OUTLINE, label="steps")


def _panel_2d(ax, scene: _Scene, dims: tuple[int, int]) -> None:
    _contours_2d(ax, scene, dims)
    for b, path in enumerate(scene.body_paths):  # every body in the same panel
        _add_lines(ax, scene, list(path[..., list(dims)]), colors=scene.body_colors[b], body=b)
        _step_marks_2d(ax, scene, dims, b)
        _init_outline_2d(ax, scene, dims, b)
    ax.set_xlim(scene.lo[dims[0]], scene.hi[dims[0]])
    ax.set_ylim(scene.lo[dims[1]], scene.hi[dims[1]])
    ax.set_xlabel(", ".join(g[dims[0]] for g in scene.groups))
    ax.set_ylabel(", ".join(g[dims[1]] for g in scene.groups))
    ratio = (scene.hi[dims[1]] - scene.lo[dims[1]]) / (scene.hi[dims[0]] - scene.lo[dims[0]])
    if 0.25 <= ratio <= 4:  # true shapes unless that would squash the panel to a sliver
        ax.set_aspect("equal", adjustable="box")


def _level_surface(scene: _Scene, name: str, fn, n_theta: int = 18, n_phi: int = 36):
    """Points ``[n_theta, n_phi, 3]`` on ``fn = 0`` along rays from the region's deepest
    point (None if the region was not found)."""
    c = scene.centres.get(name)
    if c is None:
        return None
    th, ph = np.meshgrid(np.linspace(0, np.pi, n_theta), np.linspace(0, 2 * np.pi, n_phi),
                         indexing="ij")
    dirs = np.stack((np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)), -1)
    pts = _ray_boundary(scene, fn, c, 1.5 * dirs * (scene.hi - scene.lo), scene.group_of[name])
    # mplot3d does not clip to the axes: an unbounded region (a wall, a slab) is cut at the
    # panel's box instead of spilling over the neighbouring panels
    return None if pts is None else np.clip(pts, scene.lo, scene.hi)


def _panel_3d(ax, scene: _Scene) -> None:
    # mplot3d would re-order artists by depth, which can bury the few violating
    # trajectories under the green bundle: draw in the fixed layer order instead
    ax.computed_zorder = False
    for name, inside, _outside in scene.regions:
        color = scene.color(name)
        surf = _level_surface(scene, name, inside)
        # no ray found the boundary (a half space whose centre lies on it: a ceiling
        # spanning the panel): nothing to draw
        if surf is not None and np.isfinite(surf[..., 2]).any():
            ax.plot_surface(surf[..., 0], surf[..., 1], surf[..., 2], color=color, alpha=0.25,
                            linewidth=0, shade=True, zorder=Z_REGION)
            top = np.nanargmax(surf[..., 2])
            p = surf.reshape(-1, 3)[top]
            ax.text(p[0], p[1], p[2], scene.label(name), color=color, fontweight="bold",
                    fontsize=scene.fontsize,
                    zorder=Z_LABEL, path_effects=_HALO)
    for b, path in enumerate(scene.body_paths):
        _add_lines(ax, scene, list(path), three_d=True, colors=scene.body_colors[b], body=b)
        x0 = scene.x0s[b]
        ax.scatter(x0[:, 0], x0[:, 1], x0[:, 2], s=scene.dot, color=INIT, zorder=Z_INIT)
    ax.set_xlim(scene.lo[0], scene.hi[0])
    ax.set_ylim(scene.lo[1], scene.hi[1])
    ax.set_zlim(scene.lo[2], scene.hi[2])
    ax.set_xlabel(", ".join(g[0] for g in scene.groups))
    ax.set_ylabel(", ".join(g[1] for g in scene.groups))
    ax.set_zlabel(", ".join(g[2] for g in scene.groups))


def _panel_1d(ax, scene: _Scene) -> None:
    """Position against step, regions as bands of the position axis."""
    steps = np.arange(scene.traj.shape[1])
    ys = np.linspace(scene.lo[0], scene.hi[0], 400)
    for name, inside, _ in scene.regions:
        color = scene.color(name)
        v = scene.eval(inside, ys[:, None])
        if (v >= 0).any():
            ax.contourf(steps[[0, -1]], ys, np.repeat(v[:, None], 2, 1), levels=[0, np.inf],
                        colors=[color], alpha=0.15, zorder=Z_REGION,
                        **({"hatches": ["///"]} if name in scene.avoid else {}))
            ax.text(steps[-1], ys[np.argmax(v)], f" {scene.label(name)}", color=color,
                    va="center")
    at = np.arange(scene.path.shape[1]) / scene.K   # the steps and, with substeps, between
    _add_lines(ax, scene, [np.column_stack((at, t[:, 0])) for t in scene.path])
    ax.scatter(np.zeros(len(scene.x0)), scene.x0[:, 0], s=scene.dot, color=INIT, zorder=Z_INIT)
    from matplotlib.ticker import MaxNLocator

    ax.set_xlim(steps[0] - 0.3, steps[-1])  # room for the initial states at step 0
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(scene.lo[0], scene.hi[0])
    ax.set_xlabel("step")
    ax.set_ylabel(scene.pos_names[0])


def _panel_between(ax, scene: _Scene, label: str, fn) -> None:
    """A relation between bodies (a distance) drawn as what it is: its value at every step
    of the drawn trajectories (>= 0 where it holds), the side that breaks it hatched."""
    import torch

    with torch.no_grad():
        v = fn(torch.from_numpy(scene.full)).numpy()  # [N, T+1]
    steps = np.arange(v.shape[1])
    _add_lines(ax, scene, [np.column_stack((steps, row)) for row in v])
    avoid = label in scene.avoid
    lo, hi = float(np.nanmin(v)), float(np.nanmax(v))
    pad = 0.08 * max(hi - lo, 1e-9)
    lo, hi = min(lo, 0.0) - pad, max(hi, 0.0) + pad
    bad = (0.0, hi) if avoid else (lo, 0.0)
    ax.axhspan(*bad, facecolor=OBSTACLE, alpha=0.12, hatch="///", edgecolor=OBSTACLE,
               linewidth=0, zorder=Z_REGION)
    ax.axhline(0.0, color=OBSTACLE, linewidth=1.2, zorder=Z_OUTLINE)
    ax.set_xlim(steps[0], steps[-1])
    ax.set_ylim(lo, hi)
    ax.set_xlabel("step")
    ax.set_ylabel(f"value of {label}")
    where = "above 0 breaks it" if avoid else "below 0 breaks it"
    ax.set_title(f"{scene.label(label)} (between bodies): {where}", fontsize=9)


def _legend(fig, scene: _Scene, axes) -> None:
    import matplotlib
    from matplotlib.lines import Line2D

    if len(scene.groups) > 1:
        handles = [Line2D([], [], color=scene.body_cmaps[b](0.8),
                          label=f"{', '.join(g)} satisfies") for b, g in enumerate(scene.groups)]
    else:
        handles = [Line2D([], [], color=scene.cmap(0.8), label="satisfies")]
    handles += [Line2D([], [], color=VIOLATED, label="violates",
                       **_violated_style(scene, 1.5)),
                Line2D([], [], color=INIT, marker="o", linestyle="", markersize=3,
                       label="initial states")]
    if len(scene.idx) >= 2:
        rows, stride = dot_subset(scene.sat, scene.traj.shape[1] - 1)
        what = "state at each step" if stride == 1 else f"state every {stride} steps"
        if len(rows) < len(scene.sat):
            what += f" ({len(rows)} trajectories)"
        handles.append(Line2D([], [], color=STEP_MARK, marker="o", linestyle="",
                              markersize=1.5, alpha=0.6, label=what))
    handles.append(Line2D([], [], color="0.45", linewidth=0.8, label=scene.path_label))
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 3),
               frameon=False)
    if scene.norm is not None:
        sm = matplotlib.cm.ScalarMappable(norm=scene.norm, cmap=scene.cmap)
        bar = fig.colorbar(sm, ax=axes, shrink=0.6,
                           label="performance (satisfying trajectories)")
        # whole values on the ticks: an offset ("-1.457" above ticks of -0.0003 ..) reads as
        # a different scale when the performances differ only in their fourth digit
        bar.formatter.set_useOffset(False)
        bar.update_ticks()


def default_title(result: SimulationResult, drawn: int) -> str:
    """What was simulated, how many trajectories (and how many drawn), the scores."""
    s = result.summary
    src = s.get("source") or {}
    name = Path(src["path"]).name if src.get("path") else "in-memory"
    what = "trained model" if src.get("kind") == "model" else "untrained controller"
    n = len(result.robustness)
    count = f"{n} trajectories" if drawn >= n else f"{drawn} of {n} trajectories drawn"
    bad = int((~result.satisfied).sum())
    if drawn < n and bad:
        count += (f" (all {bad} violating)" if bad <= drawn else
                  f" ({drawn} of the {bad} violating)")
    return (f"{name} ({what}): {count}\n{s['satisfied_fraction']:.1%} satisfy, robustness "
            f"mean {s['robustness_mean']:.3g}, min {s['robustness_min']:.3g}")


def plot_trajectories(result: SimulationResult, path: str | Path, *,
                      max_traj: int | None = 1000, title: str | None = None) -> Path:
    """Draw ``result`` (:func:`trajectory_figure`) and write it to ``path`` (.png/.pdf/.svg).

    Args:
        result: a :class:`~stlsynth.simulate.SimulationResult`.
        max_traj: draw at most this many trajectories (every violating one, the rest evenly
            picked; None: all). The scores in the title are over every trajectory.
        title: figure title (default: :func:`default_title`).
    """
    path = check_plot_path(path)
    return save_figure(trajectory_figure(result, max_traj=max_traj, title=title), path)


def trajectory_figure(result: SimulationResult, *, max_traj: int | None = 1000,
                      title: str | None = None) -> Figure:
    """The figure :func:`plot_trajectories` writes (see the module docstring)."""
    scene = _Scene(result, max_traj)
    if title is None:
        title = default_title(result, len(scene.traj))
    d = len(scene.idx)
    if d >= 3:
        fig = new_figure(11, 10)
        ax3 = fig.add_subplot(2, 2, 1, projection="3d")
        _panel_3d(ax3, scene)
        axes = [ax3]
        for k, dims in enumerate(((0, 1), (1, 2), (0, 2))):
            ax = fig.add_subplot(2, 2, k + 2)
            _panel_2d(ax, scene, dims)
            ax.set_title(f"{scene.pos_names[dims[0]]}-{scene.pos_names[dims[1]]} projection")
            axes.append(ax)
    elif d == 2:
        ratio = float((scene.hi[1] - scene.lo[1]) / (scene.hi[0] - scene.lo[0]))
        height = 1.3 + 6.7 * min(max(ratio, 0.4), 1.25)
        k = len(scene.between)
        fig = new_figure(8 + 4 * (k > 0), max(height, 3.2 * k))
        grid = fig.add_gridspec(max(k, 1), 2 if k else 1, width_ratios=[2, 1] if k else [1])
        ax = fig.add_subplot(grid[:, 0])
        _panel_2d(ax, scene, (0, 1))
        axes = [ax]
        for i, (label, fn) in enumerate(scene.between):
            side = fig.add_subplot(grid[i, 1])
            _panel_between(side, scene, label, fn)
            axes.append(side)
    else:
        fig = new_figure(8, 5)
        ax = fig.add_subplot(1, 1, 1)
        _panel_1d(ax, scene)
        axes = [ax]
    fig.suptitle(f"{title}\n{scene.caption}" if scene.caption else title)
    _legend(fig, scene, axes)
    separate_labels(fig)
    return fig


def separate_labels(fig: Figure) -> None:
    """Shift each shape label of a 2-D panel sideways into the panel where its text runs
    past the frame (a long name on a narrow strip by the edge), then move one that
    overlaps an earlier label up or down by steps of its own height (nearest free place
    inside the panel first, at most four steps each way; else it stays), so the names of
    adjacent narrow shapes (door_puzzle's two doors) stay readable. Lays the figure out
    first; a no-op where the canvas cannot measure text."""
    try:
        fig.draw_without_rendering()
        renderer = fig.canvas.get_renderer()
    except (AttributeError, RuntimeError, ValueError):
        return
    for ax in fig.axes:
        if ax.name == "3d":
            continue
        placed = []
        for t in ax.texts:
            if t.get_zorder() != Z_LABEL:
                continue
            box = t.get_window_extent(renderer)
            frame = ax.get_window_extent(renderer)
            pad = 0.4 * box.height  # a little air between the text and the frame
            dx = max(frame.x0 + pad - box.x0, 0.0) - max(box.x1 + pad - frame.x1, 0.0)
            if dx and box.width + 2 * pad < frame.width:
                X, Y = ax.transData.transform(t.get_position())
                t.set_position(ax.transData.inverted().transform((X + dx, Y)))
                box = t.get_window_extent(renderer)
            start = t.get_position()
            if any(box.overlaps(p) for p in placed):
                X, Y = ax.transData.transform(start)
                for k in (1, -1, 2, -2, 3, -3, 4, -4):
                    t.set_position(ax.transData.inverted().transform(
                        (X, Y + k * 1.15 * box.height)))
                    moved = t.get_window_extent(renderer)
                    if (frame.y0 <= moved.y0 and moved.y1 <= frame.y1
                            and not any(moved.overlaps(p) for p in placed)):
                        box = moved
                        break
                else:  # nowhere free inside the panel: the shape's own place
                    t.set_position(start)
            placed.append(box)
