"""Exact conversion of a dense array into a CP tensor with as few components as it can certify.

Used to import dense reward tensors ``R[u_1, ..., u_n]`` and transition tensors
``P[u_1, ..., u_n, s']`` written by other toolkits, and to give dense-unfolding estimates a CP
form. The conversion is *exact*: every candidate decomposition is rebuilt densely and compared
with the input entry by entry, and only one within ``rtol * max|T|`` is returned.

Pipeline (modes of size 1 are set aside first and given a factor ``[[1, ..., 1]]`` at the end):

1. Order 1: one component. Order 2: the SVD truncated at the numerical rank.
2. Order >= 3: the singular values of every mode-i unfolding, and of the most balanced
   grouping of the modes into two (computed on the HOSVD core, whose unfoldings have the same
   singular values), give a *numerical* lower bound ``L`` on the CP rank: the largest number
   of singular values above ``1e-10`` times the largest one. It is a certificate up to that
   threshold, not an exact-arithmetic one.
3. For ``k = L, L + 1, ...`` (at most ``max_rank_search`` values, and below the Tucker
   expansion's rank): group the modes into three super-modes (A, B, C) and diagonalise
   simultaneously. Jennrich's pencil needs ``I_A, I_B >= k``; De Lathauwer's rank-1 detection
   takes over where only ``I_C >= k`` (a rank above two mode sizes). Each super-mode column
   is split back into its modes by rank-1 SVDs, then ALS sweeps (and Levenberg-Marquardt
   steps for small problems) polish it until the dense error is within tolerance.
4. Last resort: the HOSVD core expanded into CP components (exact to rounding).

Cost, for ``N = prod(shape)`` entries of order ``d``, mode sizes ``I_i`` and found rank ``k``:
the mode-i SVDs take ``O(N sum_i min(I_i, N / I_i))`` (QR first for wide unfoldings), the
balanced unfolding ``O(N' min(p, q))`` on the HOSVD core of ``N'`` entries, each simultaneous
diagonalisation ``O(N k)`` plus one super-mode SVD, each ALS sweep ``O(d N k + sum_i (N / I_i)
k^2)``, each dense verification ``O(N k)`` time with ``2^22`` floats of chunk memory. The
Khatri-Rao matrices of ALS hold ``N k / min_i I_i`` floats. Measured on one core: a
20000-entry tensor of low rank takes under 10 ms; a full-rank one (Tucker fallback after a
vain search) usually under 0.1 s, at most about 0.4 s; 10^6 entries of low rank about
0.2-0.3 s, 10^7 entries 3-7 s. The Tucker fallback has
``R = prod(r) / max(r)`` components for multilinear ranks ``r`` (``sum_i I_i R`` floats);
its error is measured through the expansion's structure when ``N R`` is large.

Limitation: a rank that no grouping lets either method see (Jennrich needs two super-modes
of size >= k; rank-1 detection one of size >= k and ``C(I_A, 2) C(I_B, 2) >= k (k - 1) / 2``,
so e.g. rank 4 in shape (3, 3, 3) or rank 3 in (2, 2, 4)), or a decomposition that is not
unique, is not found: the Tucker expansion is returned instead, exact but with more
components than necessary (``certified_minimal`` is then False).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._dense_cp_linalg import (  # the kernels shared with the search and the polish
    _LOWER_BOUND_RTOL,
    Array,
    _balanced_split,
    _dense_error,
    _left_svd,
    _mode_product,
    _singular_values,
    _svd,
    _unfold,
)
from ._dense_cp_search import _groupings, _search  # the rank search (order >= 3)
from ._validation import check_float, check_int
from .cp import CPTensor, check_dense_size

__all__ = ["DenseCP", "cp_from_dense"]

_FUNC = "cp_from_dense"
#: Order 2: singular values above this fraction of the largest are kept to start with.
_SVD_RTOL = 1e-13
#: Tucker fallback: above this many ``entries x components`` its error is measured through
#: the Tucker structure of the expansion, O(N sum r), rather than component by component.
_GENERIC_CHECK = 10**9


@dataclass(frozen=True, eq=False)
class DenseCP:
    """The result of `cp_from_dense`.

    Attributes
    ----------
    cp : CPTensor
        The CP form; its weights carry the scale and its factor columns have unit norm
        (except the zero columns of a component of weight zero).
    rank : int
        Number of components of ``cp``.
    lower_bound : int
        Largest numerical rank (singular values above ``1e-10`` times the largest) over the
        unfoldings examined: each mode-i unfolding and, for order >= 4, the most balanced
        grouping of the modes into two. The CP rank is at least this, up to that threshold.
        0 for the zero tensor.
    method : str
        ``"rank1"`` (order 1, or the zero tensor), ``"svd"`` (order 2), ``"jennrich"``
        (simultaneous diagonalisation, Jennrich's or De Lathauwer's, then polish) or
        ``"tucker"`` (HOSVD core expansion). The order counts only the modes of size > 1.
    max_error : float
        ``max |to_dense(cp) - tensor|``, measured on the result.
    """

    cp: CPTensor
    rank: int
    lower_bound: int
    method: str
    max_error: float

    @property
    def certified_minimal(self) -> bool:
        """Whether ``rank == lower_bound``: no CP form with fewer components exists (up to the
        numerical-rank threshold of the bound)."""
        return self.rank == self.lower_bound


def cp_from_dense(
    tensor: ArrayLike,
    *,
    rtol: float = 1e-12,
    max_entries: int | None = 10**7,
    max_rank_search: int = 8,
    name: str = "tensor",
) -> DenseCP:
    """Convert a dense array into an exact CP tensor with as few components as it can certify.

    Parameters
    ----------
    tensor : array_like
        A finite real array of order >= 1 whose modes all have size >= 1.
    rtol : float in (0, 1), default 1e-12
        The result satisfies ``max |to_dense(cp) - tensor| <= rtol * max |tensor|``.
    max_entries : int >= 1 or None, default 10**7
        Refuse larger inputs (`DenseSizeError`) before any work; ``None`` means the package
        default ``DEFAULT_MAX_DENSE``.
    max_rank_search : int >= 0, default 8
        Order >= 3: the ranks ``L, ..., L + max_rank_search - 1`` from the lower bound ``L``
        are tried by simultaneous diagonalisation before the Tucker fallback; 0 goes
        straight to the Tucker expansion.
    name : str, default "tensor"
        Name of the input in error messages.

    Returns
    -------
    DenseCP
        The CP form, its rank, the lower bound, the method and the measured error.

    Raises
    ------
    TypeError
        If ``tensor`` is not a real numeric array, or a parameter has the wrong type.
    ValueError
        If ``tensor`` is 0-d, has an empty mode or contains NaN or infinity, or a parameter
        is out of range; or if ``rtol`` is below rounding (even the full-rank form misses it).
    DenseSizeError
        If ``tensor`` has more than ``max_entries`` entries.
    RuntimeError
        If the returned form misses the tolerance (every candidate is verified: a bug).

    References
    ----------
    S. E. Leurgans, R. T. Ross and R. B. Abel, "A decomposition for three-way arrays", SIAM J.
    Matrix Anal. Appl. 14(4), 1993 (simultaneous diagonalisation); R. A. Harshman,
    "Foundations of the PARAFAC procedure", UCLA Working Papers in Phonetics 16, 1970;
    L. De Lathauwer, "A link between the canonical decomposition in multilinear algebra and
    simultaneous matrix diagonalization", SIAM J. Matrix Anal. Appl. 28(3), 2006 (rank-1
    detection, Sections 2-4); G. Tomasi and R. Bro, "A comparison of algorithms for fitting
    the PARAFAC model", Comput. Stat. Data Anal. 50(7), 2006 (ALS and Levenberg-Marquardt);
    L. De Lathauwer, B. De Moor and J. Vandewalle, "A multilinear singular value
    decomposition", SIAM J. Matrix Anal. Appl. 21(4), 2000 (HOSVD).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> a, b, c = rng.random((4, 2)), rng.random((5, 2)), rng.random((3, 2))
    >>> t = np.einsum("ir,jr,kr->ijk", a, b, c)
    >>> res = cp_from_dense(t)
    >>> res.rank, res.lower_bound, res.certified_minimal, res.method
    (2, 2, True, 'jennrich')
    >>> bool(res.max_error <= 1e-12 * np.abs(t).max())
    True
    """
    rtol = check_float(rtol, "rtol", low=0.0, high=1.0, low_open=True, high_open=True, func=_FUNC)
    if max_entries is not None:
        max_entries = check_int(max_entries, "max_entries", low=1, func=_FUNC)
    max_rank_search = check_int(max_rank_search, "max_rank_search", low=0, func=_FUNC)
    if not isinstance(name, str):
        raise TypeError(f"The 'name' parameter of {_FUNC} must be a str. Got {name!r} instead.")
    arr = _check_tensor(tensor, name, max_entries)

    shape = arr.shape
    scale = float(np.max(np.abs(arr)))
    if scale == 0.0:
        ones = [np.full((s, 1), 1.0 / math.sqrt(s)) for s in shape]
        return DenseCP(CPTensor((np.zeros(1), ones)), 1, 0, "rank1", 0.0)
    atol = rtol * scale
    # Modes of size 1 carry no information: decompose the squeezed array, give them ones.
    kept = [i for i, s in enumerate(shape) if s > 1]
    core = arr.reshape([shape[i] for i in kept])
    # Decompose the array scaled to a largest entry of one: near the float range (1e308)
    # the SVD's and the dense check's intermediate products would overflow.
    weights, factors, lower, method, err = _decompose(core / scale, rtol, max_rank_search)
    with np.errstate(over="ignore"):
        weights, err = weights * scale, err * scale
    if not np.all(np.isfinite(weights)):
        raise ValueError(
            f"The {name!r} parameter of {_FUNC} is too large for a CP form in floats: its "
            f"components' weights (up to its Frobenius norm) exceed {np.finfo(float).max:.3g} "
            f"(largest |entry| {scale:.3g}, {arr.size} entries)."
        )
    rank = weights.shape[0]
    full = [np.ones((1, rank)) for _ in shape]
    for i, f in zip(kept, factors, strict=True):
        full[i] = f
    # err was measured on this CP form (the factors of size-1 modes are exact ones).
    cp = CPTensor((weights, full))
    if not err <= atol:  # every candidate was verified, so this is a bug, not bad input
        raise RuntimeError(
            f"{_FUNC} could not represent the {name!r} parameter within rtol={rtol:g}: "
            f"max error {err:.3g} > {atol:.3g}."
        )
    return DenseCP(cp, rank, lower, method, err)


# ------------------------------------------------------------------------- validation
def _check_tensor(tensor: ArrayLike, name: str, max_entries: int | None) -> Array:
    """The input as a float array, after checking its kind, shape, size and finiteness."""
    prefix = f"The {name!r} parameter of {_FUNC}"
    try:
        raw = np.asarray(tensor)
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"{prefix} must be a real numeric array. Got {type(tensor).__name__} instead."
        ) from exc
    if raw.dtype.kind not in "biuf":
        raise TypeError(
            f"{prefix} must be a real numeric array. Got an array of dtype {raw.dtype} instead."
        )
    if raw.ndim == 0:
        raise ValueError(f"{prefix} must be an array of order >= 1. Got a 0-d array instead.")
    if min(raw.shape) < 1:
        raise ValueError(
            f"{prefix} must have every mode of size >= 1. Got shape {raw.shape} instead."
        )
    check_dense_size(raw.shape, max_entries, what=f"{name} (input of {_FUNC})")
    arr = np.asarray(raw, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{prefix} must be finite; it contains NaN or infinity.")
    return arr


# ------------------------------------------------------------------------- dispatch
def _decompose(
    core: Array, atol: float, max_rank_search: int
) -> tuple[Array, list[Array], int, str, float]:
    """``(weights, factors, lower_bound, method, max_error)`` for a nonzero array without
    size-1 modes; ``max_error`` is measured on the returned form."""
    if core.ndim == 0:
        return np.array([float(core)]), [], 1, "rank1", 0.0
    if core.ndim == 1:
        nrm = float(np.linalg.norm(core))
        factors = [(core / nrm)[:, None]]
        return np.array([nrm]), factors, 1, "rank1", _dense_error(np.array([nrm]), factors, core)
    if core.ndim == 2:
        return _from_svd(core, atol)
    return _from_higher_order(core, atol, max_rank_search)


def _numerical_rank(s: Array, rel: float) -> int:
    return int(np.count_nonzero(s > rel * s[0])) if s.size and s[0] > 0 else 0


def _exact_rank(s: Array, shape: tuple[int, int]) -> int:
    """Rank at the rounding level (numpy's ``matrix_rank`` threshold), at least 1."""
    return max(_numerical_rank(s, max(shape) * np.finfo(float).eps), 1)


def _from_svd(m: Array, atol: float) -> tuple[Array, list[Array], int, str, float]:
    u, s, vt = _svd(m)
    lower = _numerical_rank(s, _LOWER_BOUND_RTOL)
    # The singular values decay to rounding level; keep more until the dense check passes.
    for r in range(max(_numerical_rank(s, _SVD_RTOL), 1), s.size + 1):
        weights, factors = s[:r].copy(), [u[:, :r].copy(), vt[:r].T.copy()]
        err = _dense_error(weights, factors, m)
        if err <= atol:
            return weights, factors, lower, "svd", err
    raise _below_rounding(atol, err)


# ------------------------------------------------------------------------- order >= 3
def _from_higher_order(
    core: Array, atol: float, max_rank_search: int
) -> tuple[Array, list[Array], int, str, float]:
    shape = core.shape
    bases, ranks, lower = [], [], 0
    for i in range(len(shape)):
        unf = _unfold(core, [i])
        u, s = _left_svd(unf)
        lower = max(lower, _numerical_rank(s, _LOWER_BOUND_RTOL))
        ranks.append(_exact_rank(s, unf.shape))
        bases.append(u)
    if core.ndim >= 4:
        # Orthonormal bases do not change the singular values of an unfolding, so the most
        # balanced grouping (by multilinear ranks) is examined on the HOSVD core, small for
        # low rank.
        g = core
        for i, (u, r) in enumerate(zip(bases, ranks, strict=True)):
            g = _mode_product(g, u[:, :r].T, i)
        rows, _ = _balanced_split(list(range(core.ndim)), ranks)
        s = _singular_values(_unfold(g, rows))
        lower = max(lower, _numerical_rank(s, _LOWER_BOUND_RTOL))
    tucker_rank = math.prod(ranks) // max(ranks)
    cache: dict[tuple[int, ...], Array] = {(i,): u for i, u in enumerate(bases)}
    groupings = _groupings(shape)
    for k in range(lower, min(lower + max_rank_search, tucker_rank)):
        found = _search(core, k, atol, groupings, cache)
        if found is not None:
            return found[0], found[1], lower, "jennrich", found[2]
    weights, factors, err = _tucker(core, atol, bases, ranks)
    return weights, factors, lower, "tucker", err


def _tucker(
    core: Array, atol: float, bases: list[Array], ranks: list[int]
) -> tuple[Array, list[Array], float]:
    """The HOSVD core expanded into CP over every mode but the one of largest multilinear rank.

    Tried at the rounding-level multilinear ranks, then at full ranks (exact to rounding).
    """
    full = [b.shape[1] for b in bases]
    for rr in (ranks, full) if ranks != full else (full,):
        used = [b[:, :r] for b, r in zip(bases, rr, strict=True)]
        weights, factors, m = _tucker_expansion(core, used)
        if core.size * weights.shape[0] <= _GENERIC_CHECK:
            err = _dense_error(weights, factors, core)
        else:
            err = _tucker_dense_error(weights, factors[m], used, m, core)
        if err <= atol:
            return weights, factors, err
    raise _below_rounding(atol, err)


def _below_rounding(rtol: float, err: float) -> ValueError:
    """The error for a tolerance no exact form meets (the array is scaled to max one here,
    so ``rtol`` is the caller's): the full-rank forms are exact up to rounding only."""
    return ValueError(
        f"The 'rtol' parameter of {_FUNC} ({rtol:.3g}) is below what floating point can "
        f"certify for this tensor: even the full-rank form is off by {err:.3g} times its "
        "largest entry (rounding). Use rtol >= 1e-14."
    )


def _tucker_expansion(t: Array, bases: list[Array]) -> tuple[Array, list[Array], int]:
    """``(weights, factors, m)``: component ``j`` is ``(x)_{i != m} U_i[:, j_i]`` times
    ``U_m G[..., j, ...]`` for the multi-index ``j`` of the other modes in C order."""
    g = t
    for i, u in enumerate(bases):
        g = _mode_product(g, u.T, i)
    ranks = [u.shape[1] for u in bases]
    m = int(np.argmax(ranks))
    others = [i for i in range(t.ndim) if i != m]
    # Column j of the expansion: the multi-index (j_i)_{i != m} in C order.
    grid = np.indices([ranks[i] for i in others]).reshape(len(others), -1)
    factors: list[Array] = [np.empty(0)] * t.ndim
    for pos, i in enumerate(others):
        factors[i] = bases[i][:, grid[pos]]
    fm = bases[m] @ np.moveaxis(g, m, 0).reshape(ranks[m], -1)
    weights = np.linalg.norm(fm, axis=0)
    safe = np.where(weights > 0, weights, 1.0)
    factors[m] = fm / safe
    return weights, factors, m


def _tucker_dense_error(weights: Array, fm: Array, bases: list[Array], m: int, t: Array) -> float:
    """Max error of a Tucker-expanded CP form, densified through its structure.

    The factors of the modes ``i != m`` are the columns ``U_i[:, j_i]`` over the grid of
    multi-indices, so the dense form is the mode-m factor (times the weights), reshaped to
    ``(I_m, r_i...)``, multiplied by every ``U_i``: ``O(N sum_i r_i)`` instead of ``O(N R)``.
    """
    others = [i for i in range(t.ndim) if i != m]
    g = np.moveaxis(
        (fm * weights).reshape([fm.shape[0]] + [bases[i].shape[1] for i in others]), 0, m
    )
    for i in others:
        g = _mode_product(g, bases[i], i)
    diff = float(np.max(np.abs(g - t)))
    return diff if math.isfinite(diff) else math.inf
