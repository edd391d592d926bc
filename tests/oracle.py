"""A slow, obviously-correct oracle of the exact STL robustness: plain Python, no torch.

Straight from the definitions, on the AST as the user wrote it: lists, loops, ``math``.
Negation is pushed to the predicates by carrying a polarity (``neg``), which is what the
quantitative semantics of a negated formula means here: ``!in(R)`` is R's outside barrier
when one is declared (else minus the inside barrier), ``!(e1 >= e2)`` is ``e2 - e1``, and the
operators swap with their duals. It shares no code with ``stlsynth.semantics``.
"""

from __future__ import annotations

import math

from stlsynth.spec import ast

INF = math.inf


def eval_expr(e, state: dict[str, float], consts: dict[str, float]) -> float:
    """Value of an AST expression at one state (a dict name -> float)."""
    if isinstance(e, ast.Num):
        return float(e.value)
    if isinstance(e, ast.Name):
        if e.id in state:
            return state[e.id]
        return {**ast.BUILTIN_CONSTANTS, **consts}[e.id]
    if isinstance(e, ast.Neg):
        return -eval_expr(e.arg, state, consts)
    if isinstance(e, ast.BinOp):
        a, b = eval_expr(e.left, state, consts), eval_expr(e.right, state, consts)
        if e.op == "+":
            return a + b
        if e.op == "-":
            return a - b
        if e.op == "*":
            return a * b
        if e.op == "/":
            return a / b
        return a ** b
    args = [eval_expr(a, state, consts) for a in e.args]
    if e.func == "min":
        return min(args)
    if e.func == "max":
        return max(args)
    fn = {"exp": math.exp, "log": math.log, "sqrt": math.sqrt, "sin": math.sin,
          "cos": math.cos, "tan": math.tan, "tanh": math.tanh, "abs": abs}[e.func]
    return fn(args[0])


def robustness(f, trace: list[list[float]], t: int, states: tuple[str, ...],
               regions: dict, consts: dict | None = None, neg: bool = False) -> float:
    """Robustness of formula ``f`` (negated when ``neg``) at step ``t`` of ``trace``.

    ``trace[k]`` is the list of state values at step k; ``regions`` maps a name to an
    object with ``inside`` and ``outside`` (None or an expression) barriers.
    """
    consts = consts or {}

    def rob(g, k: int, n: bool) -> float:
        return robustness(g, trace, k, states, regions, consts, n)

    def at(e, k: int) -> float:
        return eval_expr(e, dict(zip(states, trace[k], strict=True)), consts)

    if isinstance(f, ast.BoolConst):
        truth = f.value != neg
        return INF if truth else -INF
    if isinstance(f, ast.Compare):
        margin = at(f.left, t) - at(f.right, t)
        if f.op in ("<", "<="):
            margin = -margin
        return -margin if neg else margin
    if isinstance(f, ast.InRegion):
        region = regions[f.region]
        if not neg:
            return at(region.inside, t)
        if region.outside is not None:
            return at(region.outside, t)
        return -at(region.inside, t)
    if isinstance(f, ast.Not):
        return rob(f.arg, t, not neg)
    if isinstance(f, ast.And):
        values = [rob(g, t, neg) for g in f.args]
        return max(values) if neg else min(values)
    if isinstance(f, ast.Or):
        values = [rob(g, t, neg) for g in f.args]
        return min(values) if neg else max(values)
    if isinstance(f, ast.Implies):
        return rob(ast.Or((ast.Not(f.left), f.right)), t, neg)
    if isinstance(f, ast.Always):
        values = [rob(f.arg, t + k, neg) for k in range(f.a, f.b + 1)]
        return max(values) if neg else min(values)
    if isinstance(f, ast.Eventually):
        values = [rob(f.arg, t + k, neg) for k in range(f.a, f.b + 1)]
        return min(values) if neg else max(values)
    if isinstance(f, ast.Until):
        # right at some t+k, k in [a, b], and left at every step t .. t+k-1
        best = INF if neg else -INF
        for k in range(f.a, f.b + 1):
            r = rob(f.right, t + k, neg)
            lefts = [rob(f.left, t + j, neg) for j in range(0, k)]
            if neg:  # !(l U r): for every k, !r at t+k or !l somewhere before
                value = max([r, *lefts])
                best = min(best, value)
            else:
                value = min([r, *lefts])
                best = max(best, value)
        return best
    raise TypeError(f"not a formula: {f!r}")


def horizon(f) -> int:
    """The last step (relative) the formula looks at, straight from the definitions."""
    if isinstance(f, ast.BoolConst | ast.Compare | ast.InRegion):
        return 0
    if isinstance(f, ast.Not):
        return horizon(f.arg)
    if isinstance(f, ast.And | ast.Or):
        return max(horizon(g) for g in f.args)
    if isinstance(f, ast.Implies):
        return max(horizon(f.left), horizon(f.right))
    if isinstance(f, ast.Always | ast.Eventually):
        return f.b + horizon(f.arg)
    return max(f.b + horizon(f.right), f.b - 1 + horizon(f.left) if f.b > 0 else 0)


# --------------------------------------------------------------------------- smooth semantics


def softmin(values: list[float], eta: float) -> float:
    """Eq. (3): ``-log(sum exp(-eta v)) / eta``, shifted by the minimum for stability."""
    m = min(values)
    return m - math.log(sum(math.exp(-eta * (v - m)) for v in values)) / eta


def wavg(values: list[float], betas: list[float], form: str, k: float | None = None) -> float:
    """Eq. (5) (squared, uniform when every beta is 0) or eq. (6) (softmax) average; the
    value-dependent forms with sharpness ``k``: ``boltzmann`` (weights softmax(beta + k v))
    and ``lse`` (log sum softmax(beta)_i exp(k v_i) / k), written out from their definitions."""
    if form == "boltzmann":
        logits = [b + k * v for b, v in zip(betas, values, strict=True)]
        top = max(logits)
        w = [math.exp(x - top) for x in logits]
        return sum(wi * v for wi, v in zip(w, values, strict=True)) / sum(w)
    if form == "lse":
        top_b = max(betas)
        prior = [math.exp(b - top_b) for b in betas]
        prior = [q / sum(prior) for q in prior]
        m = max(values)
        return m + math.log(sum(q * math.exp(k * (v - m))
                                for q, v in zip(prior, values, strict=True))) / k
    if form == "softmax":
        top = max(betas)
        w = [math.exp(b - top) for b in betas]
    else:
        w = [b * b for b in betas]
        if sum(w) == 0:
            w = [1.0] * len(values)
    total = sum(w)
    return sum(wi / total * v for wi, v in zip(w, values, strict=True))


def smooth_robustness(node, trace: list[list[float]], t: int, states: tuple[str, ...],
                      params: dict[str, object], lam_of: dict, beta_of: dict, form: str,
                      consts: dict | None = None, path: tuple[int, ...] = (),
                      k_of: dict | None = None) -> float:
    """Algorithm 1 on a core (negation normal form) node, loops only.

    ``params`` maps parameter names to floats (lambda) or lists (beta); ``lam_of`` /
    ``beta_of`` map a node's path (child indices from the root) to its parameter names; a
    node with no own lambda uses ``"lam"``; ``k_of`` maps a node's path to its sharpness
    parameter (``k = softplus(kappa)``) for the value-dependent forms.
    """
    from stlsynth.semantics import nnf  # the core node classes only

    consts = consts or {}
    k_of = k_of or {}

    def rec(child, k: int, j: int) -> float:
        return smooth_robustness(child, trace, k, states, params, lam_of, beta_of, form,
                                 consts, (*path, j), k_of)

    sharp = None
    if path in k_of:
        kappa = float(params[k_of[path]])
        sharp = max(kappa, 0.0) + math.log1p(math.exp(-abs(kappa)))   # softplus

    def wavg_here(values, betas):
        return wavg(values, betas, form, sharp)

    if isinstance(node, nnf.And | nnf.Always | nnf.Until | nnf.Release):
        eta = float(params[lam_of.get(path, "lam")]) ** 2 + 1
    betas = list(params[beta_of[path]]) if path in beta_of else None
    if isinstance(node, nnf.Atom):
        return eval_expr(node.expr, dict(zip(states, trace[t], strict=True)), consts)
    if isinstance(node, nnf.Const):
        return node.value
    if isinstance(node, nnf.And):
        return softmin([rec(c, t, j) for j, c in enumerate(node.args)], eta)
    if isinstance(node, nnf.Or):
        return wavg_here([rec(c, t, j) for j, c in enumerate(node.args)], betas)
    if isinstance(node, nnf.Always):
        return softmin([rec(node.arg, t + k, 0) for k in range(node.a, node.b + 1)], eta)
    if isinstance(node, nnf.Eventually):
        return wavg_here([rec(node.arg, t + k, 0) for k in range(node.a, node.b + 1)], betas)
    values = []
    for k in range(node.a, node.b + 1):
        right = rec(node.right, t + k, 1)
        lefts = [rec(node.left, t + j, 0) for j in range(k)]
        if isinstance(node, nnf.Until):
            values.append(softmin([right, *lefts], eta))
        else:
            values.append(wavg_here([right, *lefts], betas[:k + 1]))
    if isinstance(node, nnf.Until):
        return wavg_here(values, betas)
    return softmin(values, eta)
