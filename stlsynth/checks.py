"""Shared checks of the values every command takes: seeds, dtypes, counts, memory.

One owner per check, so ``train``, ``simulate`` and ``risk`` accept and refuse the same
values with the same words. Errors name the library's keyword argument (``what``), never a
CLI flag: a command that wants its ``--flag`` named passes that as ``what``.

Importing this module imports no torch; the functions that need it import it on use.
``check`` uses it too, so it stays free of torch.
"""

from __future__ import annotations

import math
import os
import stat
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from stlsynth.errors import UsageError

#: Seeds are 0 .. MAX_SEED (what torch.Generator.manual_seed accepts as a signed int).
MAX_SEED = 2**63 - 1
#: The simulation dtypes, by name.
DTYPES = ("float32", "float64")


def check_seed(seed: object, what: str = "seed") -> int:
    """``seed`` if it is an integer in ``0 .. MAX_SEED``, else :class:`UsageError`."""
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        shown = repr(seed) if len(repr(seed)) <= 40 else f"a {len(str(seed))}-digit number"
        raise UsageError(f"The {what} must be a whole number from 0 to 2^63 - 1 "
                         f"({MAX_SEED}), got {shown}.")
    return seed


def parse_dtype(dtype: Any, what: str = "dtype") -> Any:
    """``torch.float32``/``torch.float64`` from a ``torch.dtype`` or its name
    (``"float32"``, ``"float64"``); :class:`UsageError` for anything else."""
    import torch

    names = {"float32": torch.float32, "float64": torch.float64}
    if isinstance(dtype, torch.dtype) and dtype in names.values():
        return dtype
    if isinstance(dtype, str) and dtype in names:
        return names[dtype]
    raise UsageError(f'Unknown {what} "{dtype}". Use float32 or float64.')


def dtype_name(dtype: Any) -> str:
    """``"float32"`` for ``torch.float32`` (the inverse of :func:`parse_dtype`)."""
    return str(parse_dtype(dtype)).removeprefix("torch.")


def check_count(value: Any, what: str, minimum: int = 1, maximum: int | None = None) -> int:
    """A whole number ``minimum <= value <= maximum`` from an int, an integral float or a
    string such as ``"1e6"`` or ``"1_000_000"``; :class:`UsageError` naming ``what`` for
    1.5, values out of range, bools and junk."""
    if isinstance(value, bool):
        raise UsageError(f"{what} must be a whole number; got {value!r}.")
    if isinstance(value, int):
        n = value
    else:
        try:
            f = Fraction(str(value).strip().replace("_", ""))
        except (ValueError, ZeroDivisionError, OverflowError):
            f = None
        if f is None:
            raise UsageError(f"{what} must be a whole number such as 1000 or 1e3; got "
                             f"{value!r}.")
        if f.denominator != 1:
            raise UsageError(f"{what} must be a whole number; got {value!r}.")
        n = int(f)
    if n < minimum:
        raise UsageError(f"{what} must be at least {minimum}; got {value!r}.")
    if maximum is not None and n > maximum:
        raise UsageError(f"{what} must be at most {maximum:,}; got {value!r}.")
    return n


# ------------------------------------------------------------------------------------------
# Memory
# ------------------------------------------------------------------------------------------

GIB = 2.0**30


def physical_memory() -> float:
    """Bytes of RAM on this machine (inf where unknown)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def _read_int(path: str) -> int | None:
    try:
        with open(path) as fh:
            return int(fh.read().strip())
    except (OSError, ValueError):
        return None  # absent, or "max" (no limit)


def _inactive_file(stat_path: str, key: str) -> int:
    """Reclaimable page cache counted in a cgroup's usage (0 where unknown)."""
    try:
        with open(stat_path) as fh:
            for line in fh:
                name, _, value = line.partition(" ")
                if name == key:
                    return int(value)
    except (OSError, ValueError):
        pass
    return 0


def _cgroup_headroom() -> int | None:
    """Bytes left under this process's cgroup memory limit (v2, else v1; reclaimable page
    cache counts as free), None where there is no limit."""
    for root, limit, usage, key in (
            ("/sys/fs/cgroup", "memory.max", "memory.current", "inactive_file"),
            ("/sys/fs/cgroup/memory", "memory.limit_in_bytes", "memory.usage_in_bytes",
             "total_inactive_file")):
        lim, used = _read_int(f"{root}/{limit}"), _read_int(f"{root}/{usage}")
        if lim is not None and used is not None and lim < 2**60:
            used -= _inactive_file(f"{root}/memory.stat", key)
            return max(lim - max(used, 0), 0)
    return None


def memory_available(device: Any = "cpu") -> int | None:
    """Bytes available for new allocations on ``device`` (on the CPU ``MemAvailable`` of
    ``/proc/meminfo``, or less where a cgroup limit leaves less; the free memory of a CUDA
    device), or None where unknown."""
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        free, _total = torch.cuda.mem_get_info(dev)
        return int(free)
    available = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        available = None
    headroom = _cgroup_headroom()
    if headroom is not None:
        available = headroom if available is None else min(available, headroom)
    return available


def node_count(node: Any) -> int:
    """Nodes in an AST (formula or expression) tree, counted without recursion."""
    total, stack = 0, [node]
    while stack:
        item = stack.pop()
        fields = getattr(item, "__dataclass_fields__", None)
        if fields is None:
            continue
        total += 1
        for name in fields:
            if name != "pos":
                value = getattr(item, name)
                stack.extend(value if isinstance(value, tuple) else (value,))
    return total


def bytes_per_scenario(spec: Any, dtype_bytes: int = 4) -> int:
    """A generous estimate of the peak simulation and robustness memory of one scenario
    (without the controller's activations, see :func:`controller_bytes`): the states,
    their stacked trajectory and copies, and two live signals ``[H+1]`` per formula node.
    Measured on the unicycle: about 750 bytes (float32) and 1300 bytes (float64) per
    scenario; this gives 3900 and 7700. With ``substeps K`` the judged path has
    ``H*K + 1`` states."""
    steps = spec.horizon * getattr(spec, "substeps", 1) + 1
    return int(dtype_bytes * steps * (4 * len(spec.states) + 2 * node_count(spec.formula)
                                      + 16))


def controller_bytes(n_states: int, n_controls: int, hidden: Sequence[int], batch: int,
                     dtype_bytes: int = 4, *, grad: bool = False) -> int:
    """Peak bytes of a controller ``[n_states (+1 time), *hidden, n_controls]`` built and
    applied to a batch of ``batch`` states: its weights eight times over (construction,
    seeded initialisation and the copies a simulation makes: measured 6.7 times the
    weights' size at hidden 6000,6000; twelve times with gradients and Adam's moments when
    ``grad``), and per row the widest two consecutive activations (every activation kept
    for the backward pass when ``grad``)."""
    sizes = [n_states + 1, *(int(h) for h in hidden), n_controls]
    weights = sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    if grad:
        rows = 2 * sum(sizes)
        weights *= 12
    else:
        rows = max(a + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        weights *= 8
    return int(dtype_bytes * (weights + batch * rows))


def check_memory(need: int, what: str, fix: str, device: Any = "cpu",
                 fraction: float = 0.8) -> None:
    """Refuse a computation that needs ``need`` bytes when at most ``fraction`` of the
    memory available on ``device`` may be used (no check where that is unknown).

    ``what`` says what needs the memory (e.g. ``"hidden=(30000, 30000) with n=500"``) and
    ``fix`` what to do instead; both go into the :class:`UsageError`."""
    available = memory_available(device)
    if available is None:
        available = physical_memory()
        if math.isinf(available):
            return
    if need <= fraction * available:
        return
    raise UsageError(f"{what} needs about {need / GIB:.1f} GiB of memory, but only "
                     f"{available / GIB:.1f} GiB are available. {fix}")


# ------------------------------------------------------------------------------------------
# Input files
# ------------------------------------------------------------------------------------------

#: The largest spec file read (a spec is hand-written text; this is ~20,000 long lines).
MAX_SPEC_BYTES = 2**20


def check_input_file(path: str | Path, what: str, max_bytes: int | None = None,
                     expansion: float = 1.0) -> int:
    """The size in bytes of an existing input file ``path`` (a ``what``, e.g. ``"Spec
    file"``); :class:`UsageError` if it is no regular file (a device such as /dev/zero, a
    pipe: stlsynth would read it forever), is larger than ``max_bytes``, or would need more
    memory than is available when read (``expansion`` bytes of memory per byte of file).
    A missing file or a folder is left to the caller's own message."""
    from stlsynth.outputs import check_path_name

    check_path_name(path, f"a {what[0].lower()}{what[1:]}")
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return 0
    if stat.S_ISDIR(st.st_mode):
        return 0
    if not stat.S_ISREG(st.st_mode):
        raise UsageError(f'{what} "{p}" is not a regular file (a device, pipe or socket), '
                         "which stlsynth does not read: it may never end. Save the data to a "
                         "file and give that.")
    if max_bytes is not None and st.st_size > max_bytes:
        raise UsageError(f'{what} "{p}" is {st.st_size:,} bytes, more than the '
                         f"{max_bytes:,} stlsynth reads for one. Is it the right file?")
    if expansion > 0:
        check_memory(int(st.st_size * expansion), f'Reading {what.lower()} "{p}" '
                     f"({st.st_size / GIB:.1f} GiB)", "Split it into smaller files.")
    return int(st.st_size)


# ------------------------------------------------------------------------------------------
# Results
# ------------------------------------------------------------------------------------------


def check_finite_scores(values: Any, what: str, item: str = "trajectory",
                        ids: Sequence[str] | None = None, *, infinite_ok: bool = False) -> None:
    """:class:`UsageError` if ``values`` ``[N]`` (computed from finite states) holds NaN or
    infinite entries: the spec's expressions are undefined or overflow there, and a mean,
    minimum or satisfied count of them would be meaningless. ``what`` names the score
    (``"robustness"``, ``"performance"``...), ``item`` an entry (``"trace"``...), ``ids``
    the entries (default: their index). ``infinite_ok``: only NaN is a fault (the
    robustness of ``spec true`` is +inf, see
    :func:`stlsynth.semantics.nnf.constant_value`)."""
    values = np.asarray(values, dtype=np.float64)
    nan, inf = np.isnan(values), np.isinf(values)
    if infinite_ok:
        inf = np.zeros_like(nan)
    bad = nan | inf
    if not bad.any():
        return
    first = int(np.flatnonzero(bad)[0])
    name = ids[first] if ids is not None else str(first)
    kind = "NaN or infinite" if nan.any() and inf.any() else "NaN" if nan.any() else "infinite"
    where = "the reward" if what == "performance" else "an expression of the spec"
    if kind == "infinite":
        cause = (f"{where} overflows or divides by zero on them (1/0, exp of a large "
                 "number, ...). Guard it, e.g. 1/max(abs(d), 1e-9).")
    else:
        cause = (f"{where} is undefined on them (log or sqrt of a negative number, 0/0, "
                 "inf - inf, ...). Guard it, e.g. sqrt(abs(x)).")
    plural = "trajectories" if item == "trajectory" else f"{item}s"
    raise UsageError(f"The {what} of {int(bad.sum())} of {values.size} {plural} is {kind} "
                     f"(first: {item} {name}) although their states are finite: {cause}")
