"""The checks of the training options (:func:`check_options`) and the value sets they
check against; :mod:`stlsynth.train.options` re-exports them. (``o`` below is a
:class:`~stlsynth.train.options.TrainOptions`; this module does not import it, so the two
import no cycle.)"""

from __future__ import annotations

import math

from stlsynth.errors import UsageError, arg, did_you_mean

METHODS = ("tail", "paper", "lagrangian", "primal-dual")
GRADS = ("max", "mean", "violators")
DECIDE = ("sample", "quantile", "mean")
SCHEDULES = ("constant", "cosine")
TAIL_SETS = ("hinge", "cvar")
WARM_STARTS = ("plan", "random")
MULTISTARTS = ("all", "until-feasible")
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
#: ``multiplier=None``: the (initial) multiplier per method.
DEFAULT_MULTIPLIER = {"tail": 1.0, "paper": 0.0, "lagrangian": 1.0, "primal-dual": 10.0}

def initial_multiplier(o) -> float:
    """The multiplier ``w`` at iteration 0 (the Lagrangian's fixed one)."""
    return DEFAULT_MULTIPLIER[o.method] if o.multiplier is None else float(o.multiplier)



def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise UsageError(f'Invalid {arg(name)} "{value}".{did_you_mean(str(value), allowed)} '
                         f"Must be one of: {', '.join(allowed)}.")


def check_options(o) -> None:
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
    if o.multistart is not None:
        _choice("multistart", o.multistart, MULTISTARTS)
    _choice("plan_milp", o.plan_milp, PLAN_MILP)
    need(o.plan_window is None or (isinstance(o.plan_window, int)
                                   and not isinstance(o.plan_window, bool)
                                   and o.plan_window >= 0),
         f"{arg('plan_window')} must be a whole number >= 0 (0: one program over the whole "
         f"horizon), or left unset (automatic), got {o.plan_window!r}.")
    need(o.plan_feedback is None or isinstance(o.plan_feedback, bool),
         f"{arg('plan_feedback')} must be true, false or left unset (automatic: on above "
         f"150 steps where the open loop is ill-conditioned), got {o.plan_feedback!r}.")
    need(o.feedforward is None or isinstance(o.feedforward, bool),
         f"{arg('feedforward')} must be true, false or left unset (automatic: on above "
         f"150 steps), got {o.feedforward!r}.")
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
    need(isinstance(o.early_stop, int) and not isinstance(o.early_stop, bool)
         and o.early_stop >= 0, f"{arg('early_stop')} must be a whole number of validations "
         f">= 0 (0: off), got {o.early_stop!r}.")
    for name, what in (("early_stop_tol", "a relative tolerance"),
                       ("extend", "a fraction of the budget; 0: never")):
        v = getattr(o, name)
        need(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
             and v >= 0, f"{arg(name)} must be a number >= 0 ({what}), got {v!r}.")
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


def check_training_memory(n_states: int, n_controls: int, hidden, horizon: int,
                          o, device, item_bytes: int) -> None:
    """:class:`UsageError` before anything is allocated when training would need more
    memory than ``device`` has available (the shared :func:`stlsynth.checks.check_memory`):
    the controller with gradients and Adam's moments applied to the larger of the batch and
    the validation set over every step of the rollout, and the per-sample parameter copies
    ``[2N, P]`` of ``method="paper"``."""
    from stlsynth.checks import check_memory, controller_bytes

    rows = max(o.batch, o.val_samples) * (horizon + 1)
    need = controller_bytes(n_states, n_controls, hidden, rows, item_bytes, grad=True)
    if o.method == "paper":
        need += 8 * o.batch * controller_bytes(n_states, n_controls, hidden, 0, item_bytes)
    check_memory(need, f"Training a controller with hidden sizes {list(hidden)} on batches "
                 f"of {o.batch}", f"Choose smaller {arg('hidden')} layer sizes (e.g. two layers "
                 f"of 16) or a smaller {arg('batch')}.", device)
