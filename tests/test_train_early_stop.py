"""The early stop (issue 29 item 2): it stops on a plateau, never before the requirement
holds, resumes bit for bit across it; a constant reward (``reward 0``) and a spec without
a reward train, and stop at the first feasible validation."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from stlsynth.spec import load_spec, spec_from_text
from stlsynth.train import Problem, make_options, train

SPEC = Path(__file__).resolve().parents[1] / "benchmarks" / "suite" / "di_reach_avoid.stl"
FAST = dict(rho=0.05, beta=0.95, batch=200, restarts=1, val_every=20, val_samples=200,
            validation_samples=300, certify_samples=500, threads=1)


@pytest.fixture(scope="module")
def spec():
    return load_spec(SPEC)


def _same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.controller.state_dict().values(),
                                                 b.controller.state_dict().values(),
                                                 strict=True))


def test_it_stops_on_a_plateau_after_the_requirement_holds(spec):
    r = train(spec, iters=600, early_stop=2, early_stop_tol=1.0, **FAST)
    es, first = r.metrics["early_stop"], r.metrics["first_feasible"]
    assert es["stopped"] and es["stopped_at"] == r.iterations < 600
    assert first["iteration"] is not None and first["time_s"] >= 0
    assert r.iterations >= first["iteration"] + 2 * FAST["val_every"]  # the patience
    off = train(spec, iters=600, early_stop=0, **FAST)
    assert off.iterations == 600 and not off.metrics["early_stop"]["stopped"]
    assert "rule" in r.metrics["early_stop"] and es["patience"] == 2


def test_it_does_not_stop_before_the_requirement_holds(spec):
    r = train(spec, iters=60, early_stop=1, early_stop_tol=1e9, extend=0,
              **{**FAST, "rho": 1.0})
    assert r.metrics["first_feasible"]["iteration"] is None
    assert r.iterations == 60 and not r.metrics["early_stop"]["stopped"]


def _keep(feasible: bool):
    from stlsynth.train.observer import KeepBest, Kept

    return KeepBest(best=Kept(1.0, 0, torch.zeros(1), torch.zeros(1)) if feasible else None)


def test_the_extension_rule_on_given_statistics():
    """The budget grows once, by ceil(extend * iters), only when none is feasible and the
    best validated statistic rose over the last P validations; during the extension a
    stall ends the run; a feasible iterate, or a flat statistic, gets no extension."""
    from stlsynth.train.early_stop import EarlyStop

    def fed(stats, feasible=False, P=2):
        es = EarlyStop.of(make_options(None, early_stop=P, iters=1000, extend=0.25), False)
        for i, v in enumerate(stats):
            stop = es.update(_keep(feasible), 100 * (i + 1), True, v)
            assert stop == (feasible and i >= P)  # feasible: the plateau rule's stop
        return es

    es = fed([-0.3, -0.2, -0.25, -0.1])  # best so far: -0.3, -0.2, -0.2, -0.1: rose
    assert es.extend_iters == 250 and es.extension(_keep(False), 400) == 250
    assert (es.extended_by, es.extended_at) == (250, 400)
    assert es.extension(_keep(False), 650) == 0  # once
    assert not es.update(_keep(False), 500, True, -0.05)  # still rising
    assert not es.update(_keep(False), 600, True, -0.07)  # -0.1 .. -0.05: rose
    assert es.update(_keep(False), 700, True, -0.06)  # -0.05, -0.05, -0.05: stalled
    rec = es.record(True)
    assert rec["reason"] == "stalled" and rec["stopped_at"] == 700
    assert rec["extended_by"] == 250 and "250 more iterations" in rec["rule"]
    assert fed([-0.1, -0.2, -0.3, -0.4]).extension(_keep(False), 400) == 0  # stalled
    assert fed([-0.3, -0.1]).extension(_keep(False), 200) == 0  # too few validations
    assert fed([-0.3, -0.2, -0.1], feasible=True).extension(_keep(True), 300) == 0
    off = EarlyStop.of(make_options(None, early_stop=2, extend=0), False)
    assert off.extend_iters == 0 and "more iterations" not in off.record(False)["rule"]
    assert EarlyStop.of(make_options(None, early_stop=0), False).extend_iters == 0


def test_a_run_still_progressing_at_its_budget_goes_on_and_resumes_bit_for_bit(spec,
                                                                                 tmp_path):
    """rho 1 (above what di_reach_avoid reaches): its validated statistic still rises at
    iteration 100, so the budget grows by 50; the rule's verdict recomputed from the
    logged validations; a resume from before and from within the extension is the
    uninterrupted run."""
    kw = dict(iters=100, early_stop=2, **{**FAST, "rho": 1.0})
    whole = train(spec, log_every=20, **kw)
    es, hist = whole.metrics["early_stop"], whole.history
    best, stats = -float("inf"), {}
    for h in hist:
        best = max(best, h["val_stat"])
        stats[h["iteration"]] = best
    assert stats[100] > stats[60]  # rising over the last 2 validations: extend
    assert (es["extended_by"], es["extended_at"]) == (50, 100)
    stalled = [i for i in (140,) if stats[i] <= stats[100]]
    assert whole.iterations == (140 if stalled else 150)
    assert es["stopped"] == bool(stalled)
    assert whole.metrics["first_feasible"]["iteration"] is None
    assert "150 iterations" in whole.metrics["certificate"]["statement"]
    short = train(spec, extend=0, **kw)
    assert short.iterations == 100 and not short.metrics["early_stop"]["extended_by"]
    for at in (80, 120):
        ck = tmp_path / f"ck{at}.pt"
        train(spec, checkpoint=ck, checkpoint_every=at, log_every=20, **kw)
        more = train(spec, resume=ck, log_every=20)
        assert more.iterations == whole.iterations and _same(more, whole)
        assert more.metrics["early_stop"] == whole.metrics["early_stop"]


def test_bad_early_stop_options_are_refused():
    from stlsynth.errors import UsageError

    for bad in (dict(early_stop=-1), dict(early_stop=1.5), dict(early_stop_tol=float("nan")),
                dict(extend=-0.5), dict(extend=float("inf")), dict(extend="1")):
        with pytest.raises(UsageError, match=f"^{next(iter(bad))} must be"):
            make_options(None, **bad)


def test_it_resumes_bit_for_bit_across_the_stop(spec, tmp_path):
    kw = dict(iters=600, early_stop=2, early_stop_tol=1.0, **FAST)
    whole = train(spec, **kw)
    ck = tmp_path / "ck.pt"
    at = whole.iterations - 20  # one checkpoint, 20 iterations before the stop
    assert 2 * at > whole.iterations
    train(spec, checkpoint=ck, checkpoint_every=at, **kw)
    more = train(spec, resume=ck)
    assert more.iterations == whole.iterations and _same(more, whole)
    assert more.metrics["early_stop"] == whole.metrics["early_stop"]


_NO_REWARD = SPEC.read_text().replace(
    "reward -0.01*(vx^2 + vy^2) over [0, 10]", "{reward}")


@pytest.mark.parametrize("reward", ["reward 0 over [0, 10]", ""])
def test_a_constant_reward_and_no_reward_train(spec, reward):
    # reward 0 was an internal error in Problem.scales; no reward line was refused
    s = spec_from_text(_NO_REWARD.format(reward=reward), "c.stl")
    assert Problem(s, make_options(s, **FAST)).constant_reward
    assert not Problem(spec, make_options(spec, **FAST)).constant_reward
    r = train(s, iters=200, **FAST)
    es, first = r.metrics["early_stop"], r.metrics["first_feasible"]
    assert es["constant_reward"] and r.metrics["E_performance"] == 0.0
    if first["iteration"] is not None:  # stopped at the first feasible validation
        assert es["stopped"] and r.iterations == first["iteration"] == r.best_iteration
    off = train(s, iters=200, early_stop=0, **FAST)  # the same controller either way
    assert off.iterations == 200 and _same(off, r) == (first["iteration"] is not None)


def test_the_summary_reports_the_first_feasible_time_and_the_stop(tmp_path):
    import json

    from typer.testing import CliRunner

    from stlsynth.cli import app

    path = tmp_path / "nor.stl"
    path.write_text(_NO_REWARD.format(reward=""))
    res = CliRunner().invoke(app, [
        "train", str(path), "--rho", "0.05", "--beta", "0.95", "--batch", "200",
        "--restarts", "1", "--val-every", "20", "--iters", "200", "--val-samples", "200",
        "--validation-samples", "300", "--certify-samples", "500", "--json",
        "--out", str(tmp_path / "m.pt")])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert set(s["first_feasible"]) == {"iteration", "time_s"}
    assert s["early_stop"]["constant_reward"] and "rule" in s["early_stop"]
    from stlsynth.modelfile import load_model

    m = load_model(tmp_path / "m.pt")
    assert m.options["early_stop"] == 5 and m.metrics["early_stop"] == s["early_stop"]


def test_the_summary_names_the_extension(tmp_path):
    from typer.testing import CliRunner

    from stlsynth.cli import app

    res = CliRunner().invoke(app, [
        "train", str(SPEC), "--rho", "1.0", "--beta", "0.95", "--batch", "200",
        "--restarts", "1", "--val-every", "20", "--iters", "100", "--early-stop", "2",
        "--val-samples", "200", "--validation-samples", "300", "--certify-samples", "500",
        "--threads", "1", "--out", str(tmp_path / "m.pt")], env={"COLUMNS": "400"})
    assert res.exit_code == 0, res.output
    assert "the budget grew by 50 iterations at iteration 100" in res.output
    assert "150 iterations" in res.output  # the certificate's "Tried:"
    assert "never ended: the batch's smooth tail J stayed below rho" in res.output


def test_the_robustness_first_phase_is_recorded(spec, tmp_path):
    """When the batch's tail of J first met rho (the phase ends at that step), or that it
    never did (rho 1, above what J reaches): metrics, checkpoint and summary."""
    ends = train(spec, iters=100, **FAST)
    rf = ends.metrics["robustness_first"]
    assert rf["on"] and rf["ended"] and 1 <= rf["ended_at"] <= 100
    assert rf["first_weight"] == 0.1
    # the log's multiplier is held until the phase ends, and moves after it
    log = tmp_path / "l.jsonl"
    again = train(spec, iters=100, log=log, log_every=1, **FAST)
    assert again.metrics["robustness_first"] == rf
    recs = [r for r in again.history if r["iteration"] < rf["ended_at"]]
    assert {r["multiplier"] for r in recs} == {1.0}
    assert again.history[rf["ended_at"]]["multiplier"] != 1.0
    never = train(spec, iters=40, extend=0, **{**FAST, "rho": 1.0})
    assert never.metrics["robustness_first"] == {"on": True, "ended": False,
                                                "ended_at": None, "first_weight": 0.1}
    off = train(spec, iters=20, robustness_first=False, **FAST)
    assert off.metrics["robustness_first"]["on"] is False


def test_the_summary_words_the_robustness_first_phase():
    from stlsynth.cli.cmd_train import _first_phase_text

    rf = {"on": True, "ended": False, "ended_at": None, "first_weight": 0.0}
    feasible = {"first_feasible": {"iteration": 0}, "early_stop": {"constant_reward": False}}
    text = _first_phase_text(feasible, rf)
    assert "the reward did not count" in text and "held on validation from iteration 0" in text
    assert "weighed only 0.1" in _first_phase_text(feasible, {**rf, "first_weight": 0.1})
    assert "the reward is constant" in _first_phase_text(
        {"early_stop": {"constant_reward": True}}, rf)
    assert _first_phase_text({}, {**rf, "ended": True, "ended_at": 40}).startswith(
        "ended at iteration 40")
