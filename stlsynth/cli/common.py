"""Shared CLI plumbing: consoles, error reporting (exit 2), JSON output.

Commands wrap their body in :func:`handle_errors`; library code raises
:class:`~stlsynth.errors.StlsynthError` and never prints. Text that came from the user (file
names, spec text) goes through :func:`~stlsynth.errors.printable` before it is printed.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from stlsynth.errors import StlsynthError, UsageError, printable
from stlsynth.outputs import path_error

# No emoji codes: a file name such as "c:skull:.stl" is printed as written.
console = Console(emoji=False)
err_console = Console(stderr=True, emoji=False)


def _flags_take_no_value() -> None:
    """Help shows a boolean flag as ``--json``, not ``--json <bool>``: a flag takes no
    value (typer's rich help gives every option its type, flags included)."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    if getattr(shown, "_stlsynth", False):
        return

    def display_type_rich(self, ctx):
        return None if self.is_flag else shown(self, ctx)

    display_type_rich._stlsynth = True
    TyperOption.display_type_rich = display_type_rich


_flags_take_no_value()

#: ``--quiet`` of every long-running command (train, risk, sweep).
QuietOpt = Annotated[bool, typer.Option("--quiet", help="No progress bar (the result is "
                                                         "printed as usual).")]


@dataclass
class _State:
    debug: bool = False


STATE = _State()


@contextmanager
def handle_errors(own: Collection[str] | None = None) -> Iterator[None]:
    """Turn user-facing errors into a message on stderr and exit status 2 (``own``: the
    command's option names, for a command whose other options go through ``--option``).

    Unexpected exceptions become a one-line internal-error message with exit status 1
    (``--debug`` shows the traceback); Ctrl-C exits with 130.
    """
    try:
        yield
    except typer.Exit:
        raise
    except StlsynthError as exc:
        if STATE.debug:
            raise
        err_console.print(f"[bold red]error:[/] {escape(printable(exc.render_cli(own)))}",
                          highlight=False, markup=True, soft_wrap=True)
        raise typer.Exit(exc.exit_code) from None
    except KeyboardInterrupt:
        err_console.print("[yellow]interrupted[/]")
        raise typer.Exit(130) from None
    except Exception as exc:  # noqa: BLE001 - last line of defence: never a raw traceback
        if STATE.debug:
            raise
        fault = path_error(exc) if isinstance(exc, OSError) else None
        if fault is not None:  # a path the user gave that the system refuses (name too long)
            err_console.print(f"[bold red]error:[/] {escape(printable(fault.message))}",
                              highlight=False, markup=True, soft_wrap=True)
            raise typer.Exit(fault.exit_code) from None
        err_console.print(f"[bold red]internal error:[/] {escape(type(exc).__name__)}: "
                          f"{escape(printable(str(exc)))}. This is a bug in stlsynth; rerun "
                          "with --debug for the traceback and report it.", highlight=False,
                          markup=True, soft_wrap=True)
        raise typer.Exit(1) from None


def output_file(value: str | Path) -> Path:
    """The ``parser`` of every option naming a file to write: a name ending in ``/`` names a
    folder (pathlib would drop the slash and write a file of the folder's name)."""
    if isinstance(value, str) and value.endswith(("/", os.sep)):
        raise typer.BadParameter(f'"{printable(value)}" ends in "/", which names a folder; '
                                 "give a file name.")
    return Path(value)


#: ``--dynamics`` and ``--trust-plugins`` of every command that loads a model file.
DynamicsOpt = Annotated[str | None, typer.Option(
    "--dynamics", help="The dynamics plugin to use (e.g. path/to/file.py:Class) instead of "
    "the one the model's spec names. Loading a model imports no module or file it names "
    "unless you name it here or pass --trust-plugins.")]
TrustPluginsOpt = Annotated[bool, typer.Option(
    "--trust-plugins", help="Let the model's spec import the dynamics module or file it "
    "names (that code runs; only for models you trust).")]


def refuse_inapplicable(options: dict[str, Any], target: str) -> None:
    """:class:`UsageError` naming the ``--flags`` among ``options`` (flag -> value, None
    when not given) that were given although they do not apply to ``target`` (e.g.
    ``"a model file"``)."""
    given = [flag for flag, value in options.items() if value is not None]
    if given:
        names = " and ".join(given)
        verb, it = ("does", "it") if len(given) == 1 else ("do", "they")
        raise UsageError(f"{names} {verb} not apply to {target}, so {it} would be ignored. "
                         f"Leave out {names}.")


def _clean(obj: Any) -> Any:
    """Make floats JSON-safe (NaN/inf become null or strings)."""
    if isinstance(obj, float):
        if math.isnan(obj):
            return None
        if math.isinf(obj):
            return "inf" if obj > 0 else "-inf"
        return obj
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def emit_json(obj: Any) -> None:
    """Print ``obj`` as JSON on stdout (and nothing else)."""
    sys.stdout.write(json.dumps(_clean(obj), indent=2) + "\n")
    sys.stdout.flush()
