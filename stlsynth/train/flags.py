"""The command line's view of the training options: the groups they are shown in (the
``stlsynth train --help`` panels), one line of help each and the boolean flags' names.
The CLI's flags are generated from :class:`~stlsynth.train.options.TrainOptions` and
these (a test checks that every field has a group and a help line)."""

from __future__ import annotations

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
    "plan_feedback": "warm-start plan: search plans in closed loop, each tracking its own "
                     "path with LQR gains (default: on above 150 steps of horizon where the "
                     "open loop can amplify an error more than 1e6 times over the horizon, "
                     "e.g. a pendulum held up).",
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
    "multistart": "all (every candidate) | until-feasible (plans first; the round ends at the "
                  "first candidate meeting the requirement). Default: until-feasible above "
                  "150 steps of horizon.",
    "early_stop": "Stop once the requirement holds on validation and the best feasible "
                  "performance has not risen (by more than --early-stop-tol x |best|) for N "
                  "validations after the multi-start; a constant reward (or none): at the "
                  "first validation meeting it. Needs --keep-best; 0: off.",
    "early_stop_tol": "The early stop's relative tolerance on the performance's rise.",
    "extend": "If no validation has met the requirement when the budget ends and the best "
              "validated statistic still rose over the last --early-stop validations, go on "
              "for up to this fraction of --iters more (stopping if it stalls). 0: never.",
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
    "feedforward": "A learned open-loop action per step added to the network's (default: "
                   "on above 150 steps of horizon, where a small network cannot hold a long "
                   "plan's actions).",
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
    "feedforward": "--feedforward/--no-feedforward",
    "plan_feedback": "--plan-feedback/--plan-open-loop",
    "robustness_first": "--robustness-first/--no-robustness-first",
    "compile": "--compile/--no-compile",
}

#: The option groups, in the order ``stlsynth train --help`` shows them (one panel each).
GROUPS: dict[str, tuple[str, ...]] = {
    "Requirement": ("rho", "beta", "confidence", "method", "seed"),
    "Budget": ("iters", "batch", "restarts", "restart_iters", "multistart", "early_stop",
               "early_stop_tol", "extend", "keep_best", "val_every", "val_samples"),
    "Optimiser": ("lr", "lr_stl", "betas", "betas_stl", "eps", "bias_correction",
                  "reset_every", "lr_schedule", "lr_final", "fresh_batch", "tau",
                  "grad_perf", "grad_stl", "decide", "decide_samples", "quantile",
                  "multiplier", "dual_lr", "multiplier_max", "robustness_first",
                  "first_perf_weight", "tail_set", "robustness_weight"),
    "Warm start": ("warm_start", "escalate", "plan_population", "plan_iters", "plan_milp",
                   "plan_window", "plan_feedback", "plan_lr_scale", "plan_warmup",
                   "plan_first_perf_weight"),
    "Controller": ("hidden", "activation", "init_scale", "init_out_scale", "time_scale",
                   "feedforward", "normalize", "normalize_cap"),
    "CBF (smooth semantics)": ("weights", "per_operator_lambda", "beta_init", "k_init",
                               "lam_init", "cbf_every_step"),
    "Runtime and final checks": ("device", "compile", "dtype", "threads",
                                 "validation_samples", "validation_seed", "certify_samples",
                                 "certify_seed"),
}
