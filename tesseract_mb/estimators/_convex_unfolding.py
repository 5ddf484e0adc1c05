"""Unfoldings of `tesseract_mb.estimators.convex`: the square split, index maps, CP unfoldings.

The data layout of Square Deal: which modes index the rows of the most square unfolding,
where a joint action lands in it (and back), and a CP tensor's unfolding from its factors.
Used by the solvers, the results and the fits of Square Deal; re-exported by ``convex``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import tensorly as tl
from numpy.typing import ArrayLike, NDArray

from .._validation import check_index_rows, check_int
from ..cp import CPTensor, as_cp, check_dense_size, cp_shape

__all__ = [
    "DEFAULT_MAX_ENTRIES",
    "cp_unfolding",
    "square_unfolding_split",
    "unfolding_coords",
    "unfolding_index",
    "unfolding_shape",
]

#: Default size guard for the dense unfolding of Soft-Impute (one SVD per iteration).
DEFAULT_MAX_ENTRIES = 10**6


# ---------------------------------------------------------------------- unfolding helpers
def _check_shape(shape: Any, func: str) -> tuple[int, ...]:
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Sequence | np.ndarray):
        raise TypeError(
            f"The 'shape' parameter of {func} must be a sequence of ints >= 1. "
            f"Got {shape!r} instead."
        )
    out = tuple(check_int(s, "shape", low=1, func=func) for s in shape)
    if len(out) < 2:
        raise ValueError(
            f"The 'shape' parameter of {func} must have at least 2 modes (an unfolding needs "
            f"row and column modes). Got {out} instead."
        )
    return out


def square_unfolding_split(shape: Sequence[int]) -> int:
    """The split j of the most square unfolding: modes ``0..j-1`` index rows, ``j..n-1`` columns.

    j in [1, n-1] minimises ``max(rows, cols)`` (the product is fixed, so this is the most
    square), with ties going to the smaller j (the wider matrix).

    Parameters
    ----------
    shape : sequence of int >= 1, length n >= 2

    Returns
    -------
    int

    Examples
    --------
    >>> square_unfolding_split((10, 10, 10, 10, 10)), square_unfolding_split((4, 4, 4, 4))
    (2, 2)
    """
    shape = _check_shape(shape, "square_unfolding_split")
    best, best_j = None, 1
    for j in range(1, len(shape)):
        size = max(math.prod(shape[:j]), math.prod(shape[j:]))
        if best is None or size < best:
            best, best_j = size, j
    return best_j


def _check_split(split: int | None, shape: tuple[int, ...], func: str) -> int:
    if split is None:
        return square_unfolding_split(shape)
    return check_int(split, "split", low=1, high=len(shape) - 1, func=func)


def unfolding_shape(shape: Sequence[int], split: int | None = None) -> tuple[int, int]:
    """``(prod(shape[:split]), prod(shape[split:]))``; ``split=None`` is the square split."""
    f = "unfolding_shape"
    shape = _check_shape(shape, f)
    j = _check_split(split, shape, f)
    return math.prod(shape[:j]), math.prod(shape[j:])


def _check_index_range(rows: int, cols: int, func: str) -> None:
    if rows * cols >= 2**63:
        raise ValueError(
            f"{func}: the unfolding ({rows} x {cols}) has more entries than an int64 index "
            "can address."
        )


def unfolding_index(
    coords: ArrayLike, shape: Sequence[int], split: int | None = None
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Row and column of joint actions ``coords`` (m, n) in the unfolding at ``split``.

    ``row = ravel_multi_index(u[:split], shape[:split])`` and
    ``col = ravel_multi_index(u[split:], shape[split:])``, which is where
    ``np.reshape(X, (rows, cols))`` (C order) puts ``X[u]``.

    Examples
    --------
    >>> r, c = unfolding_index([[1, 2, 3, 0]], (4, 4, 4, 4))
    >>> int(r[0]), int(c[0])
    (6, 12)
    """
    f = "unfolding_index"
    shape = _check_shape(shape, f)
    j = _check_split(split, shape, f)
    rows, cols = math.prod(shape[:j]), math.prod(shape[j:])
    _check_index_range(rows, cols, f)
    idx = check_index_rows(coords, shape, "coords", f)
    if idx.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    r = np.ravel_multi_index(tuple(idx[:, :j].T), shape[:j]).astype(np.int64)
    c = np.ravel_multi_index(tuple(idx[:, j:].T), shape[j:]).astype(np.int64)
    return r, c


def unfolding_coords(
    rows: ArrayLike, cols: ArrayLike, shape: Sequence[int], split: int | None = None
) -> NDArray[np.int64]:
    """Inverse of `unfolding_index`: the joint actions (m, n) at unfolding (row, col)."""
    f = "unfolding_coords"
    shape = _check_shape(shape, f)
    j = _check_split(split, shape, f)
    n_rows, n_cols = math.prod(shape[:j]), math.prod(shape[j:])
    _check_index_range(n_rows, n_cols, f)
    r = np.asarray(rows)
    c = np.asarray(cols)
    for name, arr, size in (("rows", r, n_rows), ("cols", c, n_cols)):
        if arr.ndim != 1 or (arr.size and not np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(
                f"The {name!r} parameter of {f} must be a 1-d integer array. "
                f"Got {arr.dtype} array of shape {arr.shape} instead."
            )
        if arr.size and (arr.min() < 0 or arr.max() >= size):
            raise ValueError(
                f"The {name!r} parameter of {f} must lie in [0, {size - 1}]. "
                f"Got values in [{arr.min()}, {arr.max()}] instead."
            )
    if r.shape != c.shape:
        raise ValueError(f"'rows' and 'cols' of {f} must have equal lengths: {r.size} != {c.size}.")
    head = np.stack(np.unravel_index(r, shape[:j]), axis=1) if r.size else np.zeros((0, j))
    tail = np.stack(np.unravel_index(c, shape[j:]), axis=1) if c.size else np.zeros((0, 0))
    return np.concatenate([head, tail.reshape(r.size, -1)], axis=1).astype(np.int64)


def _khatri_rao(factors: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    """Row-wise Kronecker product, row ``ravel_multi_index(i, sizes)`` (first factor slowest)."""
    if len(factors) == 1:
        return np.asarray(factors[0], dtype=float)
    return np.asarray(tl.tenalg.khatri_rao(list(factors)), dtype=float)


def cp_unfolding(
    cp: CPTensor, split: int | None = None, *, max_entries: int | None = DEFAULT_MAX_ENTRIES
) -> NDArray[np.float64]:
    """The unfolding ``T_[j] = KR(A_0..A_{j-1}) diag(w) KR(A_j..A_{n-1})^T`` of a CP tensor.

    ``KR`` is tensorly's Khatri-Rao product, whose row order (first factor slowest) matches
    ``np.ravel_multi_index`` and hence the C-order reshape. Costs O(rows cols k); guarded by
    `check_dense_size` with ``max_entries``.
    """
    cp = as_cp(cp)
    f = "cp_unfolding"
    shape = _check_shape(cp_shape(cp), f)
    j = _check_split(split, shape, f)
    check_dense_size(unfolding_shape(shape, j), max_entries, what="CP tensor unfolding")
    left = _khatri_rao(cp.factors[:j]) * cp.weights[None, :]
    right = _khatri_rao(cp.factors[j:])
    return left @ right.T
