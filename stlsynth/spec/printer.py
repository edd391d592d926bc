"""AST -> canonical spec text, with the fewest parentheses the precedence allows.

``parse_spec(format_spec(f)) == f`` and ``parse_formula(format_formula(phi)) == phi`` hold
for every AST (positions aside): nesting the parser would flatten or re-associate is kept in
parentheses, and numbers print with ``repr`` so they read back exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping

from stlsynth.spec import ast

# Binding levels, lowest first (the ladder of grammar.lark).
IMPLIES, OR, AND, UNTIL, PREFIX, COMPARE, SUM, PRODUCT, UNARY, POWER, ATOM = range(1, 12)

_BINOP_LEVEL = {"+": SUM, "-": SUM, "*": PRODUCT, "/": PRODUCT, "^": POWER}
_BARE_TARGET = re.compile(r'[^\s"#]+')


def format_number(value: float) -> str:
    """A literal that parses back to exactly ``value`` (integral values without ``.0``)."""
    if math.isnan(value):
        raise ValueError("NaN has no spec literal")
    if math.isinf(value):
        return "1e999" if value > 0 else "-1e999"
    if value.is_integer() and abs(value) < 1e16:
        text = str(int(value))
        return "-0" if text == "0" and math.copysign(1.0, value) < 0 else text
    return repr(float(value))


def _wrap(text_level: tuple[str, int], need: int) -> str:
    text, level = text_level
    return f"({text})" if level < need else text


def _window(a: int, b: int) -> str:
    return f"[{a}, {b}]"


def _fmt(node) -> tuple[str, int]:
    """Text of ``node`` and the binding level of its outermost operator."""
    match node:
        case ast.Num(value=v):
            text = format_number(v)
            return text, (UNARY if text.startswith("-") else ATOM)
        case ast.Name(id=name):
            return name, ATOM
        case ast.Neg(arg=arg):
            if isinstance(arg, ast.Num):  # "-2" would read back as the literal Num(-2)
                return f"-({_fmt(arg)[0]})", UNARY
            return "-" + _wrap(_fmt(arg), UNARY), UNARY
        case ast.BinOp(op="^", left=left, right=right):
            return f"{_wrap(_fmt(left), ATOM)}^{_wrap(_fmt(right), UNARY)}", POWER
        case ast.BinOp(op=op, left=left, right=right):
            level = _BINOP_LEVEL[op]
            return f"{_wrap(_fmt(left), level)} {op} {_wrap(_fmt(right), level + 1)}", level
        case ast.Call(func=func, args=args):
            return f"{func}({', '.join(_fmt(a)[0] for a in args)})", ATOM
        case ast.BoolConst(value=v):
            return ("true" if v else "false"), ATOM
        case ast.Compare(op=op, left=left, right=right):
            return f"{_wrap(_fmt(left), SUM)} {op} {_wrap(_fmt(right), SUM)}", COMPARE
        case ast.InRegion(region=region):
            return f"in({region})", ATOM
        case ast.Ref(name=name):
            return name, ATOM
        case ast.Not(arg=ast.Compare() as arg):  # "!a + b < c" would read as "(!a) + b"
            return f"!({_fmt(arg)[0]})", PREFIX
        case ast.Not(arg=arg):
            return "!" + _wrap(_fmt(arg), PREFIX), PREFIX
        case ast.Eventually(a=a, b=b, arg=arg):
            return f"F{_window(a, b)} {_wrap(_fmt(arg), PREFIX)}", PREFIX
        case ast.Always(a=a, b=b, arg=arg):
            return f"G{_window(a, b)} {_wrap(_fmt(arg), PREFIX)}", PREFIX
        case ast.Until(a=a, b=b, left=left, right=right):
            return (f"{_wrap(_fmt(left), PREFIX)} U{_window(a, b)} {_wrap(_fmt(right), UNTIL)}",
                    UNTIL)
        case ast.And(args=args):
            return " & ".join(_wrap(_fmt(a), UNTIL) for a in args), AND
        case ast.Or(args=args):
            return " | ".join(_wrap(_fmt(a), AND) for a in args), OR
        case ast.Implies(left=left, right=right):
            return f"{_wrap(_fmt(left), OR)} -> {_wrap(_fmt(right), IMPLIES)}", IMPLIES
    raise TypeError(f"not a spec expression or formula: {node!r}")


def format_expr(expr: ast.Expr) -> str:
    """Canonical text of an arithmetic expression."""
    return _fmt(expr)[0]


def format_formula(formula: ast.Formula, names: Mapping[str, ast.Formula] | None = None
                   ) -> str:
    """Canonical text of a formula, e.g. ``(F[1, 10] in(E1) | F[1, 10] in(E2)) & ...``.

    ``names``: named formulas (``Spec.formulas``, name -> inlined body); a sub-formula that
    is one of those bodies (the same object, as the checker inlines them) prints as its
    name, so each named formula is written once (``formula`` itself is written out).
    """
    if names:
        by_id: dict[int, str] = {}
        for name, body in names.items():
            by_id.setdefault(id(body), name)
        formula = _with_names(formula, by_id, True)
    return _fmt(formula)[0]


def _with_names(node: ast.Formula, by_id: Mapping[int, str], top: bool = False) -> ast.Formula:
    """``node`` with every named body below it (by identity) replaced by its reference."""
    if not top and id(node) in by_id:
        return ast.Ref(by_id[id(node)], pos=getattr(node, "pos", None))
    match node:
        case ast.Not(arg=arg) | ast.Eventually(arg=arg) | ast.Always(arg=arg):
            return dataclasses.replace(node, arg=_with_names(arg, by_id))
        case ast.And(args=args) | ast.Or(args=args):
            return dataclasses.replace(node, args=tuple(_with_names(a, by_id) for a in args))
        case ast.Implies(left=left, right=right) | ast.Until(left=left, right=right):
            return dataclasses.replace(node, left=_with_names(left, by_id),
                                       right=_with_names(right, by_id))
    return node


def _interval(item: ast.Interval) -> str:
    if item.fixed:
        return f"{item.name} = {format_expr(item.lo)}"
    return f"{item.name} in [{format_expr(item.lo)}, {format_expr(item.hi)}]"


def format_decl(decl: ast.Decl) -> str:
    """One declaration as one line of canonical text."""
    match decl:
        case ast.DynamicsDecl(name=name):
            bare = _BARE_TARGET.fullmatch(name) is not None
            return f"dynamics {name if bare else json.dumps(name)}"
        case ast.SignalsDecl(names=names):
            return "signals " + ", ".join(names)
        case ast.HorizonDecl(steps=steps):
            return f"horizon {steps}"
        case ast.SubstepsDecl(count=count):
            return f"substeps {count}"
        case ast.ConstDecl(name=name, value=value):
            return f"const {name} = {format_expr(value)}"
        case ast.InitBox(intervals=items):
            return "init " + ", ".join(_interval(i) for i in items)
        case ast.InitBall(names=names, center=center, radius=radius, surface=surface):
            kind = "sphere" if surface else "ball"
            return (f"init {kind}({', '.join(names)}) center "
                    f"[{', '.join(format_expr(c) for c in center)}] radius {format_expr(radius)}")
        case ast.ParamDecl(interval=item):
            return "param " + _interval(item)
        case ast.RegionDecl(name=name, inside=inside, outside=outside):
            text = f"region {name} = {format_expr(inside)}"
            return text if outside is None else f"{text} outside {format_expr(outside)}"
        case ast.RewardDecl(expr=expr, discount=discount, window=window):
            text = f"reward {format_expr(expr)}"
            if discount is not None:
                text += f" discount {format_expr(discount)}"
            if window is not None:
                text += f" over {_window(*window)}"
            return text
        case ast.WeightsDecl(form=form):
            return f"weights {form}"
        case ast.RequireDecl(what=what, value=value):
            return f"require {what} {format_expr(value)}"
        case ast.FormulaDecl(name=name, formula=formula):
            return f"formula {name} = {format_formula(formula)}"
        case ast.SpecDecl(formula=formula):
            return f"spec {format_formula(formula)}"
    raise TypeError(f"not a spec declaration: {decl!r}")


def format_spec(specfile: ast.SpecFile) -> str:
    """A whole spec file as canonical text, one declaration per line."""
    return "".join(format_decl(d) + "\n" for d in specfile.decls)
