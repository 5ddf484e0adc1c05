"""The Gram matrices of a sparse tensor's zero-filled unfoldings, behind the SVD start of
CP-ALS (`unfolding_gram`, re-exported by `tesseract_mb.estimators.als`).

Used by `tesseract_mb.estimators._als_problem` (`_Problem.svd_directions`). Memory is
bounded: the columns shared by several entries are summed in runs of `_GRAM_CHUNK`
entries, and a shift (the intercept of simplex rows) is subtracted as rows are read.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from ..sparse import row_keys

__all__ = ["_unfolding_grams", "unfolding_gram"]


def unfolding_gram(
    coords: NDArray[np.int64], values: NDArray[np.float64], shape: tuple[int, ...], mode: int
) -> NDArray[np.float64]:
    """Gram matrix X_(mode) X_(mode)^T of the mode-``mode`` unfolding of a sparse tensor.

    The zero-filled tensor has ``values`` (m,) or (m, d) at ``coords``; with a trailing
    dimension it is order n+1 and ``mode = n`` unfolds the trailing mode. Entries are grouped
    on the other modes' keys (one sort), O(m log m + m |U|): an |U| x |U| matrix, never the
    |U|^(n-1) columns. A column holding one entry only adds to the diagonal (a bincount);
    the sparse product runs over the columns holding several, few when the data are sparse.
    """
    y = values if values.ndim == 2 else values[:, None]
    n = len(shape)
    if mode == n:
        return y.T @ y
    others = [i for i in range(n) if i != mode]
    sizes = tuple(shape[i] for i in others)
    if math.prod(sizes) >= 2**62:  # byte keys
        keys: NDArray[Any] = row_keys(coords[:, others], sizes)
    else:  # the row-major index over the other modes
        keys = np.zeros(coords.shape[0], dtype=np.int64)
        for i, size in zip(others, sizes, strict=True):
            keys *= size
            keys += coords[:, i]
    return _mode_gram(coords[:, mode], keys, y, shape[mode])


def _unfolding_grams(
    cols: list[NDArray[np.intp]],
    y: NDArray[np.float64],
    shape: tuple[int, ...],
    shift: NDArray[np.float64] | None = None,
) -> list[NDArray[np.float64]]:
    """`unfolding_gram` of every joint-action mode of the values ``y - shift``, the column
    keys from one linear index (``shift`` is subtracted as rows are read, not up front)."""
    n = len(shape)
    if math.prod(shape) >= 2**62 or n == 1:
        idx = np.stack(cols, axis=1)
        target = y if shift is None else y - shift[None, :]
        return [unfolding_gram(idx, target, shape, j) for j in range(n)]
    strides = [math.prod(shape[i + 1 :]) for i in range(n)]
    full = np.zeros(cols[0].shape[0], dtype=np.int64)
    for col, stride in zip(cols, strides, strict=True):
        full += col * stride
    return [_mode_gram(cols[j], full - cols[j] * strides[j], y, shape[j], shift) for j in range(n)]


#: Entries in columns shared with others that one sparse product of `_mode_gram` takes: the
#: shared columns, in key order, are summed in runs of about this many entries (whole
#: columns), so its COO and CSR arrays are O(_GRAM_CHUNK d), not O(m d). A problem with at
#: most this many shared entries takes one product, as it did before the runs.
_GRAM_CHUNK = 2**17


def _mode_gram(
    act: NDArray[Any],
    keys: NDArray[Any],
    y: NDArray[np.float64],
    size: int,
    shift: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """sum over columns (equal ``keys``) of x x^T, x the column's values (rows of y minus
    ``shift``, if given) at rows ``act``."""
    m, d = y.shape
    if keys.dtype == np.int64:
        order = np.argsort(keys, kind="stable")
        srt = keys[order]
        same = srt[1:] == srt[:-1]
        in_shared = np.zeros(m, dtype=bool)  # sorted position in a column of several
        in_shared[1:] |= same
        in_shared[:-1] |= same
        del srt, same
        ordered = order[in_shared]  # the shared entries, by key (stable: rows in order)
        del order, in_shared
    else:  # byte keys (more than 2^62 columns): one product, in the rows' order
        _, inv, per = np.unique(keys, return_inverse=True, return_counts=True)
        ordered = np.flatnonzero(per[inv.ravel()] > 1)
    out = np.zeros((size, size))
    sq = np.empty(m)
    for lo in range(0, m, _GRAM_CHUNK):
        rows = _shifted(y[lo : lo + _GRAM_CHUNK], shift)
        sq[lo : lo + _GRAM_CHUNK] = np.einsum("ij,ij->i", rows, rows)
    sq[ordered] = 0.0
    out[np.diag_indices(size)] = np.bincount(act, weights=sq, minlength=size)
    del sq
    if ordered.size == 0:
        return out
    cuts = [0, ordered.size]
    if keys.dtype == np.int64 and ordered.size > _GRAM_CHUNK:
        # Runs of whole columns: cut where the key changes after about _GRAM_CHUNK entries.
        k_sorted = keys[ordered]
        starts = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1]])
        del k_sorted
        cuts = [0]
        while cuts[-1] < ordered.size:
            nxt = int(np.searchsorted(starts, cuts[-1] + _GRAM_CHUNK, side="left"))
            cuts.append(int(starts[nxt]) if nxt < starts.size else ordered.size)
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        part = ordered[lo:hi]
        _, sub = np.unique(keys[part], return_inverse=True)
        n_cols = int(sub.max()) + 1
        # Columns (other-mode key, t): duplicates are summed by the COO -> CSR conversion.
        keys_t = (sub.ravel()[:, None] * d + np.arange(d)[None, :]).ravel()
        rows_t = np.repeat(act[part], d)
        vals = _shifted(y[part], shift).ravel()
        x = scipy.sparse.csr_matrix((vals, (rows_t, keys_t)), shape=(size, n_cols * d))
        out += (x @ x.T).toarray()
    return out


def _shifted(rows: NDArray[np.float64], shift: NDArray[np.float64] | None) -> NDArray[np.float64]:
    return rows if shift is None else rows - shift[None, :]
