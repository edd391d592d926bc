"""Training options: :class:`TrainOptions`, the presets and their checks (one declaration
per option; the CLI's flags are generated from these fields, :mod:`stlsynth.cli.cmd_train`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from stlsynth.errors import UsageError, arg, did_you_mean
from stlsynth.spec.model import Spec

METHODS = ("tail", "paper", "lagrangian", "primal-dual")
GRADS = ("max", "mean", "violators")
DECIDE = ("sample", "quantile", "mean")
SCHEDULES = ("constant", "cosine")
TAIL_SETS = ("hinge", "cvar")
WARM_STARTS = ("plan", "random")
#: When the warm start's mixed-integer planner (:mod:`stlsynth.train.milp`) is asked.
PLAN_MILP = ("best", "fallback", "first", "off")
BRANCHES = ("perf", "stl", "slow")  # the paper's lines 12 (both improved), 14 (STL), 16 (slow)

#: Seed offset of the fixed validation set used during training (keep-best, progress).
_VAL_SEED_OFFSET = 7_919
#: Default seed of the final validation samples (independent of the training seed).
FINAL_VALIDATION_SEED = 2_147_483_647
#: Default seed of the certification run (distinct from training, validation seeds).
CERTIFY_SEED = 1_000_000_007
#: Seeds used by a run are ``seed + offset`` (offsets below 2**40), so ``seed`` stays below
#: this to keep every one a valid generator seed.
MAX_TRAIN_SEED = 2**63 - 1 - 2**40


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
        cbf_every_step: update the CBF parameters (lambda, betas) with the STL gradient in
            every iteration, whatever the branch (they only tighten the lower bound J of the
            robustness; the paper updates them in the STL branch only).
        keep_best: return the best validated feasible iterate (the decision statistic on the
            validation set >= rho, highest mean performance), or, when no iterate is
            feasible, the best effort: the best-performing iterate that satisfies the
            spec at ``beta`` without the margin (validated statistic >= 0), else the
            one with the highest statistic; False: the last iterate.
        val_every, val_samples: validation period (iterations) and size during training.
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
            or ``cosine`` from ``lr`` down to ``lr_final * lr`` at the last iteration.
        hidden, activation, init_scale, time_scale: the controller (hidden None: the
            plugin's ``default_hidden``; init U[-init_scale, init_scale], the output layer
            then multiplied by ``init_out_scale``, so raw outputs start near 0; time input
            ``k * time_scale``, None: ``1 / horizon`` so it stays in [0, 1), the authors
            feed the raw step index, ``time_scale=1``).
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
    escalate: bool = True
    plan_population: int | None = None
    plan_iters: int = 800
    plan_lr_scale: float = 0.2
    plan_warmup: int = 50
    plan_first_perf_weight: float = 0.0
    plan_milp: str = "best"
    plan_window: int | None = None
    cbf_every_step: bool = True
    val_every: int = 100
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
#: ``multiplier=None``: the (initial) multiplier per method.
DEFAULT_MULTIPLIER = {"tail": 1.0, "paper": 0.0, "lagrangian": 1.0, "primal-dual": 10.0}
#: Defaults that differ per method (the dataclass defaults are the ``tail`` method's): the
#: per-sample methods keep the budget they were tuned on (docs/training.md).
METHOD_DEFAULTS: dict[str, dict[str, Any]] = {
    m: dict(iters=40000, batch=60, restart_iters=2500, val_samples=1000, compile=True,
         normalize=False, init_out_scale=1.0, warm_start="random", reset_every=1000,
         escalate=False)
    for m in ("paper", "lagrangian", "primal-dual")}


def initial_multiplier(o: TrainOptions) -> float:
    """The multiplier ``w`` at iteration 0 (the Lagrangian's fixed one)."""
    return DEFAULT_MULTIPLIER[o.method] if o.multiplier is None else float(o.multiplier)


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


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise UsageError(f'Invalid {arg(name)} "{value}".{did_you_mean(str(value), allowed)} '
                         f"Must be one of: {', '.join(allowed)}.")


def check_options(o: TrainOptions) -> None:
    """:class:`UsageError` naming the first bad option value."""
    from stlsynth.checks import check_count, check_seed

    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise UsageError(msg)

    _choice("method", o.method, METHODS)
    _choice("grad_perf", o.grad_perf, GRADS)
    _choice("grad_stl", o.grad_stl, GRADS)
    _choice("decide", o.decide, DECIDE)
    _choice("dtype", o.dtype, ("float32", "float64"))
    _choice("lr_schedule", o.lr_schedule, SCHEDULES)
    _choice("tail_set", o.tail_set, TAIL_SETS)
    _choice("warm_start", o.warm_start, WARM_STARTS)
    _choice("plan_milp", o.plan_milp, PLAN_MILP)
    need(o.plan_window is None or (isinstance(o.plan_window, int)
                                   and not isinstance(o.plan_window, bool)
                                   and o.plan_window >= 0),
         f"{arg('plan_window')} must be a whole number >= 0 (0: one program over the whole "
         f"horizon), or left unset (automatic), got {o.plan_window!r}.")
    need(isinstance(o.plan_warmup, int) and not isinstance(o.plan_warmup, bool)
         and o.plan_warmup >= 0, f"{arg('plan_warmup')} must be a whole number >= 0 (0: "
         f"no warm-up), got {o.plan_warmup!r}.")
    need(isinstance(o.plan_first_perf_weight, int | float)
         and math.isfinite(o.plan_first_perf_weight) and o.plan_first_perf_weight >= 0,
         f"{arg('plan_first_perf_weight')} must be a non-negative number, got "
         f"{o.plan_first_perf_weight!r}.")
    need(isinstance(o.normalize_cap, int | float) and not isinstance(o.normalize_cap, bool)
         and math.isfinite(o.normalize_cap) and o.normalize_cap >= 0,
         f"{arg('normalize_cap')} must be a number >= 0 (0: no cap), got "
         f"{o.normalize_cap!r}.")
    for name in ("plan_population", "plan_iters"):
        v = getattr(o, name)
        need((v is None and name == "plan_population")
             or (isinstance(v, int) and not isinstance(v, bool) and v >= 1),
             f"{arg(name)} must be a whole number >= 1, got {v!r}.")
    need(isinstance(o.plan_lr_scale, int | float) and math.isfinite(o.plan_lr_scale)
         and 0 < o.plan_lr_scale <= 1, f"{arg('plan_lr_scale')} must be in (0, 1] (a "
         f"fraction of {arg('lr')}), got {o.plan_lr_scale!r}.")
    need(o.warm_start == "random" or o.method == "tail",
         f"{arg('warm_start', o.warm_start)} is available with {arg('method', 'tail')} only; "
         f"use {arg('warm_start', 'random')} with {arg('method', o.method)}.")
    need(isinstance(o.threads, int) and not isinstance(o.threads, bool) and 0 <= o.threads
         <= 1024, f"{arg('threads')} must be a whole number from 0 (torch's default) to 1024, got "
         f"{o.threads!r}.")
    need(o.k_init is None or (isinstance(o.k_init, int | float) and math.isfinite(o.k_init)
                              and o.k_init > 0),
         f"{arg('k_init')} must be a finite number > 0, got {o.k_init!r}.")
    need(isinstance(o.init_out_scale, int | float) and math.isfinite(o.init_out_scale)
         and o.init_out_scale > 0, f"{arg('init_out_scale')} must be a finite number > 0, got "
         f"{o.init_out_scale!r}.")
    need(math.isfinite(o.first_perf_weight) and o.first_perf_weight >= 0,
         f"{arg('first_perf_weight')} must be a non-negative number, got "
         f"{o.first_perf_weight}.")
    need(math.isfinite(o.robustness_weight) and o.robustness_weight >= 0,
         f"{arg('robustness_weight')} must be a non-negative number, got {o.robustness_weight}.")
    need(math.isfinite(o.lr_final) and 0 < o.lr_final <= 1,
         f"{arg('lr_final')} must be in (0, 1] (a fraction of {arg('lr')}), got {o.lr_final}.")
    need(math.isfinite(o.rho), f"{arg('rho')} must be a finite number, got {o.rho}.")
    from stlsynth.risk import check_beta, check_confidence

    check_beta(o.beta)
    check_confidence(o.confidence)
    need(o.method != "tail" or o.batch * (1 - o.beta) >= 1,
         f"{arg('batch', o.batch)} is too small for {arg('beta', o.beta)}: the tail of the "
         "batch that the constraint averages needs at least one sample, batch * (1 - beta) "
         f">= 1. Use {arg('batch', math.ceil(1 / (1 - o.beta)))} or more.")
    need(math.isfinite(o.tau) and o.tau >= 1, f"{arg('tau')} must be >= 1 (the slow step is the "
         f"performance step divided by tau), got {o.tau}.")
    need(o.iters >= 0, f"{arg('iters')} must be >= 0, got {o.iters}.")
    need(isinstance(o.batch, int) and o.batch >= 1, f"{arg('batch')} must be a whole number >= 1, "
         f"got {o.batch!r}.")
    for name in ("lr", "lr_stl"):
        v = getattr(o, name)
        need(v is None or (math.isfinite(v) and v > 0), f"{arg(name)} must be a "
             f"positive number, got {v}.")
    for name in ("betas", "betas_stl"):
        v = getattr(o, name)
        need(v is None or (len(v) == 2 and all(0 <= b < 1 for b in v)),
             f"{arg(name)} must be two decay rates in [0, 1), got {v}.")
    need(o.eps > 0, f"{arg('eps')} must be positive, got {o.eps}.")
    need(o.reset_every >= 0, f"{arg('reset_every')} must be >= 0 (0: never), got {o.reset_every}.")
    need(0 < o.quantile < 1, f"{arg('quantile')} must be in (0, 1), got {o.quantile}.")
    need(o.decide_samples >= 1, f"{arg('decide_samples')} must be >= 1, got {o.decide_samples}.")
    need(o.restarts >= 1 and o.restart_iters >= 1, f"{arg('restarts')} and {arg('restart_iters')} "
         f"must be >= 1 ({arg('restarts', 1)}: a single start).")
    need(o.val_every >= 1 and o.val_samples >= 1, f"{arg('val_every')} and {arg('val_samples')} "
         "must be >= 1.")
    check_count(o.validation_samples, arg("validation_samples"))  # >= 1: Table I's columns
    need(o.init_scale > 0, f"{arg('init_scale')} must be positive, got {o.init_scale}.")
    need(o.time_scale is None or (math.isfinite(o.time_scale) and o.time_scale > 0),
         f"{arg('time_scale')} must be positive, got {o.time_scale}.")
    for name in ("seed", "validation_seed", "certify_seed"):
        v = check_seed(getattr(o, name), arg(name))
        need(v <= MAX_TRAIN_SEED, f"{arg(name)} must be a whole number from 0 "
             f"to {MAX_TRAIN_SEED} (2^63 - 1 - 2^40: the trainer derives its other seeds by "
             f"adding offsets below 2^40), got {v}.")
    need(o.certify_seed not in (o.seed, o.seed + 1, o.validation_seed),
         f"{arg('certify_seed', o.certify_seed)} must differ from the training seed, its draw seed "
         f"and {arg('validation_seed')}, so the certification runs on fresh scenarios.")
    need(o.certify_samples is None or (isinstance(o.certify_samples, int)
                                       and o.certify_samples >= 0),
         f"{arg('certify_samples')} must be a whole number >= 0 (0: no certification), got "
         f"{o.certify_samples!r}.")
    need(o.multiplier is None or (math.isfinite(o.multiplier) and o.multiplier >= 0),
         f"{arg('multiplier')} must be a non-negative number, got {o.multiplier}.")
    need(math.isfinite(o.dual_lr) and o.dual_lr >= 0,
         f"{arg('dual_lr')} must be a non-negative number, got {o.dual_lr}.")
    need(math.isfinite(o.multiplier_max) and o.multiplier_max >= initial_multiplier(o),
         f"{arg('multiplier_max')} must be a number >= the initial multiplier "
         f"{initial_multiplier(o)}, got {o.multiplier_max}.")
    if o.hidden is not None:
        need(len(o.hidden) >= 1 and all(int(h) == h and h >= 1 for h in o.hidden),
             f"{arg('hidden')} must be one or more positive whole layer sizes (e.g. two "
             f"layers of 16), got {o.hidden}.")



def plain_options(o: TrainOptions) -> dict:
    """The options as plain data (tuples as lists), for model files and logs."""
    d = asdict(o)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


#: One line of help per option, shown by ``stlsynth train --help`` (the CLI's flags are
#: generated from the fields of :class:`TrainOptions` and these texts; a test checks that
#: every field has one).
OPTION_HELP: dict[str, str] = {
    "rho": "The requirement's margin: P(robustness >= rho) >= beta (other methods: the margin "
           "on the smooth J).",
    "beta": "The requirement's probability (tail method: the constrained tail of the batch).",
    "confidence": "Confidence of the final certification statement.",
    "tau": "paper: slow-down of the performance step while the margin holds (>= 1).",
    "iters": "Training iterations.",
    "batch": "Sampled scenarios per iteration.",
    "fresh_batch": "Draw the batch afresh each iteration, or once.",
    "lr": "Step size (paper: of the performance update).",
    "lr_stl": "paper: step size of the STL update (default: --lr).",
    "betas": 'Adam decay rates, e.g. "0.95,0.95".',
    "betas_stl": "paper: decay rates of the STL moments (default: --betas).",
    "eps": "Added to Adam's second moment under the square root.",
    "bias_correction": "Adam's bias correction.",
    "reset_every": "Zero the moment buffers every N iterations (0: never).",
    "grad_perf": "paper: per-sample performance gradients to one: max | mean | violators.",
    "grad_stl": "paper: per-sample STL gradients to one: max | mean | violators.",
    "decide": "paper, primal-dual: what the margin is judged on: sample | quantile | mean.",
    "decide_samples": "Fresh initial states judged by --decide sample (worst of them).",
    "quantile": "Quantile of J for --decide quantile.",
    "keep_best": "Return the best validated feasible iterate (none feasible: the one "
                 "closest to the requirement), or the last one.",
    "restarts": "Multi-start: initialisations tried, the best on validation continues "
                "(1: a single start).",
    "restart_iters": "Iterations per multi-start candidate.",
    "warm_start": "Multi-start candidates after the first: plan (when the first misses the "
                  "requirement, fitted to the best open-loop plans of a population search) | "
                  "random.",
    "escalate": "When no multi-start candidate meets the requirement and the kept one's "
                "eta is below A / ceiling (J looser than the formula's robustness ceiling "
                "allows), run the multi-start once more with eta started there (without "
                "--lam-init).",
    "plan_population": "warm-start plan: open-loop sequences searched at once (default: "
                       "12800 / horizon, in [64, 512]).",
    "plan_milp": "warm-start plan: the mixed-integer planner, for linear dynamics and "
                 "piecewise-affine predicates: best (it seeks only plans more robust than "
                 "the best searched one, and such a plan leads) | fallback (asked only "
                 "when no searched plan reaches --rho) | first (its plan always leads) | "
                 "off.",
    "plan_window": "warm-start plan: the mixed-integer planner's receding window in steps "
                   "(default: 40 above 150 steps of horizon, else the whole horizon; 0: "
                   "always the whole horizon).",
    "plan_lr_scale": "warm-start plan: a planned candidate's step size as a fraction of "
                     "--lr.",
    "plan_warmup": "warm-start plan: a planned candidate's step size rises linearly over "
                   "its first N iterations (0: none).",
    "plan_first_perf_weight": "warm-start plan: a planned candidate's performance weight "
                              "in its robustness-first phase.",
    "plan_iters": "warm-start plan: gradient steps of the plan search, at most (it stops "
                  "early once enough plans reach --rho).",
    "cbf_every_step": "paper: update lambda and the betas in every iteration, or only in "
                      "the STL branch (the paper).",
    "val_every": "Validate (keep-best) every N iterations.",
    "val_samples": "Validation samples during training.",
    "normalize_cap": "A state's input scale is at most this times the width of the spec's "
                     "thresholds and initial set along it (0: no cap).",
    "normalize": "Feed the controller states normalised by the mean and spread they have "
                 "in rollouts of the initial controller (folded into the first layer).",
    "robustness_first": "tail: ignore the performance until the batch meets the tail "
                        "constraint (per multi-start candidate).",
    "robustness_weight": "tail: weight of mean(J) in the objective, in the performance's "
                         "normalised units (0: only the requirement counts).",
    "first_perf_weight": "tail: the performance's weight (relative to the constraint) during "
                         "the robustness-first phase; 0: J alone.",
    "tail_set": "tail: the samples the constraint pushes: hinge (the k worst and every one "
                "below rho) | cvar (the k worst).",
    "lr_schedule": "Step-size schedule after the multi-start: constant | cosine (tail).",
    "lr_final": "cosine: the final step size as a fraction of --lr.",
    "hidden": "Hidden sizes, e.g. 5 or 16,16 (default: the plugin's).",
    "activation": "Hidden activation.",
    "init_scale": "Initial weights U[-s, s].",
    "time_scale": "The controller's time input is k * this (default 1/horizon; the "
                  "authors: 1).",
    "weights": "Weighted-average form of the smooth semantics (default: the spec's).",
    "per_operator_lambda": "One smoothing lambda per conjunctive operator.",
    "beta_init": "Initial value of every beta of the smooth semantics.",
    "init_out_scale": "Factor on the initial output layer (small: raw outputs start near 0).",
    "k_init": "Initial sharpness k of the boltzmann / lse weight forms (trained from there).",
    "lam_init": "Initial lambda (default: U[-1, 1]).",
    "method": "tail (P(robustness >= rho) >= beta via the batch's tail, the default) | paper "
              "(Algorithm 2) | lagrangian (eq. 9, fixed multiplier) | primal-dual.",
    "multiplier": "Initial multiplier (lagrangian: the fixed one).",
    "dual_lr": "tail, primal-dual: step of the multiplier's dual ascent.",
    "multiplier_max": "tail, primal-dual: cap of the multiplier.",
    "seed": "Seed of initialisation and every draw.",
    "device": "cpu | cuda | cuda:N.",
    "compile": "Use torch.compile for the iteration (default: on for the per-sample methods).",
    "dtype": "float32 | float64.",
    "threads": "torch threads while training (0: torch's default, all cores).",
    "validation_samples": "Fresh samples of the final validation.",
    "validation_seed": "Seed of the final validation.",
    "certify_samples": "Fresh scenarios of the certification (default: 10x the order-"
                       "statistic size for beta, confidence; 0: none).",
    "certify_seed": "Seed of the certification (distinct from the others).",
}

#: Flag names of the boolean options (``--on/--off``).
BOOL_FLAGS: dict[str, str] = {
    "fresh_batch": "--fresh-batch/--fixed-batch",
    "bias_correction": "--bias-correction/--no-bias-correction",
    "keep_best": "--keep-best/--keep-last",
    "escalate": "--escalate/--no-escalate",
    "cbf_every_step": "--cbf-every-step/--cbf-stl-branch-only",
    "per_operator_lambda": "--per-operator-lambda/--one-lambda",
    "normalize": "--normalize/--no-normalize",
    "robustness_first": "--robustness-first/--no-robustness-first",
    "compile": "--compile/--no-compile",
}
