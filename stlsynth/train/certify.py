"""The certify stage and the validations it shares with the others: the quick validation
of an iterate during training (:func:`quick_validate`, on the fixed validation set), the
final validation (:func:`validate`, Table I's columns), the certification
(:func:`certify`: ``P(robustness >= rho) >= beta`` at ``confidence`` on fresh scenarios) and
:func:`certify_result`, the stage itself: the returned iterate's metrics."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from stlsynth.rollout import CHUNK
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics import satisfied
from stlsynth.spec import nnf
from stlsynth.spec.ceiling import robustness_ceiling

if TYPE_CHECKING:
    from stlsynth.train.options import TrainOptions
    from stlsynth.train.problem import Problem


def quick_validate(prob: Problem, val: tuple[Tensor, dict], theta: Tensor, phi: Tensor
                   ) -> dict[str, float]:
    """The validation during training of the flat iterate ``theta [P]``, ``phi [Q]`` on the
    fixed validation set ``val = (x0 [n, s], params {name: [n]})``: ``val_performance``,
    ``val_J``, ``val_stat`` (:func:`feasible_stat`), ``val_robustness``, ``val_satisfied``."""
    x0, p = val
    with torch.no_grad():
        perf, J, traj = prob.evaluate(prob.plain(theta), phi, x0, p)
        rob = prob.rob_fn(traj)
    return {"val_performance": perf.double().mean().item(),
            "val_J": J.double().mean().item(), "val_stat": feasible_stat(prob, J, rob),
            "val_robustness": rob.double().mean().item(),
            "val_satisfied": satisfied(rob).double().mean().item()}


def validate(prob: Problem, theta: Tensor, phi: Tensor, n: int, seed: int,
             chunk: int = CHUNK) -> dict[str, float]:
    """The columns of the paper's Table I on ``n`` seeded scenarios: E[performance]
    (the spec's reward window), E[J], E[robustness], satisfied fraction, plus low quantiles."""
    perfs, js, robs = [], [], []
    with torch.no_grad():
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x0, p = sample_scenarios(prob.spec, prob.dynamics, a, b, seed=seed,
                                     dtype=prob.dtype, device=prob.device)
            perf, J, traj = prob.evaluate(theta, phi, x0, p)
            perfs.append(perf)
            js.append(J)
            robs.append(prob.rob_fn(traj))
    if not perfs:
        return {}
    perf, J, rob = torch.cat(perfs).double(), torch.cat(js).double(), torch.cat(robs).double()
    q = prob.opts.quantile
    return {"samples": n, "seed": seed, "E_performance": perf.mean().item(),
            "E_J": J.mean().item(), "E_robustness": rob.mean().item(),
            "satisfied": satisfied(rob).double().mean().item(),
            f"J_q{q:g}": torch.quantile(J, q).item(),
            "robustness_q0.05": torch.quantile(rob, 0.05).item(),
            "robustness_min": rob.min().item()}


def feasible_stat(prob: Problem, J: Tensor, rob: Tensor) -> float:
    """The statistic keep-best and the multi-start compare with ``rho`` on the validation
    set (``J``, exact ``rob`` ``[n]``): for ``tail`` the robustness that the certification
    would state on these samples (:func:`certified_bound`), else the decision statistic of
    J."""
    o = prob.opts
    if o.method == "tail":
        return certified_bound(rob, o.beta, o.confidence)[0]
    if o.decide == "quantile":
        return torch.quantile(J.double(), o.quantile).item()
    return J.double().mean().item()




def certified_bound(rob: Tensor, beta: float, confidence: float) -> tuple[float, int, int]:
    """``(r, m, n)``: with probability >= ``confidence`` over the draw of the ``n`` samples
    ``rob [n]``, P(robustness >= r) >= ``beta``, where ``r`` is the m-th smallest robustness
    and m the risk module's distribution-free rank (:func:`~stlsynth.risk.var_upper_rank`,
    the VaR upper bound of the losses ``-rob``). ``r = -inf`` (m = 0) when ``n`` is below
    :func:`~stlsynth.risk.samples_needed`."""
    from stlsynth.risk import var_upper_rank

    n = int(rob.numel())
    m = var_upper_rank(n, beta, confidence) or 0
    if m == 0:
        return -math.inf, 0, n
    return float(torch.kthvalue(rob.double().reshape(-1).cpu(), m).values), m, n


def certification_samples(o: TrainOptions) -> int:
    """The certification run's size: ``certify_samples``, or (None) ten times the
    order-statistic sample size of ``(beta, confidence)`` (:func:`~stlsynth.risk.
    samples_needed`, the smallest n whose largest loss bounds VaR_beta), at least 10000."""
    from stlsynth.risk import samples_needed

    if o.certify_samples is not None:
        return int(o.certify_samples)
    return max(10_000, 10 * samples_needed(o.beta, o.confidence))


def certify(prob: Problem, theta: Tensor, phi: Tensor, feasible_found: bool = True,
            chunk: int = CHUNK, returned: int | None = None, iterations: int | None = None,
            first_starts: int | None = None) -> dict:
    """Whether ``P(robustness >= rho) >= beta`` holds, at ``confidence``, on fresh scenarios
    (seed ``certify_seed``, distinct from training and validation).

    The statement is distribution-free: with n samples and m the risk module's rank
    (:func:`~stlsynth.risk.var_upper_rank`), the m-th smallest exact robustness ``r`` is,
    with probability >= confidence, a value that robustness reaches with probability >= beta;
    the requirement is certified when ``r >= rho``. ``returned``: the iteration of the
    iterate being certified, named in the statement when none was feasible;
    ``iterations``: the training's budget, named there (None: ``iters``); ``first_starts``:
    the multi-start's first round's candidates, named there (None: ``restarts``).

    Returns plain data: ``holds`` (bool), ``bound`` (r), ``rank`` (m), ``samples``, ``seed``,
    ``rho``, ``beta``, ``confidence``, ``below_rho`` (how many of the n samples have
    robustness < rho), ``statement`` (one sentence).
    """
    o = prob.opts
    n = certification_samples(o)
    robs, Js = [], []
    with torch.no_grad():
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x0, p = sample_scenarios(prob.spec, prob.dynamics, a, b, seed=o.certify_seed,
                                     dtype=prob.dtype, device=prob.device)
            _, J, traj = prob.evaluate(theta, phi, x0, p)
            robs.append(prob.rob_fn(traj))
            Js.append(J)
    rob = torch.cat(robs).double()
    r, m, _ = certified_bound(rob, o.beta, o.confidence)
    holds = bool(math.isfinite(r) and r >= o.rho)
    req = f"P(robustness >= {o.rho:g}) >= {o.beta:g}"
    below = int((rob < o.rho).sum())
    if holds:
        text = (f"Certified: {req} holds with confidence {o.confidence:g} ({n} fresh "
                f"scenarios, seed {o.certify_seed}: the smallest robustness but {m - 1} is "
                f"{r:.4f} >= {o.rho:g}).")
    else:
        plans = prob._plans
        planned = ("" if not plans else f" ({len(plans)} from open-loop plans, the best with "
                   f"robustness {plans[0].rob:.4f} from the initial set's centre)")
        iters = o.iters if iterations is None else iterations
        again = ("" if prob.escalated_eta is None else
                 f", then {o.restarts} more with every eta started at "
                 f"{prob.escalated_eta:.3g} (A / ceiling; none of the first met it)")
        first = o.restarts if first_starts is None else first_starts
        if again and first < o.restarts:  # the plans named are the second round's
            again, planned = again + planned, ""
        tried = (f"{first} start(s){planned}{again}, {iters} iterations, method "
                 f"{o.method}, batch {o.batch}")
        found = ("" if feasible_found else " No iterate met it on the validation set "
                 "during training either" + ("." if returned is None else
                 f"; the controller returned is the best effort there (iteration "
                 f"{returned}: the best performance among the iterates satisfying the spec "
                 f"at {o.beta:g} without the margin, else the one closest to it)."))
        gap = float((rob - torch.cat(Js).double()).mean())
        etas = prob.etas(phi)
        loose = ("" if not (gap > o.rho and etas) else
                 f" The smooth bound J that training raises averages {gap:.3g} below the "
                 f"exact robustness here, more than rho (eta = {min(etas):.3g}): a larger "
                 "initial eta tightens it (--lam-init L, or lam_init, gives eta = L^2 + 1; "
                 "docs/training.md).")
        top = robustness_ceiling(nnf.resolve(prob.spec))
        ceiling = ("" if not math.isfinite(top) else f" (No trajectory of this formula can "
                   f"have robustness above {top:.4g}, whatever the controller.)")
        text = (f"NOT certified: {req} at confidence {o.confidence:g} needs the robustness "
                f"of all but {max(m - 1, 0)} of {n} fresh scenarios (seed {o.certify_seed}) to "
                f"be >= {o.rho:g}; the smallest such value is {r:.4f} ({below} of {n} below "
                f"{o.rho:g}).{found} Tried: "
                f"{tried}. A smaller rho or beta, more iterations, a larger batch or larger "
                f"hidden layers may reach it.{loose}{ceiling}")
    return {"holds": holds, "bound": r, "rank": m, "samples": n, "seed": o.certify_seed,
            "rho": o.rho, "beta": o.beta, "confidence": o.confidence, "below_rho": below,
            "feasible_found": feasible_found, "statement": text}


def certify_result(prob: Problem, theta: Tensor, phi: Tensor, *, search, keep, clock,
                   returned: int, multiplier: float, runtime_s: float, interrupted: bool,
                   early_stop: dict, compile: str, first_phase: dict) -> dict:
    """The certify stage: the returned iterate (flat ``theta [P]`` as trained, ``phi
    [Q]``) loaded into the modules, its final validation, its certificate (unless
    ``certify_samples=0``) and the run's record: the multi-start
    (:func:`~stlsynth.train.select.multistart_record`), the final multiplier, runtime,
    iterations, the returned and the first feasible iteration (``first_feasible``: its
    iteration and the run's time then, the time to the first certified-quality iterate),
    the early stop and the robustness-first phase (``first_phase``,
    :func:`~stlsynth.train.ascent.first_phase_record`)."""
    from stlsynth.train.select import multistart_record

    o = prob.opts
    theta = prob.plain(theta)
    prob.load_flat(theta, phi)
    metrics = validate(prob, theta, phi, o.validation_samples, o.validation_seed)
    if o.certify_samples != 0:
        metrics["certificate"] = certify(prob, theta, phi, feasible_found=(
            keep.best is not None or not o.keep_best), returned=returned,
            iterations=clock.total, first_starts=(search.escalation or {}).get(
                "first_round_starts"))
    metrics["multistart"] = multistart_record(prob, search)
    metrics.update({"multiplier": multiplier, "runtime_s": runtime_s,
                    "iterations": clock.iteration, "best_iteration": returned,
                    "first_feasible_iteration": keep.first_feasible,
                    "interrupted": interrupted, "compile": compile,
                    "first_feasible": {"iteration": keep.first_feasible,
                                       "time_s": keep.first_feasible_s},
                    "early_stop": early_stop})
    metrics["robustness_first"] = first_phase
    return metrics
