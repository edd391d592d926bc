"""``substeps K``: the declaration, the refined semantics, intermediate states, between-step
checks (issue 30)."""

from __future__ import annotations

from pathlib import Path

import pytest

from stlsynth.errors import SpecError, SpecSyntaxError
from stlsynth.spec import format_spec, parse_spec, spec_from_text

ROOT = Path(__file__).resolve().parents[1]
REACH_AVOID = (ROOT / "benchmarks" / "suite" / "di_reach_avoid.stl").read_text()


def with_substeps(text: str, line: str) -> str:
    return text.replace("horizon 10\n", f"horizon 10\n{line}\n", 1)


# --------------------------------------------------------------------------- the declaration


def test_substeps_line_is_checked_and_printed_back():
    spec = spec_from_text(with_substeps(REACH_AVOID, "substeps 10"))
    assert spec.substeps == 10 and spec.horizon == 10
    assert spec_from_text(REACH_AVOID).substeps == 1
    tree = parse_spec(with_substeps(REACH_AVOID, "substeps 7"))
    assert "substeps 7\n" in format_spec(tree)
    assert parse_spec(format_spec(tree)) == tree


@pytest.mark.parametrize("line, fault", [
    ("substeps 0", "at least 1"),
    ("substeps 101", "at most 100"),
    ("substeps 3\nsubsteps 4", 'Duplicate "substeps"'),
])
def test_bad_substeps_lines_are_named(line, fault):
    with pytest.raises(SpecError) as info:
        spec_from_text(with_substeps(REACH_AVOID, line))
    assert fault in str(info.value)


def test_substeps_must_be_a_whole_number():
    with pytest.raises(SpecSyntaxError, match="whole number"):
        spec_from_text(with_substeps(REACH_AVOID, "substeps 2.5"))
