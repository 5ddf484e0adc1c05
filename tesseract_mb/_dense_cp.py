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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import tensorly as tl
from numpy.typing import ArrayLike, NDArray

from ._validation import check_float, check_int
from .cp import CPTensor, check_dense_size

__all__ = ["DenseCP", "cp_from_dense"]

_FUNC = "cp_from_dense"
#: Singular values above this fraction of the largest count towards the lower bound.
_LOWER_BOUND_RTOL = 1e-10
#: Order 2: singular values above this fraction of the largest are kept to start with.
_SVD_RTOL = 1e-13
#: Jennrich: eigenvalues whose imaginary part exceeds this fraction of their scale are complex.
_IMAG_RTOL = 1e-8
#: Random pencils tried per grouping and rank.
_PENCILS = 2
#: A rank-1 detection kernel must have singular values below this fraction of the largest.
_KERNEL_RTOL = 1e-4
#: Eigenvalues of a pencil closer than this fraction of their scale form one eigenspace.
_CLUSTER_RTOL = 1e-7
#: ALS sweeps used to polish a Jennrich decomposition.
_POLISH_SWEEPS = 100
#: Levenberg-Marquardt steps after ALS, and the largest number of parameters it handles.
_LM_STEPS = 30
_LM_MAX_PARAMS = 1000
#: ... and the largest relative max error (after ALS) from which it starts.
_LM_START = 1e-6
#: A decomposition farther than this from the input (relative max error) is not polished.
_POLISH_START = 1e-2
#: Largest ``rows x columns^2`` (flops) of the rank-1 detection kernel (De Lathauwer's method).
_SD_BUDGET = 2 * 10**8
#: Tucker fallback: above this many ``entries x components`` its error is measured through
#: the Tucker structure of the expansion, O(N sum r), rather than component by component.
_GENERIC_CHECK = 10**9
#: Largest number of floats a chunk of a dense reconstruction may hold.
_CHUNK = 2**22

Array = NDArray[np.float64]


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


# ------------------------------------------------------------------------- rank search
Groups = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]
_Algorithm = Callable[[Array, int, tuple[Array, Array], np.random.Generator], Iterator[list[Array]]]


def _groupings(shape: tuple[int, ...]) -> list[tuple[Groups, tuple[int, int, int]]]:
    """Groupings ``(A, B, C)`` of the modes into three super-modes, with their sizes.

    Exhaustive (A and B unordered) up to order 8; beyond, C is a single mode and A, B the
    most balanced split of the others.
    """
    d = len(shape)
    out: list[Groups] = []
    if d <= 8:
        for cmask in range(1, 2**d):
            c = tuple(i for i in range(d) if cmask >> i & 1)
            rest = [i for i in range(d) if not cmask >> i & 1]
            if len(rest) < 2:
                continue
            for mask in range(1, 2 ** (len(rest) - 1)):  # rest[-1] always in B: no repeats
                a = tuple(m for j, m in enumerate(rest) if mask >> j & 1)
                b = tuple(m for m in rest if m not in a)
                out.append((a, b, c))
    else:
        for pencil in range(d):
            left, right = _balanced_split([i for i in range(d) if i != pencil], shape)
            out.append((tuple(left), tuple(right), (pencil,)))
    sized = []
    for g in out:
        pa, pb, pc = (math.prod(shape[i] for i in m) for m in g)
        sized.append((g, (pa, pb, pc)))
    return sized


def _jennrich_candidates(
    groupings: list[tuple[Groups, tuple[int, int, int]]], k: int, limit: int
) -> list[Groups]:
    """Groupings where Jennrich applies (A, B of size >= k): smallest C first (the last mode
    on ties, so a trailing next-state mode is the pencil mode), then the most balanced A, B."""
    ok = [(g, p) for g, p in groupings if min(p[0], p[1]) >= k]
    ok.sort(key=lambda gp: (gp[1][2], -min(gp[1][:2]), -max(gp[1][:2]), [-i for i in gp[0][2]]))
    return [g for g, _ in ok[:limit]]


def _detection_rows(ia: int, ib: int, k: int) -> int:
    ia, ib = min(ia, k), min(ib, k)
    return (ia * (ia - 1) // 2) * (ib * (ib - 1) // 2)


def _sd_candidates(
    groupings: list[tuple[Groups, tuple[int, int, int]]], k: int, limit: int
) -> list[Groups]:
    """Groupings where De Lathauwer's rank-1 detection applies: C of size >= k and enough
    2 x 2 minors of the (A, B) slices, C(I_A, 2) C(I_B, 2) >= k (k - 1) / 2, within budget
    (about k <= 25)."""
    ok = []
    for g, p in groupings:
        rows = _detection_rows(p[0], p[1], k)
        cols = k * (k + 1) // 2
        cost = min(rows, 4 * cols) * cols**2
        if p[2] >= k and 2 * rows >= k * (k - 1) and cost <= _SD_BUDGET:
            ok.append((g, p, rows))
    ok.sort(key=lambda gpr: (gpr[1][2], -gpr[2], [-i for i in gpr[0][2]]))
    return [g for g, _, _ in ok[:limit]]


def _search(
    core: Array,
    k: int,
    atol: float,
    groupings: list[tuple[Groups, tuple[int, int, int]]],
    cache: dict[tuple[int, ...], Array],
) -> tuple[Array, list[Array], float] | None:
    """A verified rank-``k`` CP form by simultaneous diagonalisation and ALS polish, or None.

    Jennrich's pencil first (it needs two super-modes of size >= k); where no grouping
    allows it or it fails, De Lathauwer's generalisation (one super-mode of size >= k).
    """
    attempts: list[tuple[Groups, _Algorithm]] = [
        (g, _jennrich) for g in _jennrich_candidates(groupings, k, 4)
    ]
    attempts += [(g, _sd_cp) for g in _sd_candidates(groupings, k, 4)]
    scale = float(np.max(np.abs(core)))
    for groups, algo in attempts:
        perm = [i for g in groups for i in g]
        sizes = [math.prod(core.shape[i] for i in g) for g in groups]
        t3 = np.transpose(core, perm).reshape(sizes)
        bases = (_left_basis(core, groups[0], cache), _left_basis(core, groups[1], cache))
        rng = np.random.default_rng(0)
        for sup in algo(t3, k, bases, rng):
            shapes = [[core.shape[i] for i in g] for g in groups]
            weights, factors = _split_columns(sup, shapes)
            factors = [factors[j] for j in np.argsort(perm)]  # back to the original mode order
            if _dense_error(weights, factors, core) > _POLISH_START * scale:
                continue  # not in the basin of an exact decomposition: ALS would stagnate
            weights, factors = _polish(core, weights, factors, atol)
            err = _dense_error(weights, factors, core)
            if err <= atol:
                return weights, factors, err
    return None


def _left_basis(core: Array, modes: tuple[int, ...], cache: dict[tuple[int, ...], Array]) -> Array:
    """Left singular vectors of the unfolding with ``modes`` as rows, cached across ranks k."""
    if modes not in cache:
        cache[modes] = _left_svd(_unfold(core, list(modes)))[0]
    return cache[modes]


def _jennrich(
    t3: Array, k: int, bases: tuple[Array, Array], rng: np.random.Generator
) -> Iterator[list[Array]]:
    """Super-mode factors ``[A, B, C]`` by Jennrich's simultaneous diagonalisation.

    Projected onto the top-k left singular vectors of the A and B unfoldings, the slices
    ``M_x = T x_C x`` are ``A' diag(C^T x) B'^T`` with invertible k x k ``A'``, ``B'``; the
    eigenvectors of ``M_x M_y^+`` are the columns of ``A'``. Yields one candidate per random
    pencil that has real eigenvalues (two pencils at most).
    """
    ua, ub = bases[0][:, :k], bases[1][:, :k]
    if ua.shape[1] < k or ub.shape[1] < k:
        return
    proj = _mode_product(_mode_product(t3, ua.T, 0), ub.T, 1)  # (k, k, I_C)
    for _ in range(_PENCILS):
        x, y = rng.standard_normal((2, t3.shape[2]))
        vecs = _pencil_eigenvectors(proj @ x, proj @ y)
        if vecs is not None:
            yield _complete_from_a(t3, ua @ vecs)


def _sd_cp(
    t3: Array, k: int, bases: tuple[Array, Array], rng: np.random.Generator
) -> Iterator[list[Array]]:
    """Super-mode factors ``[A, B, C]`` by rank-1 detection and simultaneous diagonalisation.

    For ``C`` of full column rank, the top-k left singular vectors ``F`` of the ``(A B) x C``
    unfolding satisfy ``A (.) B = F W``; the bilinear map ``phi`` of 2 x 2 minors vanishes on
    rank-1 matrices, so the symmetric ``M`` with ``sum_rs M_rs phi(F_r, F_s) = 0`` form a
    k-dimensional space ``W D W^T`` whose pencil has the columns of ``W`` as eigenvectors
    (De Lathauwer 2006, Sections 2-4). ``A`` and ``B`` are first compressed to at most k rows,
    and at most ``4 k (k + 1) / 2`` minors (a random subset) are used.
    """
    ua, ub = bases[0][:, :k], bases[1][:, :k]
    small = _mode_product(_mode_product(t3, ua.T, 0), ub.T, 1)
    ia, ib = ua.shape[1], ub.shape[1]
    u, s, _ = _svd(small.reshape(ia * ib, -1))
    if s.size < k or not s[k - 1] > _LOWER_BOUND_RTOL * s[0]:
        return  # C has no k independent columns: this grouping cannot see rank k
    f = u[:, :k] * s[:k]
    kernel = _rank1_detection_kernel(f.T.reshape(k, ia, ib), rng)
    if kernel is None:
        return
    r, q = np.triu_indices(k)
    mats = np.zeros((k, k, k))
    mats[:, r, q] = kernel
    mats[:, q, r] = kernel
    for _ in range(_PENCILS):
        x, y = rng.standard_normal((2, k))
        w = _pencil_eigenvectors(np.tensordot(x, mats, 1), np.tensordot(y, mats, 1))
        if w is None:
            continue
        ab = f @ w
        a, b = np.empty((ia, k)), np.empty((ib, k))
        for col in range(k):
            a[:, col], b[:, col] = _leading_pair(ab[:, col].reshape(ia, ib))
        a, b = ua @ a, ub @ b
        kr = _khatri_rao([a, b])
        c = _lstsq(kr, t3.reshape(kr.shape[0], -1)).T
        yield [a, b, c]


def _rank1_detection_kernel(e: Array, rng: np.random.Generator) -> Array | None:
    """The k vectors ``theta`` (upper triangles of symmetric ``M``) with
    ``sum_rs M_rs phi(E_r, E_s) = 0`` for the k matrices ``e[r]``, or None unless the kernel
    is exactly k-dimensional (up to rounding)."""
    k, ia, ib = e.shape
    i1, i2 = np.triu_indices(ia, 1)
    j1, j2 = np.triu_indices(ib, 1)
    r, q = np.triu_indices(k)
    n_minors = i1.size * j1.size
    pick = np.arange(n_minors)
    if n_minors > 4 * r.size:  # many more minors than unknowns: a random subset
        pick = np.sort(rng.choice(n_minors, 4 * r.size, replace=False))
    ii, jj = np.divmod(pick, j1.size)
    a11, a22 = e[:, i1[ii], j1[jj]], e[:, i2[ii], j2[jj]]
    a12, a21 = e[:, i1[ii], j2[jj]], e[:, i2[ii], j1[jj]]
    phi = a11[r] * a22[q] + a11[q] * a22[r] - a12[r] * a21[q] - a12[q] * a21[r]
    phi[r != q] *= 2.0  # M_rs and M_sr share one unknown
    # The kernel from the small triangular factor: QR then SVD, never a basis of the minors.
    tri = np.linalg.qr(phi.T, mode="r") if phi.shape[1] > phi.shape[0] else phi.T
    try:
        _, sv, vt = np.linalg.svd(tri, full_matrices=True)
    except np.linalg.LinAlgError:
        return None
    sv = np.concatenate([sv, np.zeros(vt.shape[0] - sv.size)])
    if not (sv[-k - 1] > _LOWER_BOUND_RTOL * sv[0] and sv[-k] <= _KERNEL_RTOL * sv[0]):
        return None  # no k-dimensional kernel: not rank k, or not unique at rank k
    return vt[-k:]


def _pencil_eigenvectors(mx: Array, my: Array) -> Array | None:
    """Eigenvectors of ``mx pinv(my)``, or None if the eigenvalues are materially complex.

    A repeated eigenvalue (components whose pencil-mode columns are parallel, like the
    zero-sum next-state columns of a mixture with two next states) has a whole eigenspace,
    in which ``eig`` may return nearly dependent vectors; it is replaced by an orthonormal
    basis of the null space of ``M - lambda I``. Any basis of it gives a valid decomposition.
    """
    m = mx @ np.linalg.pinv(my)
    try:
        vals, vecs = np.linalg.eig(m)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(vecs))):
        return None
    scale = max(float(np.max(np.abs(vals))), np.finfo(float).tiny)
    # eig returns complex arrays whenever one eigenvalue is complex; a materially complex
    # pair means no real rank-k decomposition is seen from this pencil.
    if np.iscomplexobj(vals) and float(np.max(np.abs(vals.imag))) > _IMAG_RTOL * scale:
        return None
    vals, vecs = np.real(vals), np.real(vecs)
    order = np.argsort(vals)
    vals, vecs = vals[order], vecs[:, order]
    breaks = np.flatnonzero(np.diff(vals) > _CLUSTER_RTOL * scale) + 1
    for idx in np.split(np.arange(vals.size), breaks):
        if idx.size > 1:
            shifted = m - vals[idx].mean() * np.eye(m.shape[0])
            vecs[:, idx] = _svd(shifted)[2][-idx.size :].T
    return vecs


def _complete_from_a(t3: Array, a: Array) -> list[Array]:
    """``[A, B, C]`` from ``A``: each row of ``pinv(A) T_(A)`` is ``vec(b_r c_r^T)``."""
    k = a.shape[1]
    ia, ib, ic = t3.shape
    kr = _lstsq(a, t3.reshape(ia, -1))  # (k, I_B I_C)
    b, c = np.empty((ib, k)), np.empty((ic, k))
    for r in range(k):
        b[:, r], c[:, r] = _leading_pair(kr[r].reshape(ib, ic))
    return [a, b, c]


def _split_columns(sup: list[Array], mode_shapes: list[list[int]]) -> tuple[Array, list[Array]]:
    """Split every super-mode column into the outer product of its modes' unit columns.

    Exact when the tensor has rank k: a super-mode column is then the vectorised outer
    product of its modes' columns.
    """
    k = sup[0].shape[1]
    weights = np.ones(k)
    factors: list[Array] = []
    for mat, shapes in zip(sup, mode_shapes, strict=True):
        cols = [_rank1_split(mat[:, r], shapes) for r in range(k)]
        weights *= np.array([w for w, _ in cols])
        factors.extend(np.stack([vs[j] for _, vs in cols], axis=1) for j in range(len(shapes)))
    return weights, factors


def _rank1_split(v: Array, shapes: list[int]) -> tuple[float, list[Array]]:
    """``v ~ w vec(v_1 (x) ... (x) v_m)`` with unit ``v_j``, by successive leading pairs."""
    out: list[Array] = []
    rest = v
    for size in shapes[:-1]:
        left, rest = _leading_pair(rest.reshape(size, -1))
        nrm = float(np.linalg.norm(left))
        out.append(left / nrm if nrm > 0 else left)
        rest = rest * nrm
    nrm = float(np.linalg.norm(rest))
    out.append(rest / nrm if nrm > 0 else rest)
    return nrm, out


def _leading_pair(x: Array) -> tuple[Array, Array]:
    """``(s u, v)`` for the leading singular triple of a matrix that should be rank 1.

    Small matrices by SVD; larger ones by two power steps from the largest column, which is
    exact for a rank-1 matrix and accurate to ``(s_2 / s_1)^2`` otherwise, in ``O(size)``.
    """
    if x.size <= 4096:
        u, s, vt = _svd(x)
        return u[:, 0] * s[0], vt[0]
    u = x[:, int(np.argmax(np.einsum("ij,ij->j", x, x)))]
    for _ in range(2):
        nrm = float(np.linalg.norm(u))
        if nrm == 0.0:
            return np.zeros(x.shape[0]), np.zeros(x.shape[1])
        v = x.T @ (u / nrm)
        nv = float(np.linalg.norm(v))
        if nv == 0.0:
            return np.zeros(x.shape[0]), np.zeros(x.shape[1])
        v = v / nv
        u = x @ v
    return u, v


# ------------------------------------------------------------------------- ALS polish
def _khatri_rao(mats: Sequence[Array]) -> Array:
    """Column-wise Kronecker product, rows in C order of the modes (last fastest)."""
    if len(mats) == 1:
        return np.asarray(mats[0], dtype=float)
    return np.asarray(tl.tenalg.khatri_rao(list(mats)), dtype=float)


def _polish(
    t: Array, weights: Array, factors: list[Array], atol: float
) -> tuple[Array, list[Array]]:
    """ALS sweeps, then Levenberg-Marquardt steps if ALS crawls, until max error <= atol/2.

    ALS converges linearly, slowly when the factors are nearly collinear (the generators'
    nonnegative factors, or a rank above two mode sizes); from the close start that the
    algebraic step gives, Gauss-Newton converges quadratically. It forms the ``P x P``
    normal matrix (``P = k sum_i I_i`` parameters), so it runs only for ``P <= 1000``, and
    only from within ``1e-6`` (relative max error) of the input.
    """
    small = weights.shape[0] * sum(t.shape) <= _LM_MAX_PARAMS
    # A diverging step may overflow; such candidates fail the finite dense check instead.
    with np.errstate(over="ignore", invalid="ignore"):
        factors, err = _als(t, _balance(weights, factors), atol, _POLISH_SWEEPS, stop_early=small)
        if 0.5 * atol < err <= _LM_START * float(np.max(np.abs(t))) and small:
            factors = _levenberg_marquardt(t, _balance(*_normalise(factors)), atol, _LM_STEPS)
        return _normalise(factors)


def _balance(weights: Array, factors: list[Array]) -> list[Array]:
    """Unit-norm factors rescaled so every mode carries ``|w_r|^(1/d)`` (the sign in mode 0)."""
    root = np.abs(weights) ** (1.0 / len(factors))
    out = [f * root for f in factors]
    out[0] = out[0] * np.where(weights < 0, -1.0, 1.0)
    return out


def _als(
    t: Array, factors: list[Array], atol: float, n_iter: int, *, stop_early: bool
) -> tuple[list[Array], float]:
    """Alternating least squares until the max error is <= atol/2: ``(factors, max error)``.

    Written here rather than calling tensorly's ``parafac`` for two reasons: each mode is
    solved by ``lstsq`` on the Khatri-Rao matrix, not by the normal equations, whose squared
    condition number loses the last digits on the nearly parallel factors of the generators;
    and the stopping rule is the max-norm error this module must certify, checked for the
    price of one matrix product per sweep. With ``stop_early``, stops when ten sweeps fail to
    halve the error (a faster method takes over).
    """
    d = t.ndim
    factors = [f.copy() for f in factors]
    errors: list[float] = []
    for _ in range(n_iter):
        for i in range(d):
            kr = _khatri_rao([factors[j] for j in range(d) if j != i])
            unf = _unfold(t, [i])
            sol = _lstsq(kr, unf.T)  # (k, I_i)
            factors[i] = sol.T
            if i < d - 1:  # keep the scale in the factor about to be solved
                nrm = np.linalg.norm(factors[i], axis=0)
                nrm = np.where(nrm > 0, nrm, 1.0)
                factors[i] = factors[i] / nrm
                factors[i + 1] = factors[i + 1] * nrm
        errors.append(float(np.max(np.abs(kr @ sol - unf.T))))
        if not math.isfinite(errors[-1]) or errors[-1] <= 0.5 * atol:
            break
        if stop_early and len(errors) > 10 and errors[-1] > 0.5 * errors[-11]:
            break
    return factors, errors[-1] if errors else math.inf


def _levenberg_marquardt(t: Array, factors: list[Array], atol: float, n_iter: int) -> list[Array]:
    """Damped Gauss-Newton on ``0.5 ||dense(factors) - t||^2`` with the exact normal matrix.

    Stops at max error <= atol/2, after ``n_iter`` steps or after five rejected steps in a row.
    """
    f = [x.copy() for x in factors]
    res = _reconstruct(f) - t
    cost = float(np.sum(res**2))
    jtj, grad = _normal_equations(f, res)
    mu, rejected = 1e-8 * float(np.max(np.diag(jtj))), 0
    for _ in range(n_iter):
        if not float(np.max(np.abs(res))) > 0.5 * atol or rejected >= 5:
            break
        try:
            chol = scipy.linalg.cho_factor(jtj + mu * np.eye(jtj.shape[0]))
        except np.linalg.LinAlgError:
            mu, rejected = mu * 10.0, rejected + 1
            continue
        step = scipy.linalg.cho_solve(chol, -grad)
        trial, pos = [], 0
        for x in f:
            trial.append(x + step[pos : pos + x.size].reshape(x.shape))
            pos += x.size
        trial_res = _reconstruct(trial) - t
        trial_cost = float(np.sum(trial_res**2))
        if trial_cost < cost:
            f, res, cost, mu, rejected = trial, trial_res, trial_cost, mu / 10.0, 0
            jtj, grad = _normal_equations(f, res)
        else:
            mu, rejected = mu * 10.0, rejected + 1
    return f


def _normal_equations(f: list[Array], res: Array) -> tuple[Array, Array]:
    """``(J^T J, J^T r)`` of the CP map at unit-weight factors ``f``, residual ``res``.

    For ``vec(A_n)`` in row-major order ``J^T J`` has diagonal blocks ``I (x) G_n`` and
    off-diagonal blocks ``[(i, r), (j, s)] = A_n[i, s] A_m[j, r] G_nm[r, s]``, with ``G_n``,
    ``G_nm`` the Hadamard products of the Gram matrices ``A_l^T A_l`` over ``l != n`` and
    ``l != n, m`` (Tomasi and Bro 2006, Section 2.2); ``J^T r`` is the MTTKRP of the residual.
    """
    d, k = len(f), f[0].shape[1]
    sizes = [x.shape[0] * k for x in f]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    grams = np.stack([x.T @ x for x in f])
    jtj = np.empty((offsets[-1], offsets[-1]))
    grad = np.empty(offsets[-1])
    for n in range(d):
        sn = slice(offsets[n], offsets[n + 1])
        others = [m for m in range(d) if m != n]
        grad[sn] = (_unfold(res, [n]) @ _khatri_rao([f[m] for m in others])).ravel()
        jtj[sn, sn] = np.kron(np.eye(f[n].shape[0]), np.prod(grams[others], axis=0))
        for m in others[n:]:  # m > n
            g = np.prod(grams[[q for q in others if q != m]], axis=0)
            block = np.einsum("is,jr,rs->irjs", f[n], f[m], g).reshape(sizes[n], sizes[m])
            jtj[sn, offsets[m] : offsets[m + 1]] = block
            jtj[offsets[m] : offsets[m + 1], sn] = block.T
    return jtj, grad


def _reconstruct(factors: list[Array]) -> Array:
    """The dense tensor of unit-weight factors (tensorly's ``cp_to_tensor``)."""
    return np.asarray(tl.cp_to_tensor((np.ones(factors[0].shape[1]), factors)), dtype=float)


def _normalise(factors: list[Array]) -> tuple[Array, list[Array]]:
    weights = np.ones(factors[0].shape[1])
    out = []
    for f in factors:
        nrm = np.linalg.norm(f, axis=0)
        weights = weights * nrm
        out.append(f / np.where(nrm > 0, nrm, 1.0))
    return weights, out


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
