"""The shape of ``stlsynth/train/`` (issue 32): no import cycle among its files (type-only
imports counted), one method registry matching the option's choices, every option in one
``--help`` group, and ``train --help`` shown in those panels with every default."""

from __future__ import annotations

import ast
from dataclasses import fields
from pathlib import Path

from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.train.flags import GROUPS, OPTION_HELP
from stlsynth.train.method import REGISTRY, method
from stlsynth.train.options import METHODS, TrainOptions

TRAIN = Path(__file__).resolve().parents[1] / "stlsynth" / "train"


def _imports() -> dict[str, set[str]]:
    mods = {p.stem for p in TRAIN.glob("*.py")}
    edges: dict[str, set[str]] = {}
    for p in TRAIN.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                parts = node.module.split(".")
                if parts[:2] == ["stlsynth", "train"] and len(parts) > 2:
                    deps.add(parts[2])
                elif node.module == "stlsynth.train":
                    deps |= {a.name for a in node.names if a.name in mods}
        edges[p.stem] = deps - {p.stem, "__init__"}
    return edges


def test_no_import_cycle_among_the_train_files():
    edges = _imports()

    def reaches(a: str, b: str, seen: set) -> bool:
        return any(d == b or (d not in seen and reaches(d, b, seen | {d}))
                   for d in edges.get(a, ()))

    cycles = [m for m in edges if reaches(m, m, {m})]
    assert not cycles, cycles
    assert not any(m in edges["method"] for m in ("tail", "paper", "lagrangian",
                                                   "primal_dual"))


def test_the_registry_is_the_methods_option():
    assert tuple(REGISTRY) == METHODS
    assert all(callable(method(m)) for m in METHODS)


def test_every_option_has_one_group_and_a_help_line():
    names = [f.name for f in fields(TrainOptions)]
    grouped = [n for g in GROUPS.values() for n in g]
    assert sorted(grouped) == sorted(names) and set(OPTION_HELP) == set(names)
    o = TrainOptions(iters=7)
    flat = {k: v for g in o.grouped().values() for k, v in g.items()}
    assert flat == {n: getattr(o, n) for n in names} and o.grouped()["Budget"]["iters"] == 7


def test_train_help_shows_the_groups_as_panels_with_their_defaults():
    res = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    text = res.output
    panels = ["Requirement and outputs", "Budget", "Optimiser", "Warm start", "Controller"]
    at = [text.index(p) for p in panels]
    assert at == sorted(at)
    first = text[at[0]:at[1]].splitlines()
    assert len(first) < 40
    assert "--early-stop" in text and "[default: (5)]" in text and "--no-strict" not in text


def test_the_train_files_stay_small():
    """Issue 32's sizes: no file of stlsynth/train/ over 350 lines, the loop under 250."""
    sizes = {p.name: len(p.read_text().splitlines()) for p in TRAIN.glob("*.py")}
    assert {n: k for n, k in sizes.items() if k > 350} == {}
    assert sizes["loop.py"] < 250
