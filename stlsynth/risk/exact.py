"""Exact arithmetic: sums of float64 values as integers, beta as the decimal it was written
as. Means built from these are the correctly rounded float64 of the true mean, whatever
order the samples came in."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

# Every finite float64 is an integer multiple of 2**-1074; exact sums are Python ints in
# these units.
_SUM_SHIFT = 1074
_SUB_CHUNK = 1 << 24  # per bincount: sum < 2**24 * 2**27 = 2**51, exact in float64
_LOW_BITS = 26
_LOW_MASK = (1 << _LOW_BITS) - 1
_FRAC_MASK = (1 << 52) - 1

def exact_sum(values: np.ndarray) -> int:
    """The exact sum of finite float64 ``values[...]``, as an int in units of ``2**-1074``.

    Each value is read from its bits as ``sign * M * 2**(E - 1075)`` (integer mantissa
    ``M < 2**53``); mantissas are summed per (sign, exponent) in a 27-bit and a 26-bit half
    with float64 ``bincount`` (exact: every partial sum is an integer below ``2**53``), and
    the at most 4096 partial sums are combined as Python ints.
    """
    x = np.ascontiguousarray(values, dtype=np.float64).ravel()
    total = 0
    for start in range(0, x.size, _SUB_CHUNK):
        bits = x[start:start + _SUB_CHUNK].view(np.int64)
        key = (bits >> 52) & 0xFFF  # sign bit * 2048 + biased exponent
        frac = bits & _FRAC_MASK
        count = np.bincount(key, minlength=4096)
        s_hi = np.bincount(key, weights=(frac >> _LOW_BITS).astype(np.float64), minlength=4096)
        s_lo = np.bincount(key, weights=(frac & _LOW_MASK).astype(np.float64), minlength=4096)
        for j in np.flatnonzero(count):
            biased = int(j) & 0x7FF
            mant = (int(s_hi[j]) << _LOW_BITS) + int(s_lo[j])
            if biased:  # normal numbers carry the implicit leading bit
                mant += int(count[j]) << 52
            part = mant << (max(biased, 1) - 1)  # subnormals share exponent 1's scale
            total += -part if j >= 2048 else part
    return total


def _scaled_to_float(scaled: int, count: int = 1) -> float:
    """``scaled * 2**-1074 / count``, correctly rounded to float64."""
    return scaled / (count << _SUM_SHIFT)


def _exact_beta(beta: float) -> Fraction:
    """``beta`` as the decimal it was written as (shortest repr), exactly."""
    return Fraction(repr(float(beta)))
