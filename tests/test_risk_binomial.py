"""The binomial tails of risk/bounds.py, computed without scipy.stats (issue 31 item 10),
against scipy.stats: the same ranks, the same sample counts, the same intervals."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from stlsynth.risk import bounds
from stlsynth.risk.bounds import clopper_pearson, samples_needed, var_upper_rank

stats = pytest.importorskip("scipy.stats")


def _scipy_rank(n, beta, confidence):
    """The rank by scipy.stats' binomial cdf (what var_upper_rank computed before)."""
    delta, p = 1.0 - confidence, 1.0 - beta
    m = 0
    lo, hi = 0, n  # the largest m with cdf(m - 1) <= delta, by bisection
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if stats.binom.cdf(mid - 1, n, p) <= delta:
            lo = mid
        else:
            hi = mid - 1
    m = lo
    return m if m >= 1 else None


@pytest.mark.parametrize("n", [1, 59, 299, 300, 1000, 4096, 10_000, 123_457, 10**6, 3 * 10**6])
@pytest.mark.parametrize("beta", [0.5, 0.9, 0.95, 0.99, 0.999, 0.9999])
@pytest.mark.parametrize("confidence", [0.8, 0.9, 0.95, 0.99])
def test_var_upper_rank_matches_scipy(n, beta, confidence):
    assert var_upper_rank(n, beta, confidence) == _scipy_rank(n, beta, confidence)


@pytest.mark.parametrize("beta", [0.5, 0.9, 0.95, 0.99, 0.999, 0.9999, 0.99999])
@pytest.mark.parametrize("confidence", [0.5, 0.9, 0.95, 0.99, 0.999])
def test_samples_needed_matches_scipy(beta, confidence):
    n = samples_needed(beta, confidence)
    assert stats.binom.cdf(0, n, 1 - beta) <= 1 - confidence
    assert n == 1 or stats.binom.cdf(0, n - 1, 1 - beta) > 1 - confidence


@pytest.mark.parametrize("n", [1, 10, 500, 10_000, 10**6])
@pytest.mark.parametrize("frac", [0.0, 1e-5, 0.003, 0.2, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.999])
def test_clopper_pearson_solves_its_equations(n, frac, confidence):
    k = round(frac * n)
    half = (1 - confidence) / 2
    lo, hi = clopper_pearson(k, n, confidence)
    # the defining equations, by scipy's (forward, accurate) binomial tails
    if k > 0:
        assert stats.binom.sf(k - 1, n, lo) == pytest.approx(half, rel=1e-9)
    else:
        assert lo == 0.0
    if k < n:
        assert stats.binom.cdf(k, n, hi) == pytest.approx(half, rel=1e-9)
    else:
        assert hi == 1.0
    # and binomtest's interval (whose inverse is looser: about 1e-8 at n = 1e6)
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    assert (lo, hi) == pytest.approx((ci.low, ci.high), rel=1e-7)


@pytest.mark.parametrize("n, p", [(10**4, 0.5), (10**5, 1e-3), (10**6, 1e-5), (10**7, 0.01),
                                  (7, 0.3), (10**6, 0.999)])
def test_binomial_cdf_matches_scipy(n, p):
    s = math.sqrt(n * p * (1 - p))
    for z in (-4, -2, -1, 0, 1, 2, 4):
        k = min(max(int(n * p + z * s), 0), n - 1)
        want = stats.binom.cdf(k, n, p)
        assert bounds._binom_cdf(k, n, p) == pytest.approx(want, rel=1e-9, abs=1e-300)


def test_beyond_the_fast_limit_scipy_special_answers():
    n = 3 * bounds.FAST_LIMIT
    assert var_upper_rank(n, 0.99, 0.95) == _scipy_rank(n, 0.99, 0.95)


def test_the_risk_bounds_import_no_scipy():
    code = ("import sys; from stlsynth.risk.bounds import tail_capacity, clopper_pearson; "
            "tail_capacity(10**6, [0.9, 0.99], 0.95); clopper_pearson(3, 10**6, 0.95); "
            "print(sorted(m for m in sys.modules if m.startswith('scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_local_workers_fork_on_the_linux_cpu_and_spawn_for_cuda():
    from stlsynth.risk.workers import start_method

    assert start_method("cuda:0") == "spawn"
    assert start_method("cpu") == ("fork" if sys.platform == "linux" else "spawn")
