"""The spec front end: parse, check and print spec files.

    >>> spec = load_spec("specs/unicycle.stl")      # text -> AST -> checked Spec
    >>> format_formula(spec.formula)
    '(F[1, 10] in(E1) | F[1, 10] in(E2)) & G[1, 20] !in(E3)'

Nothing here imports torch.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

from stlsynth.errors import UsageError
from stlsynth.spec.check import check_spec, needed_steps
from stlsynth.spec.model import Spec
from stlsynth.spec.parser import parse_expr, parse_formula, parse_spec
from stlsynth.spec.printer import format_expr, format_formula, format_spec

__all__ = ["check_spec", "format_expr", "format_formula", "format_spec", "load_spec",
           "needed_steps", "parse_expr", "parse_formula", "parse_spec", "read_spec_text",
           "spec_from_text"]


def read_spec_text(path: str | Path) -> str:
    """The text of a spec file; :class:`UsageError` if it cannot be read as UTF-8."""
    from stlsynth.checks import MAX_SPEC_BYTES, check_input_file

    p = Path(path)
    if p.is_dir():
        raise UsageError(f'"{p}" is a folder, not a spec file. Give a .stl file.')
    check_input_file(p, "Spec file", MAX_SPEC_BYTES, expansion=0)
    try:
        return p.read_text(encoding="utf-8-sig")  # a BOM (Windows editors) is not code
    except FileNotFoundError:
        raise UsageError(f'Spec file "{p}" not found. Check the path.') from None
    except UnicodeDecodeError:
        raise UsageError(f'Spec file "{p}" is not UTF-8 text. Give a .stl text file.') from None
    except OSError as exc:
        raise UsageError(f'Cannot read spec file "{p}": {exc.strerror or exc}.') from None


def spec_from_text(text: str, filename: str | None = None,
                   base_dir: str | Path | None = None, *, allow_code: bool = True,
                   dynamics: str | None = None) -> Spec:
    """Parse and check spec source text (e.g. the text stored in a model file);
    ``allow_code`` and ``dynamics`` as in :func:`check_spec`."""
    return check_spec(parse_spec(text, filename), text, filename, base_dir,
                      allow_code=allow_code, dynamics=dynamics)


def load_spec(path: str | Path) -> Spec:
    """Read, parse and check a spec file; relative plugin paths resolve from its folder.

    Raises:
        UsageError: the file cannot be read.
        SpecError: syntax or meaning faults, all of them, located.
    """
    if not isinstance(path, str | PathLike):
        raise UsageError(f"load_spec needs the path of a spec file (str or pathlib.Path); got "
                         f"{type(path).__name__}.")
    p = Path(path)
    return spec_from_text(read_spec_text(p), str(path), p.parent)
