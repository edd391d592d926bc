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

from stlsynth.errors import UsageError
from stlsynth.spec.model import Spec

TRACE_COLUMNS = ("trace", "id")
STEP_COLUMN = "step"


@dataclass(frozen=True)
class Traces:
    """Loaded traces: ``data`` float64 ``[N, steps, n]`` and one label per trace."""

    data: np.ndarray
    ids: tuple[str, ...]


def load_traces(path: str | Path, spec: Spec) -> np.ndarray:
    """Trajectories of ``path`` as float64 ``[N, steps, len(spec.states)]``."""
    return read_traces(path, spec).data


def read_traces(path: str | Path, spec: Spec) -> Traces:
    """Like :func:`load_traces`, with trace labels (CSV ids, or ``0..N-1`` for .npy)."""
    p = Path(path)
    if not p.is_file():
        what = "a folder, not a file" if p.is_dir() else "not found"
        raise UsageError(f'Trace file "{p}" is {what}. Give a .npy or .csv file.')
    suffix = p.suffix.lower()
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
    try:
        arr = np.load(p, allow_pickle=False)
    except ValueError as exc:
        raise UsageError(f'Trace file "{p}" is not a plain numeric .npy array ({exc}); '
                         "save a float array with numpy.save.") from None
    except (OSError, EOFError) as exc:
        raise UsageError(f'Cannot read trace file "{p}" as .npy: {exc}. Is it truncated or '
                         "another format?") from None
    if not isinstance(arr, np.ndarray):
        raise UsageError(f'Trace file "{p}" holds several arrays (.npz?); give one .npy array.')
    if arr.dtype.kind not in "fiub":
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


def _read_csv(p: Path, spec: Spec) -> Traces:
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError:
        raise UsageError(f'Trace file "{p}" is not UTF-8 text; give a .csv text file.') from None
    except (OSError, csv.Error) as exc:
        raise UsageError(f'Cannot read trace file "{p}" as CSV: {exc}.') from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise UsageError(f'Trace file "{p}" is empty; it needs a header row naming the states '
                         f"({', '.join(spec.states)}) and one row per step.")
    header = [h.strip() for h in rows[0]]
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
    if len(rows) == 1:
        raise UsageError(f'Trace file "{p}" has a header but no rows of data.')
    cols = {h: i for i, h in enumerate(header)}
    state_idx = [cols[s] for s in spec.states]
    id_idx = cols[id_cols[0]] if id_cols else None
    step_idx = cols.get(STEP_COLUMN)
    groups: dict[str, list[list[float]]] = {}
    steps: dict[str, list[str]] = {}
    for lineno, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise UsageError(f'Trace file "{p}", line {lineno}: {len(row)} fields but the header '
                             f"has {len(header)}.")
        values = []
        for s, i in zip(spec.states, state_idx, strict=True):
            cell = row[i].strip()
            try:
                values.append(float(cell))
            except ValueError:
                raise UsageError(f'Trace file "{p}", line {lineno}, column {s}: "{cell}" is not '
                                 "a number.") from None
        key = row[id_idx].strip() if id_idx is not None else "0"
        groups.setdefault(key, []).append(values)
        if step_idx is not None:
            steps.setdefault(key, []).append(row[step_idx].strip())
    for key, labels in steps.items():
        expected = [str(k) for k in range(len(labels))]
        if [_int_text(s) for s in labels] != expected:
            raise UsageError(f'Trace file "{p}": the step column of trace "{key}" must count '
                             "0, 1, 2, ... in file order; sort the rows by step.")
    lengths = {k: len(v) for k, v in groups.items()}
    if len(set(lengths.values())) > 1:
        shown = ", ".join(f'"{k}": {n}' for k, n in list(lengths.items())[:6])
        raise UsageError(f'Trace file "{p}": traces have different numbers of steps ({shown}'
                         f"{', ...' if len(lengths) > 6 else ''}); every trace needs the same "
                         "number of rows.")
    data = np.array(list(groups.values()), dtype=np.float64)
    return Traces(data, tuple(groups))


def _int_text(text: str) -> str:
    try:
        value = float(text)
    except ValueError:
        return text
    return str(int(value)) if value.is_integer() else text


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
