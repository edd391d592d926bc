"""The requirement is the user's to state (issue 34 item 2): ``require rho R`` in the spec,
or ``--rho`` / ``rho=``; no silent default at the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

import stlsynth.cli  # noqa: F401  (registers the commands)
from stlsynth.cli.app import app
from stlsynth.errors import SpecError, UsageError
from stlsynth.spec import ast, format_spec, parse_spec, spec_from_text
from stlsynth.spec.requirement import required_rho

ROOT = Path(__file__).resolve().parents[1]
UNICYCLE = (ROOT / "specs" / "unicycle.stl").read_text()
FAST = ["--iters", "2", "--batch", "8", "--beta", "0.8", "--restarts", "1",
        "--validation-samples", "50", "--certify-samples", "100", "--no-compile"]


def test_require_parses_prints_and_checks():
    text = UNICYCLE + "const r = 0.1\nrequire rho 3 * r\n"
    decl = parse_spec(text).decls[-1]
    assert decl == ast.RequireDecl("rho", ast.BinOp("*", ast.Num(3.0), ast.Name("r")))
    assert format_spec(parse_spec(text)).endswith("require rho 3 * r\n")
    assert parse_spec(format_spec(parse_spec(text))) == parse_spec(text)
    assert spec_from_text(text).rho == pytest.approx(0.3)
    assert spec_from_text(UNICYCLE).rho is None


@pytest.mark.parametrize("line, message", [
    ("require beta 0.99", 'A spec may require "rho" only, not "beta": write "require rho R" '
                          "for P(robustness >= R) >= beta (beta is an option of \"train\", e.g. "
                          "--beta 0.99)."),
    ("require rho x", 'A constant value cannot depend on the state "x"'),
    ("require rho 0.3\nrequire rho 0.5", 'Duplicate "require" declaration'),
])
def test_a_bad_require_line_is_located(line, message):
    with pytest.raises(SpecError) as info:
        spec_from_text(UNICYCLE + line + "\n", "t.stl")
    assert message in info.value.render()


def test_the_option_wins_then_the_spec_then_an_error_naming_both():
    stated = spec_from_text(UNICYCLE + "require rho 0.2\n")
    assert required_rho(stated) == 0.2 and required_rho(stated, 0.5) == 0.5
    with pytest.raises(UsageError) as info:
        required_rho(spec_from_text(UNICYCLE, "u.stl"))
    msg = str(info.value)
    assert '"u.stl" states no rho' in msg and "rho=R" in msg and '"require rho R"' in msg


def test_cli_train_without_a_rho_exits_2_and_writes_nothing(tmp_path):
    spec = tmp_path / "u.stl"
    spec.write_text(UNICYCLE)
    out = tmp_path / "m.pt"
    res = CliRunner().invoke(app, ["train", str(spec), "--out", str(out), *FAST])
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())
    assert "No requirement stated" in text and "--rho R" in text and '"require rho R"' in text
    assert "Traceback" not in res.output and not out.exists()


def test_cli_train_takes_the_spec_s_rho_and_the_option_overrides_it(tmp_path):
    spec = tmp_path / "u.stl"
    spec.write_text(UNICYCLE + "require rho 0.2\n")
    res = CliRunner().invoke(app, ["train", str(spec), "--out", str(tmp_path / "a.pt"),
                                   "--json", *FAST])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["options"]["rho"] == 0.2
    res = CliRunner().invoke(app, ["train", str(spec), "--rho", "0.1", "--out",
                                   str(tmp_path / "b.pt"), "--json", *FAST])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["options"]["rho"] == 0.1


def test_check_reports_the_stated_requirement(tmp_path):
    spec = tmp_path / "u.stl"
    spec.write_text(UNICYCLE + "require rho 0.2\n")
    res = CliRunner().invoke(app, ["check", str(spec), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["required_rho"] == 0.2
    res = CliRunner().invoke(app, ["check", str(spec)], env={"COLUMNS": "200"})
    assert "P(robustness >= 0.2) >= beta (require rho" in res.output


def test_library_train_takes_the_spec_s_rho_when_none_is_given():
    from stlsynth.train import train

    base = (Path(__file__).resolve().parents[1] / "benchmarks" / "suite"
            / "di_reach_avoid.stl").read_text()
    spec = spec_from_text(base + "\nrequire rho 0.07\n")
    r = train(spec, iters=2, restarts=1, batch=100, val_every=1, val_samples=8,
              validation_samples=8, certify_samples=0, threads=1)
    assert r.options["rho"] == 0.07
    r = train(spec, rho=0.02, iters=2, restarts=1, batch=100, val_every=1, val_samples=8,
              validation_samples=8, certify_samples=0, threads=1)
    assert r.options["rho"] == 0.02
