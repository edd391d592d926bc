"""The model file: round trip, atomic write, and refusal of missing/truncated/foreign/hostile
files with nothing executed."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch

from stlsynth.controller import Controller
from stlsynth.dynamics.unicycle import Unicycle
from stlsynth.errors import ModelFileError, UsageError
from stlsynth.modelfile import FORMAT, load_model, save_model
from stlsynth.spec import load_spec

SPEC = load_spec(Path(__file__).resolve().parents[1] / "specs" / "unicycle.stl")


def _ctrl(seed=0):
    return Controller(3, 2, (5,), generator=torch.Generator().manual_seed(seed))


def _save(tmp_path, **kw):
    return save_model(tmp_path / "m.pt", spec=SPEC, controller=_ctrl(), seed=3,
                      options={"rho": 0.3, "hidden": [5]}, metrics={"E_rob": 0.61}, **kw)


def test_round_trip(tmp_path):
    path = _save(tmp_path, extra={"history": [1.0, 2.0]})
    m = load_model(path)
    assert isinstance(m.dynamics, Unicycle) and m.spec == SPEC
    x = torch.randn(4, 3)
    assert torch.equal(m.controller(x, 2), _ctrl()(x, 2))
    assert m.options == {"rho": 0.3, "hidden": [5]} and m.seed == 3
    assert m.metrics == {"E_rob": 0.61} and m.extra == {"history": [1.0, 2.0]}
    assert set(m.versions) == {"stlsynth", "torch", "python", "numpy"}
    assert m.cbf is None and m.path == path and m.created
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == FORMAT and raw["spec_text"] == SPEC.source
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # no temporary file left behind


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    path = _save(tmp_path)
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(UsageError, match="Could not write a model file .*disk full"):
        _save(tmp_path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_non_plain_fields_are_rejected_at_save(tmp_path):
    with pytest.raises(TypeError, match="options"):
        save_model(tmp_path / "m.pt", spec=SPEC, controller=_ctrl(), options={"f": object()})
    with pytest.raises(UsageError, match="does not exist"):
        save_model(tmp_path / "nope" / "m.pt", spec=SPEC, controller=_ctrl())


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "absent.pt")


def test_truncated_file(tmp_path):
    path = _save(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        load_model(path)
    path.write_bytes(b"")
    with pytest.raises(ModelFileError):
        load_model(path)


def test_foreign_files(tmp_path):
    p = tmp_path / "sd.pt"
    torch.save(_ctrl().state_dict(), p)
    with pytest.raises(ModelFileError, match="plain state_dict"):
        load_model(p)
    torch.save({"format": "other-tool", "w": torch.zeros(2)}, p)
    with pytest.raises(ModelFileError, match='"other-tool" file'):
        load_model(p)
    torch.save([1, 2, 3], p)
    with pytest.raises(ModelFileError, match="no format tag"):
        load_model(p)
    p.write_text("not a model at all\n")  # was called possibly hostile ("Unsupported operand")
    with pytest.raises(ModelFileError, match="it is no torch archive"):
        load_model(p)


def test_wrong_version_and_missing_keys(tmp_path):
    path = _save(tmp_path)
    data = torch.load(path, weights_only=True)
    torch.save({**data, "format_version": 99}, path)
    with pytest.raises(ModelFileError, match="version 99"):
        load_model(path)
    del data["controller_state"]
    torch.save(data, path)
    with pytest.raises(ModelFileError, match="lacks controller_state"):
        load_model(path)


def test_stored_spec_that_no_longer_checks(tmp_path):
    path = _save(tmp_path)
    data = torch.load(path, weights_only=True)
    torch.save({**data, "spec_text": data["spec_text"].replace("in(E1)", "in(E9)")}, path)
    with pytest.raises(ModelFileError, match="no longer checks"):
        load_model(path)


def test_damaged_weights(tmp_path):
    path = _save(tmp_path)
    data = torch.load(path, weights_only=True)
    data["controller_state"]["layers.0.weight"] = torch.zeros(3, 3)
    torch.save(data, path)
    with pytest.raises(ModelFileError, match="do not fit"):
        load_model(path)


class _Evil:
    """Unpickling this would create a file (proof that code ran)."""

    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


@pytest.mark.parametrize("writer", ["torch", "pickle"])
def test_hostile_pickle_is_refused_and_not_executed(tmp_path, writer):
    marker = tmp_path / "PWNED"
    path = tmp_path / "evil.pt"
    payload = {"format": FORMAT, "format_version": 1, "x": _Evil(marker)}
    if writer == "torch":
        torch.save(payload, path)
    else:
        with open(path, "wb") as fh:
            pickle.dump(payload, fh)
    with pytest.raises(ModelFileError, match="nothing in it was executed"):
        load_model(path)
    assert not marker.exists()


def test_save_model_into_a_folder_that_refuses_files(tmp_path, monkeypatch):
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(UsageError, match="does not accept new files"):
        _save(tmp_path)
    assert not list(tmp_path.iterdir())


def _tampered(tmp_path, **fields):
    path = _save(tmp_path, cbf=None)
    data = torch.load(path, weights_only=True)
    torch.save({**data, **fields}, path)
    return path


@pytest.mark.parametrize("field, value, message", [
    ("spec_text", 5, 'field "spec_text" should be the spec text but is of type int'),
    ("controller_state", [1, 2], '"controller_state" should be a mapping'),
    ("cbf_state", [1, 2], '"cbf_state" should be a mapping'),
    ("options", [1], '"options" should be a mapping'),
    ("seed", "abc", '"seed" should be an integer seed'),
    ("seed", True, '"seed" should be an integer seed'),
])
def test_fields_of_the_wrong_type_are_named(tmp_path, field, value, message):
    with pytest.raises(ModelFileError, match=message):
        load_model(_tampered(tmp_path, **{field: value}))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_not_simulated(tmp_path, bad):
    state = {k: v.clone() for k, v in _ctrl().state_dict().items()}
    state["layers.1.bias"][0] = bad
    with pytest.raises(ModelFileError, match='"layers.1.bias" holds NaN or infinite'):
        load_model(_tampered(tmp_path, controller_state=state))


@pytest.mark.parametrize("dtype", [torch.int64, torch.complex64])
def test_non_real_weights_are_refused(tmp_path, dtype):
    state = dict(_ctrl().state_dict())
    state["layers.0.weight"] = state["layers.0.weight"].to(dtype)
    with pytest.raises(ModelFileError, match="not a real floating-point tensor"):
        load_model(_tampered(tmp_path, controller_state=state))


def test_huge_config_is_refused_without_allocating_it(tmp_path):
    cfg = {**_ctrl().config(), "hidden": [10**8, 10**8]}  # 4e16 bytes if it were built
    with pytest.raises(ModelFileError, match="do not fit its config"):
        load_model(_tampered(tmp_path, controller_config=cfg))


def test_empty_and_foreign_zip_files_are_named(tmp_path):
    import zipfile

    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(ModelFileError, match="is empty"):
        load_model(empty)
    foreign = tmp_path / "foreign.pt"
    with zipfile.ZipFile(foreign, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(ModelFileError, match="not in a subdirectory"):
        load_model(foreign)


def test_saved_model_gets_ordinary_file_permissions(tmp_path):
    # model files were written 0600 (mkstemp's mode), unreadable to the rest of a team
    from stlsynth.dynamics.registry import make
    from stlsynth.simulate import fresh_controller
    from stlsynth.spec import load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "specs" / "unicycle.stl")
    old = os.umask(0o022)
    try:
        path = save_model(tmp_path / "m.pt", spec=spec,
                          controller=fresh_controller(make("unicycle"), seed=0))
    finally:
        os.umask(old)
    assert (path.stat().st_mode & 0o777) == 0o644
