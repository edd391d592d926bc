"""SpecFile -> checked :class:`~stlsynth.spec.model.Spec`, reporting every fault at once.

Rules (see docs/spec-language.md): names are declared before they are used (constants,
regions and named formulas; state names come from the dynamics plugin or ``signals``);
intervals are non-empty and fit the horizon; initial sets cover every state exactly once;
parameters belong to the plugin. Each fault becomes a located
:class:`~stlsynth.errors.Diagnostic`; all of them are raised together as one
:class:`~stlsynth.errors.SpecError`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

from stlsynth.errors import Diagnostic, SourcePos, SpecError, UsageError, did_you_mean
from stlsynth.spec import ast
from stlsynth.spec.model import (
    DEFAULT_WEIGHTS,
    BallSet,
    BoxSet,
    ParamRange,
    Region,
    Reward,
    Spec,
    weight_form_error,
)
from stlsynth.spec.parser import MAX_DEPTH, TOO_DEEP

#: Words the formula syntax owns; a state, constant, region or formula may not take them.
RESERVED = frozenset({"F", "G", "U", "in", "true", "false"})

_SINGLE = {ast.DynamicsDecl: "dynamics", ast.SignalsDecl: "signals", ast.HorizonDecl: "horizon",
           ast.SubstepsDecl: "substeps", ast.RewardDecl: "reward", ast.WeightsDecl: "weights",
           ast.SpecDecl: "spec", ast.RequireDecl: "require"}


def needed_steps(formula: ast.Formula, substeps: int = 1) -> int:
    """The last step (from 0) that ``formula`` looks at; references must be inlined.

    The one definition is :func:`stlsynth.spec.nnf.horizon` of the normalised formula (what
    the semantics evaluate): predicates need 0; ``F/G[a,b] phi`` need ``b + need(phi)``;
    ``l U[a,b] r`` needs ``max(b - 1 + need(l), b + need(r))``; Boolean operators take the
    maximum; ``true``/``false`` fold away first, so ``G[0,5] true`` needs 0 (no step is
    looked at). With ``substeps K`` the step whose path the refined formula reaches
    (``ceil(refined index / K)``): an until's left operand is judged up to the state just
    before step ``b``, so a temporal left operand may look up to a step further.
    """
    from stlsynth.spec import nnf

    node = nnf.to_nnf(formula, _AnyRegion())
    return -(-nnf.horizon(nnf.scale_intervals(node, substeps)) // substeps)


class _AnyRegion(dict):
    """Every name is a region (for :func:`needed_steps`, only the steps count)."""

    def __missing__(self, name: str) -> Region:
        return Region(name, ast.Num(0.0))

    def __contains__(self, name: object) -> bool:
        return True

    def __bool__(self) -> bool:  # to_nnf's "regions or {}" must keep it
        return True


def _line(pos: SourcePos | None) -> str:
    return f"line {pos.line}" if pos is not None else "another line"


def _listing(names) -> str:
    names = list(names)
    return ", ".join(names) if names else "none"


class _EvalError(Exception):
    def __init__(self, pos: SourcePos | None, message: str):
        super().__init__(message)
        self.pos = pos
        self.message = message


_OVERFLOW = ("{what} overflows: its value is too large for a floating-point number (beyond "
             "about 1.8e308). Use smaller numbers.")


class _Checker:
    def __init__(self, specfile: ast.SpecFile, base_dir: Path | None, allow_code: bool = True,
                 dynamics: str | None = None):
        self.specfile = specfile
        self.base_dir = base_dir
        self.allow_code = allow_code
        self.dynamics_override = dynamics
        self.diags: list[Diagnostic] = []
        self.states: tuple[str, ...] = ()
        self.controls: tuple[str, ...] = ()  # those a spec can name (not shadowed)
        self.plugin_controls: tuple[str, ...] = ()
        self.in_reward = False  # checking the reward, where controls are names too
        self.states_known = True
        self.plugin_params: Mapping | None = None
        self.dynamics_name: str | None = None
        self.consts: dict[str, float] = dict(ast.BUILTIN_CONSTANTS)
        self.const_pos: dict[str, SourcePos | None] = {}
        self.regions: dict[str, Region] = {}
        self.region_pos: dict[str, SourcePos | None] = {}
        self.formulas: dict[str, ast.Formula] = {}
        self.formula_pos: dict[str, SourcePos | None] = {}
        self.current_formula: str | None = None
        # every name declared anywhere, for "declared later" messages
        self.later: dict[str, tuple[str, SourcePos | None]] = {}
        for d in specfile.decls:
            if isinstance(d, ast.ConstDecl):
                self.later.setdefault(d.name, ("constant", d.pos))
            elif isinstance(d, ast.RegionDecl):
                self.later.setdefault(d.name, ("region", d.pos))
            elif isinstance(d, ast.FormulaDecl):
                self.later.setdefault(d.name, ("formula", d.pos))

    def err(self, pos: SourcePos | None, message: str) -> None:
        self.diags.append(Diagnostic(pos, message))

    # ------------------------------------------------------------------ names
    def _state_list(self) -> str:
        consts = [c for c in self.consts if c not in ast.BUILTIN_CONSTANTS]
        controls = (f"; controls: {_listing(self.controls)}"
                    if self.controls and self.in_reward else "")
        return (f"States: {_listing(self.states)}{controls}; constants: "
                f"{_listing(list(ast.BUILTIN_CONSTANTS) + consts)}.")

    def _declared_later(self, name: str, kind: str, use: SourcePos | None) -> str | None:
        """The message for a name used above its (later) declaration, or None."""
        if name not in self.later or self.later[name][0] != kind:
            return None
        decl = self.later[name][1]
        if decl is None or use is None:
            return None
        if (decl.line, decl.column) > (use.line, use.column):
            where = _line(decl)
            return (f'{kind.capitalize()} "{name}" is used before it is declared ({where}). '
                    "Move its declaration above this line.")
        return None

    def _unknown_name(self, node: ast.Name) -> None:
        name = node.id
        if not self.states_known:
            return  # the dynamics failed to load; its error already explains
        if name in self.regions:
            self.err(node.pos, f'"{name}" is a region, not a value. Use it in a formula as '
                               f'"in({name})", or write its barrier expression here.')
            return
        if name in self.formulas:
            self.err(node.pos, f'"{name}" is a named formula, not a value; formulas cannot '
                               "appear inside arithmetic.")
            return
        later = self._declared_later(name, "constant", node.pos)
        if later:
            self.err(node.pos, later)
            return
        known = list(self.states) + list(self.controls if self.in_reward else ()) \
            + list(self.consts)
        self.err(node.pos, f'Unknown name "{name}".{did_you_mean(name, known)} '
                           f"{self._state_list()}")

    def check_name_free(self, name: str, pos: SourcePos | None, kind: str) -> bool:
        """A new constant, region or formula name: not reserved, not taken."""
        if name in RESERVED:
            self.err(pos, f'"{name}" is a reserved word of the formula syntax and cannot name '
                          f"a {kind}. Choose another name.")
            return False
        if kind != "region" and name in self.states:
            self.err(pos, f'"{name}" is already a state name; choose another name for the {kind}.')
            return False
        if kind != "region" and name in ast.BUILTIN_CONSTANTS:
            self.err(pos, f'"{name}" is a built-in constant; choose another name for the {kind}.')
            return False
        # regions have their own namespace; constants and formulas share one
        for other, table in (("constant", self.const_pos), ("region", self.region_pos),
                             ("formula", self.formula_pos)):
            if name in table and (other == "region") == (kind == "region"):
                self.err(pos, f'Duplicate name "{name}": a {other} of that name is declared at '
                              f"{_line(table[name])}. Rename one of them.")
                return False
        return True

    # ------------------------------------------------------------------ expressions
    def check_expr(self, expr: ast.Expr, allow_states: bool = True,
                   allow_controls: bool = False) -> None:
        """Report unknown names and functions, wrong arities, and constant parts that
        cannot be evaluated (``log(-1)``, ``1/0``) in ``expr``; the plugin's controls may
        appear only where ``allow_controls`` (the reward)."""
        before = len(self.diags)
        self._names(expr, allow_states, allow_controls)
        if len(self.diags) == before and allow_states:
            self._constant_parts(expr)

    def _constant_parts(self, expr: ast.Expr) -> None:
        """Evaluate every maximal state-free subexpression once; report what fails."""
        if isinstance(expr, ast.Num):
            return
        if not self._mentions_states(expr):
            try:
                value = self._eval(expr)
            except _EvalError as exc:
                self.err(exc.pos, exc.message)
                return
            if not math.isfinite(value):
                self.err(expr.pos, "This constant expression is not a finite number.")
            return
        match expr:
            case ast.Neg(arg=arg):
                self._constant_parts(arg)
            case ast.BinOp(op=op, left=left, right=right):
                self._constant_parts(left)
                self._constant_parts(right)
                if op == "/" and not self._mentions_states(right):
                    try:
                        zero = self._eval(right) == 0
                    except _EvalError:
                        zero = False  # already reported by the call above
                    if zero:
                        self.err(expr.pos, "Division by zero: the divisor is always 0, so "
                                           "this expression is never a number.")
            case ast.Call(args=args):
                for a in args:
                    self._constant_parts(a)

    def _mentions_states(self, expr: ast.Expr) -> bool:
        match expr:
            case ast.Name(id=name):
                return name not in self.consts
            case ast.Neg(arg=arg):
                return self._mentions_states(arg)
            case ast.BinOp(left=left, right=right):
                return self._mentions_states(left) or self._mentions_states(right)
            case ast.Call(args=args):
                return any(self._mentions_states(a) for a in args)
        return False

    def _names(self, expr: ast.Expr, allow_states: bool, allow_controls: bool = False) -> None:
        match expr:
            case ast.Num():
                pass
            case ast.Name(id=name):
                if name in self.consts:
                    return
                if name in self.states:
                    if not allow_states:
                        self.err(expr.pos, f'A constant value cannot depend on the state '
                                           f'"{name}"; use numbers and constants here.')
                    return
                if name in self.controls:
                    if not (allow_states and allow_controls):
                        self.err(expr.pos, self._control_here(name))
                    return
                self._unknown_name(expr)
            case ast.Neg(arg=arg):
                self._names(arg, allow_states, allow_controls)
            case ast.BinOp(left=left, right=right):
                self._names(left, allow_states, allow_controls)
                self._names(right, allow_states, allow_controls)
            case ast.Call(func=func, args=args):
                if func not in ast.FUNCTIONS:
                    self.err(expr.pos, f'Unknown function "{func}".'
                                       f"{did_you_mean(func, ast.FUNCTIONS)} Functions: "
                                       f"{', '.join(ast.FUNCTIONS)}.")
                else:
                    arity = ast.FUNCTIONS[func]
                    if arity is not None and len(args) != arity:
                        self.err(expr.pos, f'"{func}" takes {arity} argument'
                                           f'{"s" if arity != 1 else ""}, got {len(args)}.')
                    elif arity is None and not args:
                        self.err(expr.pos, f'"{func}" needs at least one argument.')
                for a in args:
                    self._names(a, allow_states, allow_controls)

    def _control_here(self, name: str) -> str:
        """The message for a control named outside the reward."""
        return (f'"{name}" is a control of dynamics "{self.dynamics_name}"; controls may '
                "appear only in the reward (e.g. \"reward -(x^2 + y^2) - 0.1*"
                f'{name}^2"), which prices the control applied at each step. Formulas, '
                "regions and constants are over the states, what a trajectory records: "
                "bound a control in the plugin, or price it in the reward.")

    def _eval(self, expr: ast.Expr) -> float:
        match expr:
            case ast.Num(value=v):
                return v
            case ast.Name(id=name):
                return self.consts[name]
            case ast.Neg(arg=arg):
                return -self._eval(arg)
            case ast.BinOp(op=op, left=left, right=right):
                a, b = self._eval(left), self._eval(right)
                try:
                    value = ast.BINARY_OPS[op](a, b)
                    if isinstance(value, complex):
                        raise ValueError("a negative number to a fractional power")
                    return float(value)
                except ZeroDivisionError:
                    raise _EvalError(expr.pos, "Division by zero in a constant expression."
                                     ) from None
                except OverflowError:
                    raise _EvalError(expr.pos, _OVERFLOW.format(what="This constant "
                                                                     "expression")) from None
                except ValueError as exc:
                    raise _EvalError(expr.pos, f"Cannot evaluate this constant expression "
                                               f"({exc}).") from None
            case ast.Call(func=func, args=args):
                values = [self._eval(a) for a in args]
                try:
                    return float(ast.FUNCTION_TABLE[func][1](*values))
                except OverflowError:
                    raise _EvalError(expr.pos, _OVERFLOW.format(what=f'"{func}" here')
                                     ) from None
                except ValueError as exc:
                    raise _EvalError(expr.pos, f'Cannot evaluate "{func}" here ({exc}).'
                                     ) from None
        raise TypeError(f"not an expression: {expr!r}")

    def value(self, expr: ast.Expr) -> float | None:
        """The number a constant expression (numbers and constants only) stands for."""
        before = len(self.diags)
        self.check_expr(expr, allow_states=False)
        if len(self.diags) > before or self._mentions_states(expr):
            return None
        try:
            result = self._eval(expr)
        except _EvalError as exc:
            self.err(exc.pos, exc.message)
            return None
        if not math.isfinite(result):
            self.err(expr.pos, "This constant expression is not a finite number.")
            return None
        return result

    # ------------------------------------------------------------------ formulas
    def formula(self, phi: ast.Formula) -> ast.Formula:
        """Check ``phi`` and return it with references inlined."""
        match phi:
            case ast.BoolConst():
                return phi
            case ast.Compare(left=left, right=right):
                self.check_expr(left)
                self.check_expr(right)
                return phi
            case ast.InRegion(region=name):
                if name not in self.regions:
                    later = self._declared_later(name, "region", phi.pos)
                    if later:
                        self.err(phi.pos, later)
                    else:
                        self.err(phi.pos, f'Unknown region "{name}".'
                                          f"{did_you_mean(name, self.regions)} Regions: "
                                          f"{_listing(self.regions)}.")
                return phi
            case ast.Ref(name=name):
                return self._ref(phi)
            case ast.Not(arg=arg):
                return dataclasses.replace(phi, arg=self.formula(arg))
            case ast.And(args=args) | ast.Or(args=args):
                return dataclasses.replace(phi, args=tuple(self.formula(a) for a in args))
            case ast.Implies(left=left, right=right):
                return dataclasses.replace(phi, left=self.formula(left),
                                           right=self.formula(right))
            case ast.Eventually(a=a, b=b, arg=arg) | ast.Always(a=a, b=b, arg=arg):
                a, b = self._window(phi, a, b)
                return dataclasses.replace(phi, a=a, b=b, arg=self.formula(arg))
            case ast.Until(a=a, b=b, left=left, right=right):
                a, b = self._window(phi, a, b)
                return dataclasses.replace(phi, a=a, b=b, left=self.formula(left),
                                           right=self.formula(right))
        raise TypeError(f"not a formula: {phi!r}")

    def _window(self, phi, a: ast.Bound, b: ast.Bound) -> tuple[int, int]:
        """``phi``'s interval with constant names resolved (a fault reported, 0 instead)."""
        before = len(self.diags)
        a, b = self.bound(a, phi.pos), self.bound(b, phi.pos)
        if a > b and len(self.diags) == before:
            self.err(phi.pos, f"Empty interval [{a}, {b}]: the first bound must not exceed the "
                              f"second. Write [{b}, {a}]?")
        return a, b

    def bound(self, bound: ast.Bound, pos: SourcePos | None) -> int:
        """An interval bound as a whole number of steps: an int as parsed, or the value of
        a constant declared above (which must be a whole number >= 0)."""
        if isinstance(bound, int):
            return bound
        rule = ("Interval bounds are whole numbers of steps: an integer literal or a "
                "constant declared above that holds one")
        if bound in self.consts:
            value = self.consts[bound]
            if float(value).is_integer() and value >= 0:
                return int(value)
            self.err(pos, f'The constant "{bound}" is {value!r}, not a whole number of steps >= 0. '
                          f"{rule}.")
        elif (later := self._declared_later(bound, "constant", pos)) is not None:
            self.err(pos, later)
        elif bound in self.states:
            self.err(pos, f'"{bound}" is a state; {rule[0].lower()}{rule[1:]} (fixed when the '
                          "spec is checked).")
        else:
            consts = [c for c in self.consts if c not in ast.BUILTIN_CONSTANTS]
            self.err(pos, f'Unknown constant "{bound}" in an interval bound.'
                          f"{did_you_mean(bound, consts)} {rule} (declared constants: "
                          f"{_listing(consts)}).")
        return 0

    def _ref(self, ref: ast.Ref) -> ast.Formula:
        name = ref.name
        if name in self.formulas:
            return self.formulas[name]
        if name == self.current_formula:
            self.err(ref.pos, f'Formula "{name}" refers to itself; named formulas cannot be '
                              "recursive.")
        elif (later := self._declared_later(name, "formula", ref.pos)) is not None:
            self.err(ref.pos, later)
        elif name in self.states or name in self.consts:
            kind = "state" if name in self.states else "constant"
            self.err(ref.pos, f'"{name}" is a {kind}, not a formula. Compare it with a '
                              f'number, e.g. "{name} > 0".')
        elif name in self.controls:
            self.err(ref.pos, self._control_here(name))
        elif name in self.regions:
            self.err(ref.pos, f'"{name}" is a region; write "in({name})" for "the state is '
                              f'in {name}".')
        elif self.states_known or self.formulas:
            self.err(ref.pos, f'Unknown formula "{name}".{did_you_mean(name, self.formulas)} '
                              f"Named formulas: {_listing(self.formulas)}.")
        return ast.BoolConst(True, pos=ref.pos)

    # ------------------------------------------------------------------ declarations
    def run(self, source: str, filename: str | None) -> Spec:
        decls = []
        for d in self.specfile.decls:
            if ast_depth(d) > MAX_DEPTH + 1:  # the declaration itself is one level
                self.err(d.pos, "This declaration " + TOO_DEEP.format(depth=MAX_DEPTH))
            else:
                decls.append(d)
        first: dict[type, ast.Decl] = {}
        for d in decls:
            kind = type(d)
            if kind in _SINGLE:
                if kind in first:
                    self.err(d.pos, f'Duplicate "{_SINGLE[kind]}" declaration; the first is at '
                                    f"{_line(first[kind].pos)}. Keep one.")
                else:
                    first[kind] = d
        dyn = first.get(ast.DynamicsDecl)
        sig = first.get(ast.SignalsDecl)
        self._states(dyn, sig)
        if dyn is not None:
            sig = None  # both declared (reported): check the rest as a control problem
        horizon = self._horizon(first.get(ast.HorizonDecl))
        substeps = self._substeps(first.get(ast.SubstepsDecl), horizon)

        init: list = []
        covered: dict[str, SourcePos | None] = {}
        params: list[ParamRange] = []
        fixed: dict[str, float] = {}
        param_seen: dict[str, SourcePos | None] = {}
        reward = None
        weights = DEFAULT_WEIGHTS
        rho = None
        formula = None
        first_init_pos = None
        for d in decls:
            match d:
                case ast.ConstDecl():
                    self._const(d)
                case ast.InitBox() | ast.InitBall():
                    first_init_pos = first_init_pos or d.pos
                    if sig is not None:
                        self.err(d.pos, 'A "signals" spec monitors recorded traces and has no '
                                        'initial set; remove this "init" line (or declare '
                                        '"dynamics" instead of "signals").')
                        continue
                    item = self._init(d, covered)
                    if item is not None:
                        init.append(item)
                case ast.ParamDecl():
                    if sig is not None:
                        self.err(d.pos, 'A "signals" spec has no dynamics parameters; remove '
                                        'this "param" line (or declare "dynamics").')
                        continue
                    self._param(d, params, fixed, param_seen)
                case ast.RegionDecl():
                    self._region(d)
                case ast.RewardDecl() if d is first.get(ast.RewardDecl):
                    reward = self._reward(d, horizon)
                case ast.WeightsDecl() if d is first.get(ast.WeightsDecl):
                    if (fault := weight_form_error(d.form)) is not None:
                        self.err(d.pos, fault)
                    else:
                        weights = d.form
                case ast.RequireDecl() if d is first.get(ast.RequireDecl):
                    rho = self._require(d)
                case ast.FormulaDecl():
                    if self.check_name_free(d.name, d.pos, "formula"):
                        self.current_formula = d.name
                        body = self._shallow(d, self.formula(d.formula))
                        if body is None:  # reported; a stand-in keeps its uses quiet
                            body = ast.BoolConst(True, pos=d.pos)
                        self.current_formula = None
                        self.formulas[d.name] = body
                        self.formula_pos[d.name] = d.pos
                case ast.SpecDecl() if d is first.get(ast.SpecDecl):
                    formula = self._shallow(d, self.formula(d.formula))
                    if formula is not None:
                        self._fits(d, formula, horizon, substeps)

        if dyn is not None and self.states_known:
            missing = [s for s in self.states if s not in covered]
            if missing and first_init_pos is None:
                self.err(None, f'Missing "init": give an initial set for the states '
                               f'{", ".join(missing)}, e.g. "init '
                               + ", ".join(f"{s} in [0, 1]" for s in missing) + '".')
            elif missing:
                self.err(first_init_pos, f"No initial set for the state"
                                         f"{'s' if len(missing) > 1 else ''} "
                                         f"{', '.join(missing)}: add "
                                         + " / ".join(f'"{s} in [lo, hi]"' for s in missing)
                                         + ' (or "= value") to an init line.')
        if formula is None:
            self.err(None, 'Missing "spec": state the formula to satisfy, e.g. '
                           '"spec G[0, 10] x > 0".')
        if self.diags:
            order = sorted(range(len(self.diags)), key=lambda i: (
                self.diags[i].pos is None, self.diags[i].pos.line if self.diags[i].pos else 0,
                self.diags[i].pos.column if self.diags[i].pos else 0, i))
            raise SpecError([self.diags[i] for i in order], source, filename)
        return Spec(
            source=source, filename=filename, dynamics=self.dynamics_name, states=self.states,
            horizon=horizon, needed_steps=needed_steps(formula, substeps),
            formula=formula,
            consts=MappingProxyType(dict(self.consts)),
            regions=MappingProxyType(dict(self.regions)), init=tuple(init),
            params=tuple(params), fixed_params=MappingProxyType(fixed), reward=reward,
            weights=weights, formulas=MappingProxyType(dict(self.formulas)), rho=rho,
            substeps=substeps)

    def _shallow(self, decl: ast.Decl, formula: ast.Formula | None) -> ast.Formula | None:
        """``formula`` (named formulas inlined) if it nests at most MAX_DEPTH levels and
        has at most MAX_NODES nodes written out, else None and an error at ``decl``:
        everything downstream walks the written-out tree."""
        if formula is None:
            return formula
        depth, size = ast_extent(formula)
        if depth > MAX_DEPTH:
            self.err(decl.pos, "This formula, with the named formulas it uses written out, "
                               + TOO_DEEP.format(depth=MAX_DEPTH))
            return None
        if size > MAX_NODES:
            shown = f"{size:,}" if size < 10**15 else f"about 10^{len(str(size)) - 1}"
            self.err(decl.pos, "This formula, with the named formulas it uses written out, "
                               f"has {shown} operators and operands, more than the "
                               f"{MAX_NODES:,} stlsynth evaluates (a named formula used twice "
                               "is written out twice, so a chain of f2 = f1 & f1 doubles per "
                               "line). Simplify it.")
            return None
        return formula

    def _states(self, dyn, sig) -> None:
        earlier = bool(self.diags)  # errors in the declarations themselves (duplicates, depth)
        if dyn is not None and sig is not None:
            later = max(dyn, sig, key=lambda d: (d.pos.line, d.pos.column) if d.pos else (0, 0))
            self.err(later.pos, 'A spec declares either "dynamics" (a control problem) or '
                                '"signals" (monitoring recorded traces), not both. Remove one.')
        if dyn is not None:
            from stlsynth.dynamics.registry import UntrustedPluginError, is_installed, lookup

            # A plugin named by the caller replaces the spec's (and may be code: they named it).
            name, base = ((self.dynamics_override, None) if self.dynamics_override is not None
                          else (dyn.name, self.base_dir))
            if earlier and self.dynamics_override is None and not is_installed(name):
                # A spec with errors in its declarations (a duplicate line, a declaration
                # too deep) does not get to run code: the plugin waits until they are fixed.
                self.err(dyn.pos, f'The plugin "{name}" was not imported because of the '
                                  "errors above; fix them and check again.")
                self.states_known = False
                return
            try:
                cls = lookup(name, base, allow_code=self.allow_code
                             or self.dynamics_override is not None)
            except UntrustedPluginError:
                raise  # a refusal to run code, not a fault of the spec text
            except UsageError as exc:
                self.err(dyn.pos, exc.message)
                self.states_known = False
                return
            self.dynamics_name = name
            self.states = tuple(cls.state_names)
            self.plugin_controls = tuple(cls.control_names)
            # a state of the same name shadows a control
            self.controls = tuple(c for c in cls.control_names if c not in self.states)
            self.plugin_params = dict(cls.params)
            bad = [s for s in self.states if s in RESERVED or s in ast.BUILTIN_CONSTANTS]
            if bad:
                self.err(dyn.pos, f'Dynamics "{dyn.name}" names a state {", ".join(bad)}, a '
                                  "reserved word or built-in constant of the spec language; "
                                  "rename it in the plugin.")
        elif sig is not None:
            seen: set[str] = set()
            for name in sig.names:
                if name in RESERVED:
                    self.err(sig.pos, f'"{name}" is a reserved word of the formula syntax and '
                                      "cannot name a signal. Choose another name.")
                elif name in seen:
                    self.err(sig.pos, f'Signal "{name}" is listed twice.')
                elif name in ast.BUILTIN_CONSTANTS:
                    self.err(sig.pos, f'"{name}" is a built-in constant and cannot name a signal.')
                seen.add(name)
            self.states = tuple(dict.fromkeys(sig.names))
        else:
            self.err(None, 'Missing "dynamics NAME" (a control problem, e.g. "dynamics '
                           'unicycle") or "signals a, b, ..." (monitoring recorded traces).')
            self.states_known = False

    def _horizon(self, decl) -> int:
        if decl is None:
            self.err(None, 'Missing "horizon": say how many steps a trajectory has, e.g. '
                           '"horizon 20" (steps 0..20).')
            return 0
        if decl.steps < 1:
            self.err(decl.pos, "The horizon must be at least 1 step.")
        elif decl.steps > MAX_HORIZON:
            self.err(decl.pos, f"A horizon of {decl.steps} steps is more than stlsynth handles "
                               f"(at most {MAX_HORIZON:,}: trajectories, robustness signals and "
                               "disjunction weights grow with it, one Python step per step). "
                               "Use a coarser time step, or check for a typo.")
            return MAX_HORIZON
        return decl.steps

    def _substeps(self, decl, horizon: int) -> int:
        if decl is None:
            return 1
        if decl.count < 1:
            self.err(decl.pos, f"substeps {decl.count}: the count of states judged per step "
                               "must be at least 1 (1: the steps only, as without the line; "
                               'e.g. "substeps 10" judges 9 intermediate states per step).')
            return 1
        if decl.count > MAX_SUBSTEPS:
            self.err(decl.pos, f"substeps {decl.count} is more than stlsynth handles (at most "
                               f"{MAX_SUBSTEPS}: every trajectory is judged at that many states "
                               "per step, so time and memory grow with it). 10 to 20 resolve "
                               "obstacles a few steps wide; use a finer time step for more.")
            return MAX_SUBSTEPS
        if horizon >= 1 and horizon * decl.count > MAX_HORIZON:
            self.err(decl.pos, f"substeps {decl.count} with horizon {horizon} judges "
                               f"{horizon * decl.count:,} states per trajectory, more than the "
                               f"{MAX_HORIZON:,} stlsynth handles. Use fewer substeps or a "
                               "shorter horizon.")
            return 1
        return decl.count

    def _const(self, d: ast.ConstDecl) -> None:
        if not self.check_name_free(d.name, d.pos, "constant"):
            return
        value = self.value(d.value)
        self.const_pos[d.name] = d.pos
        self.consts[d.name] = value if value is not None else 0.0

    def _state_name(self, name: str, pos, what: str) -> bool:
        if name in self.states:
            return True
        self.err(pos, f'Unknown state "{name}" in {what}.{did_you_mean(name, self.states)} '
                      f"States of {self.dynamics_name}: {_listing(self.states)}.")
        return False

    def _cover(self, name: str, pos, covered: dict) -> None:
        if name in covered:
            self.err(pos, f'State "{name}" already has an initial set ({_line(covered[name])}); '
                          "give each state exactly one.")
        else:
            covered[name] = pos

    def _init(self, d, covered: dict):
        if not self.states_known:
            return None
        if isinstance(d, ast.InitBox):
            names, los, his, ok = [], [], [], True
            for item in d.intervals:
                if not self._state_name(item.name, item.pos, "init"):
                    ok = False
                    continue
                self._cover(item.name, item.pos, covered)
                lo = self.value(item.lo)
                hi = lo if item.fixed else self.value(item.hi)
                if lo is None or hi is None:
                    ok = False
                    continue
                if lo > hi:
                    self.err(item.pos, f'Empty initial interval for "{item.name}": '
                                       f"{lo!r} > {hi!r}. Write [low, high].")
                    ok = False
                names.append(item.name)
                los.append(lo)
                his.append(hi)
            return BoxSet(tuple(names), tuple(los), tuple(his)) if ok else None
        ok = True
        for name in d.names:
            if not self._state_name(name, d.pos, "init"):
                ok = False
            else:
                self._cover(name, d.pos, covered)
        if len(d.center) != len(d.names):
            self.err(d.pos, f"The {'sphere' if d.surface else 'ball'} is over {len(d.names)} "
                            f"state{'s' if len(d.names) != 1 else ''} but its centre has "
                            f"{len(d.center)} coordinate{'s' if len(d.center) != 1 else ''}; "
                            "give one per state.")
            ok = False
        center = [self.value(c) for c in d.center]
        radius = self.value(d.radius)
        if radius is not None and radius <= 0:
            self.err(d.radius.pos or d.pos, f"The radius must be positive, got {radius!r}.")
            ok = False
        if not ok or radius is None or any(c is None for c in center):
            return None
        return BallSet(tuple(d.names), tuple(center), radius, surface=d.surface)

    def _param(self, d: ast.ParamDecl, params: list, fixed: dict, seen: dict) -> None:
        item = d.interval
        if not self.states_known:
            return
        known = self.plugin_params or {}
        if item.name not in known:
            if known:
                listing = f"Its parameters: {', '.join(known)}."
            else:
                listing = "It has no parameters."
            self.err(d.pos, f'Dynamics "{self.dynamics_name}" has no parameter "{item.name}".'
                            f"{did_you_mean(item.name, known)} {listing}")
            return
        if item.name in seen:
            self.err(d.pos, f'Parameter "{item.name}" is declared twice (first at '
                            f"{_line(seen[item.name])}); keep one.")
            return
        seen[item.name] = d.pos
        lo = self.value(item.lo)
        hi = lo if item.fixed else self.value(item.hi)
        if lo is None or hi is None:
            return
        if item.fixed:
            fixed[item.name] = lo
        elif lo > hi:
            self.err(d.pos, f'Empty range for parameter "{item.name}": {lo!r} > {hi!r}. '
                            "Write [low, high].")
        else:
            params.append(ParamRange(item.name, lo, hi))

    def _region(self, d: ast.RegionDecl) -> None:
        if not self.check_name_free(d.name, d.pos, "region"):
            return
        self.check_expr(d.inside)
        if d.outside is not None:
            self.check_expr(d.outside)
        self.regions[d.name] = Region(d.name, d.inside, d.outside)
        self.region_pos[d.name] = d.pos

    def _require(self, d: ast.RequireDecl) -> float | None:
        """The margin of ``require rho R`` (a constant expression), or None if faulty."""
        if d.what != "rho":
            self.err(d.pos, f'A spec may require "rho" only, not "{d.what}": write "require '
                            'rho R" for P(robustness >= R) >= beta (beta is an option of '
                            '"train", e.g. --beta 0.99).')
            return None
        return self.value(d.value)

    def _reward(self, d: ast.RewardDecl, horizon: int):
        self.in_reward = True
        self.check_expr(d.expr, allow_controls=True)
        self.in_reward = False
        named = _names_in(d.expr)
        for name in sorted(named & set(self.controls) & set(self.const_pos)):
            self.err(d.pos, f'"{name}" is both a constant of this spec and a control of '
                            f'dynamics "{self.dynamics_name}", so the reward is ambiguous. '
                            "Rename the constant.")
        uses_controls = bool(named & (set(self.controls) - set(self.consts)))
        discount = 1.0
        if d.discount is not None:
            value = self.value(d.discount)
            if value is not None and not 0 < value <= 1:
                self.err(d.discount.pos or d.pos, f"The discount must lie in (0, 1], got "
                                                  f"{value!r}.")
            discount = value if value is not None else 1.0
        before = len(self.diags)
        start, end = ((self.bound(d.window[0], d.pos), self.bound(d.window[1], d.pos))
                      if d.window is not None else (0, horizon))
        if len(self.diags) > before:
            pass
        elif start > end:
            self.err(d.pos, f"Empty reward window [{start}, {end}]: the first step must not "
                            "exceed the last.")
        elif horizon >= 1 and end > horizon:
            self.err(d.pos, f"The reward window [{start}, {end}] lies outside the horizon "
                            f"[0, {horizon}]; use steps between 0 and {horizon}.")
        return Reward(d.expr, discount, start, end,
                      controls=self.plugin_controls if uses_controls else ())

    def _fits(self, d: ast.SpecDecl, formula: ast.Formula, horizon: int, substeps: int
              ) -> None:
        try:
            need = needed_steps(formula, substeps)
        except UsageError:
            return  # an unknown region: already reported where it is used
        if horizon >= 1 and need > horizon:
            self.err(d.formula.pos or d.pos,
                     f"The formula looks at steps up to {need} but the horizon is {horizon}. "
                     f'Raise it to "horizon {need}" or shorten the intervals.')


#: The longest horizon a spec may declare (steps).
MAX_HORIZON = 1_000_000
#: The most states a ``substeps K`` line may judge per step.
MAX_SUBSTEPS = 100


#: The most nodes a formula may have with its named formulas written out.
MAX_NODES = 100_000


def ast_extent(node: object) -> tuple[int, int]:
    """``(depth, size)`` of an AST with shared subtrees (named formulas inlined by
    reference) written out: levels and node count of the full tree, computed once per
    distinct node object (linear in the shared graph, not in the written-out tree)."""
    memo: dict[int, tuple[int, int]] = {}
    stack: list[tuple[object, bool]] = [(node, False)]
    while stack:
        item, expanded = stack.pop()
        if id(item) in memo:
            continue
        fields = getattr(item, "__dataclass_fields__", None)
        if fields is None:
            memo[id(item)] = (0, 0)
            continue
        children = [child for name in fields if name != "pos"
                    for child in (getattr(item, name) if isinstance(getattr(item, name), tuple)
                                  else (getattr(item, name),))]
        if expanded:
            parts = [memo[id(c)] for c in children]
            memo[id(item)] = (1 + max((d for d, _ in parts), default=0),
                              1 + sum(n for _, n in parts))
        else:
            stack.append((item, True))
            stack.extend((c, False) for c in children if id(c) not in memo)
    return memo[id(node)]


def _names_in(expr: ast.Expr) -> set[str]:
    """Every name an expression mentions."""
    match expr:
        case ast.Name(id=name):
            return {name}
        case ast.Neg(arg=arg):
            return _names_in(arg)
        case ast.BinOp(left=left, right=right):
            return _names_in(left) | _names_in(right)
        case ast.Call(args=args):
            return set().union(*(_names_in(a) for a in args))
    return set()


def ast_depth(node: object) -> int:
    """Levels of an AST (formula or expression) tree, counted without recursion."""
    deepest, stack = 0, [(node, 1)]
    while stack:
        item, depth = stack.pop()
        fields = getattr(item, "__dataclass_fields__", None)
        if fields is None:
            continue
        deepest = max(deepest, depth)
        for name in fields:
            if name != "pos":
                value = getattr(item, name)
                for child in value if isinstance(value, tuple) else (value,):
                    stack.append((child, depth + 1))
    return deepest


def check_spec(specfile: ast.SpecFile, source: str = "", filename: str | None = None,
               base_dir: str | Path | None = None, *, allow_code: bool = True,
               dynamics: str | None = None) -> Spec:
    """Validate a parsed spec and build the :class:`~stlsynth.spec.model.Spec`.

    Args:
        specfile: the parsed file.
        source, filename: the text and its name, for error rendering and ``Spec.source``.
        base_dir: where relative ``dynamics path/file.py:Name`` resolve (the spec's folder).
        allow_code: whether the spec's ``dynamics`` line may import a module or file; False
            accepts only installed plugins (how a model file's stored spec is checked).
        dynamics: a plugin name chosen by the caller, used instead of the ``dynamics`` line
            (it may import code: the caller named it); it resolves against the working
            directory and becomes ``Spec.dynamics``.

    Raises:
        SpecError: every fault found, each with its position.
        UntrustedPluginError: the ``dynamics`` line names code and ``allow_code`` is False.
    """
    base = Path(base_dir) if base_dir is not None else None
    return _Checker(specfile, base, allow_code, dynamics).run(source, filename)
