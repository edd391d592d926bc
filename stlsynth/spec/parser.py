"""Spec text -> :class:`~stlsynth.spec.ast.SpecFile` (Lark LALR, positions on every node).

Syntax faults become one :class:`~stlsynth.errors.SpecSyntaxError` with located
diagnostics; Lark's own exceptions never reach the user.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from functools import lru_cache

from lark import Lark, Token, Transformer, v_args
from lark.exceptions import UnexpectedCharacters, UnexpectedInput, UnexpectedToken, VisitError

from stlsynth.errors import Diagnostic, SourcePos, SpecSyntaxError
from stlsynth.spec import ast
from stlsynth.spec.printer import format_expr, format_formula

_FORMULA_TYPES = (ast.BoolConst, ast.Compare, ast.InRegion, ast.Ref, ast.Not, ast.And, ast.Or,
                  ast.Implies, ast.Eventually, ast.Always, ast.Until)
_EXPR_TYPES = (ast.Num, ast.Name, ast.Neg, ast.BinOp, ast.Call)
_INT = re.compile(r"\d+")


@lru_cache(maxsize=1)
def _lark() -> Lark:
    return Lark.open_from_package("stlsynth.spec", "grammar.lark", parser="lalr",
                                  propagate_positions=True, maybe_placeholders=True,
                                  start=["start", "top"])


def _meta_pos(meta) -> SourcePos | None:
    if getattr(meta, "empty", True):
        return None
    end = meta.end_column if meta.end_line == meta.line else None
    return SourcePos(meta.line, meta.column, end)


def _tok_pos(tok: Token) -> SourcePos:
    end = tok.end_column if tok.end_line == tok.line else None
    return SourcePos(tok.line, tok.column, end)


@v_args(meta=True)
class _ToAst(Transformer):
    """Parse tree -> AST. Kind faults (a formula where arithmetic belongs, a fractional
    interval bound, ...) are collected in ``self.errors`` and parsing goes on."""

    def __init__(self) -> None:
        super().__init__()
        self.errors: list[Diagnostic] = []
        self._parenthesized: dict[int, object] = {}  # id -> node (kept alive)
        self._bad: dict[int, object] = {}  # placeholders standing for faulty nodes

    # ----------------------------------------------------------------- helpers
    def _err(self, pos: SourcePos | None, message: str) -> None:
        self.errors.append(Diagnostic(pos, message))

    def _placeholder(self, node):
        self._bad[id(node)] = node
        return node

    def _poisoned(self, node) -> bool:
        """Whether ``node`` contains a placeholder left by an earlier error (no cascades)."""
        if id(node) in self._bad:
            return True
        for f in dataclasses.fields(node):
            value = getattr(node, f.name)
            items = value if isinstance(value, tuple) else (value,)
            if any(dataclasses.is_dataclass(v) and self._poisoned(v) for v in items):
                return True
        return False

    def formula(self, node, where: str):
        """``node`` as a formula (a bare name is a reference to a named formula)."""
        if isinstance(node, ast.Name):
            return ast.Ref(node.id, pos=node.pos)
        if isinstance(node, _FORMULA_TYPES):
            return node
        if self._poisoned(node):
            return self._placeholder(ast.BoolConst(True, pos=node.pos))
        text = format_expr(node)
        self._err(node.pos, f'{where} must be a formula, but "{text}" is an arithmetic '
                            f'expression. Compare it with a number, e.g. "{text} >= 0".')
        return self._placeholder(ast.BoolConst(True, pos=node.pos))

    def expr(self, node, where: str):
        """``node`` as an arithmetic expression."""
        if isinstance(node, _EXPR_TYPES):
            return node
        if self._poisoned(node):
            return self._placeholder(ast.Num(0.0, pos=node.pos))
        text = format_formula(node)
        hint = ""
        if isinstance(node, ast.Compare) and ("region" in where or "reward" in where):
            big, small = ((node.left, node.right) if node.op in (">", ">=")
                          else (node.right, node.left))
            margin = (format_expr(big) if small == ast.Num(0.0)
                      else format_expr(ast.BinOp("-", big, small)))
            hint = (" A region or reward is a plain expression (a region's barrier is >= 0 "
                    f'inside): write e.g. "{margin}" instead of a comparison.')
        self._err(node.pos, f'{where} must be an arithmetic expression, but "{text}" is a '
                            f"formula.{hint}")
        return self._placeholder(ast.Num(0.0, pos=node.pos))

    def _int(self, tok: Token, what: str) -> int:
        if not _INT.fullmatch(str(tok)):
            named = " or a constant holding one" if what == "An interval bound" else ""
            self._err(_tok_pos(tok), f'{what} must be a whole number of steps (an integer '
                                     f'literal such as 10{named}), not "{tok}".')
            return 0
        return int(str(tok))

    # ----------------------------------------------------------------- declarations
    def start(self, meta, children):
        return ast.SpecFile(tuple(children))

    def dynamics(self, meta, children):
        (tok,) = children
        name = json.loads(str(tok)) if tok.type == "ESCAPED_STRING" else str(tok)
        return ast.DynamicsDecl(name, pos=_meta_pos(meta))

    def signals(self, meta, children):
        return ast.SignalsDecl(tuple(str(t) for t in children), pos=_meta_pos(meta))

    def horizon(self, meta, children):
        return ast.HorizonDecl(self._int(children[0], "The horizon"), pos=_meta_pos(meta))

    def substeps(self, meta, children):
        return ast.SubstepsDecl(self._int(children[0], "The substeps count"),
                                pos=_meta_pos(meta))

    def const(self, meta, children):
        name, value = children
        return ast.ConstDecl(str(name), self.expr(value, "A constant's value"),
                             pos=_meta_pos(meta))

    def box_range(self, meta, children):
        name, lo, hi = children
        return ast.Interval(str(name), self.expr(lo, "An interval bound"),
                            self.expr(hi, "An interval bound"), pos=_meta_pos(meta))

    def box_fixed(self, meta, children):
        name, value = children
        value = self.expr(value, "A fixed initial value")
        return ast.Interval(str(name), value, value, fixed=True, pos=_meta_pos(meta))

    def init_box(self, meta, children):
        return ast.InitBox(tuple(children), pos=_meta_pos(meta))

    def init_ball(self, meta, children):
        kind, *rest = children
        if str(kind) not in ("ball", "sphere"):
            self._err(_tok_pos(kind), f'"init {kind}(...)" is not an initial set: write '
                                      '"init ball(x, y) center [cx, cy] radius r" (uniform in '
                                      'the ball) or "init sphere(...)" (uniform on its surface).')
        names = tuple(str(t) for t in rest if isinstance(t, Token))
        values = [c for c in rest if not isinstance(c, Token)]
        center = tuple(self.expr(c, "A ball centre coordinate") for c in values[:-1])
        radius = self.expr(values[-1], "A ball radius")
        return ast.InitBall(names, center, radius, surface=str(kind) == "sphere",
                            pos=_meta_pos(meta))

    def param_range(self, meta, children):
        name, lo, hi = children
        item = ast.Interval(str(name), self.expr(lo, "A parameter bound"),
                            self.expr(hi, "A parameter bound"), pos=_meta_pos(meta))
        return ast.ParamDecl(item, pos=_meta_pos(meta))

    def param_fixed(self, meta, children):
        name, value = children
        value = self.expr(value, "A parameter value")
        item = ast.Interval(str(name), value, value, fixed=True, pos=_meta_pos(meta))
        return ast.ParamDecl(item, pos=_meta_pos(meta))

    def region(self, meta, children):
        name, inside, _kw, outside = children
        inside = self.expr(inside, "A region's inside barrier")
        if outside is not None:
            outside = self.expr(outside, "A region's outside barrier")
        return ast.RegionDecl(str(name), inside, outside, pos=_meta_pos(meta))

    def reward(self, meta, children):
        expr, _kw1, discount, _kw2, window = children
        expr = self.expr(expr, "The reward")
        if discount is not None:
            discount = self.expr(discount, "The discount")
        return ast.RewardDecl(expr, discount, window, pos=_meta_pos(meta))

    def weights(self, meta, children):
        return ast.WeightsDecl(str(children[0]), pos=_meta_pos(meta))

    def require(self, meta, children):
        what, value = children
        return ast.RequireDecl(str(what), self.expr(value, "A required value"),
                               pos=_meta_pos(meta))

    def formula_decl(self, meta, children):
        name, body = children
        return ast.FormulaDecl(str(name), self.formula(body, "A named formula"),
                               pos=_meta_pos(meta))

    def spec_decl(self, meta, children):
        return ast.SpecDecl(self.formula(children[0], "The spec"), pos=_meta_pos(meta))

    def window(self, meta, children):
        """``[a, b]``: each bound an int, or the name of a constant (a str) that the checker
        resolves to a whole number of steps."""
        return tuple(str(t) if t.type == "NAME" else self._int(t, "An interval bound")
                     for t in children)

    # ----------------------------------------------------------------- formulas
    def implies(self, meta, children):
        left, right = children
        return ast.Implies(self.formula(left, 'The left side of "->"'),
                           self.formula(right, 'The right side of "->"'), pos=_meta_pos(meta))

    def or_chain(self, meta, children):
        return ast.Or(tuple(self.formula(c, 'An operand of "|"') for c in children),
                      pos=_meta_pos(meta))

    def and_chain(self, meta, children):
        return ast.And(tuple(self.formula(c, 'An operand of "&"') for c in children),
                       pos=_meta_pos(meta))

    def until(self, meta, children):
        left, (a, b), right = children
        return ast.Until(a, b, self.formula(left, 'The left side of "U"'),
                         self.formula(right, 'The right side of "U"'), pos=_meta_pos(meta))

    def not_(self, meta, children):
        return ast.Not(self.formula(children[0], 'The operand of "!"'), pos=_meta_pos(meta))

    def eventually(self, meta, children):
        (a, b), arg = children
        return ast.Eventually(a, b, self.formula(arg, 'The operand of "F"'), pos=_meta_pos(meta))

    def always(self, meta, children):
        (a, b), arg = children
        return ast.Always(a, b, self.formula(arg, 'The operand of "G"'), pos=_meta_pos(meta))

    def compare(self, meta, children):
        left, op, right = children
        return ast.Compare(str(op), self.expr(left, "A comparison operand"),
                           self.expr(right, "A comparison operand"), pos=_meta_pos(meta))

    def true(self, meta, children):
        return ast.BoolConst(True, pos=_meta_pos(meta))

    def false(self, meta, children):
        return ast.BoolConst(False, pos=_meta_pos(meta))

    def in_region(self, meta, children):
        return ast.InRegion(str(children[0]), pos=_meta_pos(meta))

    def paren(self, meta, children):
        (node,) = children
        self._parenthesized[id(node)] = node
        return node

    # ----------------------------------------------------------------- arithmetic
    def _binop(self, op, meta, children):
        left, right = children
        return ast.BinOp(op, self.expr(left, f'An operand of "{op}"'),
                         self.expr(right, f'An operand of "{op}"'), pos=_meta_pos(meta))

    def add(self, meta, children):
        return self._binop("+", meta, children)

    def sub(self, meta, children):
        return self._binop("-", meta, children)

    def mul(self, meta, children):
        return self._binop("*", meta, children)

    def div(self, meta, children):
        return self._binop("/", meta, children)

    def pow(self, meta, children):
        return self._binop("^", meta, children)

    def neg(self, meta, children):
        arg = self.expr(children[0], 'The operand of unary "-"')
        if isinstance(arg, ast.Num) and id(arg) not in self._parenthesized:
            return ast.Num(-arg.value, pos=_meta_pos(meta))  # "-2" is the literal -2
        return ast.Neg(arg, pos=_meta_pos(meta))

    def number(self, meta, children):
        (tok,) = children
        value = float(str(tok))
        if not math.isfinite(value):
            self._err(_tok_pos(tok), f'The number "{tok}" is too large for a 64-bit float.')
            value = 0.0
        return ast.Num(value, pos=_tok_pos(tok))

    def name(self, meta, children):
        (tok,) = children
        return ast.Name(str(tok), pos=_tok_pos(tok))

    def call(self, meta, children):
        func, *args = children
        return ast.Call(str(func), tuple(self.expr(a, f'An argument of "{func}"') for a in args),
                        pos=_meta_pos(meta))


# --------------------------------------------------------------------------- syntax errors

@lru_cache(maxsize=1)
def decl_keywords() -> tuple[str, ...]:
    """The words that start a declaration, in grammar order (read from grammar.lark)."""
    lark = _lark()
    decls = {r.expansion[0].name for r in lark.rules if r.origin.name == "_decl"}
    words = {t.name: t.pattern.value for t in lark.terminals}
    firsts = [r.expansion[0].name for r in lark.rules if r.origin.name in decls]
    return tuple(dict.fromkeys(words[f] for f in firsts))


def _decl_terminals() -> set[str]:
    return {w.upper() for w in decl_keywords()}


_ARITH_OPS = {"PLUS", "MINUS", "STAR", "SLASH", "CIRCUMFLEX"}
_WORDS = {"NAME": "a name", "NUMBER": "a number", "DYN_TARGET": "a dynamics name",
          "ESCAPED_STRING": "a quoted string", "CMP": "a comparison (< <= > >=)",
          "$END": "the end of the file"}
_HINTS = {
    "and": 'Write "&" for and.', "or": 'Write "|" for or.', "not": 'Write "!" for not.',
    "implies": 'Write "->" for implies.', "==": "There is no equality; compare with < <= > >=.",
    "=": "There is no equality in formulas; compare with < <= > >=.",
    "≥": 'Write ">=".', "≤": 'Write "<=".', "∧": 'Write "&" for and.',
    "∨": 'Write "|" for or.', "¬": 'Write "!" for not.', "→": 'Write "->" for implies.',
    "⇒": 'Write "->" for implies.', "−": 'Write "-" (ASCII minus).',
}


def _terminal_word(name: str) -> str:
    if name in _WORDS:
        return _WORDS[name]
    for term in _lark().terminals:
        if term.name == name:
            return f'"{term.pattern.value}"' if term.pattern.type == "str" else name.lower()
    return name.lower()


def _expected_words(expected: set[str]) -> list[str]:
    names = set(expected)
    if _ARITH_OPS <= names:  # after a complete operand: LALR merges every continuation
        return ["an operator (+ - * / ^, < <= > >=, & | -> U), a closing bracket or "
                "a new declaration"]
    if names == {"NAME", "NUMBER"}:  # an interval bound
        return ["a whole number of steps or a constant's name"]
    if {"NAME", "NUMBER", "LPAR"} <= names:
        return ["an operand (a name, a number, \"(\", \"-\", \"!\", F, G, in(...), true "
                "or false)"]
    words = []
    decl = _decl_terminals() <= names
    names -= _decl_terminals()
    end = "$END" in names
    names.discard("$END")
    words.extend(sorted(_terminal_word(n) for n in names))
    if decl:
        words.append(f"a new declaration ({', '.join(decl_keywords())})")
    if end:
        words.append(_WORDS["$END"])
    return words


def _end_pos(text: str) -> SourcePos:
    """Just after the last character of the last line that holds code (not a comment)."""
    lines = text.splitlines()
    for i in range(len(lines) - 1, -1, -1):
        code = lines[i].split("#", 1)[0].rstrip()
        if code:
            return SourcePos(i + 1, len(code) + 1)
    return SourcePos(1, 1)


def _syntax_message(exc: UnexpectedInput, text: str) -> tuple[SourcePos, str]:
    if isinstance(exc, UnexpectedToken):
        tok = exc.token
        if tok.type == "$END":
            found, value = "end of file", ""
        else:
            value = str(tok)
            if tok.type == "DYN_TARGET" and "DYN_TARGET" not in exc.expected:
                # the catch-all dynamics-name token swallowed "-1,10]": show the first word
                value = re.match(r"-?[\w.]+|\S", value).group()
            found = f'"{value}"'
            if re.fullmatch(r"[A-Za-z_]\w*", value) and tok.type != "NAME":
                found = f'keyword "{value}"'
        words = _expected_words(set(exc.expected))
        pos = (SourcePos(tok.line, tok.column, tok.column + len(value))
               if tok.line is not None and tok.type != "$END" else None)
    elif isinstance(exc, UnexpectedCharacters):
        value = exc.char
        found = f"character {exc.char!r}"
        words = _expected_words(set(exc.allowed or ()))
        pos = SourcePos(exc.line, exc.column, exc.column + 1)
    else:  # UnexpectedEOF and other input faults
        value, found, words, pos = "", "end of file", _expected_words(
            set(getattr(exc, "expected", ()) or ())), None
    if pos is None:
        pos = _end_pos(text)
    if not words:
        expected = ""
    elif len(words) == 1:
        expected = f"; expected {words[0]}"
    else:
        expected = f"; expected {', '.join(words[:-1])} or {words[-1]}"
    message = f"syntax error: unexpected {found}{expected}."
    hint = _HINTS.get(value)
    start = getattr(getattr(exc, "token", None), "start_pos", None)
    if value in ("&", "|") and isinstance(start, int) and start > 0 and text[start - 1] == value:
        hint = f'Write a single "{value}".'
    if (hint is None and set(getattr(exc, "expected", ())) == {"NUMBER"}
            and re.fullmatch(r"[A-Za-z_]\w*", value)):
        hint = ("Write the number itself: a constant cannot stand here (interval bounds "
                "may name constants; the horizon may not).")
    if hint is None and value.startswith("-") and "NUMBER" in getattr(exc, "expected", ()):
        hint = "Step counts (horizon, interval bounds) are whole numbers, never negative."
    if hint is None and value and not value.isascii():
        hint = "Names and operators are ASCII: letters, digits and _ (e.g. alpha, not α)."
    if hint is None and found.startswith("keyword") and "NAME" in getattr(exc, "expected", ()):
        hint = f'"{value}" is a keyword here and cannot be used as a name.'
    return pos, f"{message} {hint}" if hint else message


#: What the nesting error says; the checker refuses anything deeper than MAX_DEPTH levels.
TOO_DEEP = ("nests too deeply: stlsynth follows formulas and expressions at most {depth} "
            "levels deep (each operator and function call is a level; parentheses are not). "
            "Simplify it.")
#: What the parser says when a line nests too deeply to be read at all (parentheses count).
TOO_DEEP_TO_READ = ("nests too deeply to be read: stlsynth reads a few hundred levels of "
                    "nesting at most (parentheses, operators and function calls each count "
                    "here). Simplify it.")
MAX_DEPTH = 200


def _longest_line_pos(text: str) -> SourcePos:
    """Where the longest line starts (the likely home of a runaway nesting)."""
    lines = text.splitlines() or [""]
    i = max(range(len(lines)), key=lambda k: len(lines[k]))
    return SourcePos(i + 1, 1, len(lines[i]) + 1)


def _too_deep(text: str, filename: str | None) -> SpecSyntaxError:
    return SpecSyntaxError([Diagnostic(_longest_line_pos(text),
                                       "This line " + TOO_DEEP_TO_READ)],
                           text, filename)


#: At most this many grammar faults are reported for one file.
MAX_SYNTAX_ERRORS = 20


def _fault_offset(exc: UnexpectedInput) -> int | None:
    """Where in the text a grammar fault was found (None: at the end of the text)."""
    if isinstance(exc, UnexpectedToken):
        return None if exc.token.type == "$END" else exc.token.start_pos
    if isinstance(exc, UnexpectedCharacters):
        return exc.pos_in_stream
    return None


def _grammar_faults(text: str, exc: UnexpectedInput, start: str) -> list[Diagnostic]:
    """The first grammar fault and, for a whole spec file, those after it: parsing resumes
    at the next line that starts with a declaration keyword at or after each fault, with
    the text before it blanked (so positions stay), until the rest parses. At most one
    fault per declaration; nothing in a skipped stretch is reported twice."""
    if start != "start":
        return [Diagnostic(*_syntax_message(exc, text))]
    starts = re.compile(r"^[ \t]*(" + "|".join(decl_keywords()) + r")\b", re.MULTILINE)
    diags: list[Diagnostic] = []
    resumed, seen = -1, text
    while True:
        offset = _fault_offset(exc)
        swallowed = _swallowed_keyword(exc, seen, starts)
        if swallowed is not None:  # an unfinished declaration read the next line's keyword
            diags.append(swallowed[1])
            offset = swallowed[0]
        else:
            diags.append(Diagnostic(*_syntax_message(exc, seen)))
        if len(diags) >= MAX_SYNTAX_ERRORS or offset is None:
            break
        at = next((m.start(1) for m in starts.finditer(text, offset)
                   if m.start(1) > resumed), None)
        if at is None:
            break
        resumed = at
        seen = re.sub(r"[^\n]+", lambda m: " " * len(m.group()), text[:at]) + text[at:]
        try:
            _lark().parse(seen, start=start)
            break
        except UnexpectedInput as again:
            exc = again
        except RecursionError:
            break
    return diags


def _swallowed_keyword(exc: UnexpectedInput, text: str, starts: re.Pattern
                       ) -> tuple[int, Diagnostic] | None:
    """``(where, diagnostic)`` when the fault comes right after a declaration keyword that
    starts a line but was read as a name (``region A = 1 -`` then ``spec ...``: the
    unfinished region took "spec" for a name), pointing at that keyword; else None."""
    last = (getattr(exc, "token_history", None) or [None])[-1]
    if (last is None or last.type != "NAME" or last.start_pos is None
            or (m := starts.match(text, text.rfind("\n", 0, last.start_pos) + 1)) is None
            or m.start(1) != last.start_pos):
        return None
    word, line, column = str(last), last.line, last.column
    return last.start_pos, Diagnostic(
        SourcePos(line, column, column + len(word)),
        f'syntax error: the declaration above line {line} is unfinished, so "{word}" here was '
        "read as a name inside it. Complete the declaration above (or join the lines if this "
        "one continues it).")


def _parse(text: str, filename: str | None, start: str, finish=None):
    try:
        tree = _lark().parse(text, start=start)
    except UnexpectedInput as exc:
        raise SpecSyntaxError(_grammar_faults(text, exc, start), text, filename) from None
    except RecursionError:
        raise _too_deep(text, filename) from None
    builder = _ToAst()
    try:
        result = builder.transform(tree)
    except VisitError as exc:  # an internal fault inside a transformer method
        if isinstance(exc.orig_exc, RecursionError):
            raise _too_deep(text, filename) from None
        raise exc.orig_exc from None
    except RecursionError:
        raise _too_deep(text, filename) from None
    if finish is not None:
        result = finish(builder, result)
    if builder.errors:
        errors = sorted(builder.errors, key=lambda d: (d.pos.line, d.pos.column) if d.pos
                        else (0, 0))
        raise SpecSyntaxError(errors, text, filename)
    return result


def parse_spec(text: str, filename: str | None = None) -> ast.SpecFile:
    """Parse spec source text into a :class:`~stlsynth.spec.ast.SpecFile`.

    Raises:
        SpecSyntaxError: the text does not follow the grammar: every grammar fault (at
            most one per declaration), or, when there is none, every kind fault (a formula
            where arithmetic belongs, a fractional step count, ...).
    """
    return _parse(text, filename, "start")


def parse_formula(text: str, filename: str | None = None) -> ast.Formula:
    """Parse a lone formula (as written after ``spec``); a bare name is a reference."""
    return _parse(text, filename, "top", lambda b, node: b.formula(node, "The text"))


def parse_expr(text: str, filename: str | None = None) -> ast.Expr:
    """Parse a lone arithmetic expression (as written after ``const c =``)."""
    return _parse(text, filename, "top", lambda b, node: b.expr(node, "The text"))
