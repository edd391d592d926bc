"""Training options: :class:`TrainOptions`, the presets and their checks (one declaration
per option; the CLI's flags are generated from these fields, :mod:`stlsynth.cli.cmd_train`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from stlsynth.errors import UsageError, did_you_mean
from stlsynth.spec.model import Spec
from stlsynth.train.flags import BOOL_FLAGS, GROUPS, OPTION_HELP  # noqa: F401  (re-exported)
from stlsynth.train.option_checks import (  # noqa: F401  (re-exported)
    _VAL_SEED_OFFSET,
    BRANCHES,
    CERTIFY_SEED,
    DECIDE,
    DEFAULT_MULTIPLIER,
    FINAL_VALIDATION_SEED,
    GRADS,
    MAX_TRAIN_SEED,
    METHODS,
    PLAN_MILP,
    SCHEDULES,
    TAIL_SETS,
    WARM_STARTS,
    check_options,
    initial_multiplier,
)

#: Horizons above this many steps are long: the mixed-integer planner plans over receding
#: windows there (:func:`~stlsynth.train.plan.milp_window`) and the controller gets a
#: feed-forward table (:func:`feedforward_steps`).
LONG_HORIZON = 150


@dataclass(frozen=True)
class TrainOptions:
    """Every training option (defaults: the ``tail`` method's; :data:`METHOD_DEFAULTS` holds
    the per-sample methods' own, docs/training.md).

    Attributes:
        rho: the requirement's margin, P(robustness >= rho) >= beta (the per-sample methods:
            the margin on the smooth CBF J).
        tau: slow-down of the performance step while the margin holds.
        iters: iterations.
        batch: sampled scenarios per iteration (the set I-hat). None: for ``tail``
            ``max(1000, ceil(10 / (1 - beta)))``, so the constrained tail holds at least ten
            scenarios (thousands for beta near 1); 60 for the per-sample methods.
        fresh_batch: draw the batch afresh each iteration (False: once, at the start).
        lr, lr_stl: step sizes of the performance and STL updates (lr_stl None: lr).
        betas, betas_stl: Adam decay rates of the two moment buffers (betas_stl None: betas).
        eps: added to the second moment under the square root.
        bias_correction: Adam's bias correction (the authors' code has none).
        reset_every: zero both moment buffers every so many iterations (0: never; the
            per-sample methods: 1000, the paper's).
        grad_perf, grad_stl: reduction of per-sample gradients: max | mean | violators.
        decide: what the switching rule judges: sample | quantile | mean.
        decide_samples: fresh initial states for ``decide="sample"`` (the paper: 1).
        quantile: the quantile of the batch's J for ``decide="quantile"``.
        restarts, restart_iters: multi-start: the first ``restarts * restart_iters``
            iterations train ``restarts`` differently seeded initialisations for
            ``restart_iters`` each; the rest continues the best of them (feasible on the
            validation set, then highest performance). ``restarts=1``: a single start.
        warm_start: how multi-start candidates after the first begin: ``plan`` (when the
            first candidate misses the requirement on the validation set, each from a
            controller fitted to one of the best distinct open-loop plans that a population
            search finds, :mod:`stlsynth.train.plan`, random where it finds fewer; when it
            meets it, as ``random``) or ``random`` (differently seeded initialisations).
        multistart: how a multi-start round runs: ``all`` (every candidate for
            ``restart_iters``, random candidate 0 first) or ``until-feasible`` (the planned
            candidates first, candidate 0 last, and the round ends at the first candidate
            that meets the requirement on the validation set; every candidate costs time in
            proportion to the horizon). None (default): ``until-feasible`` above
            :data:`LONG_HORIZON` steps, else ``all``.
        escalate: when no multi-start candidate meets the requirement on the validation
            set and the kept one's eta is below :func:`~stlsynth.semantics.smooth.
            scale_eta` (A / ceiling: J's worst-case looseness at the formula's robustness
            ceiling), run the multi-start once more with every eta started there, fresh
            plans included, where that is above the default draw's range (eta > 2) and
            ``lam_init`` is not given; the second round adds ``restarts *
            restart_iters`` iterations, and the best candidate of both rounds continues.
        plan_population, plan_iters: the plan search: open-loop sequences optimised at
            once (None: 12800 / horizon, clipped to [64, 512]), and their gradient steps at
            most (the worse half resampled near the best every 50; an early stop once
            enough plans reach rho and the best stops rising).
        plan_lr_scale: a candidate that begins from a plan trains at this times the step
            size (and keeps it, times the schedule, if it continues).
        plan_warmup: a candidate that begins from a plan raises its step size linearly
            over its first so many iterations (0: none): Adam's first bias-corrected
            steps move every coordinate by the full step size, which throws a fit off its
            plan.
        plan_first_perf_weight: ``first_perf_weight`` of a candidate that begins from a
            plan (its robustness-first phase; the fit does not start saturated, which is
            what the small performance term guards a random start against).
        plan_milp: the mixed-integer planner (:mod:`stlsynth.train.milp`; linear dynamics
            and piecewise-affine predicates only), asked where it applies when plans are
            used: ``best`` puts its plan first when it is more robust than the best
            searched plan (from the initial set's centre), and its first solve seeks only
            such plans (:func:`~stlsynth.train.plan.milp_margin_floor`); ``fallback`` the
            same without the floor, but asks it only when no searched plan reaches rho (the
            default of files recorded before ``best``); ``first`` always puts it first;
            ``off`` never asks it.
        plan_window: the planner's receding window in steps (:func:`~stlsynth.train.plan.
            milp_window`): None gives 40 above 150 steps of horizon (one program over the
            whole horizon below), 0 never a window, N a window of N steps where the horizon
            exceeds N.
        plan_feedback: search the plans in closed loop (:func:`~stlsynth.train.
            closed_loop.plan_feedback`: each member tracks its own path with LQR gains,
            relinearised at every restart of the search): None (default) where the horizon
            exceeds 150 steps and the open loop is ill-conditioned (a step's Jacobian can
            amplify an error more than 1e6 times over the horizon, as on a pendulum held
            up), else open loop.
        cbf_every_step: update the CBF parameters (lambda, betas) with the STL gradient in
            every iteration, whatever the branch (they only tighten the lower bound J of the
            robustness; the paper updates them in the STL branch only).
        keep_best: return the best validated feasible iterate (the decision statistic on the
            validation set >= rho, highest mean performance), or, when no iterate is
            feasible, the best effort: the best-performing iterate that satisfies the
            spec at ``beta`` without the margin (validated statistic >= 0), else the
            one with the highest statistic; False: the last iterate.
        val_every, val_samples: validation period (iterations) and size during training.
        early_stop, early_stop_tol: the early stop (:mod:`~stlsynth.train.early_stop`):
            stop once the requirement holds on validation and the best feasible
            performance rose by at most ``early_stop_tol * |best|`` over ``early_stop``
            validations (a constant reward: at the first validation meeting it); 0: off.
        extend: with the early stop, where no validation met the requirement by the
            budget's end and the best validated statistic still rises, the budget grows
            once by ``extend * iters`` (ending if the statistic stalls); 0: never.
        normalize: train the controller on normalised states (:meth:`~stlsynth.train.
            problem.Problem.controller_views`; default on for ``tail``).
        normalize_cap: a state's input scale is at most this times the width of the
            spec's geometry along it (:meth:`~stlsynth.train.problem.Problem.geometry`);
            0: no cap.
        robustness_first: ``tail``: the performance term weighs only ``first_perf_weight``
            and the multiplier is held until the batch first meets the tail constraint
            (again for each multi-start candidate).
        first_perf_weight: ``tail``: the performance's weight in that phase, relative to
            the constraint term (normalised units; 0: J alone).
        tail_set: ``tail``: the samples whose J the constraint term pushes up: ``hinge``
            (the ``k`` worst of the batch and every sample below ``rho``, so a batch far
            from the requirement moves all its violators, not only its worst few) or
            ``cvar`` (exactly the ``k`` worst). The constraint and the multiplier use the
            tail mean of the ``k`` worst either way.
        robustness_weight: ``tail``: kappa, the weight of the mean smooth robustness in the
            objective (normalised like the performance); 0: margin beyond the requirement
            earns nothing.
        lr_schedule, lr_final: ``tail``: the step size after the multi-start, ``constant``
            or ``cosine`` from ``lr`` down to ``lr_final * lr`` at the last iteration (from
            the first scheduled validation meeting the requirement where that comes after
            the multi-start; until then ``lr``).
        hidden, activation, init_scale, time_scale: the controller (hidden None: the
            plugin's ``default_hidden``; init U[-init_scale, init_scale], the output layer
            then multiplied by ``init_out_scale``, so raw outputs start near 0; time input
            ``k * time_scale``, None: ``1 / horizon`` so it stays in [0, 1), the authors
            feed the raw step index, ``time_scale=1``).
        feedforward: the controller's per-step feed-forward table (``Controller``'s
            ``feedforward``, one row per step of the horizon): None (default) gives one
            above :data:`LONG_HORIZON` steps, where a small network cannot hold a long
            plan's actions; True / False always / never.
        weights: weighted-average form (None: the spec's), per_operator_lambda.
        beta_init, lam_init: initial CBF parameters (lam_init None: U[-1, 1]).
        k_init: initial sharpness of the value-dependent weight forms (``boltzmann``,
            ``lse``; trained from there): small k averages over the steps of ``F`` and the
            operands of ``|``, large k approaches their max (None: the semantics'
            :data:`~stlsynth.semantics.smooth.DEFAULT_K_INIT`).
        method: ``tail`` (the default: the beta-tail constraint, :mod:`stlsynth.train.tail`),
            ``paper`` (Algorithm 2), ``lagrangian`` (eq. 9, fixed multiplier) or
            ``primal-dual`` (eq. 9 with the multiplier adapted by dual ascent on the margin).
        multiplier: the Lagrangian's fixed multiplier, or the initial one of ``tail`` and
            ``primal-dual`` (None: :data:`DEFAULT_MULTIPLIER` of the method).
        dual_lr, multiplier_max: the dual step size and the multiplier's cap (``tail``,
            ``primal-dual``).
        seed: seeds initialisation and every draw.
        device: cpu | cuda | cuda:N.  compile: use torch.compile.  dtype: float32 | float64.
        threads: torch intra-op threads while training (restored after; 0: torch's default).
            One by default: the iteration is thousands of small operations, which extra
            threads slow down (eight times on this project's busy 2-core machine).
        validation_samples, validation_seed: the final validation.
        beta, confidence: the requirement ``P(robustness >= rho) >= beta`` (the ``tail``
            method enforces it on the batch's smooth J; every method's result is certified
            against it at ``confidence``).
        certify_samples, certify_seed: the certification run (None: ten times the order-
            statistic sample size of (beta, confidence), at least 10000; 0: none).
    """

    rho: float = 0.3
    beta: float = 0.99
    confidence: float = 0.95
    tau: float = 10.0
    iters: int = 2000
    batch: int | None = None
    fresh_batch: bool = True
    lr: float = 0.05
    lr_stl: float | None = None
    betas: tuple[float, float] = (0.95, 0.95)
    betas_stl: tuple[float, float] | None = None
    eps: float = 1e-7
    bias_correction: bool = True
    reset_every: int = 0
    grad_perf: str = "mean"
    grad_stl: str = "violators"
    decide: str = "quantile"
    decide_samples: int = 1
    quantile: float = 0.03
    keep_best: bool = True
    restarts: int = 4
    restart_iters: int = 200
    warm_start: str = "plan"
    multistart: str | None = None
    escalate: bool = True
    plan_population: int | None = None
    plan_iters: int = 800
    plan_lr_scale: float = 0.2
    plan_warmup: int = 50
    plan_first_perf_weight: float = 0.0
    plan_milp: str = "best"
    plan_window: int | None = None
    plan_feedback: bool | None = None
    cbf_every_step: bool = True
    val_every: int = 100
    early_stop: int = 5
    early_stop_tol: float = 1e-3
    extend: float = 0.5
    val_samples: int = 2000
    normalize: bool = True
    normalize_cap: float = 2.0
    robustness_first: bool = True
    first_perf_weight: float = 0.1
    tail_set: str = "hinge"
    robustness_weight: float = 0.0
    lr_schedule: str = "cosine"
    lr_final: float = 0.1
    hidden: tuple[int, ...] | None = None
    activation: str = "tanh"
    init_scale: float = 1.0
    init_out_scale: float = 0.1
    time_scale: float | None = None
    feedforward: bool | None = None
    weights: str | None = None
    per_operator_lambda: bool = False
    beta_init: float = 1.0
    k_init: float | None = None
    lam_init: float | None = None
    method: str = "tail"
    multiplier: float | None = None
    dual_lr: float = 1.0
    multiplier_max: float = 1000.0
    seed: int = 0
    device: str = "cpu"
    compile: bool = False
    dtype: str = "float32"
    threads: int = 1
    validation_samples: int = 10000
    validation_seed: int = FINAL_VALIDATION_SEED
    certify_samples: int | None = None
    certify_seed: int = CERTIFY_SEED


    def grouped(self) -> dict[str, dict[str, Any]]:
        """The options by concern (:data:`~stlsynth.train.flags.GROUPS`: requirement,
        budget, optimiser, warm start, controller, CBF, runtime), ``{group: {name:
        value}}``; the fields stay flat, so a model file records each value once."""
        return {g: {n: getattr(self, n) for n in names} for g, names in GROUPS.items()}

    def __post_init__(self) -> None:
        if self.batch is None and isinstance(self.beta, float | int) and 0 < self.beta < 1:
            object.__setattr__(self, "batch", default_batch(self.beta))


def default_batch(beta: float) -> int:
    """The ``tail`` method's default batch for ``beta``: at least ten scenarios in the
    constrained tail, at least 1000."""
    return max(1000, math.ceil(round(10 / (1 - beta), 6)))


#: ``--preset paper``: Algorithm 2 as printed, with the authors' settings (REFERENCE.md).
PAPER_PRESETS: dict[str, dict[str, Any]] = {
    "unicycle": dict(method="paper", tau=100.0, batch=60, lr=0.1, betas=(0.95, 0.95),
                     bias_correction=False, reset_every=1000, grad_perf="max", grad_stl="max",
                     decide="sample", decide_samples=1, keep_best=False, cbf_every_step=False,
                     init_scale=1.0, time_scale=1.0, restarts=1, iters=40000),
    "quadrotor": dict(method="paper", tau=5e4, batch=20, lr=0.01, betas=(0.99, 0.99),
                      betas_stl=(0.5, 0.5), bias_correction=False, reset_every=400,
                      grad_perf="max", grad_stl="max", decide="sample", decide_samples=1,
                      keep_best=False, cbf_every_step=False, time_scale=1.0, restarts=1,
                      iters=10000),
}
_PAPER_GENERIC = dict(PAPER_PRESETS["unicycle"])
PRESETS = ("default", "paper")

#: Defaults that differ per method (the dataclass defaults are the ``tail`` method's): the
#: per-sample methods keep the budget they were tuned on (docs/training.md).
METHOD_DEFAULTS: dict[str, dict[str, Any]] = {
    m: dict(iters=40000, batch=60, restart_iters=2500, val_samples=1000, compile=True,
         normalize=False, init_out_scale=1.0, warm_start="random", reset_every=1000,
         escalate=False)
    for m in ("paper", "lagrangian", "primal-dual")}



def make_options(spec: Spec | None = None, preset: str | None = None, **overrides: Any
                 ) -> TrainOptions:
    """Options from a preset (``default`` or ``paper``, the latter per dynamics) plus overrides.

    Raises:
        UsageError: an unknown preset, option name or option value.
    """
    names = {f.name for f in fields(TrainOptions)}
    unknown = [k for k in overrides if k not in names]
    if unknown:
        raise UsageError(f'Unknown training option "{unknown[0]}".'
                         f"{did_you_mean(unknown[0], names)} Options: {', '.join(sorted(names))}.")
    base: dict[str, Any] = {}
    if preset not in (None, "default"):
        if preset != "paper":
            raise UsageError(f'Unknown preset "{preset}".{did_you_mean(preset, PRESETS)} '
                             f"Choose one of: {', '.join(PRESETS)}.")
        dyn = spec.dynamics if spec is not None else None
        base = dict(PAPER_PRESETS.get(dyn or "", _PAPER_GENERIC))
    given = {k: v for k, v in overrides.items() if v is not None}
    method = given.get("method", base.get("method", TrainOptions.method))
    opts = TrainOptions(**{**METHOD_DEFAULTS.get(method, {}), **base, **given})
    check_options(opts)
    return opts



def plain_options(o: TrainOptions) -> dict:
    """The options as plain data (tuples as lists), for model files and logs."""
    d = asdict(o)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


def feedforward_steps(opts: TrainOptions, horizon: int) -> int:
    """The rows of the controller's feed-forward table under ``opts.feedforward`` at
    ``horizon``: ``horizon`` when on (None: above :data:`LONG_HORIZON` steps), else 0."""
    on = horizon > LONG_HORIZON if opts.feedforward is None else opts.feedforward
    return int(horizon) if on else 0


def until_feasible(opts: TrainOptions, horizon: int) -> bool:
    """Whether the multi-start runs ``until-feasible`` (``opts.multistart``; None: above
    :data:`LONG_HORIZON` steps)."""
    mode = opts.multistart or ("until-feasible" if horizon > LONG_HORIZON else "all")
    return mode == "until-feasible"
