"""Checks for files stlsynth writes (plots, trajectories, model files), made before any
long computation so a bad path never costs the work."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from stlsynth.errors import UsageError


def check_output_path(path: str | Path, suffixes: Sequence[str] | None, what: str) -> Path:
    """``path`` if a ``what`` file (e.g. ``"a plot"``) can be written there, else
    :class:`UsageError` naming the fault: a suffix not in ``suffixes`` (compared
    case-insensitively; None accepts any), a missing folder, an existing folder of that
    name, or a folder that refuses new files (probed by creating and removing a temporary
    file)."""
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        names = ", ".join(suffixes[:-1]) + " or " + suffixes[-1] if len(suffixes) > 1 \
            else suffixes[0]
        raise UsageError(f'Cannot write {what} to "{p}": use a file name ending in {names}.')
    if p.is_dir():
        raise UsageError(f'Cannot write {what} to "{p}": that is a folder. Give a file name.')
    parent = p.parent
    if not parent.is_dir():
        raise UsageError(f'Cannot write {what} to "{p}": folder "{parent}" does not exist. '
                         "Create it or choose another path.")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".probe", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(f'Cannot write {what} to "{p}": folder "{parent}" does not accept new '
                         f"files ({exc.strerror or exc}). Choose a writable folder.") from None
    return p


def write_error(path: str | Path, what: str, exc: OSError) -> UsageError:
    """The :class:`UsageError` for an ``OSError`` raised while writing ``what`` to ``path``."""
    return UsageError(f'Could not write {what} to "{path}": {exc.strerror or exc}. Free some '
                      "space or choose another path.")
