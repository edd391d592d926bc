"""The explore stage: the multi-start's candidates. The first ``restarts * restart_iters``
iterations train ``restarts`` candidates for ``restart_iters`` each: candidate 0 from the
modules' own initialisation, the others from fresh random ones or, with
``warm_start="plan"`` when the first candidate neither meets the requirement on the
validation set nor satisfies the spec on a ``beta`` fraction of it (gradient ascent has not
found the satisfying behaviour), from controllers fitted to open-loop plans. Each is scored
as it ends (:mod:`~stlsynth.train.select`).

With ``multistart="until-feasible"`` (the default above ``LONG_HORIZON`` steps) the planned
candidates come first (starts ``1 .. restarts-1``, then the random start 0), their plans
are used from the outset, and the round ends at the first candidate that meets the
requirement on the validation set (``SearchState.ended_at``): at long horizons every
candidate costs time in proportion to the horizon, and the refinement continues the
feasible one anyway.

When no candidate of the first round met the requirement, :func:`escalation_eta` may ask
for a second round (:func:`escalate`, then :func:`explore` again): the same candidates,
plans found afresh, every eta started higher."""

from __future__ import annotations

from stlsynth.train.ascent import Iterate, Run, ascend
from stlsynth.train.certify import quick_validate
from stlsynth.train.options import until_feasible
from stlsynth.train.select import Candidate, SearchState, candidate_eta, keep, score

#: The largest eta of the default initial draw (lam ~ U[-1, 1], eta = lam^2 + 1).
DRAW_ETA_MAX = 2.0


def explore(run: Run, search: SearchState, it: Iterate
            ) -> tuple[SearchState, Iterate, bool]:
    """Run round ``search.rounds`` of the multi-start from the clock's iteration (0, the
    round's start, or a resumed iteration inside it) to its last candidate's end, or until
    the budget ends first.

    Returns:
        ``(search, it, ended)``: ``ended`` when this call scored the round's last candidate
        (then :func:`escalation_eta` and :func:`~stlsynth.train.select.select` decide what
        continues); False without a multi-start, past the round, or out of budget.
    """
    o, clock = run.prob.opts, run.clock
    K, R = o.restarts, o.restart_iters
    begin = search.round_begin
    end = begin + K * R
    if K <= 1 or search.ended_at is not None:
        return search, it, False
    if clock.iteration == 0 and _order(run.prob, 0) != 0:
        it = round_start(run, search)
    while clock.iteration < clock.total and not run.observer.stopped:
        i = clock.iteration
        if i > end:
            break
        if i > begin and (i - begin) % R == 0:  # a candidate ends here
            search = _end_candidate(run, search, it)
            if i == end:
                return search, it, True
            if until_feasible(o, run.prob.spec.horizon):
                if search.kept.score[0] > 0:
                    search.ended_at = i
                    clock.set_budget(o, begin, i)
                    return search, it, True
                if escalation_eta(run.prob, search) is not None:
                    return search, it, True  # the first failed at too low an eta: escalate
            it = start_candidate(run, search, _order(run.prob, ((i - begin) // R) % K))
        it = ascend(run, it, min(begin + ((i - begin) // R + 1) * R, clock.total))
    return search, it, False


def _order(prob, slot: int) -> int:
    """The start trained in a round's slot ``slot``: the slot itself, or under
    ``until-feasible`` the planned starts first (``1 .. restarts-1``, then 0)."""
    if not until_feasible(prob.opts, prob.spec.horizon):
        return slot
    return (slot + 1) % prob.opts.restarts


def round_start(run: Run, search: SearchState) -> Iterate:
    """A round's first candidate: start 0 (plans decided when it ends), or under
    ``until-feasible`` start 1, with the plans used from the outset (``warm_start="plan"``)."""
    prob = run.prob
    if _order(prob, 0) != 0 and search.use_plans is None:
        search.use_plans = prob.opts.warm_start == "plan"
    return start_candidate(run, search, _order(prob, 0))


def _end_candidate(run: Run, search: SearchState, it: Iterate) -> SearchState:
    """Score the candidate that ends at the clock's iteration and keep the better one; the
    round's first candidate decides whether the others begin from plans."""
    prob, o, i = run.prob, run.prob.opts, run.clock.iteration
    v = quick_validate(prob, run.val, it.theta, it.phi)
    s = score(o.rho, v)
    slot = ((i - search.round_begin) // o.restart_iters - 1) % o.restarts
    search = keep(search, Candidate(s, _order(prob, slot),
                                    search.rounds, it.planned, candidate_eta(prob, it.phi),
                                    it.clone()))
    if search.use_plans is None:
        search.use_plans = (o.warm_start == "plan" and not s[0]
                            and v["val_satisfied"] < o.beta)
    return search


def start_candidate(run: Run, search: SearchState, start: int) -> Iterate:
    """Candidate ``start``'s first iterate (a plan's fit where the round uses plans and the
    search found one for it; keep-best sees the fit itself, which may beat what its
    training makes of it)."""
    prob, o = run.prob, run.prob.opts
    theta, phi = prob.initial_flat(start, plan=bool(search.use_plans))
    planned = bool(search.use_plans) and prob.has_plan(start)
    it = Iterate.start(o, theta, phi, lr_base=o.plan_lr_scale if planned else 1.0,
                       planned=planned)
    if planned:
        run.observer.track(run, it)
    return it


def escalation_eta(prob, search: SearchState) -> float | None:
    """The eta a second multi-start round starts at, or None for no second round.

    :func:`~stlsynth.semantics.smooth.scale_eta` (A / ceiling, the eta at which the
    softmins' worst-case looseness is the formula's robustness ceiling), only with
    ``escalate``, without a given ``lam_init``, in the first round, when no candidate
    met the requirement and the kept one's largest eta is still below it: training
    has not tightened the bound to the formula's scale by itself (at the default
    start, 1 to 2, a formula with margins small against the number of minima it takes
    has J far looser than any margin it can have); and only where that eta is above
    the default draw's range."""
    from stlsynth.semantics.smooth import scale_eta
    from stlsynth.spec import nnf

    o, c = prob.opts, search.kept
    if not o.escalate or o.lam_init is not None or search.rounds > 1:
        return None
    if c is None or c.score[0] > 0:
        return None
    eta = scale_eta(nnf.resolve(prob.spec))
    if eta <= DRAW_ETA_MAX or not c.eta < eta:
        return None
    return eta


def escalate(run: Run, search: SearchState, eta: float) -> tuple[SearchState, Iterate]:
    """The second round's start: every eta of its candidates (and its plans) at ``eta``,
    the budget extended by a round, candidate 0 started; the caller rebuilds the step
    (its scales are found again at the new eta)."""
    search.rounds += 1
    search.round_begin = i = run.clock.iteration
    search.escalation = {"iteration": i, "eta": eta,
                         "first_round_plans_used": bool(search.use_plans),
                         "first_round_starts": i // run.prob.opts.restart_iters}
    run.prob.escalate(eta)
    search.use_plans = None  # decided again when the round's first candidate ends
    run.clock.set_budget(run.prob.opts, i)
    return search, round_start(run, search)
