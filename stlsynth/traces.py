"""Recorded trajectories for ``stlsynth eval``: ``.npy`` arrays and ``.csv`` tables.

* ``.npy``: ``[N, steps, n]`` (states in the spec's declared order) or ``[steps, n]`` for a
  single trace; any real dtype; pickled object arrays are refused.
* ``.csv``: a header row, then one row per step. One column per state name (any order),
  plus optionally a ``trace`` (or ``id``) column whose value groups rows into traces (in
  order of first appearance, rows in file order) and a ``step`` column that must count
  0, 1, 2, ... within each trace. Without a trace column the whole file is one trace.

Every fault (missing file, wrong shape, missing or unknown columns, too few steps, NaN or
inf, traces of unequal length) raises :class:`~stlsynth.errors.UsageError` naming it.
No torch here.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stlsynth.checks import check_input_file
from stlsynth.errors import UsageError
from stlsynth.spec.model import Spec

TRACE_COLUMNS = ("trace", "id")
STEP_COLUMN = "step"


@dataclass(frozen=True)
class Traces:
    """Loaded traces: ``data`` float64 ``[N, steps, n]`` and one label per trace."""

    data: np.ndarray
    ids: tuple[str, ...]


def read_traces(path: str | Path, spec: Spec) -> Traces:
    """The traces of ``path``: ``data`` float64 ``[N, steps, len(spec.states)]`` and their
    labels (CSV ids, or ``0..N-1`` for .npy)."""
    p = Path(path)
    if not p.exists() or p.is_dir():
        what = "a folder, not a file" if p.is_dir() else "not found"
        raise UsageError(f'Trace file "{p}" is {what}. Give a .npy or .csv file.')
    suffix = p.suffix.lower()
    # read whole: CSV text becomes lines, then a float64 table (~6x); .npy float32 -> float64
    check_input_file(p, "Trace file", expansion=6.0 if suffix == ".csv" else 3.0)
    if suffix == ".npy":
        traces = _read_npy(p, spec)
    elif suffix == ".csv":
        traces = _read_csv(p, spec)
    else:
        raise UsageError(f'Trace file "{p}" has an unknown type "{p.suffix}": give a .npy array '
                         "[N, steps, states] or a .csv with one column per state.")
    _check_values(p, traces, spec)
    return traces


def _read_npy(p: Path, spec: Spec) -> Traces:
    n = len(spec.states)
    with p.open("rb") as fh:
        head = fh.read(6)
    if head != b"\x93NUMPY":
        kind = ("a zip archive (.npz?)" if head.startswith(b"PK") else
                "empty" if not head else "not in NumPy's .npy format")
        raise UsageError(f'Trace file "{p}" is {kind}: give one array written by numpy.save, '
                         "or a .csv with one column per state.")
    _check_npy_header(p)
    try:
        arr = np.load(p, allow_pickle=False)
    except ValueError as exc:
        raise UsageError(f'Trace file "{p}" is not a plain numeric .npy array ({exc}); '
                         "save a float array with numpy.save.") from None
    except (OSError, EOFError) as exc:
        raise UsageError(f'Cannot read trace file "{p}" as .npy: {exc}. Is it truncated or '
                         "another format?") from None
    except MemoryError:
        raise UsageError(f'Trace file "{p}" holds more data than fits in memory. Split it into '
                         "smaller files.") from None
    if not isinstance(arr, np.ndarray):
        raise UsageError(f'Trace file "{p}" holds several arrays (.npz?); give one .npy array.')
    if arr.dtype.kind == "b":
        raise UsageError(f'Trace file "{p}" holds booleans; trajectories must be real numbers '
                         "(float32 or float64), and stlsynth does not guess that True means 1. "
                         "Convert the array with .astype(float) if that is what it records.")
    if arr.dtype.kind not in "fiu":
        raise UsageError(f'Trace file "{p}" holds {arr.dtype} data; trajectories must be real '
                         "numbers (float32 or float64).")
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise UsageError(f'Trace file "{p}" has shape {list(arr.shape)}; expected [N, steps, '
                         f"{n}] (or [steps, {n}] for one trace), states in the order "
                         f"{', '.join(spec.states)}.")
    if arr.shape[2] != n:
        raise UsageError(f'Trace file "{p}" has {arr.shape[2]} state columns (shape '
                         f"{list(arr.shape)}) but the spec has {n}: "
                         f"{', '.join(spec.states)}. The last axis must hold them in that order.")
    return Traces(arr.astype(np.float64, copy=False), tuple(str(i) for i in range(arr.shape[0])))


def _check_npy_header(p: Path) -> None:
    """Refuse a .npy file whose header claims more data than the file holds (a hostile or
    truncated header would otherwise make numpy allocate the claimed size)."""
    try:
        with p.open("rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)
            shape, _fortran, dtype = read(fh)
            offset = fh.tell()
    except (ValueError, OSError, EOFError, SyntaxError, TypeError):
        return  # np.load names the fault
    if dtype.hasobject:
        return  # refused by allow_pickle=False
    claimed = dtype.itemsize
    for extent in shape:
        claimed *= int(extent)
    held = p.stat().st_size - offset
    if claimed > held:
        raise UsageError(f'Trace file "{p}": its header claims an array of shape {list(shape)} '
                         f"({claimed:,} bytes of {dtype}) but the file holds {held:,} bytes of "
                         "data; it is truncated or damaged. Save the array again with "
                         "numpy.save.")


def _read_csv(p: Path, spec: Spec) -> Traces:
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            lines = fh.read().splitlines()
    except UnicodeDecodeError:
        raise UsageError(f'Trace file "{p}" is not UTF-8 text; give a .csv text file.') from None
    except OSError as exc:
        raise UsageError(f'Cannot read trace file "{p}" as CSV: {exc}.') from None
    lines = _data_lines(p, lines)
    if not lines:
        raise UsageError(f'Trace file "{p}" is empty; it needs a header row naming the states '
                         f"({', '.join(spec.states)}) and one row per step.")
    header = [h.strip() for h in next(csv.reader(lines[:1]))]
    id_cols = [h for h in header if h in TRACE_COLUMNS]
    allowed = set(spec.states) | set(TRACE_COLUMNS) | {STEP_COLUMN}
    missing = [s for s in spec.states if s not in header]
    extra = [h for h in header if h not in allowed]
    dupes = sorted({h for h in header if header.count(h) > 1})
    problems = []
    if missing:
        problems.append(f"missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    if extra:
        problems.append(f"unknown column{'s' if len(extra) > 1 else ''} "
                        f"{', '.join(repr(e) for e in extra)}")
    if dupes:
        problems.append(f"repeated column{'s' if len(dupes) > 1 else ''} {', '.join(dupes)}")
    if len(id_cols) > 1:
        problems.append('both "trace" and "id" columns (keep one)')
    if problems:
        raise UsageError(f'Trace file "{p}": {"; ".join(problems)}. The header must name the '
                         f"states {', '.join(spec.states)}, plus optionally a trace (or id) "
                         "column and a step column.")
    if len(lines) == 1:
        raise UsageError(f'Trace file "{p}" has a header but no rows of data.')
    cols = {h: i for i, h in enumerate(header)}
    state_idx = [cols[s] for s in spec.states]
    id_idx = cols[id_cols[0]] if id_cols else None
    step_idx = cols.get(STEP_COLUMN)
    try:  # all-numeric files (the common case): numpy's C parser, ~20x faster than csv
        table = np.loadtxt(lines[1:], delimiter=",", dtype=np.float64, ndmin=2,
                           comments=None)  # a "#" line is a fault, located by the csv path
        if table.shape[1] != len(header):
            raise ValueError("column count")
        values = table[:, state_idx]
        if id_idx is None:
            group, names = np.zeros(len(table), dtype=np.int64), ["0"]
        else:  # ids are text: "01" and "1" are two traces
            ids = np.char.strip(np.loadtxt(lines[1:], delimiter=",", dtype=str, ndmin=1,
                                           usecols=[id_idx], comments=None))
            uniq, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
            appearance = np.argsort(first, kind="stable")
            group = np.argsort(appearance)[inverse]  # groups numbered in order of appearance
            names = [str(v) for v in uniq[appearance]]
        steps = None if step_idx is None else table[:, step_idx]
    except ValueError:  # text ids, quoting, or a fault: the csv module, faults located
        values, group, names, steps = _parse_rows(p, spec, header, lines, state_idx, id_idx,
                                                  step_idx)
    return _group(p, spec, values, group, names, steps)


def _data_lines(p: Path, lines: list[str]) -> list[str]:
    """The header and data rows of a CSV file: blank lines before the header and after the
    last row are dropped; an empty row among the data (blank, or only commas) is a
    :class:`UsageError` naming its line, since dropping it would shift every later step."""
    filled = [i for i, ln in enumerate(lines) if ln.strip().strip(",").strip()]
    if not filled:
        return []
    first, last = filled[0], filled[-1]
    body = lines[first:last + 1]
    if len(filled) != len(body):
        gap = next(i for i in range(first, last + 1) if not lines[i].strip().strip(",").strip())
        raise UsageError(f'Trace file "{p}", line {gap + 1}: an empty row among the data. '
                         "Every row is one step of a trace, so skipping it would shift the "
                         "later steps: remove the line, or fill in the step's values.")
    if lines[last + 1:] and any(ln.strip(", \t") == "" and "," in ln for ln in lines[last + 1:]):
        gap = next(i for i in range(last + 1, len(lines)) if "," in lines[i])
        raise UsageError(f'Trace file "{p}", line {gap + 1}: a row of empty fields. Remove the '
                         "line, or fill in the step's values.")
    return body


def _parse_rows(p: Path, spec: Spec, header: list[str], lines: list[str], state_idx: list[int],
                id_idx: int | None, step_idx: int | None):
    """Cells of the data rows through the csv module: ``values [R, n]``, trace keys and step
    labels (None where the column is absent); a ragged row or a non-number is located."""
    try:
        body = list(csv.reader(lines[1:]))
    except csv.Error as exc:
        raise UsageError(f'Cannot read trace file "{p}" as CSV: {exc}.') from None
    short = next((i for i, r in enumerate(body) if len(r) != len(header)), None)
    if short is not None:
        raise UsageError(f'Trace file "{p}", line {short + 2}: {len(body[short])} fields but the '
                         f"header has {len(header)}.")
    columns = list(zip(*body, strict=True))  # a tuple of cells per column, parsed in C
    values = np.empty((len(body), len(spec.states)))
    for j, (s, i) in enumerate(zip(spec.states, state_idx, strict=True)):
        try:
            values[:, j] = np.array(columns[i], dtype=np.float64)
        except ValueError:
            line, cell = next((k + 2, c.strip()) for k, c in enumerate(columns[i])
                              if not _is_number(c))
            raise UsageError(f'Trace file "{p}", line {line}, column {s}: "{cell}" is not '
                             "a number.") from None
    index: dict[str, int] = {}
    if id_idx is None:
        group, index["0"] = np.zeros(len(body), dtype=np.int64), 0
    else:
        group = np.fromiter((index.setdefault(c.strip(), len(index)) for c in columns[id_idx]),
                            dtype=np.int64, count=len(body))
    steps = None
    if step_idx is not None:  # a step that is no whole number can never match 0, 1, 2, ...
        steps = np.array([_step_value(c) for c in columns[step_idx]], dtype=np.float64)
    return values, group, list(index), steps


def _group(p: Path, spec: Spec, values: np.ndarray, group: np.ndarray, names: list[str],
           steps: np.ndarray | None) -> Traces:
    """Rows ``values [R, n]`` of traces ``group [R]`` (numbered in order of first appearance,
    named ``names``) into ``[N, steps, n]``; each trace's ``steps`` must count 0, 1, 2, ..."""
    order = np.argsort(group, kind="stable")  # rows of each trace together, in file order
    counts = np.bincount(group, minlength=len(names))
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    if steps is not None:
        expected = np.arange(len(order)) - np.repeat(starts, counts)
        wrong = steps[order] != expected
        if wrong.any():
            key = names[int(group[order][np.argmax(wrong)])]
            raise UsageError(f'Trace file "{p}": the step column of trace "{key}" must '
                             "count 0, 1, 2, ... in file order; sort the rows by step.")
    if len(set(counts.tolist())) > 1:
        shown = ", ".join(f'"{k}": {counts[g]}' for g, k in enumerate(names[:6]))
        raise UsageError(f'Trace file "{p}": traces have different numbers of steps ({shown}'
                         f"{', ...' if len(names) > 6 else ''}); every trace needs the same "
                         "number of rows.")
    data = values[order].reshape(len(names), int(counts[0]), len(spec.states))
    return Traces(data, tuple(names))


def _step_value(cell: str) -> float:
    """A step cell as a number (NaN if it is none)."""
    try:
        return float(cell)
    except ValueError:
        return float("nan")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_values(p: Path, traces: Traces, spec: Spec) -> None:
    data = traces.data
    if data.shape[0] == 0:
        raise UsageError(f'Trace file "{p}" holds no traces (shape {list(data.shape)}).')
    need = spec.needed_steps + 1
    if data.shape[1] < need:
        raise UsageError(f'Trace file "{p}": traces have {data.shape[1]} steps but the formula '
                         f"looks at steps 0..{spec.needed_steps}, so at least {need} are needed.")
    bad = ~np.isfinite(data)
    if bad.any():
        i, k, j = (int(v) for v in np.argwhere(bad)[0])
        kind = "NaN" if np.isnan(data[i, k, j]) else "an infinite value"
        raise UsageError(f'Trace file "{p}": trace {traces.ids[i]} has {kind} at step {k}, '
                         f'state "{spec.states[j]}" ({int(bad.sum())} non-finite value'
                         f"{'s' if bad.sum() > 1 else ''} in all). Clean or drop those traces.")
