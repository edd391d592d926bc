"""The risk statistics core: exact VaR/CVaR from a mergeable top-k accumulator, bounds."""

from __future__ import annotations

import math
import pickle
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from stlsynth.errors import UsageError
from stlsynth.risk import (
    RiskAccumulator,
    StreamingHistogram,
    clopper_pearson,
    exact_sum,
    samples_needed,
    tail_capacity,
    tail_size,
    var_cvar,
    var_upper_rank,
    violation,
)

BETAS = (0.95, 0.98, 0.99, 0.999)


def sort_reference(rob: np.ndarray, beta: float) -> tuple[float, float, int]:
    """VaR, CVaR and tail count of L = -rob straight from the definitions, by a full sort."""
    loss = np.sort(-np.asarray(rob, dtype=np.float64))
    n = loss.size
    j = math.ceil(Fraction(repr(beta)) * n)  # smallest j with #(L <= L_(j)) / N >= beta
    var = float(loss[j - 1])
    tail = loss[loss >= var]
    cvar = float(sum(Fraction(float(v)) for v in tail) / tail.size)
    return var, cvar, int(tail.size)


def accumulate(rob: np.ndarray, chunk: int, capacity: int) -> RiskAccumulator:
    acc = RiskAccumulator(capacity)
    for start in range(0, rob.size, chunk):
        acc.update(rob[start:start + chunk])
    return acc


# -- exact sums ----------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=100, deadline=None)
@given(st.lists(finite, max_size=60))
def test_exact_sum_equals_rational_sum(values):
    got = exact_sum(np.array(values, dtype=np.float64))
    assert Fraction(got, 2**1074) == sum((Fraction(v) for v in values), Fraction(0))


def test_exact_sum_subnormals_and_extremes():
    values = np.array([5e-324, -5e-324, 1e-310, 1.7e308, -1.7e308, 0.0, -0.0,
                       2.2250738585072014e-308, 3.0, -1e-300])
    assert Fraction(exact_sum(values), 2**1074) == sum(Fraction(v) for v in values)


# -- VaR / CVaR against a plain sort (exact equality) --------------------------------------

@settings(max_examples=60, deadline=None)
@given(st.integers(200, 3000), st.integers(0, 2**31), st.sampled_from([0, 1, 2]),
       st.integers(1, 700))
def test_var_cvar_equal_plain_sort(n, seed, decimals, chunk):
    rng = np.random.default_rng(seed)
    rob = rng.normal(size=n)
    if decimals:  # many ties at and around the thresholds
        rob = np.round(rob, decimals)
    betas = (0.5, 0.9, 0.95, 0.99)
    acc = accumulate(rob, chunk, tail_capacity(n, betas, 0.95))
    for res in var_cvar(acc, betas, 0.95):
        var, cvar, count = sort_reference(rob, res.beta)
        assert res.var == var
        assert res.cvar == cvar
        assert res.tail_count == count
        assert res.rob_var == -var and res.rob_cvar == -cvar
        assert res.tail == n - math.ceil(Fraction(repr(res.beta)) * n) + 1


def test_all_ties_cvar_counts_every_sample():
    rob = np.full(1000, 0.25)
    acc = accumulate(rob, 37, tail_capacity(1000, BETAS, 0.95))
    for res in var_cvar(acc, BETAS):
        assert res.var == -0.25 and res.cvar == -0.25 and res.tail_count == 1000


def test_ties_at_threshold_dropped_in_many_prunes():
    # 10 large losses, then thousands of ties exactly at the VaR level, fed in tiny chunks
    rob = np.concatenate([-np.arange(10.0, 20.0), np.full(5000, -1.0), np.zeros(5000)])
    rng = np.random.default_rng(3)
    rng.shuffle(rob)
    acc = accumulate(rob, 13, tail_capacity(rob.size, (0.99,), 0.95))
    (res,) = var_cvar(acc, (0.99,))
    var, cvar, count = sort_reference(rob, 0.99)
    assert (res.var, res.cvar, res.tail_count) == (var, cvar, count) == (1.0, cvar, 5010)


def test_beta_uses_decimal_not_binary_value():
    # 0.07 is 0.0700000000000000067 in binary; ceil(0.07 * 100) must be 7, not 8
    assert tail_size(100, 0.07) == 94
    assert tail_size(100, 0.95) == 6
    assert tail_size(1000, 0.999) == 2


# -- closed forms --------------------------------------------------------------------------

def _cvar_sd(tail: np.ndarray, var: float, cvar: float, beta: float, n: int) -> float:
    """Asymptotic standard error of the empirical CVaR."""
    return math.sqrt((tail.var() + beta * (cvar - var) ** 2) / ((1 - beta) * n))


@pytest.mark.parametrize("dist", ["uniform", "gauss"])
def test_var_cvar_match_closed_forms(dist):
    n = 1_000_000
    rng = np.random.default_rng(11)
    loss = rng.uniform(size=n) if dist == "uniform" else rng.normal(size=n)
    acc = accumulate(-loss, 200_000, tail_capacity(n, BETAS, 0.95))
    for res in var_cvar(acc, BETAS):
        b = res.beta
        if dist == "uniform":
            q, cv, dens = b, (1 + b) / 2, 1.0
        else:
            q = stats.norm.ppf(b)
            cv, dens = stats.norm.pdf(q) / (1 - b), stats.norm.pdf(q)
        var_sd = math.sqrt(b * (1 - b) / n) / dens
        assert abs(res.var - q) < 5 * var_sd
        tail = loss[loss >= res.var]
        assert abs(res.cvar - cv) < 5 * _cvar_sd(tail, q, cv, b, n)
        assert res.cvar >= res.var


# -- merging and chunking ------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(st.integers(1, 2**31), st.lists(st.integers(0, 4000), min_size=1, max_size=6),
       st.integers(37, 999))
def test_merge_of_parts_equals_one_pass(seed, cuts, chunk):
    rng = np.random.default_rng(seed)
    rob = np.round(rng.standard_cauchy(4000), 1)
    cap = tail_capacity(4000, (0.9, 0.99), 0.9)
    one = accumulate(rob, 4000, cap)
    edges = [0, *sorted(cuts), 4000]
    parts = [accumulate(rob[a:b], chunk, cap) for a, b in zip(edges, edges[1:], strict=False)]
    left = RiskAccumulator.merge_all(parts)
    right = parts[-1]
    for p in reversed(parts[:-1]):
        right = p.merge(right)
    # workers and Ray merge in the order the ranges finish: any order gives the same state
    order = np.random.default_rng(seed).permutation(len(parts))
    finished = RiskAccumulator.merge_all([parts[i] for i in order])
    assert left == one and right == one and finished == one
    assert var_cvar(left, (0.9, 0.99), 0.9) == var_cvar(one, (0.9, 0.99), 0.9)
    assert left.mean() == one.mean() == float(sum(Fraction(v) for v in rob) / 4000)


def test_chunk_size_does_not_change_answer():
    rng = np.random.default_rng(5)
    rob = rng.normal(size=50_000).astype(np.float32).astype(np.float64)
    cap = tail_capacity(rob.size, BETAS, 0.95)
    results = {c: accumulate(rob, c, cap) for c in (1_000, 4_093, 50_000)}
    base = results[50_000]
    for acc in results.values():
        assert acc == base
        assert var_cvar(acc, BETAS) == var_cvar(base, BETAS)


def test_pickle_roundtrip_keeps_state():
    rob = np.random.default_rng(0).normal(size=3000)
    acc = accumulate(rob, 100, tail_capacity(3000, BETAS[:2], 0.95))
    assert pickle.loads(pickle.dumps(acc)) == acc


def test_merge_rejects_different_capacity():
    with pytest.raises(UsageError, match="capacity"):
        RiskAccumulator(10).merge(RiskAccumulator(11))


def test_memory_stays_bounded():
    acc = RiskAccumulator(100)
    rng = np.random.default_rng(0)
    for _ in range(50):
        acc.update(rng.normal(size=1000))
        assert acc._buffered <= 2 * acc.capacity + 1000


# -- the upper confidence bound on VaR -----------------------------------------------------

def test_var_upper_rank_is_the_largest_valid_rank():
    for n, beta, conf in [(1000, 0.95, 0.95), (200, 0.9, 0.9), (10**6, 0.999, 0.99),
                          (50, 0.5, 0.3)]:
        m = var_upper_rank(n, beta, conf)
        p, delta = 1 - beta, 1 - conf
        assert stats.binom.cdf(m - 1, n, p) <= delta + 1e-15
        assert stats.binom.cdf(m, n, p) > delta


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 10**7), st.floats(0.5, 0.9999), st.floats(0.5, 0.999))
def test_var_upper_rank_maximal_for_random_settings(n, beta, conf):
    m = var_upper_rank(n, beta, conf)
    p, delta = float(1 - Fraction(repr(beta))), 1 - conf
    if m is None:
        assert n < samples_needed(beta, conf)
        assert stats.binom.cdf(0, n, p) > delta
    else:
        assert n >= samples_needed(beta, conf)
        # a tie (beta = conf = 0.5, n odd: the cdf is exactly 1/2) may fall either way
        assert stats.binom.cdf(m - 1, n, p) <= delta + 1e-12
        assert m == n or stats.binom.cdf(m, n, p) > delta - 1e-12


def test_samples_needed_is_where_the_bound_starts():
    for beta, conf in [(0.99, 0.95), (0.95, 0.95), (0.999, 0.99), (0.9, 0.5)]:
        n = samples_needed(beta, conf)
        assert n == math.ceil(math.log(1 - conf) / math.log(beta))
        assert var_upper_rank(n, beta, conf) == 1
        assert n == 1 or var_upper_rank(n - 1, beta, conf) is None
    assert samples_needed(0.99, 0.95) == 299


def test_var_upper_bound_covers_true_quantile_at_stated_rate():
    n, beta, conf, reps = 200, 0.9, 0.9, 400
    rng = np.random.default_rng(1234)
    m = var_upper_rank(n, beta, conf)
    exact_cover = 1 - stats.binom.cdf(m - 1, n, 1 - beta)  # for continuous losses
    assert exact_cover >= conf
    cap = tail_capacity(n, (beta,), conf)
    hits = 0
    for _ in range(reps):
        loss = rng.uniform(size=n)  # true VaR_0.9 = 0.9
        (res,) = var_cvar(RiskAccumulator(cap).update(-loss), (beta,), conf)
        assert res.var_upper_rank == m and res.var_upper >= res.var
        assert res.rob_var_bound == -res.var_upper
        hits += res.var_upper >= beta
    sd = math.sqrt(exact_cover * (1 - exact_cover) / reps)
    assert hits / reps >= conf - 3 * sd
    assert abs(hits / reps - exact_cover) < 4 * sd


def test_var_upper_bound_covers_on_discrete_losses():
    # losses uniform on {0..9}: F(8) = 0.9 exactly, so the true VaR_0.9 is 8 (ties everywhere)
    n, beta, conf, reps = 300, 0.9, 0.8, 400
    rng = np.random.default_rng(99)
    cap = tail_capacity(n, (beta,), conf)
    hits = 0
    for _ in range(reps):
        loss = rng.integers(0, 10, size=n).astype(np.float64)
        (res,) = var_cvar(RiskAccumulator(cap).update(-loss), (beta,), conf)
        hits += res.var_upper >= 8
    assert hits / reps >= conf - 3 * math.sqrt(conf * (1 - conf) / reps)


def test_bound_absent_below_samples_needed():
    (res,) = var_cvar(RiskAccumulator(100).update(np.linspace(-1, 1, 100)), (0.99,), 0.95)
    assert res.var_upper is None and res.var_upper_rank is None and res.n_needed == 299
    assert res.rob_var_bound is None


# -- violation probability -----------------------------------------------------------------

def test_clopper_pearson_edges():
    n, conf = 500, 0.95
    d = 1 - conf
    lo, hi = clopper_pearson(0, n, conf)
    assert lo == 0.0 and hi == pytest.approx(1 - (d / 2) ** (1 / n), rel=1e-10)
    lo, hi = clopper_pearson(n, n, conf)
    assert hi == 1.0 and lo == pytest.approx((d / 2) ** (1 / n), rel=1e-10)
    lo, hi = clopper_pearson(37, n, conf)
    assert lo == pytest.approx(stats.beta.ppf(d / 2, 37, n - 37 + 1), rel=1e-9)
    assert hi == pytest.approx(stats.beta.ppf(1 - d / 2, 38, n - 37), rel=1e-9)


def test_violation_counts_strictly_negative():
    rob = np.array([-1.0, -0.0, 0.0, 2.0, -3.0])
    v = violation(RiskAccumulator(5).update(rob), 0.9)
    assert (v.count, v.n, v.p) == (2, 5, 0.4)
    assert v.ci_low < 0.4 < v.ci_high


# -- bad input -----------------------------------------------------------------------------

@pytest.mark.parametrize("beta", [0.0, 1.0, -0.5, 1.5, float("nan"), "x"])
def test_bad_beta(beta):
    with pytest.raises(UsageError, match="beta"):
        tail_size(1000, beta)


def test_too_few_samples_for_beta():
    with pytest.raises(UsageError, match="at least 1000 scenarios"):
        tail_size(999, 0.999)
    assert tail_size(1000, 0.999) == 2


@pytest.mark.parametrize("conf", [0.0, 1.0, 2.0, float("nan")])
def test_bad_confidence(conf):
    with pytest.raises(UsageError, match="confidence"):
        var_upper_rank(1000, 0.9, conf)


def test_nonfinite_robustness_is_refused():
    acc = RiskAccumulator(10).update(np.array([0.1, np.nan, 0.3, np.inf]))
    assert acc.n_nonfinite == 2 and acc.n == 2
    with pytest.raises(UsageError, match="NaN or infinite"):
        var_cvar(acc, (0.5,))


def test_capacity_too_small_is_refused():
    acc = RiskAccumulator(5).update(np.linspace(0, 1, 1000))
    with pytest.raises(UsageError, match="tail_capacity"):
        var_cvar(acc, (0.95,))


# -- histogram -----------------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31), st.integers(1, 6), st.floats(1e-6, 1e4))
def test_histogram_parts_merge_exactly(seed, n_parts, scale):
    rng = np.random.default_rng(seed)
    rob = rng.normal(size=3000) * scale + rng.normal() * scale * 3
    whole = StreamingHistogram()
    whole.add(rob, float(rob.min()), float(rob.max()))
    parts = np.array_split(rob, n_parts)
    merged, lo, hi = StreamingHistogram(), math.inf, -math.inf
    for part in parts:
        h = StreamingHistogram()
        h.add(part, float(part.min()), float(part.max()))
        lo, hi = min(lo, float(part.min())), max(hi, float(part.max()))
        merged = merged.merged(h, lo, hi)
    assert (merged.exponent, merged.lo_index) == (whole.exponent, whole.lo_index)
    assert np.array_equal(merged.counts, whole.counts)
    assert whole.counts.sum() == rob.size and whole.counts.size <= 1024
    edges = whole.edges()
    assert edges[0] <= rob.min() and rob.max() < edges[-1]
    expect, _ = np.histogram(rob, bins=edges)
    assert np.array_equal(expect, whole.counts)


def test_histogram_of_constant_values():
    h = StreamingHistogram()
    h.add(np.full(10, 0.7), 0.7, 0.7)
    assert h.counts.tolist() == [10]


@pytest.mark.parametrize("values", [[1.7e308, -1.7e308, 0.0], [1e300, 1e300], [5e-324, 0.0],
                                    [-1e-20, 1e-20, 3e-21]])
def test_histogram_extreme_values(values):
    v = np.array(values)
    h = StreamingHistogram()
    h.add(v, float(v.min()), float(v.max()))
    assert h.counts.sum() == v.size and 1 <= h.counts.size <= 1024
    edges = h.edges()
    assert edges[0] <= v.min() and v.max() < edges[-1] or edges[-1] == np.inf
