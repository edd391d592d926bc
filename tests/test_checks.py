"""The shared checks (stlsynth.checks): one wording for every command."""

import pytest
import torch

from stlsynth import checks
from stlsynth.errors import UsageError


def test_check_seed_accepts_the_torch_range_and_names_huge_seeds_briefly():
    assert checks.check_seed(0) == 0 and checks.check_seed(checks.MAX_SEED) == checks.MAX_SEED
    for bad in (-1, 2**63, True, 1.0, "3"):
        with pytest.raises(UsageError, match="seed must be a whole number"):
            checks.check_seed(bad)
    with pytest.raises(UsageError, match="a 52-digit number"):
        checks.check_seed(10**51)


def test_parse_dtype_takes_names_and_dtypes_and_refuses_others():
    assert checks.parse_dtype("float64") is torch.float64
    assert checks.parse_dtype(torch.float32) is torch.float32
    assert checks.dtype_name(torch.float64) == "float64"
    with pytest.raises(UsageError, match='Unknown dtype "float16"'):
        checks.parse_dtype("float16")


def test_check_count_names_the_keyword_and_its_bounds():
    assert checks.check_count("1e3", "n") == 1000 == checks.check_count(1e3, "n")
    with pytest.raises(UsageError, match="^n must be at least 1"):
        checks.check_count(0, "n")
    with pytest.raises(UsageError, match="^chunk must be at most 10"):
        checks.check_count(11, "chunk", maximum=10)
    for bad in ("1.5", "x", True, "inf", "nan"):
        with pytest.raises(UsageError, match="^n must be a whole number"):
            checks.check_count(bad, "n")


def test_controller_bytes_grows_with_the_batch_and_the_layers():
    small = checks.controller_bytes(3, 2, (5,), batch=10)
    assert small == 4 * (8 * ((4 + 1) * 5 + (5 + 1) * 2) + 10 * (4 + 5))
    assert checks.controller_bytes(3, 2, (30000, 30000), batch=65536) > 2**33
    assert checks.controller_bytes(3, 2, (5,), 10, grad=True) > small


def test_check_memory_refuses_with_what_and_fix(monkeypatch):
    monkeypatch.setattr(checks, "memory_available", lambda device="cpu": 2**30)
    checks.check_memory(2**29, "x", "y")
    with pytest.raises(UsageError, match=r"^hidden=\(9\) needs about 2.0 GiB .* 1.0 GiB are "
                                         r"available\. Use less\.$"):
        checks.check_memory(2**31, "hidden=(9)", "Use less.")


def test_cgroup_limit_caps_the_memory_available(monkeypatch, tmp_path):
    files = {"/sys/fs/cgroup/memory.max": "1073741824", "/sys/fs/cgroup/memory.current":
             "805306368"}
    monkeypatch.setattr(checks, "_read_int", lambda p: int(files[p]) if p in files else None)
    stat = tmp_path / "memory.stat"
    stat.write_text("anon 1\ninactive_file 268435456\n")
    real_open = open

    def fake_open(path, *a, **k):
        return real_open(stat if path == "/sys/fs/cgroup/memory.stat" else path, *a, **k)

    monkeypatch.setattr("builtins.open", fake_open)
    # 1 GiB limit, 768 MiB used of which 256 MiB reclaimable cache: 512 MiB left
    assert checks._cgroup_headroom() == 512 * 2**20
    assert checks.memory_available("cpu") <= 512 * 2**20
