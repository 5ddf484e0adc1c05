"""Dense linear-algebra kernels of `tesseract_mb._dense_cp` (dense array -> exact CP).

Robust SVDs and least squares, unfoldings, mode and Khatri-Rao products, the balanced split
of the modes, and the chunked max-error check every candidate goes through; shared by the
driver (`_dense_cp`), the rank search (`_dense_cp_search`) and the polish (`_dense_cp_polish`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import tensorly as tl
from numpy.typing import NDArray

#: Singular values above this fraction of the largest count towards the lower bound.
_LOWER_BOUND_RTOL = 1e-10
#: Largest number of floats a chunk of a dense reconstruction may hold.
_CHUNK = 2**22

Array = NDArray[np.float64]


def _svd(x: Array) -> tuple[Array, Array, Array]:
    """Thin SVD; LAPACK's gesdd occasionally fails to converge, gesvd is the robust fallback."""
    try:
        return np.linalg.svd(x, full_matrices=False)
    except np.linalg.LinAlgError:
        return scipy.linalg.svd(x, full_matrices=False, lapack_driver="gesvd")


def _left_svd(x: Array) -> tuple[Array, Array]:
    """Left singular vectors and singular values; a wide matrix is first reduced by QR of its
    transpose (``x = R^T Q^T``), several times faster than an SVD that also forms ``V``."""
    if x.shape[1] > x.shape[0]:
        r: Array = np.linalg.qr(x.T, mode="r")  # type: ignore[assignment]  # stub says QRResult
        u, s, _ = _svd(r.T)
        return u, s
    u, s, _ = _svd(x)
    return u, s


def _lstsq(a: Array, b: Array) -> Array:
    """Minimum-norm least-squares solution of ``a x = b`` (SVD-based, rank-revealing)."""
    return np.asarray(np.linalg.lstsq(a, b, rcond=None)[0], dtype=float)


def _singular_values(x: Array) -> Array:
    try:
        return np.asarray(np.linalg.svd(x, compute_uv=False), dtype=float)
    except np.linalg.LinAlgError:
        return scipy.linalg.svd(x, compute_uv=False, lapack_driver="gesvd")


def _unfold(t: Array, rows: Sequence[int]) -> Array:
    """The matrix with the modes ``rows`` (in order) as rows, the others (in order) as columns."""
    cols = [i for i in range(t.ndim) if i not in rows]
    nrows = math.prod(t.shape[i] for i in rows)
    return np.transpose(t, list(rows) + cols).reshape(nrows, -1)


def _mode_product(t: Array, m: Array, mode: int) -> Array:
    """``t x_mode m``: mode ``mode`` of size I becomes of size J, for ``m`` of shape (J, I)."""
    return np.asarray(tl.tenalg.mode_dot(t, m, mode), dtype=float)


def _balanced_split(modes: list[int], sizes: Sequence[int]) -> tuple[list[int], list[int]]:
    """Split ``modes`` into two non-empty groups maximising the smaller product of sizes.

    Exhaustive over subsets up to 14 modes, greedy (largest first into the smaller group)
    beyond; ties keep the earliest modes in the first group.
    """
    if len(modes) <= 14:
        best, best_key = (modes[:1], modes[1:]), (-1, 0)
        for mask in range(1, 2 ** (len(modes) - 1)):
            a = [m for j, m in enumerate(modes) if mask >> j & 1]
            b = [m for m in modes if m not in a]
            pa, pb = math.prod(sizes[m] for m in a), math.prod(sizes[m] for m in b)
            key = (min(pa, pb), -abs(pa - pb))
            if key > best_key:
                best, best_key = (a, b), key
        return best
    a, b, pa, pb = [], [], 1, 1
    for m in sorted(modes, key=lambda m: -sizes[m]):
        if pa <= pb:
            a.append(m)
            pa *= sizes[m]
        else:
            b.append(m)
            pb *= sizes[m]
    return sorted(a), sorted(b)


def _khatri_rao(mats: Sequence[Array]) -> Array:
    """Column-wise Kronecker product, rows in C order of the modes (last fastest)."""
    if len(mats) == 1:
        return np.asarray(mats[0], dtype=float)
    return np.asarray(tl.tenalg.khatri_rao(list(mats)), dtype=float)


# ------------------------------------------------------------------------- verification
def _dense_error(weights: Array, factors: list[Array], t: Array) -> float:
    """``max |dense(weights, factors) - t|`` in chunks (``inf`` if not finite)."""
    if not (np.all(np.isfinite(weights)) and all(np.all(np.isfinite(f)) for f in factors)):
        return math.inf
    return _chunked_max_error(weights, factors, t)


def _chunked_max_error(weights: Array, factors: list[Array], t: Array) -> float:
    """Max entrywise error of the CP reconstruction, with O(2^22) extra floats of memory.

    The trailing modes (with at most ``_CHUNK`` floats of Khatri-Rao matrix) are formed
    at once; the leading modes are enumerated.
    """
    k = weights.shape[0]
    shape = t.shape
    split, inner = len(shape), 1
    while split > 0 and inner * shape[split - 1] * k <= _CHUNK:
        split -= 1
        inner *= shape[split]
    split = min(split, len(shape) - 1)
    head = factors[:split]
    tail = _khatri_rao(factors[split:]) * weights  # (prod tail, k)
    worst = 0.0
    flat = t.reshape(*shape[:split], -1)
    for idx in np.ndindex(*shape[:split]):
        coef = np.ones(k)
        for f, j in zip(head, idx, strict=True):
            coef = coef * f[j]
        diff = float(np.max(np.abs(tail @ coef - flat[idx])))
        worst = max(worst, diff) if not math.isnan(diff) else math.inf
    return worst
