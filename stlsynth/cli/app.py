"""The Typer application object that every ``stlsynth.cli.cmd_*`` module registers on."""

from __future__ import annotations

from typing import Annotated

import typer

from stlsynth import __version__
from stlsynth.cli import common

app = typer.Typer(
    name="stlsynth",
    help="STL specifications to trained neural controllers with quantified risk.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"stlsynth {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug",
                                        help="Re-raise errors with a traceback.")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    common.STATE.debug = debug
