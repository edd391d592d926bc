"""Docs a user can run (issue 31 item 8): every ``stlsynth ...``, ``python -m stlsynth ...``
and ``python benchmarks/X.py ...`` command in the README's and docs' code (fenced blocks and
inline code) names a command, script and flags that exist, and no command carries a path
that exists only on the machine it was written on."""

from __future__ import annotations

import re
import shlex
from functools import cache
from pathlib import Path

import pytest
import typer

from stlsynth.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL = {"", "bash", "sh", "shell", "console", "text"}
MACHINE_PATH = re.compile(r"(?<![\w.~$])/(?:work|home|Users|root|mnt|scratch|data)/")
_FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)
_INLINE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")


def _snippets(path: Path) -> list[tuple[int, str]]:
    """``(line, command text)`` of the shell code in a markdown file: fenced blocks'
    lines (continuations joined) and inline code that starts like a command."""
    text = path.read_text()
    out: list[tuple[int, str]] = []
    for m in _FENCE.finditer(text):
        if m.group(1).lower() not in SHELL:
            continue
        first = text.count("\n", 0, m.start(2)) + 1
        joined, start = "", None
        for i, line in enumerate(m.group(2).splitlines()):
            start = first + i if start is None else start
            if line.rstrip().endswith("\\"):
                joined += line.rstrip()[:-1] + " "
                continue
            out.append((start, joined + line))
            joined, start = "", None
    fenced = [(m.start(), m.end()) for m in _FENCE.finditer(text)]
    for m in _INLINE.finditer(text):
        if any(a <= m.start() < b for a, b in fenced):
            continue
        code = m.group(1).strip()
        if re.match(r"(\$ )?(PYTHONPATH=\S+ )?(stlsynth |python3? (-m stlsynth|benchmarks/))",
                    code):
            out.append((text.count("\n", 0, m.start()) + 1, code))
    return out


def _commands(snippet: str) -> list[list[str]]:
    """The commands of one line (split at ``&&``, ``|``, ``;``), each as its words with
    the prompt, environment assignments and a trailing comment removed."""
    snippet = re.sub(r"^\s*\$\s+", "", snippet)
    snippet = re.split(r"\s#\s|\s#$", snippet)[0]
    result = []
    for part in re.split(r"&&|\|\||(?<![|])\|(?![|])|;", snippet):
        try:
            words = shlex.split(part)
        except ValueError:
            words = part.split()
        while words and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=\S*", words[0]):
            words = words[1:]
        if words:
            result.append(words)
    return result


@cache
def _cli():
    return typer.main.get_command(app)


def _cli_flags(words: list[str]) -> tuple[str | None, set[str], set[str]]:
    """(subcommand, flags given, flags it has) of a ``stlsynth`` command's words."""
    group = _cli()
    root = {o for p in group.params for o in (*p.opts, *p.secondary_opts)} | {"--help"}
    rest = [w.strip("[]()") for w in words]
    sub = next((w for w in rest if w and not w.startswith("-")), None)
    given = {w.split("=")[0] for w in rest if w.startswith("--") and len(w) > 2}
    if sub is not None and (sub.isupper() or not sub.strip(".")):
        sub = None  # a placeholder: "stlsynth COMMAND --help", "stlsynth ..."
    if sub is None or sub not in group.commands:
        return sub, given, root
    cmd = group.commands[sub]
    have = {o for p in cmd.params for o in (*getattr(p, "opts", ()),
                                            *getattr(p, "secondary_opts", ()))}
    return sub, given, have | root


_FLAG = re.compile(r"""["'](--[A-Za-z0-9][\w-]*)["']""")
_IMPORT = re.compile(r"^\s*(?:from|import)\s+(?:benchmarks\.)?(\w+)", re.M)


@cache
def _script_flags(script: str) -> set[str] | None:
    """The flags a benchmarks script declares, in its source or in a sibling module it
    imports (paper_setup's parser serves reproduce_paper.py)."""
    path = ROOT / script
    if not path.is_file():
        return None
    text = path.read_text()
    flags = set(_FLAG.findall(text)) | {"--help"}
    for name in _IMPORT.findall(text):
        sibling = path.parent / f"{name}.py"
        if sibling.is_file() and sibling != path:
            flags |= set(_FLAG.findall(sibling.read_text()))
    return flags


def _all_commands(docs=None):
    for doc in DOCS if docs is None else docs:
        for line, snippet in _snippets(doc):
            for words in _commands(snippet):
                yield doc, line, snippet, words


def test_the_docs_have_commands_to_check():
    kinds = {"cli": 0, "script": 0}
    for _, _, _, words in _all_commands():
        if words[0] == "stlsynth" or words[:3] in (["python", "-m", "stlsynth"],
                                                   ["python3", "-m", "stlsynth"]):
            kinds["cli"] += 1
        elif words[0] in ("python", "python3") and len(words) > 1 and \
                words[1].startswith("benchmarks/"):
            kinds["script"] += 1
    assert kinds["cli"] >= 20 and kinds["script"] >= 5, kinds


def _faults(docs=None) -> list[str]:
    faults = []
    for doc, line, snippet, words in _all_commands(docs):
        name = doc.relative_to(ROOT) if doc.is_relative_to(ROOT) else doc.name
        where = f"{name}:{line}: {snippet.strip()}"
        if any(MACHINE_PATH.search(w) for w in words):
            faults.append(f"{where}\n    a path that exists only on the writer's machine")
        if words[0] == "stlsynth":
            cli = words[1:]
        elif words[:3] in (["python", "-m", "stlsynth"], ["python3", "-m", "stlsynth"]):
            cli = words[3:]
        else:
            cli = None
        if cli is not None:
            sub, given, have = _cli_flags(cli)
            if sub is not None and sub not in _cli().commands:
                faults.append(f"{where}\n    no command {sub!r}")
            elif bad := sorted(given - have):
                faults.append(f"{where}\n    {sub or 'stlsynth'} has no {', '.join(bad)}")
            continue
        if words[0] in ("python", "python3") and len(words) > 1 and \
                words[1].startswith("benchmarks/") and words[1].endswith(".py"):
            have = _script_flags(words[1])
            given = {w.strip("[]()").split("=")[0] for w in words[2:]
                     if w.strip("[]()").startswith("--") and len(w.strip("[]()")) > 2}
            if have is None:
                faults.append(f"{where}\n    no script {words[1]}")
            elif bad := sorted(given - have):
                faults.append(f"{where}\n    {words[1]} has no {', '.join(bad)}")
    return faults


def test_every_documented_command_and_flag_exists():
    faults = _faults()
    assert not faults, "\n".join(faults)


@pytest.mark.parametrize("snippet, want", [
    ("$ PYTHONPATH=$PWD stlsynth risk m.pt --n 1e6  # the risk", [["stlsynth", "risk",
                                                                   "m.pt", "--n", "1e6"]]),
    ("stlsynth check a.stl && stlsynth train a.stl --rho 0.3 | tee log",
     [["stlsynth", "check", "a.stl"], ["stlsynth", "train", "a.stl", "--rho", "0.3"],
      ["tee", "log"]]),
])
def test_commands_are_split_as_a_shell_would(snippet, want):
    assert _commands(snippet) == want


def test_a_wrong_flag_and_a_machine_path_are_caught(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("```bash\nstlsynth risk m.pt --nope 3\n"
                   "python benchmarks/suite.py --launcher /work/bin/heavy\n```\n"
                   "and inline `stlsynth simulate m.pt --plot p.png --json`.\n")
    found = [(line, words[:2]) for _, line, _, words in _all_commands([doc])]
    assert found == [(2, ["stlsynth", "risk"]), (3, ["python", "benchmarks/suite.py"]),
                     (5, ["stlsynth", "simulate"])]
    text = "\n".join(_faults([doc]))
    assert "risk has no --nope" in text and "only on the writer's machine" in text
    assert "simulate" not in text


def test_the_readme_says_what_reproduces_where_and_shows_several_bodies():
    text = (ROOT / "README.md").read_text()
    para = text[text.index("**What reproduces where.**"):].split("\n\n")[0]
    assert "same host" in para and "torch build" in para and "statistically" in para
    first = "\n".join(text.splitlines()[:45])  # the first screen
    (image,) = re.findall(r"!\[[^\]]*\]\(([^)]+\.(?:png|gif))\)", first)
    assert (ROOT / image).is_file()
    spec = re.search(r"\((specs/[\w.]+\.stl)\)", first).group(1)
    from stlsynth.spec import load_spec

    dyn = load_spec(ROOT / spec)
    from stlsynth.dynamics.registry import lookup

    assert len(lookup(dyn.dynamics, (ROOT / spec).parent).plot_groups()) >= 2
