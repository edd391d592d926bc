"""The checked spec: what ``check`` returns and every later step (lowering, dynamics,
training, risk) consumes. Plain frozen data; no torch.

Expressions stay AST nodes (:mod:`stlsynth.spec.ast`); a :class:`~stlsynth.spec.ast.Name`
in them is a state name (index in :attr:`Spec.states`) or a constant (:attr:`Spec.consts`,
built-ins such as ``pi`` included). ``Spec.formula`` has every named sub-formula reference
inlined; it still contains user sugar (``!``, ``->``), which lowering normalises.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

from stlsynth.spec.ast import Expr, Formula

WeightForm = Literal["squared", "softmax"]


@dataclass(frozen=True)
class Region:
    """A named region: ``inside >= 0`` inside; ``outside >= 0`` outside (if declared)."""

    name: str
    inside: Expr
    outside: Expr | None = None


@dataclass(frozen=True)
class BoxSet:
    """Uniform over a box; ``lo[i] == hi[i]`` fixes ``names[i]``."""

    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]


@dataclass(frozen=True)
class BallSet:
    """Uniform in the ball (volume) of ``radius`` around ``center`` over ``names``;
    uniform on its surface when ``surface``."""

    names: tuple[str, ...]
    center: tuple[float, ...]
    radius: float
    surface: bool = False


InitSet = BoxSet | BallSet


@dataclass(frozen=True)
class ParamRange:
    """An uncertain dynamics parameter, uniform on ``[lo, hi]``, drawn once per trajectory."""

    name: str
    lo: float
    hi: float


@dataclass(frozen=True)
class Reward:
    """``sum_{k=start..end} discount**k * expr(x_k)`` (the paper's eq. 2 over a window)."""

    expr: Expr
    discount: float
    start: int
    end: int


@dataclass(frozen=True)
class Spec:
    """A validated control (or monitoring) problem.

    Attributes:
        source, filename: the spec text and where it came from (recorded in model files).
        dynamics: plugin name as written (None for a ``signals`` monitoring spec).
        states: state (or signal) names in order; trajectories are ``[N, T+1, len(states)]``.
        horizon: H; trajectories have steps 0..H.
        needed_steps: the last step the formula looks at (its horizon), <= H.
        consts: named constants, built-ins included.
        regions: by name.
        init: initial sets covering every state exactly once (empty for ``signals``).
        params: uncertain plugin parameters named in the spec.
        fixed_params: plugin parameters fixed by ``param NAME = v``.
        reward: the performance reward, or None.
        formula: the spec formula, references inlined.
        weights: weighted-average form for the smooth CBF.
    """

    source: str
    filename: str | None
    dynamics: str | None
    states: tuple[str, ...]
    horizon: int
    needed_steps: int
    formula: Formula
    consts: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    regions: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    init: tuple[InitSet, ...] = ()
    params: tuple[ParamRange, ...] = ()
    fixed_params: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    reward: Reward | None = None
    weights: WeightForm = "squared"

    @property
    def state_index(self) -> dict[str, int]:
        """State name -> column in trajectory arrays."""
        return {n: i for i, n in enumerate(self.states)}
