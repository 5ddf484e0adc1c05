"""Order-free scatter-sums (estimators._exact_sums): the exact sum rounded once, however the
additions are ordered or split, checked against exact rational arithmetic."""

from __future__ import annotations

from fractions import Fraction
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tesseract_mb.estimators._exact_sums import add_double_doubles, exact_bincount

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=64)


def _fraction_sums(index: np.ndarray, values: np.ndarray, size: int) -> list[Fraction]:
    out = [Fraction(0)] * size
    for i, v in zip(index.tolist(), values.tolist(), strict=True):
        out[i] += Fraction(v)
    return out


@st.composite
def scatter(draw: st.DrawFn, signs: tuple[float, ...] = (1.0, -1.0)) -> tuple[Any, Any, int]:
    size = draw(st.integers(1, 5))
    n = draw(st.integers(0, 60))
    values = draw(arrays(np.float64, n, elements=finite))
    # Values of very different magnitudes, and exact cancellations, are the hard cases.
    scale = draw(arrays(np.float64, n, elements=st.sampled_from([1.0, 1e-12, 1e12, 1e-200])))
    sign = draw(arrays(np.float64, n, elements=st.sampled_from(signs)))
    index = draw(arrays(np.int64, n, elements=st.integers(0, size - 1)))
    return index, np.abs(values) * scale * sign, size


@settings(max_examples=150, deadline=None)
@given(scatter())
def test_value_is_the_exact_sum_rounded_once(case: tuple[np.ndarray, np.ndarray, int]) -> None:
    index, values, size = case
    value, residual = exact_bincount(index, values, size)
    for got, res, want in zip(value, residual, _fraction_sums(index, values, size), strict=True):
        if got != float(want):  # Fraction -> float rounds to nearest
            # Allowed only at a rounding tie broken below 2^-100 of the sum (documented).
            tie = (Fraction(got) + Fraction(float(want))) / 2
            assert abs(want - tie) <= abs(want) * Fraction(1, 2**100), (got, float(want))
        # The residual carries what rounding left, to far below the value's last bit.
        assert abs(Fraction(got) + Fraction(res) - want) <= abs(want) * Fraction(1, 2**100)


def _in_parts(index: Any, values: Any, size: int, cut: int) -> Any:
    """The sums of values[:cut] and values[cut:], then their double-doubles added."""
    a = exact_bincount(index[:cut], values[:cut], size)
    b = exact_bincount(index[cut:], values[cut:], size)
    bins = np.r_[np.arange(size), np.arange(size)]
    return add_double_doubles(bins, np.r_[a[0], b[0]], np.r_[a[1], b[1]], size), a, b


@settings(max_examples=100, deadline=None)
@given(scatter())
def test_order_does_not_change_the_sums(case: tuple[Any, Any, int]) -> None:
    index, values, size = case
    whole = exact_bincount(index, values, size)
    order = np.random.default_rng(len(values)).permutation(len(values))
    shuffled = exact_bincount(index[order], values[order], size)
    np.testing.assert_array_equal(whole[0], shuffled[0])


@settings(max_examples=100, deadline=None)
@given(scatter(signs=(1.0,)), st.floats(0, 1))
def test_partition_does_not_change_sums_of_one_sign(case: tuple[Any, Any, int], at: float) -> None:
    # Counts, 1/pi and r^2 are of one sign: summed in parts, their values are bit-for-bit
    # those of one sum.
    index, values, size = case
    whole = exact_bincount(index, values, size)
    (merged, _, _) = _in_parts(index, values, size, int(at * len(values)))
    np.testing.assert_array_equal(merged[0], whole[0])


@settings(max_examples=100, deadline=None)
@given(scatter(), st.floats(0, 1))
def test_partition_of_signed_sums_is_exact_to_the_parts_residuals(
    case: tuple[Any, Any, int], at: float
) -> None:
    # Signed sums whose parts cancel can differ from one sum by the rounding of the parts'
    # residuals: at most 2^-100 of the parts' sizes beyond the last bit of the sum.
    index, values, size = case
    want = _fraction_sums(index, values, size)
    (merged, a, b) = _in_parts(index, values, size, int(at * len(values)))
    for i in range(size):
        err = abs(Fraction(merged[0][i]) - want[i])
        bound = abs(want[i]) * Fraction(1, 2**52) + (abs(a[0][i]) + abs(b[0][i])) * 2.0**-100
        assert err <= bound, (merged[0][i], float(want[i]))


def test_plain_bincount_is_order_dependent_where_this_is_not() -> None:
    # The failure this module exists for: np.bincount adds in sample order.
    rng = np.random.default_rng(0)
    values = rng.normal(size=20_000) * 10.0 ** rng.integers(-8, 8, 20_000)
    index = np.zeros(20_000, dtype=np.int64)
    order = rng.permutation(20_000)
    plain = np.bincount(index, values, 1)[0], np.bincount(index[order], values[order], 1)[0]
    assert plain[0] != plain[1]
    exact = exact_bincount(index, values, 1)[0], exact_bincount(index[order], values[order], 1)[0]
    assert exact[0] == exact[1] == float(sum(map(Fraction, values.tolist())))


def test_nan_and_empty_bins() -> None:
    value, residual = exact_bincount(np.array([0, 0, 2]), np.array([1.0, np.nan, 3.0]), 4)
    assert np.isnan(value[0])
    assert residual[0] == 0.0
    np.testing.assert_array_equal(value[1:], [0.0, 3.0, 0.0])
    empty = exact_bincount(np.array([], dtype=np.int64), np.array([]), 3)
    np.testing.assert_array_equal(empty[0], np.zeros(3))
    assert empty[0].dtype == np.float64
    nan_merge = add_double_doubles(
        np.array([0, 0]), np.array([np.nan, 1.0]), np.array([0.0, 0.0]), 1
    )
    assert np.isnan(nan_merge[0][0])


@pytest.mark.parametrize("big", [1e300, -1e307])
def test_values_near_the_float_limit_are_summed(big: float) -> None:
    values = np.array([big, 1.0, -big / 2])
    value, _ = exact_bincount(np.zeros(3, dtype=np.int64), values, 1)
    assert value[0] == pytest.approx(big / 2, rel=1e-15)


def test_a_sum_past_the_float_range_is_nan_without_warnings() -> None:
    # filterwarnings = error: an overflow warning would fail here
    value, residual = exact_bincount(np.array([0, 0, 1]), np.array([1.7e308, 1.7e308, 2.0]), 2)
    assert np.isnan(value[0])
    assert residual[0] == 0.0
    assert (value[1], residual[1]) == (2.0, 0.0)
