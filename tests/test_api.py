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
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=str(__import__('pathlib').Path(__file__).parents[1]))
    assert out.stdout.strip() == "False"
