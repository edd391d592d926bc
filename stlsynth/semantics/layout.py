"""The trainable parameters of the smooth CBF, as plain data (torch-free).

One walk over the normalised formula decides every parameter: its name, shape, the
sub-formula it belongs to and what each entry weighs. :class:`~stlsynth.semantics.smooth.
SmoothCBF` builds its parameters from this list and :func:`cbf_layout` reports it (for
``stlsynth check``), so the two can never disagree.

* ``lam``: the softmin sharpness, ``eta = lam**2 + 1``, shared by every conjunctive node
  (``&``, ``G``, and the softmins inside ``U`` / release); with ``per_operator_lambda`` one
  ``lam<i>_<op>`` per conjunctive node instead.
* ``beta<i>_<op>``: one weight vector per disjunctive node: one entry per disjunct for
  ``|`` (``or``), ``b-a+1`` for ``F[a,b]`` (``F``) and ``U[a,b]`` (``U``, one per candidate
  step of the right operand), ``b+1`` for a release (``R``: entry 0 weighs the right
  operand at the candidate step, entry ``1+j`` the left operand at offset ``j``).
* ``kappa<i>_<op>``: with a value-dependent weight form (``boltzmann``, ``lse``; see
  :data:`~stlsynth.spec.model.WEIGHT_FORMS`), the sharpness ``k = softplus(kappa)`` of the
  disjunctive node that ``beta<i>_<op>`` belongs to (same ``i``).

Every walk dispatches on the node type through :data:`_ROLES`, which names every core node
type; a node type missing there raises instead of being lowered as something else.
"""

from __future__ import annotations

from dataclasses import dataclass

from stlsynth.semantics import nnf
from stlsynth.spec.model import DEFAULT_WEIGHTS, WEIGHT_FORMS, WeightForm, weight_form_error

Path = tuple[int, ...]

#: Node type -> (its conjunctive role: the lambda's suffix, its disjunctive role: the beta's
#: suffix); None where the node has no such parameter. Every core node type is listed.
_ROLES: dict[type, tuple[str | None, str | None]] = {
    nnf.Atom: (None, None), nnf.Const: (None, None),
    nnf.And: ("and", None), nnf.Or: (None, "or"),
    nnf.Always: ("G", None), nnf.Eventually: (None, "F"),
    nnf.Until: ("U", "U"), nnf.Release: ("R", "R"),
}


def roles(node: nnf.Node) -> tuple[str | None, str | None]:
    """``(conjunctive suffix, disjunctive suffix)`` of a core node; raises on any other."""
    try:
        return _ROLES[type(node)]
    except KeyError:
        raise TypeError(f"{type(node).__name__} is not a core formula node this layout knows; "
                        "add it to stlsynth.semantics.layout._ROLES (and to every lowering)."
                        ) from None


@dataclass(frozen=True)
class ParamSlot:
    """One trainable tensor of the smooth CBF.

    Attributes:
        name: parameter name in the module and its ``state_dict``.
        kind: ``"lambda"``, ``"beta"`` or ``"sharpness"`` (``kappa``, ``k = softplus(kappa)``).
        shape: ``()`` for a lambda or a sharpness, ``(k,)`` for a beta vector.
        path: child indices from the root to the node it belongs to (None: shared lambda).
        formula: canonical text of that sub-formula.
        entries: what each entry weighs, e.g. ``"F[1, 10] in(E1) step 7"``.
    """

    name: str
    kind: str
    shape: tuple[int, ...]
    path: Path | None
    formula: str
    entries: tuple[str, ...]
    summary: str = ""

    @property
    def size(self) -> int:
        return self.shape[0] if self.shape else 1

    @property
    def description(self) -> str:
        if self.kind == "lambda":
            where = "every softmin" if self.path is None else "the softmin of"
            return f"eta = {self.name}^2 + 1 for {where} `{self.formula}`"
        if self.kind == "sharpness":
            return (f"k = softplus({self.name}), the sharpness of the {self.summary} form at "
                    f"`{self.formula}`")
        return f"weights of `{self.formula}`: {self.summary}"


def param_layout(node: nnf.Node, per_operator_lambda: bool = False,
                 weights: WeightForm = DEFAULT_WEIGHTS) -> list[ParamSlot]:
    """Every parameter of the smooth CBF of ``node``, in construction order.

    The shared lambda (when not per operator) comes first, then the nodes' parameters in
    pre-order (a node before its children, children left to right; a disjunctive node's
    beta before its sharpness).

    Raises:
        ValueError: ``weights`` is not a name of :data:`~stlsynth.spec.model.WEIGHT_FORMS`.
    """
    if (fault := weight_form_error(weights)) is not None:
        raise ValueError(fault)
    sharp = WEIGHT_FORMS[weights].sharpness
    slots: list[ParamSlot] = []
    if not per_operator_lambda:
        slots.append(ParamSlot("lam", "lambda", (), None, node.label,
                               ("eta = lam^2 + 1 (the paper's eq. 3, one for the formula)",)))
    counters = {"lambda": 0, "beta": 0}

    def walk(n: nnf.Node, path: Path, timed: bool) -> None:
        conj, disj = roles(n)
        if per_operator_lambda and conj is not None:
            i = counters["lambda"]
            counters["lambda"] += 1
            slots.append(ParamSlot(f"lam{i}_{conj}", "lambda", (), path, n.label,
                                   (f"eta = lam^2 + 1 for `{n.label}`",)))
        if disj is not None:
            i = counters["beta"]
            counters["beta"] += 1
            entries = _entries(n, timed)
            slots.append(ParamSlot(f"beta{i}_{disj}", "beta", (len(entries),), path,
                                   n.label, entries, _summary(n, timed)))
            if sharp:
                slots.append(ParamSlot(
                    f"kappa{i}_{disj}", "sharpness", (), path, n.label,
                    (f"k = softplus(kappa) for `{n.label}`",), weights))
        inner = timed or isinstance(n, nnf.Always | nnf.Eventually | nnf.Until | nnf.Release)
        for j, c in enumerate(nnf.children(n)):
            walk(c, (*path, j), inner)

    walk(node, (), False)
    return slots


def _entries(n: nnf.Node, timed: bool) -> tuple[str, ...]:
    """Per-entry meaning; steps are absolute at the top level, ``t+k`` under a temporal
    operator (there the same weights serve every evaluation step ``t``)."""
    step = (lambda k: f"step t+{k}") if timed else (lambda k: f"step {k}")
    if isinstance(n, nnf.Or):
        return tuple(f"disjunct {i + 1}: {c.label}" for i, c in enumerate(n.args))
    if isinstance(n, nnf.Eventually):
        return tuple(f"{n.label} {step(k)}" for k in range(n.a, n.b + 1))
    if isinstance(n, nnf.Until):
        return tuple(f"{n.label}: {n.right.label} at {step(k)}" for k in range(n.a, n.b + 1))
    if isinstance(n, nnf.Release):
        right = (f"{n.label}: {n.right.label} at the candidate step",)
        return right + tuple(f"{n.label}: {n.left.label} at {step(j)}" for j in range(n.b))
    raise TypeError(f"{type(n).__name__} has no weights; layout._entries must handle it.")


def _summary(n: nnf.Node, timed: bool) -> str:
    t = "t+" if timed else ""
    if isinstance(n, nnf.Or):
        return "one per disjunct (" + "; ".join(c.label for c in n.args) + ")"
    if isinstance(n, nnf.Eventually):
        return f"one per step {t}{n.a}..{t}{n.b}"
    if isinstance(n, nnf.Until):
        return f"one per step {t}{n.a}..{t}{n.b} where `{n.right.label}` may hold"
    if isinstance(n, nnf.Release):
        return (f"entry 0: `{n.right.label}` at the candidate step, entries 1..{n.b}: "
                f"`{n.left.label}` at steps {t}0..{t}{n.b - 1}")
    raise TypeError(f"{type(n).__name__} has no weights; layout._summary must handle it.")


def cbf_layout(spec_or_formula, *, states=None, consts=None, regions=None,
               per_operator_lambda: bool = False, weights: WeightForm | None = None,
               with_names: bool = False) -> list[tuple[str, int, str]]:
    """``[(name, size, description)]`` of the smooth CBF's trainable parameters.

    Accepts what :func:`~stlsynth.semantics.nnf.resolve` accepts (a checked Spec, or an AST
    formula with ``regions``); ``weights`` None: the spec's (the default form for a bare
    formula); ``with_names``: descriptions name a spec's named formulas instead of writing
    them out; with a spec's ``substeps K`` the layout of
    :func:`~stlsynth.semantics.substeps.smooth_node` (``F`` / ``U`` weights per step, a
    release's per refined row), as the lowering has it. Torch is not imported.
    """
    from stlsynth.semantics.substeps import smooth_node, substeps_of

    if weights is None:
        weights = getattr(spec_or_formula, "weights", DEFAULT_WEIGHTS)
    if not isinstance(spec_or_formula, nnf.NODE_TYPES) and states is None:
        states = ()  # names are not resolved here, only the formula's structure matters
    problem = nnf.resolve(spec_or_formula, states, consts, regions, with_names=with_names)
    node = smooth_node(problem.node, substeps_of(spec_or_formula))
    return [(s.name, s.size, s.description)
            for s in param_layout(node, per_operator_lambda, weights)]
