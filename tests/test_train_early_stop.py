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
    r = train(spec, iters=60, early_stop=1, early_stop_tol=1e9, **{**FAST, "rho": 1.0})
    assert r.metrics["first_feasible"]["iteration"] is None
    assert r.iterations == 60 and not r.metrics["early_stop"]["stopped"]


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
