"""Plugin lookup: built-in names, module:Name, file.py:Name, entry points, unknown names."""

from __future__ import annotations

import importlib.metadata
import shutil
from pathlib import Path

import pytest

from stlsynth.dynamics import registry
from stlsynth.dynamics.quadrotor import Quadrotor
from stlsynth.dynamics.unicycle import Unicycle
from stlsynth.errors import UsageError

PLUGIN_SRC = Path(__file__).with_name("double_integrator.py")


@pytest.fixture(autouse=True)
def _fresh_cache():
    registry.lookup.cache_clear()
    yield
    registry.lookup.cache_clear()


def test_builtin_names():
    assert registry.lookup("unicycle") is Unicycle
    assert registry.lookup("quadrotor") is Quadrotor
    assert isinstance(registry.make("unicycle"), Unicycle)
    assert {"unicycle", "quadrotor"} <= set(registry.available())


def test_module_colon_name(tmp_path, monkeypatch):
    shutil.copy(PLUGIN_SRC, tmp_path / "my_di_plugin.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    cls = registry.lookup("my_di_plugin:DoubleIntegrator")
    assert cls.state_names == ("p", "v")
    assert registry.lookup("stlsynth.dynamics.unicycle:Unicycle") is Unicycle


def test_file_colon_name_relative_to_base_dir(tmp_path):
    sub = tmp_path / "plugins"
    sub.mkdir()
    shutil.copy(PLUGIN_SRC, sub / "di.py")
    cls = registry.lookup("plugins/di.py:DoubleIntegrator", base_dir=tmp_path)
    assert cls.name == "double_integrator"
    assert registry.lookup(f"{sub / 'di.py'}:DoubleIntegrator") is cls


def test_file_missing_or_class_missing(tmp_path):
    with pytest.raises(UsageError, match="not found"):
        registry.lookup("nope.py:X", base_dir=tmp_path)
    shutil.copy(PLUGIN_SRC, tmp_path / "di.py")
    with pytest.raises(UsageError, match='Did you mean "DoubleIntegrator"'):
        registry.lookup("di.py:DoubleIntegrater", base_dir=tmp_path)


def test_not_a_dynamics_subclass(tmp_path):
    (tmp_path / "bad.py").write_text("class Thing:\n    pass\n")
    with pytest.raises(UsageError, match="not a stlsynth Dynamics subclass"):
        registry.lookup("bad.py:Thing", base_dir=tmp_path)


def test_file_that_fails_to_import(tmp_path):
    (tmp_path / "broken.py").write_text("raise RuntimeError('boom')\n")
    with pytest.raises(UsageError, match="boom"):
        registry.lookup("broken.py:X", base_dir=tmp_path)


class _EP:
    def __init__(self, name, value):
        self.name, self.value = name, value


def _fake_entry_points(tmp_path, monkeypatch, eps):
    shutil.copy(PLUGIN_SRC, tmp_path / "ep_di_plugin.py")
    monkeypatch.syspath_prepend(str(tmp_path))
    real = importlib.metadata.entry_points

    def fake(**kw):
        if kw.get("group") == registry.ENTRY_POINT_GROUP:
            return [_EP(n, v) for n, v in eps]
        return real(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)


def test_entry_point_plugin(tmp_path, monkeypatch):
    _fake_entry_points(tmp_path, monkeypatch, [("di", "ep_di_plugin:DoubleIntegrator")])
    assert registry.lookup("di").name == "double_integrator"
    assert registry.available()["di"] == "ep_di_plugin:DoubleIntegrator"


def test_entry_point_never_shadows_a_builtin(tmp_path, monkeypatch):
    _fake_entry_points(tmp_path, monkeypatch, [("unicycle", "ep_di_plugin:DoubleIntegrator")])
    assert registry.lookup("unicycle") is Unicycle
    assert registry.available()["unicycle"] == "stlsynth.dynamics.unicycle:Unicycle"


def test_unknown_name_suggests_and_lists():
    with pytest.raises(UsageError) as info:
        registry.lookup("unicylce")
    msg = str(info.value)
    assert 'Did you mean "unicycle"' in msg
    assert "quadrotor" in msg and "unicycle" in msg
    assert "path/to/file.py:ClassName" in msg


def test_describe_all_reports_a_broken_entry_point(tmp_path, monkeypatch):
    _fake_entry_points(tmp_path, monkeypatch, [("di", "ep_di_plugin:DoubleIntegrator"),
                                               ("broken", "no_such_module_xyz:Thing")])
    infos = {d["name"]: d for d in registry.describe_all()}
    assert infos["di"]["states"] == ["p", "v"] and infos["di"]["target"].startswith("ep_di")
    assert "no_such_module_xyz" in infos["broken"]["error"]
    assert infos["unicycle"]["controls"] == ["v", "w"]


# Plugin classes with bad attributes checked fine and failed later as internal errors
# (KeyError from the plot, a silently wrong parameter range) or confused messages.
@pytest.mark.parametrize("old, new, message", [
    ('state_names = ("p", "v")', 'state_names = ("p", "p")', "state_names repeats p"),
    ('state_names = ("p", "v")', 'state_names = ("p", "v w")', "'v w' is not"),
    ('state_names = ("p", "v")', 'state_names = "pv"', "must be a tuple of names"),
    ('position_states = ("p",)', 'position_states = ("q",)', "q, which is not in state_names"),
    ("default=0.0, lo=0.0, hi=0.1", "default=0.5, lo=0.0, hi=0.1", "lo <= default <= hi"),
    ("default=0.0, lo=0.0, hi=0.1", "default=0.0, lo=0.2, hi=0.1", "lo <= default <= hi"),
    ("default_hidden = (8,)", "default_hidden = (0,)", "positive layer sizes"),
])
def test_bad_plugin_class_attributes_are_named(tmp_path, old, new, message):
    src = PLUGIN_SRC.read_text()
    assert old in src
    (tmp_path / "di.py").write_text(src.replace(old, new))
    with pytest.raises(UsageError, match=message):
        registry.lookup("di.py:DoubleIntegrator", base_dir=tmp_path)


def test_plugin_constructor_failure_is_named(tmp_path):
    src = PLUGIN_SRC.read_text().replace(
        "    def bound(self, raw):", "    def __init__(self):\n        raise RuntimeError('ctor "
        "boom')\n\n    def bound(self, raw):")
    (tmp_path / "di.py").write_text(src)
    with pytest.raises(UsageError, match="failed in its constructor: RuntimeError: ctor boom"):
        registry.make("di.py:DoubleIntegrator", base_dir=tmp_path)
