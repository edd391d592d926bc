"""The select stage: score each multi-start candidate on the validation set as it ends
(:func:`score`), keep the best one (:func:`keep`), and hand it to the refinement with
the reasons it was kept (:func:`select`, :func:`multistart_record`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from torch import Tensor

from stlsynth.train.ascent import Iterate
from stlsynth.train.options import until_feasible

if TYPE_CHECKING:
    from stlsynth.train.problem import Problem


@dataclass
class Candidate:
    """A scored multi-start candidate: ``score`` ([1, performance] when it meets the
    requirement on the validation set, else [0, its statistic]), which ``start`` of which
    ``round`` it was, whether it began from a plan, its largest ``eta``, and its iterate
    (optimiser state included: the refinement continues it)."""

    score: list
    start: int
    round: int
    planned: bool
    eta: float
    iterate: Iterate

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the checkpoint keys of earlier versions)."""
        return {"score": self.score, "start": self.start, "round": self.round,
                "planned": self.planned, "eta": self.eta,
                **{k: v for k, v in self.iterate.to_dict().items() if k != "planned"}}

    @classmethod
    def from_dict(cls, c: dict, dev) -> Candidate:
        it = Iterate.from_dict(c, dev)
        return cls(list(c["score"]), int(c["start"]), int(c.get("round", 1)),
                   bool(c.get("planned", False)), float(c.get("eta", math.inf)), it)


@dataclass
class SearchState:
    """The multi-start's state (explore and select own it): the round (2 after an
    escalation), whether this round's candidates after the first begin from plans (None:
    decided when its first candidate ends), the escalation (plain data), the best
    candidate so far, the iteration an ``until-feasible`` round ended at before its
    last candidate (None: it did not), and the iteration the current round began at
    (an escalation ends an ``until-feasible`` first round at its first candidate)."""

    rounds: int = 1
    use_plans: bool | None = None
    escalation: dict | None = None
    kept: Candidate | None = None
    ended_at: int | None = None
    round_begin: int = 0
    scored: list = field(default_factory=list)  # this process's scores, in order (diagnostics)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"use_plans": self.use_plans, "rounds": self.rounds,
                             "escalation": self.escalation}
        if self.kept is not None:
            d["cand"] = self.kept.to_dict()
        if self.ended_at is not None:
            d["ended_at"] = self.ended_at
        d["round_begin"] = self.round_begin
        return d

    @classmethod
    def from_dict(cls, s: dict, dev) -> SearchState:
        c = s.get("cand")
        ended = s.get("ended_at")
        esc = s.get("escalation")
        # earlier checkpoints: a second round began after the whole first one
        begin = s.get("round_begin", 0 if esc is None else int(esc["iteration"]))
        return cls(int(s.get("rounds", 1)), s.get("use_plans"), esc,
                   None if c is None else Candidate.from_dict(c, dev),
                   ended_at=None if ended is None else int(ended), round_begin=int(begin))


def score(rho: float, v: dict) -> list[float]:
    """A candidate's order from its validation ``v``: meeting ``rho`` first, then the
    performance there, else the validated statistic."""
    feasible = v["val_stat"] >= rho
    return [1.0 if feasible else 0.0, v["val_performance"] if feasible else v["val_stat"]]


def keep(search: SearchState, new: Candidate) -> SearchState:
    """``search`` keeping ``new`` when it scores strictly better than the kept one."""
    search.scored.append(new.score)
    if search.kept is None or new.score > search.kept.score:
        search.kept = new
    return search


def select(search: SearchState) -> Iterate:
    """The iterate the refinement continues: a copy of the kept candidate's."""
    return search.kept.iterate.clone()


def multistart_record(prob: Problem, search: SearchState) -> dict:
    """Plain data on the multi-start: the warm start asked for, whether candidates 1..
    began from open-loop plans (and the plans' exact robustness from the initial set's
    centre, and their source: ``search`` or ``milp``), and the candidate that continued
    (0 is the first, random one)."""
    o, plans, c = prob.opts, prob._plans, search.kept
    return {"warm_start": o.warm_start, "starts": o.restarts,
            "plans_used": bool(search.use_plans),
            "plan_robustness": None if plans is None else [p.rob for p in plans],
            "plan_sources": None if plans is None else [p.source for p in plans],
            "continued": None if c is None else int(c.start),
            "continued_from_plan": bool(c is not None and c.planned),
            "rounds": search.rounds, "continued_round": None if c is None else c.round,
            "escalation": search.escalation,
            "until_feasible": until_feasible(o, prob.spec.horizon),
            "ended_at": search.ended_at}


def candidate_eta(prob: Problem, phi: Tensor) -> float:
    """A candidate's largest eta (inf without a lambda)."""
    return max(prob.etas(phi), default=math.inf)
