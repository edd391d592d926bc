"""The dynamics plugin protocol.

A plugin is a class with a few class attributes (read without importing torch, so
``stlsynth check`` stays fast) and two batched methods. Modules defining built-in plugins
import torch lazily, inside the methods.

Example (a double integrator)::

    class DoubleIntegrator(Dynamics):
        name = "double_integrator"
        state_names = ("p", "v")
        control_names = ("a",)
        params = {"drag": ParamInfo(default=0.0, lo=0.0, hi=0.1)}
        position_states = ("p",)

        def bound(self, raw):            # raw [N, 1] -> a in [-1, 1]
            return torch.tanh(raw)

        def step(self, x, u, p, k):      # x [N, 2], u [N, 1] bounded, p {"drag": [N]}
            ...

Optional third method, ``substates(x, u, p, k, K)``: the K - 1 states at fractions
``1/K .. (K-1)/K`` of step k under the held control, one tensor ``[K-1, N, n]``, for a
spec's ``substeps K`` line (:func:`intermediate_states`; docs/dynamics.md, "Between the
steps"). Without it, consecutive states are joined by straight lines.

Layout: the rollout keeps states state-major, so ``x`` (and the controller's raw actions)
arrive as ``[N, n]`` views whose columns ``x[:, i]`` are contiguous. A plugin that builds its
result with :func:`columns` (instead of ``torch.stack(..., dim=1)``) keeps that layout, so
the rollout stores it without a transposing copy; any ``[N, n]`` tensor is accepted.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

if TYPE_CHECKING:
    from torch import Tensor


def columns(*cols: Tensor) -> Tensor:
    """Columns ``[N]`` each -> ``[N, len(cols)]``, stored state-major (each column
    contiguous, the rollout's layout): ``torch.stack(cols).t()``."""
    import torch

    return torch.stack(cols).t()


def has_substates(dynamics) -> bool:
    """Whether a plugin (class or instance) gives its own intermediate states."""
    return callable(getattr(dynamics, "substates", None))


def intermediate_states(dynamics, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int,
                        K: int, nxt: Tensor) -> Tensor:
    """The K - 1 states between ``x [N, n]`` (step k) and ``nxt`` (step k + 1), at fractions
    ``j/K``, ``j = 1 .. K-1``, under the held bounded control ``u [N, m]``, as one tensor
    ``[K-1, N, n]``: the plugin's ``substates`` if it has one (a sequence of ``[N, n]`` is
    stacked), else the straight line ``x + (j/K)(nxt - x)``."""
    import torch

    if has_substates(dynamics):
        out = dynamics.substates(x, u, p, k, K)
        return out if isinstance(out, torch.Tensor) else torch.stack(list(out))
    return torch.lerp(x, nxt, fractions(K, x))


def fractions(K: int, like: Tensor) -> Tensor:
    """``[1/K, .., (K-1)/K]`` as a ``[K-1, 1, 1]`` tensor of ``like``'s dtype and device
    (broadcasting against ``[N, n]``; ``[..., 0]`` against ``[N]``): where a step's
    intermediate states lie."""
    import torch

    return (torch.arange(1, K, dtype=like.dtype, device=like.device) / K).reshape(-1, 1, 1)


@dataclass(frozen=True)
class ParamInfo:
    """An uncertain model parameter: nominal ``default`` and default range ``[lo, hi]``."""

    default: float
    lo: float
    hi: float
    doc: str = ""


class Dynamics:
    """Abstract base of dynamics plugins.

    Class attributes:
        name: registry name.
        state_names: names of the n states, in trajectory column order.
        control_names: names of the m bounded controls (one raw controller output each).
        params: uncertain parameters with defaults and default ranges.
        position_states: states that are positions (plotting hint; 2 or 3 of them; the
            first two or three states when empty).
        position_groups: several bodies, one tuple of position states each, all of the
            same length 2 or 3 (two robots: ``(("x1", "y1"), ("x2", "y2"))``; a cart and its
            pole tip); drawn in one panel, each body in its own colour. Empty: one body,
            ``position_states``.
        default_hidden: hidden layer sizes of the default controller (the paper's nets).
        doc: one line for ``stlsynth dynamics`` (the class docstring's first line if empty).
    """

    name: ClassVar[str] = ""
    state_names: ClassVar[tuple[str, ...]] = ()
    control_names: ClassVar[tuple[str, ...]] = ()
    params: ClassVar[Mapping[str, ParamInfo]] = {}
    position_states: ClassVar[tuple[str, ...]] = ()
    position_groups: ClassVar[tuple[tuple[str, ...], ...]] = ()
    default_hidden: ClassVar[tuple[int, ...]] = (16,)
    doc: ClassVar[str] = ""

    @classmethod
    def describe(cls) -> dict:
        """Plain-data summary (states, controls, parameters) for listings and JSON."""
        return {
            "name": cls.name or cls.__name__,
            "doc": cls.doc or (cls.__doc__ or "").strip().split("\n")[0],
            "states": list(cls.state_names),
            "controls": list(cls.control_names),
            "params": {k: {"default": v.default, "lo": v.lo, "hi": v.hi, "doc": v.doc}
                       for k, v in cls.params.items()},
            "position_states": list(cls.plot_states()),
            "position_groups": [list(g) for g in cls.plot_groups()],
            "default_hidden": list(cls.default_hidden),
        }

    @classmethod
    def plot_states(cls) -> tuple[str, ...]:
        """The 2 or 3 states drawn as positions (``position_states``, else the first ones)."""
        if cls.position_states:
            return tuple(cls.position_states)
        return tuple(cls.state_names[: min(2, len(cls.state_names))])

    @classmethod
    def plot_groups(cls) -> tuple[tuple[str, ...], ...]:
        """The bodies drawn, one tuple of 2 or 3 position states each (``position_groups``,
        else the single body :meth:`plot_states`)."""
        if cls.position_groups:
            return tuple(tuple(g) for g in cls.position_groups)
        return (cls.plot_states(),)

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_controls(self) -> int:
        return len(self.control_names)

    def bound(self, raw: Tensor) -> Tensor:
        """Fixed bounding layer: raw controller outputs ``[N, m]`` -> bounded ``[N, m]``."""
        raise NotImplementedError

    def step(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor], k: int) -> Tensor:
        """One step: state ``[N, n]``, bounded control ``[N, m]``, params ``{name: [N]}``,
        step index k -> next state ``[N, n]``."""
        raise NotImplementedError
