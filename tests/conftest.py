"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def unicycle_model(path: Path, seed: int) -> Path:
    """A model file at ``path``: the unicycle spec with a fresh controller seeded ``seed``."""
    from stlsynth.dynamics.registry import make
    from stlsynth.modelfile import save_model
    from stlsynth.simulate import fresh_controller
    from stlsynth.spec import load_spec

    spec = load_spec(ROOT / "specs" / "unicycle.stl")
    return save_model(path, spec=spec, controller=fresh_controller(make(spec.dynamics),
                                                                   seed=seed))


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray instance (2 CPUs) for the whole test session; skipped without ray."""
    import signal

    ray = pytest.importorskip("ray")
    from stlsynth.distributed import connect

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    cluster = connect("local", num_cpus=2)
    # ray.init installs its own; connect puts these back, and other tests check them
    assert {s: signal.getsignal(s) for s in handlers} == handlers
    yield cluster
    ray.shutdown()
