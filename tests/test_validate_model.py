"""stlsynth.validate_model: the Table I columns of a model file through the public API, in
agreement with simulate on the same seeded scenarios (issue 12: benchmarks reached into
training internals, and "satisfied" had two definitions)."""

from pathlib import Path

import pytest

import stlsynth

MODEL = Path(__file__).resolve().parents[1] / "models" / "unicycle_rho0.3_paper.pt"


def test_validate_model_agrees_with_simulate_on_the_same_scenarios():
    model = stlsynth.load_model(MODEL)
    v = stlsynth.validate_model(model, 256, 5)
    s = stlsynth.simulate_controller(model, n=256, seed=5).summary
    assert v["samples"] == 256 and v["seed"] == 5
    assert v["satisfied"] == s["satisfied_fraction"]
    assert v["E_robustness"] == pytest.approx(s["robustness_mean"], rel=1e-5)
    assert v["E_performance"] == pytest.approx(s["performance_mean"], rel=1e-5)
    assert v["robustness_min"] == pytest.approx(s["robustness_min"], rel=1e-4, abs=1e-6)
    assert stlsynth.validate_model(MODEL, 256, 5)["E_J"] == v["E_J"]  # a path loads the same


def test_validate_model_refuses_bad_counts_and_models_without_cbf(tmp_path):
    with pytest.raises(stlsynth.UsageError, match="^n must be at least 1"):
        stlsynth.validate_model(MODEL, 0)
    model = stlsynth.load_model(MODEL)
    model.cbf = None
    with pytest.raises(stlsynth.UsageError, match="stores no CBF parameters"):
        stlsynth.validate_model(model, 10)
