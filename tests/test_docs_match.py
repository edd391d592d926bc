"""The docs say what the tool does (issue 34 item 1): the generated regions
(``benchmarks/docs_tables.py``) are current, each fact has its region where the docs state
it, a changed built-in or default makes them stale, and every ``stlsynth.NAME`` the docs
mention exists."""

from __future__ import annotations

import importlib
import re

import pytest

from benchmarks import docs_tables
from stlsynth.dynamics import registry
from stlsynth.spec import load_spec

ROOT = docs_tables.ROOT
FIX = "run `python benchmarks/docs_tables.py` to regenerate them"

#: Where each fact is stated: file -> the generated regions it must hold.
WHERE = {
    "README.md": {"file:specs/unicycle.stl", "decl_keywords", "builtins", "default_weights",
                  "public_api"},
    "docs/spec-language.md": {"file:specs/unicycle.stl", "keywords", "builtins",
                              "weight_forms", "default_weights"},
    "docs/dynamics.md": {"dynamics_table", "fields:stlsynth.simulate.SimulationResult"},
    "docs/semantics.md": {"default_weights"},
    "docs/security.md": {"builtins"},
}


def test_generated_regions_are_current():
    assert docs_tables.stale() == [], f"stale generated docs: {FIX}"


def test_each_fact_is_stated_by_its_generated_region():
    found = docs_tables.regions()
    for rel, kinds in WHERE.items():
        assert kinds <= set(found[rel]), (rel, kinds - set(found[rel]))


def _outside_regions(rel: str) -> str:
    return docs_tables.MARK.sub("", (ROOT / rel).read_text())


def test_no_hand_written_list_of_built_ins_or_default_weights_is_left():
    for rel in docs_tables.DOCS:
        text = _outside_regions(rel)
        assert "`unicycle`, `quadrotor`" not in text, rel
        assert not re.search(r'DEFAULT_WEIGHTS = "', text), rel
        assert not re.search(r"`(squared|softmax|boltzmann|lse)` \(default\)", text), rel


def test_a_new_built_in_makes_the_docs_stale(monkeypatch):
    monkeypatch.setitem(registry._BUILTINS, "cart_test",
                        "tests.double_integrator:DoubleIntegrator")
    registry.lookup.cache_clear()
    try:
        bad = docs_tables.stale()
    finally:
        monkeypatch.delitem(registry._BUILTINS, "cart_test")
        registry.lookup.cache_clear()
    assert "README.md: gen:builtins" in bad and "docs/dynamics.md: gen:dynamics_table" in bad


def test_a_changed_default_or_public_name_makes_the_docs_stale(monkeypatch):
    import stlsynth
    from stlsynth.spec import model

    monkeypatch.setattr(model, "DEFAULT_WEIGHTS", "squared")
    assert "docs/spec-language.md: gen:default_weights" in docs_tables.stale()
    monkeypatch.undo()
    monkeypatch.setitem(stlsynth.PUBLIC, "simulate_it", "stlsynth.simulate:simulate")
    monkeypatch.setattr(stlsynth, "__all__", [*stlsynth.__all__, "simulate_it"])
    assert "README.md: gen:public_api" in docs_tables.stale()


def test_an_undocumented_result_field_is_refused(monkeypatch):
    from stlsynth.simulate import SimulationResult

    monkeypatch.setattr(SimulationResult, "__doc__", "No attributes.")
    with pytest.raises(SystemExit, match="SimulationResult.spec has no entry"):
        docs_tables.render("fields:stlsynth.simulate.SimulationResult", inline=False)


_FILE_SUFFIXES = {"json", "jsonl", "csv", "png", "pt", "npy", "stl", "md", "py", "onnx"}


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


def test_every_stlsynth_name_in_the_docs_exists():
    missing = set()
    for rel in docs_tables.DOCS:
        text = (ROOT / rel).read_text()
        for m in re.finditer(r"(?<![\w/.-])stlsynth(?:\.[A-Za-z_]\w*)+", text):
            name = m.group()
            if name.rsplit(".", 1)[-1] in _FILE_SUFFIXES:
                continue                        # a file name such as stlsynth.json
            if not _resolves(name):
                missing.add(f"{rel}: {name}")
        for m in re.finditer(r"from (stlsynth[\w.]*) import ([\w, ]+)", text):
            for name in m.group(2).split(","):
                if name.strip() and not _resolves(f"{m.group(1)}.{name.strip()}"):
                    missing.add(f"{rel}: from {m.group(1)} import {name.strip()}")
    assert not missing, sorted(missing)


def test_the_plugin_example_in_dynamics_md_loads_and_simulates(tmp_path):
    text = (ROOT / "docs" / "dynamics.md").read_text()
    code = re.search(r"```python\n(from stlsynth\.dynamics\.base import .*?)```", text,
                     re.DOTALL).group(1)
    (tmp_path / "cart.py").write_text(code)
    (tmp_path / "cart.stl").write_text(
        "dynamics cart.py:Cart\nhorizon 10\ninit p in [0, 0.1], v = 0\n"
        "param drag in [0, 0.05]\nreward -v^2\nspec F[0,10] p > 0.2\n")
    spec = load_spec(tmp_path / "cart.stl")
    cls = registry.lookup(spec.dynamics, tmp_path)
    assert cls.name not in registry._BUILTINS
    from stlsynth import simulate_controller

    result = simulate_controller(spec, n=4)
    assert result.trajectories.shape == (4, 11, 2)
