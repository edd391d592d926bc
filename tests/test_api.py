"""The public API: every advertised name resolves, and importing stlsynth needs no torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

import stlsynth


@pytest.mark.parametrize("name", stlsynth.__all__)
def test_every_public_name_resolves(name):
    assert getattr(stlsynth, name) is not None


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        stlsynth.nope  # noqa: B018


def test_import_and_load_spec_do_not_import_torch():
    code = ("import sys, stlsynth; stlsynth.load_spec('specs/unicycle.stl'); "
            "print('torch' in sys.modules)")
    assert _python(code).stdout.strip() == "False"


_CHECK_AFTER_IMPORTING_EVERYTHING = r"""
import importlib, json, pkgutil, types
import stlsynth

subs = sorted(m.name for m in pkgutil.walk_packages(stlsynth.__path__, "stlsynth.")
              if not m.name.endswith("__main__"))
for name in subs:
    importlib.import_module(name)
faults = []
direct = {n.split(".")[1] for n in subs}
for name in stlsynth.__all__:
    obj = getattr(stlsynth, name)
    if name in direct:
        faults.append(f"{name} is also a submodule")
    if isinstance(obj, types.ModuleType):
        faults.append(f"{name} is a module")
    if name in stlsynth.PUBLIC:
        module, attr = stlsynth.PUBLIC[name].split(":")
        if obj is not getattr(importlib.import_module(module), attr):
            faults.append(f"{name} is not {stlsynth.PUBLIC[name]}")
for name in ("train", "simulate", "evaluate", "rollout"):
    if not isinstance(getattr(stlsynth, name), types.ModuleType):
        faults.append(f"stlsynth.{name} is not the module")
print(json.dumps(faults))
"""


def test_public_names_survive_importing_every_submodule():
    """The trap of issue 12: ``import stlsynth.train`` made ``stlsynth.train`` the module,
    so a later ``stlsynth.train(spec)`` said "module is not callable". Checked in a fresh
    interpreter (collection here has already imported the modules)."""
    import json
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", _CHECK_AFTER_IMPORTING_EVERYTHING],
                         capture_output=True, text=True, cwd=str(Path(__file__).parents[1]))
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_submodule_names_are_always_the_modules_even_before_import():
    code = ("import stlsynth, types; print(all(isinstance(getattr(stlsynth, n), "
            "types.ModuleType) for n in ('train', 'simulate', 'evaluate', 'rollout')))")
    assert _python(code).stdout.strip() == "True"


def _python(code: str) -> subprocess.CompletedProcess:
    """``code`` run by a fresh interpreter in the repository root."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, cwd=str(__import__("pathlib").Path(__file__).parents[1]))
