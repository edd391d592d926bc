"""Rewrite the generated regions of the docs from the code, so each fact has one source.

A region is marked in a Markdown file as ``<!-- gen:KIND -->...<!-- /gen:KIND -->`` (inline,
inside a sentence or a table cell) or with the content on lines of its own (a block).
``KIND`` names a generator below, optionally with an argument after a colon
(``gen:file:specs/unicycle.stl``, ``gen:fields:stlsynth.simulate.SimulationResult``):

* ``builtins``: the built-in dynamics plugins (``stlsynth.dynamics.registry``), inline;
* ``dynamics_table``: their states, controls, parameters and default nets, a table;
* ``default_weights`` / ``weight_forms``: ``DEFAULT_WEIGHTS`` and the names of
  ``WEIGHT_FORMS`` (``stlsynth.spec.model``), inline;
* ``decl_keywords`` / ``keywords``: the words that start a declaration, and every keyword
  of the grammar besides the formula syntax's reserved words (``spec/grammar.lark``), inline;
* ``public_api``: every name of ``stlsynth.__all__`` with the first line of its docstring;
* ``fields:MODULE.CLASS``: a dataclass's fields, their types and the docstring's
  ``Attributes:`` entries;
* ``file:PATH``: a file of the repository verbatim, in a ``text`` code block.

    python benchmarks/docs_tables.py            # rewrite every stale region in place
    python benchmarks/docs_tables.py --check    # list stale regions, exit 1 if any

``tests/test_docs_match.py`` runs the check, so a changed built-in, default or public name
fails the tests until the docs are regenerated.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The Markdown files that may hold generated regions.
DOCS = ("README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")))
MARK = re.compile(r"<!-- gen:(?P<kind>[\w.:/-]+) -->(?P<body>.*?)<!-- /gen:(?P=kind) -->",
                  re.DOTALL)


def _code(items) -> str:
    return ", ".join(f"`{i}`" for i in items)


def _md(text: str) -> str:
    """A docstring fragment as Markdown on one line: reST roles (``:class:`~a.B```) and
    double backquotes become single-backquoted code."""
    text = re.sub(r":\w+:`(~?)([\w.]+)`",
                  lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`",
                  text)
    return " ".join(text.replace("``", "`").split()).replace("|", "\\|")


def builtins() -> str:
    from stlsynth.dynamics.registry import _BUILTINS

    return _code(_BUILTINS)


def _range(info) -> str:
    return f"[{info.lo:g}, {info.hi:g}], default {info.default:g}"


def dynamics_table() -> str:
    from stlsynth.dynamics.registry import _BUILTINS, lookup

    rows = ["| name | states | controls | uncertain parameters | plotted | default net |",
            "|---|---|---|---|---|---|"]
    for name in _BUILTINS:
        cls = lookup(name)
        params = "; ".join(f"`{k}` in {_range(v)}" + (f" ({v.doc})" if v.doc else "")
                           for k, v in cls.params.items()) or "none"
        rows.append(f"| `{name}` | {_code(cls.state_names)} | {_code(cls.control_names)} | "
                    f"{params} | {_code(cls.plot_states())} | hidden "
                    f"`{tuple(cls.default_hidden)}` |")
    return "\n".join(rows)


def default_weights() -> str:
    from stlsynth.spec.model import DEFAULT_WEIGHTS

    return f"`{DEFAULT_WEIGHTS}`"


def weight_forms() -> str:
    from stlsynth.spec.model import WEIGHT_FORMS

    return _code(WEIGHT_FORMS)


def decl_keywords() -> str:
    from stlsynth.spec.parser import decl_keywords as words

    return _code(words())


def keywords() -> str:
    """Every word of the grammar that is a keyword somewhere, the reserved ones aside."""
    from stlsynth.spec.check import RESERVED
    from stlsynth.spec.parser import _lark

    words = [t.pattern.value for t in _lark().terminals
             if t.pattern.type == "str" and re.fullmatch(r"[a-z]+", t.pattern.value)]
    return "`" + " ".join(w for w in dict.fromkeys(words) if w not in RESERVED) + "`"


def _first_line(obj) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return _md(doc.split("\n\n")[0]) if doc else ""


def public_api() -> str:
    import stlsynth

    rows = ["| name | what it is | defined in |", "|---|---|---|"]
    names = [*stlsynth.PUBLIC, *(n for n in stlsynth.__all__ if n not in stlsynth.PUBLIC)]
    for name in names:
        if name.startswith("__"):
            continue
        obj = getattr(stlsynth, name)
        target = stlsynth.PUBLIC.get(name) or f"{obj.__module__}:{obj.__qualname__}"
        rows.append(f"| `stlsynth.{name}` | {_first_line(obj)} | `{target}` |")
    return "\n".join(rows)


def _attributes(doc: str) -> dict[str, str]:
    """The ``Attributes:`` entries of a Google-style docstring: field name -> text (an
    entry ``a, b: text`` gives both names the text)."""
    lines = doc.expandtabs().splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes:")
    except StopIteration:
        return {}
    entries: list[tuple[list[str], list[str]]] = []
    indent = None
    for ln in lines[start + 1:]:
        if not ln.strip():
            continue
        width = len(ln) - len(ln.lstrip())
        if indent is None:
            indent = width
        if width < indent:
            break
        m = re.match(r"\s*([\w, ]+):\s*(.*)", ln)
        if width == indent and m:
            entries.append(([n.strip() for n in m.group(1).split(",")], [m.group(2)]))
        elif entries:
            entries[-1][1].append(ln.strip())
    return {n: _md(" ".join(text)) for names, text in entries for n in names}


def fields(path: str) -> str:
    module, _, name = path.rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    docs = _attributes(cls.__doc__ or "")
    rows = ["| field | type | meaning |", "|---|---|---|"]
    for f in dataclasses.fields(cls):
        if f.name not in docs:
            raise SystemExit(f"{path}.{f.name} has no entry in the docstring's Attributes: "
                             "section; document it there.")
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        kind = kind.replace("|", "\\|")  # a union type inside a table cell
        rows.append(f"| `{f.name}` | `{kind}` | {docs[f.name]} |")
    return "\n".join(rows)


def file(path: str) -> str:
    return "```text\n" + (ROOT / path).read_text().rstrip("\n") + "\n```"


GENERATORS: dict[str, Callable[..., str]] = {
    "builtins": builtins, "dynamics_table": dynamics_table, "default_weights": default_weights,
    "weight_forms": weight_forms, "decl_keywords": decl_keywords, "keywords": keywords,
    "public_api": public_api, "fields": fields, "file": file,
}


def render(kind: str, inline: bool) -> str:
    """The body a region of ``kind`` must have (a block's on lines of its own)."""
    name, _, argument = kind.partition(":")
    if name not in GENERATORS:
        raise SystemExit(f'Unknown generated region "gen:{kind}"; known: '
                         f"{', '.join(GENERATORS)}.")
    text = GENERATORS[name](argument) if argument else GENERATORS[name]()
    return text if inline else f"\n{text}\n"


def regenerate(text: str) -> str:
    """``text`` with every marked region's body rewritten."""
    def one(m: re.Match) -> str:
        inline = "\n" not in m.group("body")
        return (f"<!-- gen:{m.group('kind')} -->{render(m.group('kind'), inline)}"
                f"<!-- /gen:{m.group('kind')} -->")
    return MARK.sub(one, text)


def stale(root: Path = ROOT) -> list[str]:
    """``file: gen:KIND`` for every region whose body differs from what it must be."""
    out = []
    for rel in DOCS:
        text = (root / rel).read_text()
        for m in MARK.finditer(text):
            inline = "\n" not in m.group("body")
            if m.group("body") != render(m.group("kind"), inline):
                out.append(f"{rel}: gen:{m.group('kind')}")
    return out


def regions(root: Path = ROOT) -> dict[str, list[str]]:
    """File -> the kinds of the regions it holds."""
    return {rel: [m.group("kind") for m in MARK.finditer((root / rel).read_text())]
            for rel in DOCS}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only list stale regions")
    args = parser.parse_args(argv)
    if args.check:
        bad = stale()
        for line in bad:
            print(f"stale: {line}")
        return 1 if bad else 0
    for rel in DOCS:
        path = ROOT / rel
        text = path.read_text()
        new = regenerate(text)
        if new != text:
            path.write_text(new)
            print(f"rewrote {rel}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
