"""The checks of a CP-ALS problem's inputs (`_check_problem`, shared with lm.py and the
completion solvers' constraints), a piece of `PIECE_ROWS` rows at a time.

Used by `tesseract_mb.estimators.als` (which re-exports them) and lm.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._paged import Arena
from .._validation import MAX_RANK, SHAPE, Checked, Int, as_real, check_index_rows
from . import _als_problem

__all__ = [
    "MAX_ABS_VALUE",
    "PROBLEM_CONSTRAINTS",
    "_check_problem",
    "_check_simplex",
    "abs_max",
]

#: Largest |value| a fit accepts: sums of squares over 10^10 samples stay finite (1e144^2 *
#: 1e10 < 1.8e308), and no reward or probability comes near it.
MAX_ABS_VALUE = 1e144

#: The constraints of a completion problem's parameters (coords, values, shape, rank, counts),
#: shared by the solvers' `validate_params` declarations; `_check_problem` checks them.
PROBLEM_CONSTRAINTS: dict[str, Any] = dict(
    coords=Checked("an int array (m, n) of entries inside shape"),
    values=Checked("m finite values, shape (m,) or (m, d)"),
    shape=SHAPE,
    rank=Int(1, MAX_RANK),
    counts=Checked("m finite non-negative weights, not all zero, or None"),
)


def _check_problem(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    counts: ArrayLike | None,
    func: str = "fit_cp_als",
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], bool]:
    """Validated (coords, values as (m, d), counts, whether values had a trailing mode);
    errors name ``func`` (the completion solvers share this check).

    The entries are checked `PIECE_ROWS` rows at a time, and the pages of inputs on an
    arena (`paged_inputs`) handed back as it goes: no temporaries as large as the inputs,
    nor their whole files brought into memory."""
    idx = _check_coords(coords, shape, func)
    m = idx.shape[0]
    y = as_real(values, "values", func)
    trailing = y.ndim == 2
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2 or y.shape[0] != m:
        raise ValueError(
            f"The 'values' parameter of {func} must have shape ({m},) or ({m}, d). "
            f"Got {np.shape(values)}."
        )
    c = np.ones(m) if counts is None else as_real(counts, "counts", func)
    if c.shape != (m,):
        raise ValueError(_counts_error(m, func))
    largest, weight = 0.0, 0.0
    rows = _als_problem.PIECE_ROWS  # read when called: tests cut problems smaller
    for lo in range(0, m, rows):
        part, cp = y[lo : lo + rows], c[lo : lo + rows]
        if not np.all(np.isfinite(part)):
            raise ValueError(f"The 'values' parameter of {func} contains NaN or infinity.")
        if not np.all(np.isfinite(cp)) or cp.min() < 0:
            raise ValueError(_counts_error(m, func))
        largest, weight = max(largest, abs_max(part)), weight + float(cp.sum())
        Arena.release(part, cp)  # if paged
    if largest > MAX_ABS_VALUE:
        raise ValueError(
            f"The 'values' parameter of {func} must lie in [-{MAX_ABS_VALUE:.0e}, "
            f"{MAX_ABS_VALUE:.0e}] (their squares, summed over the samples, enter the normal "
            f"equations). Got {largest:.3g}; rescale them."
        )
    if not weight > 0:
        raise ValueError(_counts_error(m, func))
    return idx, y, c, trailing


def _counts_error(m: int, func: str) -> str:
    return (
        f"The 'counts' parameter of {func} must be {m} finite non-negative weights, not all zero."
    )


def _check_coords(coords: ArrayLike, shape: tuple[int, ...], func: str) -> NDArray[np.int64]:
    """`check_index_rows` of the coords; an int64 array of more than one piece is checked
    (and its pages on an arena handed back) a piece at a time, and returned as it is."""
    whole = not isinstance(coords, np.ndarray) or coords.dtype != np.int64 or coords.ndim != 2
    rows = _als_problem.PIECE_ROWS
    if whole or coords.shape[0] <= rows:
        return check_index_rows(coords, shape, "coords", func, min_rows=1)
    for lo in range(0, coords.shape[0], rows):
        check_index_rows(coords[lo : lo + rows], shape, "coords", func)
        Arena.release(coords[lo : lo + rows])
    return coords


def abs_max(a: NDArray[np.float64]) -> float:
    """max |a| (0 for no entries), without an |a| temporary as large as ``a``."""
    return max(abs(float(a.max())), abs(float(a.min()))) if a.size else 0.0


def _check_simplex(y: NDArray[np.float64], simplex_rows: bool, trailing: bool) -> None:
    if simplex_rows and not trailing:
        raise ValueError("simplex_rows=True needs values of shape (m, d) with a trailing mode.")
    if not simplex_rows:
        return
    rows = _als_problem.PIECE_ROWS
    for lo in range(0, y.shape[0], rows):  # a piece at a time, as _check_problem
        part = y[lo : lo + rows]
        if np.abs(part.sum(axis=1) - 1.0).max() > 1e-9:
            raise ValueError(
                "simplex_rows=True needs every observed row of 'values' to sum to one."
            )
        Arena.release(part)  # if paged
