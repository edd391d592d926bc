"""The ``stlsynth`` command line: Typer only; every command calls one library function.

Commands live in ``stlsynth/cli/cmd_*.py`` modules, each registering on
:data:`stlsynth.cli.app.app`; they are discovered here. Command modules import torch lazily
(inside the command), so ``stlsynth check`` stays fast.
"""

from __future__ import annotations

import importlib
import pkgutil

from stlsynth.cli.app import app


def _load_commands() -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"{__name__}.{info.name}")


_load_commands()


def main() -> None:
    """Console-script entry point."""
    app()
