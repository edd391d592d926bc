"""``risk --ray`` on a local Ray instance: bitwise the numbers of ``risk`` and ``risk
--workers 2`` for N = 1e6, also after a worker process is killed mid-run."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from conftest import unicycle_model
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.risk import estimate_risk

pytest.importorskip("ray")

N = 1_000_000
BETAS = (0.95, 0.999)
RUN_KEYS = ("seconds", "scenarios_per_second", "workers", "backend")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return unicycle_model(tmp_path_factory.mktemp("riskray") / "uni.pt", seed=2)


def _numbers(report_dict: dict) -> str:
    """Every number of the report but how it was run (time, workers, backend)."""
    return json.dumps({k: v for k, v in report_dict.items() if k not in RUN_KEYS},
                      sort_keys=True)


@pytest.fixture(scope="module")
def local_two_workers(model_path) -> str:
    return _numbers(estimate_risk(model_path, n=N, betas=BETAS, seed=1, workers=2).to_dict())


def test_ray_bitwise_equals_local_and_workers(model_path, ray_local, local_two_workers):
    one = _numbers(estimate_risk(model_path, n=N, betas=BETAS, seed=1).to_dict())
    assert one == local_two_workers
    res = CliRunner().invoke(app, ["risk", str(model_path), "--n", "1e6", "--beta", "0.95",
                                   "--beta", "0.999", "--seed", "1", "--ray", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["backend"] == "ray" and out["workers"] == ray_local.cpus == 2
    assert _numbers(out) == local_two_workers


def _running_task_pids() -> list[int]:
    """Ray workers now executing a risk range (Ray titles them ``ray::_risk_range``)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::_risk_range"):
                pids.append(int(entry.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs /proc")
def test_killed_worker_is_retried_and_answer_unchanged(model_path, ray_local,
                                                       local_two_workers):
    result: dict = {}

    def run():
        try:
            result["report"] = estimate_risk(model_path, n=N, betas=BETAS, seed=1, workers=2,
                                             ray="auto")
        except BaseException as exc:  # noqa: BLE001 - handed to the test thread
            result["error"] = exc

    thread = threading.Thread(target=run)
    thread.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        pids = _running_task_pids()
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            killed = pids[0]
        time.sleep(0.02)
    thread.join(300)
    assert killed is not None, "no risk task was seen running, so none was killed"
    assert "error" not in result, result.get("error")
    assert _numbers(result["report"].to_dict()) == local_two_workers


def test_connect_keeps_the_process_signal_handlers(tmp_path):
    """``ray.init`` installs its own SIGTERM handler (a stack dump and abort, exit 134);
    :func:`stlsynth.distributed.connect` puts the caller's back, so SIGTERM during a
    ``--ray`` run ends the process as it would without Ray (here: exit 143, no dump)."""
    import subprocess
    import sys

    script = tmp_path / "term.py"
    script.write_text(
        "import os, signal, sys, time\n"
        "from stlsynth.distributed import connect\n"
        "mine = lambda *a: None\n"
        "signal.signal(signal.SIGINT, mine)\n"
        "connect('local', num_cpus=1)\n"
        "assert signal.getsignal(signal.SIGINT) is mine\n"
        "assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL\n"
        "print('kept', flush=True)\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(30)\n")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=120)
    assert "kept" in res.stdout, res.stderr[-2000:]
    assert res.returncode == -signal.SIGTERM, (res.returncode, res.stderr[-2000:])
    assert "SIGTERM received" not in res.stderr
