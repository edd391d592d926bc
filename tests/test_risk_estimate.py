"""End-to-end risk estimation: sampling, rollout, exact robustness, accumulation, workers."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from stlsynth.dynamics.registry import make
from stlsynth.errors import ModelFileError, UsageError
from stlsynth.modelfile import load_model, save_model
from stlsynth.risk import (
    ALIGN,
    bytes_per_scenario,
    estimate_risk,
    parse_count,
    tail_capacity,
)
from stlsynth.rollout import rollout
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics.exact import exact_robustness
from stlsynth.simulate import fresh_controller
from stlsynth.spec import load_spec, spec_from_text

ROOT = Path(__file__).resolve().parent.parent
BETAS = (0.9, 0.95, 0.99)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    """The paper's unicycle spec with a freshly initialised (seeded) controller."""
    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    ctrl = fresh_controller(make(spec.dynamics), seed=3)
    return save_model(tmp_path_factory.mktemp("risk") / "unicycle.pt", spec=spec,
                      controller=ctrl)


def test_chunk_size_gives_bitwise_identical_results(model_path):
    runs = [estimate_risk(model_path, n=12_000, betas=BETAS, chunk=c) for c in (12_000, 4_096, 999)]
    for r in runs[1:]:
        assert r.accumulator == runs[0].accumulator
        assert r.levels == runs[0].levels
        assert r.mean_robustness == runs[0].mean_robustness


def test_a_chunk_below_the_padding_runs_as_padded_batches(model_path):
    """A batch is padded to ALIGN rows, so chunk=1 would simulate 1024 rows per scenario:
    it runs as ALIGN-sized chunks instead (same bits, reported as what ran)."""
    from stlsynth.rollout import ALIGN

    calls = []
    small = estimate_risk(model_path, n=2_500, betas=BETAS, chunk=1,
                          progress=lambda done, total: calls.append(done))
    whole = estimate_risk(model_path, n=2_500, betas=BETAS, chunk=2_500)
    assert small.accumulator == whole.accumulator and small.levels == whole.levels
    assert small.chunk == ALIGN and calls == [ALIGN, 2 * ALIGN, 2_500]
    assert estimate_risk(model_path, n=500, betas=(0.9,), chunk=7).chunk == 500


def test_thread_count_does_not_change_answer_and_is_restored(model_path):
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        three = estimate_risk(model_path, n=9_000, betas=BETAS, chunk=2_500)
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)
    one = estimate_risk(model_path, n=9_000, betas=BETAS, chunk=9_000)
    assert three.accumulator == one.accumulator


def test_two_workers_equal_one_process(model_path):
    one = estimate_risk(model_path, n=20_000, betas=BETAS, chunk=3_000)
    model = load_model(model_path)
    model.path = None  # an in-memory model reaches the workers through a temporary file
    two = estimate_risk(model, n=20_000, betas=BETAS, chunk=3_000, workers=2)
    assert two.workers == 2
    assert two.accumulator == one.accumulator
    assert two.levels == one.levels
    assert two.violation == one.violation


def test_matches_plain_sort_of_direct_simulation(model_path):
    # one batch whose length is a multiple of ALIGN: the same computation as any padded chunk
    n = 8 * ALIGN
    model = load_model(model_path)
    x0, params = sample_scenarios(model.spec, model.dynamics, 0, n, seed=5)
    with torch.no_grad():
        traj = rollout(model.dynamics, model.controller, x0, params, model.spec.horizon)
    rob = exact_robustness(model.spec)(traj).double().numpy()
    report = estimate_risk(model, n=n, betas=BETAS, seed=5, chunk=1_500)
    loss = np.sort(-rob)
    for level in report.levels:
        j = math.ceil(round(level.beta * n, 9))
        var = loss[j - 1]
        tail = loss[loss >= var]
        assert level.var == var and level.tail_count == tail.size
        # the tail mean of float32 robustness values: summation order moves it at float32's
        # precision (seen: 7e-9 relative on this machine, also on the landed commit 1201409)
        assert level.cvar == pytest.approx(tail.mean(), rel=1e-6)
        assert level.rob_var == -var
    assert report.violation.count == int((rob < 0).sum())
    assert report.min_robustness == rob.min() and report.max_robustness == rob.max()
    assert report.mean_robustness == pytest.approx(rob.mean(), rel=1e-6)  # as the CVaR above


def test_float64_close_to_float32(model_path):
    r32 = estimate_risk(model_path, n=5_000, betas=BETAS)
    r64 = estimate_risk(model_path, n=5_000, betas=BETAS, dtype="float64")
    assert r64.dtype == "float64"
    for a, b in zip(r32.levels, r64.levels, strict=True):
        assert a.var == pytest.approx(b.var, abs=1e-4)
        assert a.cvar == pytest.approx(b.cvar, abs=1e-4)


def test_seed_changes_scenarios(model_path):
    a = estimate_risk(model_path, n=3_000, betas=BETAS, seed=0)
    b = estimate_risk(model_path, n=3_000, betas=BETAS, seed=1)
    assert a.levels != b.levels


def test_progress_reaches_n_and_report_is_json(model_path):
    calls = []
    report = estimate_risk(model_path, n="5e3", betas=(0.95,), chunk=2_048,
                           progress=lambda done, total: calls.append((done, total)))
    assert calls == [(2_048, 5_000), (4_096, 5_000), (5_000, 5_000)]
    data = json.loads(json.dumps(report.to_dict()))
    assert data["n"] == 5_000 and data["levels"][0]["beta"] == 0.95
    assert sum(data["histogram"]["counts"]) == 5_000
    assert data["violation"]["count"] + round(data["satisfied_fraction"] * 5_000) == 5_000


# -- bad input -----------------------------------------------------------------------------

def test_missing_and_foreign_model_files(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        estimate_risk(tmp_path / "nope.pt", n=100, betas=(0.9,))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x80\x04this is no model")
    with pytest.raises(ModelFileError):
        estimate_risk(junk, n=100, betas=(0.9,))


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"betas": (1.0,)}, "beta must lie strictly between 0 and 1"),
    ({"betas": (0.9999,)}, "needs at least 10000 scenarios"),
    ({"betas": ()}, "at least one beta"),
    ({"confidence": 1.5}, "confidence"),
    ({"workers": 0}, "^workers must be"),
    ({"chunk": 0}, "^chunk must be at least 1"),
    ({"n": "1e19"}, r"^n must be at most 2\*\*53"),
    ({"n": "1e20"}, r"^n must be at most 2\*\*53"),
    ({"n": 2**53 + 1}, r"^n must be at most 2\*\*53"),
    ({"n": "1.5"}, "whole number"),
    ({"n": -10}, "at least 1"),
    ({"device": "tpu"}, "Unknown device"),
    ({"dtype": "float16"}, "float32 or float64"),
    ({"seed": -1}, "^The seed must be"),
])
def test_bad_options(model_path, kwargs, match):
    args = {"n": 1_000, "betas": (0.9,)} | kwargs
    with pytest.raises(UsageError, match=match):
        estimate_risk(model_path, **args)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_unavailable(model_path):
    with pytest.raises(UsageError, match="CUDA is not available"):
        estimate_risk(model_path, n=1_000, betas=(0.9,), device="cuda")


def test_chunk_too_large_for_memory_names_one_that_fits(model_path, monkeypatch):
    import stlsynth.risk as risk

    monkeypatch.setattr(risk.memory, "memory_available", lambda device="cpu": 200 * 2**20)
    with pytest.raises(UsageError, match=r"chunk=10000000 .* Use chunk=(\d+) or smaller") \
            as info:
        estimate_risk(model_path, n=10_000_000, betas=(0.9,), chunk=10_000_000)
    fit = int(re.search(r"Use chunk=(\d+)", str(info.value)).group(1))
    spec = load_model(model_path).spec
    assert 0 < fit * bytes_per_scenario(spec, 4) < 200 * 2**20


def _model_with_plugin(tmp_path: Path, module: str, cls: str, body: str):
    """A model file whose spec is the unicycle's with ``dynamics module.py:cls``, a Unicycle
    subclass whose class body is ``body``."""
    (tmp_path / f"{module}.py").write_text(
        "import torch\n"
        "from stlsynth.dynamics.unicycle import Unicycle\n"
        f"class {cls}(Unicycle):\n" + body)
    text = (ROOT / "specs" / "unicycle.stl").read_text().replace(
        "dynamics unicycle", f"dynamics {module}.py:{cls}")
    spec = spec_from_text(text, str(tmp_path / f"{module}.stl"), tmp_path)
    return load_model(save_model(tmp_path / f"{module}.pt", spec=spec,  # its plugin: our code
                                 controller=fresh_controller(make("unicycle"), seed=0)),
                      trust_plugins=True)


def test_nan_robustness_names_the_scenario(tmp_path):
    path = _model_with_plugin(tmp_path, "nanplug", "NanUnicycle", (
        "    name = 'nan_unicycle'\n"
        "    def step(self, x, u, p, k):\n"
        "        out = super().step(x, u, p, k)\n"
        "        bad = (p['delta'] > 0.0099).unsqueeze(1)\n"
        "        return torch.where(bad, torch.full_like(out, float('nan')), out)\n"))
    with pytest.raises(UsageError, match=r"Scenario \d+ \(seed 0\) and \d+ more .* NaN"):
        estimate_risk(path, n=2_000, betas=(0.9,))


def test_a_raising_plugin_is_named_before_the_loop(tmp_path):
    # was "internal error ... a bug in stlsynth" from deep inside the scenario loop
    path = _model_with_plugin(tmp_path, "rplug", "Raising", (
        "    name = 'raising'\n"
        "    def step(self, x, u, p, k):\n"
        "        if k == 4:\n"
        "            raise ValueError('broken at 4')\n"
        "        return super().step(x, u, p, k)\n"))
    with pytest.raises(UsageError, match=r"failed in step\(\) at step 4: ValueError: broken"):
        estimate_risk(path, n=2_000, betas=(0.9,))


def test_parse_count_forms():
    assert parse_count("1e6") == parse_count(1e6) == parse_count("1_000_000") == 10**6
    for bad in ("1.5", "-1", "0", "abc", "nan", True):
        with pytest.raises(UsageError):
            parse_count(bad)


def test_tail_capacity_is_the_largest_tail_asked():
    # N = 1e8: only the 5,000,001 largest losses are kept for beta 0.95 (40 MB of float64)
    assert tail_capacity(10**8, (0.95, 0.99), 0.95) == 5_000_001
    # a confidence below 1/2 puts the bound's rank beyond the VaR tail: keep that many
    assert tail_capacity(1000, (0.9,), 0.2) > 101
