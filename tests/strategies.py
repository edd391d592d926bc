"""Hypothesis strategies for random spec ASTs (shared by parser, printer and semantics tests).

Formulas are built over two states ``x, y`` and regions ``A`` (inside only) and ``B``
(inside and outside barriers); see :func:`random_spec_text` for a spec that declares them.
"""

from __future__ import annotations

from hypothesis import strategies as st

from stlsynth.spec import ast

STATES = ("x", "y")
REGIONS = ("A", "B")

SPEC_HEADER = """\
signals x, y
horizon {horizon}
region A = 1 - (x - 0.5)^2 - (y + 0.25)^2
region B = x - y outside 0.5*(y - x) - 0.1
"""


def numbers(lo: float = -3.0, hi: float = 3.0) -> st.SearchStrategy[ast.Num]:
    """Literals with at most two decimals (they print and parse back exactly)."""
    return st.integers(int(lo * 100), int(hi * 100)).map(lambda i: ast.Num(i / 100))


def exprs(max_leaves: int = 6) -> st.SearchStrategy:
    """Random arithmetic expressions over the states (all operators and functions)."""
    leaves = st.one_of(numbers(), st.sampled_from(STATES).map(ast.Name))
    safe_unary = ("sin", "cos", "tanh", "abs")

    def extend(children):
        return st.one_of(
            st.builds(ast.Neg, children),
            st.builds(ast.BinOp, st.sampled_from(("+", "-", "*")), children, children),
            st.builds(lambda f, a: ast.Call(f, (a,)), st.sampled_from(safe_unary), children),
            st.builds(lambda f, a, b: ast.Call(f, (a, b)), st.sampled_from(("min", "max")),
                      children, children),
        )

    return st.recursive(leaves, extend, max_leaves=max_leaves)


def intervals(max_b: int = 4) -> st.SearchStrategy[tuple[int, int]]:
    return st.tuples(st.integers(0, max_b), st.integers(0, max_b)).map(
        lambda ab: (min(ab), max(ab)))


def atoms() -> st.SearchStrategy:
    return st.one_of(
        st.builds(ast.Compare, st.sampled_from(("<", "<=", ">", ">=")), exprs(4), exprs(3)),
        st.sampled_from(REGIONS).map(ast.InRegion),
    )


def formulas(max_leaves: int = 6, with_bool: bool = False) -> st.SearchStrategy:
    """Random formulas: every operator, nesting, negation anywhere."""
    leaves = atoms()
    if with_bool:
        leaves = st.one_of(leaves, st.booleans().map(ast.BoolConst))

    def extend(children):
        pair = st.lists(children, min_size=2, max_size=3).map(tuple)
        return st.one_of(
            st.builds(ast.Not, children),
            st.builds(ast.And, pair),
            st.builds(ast.Or, pair),
            st.builds(ast.Implies, children, children),
            intervals().flatmap(lambda ab: st.builds(ast.Eventually, st.just(ab[0]),
                                                     st.just(ab[1]), children)),
            intervals().flatmap(lambda ab: st.builds(ast.Always, st.just(ab[0]),
                                                     st.just(ab[1]), children)),
            intervals().flatmap(lambda ab: st.builds(ast.Until, st.just(ab[0]),
                                                     st.just(ab[1]), children, children)),
        )

    return st.recursive(leaves, extend, max_leaves=max_leaves)
