"""Checkpoints: every stage's state as one plain ``train_state`` dict (the keys of
earlier versions, so their checkpoints resume) and back, and loading a checkpoint."""

from __future__ import annotations

from pathlib import Path

from stlsynth.errors import UsageError, arg
from stlsynth.spec.model import Spec
from stlsynth.train.ascent import Clock, Iterate
from stlsynth.train.observer import KeepBest
from stlsynth.train.problem import Problem
from stlsynth.train.select import SearchState


def clock_dict(prob: Problem, clock: Clock, runtime_s: float) -> dict:
    """The clock as checkpoint data (with the generator's state)."""
    d = {"iteration": clock.iteration, "branches": dict(clock.branches),
         "rng": prob.gen.get_state(), "runtime_s": runtime_s,
         "first_feasible_scheduled": clock.first_feasible}
    if clock.fixed is not None:
        d["fixed_x0"] = clock.fixed[0].cpu()
        d["fixed_params"] = {k: v.cpu() for k, v in clock.fixed[1].items()}
    return d


def restore(prob: Problem, s: dict, clock: Clock
             ) -> tuple[Iterate, Clock, SearchState, KeepBest]:
    """Every stage's state from a checkpoint's ``train_state`` (the generator included)."""
    dev = prob.device
    search = SearchState.from_dict(s, dev)
    if search.escalation is not None:
        prob.escalate(search.escalation["eta"])
    prob.gen.set_state(s["rng"])
    fixed = clock.fixed
    if "fixed_x0" in s:
        fixed = (s["fixed_x0"].to(dev), {k: v.to(dev) for k, v in s["fixed_params"].items()})
    clock = Clock(int(s["iteration"]), {k: int(v) for k, v in s["branches"].items()},
                  float(s["runtime_s"]), fixed)
    keep = KeepBest.from_dict(s, dev)
    clock.first_feasible = s.get("first_feasible_scheduled", keep.first_feasible)
    return Iterate.from_dict(s, dev), clock, search, keep


def load_checkpoint(path: str | Path, spec: Spec) -> tuple[dict, dict]:
    from stlsynth.errors import ModelFileError
    from stlsynth.modelfile import load_model

    model = load_model(path)
    state = (model.extra or {}).get("train_state")
    if state is None:
        raise ModelFileError(f'"{path}" is a model file without training state, so it cannot '
                             "be resumed. Give a checkpoint written with "
                             f"{arg('checkpoint_every')} (or one written on Ctrl-C).")
    if model.spec.source != spec.source:
        raise UsageError(f'Checkpoint "{path}" was trained on a different spec. Resume with '
                         "the same spec file, or start a new run.")
    from stlsynth.evaluate import training_options

    return state, training_options(model.options)
