"""``stlsynth sweep``: the grid, the JSON and CSV schema, resume, errors, and Ray."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.errors import UsageError
from stlsynth.sweep import (
    CSV_COLUMNS,
    best_per_rho,
    check_train_options,
    parse_seeds,
    parse_values,
    run_sweep,
)

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "specs" / "unicycle.stl"
TINY = {"iters": 20, "compile": False, "validation_samples": 200, "val_samples": 100,
        "val_every": 10, "restarts": 1}
runner = CliRunner()


def _sweep(out, **kw):
    args = dict(rho="0.1,0.5", seed="0", out=out, train_options=TINY, risk_n=2000, jobs=1,
                plot=False) | kw
    return run_sweep(SPEC, **args)


def test_grid_parsing_and_errors():
    assert parse_values("0.1,0.2", "rho") == (0.1, 0.2)
    assert parse_seeds("0-2") == (0, 1, 2) and parse_seeds("4,1") == (4, 1)
    for bad in ("2-0", "-1", "a", "0,0", ""):
        with pytest.raises(UsageError, match="^seed must be"):
            parse_seeds(bad)
    with pytest.raises(UsageError, match="^rho must be a comma-separated"):
        parse_values("0.1,x", "rho")
    assert check_train_options(["iters=5", "compile=false", "hidden=8,8"]) == \
        {"iters": 5, "compile": False, "hidden": (8, 8)}
    with pytest.raises(UsageError, match="Unknown training option 'iter'"):
        check_train_options(["iter=5"])
    with pytest.raises(UsageError, match="is not a valid"):
        check_train_options(["iters=many"])


def test_schema_resume_and_redo(tmp_path, monkeypatch):
    out = tmp_path / "sw"
    res = _sweep(out, jobs=2, plot=True)
    assert [r["run"] for r in res.rows] == ["rho0.1_seed0", "rho0.5_seed0"] and not res.kept
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["columns"] == list(CSV_COLUMNS) and doc["rhos"] == [0.1, 0.5]
    assert all(set(r) == set(CSV_COLUMNS) for r in doc["runs"])
    assert doc["front"] == [r["run"] for r in best_per_rho(doc["runs"])]
    with open(out / "sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 2
    assert float(rows[1]["rho"]) == 0.5 and rows[1]["beta"] == ""
    for r in doc["runs"]:
        assert (out / r["model"]).is_file() and r["risk_n"] == 2000
    assert (out / "sweep.png").stat().st_size > 0

    # Resume: nothing is retrained (training would fail loudly here).
    import stlsynth.sweep as sweep

    def no_training(*a, **k):
        raise AssertionError("a finished run was redone")

    monkeypatch.setattr(sweep, "_one_run", no_training)
    again = _sweep(out)
    assert again.kept == ["rho0.1_seed0", "rho0.5_seed0"] and again.rows == res.rows
    monkeypatch.undo()

    # A run whose row was lost (interrupted after training) and a new grid point are
    # redone; the kept one is not.
    (out / "runs" / "rho0.5_seed0.json").unlink()
    third = _sweep(out, rho="0.1,0.5,0.3")
    assert third.kept == ["rho0.1_seed0"]
    assert [r["run"] for r in third.rows] == ["rho0.1_seed0", "rho0.5_seed0", "rho0.3_seed0"]

    # Other training options: nothing matches, everything is redone.
    fourth = _sweep(out, rho="0.1", train_options=TINY | {"iters": 21})
    assert fourth.kept == [] and fourth.rows[0]["iterations"] == 21


def test_beta_needs_the_trainer_option(tmp_path):
    import dataclasses

    from stlsynth.train import TrainOptions

    if "beta" in {f.name for f in dataclasses.fields(TrainOptions)}:
        pytest.skip("the trainer has a beta option: sweeping it is tested elsewhere")
    with pytest.raises(UsageError, match="^beta sweeps the trainer's beta option"):
        _sweep(tmp_path / "b", beta="0.9,0.95")
    res = runner.invoke(app, ["sweep", str(SPEC), "--out", str(tmp_path / "c"), "--beta",
                              "0.9", "--iters", "5"])
    assert res.exit_code == 2 and "--beta sweeps the trainer's beta option" in res.stderr


def test_beta_axis(tmp_path):
    import dataclasses

    from stlsynth.train import TrainOptions

    if "beta" not in {f.name for f in dataclasses.fields(TrainOptions)}:
        pytest.skip("this trainer has no beta option")
    res = _sweep(tmp_path / "beta", rho="0.3", beta="0.9,0.95")
    assert [(r["run"], r["beta"]) for r in res.rows] == [("rho0.3_seed0_beta0.9", 0.9),
                                                        ("rho0.3_seed0_beta0.95", 0.95)]
    from stlsynth.modelfile import load_model

    assert load_model(tmp_path / "beta" / res.rows[1]["model"]).options["beta"] == 0.95


def test_cli_errors_name_flags(tmp_path):
    res = runner.invoke(app, ["sweep", str(SPEC), "--out", str(tmp_path / "d"), "--seed",
                              "3-1"])
    assert res.exit_code == 2 and "--seed must be" in res.stderr
    res = runner.invoke(app, ["sweep", str(SPEC), "--out", str(tmp_path / "d"), "--option",
                              "rho=0.2"])
    assert res.exit_code == 2 and "must not set rho" in res.stderr and "use --rho" in res.stderr
    (tmp_path / "f").write_text("x")
    res = runner.invoke(app, ["sweep", str(SPEC), "--out", str(tmp_path / "f")])
    assert res.exit_code == 2 and "is a file" in res.stderr
    with pytest.raises(UsageError):
        _sweep(tmp_path / "e", risk_n="10")  # too few scenarios for beta 0.999
    res = runner.invoke(app, ["sweep", str(SPEC), "--out", str(tmp_path / "g"), "--risk-n",
                              "10"])
    assert res.exit_code == 2 and "--risk-n 10 is too few" in res.stderr
    # a training option the sweep passes through is named the way the user gave it
    res = runner.invoke(app, ["sweep", str(SPEC), "--out", str(tmp_path / "h"), "--option",
                              "batch=16"])
    assert res.exit_code == 2 and "--option batch=16 is too small for --beta" in res.stderr
    assert "--batch" not in res.stderr and "--option batch=100 or more" in res.stderr


def test_sweep_on_ray_same_rows(tmp_path, ray_local):
    local = _sweep(tmp_path / "l", rho="0.3")
    on_ray = _sweep(tmp_path / "r", rho="0.3", ray="auto")
    keys = [k for k in CSV_COLUMNS if not k.endswith("seconds")]
    assert [[r[k] for k in keys] for r in on_ray.rows] == [[r[k] for k in keys]
                                                           for r in local.rows]
