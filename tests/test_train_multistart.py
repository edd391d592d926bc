"""The multi-start's ``until-feasible`` rounds (issue 29: long horizons): planned candidates
first, the round ends at the first candidate meeting the requirement, resumes bit for bit."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stlsynth.errors import UsageError
from stlsynth.spec import load_spec
from stlsynth.train import train
from stlsynth.train.options import LONG_HORIZON, TrainOptions, until_feasible

SPEC = Path(__file__).resolve().parents[1] / "benchmarks" / "suite" / "di_reach_avoid.stl"
FAST = dict(rho=0.05, beta=0.95, batch=200, restarts=3, restart_iters=20, iters=80,
            val_every=10, val_samples=200, validation_samples=300, certify_samples=500,
            plan_iters=100, early_stop=0, threads=1, multistart="until-feasible")


@pytest.fixture(scope="module")
def spec():
    return load_spec(SPEC)


@pytest.fixture(scope="module")
def whole(spec):
    return train(spec, **FAST)


def _same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.controller.state_dict().values(),
                                                 b.controller.state_dict().values(),
                                                 strict=True))


def test_the_default_is_until_feasible_only_at_long_horizons():
    assert not until_feasible(TrainOptions(), LONG_HORIZON)
    assert until_feasible(TrainOptions(), LONG_HORIZON + 1)
    assert not until_feasible(TrainOptions(multistart="all"), 1000)
    assert until_feasible(TrainOptions(multistart="until-feasible"), 10)


def test_an_unknown_multistart_is_refused():
    from stlsynth.train.option_checks import check_options

    with pytest.raises(UsageError, match="multistart"):
        check_options(TrainOptions(multistart="some"))


def test_the_round_begins_from_a_plan_and_ends_at_the_first_feasible_candidate(whole):
    ms = whole.metrics["multistart"]
    assert ms["until_feasible"] and ms["plans_used"]
    # di_reach_avoid's first plan's fit meets rho 0.05: its candidate (start 1) ends the
    # round after 20 iterations, instead of the three candidates' 60.
    assert ms["continued"] == 1 and ms["continued_from_plan"]
    assert ms["ended_at"] == FAST["restart_iters"]
    assert whole.iterations == FAST["iters"]  # the refinement takes the rest of the budget
    assert whole.metrics["certificate"]["holds"]


def test_all_runs_every_candidate(spec):
    r = train(spec, **{**FAST, "multistart": "all", "iters": 60})
    ms = r.metrics["multistart"]
    assert not ms["until_feasible"] and ms["ended_at"] is None


def _stop(_metrics):
    raise KeyboardInterrupt  # as Ctrl-C: the model is written with its training state


@pytest.mark.parametrize("at", [15, 45])
def test_it_resumes_bit_for_bit_before_and_after_the_early_end(spec, whole, tmp_path, at):
    """Interrupted at iteration ``at`` (inside the first candidate, or after the round
    ended at 20) and resumed: the uninterrupted run's controller and record."""
    cut = tmp_path / "cut.pt"
    r = train(spec, out=cut, progress=_stop, progress_every=at, **FAST)
    assert r.interrupted and r.iterations == at
    more = train(spec, resume=cut)
    assert more.iterations == whole.iterations and _same(more, whole)
    assert more.metrics["multistart"]["ended_at"] == FAST["restart_iters"]


def test_compile_passes_the_tail_steps_keywords(spec, monkeypatch):
    """--compile with the default (tail) method: the compiled step's wrapper passed only
    positional arguments, so the tail's keyword controls were a TypeError (torch.compile
    stood in by the identity here: the wrapper is what is tested, not the compiler)."""
    import stlsynth.train.method as method

    monkeypatch.setattr(method.torch, "compile", lambda f, **_: f)
    monkeypatch.setattr(method, "_STEP_CACHE", {})
    r = train(spec, **{**FAST, "compile": True, "iters": 30, "restarts": 1})
    assert r.iterations == 30 and r.metrics["compile"] == "compiled"
