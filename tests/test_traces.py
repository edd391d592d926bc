"""Trace loading: .npy and .csv, and a named error for every bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stlsynth.errors import UsageError
from stlsynth.spec import spec_from_text
from stlsynth.traces import read_traces

ROOT = Path(__file__).resolve().parents[1]
SPEC = spec_from_text("signals speed, gap\nhorizon 4\nspec F[0,2] speed > gap", "s.stl")


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def fails(path: Path, match: str) -> str:
    with pytest.raises(UsageError, match=match) as info:
        read_traces(path, SPEC)
    return info.value.message


# ----------------------------------------------------------------------------- .npy

def test_npy_3d_and_2d(tmp_path):
    arr = np.arange(2 * 5 * 2, dtype=np.float32).reshape(2, 5, 2)
    np.save(tmp_path / "t.npy", arr)
    out = read_traces(tmp_path / "t.npy", SPEC).data
    assert out.dtype == np.float64 and np.array_equal(out, arr)
    np.save(tmp_path / "one.npy", arr[0])
    res = read_traces(tmp_path / "one.npy", SPEC)
    assert res.data.shape == (1, 5, 2) and res.ids == ("0",)
    np.save(tmp_path / "int.npy", np.ones((3, 3, 2), dtype=np.int64))
    assert read_traces(tmp_path / "int.npy", SPEC).data.shape == (3, 3, 2)


def test_npy_wrong_shapes(tmp_path):
    np.save(tmp_path / "cols.npy", np.zeros((2, 5, 3)))
    msg = fails(tmp_path / "cols.npy", "3 state columns")
    assert "speed, gap" in msg
    np.save(tmp_path / "rank.npy", np.zeros(5))
    fails(tmp_path / "rank.npy", r"shape \[5\]; expected \[N, steps, 2\]")
    np.save(tmp_path / "short.npy", np.zeros((2, 2, 2)))
    fails(tmp_path / "short.npy", "traces have 2 steps but the formula looks at steps 0..2, "
                                  "so at least 3 are needed")
    np.save(tmp_path / "empty.npy", np.zeros((0, 5, 2)))
    fails(tmp_path / "empty.npy", "holds no traces")


def test_npy_non_finite_values_are_located(tmp_path):
    arr = np.zeros((3, 4, 2))
    arr[1, 2, 1] = np.nan
    arr[2, 0, 0] = np.inf
    np.save(tmp_path / "nan.npy", arr)
    fails(tmp_path / "nan.npy", 'trace 1 has NaN at step 2, state "gap" \\(2 non-finite values')


def test_npy_refuses_pickles_and_junk(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    fails(tmp_path / "obj.npy", "not a plain numeric .npy array")
    # random bytes were reported as "pickled (object) data" by numpy
    (tmp_path / "junk.npy").write_bytes(b"not an array at all")
    fails(tmp_path / "junk.npy", "not in NumPy's .npy format")
    (tmp_path / "empty.npy").write_bytes(b"")
    fails(tmp_path / "empty.npy", "is empty")
    np.savez(tmp_path / "z.npz", a=np.zeros(3))
    (tmp_path / "z.npz").rename(tmp_path / "z.npy")
    fails(tmp_path / "z.npy", r"a zip archive \(.npz\?\)")
    np.save(tmp_path / "str.npy", np.array([["a", "b"]]))
    fails(tmp_path / "str.npy", "real numbers")


def test_missing_file_and_unknown_type(tmp_path):
    fails(tmp_path / "nope.npy", "not found")
    fails(tmp_path, "is a folder")
    fails(write(tmp_path, "t.txt", "1 2"), 'unknown type ".txt"')


# ----------------------------------------------------------------------------- .csv

def test_csv_grouped_by_trace_column_in_order(tmp_path):
    text = "trace,gap,speed\nb,1,10\na,2,20\nb,3,30\na,4,40\nb,5,50\na,6,60\n"
    res = read_traces(write(tmp_path, "t.csv", text), SPEC)
    assert res.ids == ("b", "a")
    assert np.array_equal(res.data, [[[10, 1], [30, 3], [50, 5]], [[20, 2], [40, 4], [60, 6]]])


def test_csv_without_ids_is_one_trace_and_step_column(tmp_path):
    text = "\ufeffstep, speed ,gap\n0,1,2\n1,3,4\n2,5,6\n\n"
    res = read_traces(write(tmp_path, "t.csv", text), SPEC)
    assert res.ids == ("0",) and res.data.shape == (1, 3, 2)
    fails(write(tmp_path, "bad.csv", "step,speed,gap\n0,1,2\n2,3,4\n1,5,6\n"),
          'step column of trace "0" must count 0, 1, 2')


def test_csv_column_faults_are_named(tmp_path):
    msg = fails(write(tmp_path, "t.csv", "id,speed,time,gap2\n1,2,3,4\n"),
                "missing column gap; unknown columns 'time', 'gap2'")
    assert "header must name the states speed, gap" in msg
    fails(write(tmp_path, "d.csv", "speed,gap,speed\n1,2,3\n"), "repeated column speed")
    fails(write(tmp_path, "i.csv", "id,trace,speed,gap\n1,1,2,3\n"), 'both "trace" and "id"')


def test_csv_value_faults(tmp_path):
    fails(write(tmp_path, "n.csv", "speed,gap\n1,2\n1,x\n1,2\n"),
          'line 3, column gap: "x" is not a number')
    fails(write(tmp_path, "f.csv", "speed,gap\n1,2\n1\n"), "line 3: 1 fields but the header has 2")
    fails(write(tmp_path, "e.csv", "\n\n"), "is empty")
    fails(write(tmp_path, "h.csv", "speed,gap\n"), "no rows of data")
    fails(write(tmp_path, "r.csv", "id,speed,gap\na,1,2\na,1,2\na,1,2\nb,1,2\n"),
          'different numbers of steps \\("a": 3, "b": 1\\)')
    fails(write(tmp_path, "nan.csv", "id,speed,gap\na,1,2\na,nan,2\na,1,2\n"),
          'trace a has NaN at step 1, state "speed"')


def test_shipped_monitor_example():
    from stlsynth.spec import load_spec

    spec = load_spec(ROOT / "specs" / "monitor_example.stl")
    res = read_traces(ROOT / "specs" / "monitor_example.csv", spec)
    assert res.ids == ("a", "b", "c") and res.data.shape == (3, 11, 2)


def test_numeric_and_text_csv_paths_agree(tmp_path):
    # all-numeric files go through numpy's parser (a 44 MB file took 13 s through the csv
    # module, now about 1 s); files with text ids through csv: the same traces either way
    rng = np.random.default_rng(4)
    n, steps = 7, 12
    rows = [(k, s, *rng.normal(size=2).tolist()) for s in range(steps)
            for k in (5, 2, 9, 0, 3, 8, 1)]
    numeric = "trace,step,speed,gap\n" + "".join(f"{k},{s},{a!r},{b!r}\n"
                                                  for k, s, a, b in rows)
    text = "trace,step,speed,gap\n" + "".join(f"run{k},{s}.0,{a!r},{b!r}\n"
                                               for k, s, a, b in rows)
    fast = read_traces(write(tmp_path, "n.csv", numeric), SPEC)
    slow = read_traces(write(tmp_path, "t.csv", text), SPEC)
    assert fast.ids == ("5", "2", "9", "0", "3", "8", "1")  # order of first appearance
    assert slow.ids == tuple(f"run{k}" for k in fast.ids)
    assert fast.data.shape == (n, steps, 2) and np.array_equal(fast.data, slow.data)
    want = np.array([[r[2:] for r in rows if r[0] == k] for k in (5, 2, 9, 0, 3, 8, 1)])
    assert np.array_equal(fast.data, want)  # states in spec order: speed, gap
