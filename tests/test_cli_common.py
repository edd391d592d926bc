"""CLI plumbing: how unexpected errors reach the user."""

from __future__ import annotations

import typer
from typer.testing import CliRunner

from stlsynth.cli.common import handle_errors


def _app_raising(exc: Exception) -> typer.Typer:
    app = typer.Typer()

    @app.command()
    def boom() -> None:
        with handle_errors():
            raise exc

    return app


def test_internal_error_shows_no_raw_markup_and_keeps_brackets():
    res = CliRunner().invoke(_app_raising(RuntimeError("shape [3, 4] is off")), [])
    assert res.exit_code == 1
    assert "[bold red]" not in res.output and "[/]" not in res.output
    assert "internal error: RuntimeError: shape [3, 4] is off." in res.output
    assert "--debug" in res.output
