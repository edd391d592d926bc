"""Errors a person can act on.

Every fault caused by user input is an :class:`StlsynthError`. The CLI prints it as one
paragraph (with ``file:line:col``, the source line and a caret for spec faults) and exits
with status 2. Library code never prints.
"""

from __future__ import annotations

import difflib
import unicodedata
from collections.abc import Collection, Iterable
from dataclasses import dataclass

#: How far a tab in a quoted source line advances (the caret below it is aligned to this).
TAB_WIDTH = 4


def printable(text: str, keep: str = "\n") -> str:
    """``text`` safe to print on a terminal: control and format characters (escape codes,
    bidirectional overrides, ...) other than those in ``keep`` are shown as ``\\x1b``,
    ``\\u202e``, so a file name or spec text can never drive the terminal."""
    if text.isprintable():
        return text
    out = []
    for ch in text:
        if ch in keep or ch == " " or unicodedata.category(ch) not in ("Cc", "Cf", "Zl", "Zp"):
            out.append(ch)
        else:
            code = ord(ch)
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}")
    return "".join(out)


def _display_line(text: str, column: int) -> tuple[str, int]:
    """A source line as quoted under an error (tabs expanded, control characters escaped)
    and the display column (0-based) of its 1-based ``column``."""
    shown, where = [], 0
    for i, ch in enumerate(text):
        if i == column - 1:
            where = len("".join(shown))
        if ch == "\t":
            width = TAB_WIDTH - len("".join(shown)) % TAB_WIDTH
            shown.append(" " * width)
        else:
            shown.append(printable(ch, keep=""))
    if column - 1 >= len(text):
        where = len("".join(shown)) + (column - 1 - len(text))
    return "".join(shown), where


@dataclass(frozen=True, slots=True)
class SourcePos:
    """A position in a spec source: 1-based line and column, plus the span end column."""

    line: int
    column: int
    end_column: int | None = None

    def __str__(self) -> str:
        return f"{self.line}:{self.column}"


_ARG = "\x00"  # brackets an argument named by arg() inside a message


def arg(name: str, value: object = None) -> str:
    """A keyword argument named in an error message: the library shows ``name`` (or
    ``name=value``), the CLI its flag ``--name`` (or ``--name value``), ``_`` as ``-``.

        raise UsageError(f"{arg('n')} must be at least 1; use {arg('n', 100)}.")
    """
    text = name if value is None else f"{name}={value}"
    return f"{_ARG}{text}{_ARG}"


def _as_library(raw: str) -> str:
    return raw.replace(_ARG, "")


def _as_cli(raw: str, own: Collection[str] | None = None) -> str:
    """The message with each :func:`arg` as a flag; with ``own`` (the command's own option
    names), any other name is spelled as the generic ``--option name=value``."""
    parts = raw.split(_ARG)
    for i in range(1, len(parts), 2):  # the bracketed ones
        name, eq, value = parts[i].partition("=")
        if own is not None and name not in own:
            parts[i] = f"--option {name}=" + (value if eq else "...")
        else:
            parts[i] = "--" + name.replace("_", "-") + (f" {value}" if eq else "")
    return "".join(parts)


class StlsynthError(Exception):
    """Base class of every user-facing error (exit status 2 on the CLI)."""

    exit_code = 2

    def __init__(self, message: str):
        self._raw = message
        message = _as_library(message)
        super().__init__(message)
        self.message = message

    def render(self, source: str | None = None, filename: str | None = None) -> str:
        """The error as text for a person (no traceback); arguments as keywords."""
        return self.message

    def render_cli(self, own: Collection[str] | None = None) -> str:
        """The error as the CLI prints it: :meth:`render` with the keyword arguments named by
        :func:`arg` spelled as the CLI's ``--flags`` (``own``: the command's own options;
        others as ``--option name=value``, for commands that pass options through)."""
        raw = getattr(self, "_raw", self.message)
        return _as_cli(raw, own) if _ARG in raw else self.render()


@dataclass(frozen=True, slots=True)
class Diagnostic:
    """One located problem in a spec: where, what, and (optionally) how to fix it."""

    pos: SourcePos | None
    message: str

    def render(self, source: str | None, filename: str | None) -> str:
        where = filename or "<spec>"
        if self.pos is None:
            return f"{where}: {self.message}"
        head = f"{where}:{self.pos.line}:{self.pos.column}: {self.message}"
        lines = (source or "").splitlines()
        if 1 <= self.pos.line <= len(lines):
            raw = lines[self.pos.line - 1]
            text, start = _display_line(raw, self.pos.column)
            width = 1
            if self.pos.end_column is not None and self.pos.end_column > self.pos.column:
                width = max(_display_line(raw, self.pos.end_column)[1] - start, 1)
            caret = " " * start + "^" * width
            return f"{head}\n    {text}\n    {caret}"
        return head


class SpecError(StlsynthError):
    """One or more located problems in a spec file (syntax or meaning), reported together."""

    def __init__(self, diagnostics: Iterable[Diagnostic], source: str | None = None,
                 filename: str | None = None):
        self.diagnostics = tuple(diagnostics)
        self.source = source
        self.filename = filename
        super().__init__(self.render())

    def render(self, source: str | None = None, filename: str | None = None) -> str:
        src = source if source is not None else self.source
        name = filename if filename is not None else self.filename
        return "\n".join(d.render(src, name) for d in self.diagnostics)


class SpecSyntaxError(SpecError):
    """The spec text does not follow the grammar."""


class UsageError(StlsynthError):
    """A bad option, file or value given to a command or library function."""


class ModelFileError(StlsynthError):
    """A model file that is missing, truncated, foreign or unsafe to load."""


class UntrustedCodeError(ModelFileError):
    """A model file whose spec names a dynamics module or file, which was not imported."""

    def __init__(self, path: object, name: str):
        self.path, self.name = path, name
        super().__init__(self._text("name the plugin (dynamics=...)",
                                    "allow the model's own (trust_plugins=True)"))

    def _text(self, name_it: str, trust_it: str) -> str:
        return (f'Model file "{self.path}": its spec names dynamics "{self.name}", which is '
                "Python code outside stlsynth and its installed plugins. Loading a model runs "
                "no such code unless you ask for it, so nothing was imported. If you trust "
                f"that code, {name_it} or {trust_it}.")

    def render_cli(self, own: Collection[str] | None = None) -> str:
        return self._text(f"name the plugin (--dynamics {self.name})",
                          "allow the model's own (--trust-plugins)")


class TrainingError(StlsynthError):
    """Training cannot go on (NaN/inf); the last good model was kept."""


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """A ' Did you mean "x"?' suffix (difflib), or '' when nothing is close."""
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.6)
    return f' Did you mean "{close[0]}"?' if close else ""
