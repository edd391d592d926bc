"""Checks of the arguments of :func:`~stlsynth.risk.estimate.estimate_risk`, on top of the
shared ones in :mod:`stlsynth.checks`. Messages name the keyword arguments (``n``,
``chunk``, ``workers``, ...) with :func:`stlsynth.errors.arg`, so the CLI shows its flags."""

from __future__ import annotations

from typing import Any

from stlsynth import checks
from stlsynth.errors import UsageError, arg

#: The most scenarios one run may have: 2**53, the largest count float64 holds exactly.
#: The binomial quantiles and intervals (scipy) compute in float64, so beyond it they would
#: no longer count scenarios exactly (and scipy's quantile search stops terminating).
MAX_SCENARIOS = 2**53


def parse_count(value: Any, what: str = "n") -> int:
    """A count in ``[1, MAX_SCENARIOS]`` from an int, an integral float or a string such as
    ``"1e6"`` or ``"1_000_000"`` (:func:`stlsynth.checks.check_count`); :class:`UsageError`
    naming keyword ``what`` for 1.5, 0, negatives, junk or more than 2**53."""
    n = checks.check_count(value, arg(what), minimum=1)
    if n > MAX_SCENARIOS:
        raise UsageError(f"{arg(what)} must be at most 2**53 = {MAX_SCENARIOS:,} (about 9e15); "
                         f"got {value!r}. Beyond that the binomial bounds, computed in "
                         "float64, no longer count scenarios exactly. Split the run into "
                         "several seeds instead.")
    return n


def check_workers(workers: Any, what: str = "workers") -> int:
    """A worker count >= 1, else :class:`UsageError` naming keyword ``what``."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UsageError(f"{arg(what)} must be a whole number >= 1; got {workers!r}.")
    return workers


def check_seed(seed: Any) -> int:
    """A scenario seed (:func:`stlsynth.checks.check_seed`, naming keyword ``seed``)."""
    return checks.check_seed(seed, arg("seed"))


def parse_dtype(dtype: Any) -> Any:
    """``"float32"``/``"float64"`` (or the torch dtype) as a torch dtype
    (:func:`stlsynth.checks.parse_dtype`, naming keyword ``dtype``)."""
    return checks.parse_dtype(dtype, arg("dtype"))
