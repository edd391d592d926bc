"""benchmarks/fuzz_cli.py works: a short seeded run executes cases of every command and
writes its report (the long runs are the benchmark's job, see docs/security.md)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_short_fuzz_run_covers_every_command(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fuzz_cli.py"),
                          "--cases", "24", "--seed", "1", "--out", str(tmp_path / "f"),
                          "--case-timeout", "60"], capture_output=True, text=True, cwd=ROOT)
    assert "Traceback" not in out.stderr, out.stderr
    assert out.returncode in (0, 1), out.stderr
    # a fixed, seeded set of cases (not a time budget), so the run is the same under any load
    report = json.loads((tmp_path / "f" / "report.json").read_text())
    assert isinstance(report, list)
    for command in ("check", "eval", "risk", "simulate"):
        assert command in out.stdout
    assert report == [], report  # none of these seeded cases may find a fault
    assert out.returncode == 0, out.stdout
