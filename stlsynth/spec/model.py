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

from stlsynth.errors import did_you_mean
from stlsynth.spec.ast import Expr, Formula


@dataclass(frozen=True)
class WeightFormInfo:
    """One form of the smooth semantics' sound lower bound of ``max`` (``|``, ``F``, the
    until's candidate steps and the release's inner disjunction).

    Attributes:
        name: the word in a spec's ``weights`` line and the ``weights`` option.
        formula: the form in one line, for ``check``, docs and errors.
        sharpness: whether the form has a per-operator sharpness ``k`` (a trainable
            parameter ``kappa<i>_<op>``, ``k = softplus(kappa)``).
    """

    name: str
    formula: str
    sharpness: bool = False


#: The weight forms, by name: the one table every layer reads (spec check, parameter
#: layout, smooth semantics, docs). Every form is a convex combination of the operands or a
#: prior-weighted log-sum-exp, so it never exceeds their maximum (tests/test_semantics_smooth).
WEIGHT_FORMS: dict[str, WeightFormInfo] = {f.name: f for f in (
    WeightFormInfo("squared", "sum_i v_i beta_i^2 / sum beta^2 (the paper's eq. 5)"),
    WeightFormInfo("softmax", "sum_i v_i softmax(beta)_i (the paper's eq. 6)"),
    WeightFormInfo("boltzmann", "sum_i v_i softmax(beta + k v)_i (value-weighted average; "
                                "k = softplus(kappa) per operator)", sharpness=True),
    WeightFormInfo("lse", "log(sum_i softmax(beta)_i exp(k v_i)) / k (prior-weighted "
                          "log-sum-exp, LSE_k(v) - log(n)/k at equal betas)", sharpness=True),
)}
#: A name of :data:`WEIGHT_FORMS`.
WeightForm = str
#: The form used when a spec has no ``weights`` line.
DEFAULT_WEIGHTS: WeightForm = "boltzmann"


def weight_form_error(name: object) -> str | None:
    """None if ``name`` is a weight form, else the sentence naming the fault and the choices."""
    if isinstance(name, str) and name in WEIGHT_FORMS:
        return None
    return (f'Unknown weight form "{name}".{did_you_mean(str(name), list(WEIGHT_FORMS))} '
            f"Use one of {', '.join(WEIGHT_FORMS)} (docs/semantics.md, \"Weight forms\").")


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
    """``sum_{k=start..end} discount**k * expr(x_k, u_k)`` (the paper's eq. 2 over a window).

    ``controls``: the plugin's control names, in order, when ``expr`` names any of them
    (empty otherwise). ``u_k`` is the bounded control applied at step ``k`` (moving
    ``x_k`` to ``x_{k+1}``); none is applied at the last step, where controls read 0.
    """

    expr: Expr
    discount: float
    start: int
    end: int
    controls: tuple[str, ...] = ()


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
        weights: the smooth semantics' weight form, a name of :data:`WEIGHT_FORMS`.
        formulas: the named formulas (``formula NAME = ...``), by name, references inlined
            (``formula`` contains their bodies; plots use the names as labels).
        rho: the margin the spec requires (``require rho R``), or None: the requirement
            ``P(robustness >= rho) >= beta`` is then the caller's to state
            (:func:`stlsynth.spec.requirement.required_rho`).
        substeps: K of a ``substeps K`` line (1 without one): the semantics judge every
            predicate also at the K - 1 intermediate states of each step, on trajectories
            refined to ``[N, H*K+1, n]`` (:mod:`stlsynth.semantics.substeps`).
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
    weights: WeightForm = DEFAULT_WEIGHTS
    formulas: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    rho: float | None = None
    substeps: int = 1

    @property
    def state_index(self) -> dict[str, int]:
        """State name -> column in trajectory arrays."""
        return {n: i for i, n in enumerate(self.states)}
