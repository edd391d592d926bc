"""The between-steps note after ``train`` and ``simulate`` (:mod:`stlsynth.between`): the
count goes into the JSON summary as ``between_steps``; a positive one is a warning on
stderr (so ``--json`` output stays one JSON document)."""

from __future__ import annotations

from typing import Any


def note(summary: dict[str, Any], info: dict[str, Any] | None) -> None:
    """Put ``info`` into ``summary["between_steps"]`` (when there is one) and warn."""
    from rich.markup import escape

    from stlsynth.between import warning
    from stlsynth.cli.common import err_console

    if info is None:
        return
    summary["between_steps"] = info
    text = warning(info)
    if text is not None:
        err_console.print(f"[yellow]warning:[/] {escape(text)}")
