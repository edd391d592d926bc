"""``--help`` that reads (issue 31 item 5): flags shown as flags, the same ``--quiet`` on
every long-running command."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from stlsynth.cli import app

COMMANDS = ["check", "eval", "simulate", "risk", "sweep", "export", "dynamics", "train"]


def _help(cmd: str) -> str:
    res = CliRunner().invoke(app, [cmd, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    return res.output


@pytest.mark.parametrize("cmd", COMMANDS)
def test_boolean_flags_show_no_value(cmd):
    out = _help(cmd)
    assert "<bool>" not in out
    for line in out.splitlines():
        if "--help" in line:  # the flag, then its help text, nothing between
            assert line.split("--help", 1)[1].strip().startswith("Show this message")


def _options(cmd: str) -> dict:
    command = typer.main.get_command(app).commands[cmd]
    return {o: p for p in command.params if p.param_type_name == "option" for o in p.opts}


@pytest.mark.parametrize("cmd", ["train", "risk", "sweep"])
def test_every_long_running_command_has_quiet(cmd):
    opt = _options(cmd)["--quiet"]
    assert opt.is_flag and opt.default is False


def test_risk_quiet_is_accepted(tmp_path):
    res = CliRunner().invoke(app, ["risk", "models/unicycle_rho0.3.pt", "--n", "2000",
                                   "--chunk", "1024", "--beta", "0.99", "--quiet", "--json"])
    assert res.exit_code == 0, res.output
    assert '"n": 2000' in res.output
