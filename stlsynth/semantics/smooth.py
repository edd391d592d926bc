"""The paper's smooth control barrier function (Algorithm 1), batched and trainable.

:class:`SmoothCBF` lowers the normalised formula once into closures over a trajectory
tensor ``[..., T+1, n]`` (same step ranges as the exact semantics) and evaluates:

* predicates: the same barrier / margin as the exact semantics;
* ``&`` and ``G[a,b]``: ``softmin(v; eta) = -log(sum exp(-eta v)) / eta`` (eq. 3, by
  ``logsumexp``), ``eta = lam**2 + 1``;
* ``|`` and ``F[a,b]``: a sound lower bound of ``max`` with a trainable beta vector (the
  weight form, :data:`~stlsynth.spec.model.WEIGHT_FORMS`): the paper's weighted average with
  squared weights ``beta_i^2 / sum beta^2`` (eq. 5; all-zero betas fall back to uniform
  weights) or softmax weights (eq. 6), or a value-dependent form with a per-operator
  sharpness ``k = softplus(kappa)``: ``boltzmann``, the average with weights
  ``softmax(beta + k v)`` (still a convex combination, so <= max, but the weights follow the
  values: the largest operand of each step and scenario gets the most weight), or ``lse``,
  ``log(sum_i softmax(beta)_i exp(k v_i)) / k`` (<= max since the prior weights sum to 1;
  ``LSE_k(v) - log(n)/k`` at equal betas; >= the softmax average, by Jensen);
* ``l U[a,b] r``: ``wavg_{k=a..b} softmin(r(t+k), l(t), ..., l(t+k-1))``. Algorithm 1
  folds the candidates k = a..b one at a time into a running weighted average; a nest of
  two-way convex combinations is itself one convex combination over k, so we use a single
  weighted average with one weight per k (``b-a+1`` betas; the same family of functions,
  one weight per candidate step, which is what the logs should show). The inner softmin of
  ``r`` and ``G[0,k-1] l`` with the shared eta is one flat softmin (nested softmins with one
  eta compose exactly), computed for all k at once with ``logcumsumexp``;
* release (``!(l U r)`` after negation is pushed inward) ``l R[a,b] r``, the sound dual:
  ``softmin_{k=a..b} wavg(r(t+k), l(t), ..., l(t+k-1))``, the average taken with the
  prefix ``[beta_0, beta_1 .. beta_k]`` of one vector of ``b+1`` betas (with a
  value-dependent form, the same form over that prefix, masked).

Since softmin <= min and min <= every form <= max, and all are monotone, the value is a
lower bound of the exact robustness for every beta, k > 0 and eta > 1 (Lemmas 1-2); a
positive smooth value implies satisfaction.

With a spec's ``substeps K > 1`` the closures take refined trajectories ``[..., H*K+1, n]``
and come from :class:`~stlsynth.semantics.smooth_refined.RefinedLowering`: ``F`` and an
until's candidates at the step rows (``b-a+1`` weights, as without the line), ``G`` and an
until's prefix over cells of ``K`` rows (a predicate's cell minimum), a release on the rows;
still <= the exact robustness of the refined trajectory (docs/semantics.md, "Between the
steps").

Every dispatch on a node type or a form name ends in a branch that raises, so a new operator
or form fails loudly where it is not handled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from stlsynth.errors import UsageError
from stlsynth.semantics import nnf, sliding
from stlsynth.semantics.expr import Columns, Window, lower_columns
from stlsynth.semantics.inputs import check_traj
from stlsynth.semantics.layout import ParamSlot, param_layout
from stlsynth.semantics.substeps import judged, smooth_node, substeps_of, too_short
from stlsynth.spec import ast
from stlsynth.spec.model import (
    DEFAULT_WEIGHTS,
    WEIGHT_FORMS,
    Region,
    Spec,
    weight_form_error,
)

# A lowered node: (columns of X[..., T+1, n], P) -> signal [..., L]; P: resolved parameters.
SmoothFn = Callable[[Columns, dict[str, Any]], torch.Tensor]
#: |k v| is clamped here before it enters softmax logits, so +-inf operands (``true``,
#: ``false``) give weights 1 / 0 instead of NaN (fits float32).
_LOGIT_CLAMP = 1e30
#: Default initial sharpness k of the value-dependent forms (the issue's measured 5).
DEFAULT_K_INIT = 5.0


class SmoothCBF(nn.Module):
    """Smooth robustness (the paper's stl2cbf) of a spec, with trainable lambda and betas.

    Args:
        spec: a checked Spec, an AST formula (then ``states``, ``consts``, ``regions``) or a
            core :mod:`~stlsynth.semantics.nnf` node.
        weights: a name of :data:`~stlsynth.spec.model.WEIGHT_FORMS` (``"squared"``: eq. 5,
            ``"softmax"``: eq. 6, ``"boltzmann"``, ``"lse"``); default ``spec.weights``
            (:data:`~stlsynth.spec.model.DEFAULT_WEIGHTS` for a bare formula).
        lam_init: initial lambda (float); default a draw from U[-1, 1] with ``generator``
            (the paper; ``eta = lam**2 + 1``). With ``per_operator_lambda`` one draw each.
        beta_init: initial value of every beta (float), or a mapping name -> values.
        k_init: initial sharpness ``k > 0`` of every value-dependent operator (``kappa`` is
            set to ``softplus^-1(k_init)``); ignored by the paper's forms.
        generator: the seeded ``torch.Generator`` for the lambda draw (default: seed 0).
        per_operator_lambda: one lambda per conjunctive node instead of one for the formula.

    Parameters are float32 (``.double()`` converts); their names, shapes and meaning are
    :attr:`slots` / :meth:`describe` (the same layout as :func:`~stlsynth.semantics.layout.
    cbf_layout`), so a ``state_dict`` loads into a fresh SmoothCBF built from the same spec.
    """

    def __init__(self, spec: Spec | Any, *, states=None, consts: Mapping[str, float] | None = None,
                 regions: Mapping[str, Region] | None = None, weights: str | None = None,
                 lam_init: float | None = None, beta_init: float | Mapping[str, Any] = 1.0,
                 generator: torch.Generator | None = None, per_operator_lambda: bool = False,
                 k_init: float = DEFAULT_K_INIT):
        super().__init__()
        base = nnf.resolve(spec, states, consts, regions)
        problem = judged(base, spec)
        self.substeps = K = substeps_of(spec)
        if weights is None:
            weights = spec.weights if isinstance(spec, Spec) else DEFAULT_WEIGHTS
        if (fault := weight_form_error(weights)) is not None:
            raise UsageError(f"weights: {fault}")
        if not (isinstance(k_init, int | float) and math.isfinite(k_init) and k_init > 0):
            raise UsageError(f"k_init must be a finite number > 0 (the initial sharpness of "
                             f"the value-dependent weight forms); got {k_init!r}.")
        self.weights = weights
        self.k_init = float(k_init)
        self.node = problem.node
        self.states = problem.states
        self.horizon = nnf.horizon(problem.node)
        self.per_operator_lambda = per_operator_lambda
        self.slots: tuple[ParamSlot, ...] = tuple(
            param_layout(smooth_node(base.node, K) if K > 1 else problem.node,
                         per_operator_lambda, weights))
        if generator is None:
            generator = torch.Generator().manual_seed(0)
        for slot in self.slots:
            value = self._initial(slot, lam_init, beta_init, generator, self.k_init)
            if not bool(torch.isfinite(value).all()):
                what = {"lambda": "lam_init", "beta": "beta_init"}.get(slot.kind, "k_init")
                raise UsageError(f"{what} for {slot.name} is not finite ({value.tolist()}); "
                                 "NaN or infinite CBF parameters make every value NaN.")
            self.register_parameter(slot.name, nn.Parameter(value))
        if K == 1:
            self._root = _Lowering(problem, self.slots, weights).run(problem.node, 0, 0, ())
        else:  # step-level windows on the refined path (the module's docstring)
            from stlsynth.semantics.smooth_refined import RefinedLowering

            self._root = RefinedLowering(base, self.slots, weights, K).run(
                base.node, 0, 0, K, ())

    @staticmethod
    def _initial(slot: ParamSlot, lam_init, beta_init, generator, k_init: float
                 ) -> torch.Tensor:
        if slot.kind == "lambda":
            if lam_init is not None:
                return torch.tensor(float(lam_init))
            return torch.rand((), generator=generator) * 2 - 1
        if slot.kind == "sharpness":
            return torch.tensor(inverse_softplus(k_init))
        if slot.kind != "beta":
            raise TypeError(f"SmoothCBF has no initialisation for parameter kind {slot.kind!r}.")
        if isinstance(beta_init, Mapping):
            if slot.name not in beta_init:
                return torch.ones(slot.shape)
            value = torch.as_tensor(beta_init[slot.name], dtype=torch.float32).clone()
            if value.shape != slot.shape:
                raise UsageError(f"beta_init[{slot.name!r}] has shape {list(value.shape)}; "
                                 f"{slot.description} needs {list(slot.shape)}.")
            return value
        return torch.full(slot.shape, float(beta_init))

    # ------------------------------------------------------------------ evaluation

    def forward(self, traj: torch.Tensor, params: Mapping[str, torch.Tensor] | None = None
                ) -> torch.Tensor:
        """Smooth robustness at step 0: ``traj[..., T+1, n] -> [...]``.

        ``params`` may override any parameter by name, either unbatched (the parameter's
        shape) or batched per trajectory (``[*batch, *shape]`` with ``batch = traj.shape[:-2]``),
        e.g. the expanded leaves of :meth:`expand_params` for per-sample gradients in one
        backward pass. A spec with ``substeps K`` is judged on refined trajectories
        ``[..., H*K+1, n]`` (:mod:`stlsynth.semantics.substeps`).
        """
        if self.substeps > 1 and hasattr(traj, "shape") and len(traj.shape) >= 2 \
                and traj.shape[-2] < self.horizon + 1:
            raise too_short(traj.shape[-2], self.horizon, self.substeps, "The spec")
        traj = check_traj(traj, len(self.states), self.horizon)
        return self._root(Columns(traj), self._resolve(traj, params))[..., 0]

    def _resolve(self, traj: torch.Tensor, params) -> dict[str, Any]:
        batch = traj.shape[:-2]
        params = dict(params or {})
        unknown = set(params) - {s.name for s in self.slots}
        if unknown:
            raise UsageError(f"Unknown CBF parameter(s) {sorted(unknown)}; this spec's are "
                             f"{[s.name for s in self.slots]}.")
        resolved: dict[str, Any] = {}
        for slot in self.slots:
            value = params.get(slot.name, getattr(self, slot.name))
            if value.shape == slot.shape:
                batched = False
            elif value.shape == (*batch, *slot.shape):
                batched = True
            else:
                raise UsageError(
                    f"Parameter {slot.name} has shape {list(value.shape)}; expected "
                    f"{list(slot.shape)} or, per trajectory, {list((*batch, *slot.shape))}.")
            if slot.kind == "lambda":
                eta = value * value + 1
                resolved[slot.name] = ((eta[..., None, None], eta[..., None]) if batched
                                       else (eta, eta))
            elif slot.kind == "beta":
                resolved[slot.name] = value.unsqueeze(-2) if batched else value
            elif slot.kind == "sharpness":
                resolved[slot.name] = torch.nn.functional.softplus(value)  # [] or [*batch]
            else:
                raise TypeError(f"SmoothCBF cannot resolve parameter kind {slot.kind!r}.")
        return resolved

    # ------------------------------------------------------------------ introspection

    @property
    def eta(self) -> torch.Tensor:
        """``lam**2 + 1``: a scalar, or one entry per conjunctive node (layout order) with
        ``per_operator_lambda``."""
        lams = [getattr(self, s.name) for s in self.slots if s.kind == "lambda"]
        if not self.per_operator_lambda:
            return lams[0] ** 2 + 1
        return torch.stack(lams) ** 2 + 1 if lams else torch.ones(0)

    @property
    def sharpness(self) -> dict[str, float]:
        """``k = softplus(kappa)`` of every value-dependent operator, by parameter name."""
        return {s.name: float(torch.nn.functional.softplus(getattr(self, s.name).detach()))
                for s in self.slots if s.kind == "sharpness"}

    def describe(self) -> list[dict[str, Any]]:
        """Per parameter: name, kind, shape, sub-formula text, per-entry meaning, value (and
        for a sharpness ``kappa`` also ``k``, the sharpness it means)."""
        out = []
        sharp = self.sharpness
        for s in self.slots:
            value = getattr(self, s.name).detach()
            row = {"name": s.name, "kind": s.kind, "shape": list(s.shape),
                   "formula": s.formula, "entries": list(s.entries),
                   "value": value.tolist(), "description": s.description}
            if s.name in sharp:
                row["k"] = sharp[s.name]
            out.append(row)
        return out

    def config(self) -> dict[str, Any]:
        """Plain keyword arguments that rebuild this module's structure from the same spec
        (``SmoothCBF(spec, **cbf.config())``; then ``load_state_dict`` restores the values)."""
        return {"weights": self.weights, "per_operator_lambda": self.per_operator_lambda}

    def expand_params(self, n: int) -> dict[str, torch.Tensor]:
        """Fresh leaf tensors ``[n, *shape]`` (copies of the current values, requiring grad):
        pass them as ``params=`` and one backward gives every trajectory's own gradient."""
        return {s.name: getattr(self, s.name).detach().expand(n, *s.shape).clone()
                .requires_grad_(True) for s in self.slots}

    def extra_repr(self) -> str:
        return f"weights={self.weights!r}, horizon={self.horizon}, formula={self.node.label!r}"


# --------------------------------------------------------------------------- lowering


def inverse_softplus(k: float) -> float:
    """``kappa`` with ``softplus(kappa) = k`` (k > 0)."""
    return k + math.log(-math.expm1(-k))


def softmin(v: torch.Tensor, eta3: torch.Tensor, eta2: torch.Tensor, dim: int = -1
            ) -> torch.Tensor:
    """``-log(sum_i exp(-eta v_i)) / eta`` over ``dim``: ``[..., L, k] -> [..., L]`` (or,
    ``dim=0``, operands first: ``[k, ..., L] -> [..., L]``).

    ``eta3`` broadcasts against ``v`` and ``eta2`` against the result (the same scalar, or
    ``[*batch, 1, 1]`` and ``[*batch, 1]`` for per-trajectory eta; with ``dim=0`` both are
    ``eta2``)."""
    return -sliding.logsumexp(v * -eta3, dim) / eta2


def weights_of(beta: torch.Tensor, form: str) -> torch.Tensor:
    """The paper's normalised weights over the last dim: eq. (5) ``beta^2 / sum beta^2``
    (uniform when every beta is zero, so the result stays a convex combination) or eq. (6)
    softmax."""
    if form == "softmax":
        return torch.softmax(beta, -1)
    if form == "squared":
        w = beta * beta
        total = w.sum(-1, keepdim=True)
        ok = total > 0
        return torch.where(ok, w / torch.where(ok, total, 1), 1.0 / beta.shape[-1])
    raise ValueError(f"weights_of: {form!r} has no value-independent weights.")


def wavg(v: torch.Tensor, beta: torch.Tensor, form: str) -> torch.Tensor:
    """Weighted average over the last dim of ``v[..., L, k]`` with ``beta[k]`` (or
    ``[*batch, 1, k]``) -> ``[..., L]``."""
    w = weights_of(beta, form)
    if w.ndim == 1:
        return v @ w.to(v.dtype)     # a matrix-vector product (faster than multiply + sum)
    return (v * w).sum(-1)


def _lift(k: torch.Tensor, extra: int) -> torch.Tensor:
    """A sharpness ``[]`` (shared) or ``[*batch]`` (per trajectory) with ``extra`` trailing
    unit dims, so it broadcasts against ``[*batch, L, ...]``."""
    return k if k.ndim == 0 else k.reshape(*k.shape, *(1,) * extra)


def boltzmann(v: torch.Tensor, beta: torch.Tensor, k: torch.Tensor,
              mask: torch.Tensor | None = None, dim: int = -1, finite: bool = False
              ) -> torch.Tensor:
    """``sum_i v_i softmax(beta + k v)_i`` over ``dim``: ``[..., L, c] -> [..., L]``.

    ``beta`` broadcasts against ``v`` (``[c]`` or ``[*batch, 1, c]``; operands first:
    ``[c, 1..]`` or ``[c, *batch, 1]``), ``k`` against the result with the operand dim
    added; ``mask`` (bool, broadcasting) drops operands. A convex combination, so never
    above the maximum; +-inf operands weigh 1 / 0. ``finite``: the caller knows no operand
    is +-inf, so the guards (a clamp and a select, a sixth of a patrol step) are skipped;
    the value is the same."""
    if finite and mask is None:
        p = torch.softmax(beta + k * v, dim)
        return (p * v).sum(dim)
    logits = beta + (k * v).clamp(-_LOGIT_CLAMP, _LOGIT_CLAMP)
    if mask is not None:
        logits = logits.masked_fill(~mask, -math.inf)
    p = torch.softmax(logits, dim)
    used = p > 0 if mask is None else (p > 0) & mask
    return (p * torch.where(used, v, 0)).sum(dim)


def prior_lse(v: torch.Tensor, beta: torch.Tensor, k: torch.Tensor, k_out: torch.Tensor,
              mask: torch.Tensor | None = None, dim: int = -1) -> torch.Tensor:
    """``log(sum_i softmax(beta)_i exp(k v_i)) / k`` over ``dim`` (``k`` broadcasting
    against ``v``, ``k_out`` the same values against the result): ``[..., L, c] -> [..., L]``.
    The prior weights sum to one, so the value is at most ``max v``."""
    if mask is not None:
        beta = beta.masked_fill(~mask, -math.inf)
    return sliding.logsumexp(torch.log_softmax(beta, dim) + k * v, dim) / k_out


def _front(beta: torch.Tensor, ndim: int) -> torch.Tensor:
    """Operand weights ``[c]`` / ``[*batch, 1, c]`` moved to the front, to broadcast against
    an operands-first ``[c, *batch, L]`` (``ndim`` dims): ``[c, 1, .., 1]`` / ``[c, *batch, 1]``."""
    if beta.ndim == 1:
        return beta.reshape(-1, *(1,) * (ndim - 1))
    return beta.movedim(-1, 0)


def disjoin(v: torch.Tensor, beta: torch.Tensor, form: str, k: torch.Tensor | None,
            dim: int = -1, finite: bool = False) -> torch.Tensor:
    """The form's sound lower bound of ``max`` over the operand dim of ``v``, with
    ``beta[c]`` (or ``[*batch, 1, c]``) and the node's sharpness ``k`` (``[]`` or ``[*batch]``;
    None for the paper's forms): ``[..., L, c] -> [..., L]`` (``dim=-1``) or, operands
    first, ``[c, ..., L] -> [..., L]`` (``dim=0``: a reduction over the leading dim runs
    along contiguous memory, several times faster for the few operands of ``&`` / ``|``).
    ``finite``: no operand can be +-inf (:func:`boltzmann`)."""
    if dim == -1:
        if form in ("squared", "softmax"):
            return wavg(v, beta, form)
        if form == "boltzmann":
            return boltzmann(v, beta, _lift(k, 2), finite=finite)
        if form == "lse":
            return prior_lse(v, beta, _lift(k, 2), _lift(k, 1))
    elif dim == 0:
        if form in ("squared", "softmax"):
            return (_front(weights_of(beta, form), v.ndim).to(v.dtype) * v).sum(0)
        if form == "boltzmann":
            return boltzmann(v, _front(beta, v.ndim), _lift(k, 1), dim=0, finite=finite)
        if form == "lse":
            return prior_lse(v, _front(beta, v.ndim), _lift(k, 1), _lift(k, 1), dim=0)
    else:
        raise ValueError(f"disjoin: the operand dim is -1 or 0, not {dim}.")
    raise ValueError(f"The smooth semantics has no lowering for weight form {form!r}.")


class _Lowering:
    """Node + step range -> closure ``(Columns(X), P) -> signal[..., hi-lo+1]``."""

    def __init__(self, problem: nnf.Problem, slots: tuple[ParamSlot, ...], form: str):
        self.states, self.consts, self.form = problem.states, problem.consts, form
        self.lam_of = {s.path: s.name for s in slots if s.kind == "lambda" and s.path is not None}
        self.beta_of = {s.path: s.name for s in slots if s.kind == "beta"}
        self.k_of = {s.path: s.name for s in slots if s.kind == "sharpness"}

    def run(self, node: nnf.Node, lo: int, hi: int, path: tuple[int, ...]) -> SmoothFn:
        kids = [self.run(c, *r, (*path, j)) for j, (c, r) in enumerate(
            zip(nnf.children(node), nnf.child_ranges(node, lo, hi), strict=True))]
        form = self.form
        if isinstance(node, nnf.Atom):
            f = lower_columns(node.expr, self.states, self.consts)
            return lambda C, P: f(Window(C, lo, hi))
        if isinstance(node, nnf.Const):
            value = node.value
            return lambda C, P: Window(C, lo, hi).full(value)
        lam, beta, kname = self.lam_of.get(path, "lam"), self.beta_of.get(path), self.k_of.get(path)

        finite = never_infinite(node)

        def disj(v, P, dim=-1):
            return disjoin(v, P[beta], form, P[kname] if kname is not None else None, dim,
                           finite)

        if isinstance(node, nnf.And | nnf.Or):
            def stacked(C, P):
                return torch.stack([k(C, P) for k in kids], 0)       # [c, ..., L]
            if isinstance(node, nnf.And):
                return lambda C, P: softmin(stacked(C, P), P[lam][1], P[lam][1], 0)
            return lambda C, P: disj(stacked(C, P), P, 0)
        if isinstance(node, nnf.Always | nnf.Eventually):
            (g,) = kids
            width = node.b - node.a + 1
            windows = ((lambda C, P: g(C, P).unsqueeze(-2)) if lo == hi
                       else (lambda C, P: g(C, P).unfold(-1, width, 1)))  # [..., L, width]
            if isinstance(node, nnf.Always):
                if width == 1:
                    return g

                def direct(C, P):
                    return softmin(windows(C, P), *P[lam])
            else:
                def direct(C, P):
                    return disj(windows(C, P), P)
            if finite and sliding.usable(width, hi - lo + 1):
                return _blocked(node, width, g, direct, form, lam, beta, kname)
            return direct
        if isinstance(node, nnf.Until):
            return _until(node.a, node.b, *kids, lam, disj)
        if isinstance(node, nnf.Release):
            if WEIGHT_FORMS[form].sharpness:
                return _release_valued(node.a, node.b, *kids, lam, beta, kname, form)
            return _release(node.a, node.b, *kids, lam, beta, form)
        raise TypeError(f"The smooth semantics has no lowering for {type(node).__name__}; add "
                        "it to stlsynth.semantics.smooth._Lowering.run.")


def never_infinite(node: nnf.Node) -> bool:
    """Whether the smooth value of ``node`` is never +-inf on finite trajectories: no
    ``true`` / ``false`` constant and only predicates that are
    :func:`~stlsynth.spec.ast.never_infinite` (softmin, the forms and until of finite
    values are finite)."""
    if isinstance(node, nnf.Atom):
        return ast.never_infinite(node.expr)
    if isinstance(node, nnf.Const):
        return math.isfinite(node.value)
    return all(never_infinite(c) for c in nnf.children(node))


def softmin_depth(node: nnf.Node) -> float:
    """A: the largest sum of ``log(arity)`` of the softmins on a path from ``node`` to a
    predicate, so that with one eta J is at most ``A / eta`` below the exact robustness.
    An ``&`` of k operands adds log k, ``G[a,b]`` log(b - a + 1), an until log(b + 1) (its
    inner flat softmin), a release log(b - a + 1) (its outer softmin); ``|`` and ``F`` add
    nothing (their forms are convex combinations, not softmins)."""
    if isinstance(node, nnf.Atom | nnf.Const):
        return 0.0
    if isinstance(node, nnf.And):
        return math.log(len(node.args)) + max(softmin_depth(c) for c in node.args)
    if isinstance(node, nnf.Or):
        return max(softmin_depth(c) for c in node.args)
    if isinstance(node, nnf.Always):
        return math.log(node.b - node.a + 1) + softmin_depth(node.arg)
    if isinstance(node, nnf.Eventually):
        return softmin_depth(node.arg)
    if isinstance(node, nnf.Until):
        return math.log(node.b + 1) + max(softmin_depth(node.left), softmin_depth(node.right))
    if isinstance(node, nnf.Release):
        return (math.log(node.b - node.a + 1)
                + max(softmin_depth(node.left), softmin_depth(node.right)))
    raise nnf.unhandled(node, "softmin_depth")


def scale_eta(problem: nnf.Problem) -> float:
    """The eta that puts the softmins' worst-case looseness ``A / eta``
    (:func:`softmin_depth`) at the formula's robustness ceiling
    (:func:`~stlsynth.spec.ceiling.robustness_ceiling`): ``A / ceiling``, so J's
    looseness is on the scale of the margins it can have; 0 where the ceiling is unbounded
    or not positive (no scale to match)."""
    from stlsynth.spec.ceiling import robustness_ceiling

    top = robustness_ceiling(problem)
    if not (math.isfinite(top) and top > 0):
        return 0.0
    return softmin_depth(problem.node) / top


def _blocked(node: nnf.Always | nnf.Eventually, width: int, g: SmoothFn, direct: SmoothFn,
             form: str, lam: str, beta: str | None, kname: str | None) -> SmoothFn:
    """``G`` / ``F`` over many overlapping windows of finite values by
    :mod:`~stlsynth.semantics.sliding` (the same values as ``direct`` up to rounding, a
    fraction of the cost); ``direct`` where it does not apply (per-trajectory betas, the
    paper's forms of ``F``)."""
    always = isinstance(node, nnf.Always)

    def per_row(x, R):                          # [] or [*batch, (1)] -> [] or [R, 1]
        return x if x.ndim == 0 else x.reshape(R, 1)

    def blocked(C, P):
        v = g(C, P)                                              # [..., L + width - 1]
        lead, R = v.shape[:-1], math.prod(v.shape[:-1])
        flat = v.reshape(R, v.shape[-1])                         # [R, L + width - 1]
        if always:
            eta = per_row(P[lam][1], R)                          # [] or [R, 1]
            out = sliding.sliding_logsumexp(flat * -eta, width) / -eta
            return out.reshape(*lead, -1)
        b = P[beta]
        if b.ndim != 1:
            return direct(C, P)
        k = per_row(P[kname], R)                                 # [] or [R, 1]
        if form == "boltzmann":
            out = sliding.sliding_boltzmann(flat, width, b, k)
        elif form == "lse":
            out = sliding.sliding_logsumexp(k * flat, width, torch.log_softmax(b, -1)) / k
        else:
            raise ValueError(f"_blocked: {form!r} has no blocked window form.")
        return out.reshape(*lead, -1)

    if not always and not WEIGHT_FORMS[form].sharpness:
        return direct
    return blocked


def _until(a: int, b: int, left: SmoothFn, right: SmoothFn, lam: str,
           disj: Callable[[torch.Tensor, dict[str, Any]], torch.Tensor]) -> SmoothFn:
    def until(C, P):
        eta3, eta2 = P[lam]
        lw = left(C, P).unfold(-1, b, 1) * -eta3                 # [..., L, b]: j = 0..b-1
        prefix = torch.logcumsumexp(lw, -1)                      # logsumexp over j' <= j
        rw = right(C, P).unfold(-1, b - a + 1, 1) * -eta3        # [..., L, K]: k = a..b
        return disj(sliding.until_choices(rw, prefix, a) / -eta3, P)

    return until



def _release(a: int, b: int, left: SmoothFn, right: SmoothFn, lam: str, beta: str, form: str
             ) -> SmoothFn:
    steps = torch.arange(a, b + 1)

    def release(C, P):
        raw = P[beta]                                            # [b+1] or [*batch, 1, b+1]
        if form == "softmax":
            w = torch.exp(raw - raw.amax(-1, keepdim=True))
        elif form == "squared":
            w = raw * raw
        else:
            raise ValueError(f"_release: {form!r} is not a value-independent form.")
        w0, wl = w[..., :1], w[..., 1:]
        lw = left(C, P).unfold(-1, b, 1)                         # [..., L, b]: j = 0..b-1
        rw = right(C, P).unfold(-1, b - a + 1, 1)                # [..., L, K]: k = a..b

        def upto_k(c):  # prefix sums over j < k for k = a..b (zero for k = 0)
            c = torch.cumsum(c, -1)
            return torch.cat([torch.zeros_like(c[..., :1]), c], -1)[..., a:]

        num = w0 * rw + upto_k(wl * lw)
        den = w0 + upto_k(wl)
        uniform = (rw + upto_k(lw)) / (steps.to(rw) + 1)
        ok = den > 0
        value = torch.where(ok, num / torch.where(ok, den, 1), uniform)
        return softmin(value, *P[lam])

    return release


def _release_valued(a: int, b: int, left: SmoothFn, right: SmoothFn, lam: str, beta: str,
                    kname: str, form: str) -> SmoothFn:
    """Release with a value-dependent form: for each candidate k = a..b the form over
    ``[r(t+k), l(t), .., l(t+k-1)]`` (one ``[..., L, K, b+1]`` tensor, masked), then softmin."""
    # mask[k - a, j]: entry j = 0 is r(t+k), entry 1 + i is l(t+i), used for i < k
    mask = torch.ones(b - a + 1, b + 1, dtype=torch.bool)
    for row, k in enumerate(range(a, b + 1)):
        mask[row, k + 1:] = False

    def release(C, P):
        lw = left(C, P).unfold(-1, b, 1)                         # [..., L, b]
        rw = right(C, P).unfold(-1, b - a + 1, 1)                # [..., L, K]
        K = b - a + 1
        v = torch.cat([rw.unsqueeze(-1), lw.unsqueeze(-2).expand(*lw.shape[:-1], K, b)], -1)
        raw = P[beta]                                            # [b+1] or [*batch, 1, b+1]
        raw = raw if raw.ndim == 1 else raw.unsqueeze(-2)        # -> [*batch, 1, 1, b+1]
        k, m = P[kname], mask.to(v.device)
        if form == "boltzmann":
            value = boltzmann(v, raw, _lift(k, 3), m)
        elif form == "lse":
            value = prior_lse(v, raw, _lift(k, 3), _lift(k, 2), m)
        else:
            raise ValueError(f"_release_valued: {form!r} is not a value-dependent form.")
        return softmin(value, *P[lam])

    return release
