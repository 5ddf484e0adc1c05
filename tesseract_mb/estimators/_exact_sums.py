"""Scatter-sums whose value does not depend on the order of the additions.

`group_observations` sums rewards per (s, u) with ``np.bincount``, which adds in sample
order: grouping a log in chunks and merging (`merge_observations`) adds the same numbers in
another order, and the last bits differ. A CP fit stopped at a tolerance turns such a
difference into ~1e-8 differences of the model. So the grouped float sums are kept as
double-doubles (value, residual): each value is the exact sum rounded once, whatever the
order, and a merge adds double-doubles (exactly, but for sums that cancel across the parts,
whose own residuals were rounded: see `add_double_doubles`).

Exactness comes from error-free splitting (Rump, Ogita & Oishi, "Accurate floating-point
summation", SIAM J. Sci. Comput. 31, 2008, ExtractVector): with sigma a power of two at least
2 n max|x|, q = fl((sigma + x) - sigma) is an exact high part of x, a multiple of
2^-52 sigma, and any sum of n such parts is exact in float64 (so ``np.bincount`` of them is,
in any order); x - q is exact too and at most 2^-53 sigma. Extraction goes on, per bin, until
what is left is below 2^-80 of the bin's sum (three levels for values of one magnitude), so
the leftover's rounded sum is far below the last bit of the bin's value. numpy has no
compensated or exact bincount; this fills that gap.

Limits: values within 2^(bitlen(n) + 2) of the float range (about 1e300 for 10^7 values;
squared rewards of |r| >~ 1e150) leave no room for sigma, and what is left when one
appears is summed plainly, in sample order; a sum that overflows is NaN.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: A bin is settled when what is left to add in it is below 2^-_SETTLE of its sum so far.
_SETTLE = 80
#: Extractions at most (float64 spans 2^-1074..2^1024; a level takes 52 - bitlen(n) bits).
_MAX_LEVELS = 64


def _two_sum(
    a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(s, e) with s = fl(a + b) and s + e = a + b exactly (Knuth's TwoSum)."""
    s = a + b
    bb = s - a
    e = (a - (s - bb)) + (b - bb)
    return s, e


class Bins:
    """Which bins of an index hold one entry and which several: computed once and shared by
    every sum over the same index (a grouping's or a merge's fields)."""

    def __init__(self, index: NDArray[np.int64], size: int) -> None:
        idx = np.asarray(index, dtype=np.int64)
        counts = np.bincount(idx, minlength=size)
        self.size = size
        self.one = counts[idx] == 1
        self.at = idx[self.one]
        many = counts > 1
        self.many = np.flatnonzero(many)
        self.local = (np.cumsum(many) - 1)[idx[~self.one]] if self.many.size else idx[:0]


def exact_bincount(
    index: NDArray[np.int64],
    values: NDArray[np.float64],
    size: int,
    *,
    bins: Bins | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-bin sums of ``values`` as (value, residual) double-doubles, order-independent.

    ``value`` is the exact sum of each bin rounded to float64 (barring exact sums within
    ~2^-100 of their size of a rounding tie), ``residual`` what rounding left. A bin holding
    a NaN or an infinity is NaN (residual 0). ``bins`` (`Bins` of ``index``) may be given
    when several sums share one index.

    A bin of one value is that value (residual 0). The others are summed by levels: each
    extracts the high parts of the values still to add at a sigma of their own maximum; a
    bin leaves once what remains in it cannot move its sum by 2^-80 of itself (so bins whose
    values are far smaller than other bins' get levels of their own, and an exact
    cancellation to zero leaves nothing to add). Typical data take three levels.
    """
    x = np.asarray(values, dtype=float)
    return _by_multiplicity(bins or Bins(index, size), x, None)


def _by_multiplicity(
    b: Bins, x: NDArray[np.float64], res: NDArray[np.float64] | None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bins of one entry copied (a value, or a double-double value + residual, is its own
    exact sum), the bins of several summed by `_levels` on a compacted index: sparse
    groupings and their merges are mostly such singletons."""
    value = np.zeros(b.size)
    residual = np.zeros(b.size)
    value[b.at] = x[b.one] + 0.0  # + 0.0: a -0.0 is summed to +0.0, as by _levels
    if res is not None:
        residual[b.at] = res[b.one]
    bad = b.at[~np.isfinite(value[b.at])]
    value[bad], residual[bad] = np.nan, 0.0
    if b.many.size:
        local, rest = b.local, x[~b.one]
        if res is not None:
            local, rest = np.concatenate([local, local]), np.concatenate([rest, res[~b.one]])
        value[b.many], residual[b.many] = _levels(local, rest, b.many.size)
    return value, residual


def _levels(
    idx: NDArray[np.int64], x: NDArray[np.float64], size: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`exact_bincount` by extraction levels (see the module docstring)."""
    index = idx
    finite = np.isfinite(x)
    all_finite = bool(finite.all())
    if not all_finite:
        x = np.where(finite, x, 0.0)
    hi = np.zeros(size)
    lo = np.zeros(size)
    leftover = np.zeros(size)
    for _ in range(_MAX_LEVELS):
        if x.size == 0:
            break
        top = float(np.max(np.abs(x)))
        with np.errstate(over="ignore"):  # inf sigma: handled below
            sigma = np.ldexp(1.0, int(np.frexp(top)[1]) + int(x.size).bit_length() + 1)
        if top == 0.0 or not np.isfinite(sigma):  # nothing left / |x| near the float limit
            break
        q = (sigma + x) - sigma
        x = x - q
        part = np.bincount(idx, weights=q, minlength=size)  # exact: see the module
        hi, e = _two_sum(hi, part)
        lo += e
        # What is left in bin b is at most count_b * 2^-53 sigma: settled below 2^-80 |hi_b|.
        left = np.bincount(idx, minlength=size) * np.ldexp(sigma, -53)
        open_bin = left > np.ldexp(np.abs(hi), -_SETTLE)
        keep = open_bin[idx] & (x != 0.0)
        if not keep.all():
            leftover += np.bincount(idx[~keep], weights=x[~keep], minlength=size)
            x, idx = x[keep], idx[keep]
    if x.size:
        leftover += np.bincount(idx, weights=x, minlength=size)
    with np.errstate(over="ignore", invalid="ignore"):  # a sum past the float range
        value, residual = _two_sum(hi, lo + leftover)
    overflow = ~np.isfinite(value)
    value[overflow], residual[overflow] = np.nan, 0.0
    if not all_finite:
        bad = np.bincount(index, weights=(~finite).astype(float), minlength=size) > 0
        value[bad] = np.nan
        residual[bad] = 0.0
    return value, residual


def add_double_doubles(
    index: NDArray[np.int64],
    values: NDArray[np.float64],
    residuals: NDArray[np.float64],
    size: int,
    *,
    bins: Bins | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-bin sums of double-doubles (values[i] + residuals[i]), as double-doubles: the
    exact sum of all 2 len(values) floats, rounded once. Equal to summing the parts' samples
    at once unless the parts' sums cancel (their residuals are themselves rounded, to
    2^-53 of a residual)."""
    x, res = np.asarray(values, dtype=float), np.asarray(residuals, dtype=float)
    return _by_multiplicity(bins or Bins(index, size), x, res)
