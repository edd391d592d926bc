"""Who states the requirement ``P(robustness >= rho) >= beta``: the margin ``rho`` comes
from the caller (``--rho``, ``rho=``), else from the spec's ``require rho R`` line; there is
no silent default."""

from __future__ import annotations

from stlsynth.errors import UsageError, arg
from stlsynth.spec.model import Spec


def required_rho(spec: Spec, rho: float | None = None) -> float:
    """The requirement's margin: ``rho`` when given, else the spec's ``require rho R``.

    Raises:
        UsageError: neither states one (the message names both ways to state it).
    """
    if rho is not None:
        return rho
    if spec.rho is not None:
        return spec.rho
    where = f'"{spec.filename}"' if spec.filename else "the spec"
    raise UsageError(
        f"No requirement stated: training makes P(robustness >= rho) >= beta hold, and "
        f"{where} states no rho. Give it with {arg('rho', 'R')} (e.g. {arg('rho', 0.3)}; "
        f'"stlsynth check" reports the most robustness any trajectory can have), or add '
        f'the line "require rho R" to the spec.')
