"""STL semantics: the formula normalised once, lowered to batched torch functions.

    >>> rob = exact_robustness(spec)            # traj[N, T+1, n] -> [N], min/max semantics
    >>> cbf = SmoothCBF(spec)                   # nn.Module, Algorithm 1 (softmin / wavg)
    >>> perf = performance(spec)                # discounted reward over the spec's window

``nnf`` and ``layout`` are torch-free (``stlsynth check`` uses :func:`cbf_layout`); the
names below are imported lazily, so importing this package does not import torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "to_nnf": "nnf", "horizon": "nnf",
    "cbf_layout": "layout", "param_layout": "layout", "ParamSlot": "layout",
    "lower_expr": "expr",
    "exact_robustness": "exact", "robustness_signal": "exact",
    "SmoothCBF": "smooth",
    "performance": "reward",
}

__all__ = sorted([*_EXPORTS, "satisfied"])


def satisfied(robustness):
    """Whether exact robustness means "satisfied": ``robustness >= 0`` (a trajectory that
    touches a boundary, robustness exactly 0, satisfies the spec). The one definition used
    by ``simulate``, ``eval``, ``risk``, training metrics and the benchmarks; works on a
    float, a NumPy array or a tensor (elementwise)."""
    return robustness >= 0


def __getattr__(name: str):
    if name in _EXPORTS:
        module = importlib.import_module(f"stlsynth.semantics.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'stlsynth.semantics' has no attribute {name!r}")
