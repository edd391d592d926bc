"""Files stlsynth writes (plots, trajectories, model files): checked before any long
computation so a bad path never costs the work, and written atomically so a failed write
never destroys what was there.

* :func:`check_output_path`: suffix, folder, writability, never one of the command's inputs,
  never a device, pipe or other non-regular file.
* :func:`atomic_write`: a temporary file beside the target, renamed over it only once it is
  complete; a symlink is written through (its target is replaced, the link kept).
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import BinaryIO

from stlsynth.errors import UsageError


def _real(path: str | Path) -> Path:
    """``path`` with every symlink resolved (also a dangling one), made absolute."""
    return Path(os.path.realpath(path))


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return _real(a) == _real(b)


def check_not_input(path: str | Path, inputs: Iterable[str | Path | None], what: str) -> None:
    """:class:`UsageError` if ``path`` is (after resolving links) one of ``inputs``: writing
    ``what`` there would destroy an input of the same command."""
    for inp in inputs:
        if inp is not None and _same_file(Path(path), Path(inp)):
            raise UsageError(f'Cannot write {what} to "{path}": that is an input of this '
                             f'command ("{inp}"), which would be overwritten. Choose another '
                             "file name.")


def check_output_path(path: str | Path, suffixes: Sequence[str] | None, what: str,
                      inputs: Iterable[str | Path | None] = ()) -> Path:
    """``path`` if a ``what`` file (e.g. ``"a plot"``) can be written there, else
    :class:`UsageError` naming the fault: a suffix not in ``suffixes`` (compared
    case-insensitively; None accepts any), one of the command's ``inputs``, an existing
    folder, device, pipe or socket of that name, a missing folder, or a folder that refuses
    new files (probed by creating and removing a temporary file). A symlink is checked
    where it points (it is written through)."""
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        names = ", ".join(suffixes[:-1]) + " or " + suffixes[-1] if len(suffixes) > 1 \
            else suffixes[0]
        raise UsageError(f'Cannot write {what} to "{p}": use a file name ending in {names}.')
    check_not_input(p, inputs, what)
    if p.is_dir():
        raise UsageError(f'Cannot write {what} to "{p}": that is a folder. Give a file name.')
    target = _real(p)
    try:
        mode = target.stat().st_mode
    except OSError:
        mode = None
    if mode is not None and not stat.S_ISREG(mode):
        raise UsageError(f'Cannot write {what} to "{p}": it exists and is not a regular file '
                         "(a device, pipe or socket), which stlsynth never replaces. Give the "
                         "name of a regular file.")
    parent = target.parent
    if not Path(p.parent).is_dir() or not parent.is_dir():
        raise UsageError(f'Cannot write {what} to "{p}": folder "{p.parent}" does not exist. '
                         "Create it or choose another path.")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".probe", dir=parent)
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


def _umask() -> int:
    """The process umask (read without changing it for longer than the call)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: str | Path, what: str) -> Iterator[BinaryIO]:
    """Write ``what`` to ``path`` all or nothing: yields a binary file in the target's
    folder, flushed, synced and renamed over the target when the block ends without error;
    on any error the temporary file is removed, the old file is untouched, and an
    ``OSError`` becomes the :class:`UsageError` of :func:`write_error`. A symlink at
    ``path`` is written through; the new file gets ordinary permissions
    (``0666 & ~umask``, or the old file's mode)."""
    target = _real(path)
    try:
        old_mode = stat.S_IMODE(target.stat().st_mode)
    except OSError:
        old_mode = 0o666 & ~_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise write_error(path, what, exc) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, old_mode)  # mkstemp makes 0600
        os.replace(tmp, target)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise write_error(path, what, exc) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
