"""Files stlsynth writes (plots, trajectories, model files): checked before any long
computation so a bad path never costs the work, and written atomically so a failed write
never destroys what was there.

* :func:`check_outputs`: every file one command will write (named by a flag or derived
  inside a folder, :class:`Output`), each by :func:`check_output_path`, none an input and
  no two the same file: called once, before any work.
* :func:`check_output_path`: suffix, folder, writability, never one of the command's inputs,
  never a device, pipe or other non-regular file.
* :func:`check_path_name`: a name the file system can hold (no component over its limit).
* :func:`atomic_write`: a temporary file beside the target, renamed over it only once it is
  complete; a symlink is written through (its target is replaced, the link kept).
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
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


def _name_max(folder: Path) -> int:
    """The longest file name (bytes) the file system at ``folder`` (or its nearest existing
    parent) holds; 255 where it cannot be asked."""
    for d in (folder, *folder.parents):
        try:
            return os.pathconf(d, "PC_NAME_MAX")
        except (OSError, ValueError):
            continue
    return 255


def check_path_name(path: str | Path, what: str) -> None:
    """:class:`UsageError` if ``path`` (a ``what``) has a component longer than its file
    system allows (``ENAMETOOLONG`` otherwise, from wherever the path is first used)."""
    text = os.fsencode(str(path))
    longest = max(text.split(b"/"), key=len)
    if len(longest) > 14:  # the least NAME_MAX any POSIX file system has
        limit = _name_max(Path(os.path.abspath(path)).parent)
        if len(longest) > limit:
            raise UsageError(f'Cannot use "{path}" as {what}: its name "'
                             f'{os.fsdecode(longest[:40])}..." is {len(longest)} bytes long, '
                             f"more than the {limit} the file system allows for one name. "
                             "Choose a shorter name.")
    if len(text) >= 4096:
        raise UsageError(f'Cannot use "{os.fsdecode(text[:60])}..." as {what}: the path is '
                         f"{len(text)} bytes long, more than the file system allows (4095). "
                         "Choose a shorter path.")


def path_error(exc: OSError) -> UsageError | None:
    """The :class:`UsageError` for an ``OSError`` that a path given by the user caused (a name
    too long, a loop of links, a file where a folder is needed), else None."""
    if exc.errno in (errno.ENAMETOOLONG, errno.ELOOP, errno.ENOTDIR, errno.EISDIR) \
            and exc.filename is not None:
        name = exc.filename if isinstance(exc.filename, str) else os.fsdecode(exc.filename)
        return UsageError(f'Cannot use "{name}": '
                          f"{exc.strerror or exc}. Check the path.")
    return None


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
    if not isinstance(path, str | os.PathLike):
        raise UsageError(f"The path of {what} must be a str or pathlib.Path; got "
                         f"{type(path).__name__} {path!r}.")
    check_path_name(path, what)
    if str(path).endswith(("/", os.sep)):
        raise UsageError(f'Cannot write {what} to "{path}": a name ending in "/" is a folder. '
                         "Give a file name.")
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


@dataclass(frozen=True)
class Output:
    """One file a command will write: ``path`` (None: not written this time), ``what`` it is
    (``"a plot"``), the ``suffixes`` it may have (None: any) and ``made_folder``: True when
    the command creates the file's folder itself (``train --plot DIR``: ``DIR/betas.png``),
    so the folder need only be creatable now."""

    path: str | Path | None
    what: str
    suffixes: Sequence[str] | None = None
    made_folder: bool = False


def in_folder(folder: str | Path | None, names: Sequence[str], what: str,
              suffixes: Sequence[str] | None = None) -> list[Output]:
    """The :class:`Output` of each file ``names`` a command writes into ``folder`` (which it
    creates); none when ``folder`` is None."""
    if folder is None:
        return []
    return [Output(Path(folder) / name, what, suffixes, made_folder=True) for name in names]


def check_folder(folder: str | Path, what: str) -> Path:
    """``folder`` if it is a folder or can be created as one (its nearest existing parent is
    a folder that accepts new files), else :class:`UsageError`; nothing is created."""
    check_path_name(folder, what)
    d = Path(folder)
    if d.exists() and not d.is_dir():
        raise UsageError(f'Cannot use "{d}" as {what}: it is a file, not a folder. Give a '
                         "folder (it is created when missing).")
    probe_in = next((q for q in (d, *d.parents) if q.exists() or q == Path(q.anchor)),
                    Path("."))
    if not probe_in.is_dir():
        raise UsageError(f'Cannot create {what} "{d}": "{probe_in}" is a file, not a '
                         "folder. Choose another path.")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".stlsynth.", suffix=".probe", dir=probe_in)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise UsageError(f'Cannot create {what} "{d}": folder "{probe_in}" does not accept '
                         f"new files ({exc.strerror or exc}). Choose a writable folder."
                         ) from None
    return d


def check_outputs(outputs: Iterable[Output], inputs: Iterable[str | Path | None] = ()
                  ) -> list[Path]:
    """Check every file one run of a command will write, before any work: each as in
    :func:`check_output_path` (or, for a ``made_folder`` output, its folder as in
    :func:`check_folder` and the file as neither folder nor input), and no two of them the
    same file (after resolving links), so no output overwrites an input or another output.
    Returns the paths of the outputs given (those with a path), in order."""
    inputs = [i for i in inputs if i is not None]
    seen: list[tuple[Path, Output]] = []
    for o in outputs:
        if o.path is None:
            continue
        if not isinstance(o.path, str | os.PathLike):
            raise UsageError(f"The path of {o.what} must be a str or pathlib.Path; got "
                             f"{type(o.path).__name__} {o.path!r}.")
        p = Path(o.path)
        check_path_name(p, o.what)
        for q, other in seen:
            if _same_file(p, q):
                raise UsageError(f'{o.what[0].upper()}{o.what[1:]} and {other.what} would both '
                                 f'be written to "{p}"' + ("" if str(p) == str(q) else
                                                           f' (also named "{q}")') +
                                 ", and one would overwrite the other. Give them different "
                                 "names.")
        seen.append((p, o))
    for p, o in seen:
        if o.made_folder and not p.parent.is_dir():
            check_folder(p.parent, f"the folder of {o.what}")
            check_not_input(p, inputs, o.what)
        else:
            check_output_path(o.path, o.suffixes, o.what, inputs)
    return [p for p, _ in seen]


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
