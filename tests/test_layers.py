"""The layers import downward only: the spec front end never imports the semantics, the
dynamics plugins or torch (issue 12: spec/summary.py imported both)."""

import ast as pyast
from pathlib import Path

SPEC = Path(__file__).resolve().parents[1] / "stlsynth" / "spec"
ABOVE = ("stlsynth.semantics", "stlsynth.dynamics", "stlsynth.train", "stlsynth.risk",
         "stlsynth.simulate", "stlsynth.cli", "torch")


def test_the_spec_layer_imports_nothing_above_it():
    found = []
    for path in sorted(SPEC.glob("*.py")):
        for node in pyast.walk(pyast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, pyast.Import) else
                     [node.module or ""] if isinstance(node, pyast.ImportFrom) else [])
            found += [f"{path.name}:{node.lineno} imports {n}" for n in names
                      if n.startswith(ABOVE)]
    # the one exception: the checker asks the plugin registry for a plugin's state names
    allowed = [f for f in found if f.startswith("check.py") and "stlsynth.dynamics.registry"
               in f]
    assert sorted(set(found) - set(allowed)) == []
