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


def test_library_errors_name_keywords_and_the_cli_names_flags(tmp_path):
    """Issue 12: library callers never typed --n; CLI users never typed n=."""
    import pytest

    from stlsynth.errors import UsageError, arg
    from stlsynth.simulate import simulate

    exc = UsageError(f"{arg('n', 0)} is too small: {arg('n')} must be >= 1; see "
                     f"{arg('chunk_size')}.")
    assert exc.message == str(exc) == "n=0 is too small: n must be >= 1; see chunk_size."
    assert exc.render_cli() == "--n 0 is too small: --n must be >= 1; see --chunk-size."
    with pytest.raises(UsageError, match="^n must be at least 1"):
        simulate("specs/unicycle.stl", n=0)
    from typer.testing import CliRunner

    from stlsynth.cli import app

    res = CliRunner().invoke(app, ["simulate", "specs/unicycle.stl", "--n", "0"])
    assert res.exit_code == 2 and "--n must be at least 1" in res.output
