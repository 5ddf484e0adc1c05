"""The Gram matrices of a sparse tensor's zero-filled unfoldings, behind the SVD start of
CP-ALS (`unfolding_gram`, re-exported by `tesseract_mb.estimators.als`).

Used by `tesseract_mb.estimators._als_problem` (`_Problem.svd_directions`). Memory is
bounded: the columns shared by several entries are summed in runs of `_GRAM_CHUNK`
entries, and a shift (the intercept of simplex rows) is subtracted as rows are read. Rows
sorted by joint action (a grouping's, and a cut problem's sorted splits) take
`sorted_unfolding_grams`: runs of rows holding whole columns, `_SORTED_CHUNK` entries at
a time, so no temporary is O(m) (a paged problem's pages are handed back run by run).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from ..sparse import row_keys

__all__ = ["_unfolding_grams", "sorted_unfolding_grams", "unfolding_gram"]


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


#: Entries per run of `sorted_unfolding_grams`: a run's sort, COO and CSR arrays take about
#: 350 bytes per entry at d = 5, so 2^15 entries hold about 11 MiB (2^17: 45 MiB), and
#: were the fastest of 2^13..2^17 (m = 9e5 entries of a (10,)^6 tensor, d = 5: 2.3 s
#: against 3.4 s at 2^17 and 2.4 s for the whole-array sort; tracemalloc peaks).
_SORTED_CHUNK = 2**15


def sorted_unfolding_grams(
    full: NDArray[np.int64],
    y: NDArray[np.float64],
    shape: tuple[int, ...],
    shift: NDArray[np.float64] | None = None,
    release: Callable[..., None] | None = None,
    chunk: int | None = None,
) -> list[NDArray[np.float64]]:
    """`_unfolding_grams` of rows sorted by their row-major index ``full`` (strictly
    increasing, the product of ``shape`` below 2^62), about ``chunk`` (default
    `_SORTED_CHUNK`) entries at a time: no O(m) temporaries.

    A column of mode j's unfolding fixes every other mode: its entries share the modes
    before j (a prefix: a range of ``full``, consecutive rows) and the modes after j. So
    whole prefixes make consecutive rows holding whole columns (`_column_runs`); a prefix
    of more than ``chunk`` entries is cut by the index of the modes after j, each cut one
    run of rows per action of mode j. ``release(*arrays)`` is called on the rows read of
    ``full`` and ``y`` after each run (for arrays paged to files).
    """
    step = _SORTED_CHUNK if chunk is None else max(int(chunk), 1)
    outs = []
    for j, size in enumerate(shape):
        stride = math.prod(shape[j + 1 :])
        span = size * stride  # the indices of one prefix
        out = np.zeros((size, size))
        for runs in _column_runs(full, size, stride, step):
            f = np.concatenate([full[a:b] for a, b in runs])
            rows = np.concatenate([y[a:b] for a, b in runs])
            keys = (f // span) * stride + f % stride
            out += _mode_gram((f // stride) % size, keys, rows, size, shift)
            del f, rows, keys
            if release is not None:
                for a, b in runs:
                    release(full[a:b], y[a:b])
        outs.append(out)
    return outs


def _column_runs(
    full: NDArray[np.int64], size: int, stride: int, step: int
) -> Iterator[list[tuple[int, int]]]:
    """Row ranges [a, b) of rows sorted by ``full`` that together hold whole columns of the
    unfolding of the mode of ``size`` actions and index stride ``stride``, about ``step``
    entries per yield (see `sorted_unfolding_grams`)."""
    m, span = full.shape[0], size * stride
    offsets = np.arange(size, dtype=np.int64) * stride
    p = 0  # always the first row of a prefix
    while p < m:
        if p + step >= m:
            yield [(p, m)]
            return
        e = int(np.searchsorted(full, int(full[p + step]) // span * span))
        if e > p:  # whole prefixes
            yield [(p, e)]
            p = e
            continue
        # one prefix of more than `step` entries: cut by the later modes' index
        base = int(full[p]) // span * span
        end = int(np.searchsorted(full, base + span))
        yield from _cut_prefix(full[p:end], base + offsets, p, stride, step)
        p = end


def _cut_prefix(
    part: NDArray[np.int64], at: NDArray[np.int64], first: int, stride: int, step: int
) -> Iterator[list[tuple[int, int]]]:
    """`_column_runs` of one prefix's rows ``part`` (starting at row ``first``; ``at`` the
    index of each action's first joint action in it): cuts of the later modes' index l,
    each of at least ``step`` entries (but the last), one run of rows per action."""

    def firsts(l: int) -> NDArray[np.intp]:  # per action, its first row of index >= l
        return np.searchsorted(part, at + l) + first

    lo, starts = 0, firsts(0)
    while lo < stride:
        target = int(starts.sum()) + step
        a, b = lo + 1, stride
        while a < b:  # the smallest cut holding at least `step` entries
            mid = (a + b) // 2
            if int(firsts(mid).sum()) >= target:
                b = mid
            else:
                a = mid + 1
        stops = firsts(a)
        runs = [(int(u), int(v)) for u, v in zip(starts, stops, strict=True) if v > u]
        if runs:
            yield runs
        lo, starts = a, stops
