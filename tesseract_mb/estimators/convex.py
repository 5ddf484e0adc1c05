"""Square Deal: nuclear-norm completion of the most square unfolding (a convex reference).

Mu, Huang, Wright & Goldfarb (2014) recover a low-CP-rank order-n tensor from few entries by
minimising the nuclear norm of its *square unfolding*

    X_[j] = reshape(X, prod_{i<j} I_i, prod_{i>=j} I_i)      (0-based modes, C order),

with the split j chosen to make the matrix as square as possible; its rank is at most the CP
rank, and O(k |U|^ceil(n/2)) measurements suffice instead of the |U|^n of a tabular method
(ALGORITHMS.md, section 6). Two programs are solved:

- noise-free (``lam=None``): ``min ||X_[j]||_*`` subject to ``X[u_j] = y_j`` on the observed
  entries;
- noisy (``lam > 0``): ``min 1/2 sum_j c_j (X[u_j] - y_j)^2 + lam ||X_[j]||_*``, with c_j the
  visit counts and y_j the mean observation at joint action u_j.

``solver="cvxpy"`` hands the program to cvxpy (``cp.normNuc``, an SDP) and is allowed for
unfoldings of at most `CVXPY_MAX_ENTRIES` entries; ``solver="soft-impute"`` runs
Soft-Impute (Mazumder, Hastie & Tibshirani 2010), singular value thresholding along a
warm-started path of lam values. `fit_square_deal_cv` picks lam on held-out entries.

This is a REFERENCE method: the unfolding is a dense (rows x cols) matrix with |U|^n entries,
so every fit goes through `tesseract_mb.cp.check_dense_size` (DESIGN.md, "Never
densify"). The C-order reshape makes the flat index of an entry in the tensor and in its
unfolding the same, ``row * cols + col = ravel_multi_index(u, shape)``.

cvxpy has the nuclear norm but not the unfolding, the lam path or the CP comparison;
tensorly's unfoldings are mode-i unfoldings (one mode against the rest), which are far from
square for n >= 3: that is the gap this module fills.
"""

from __future__ import annotations

import importlib
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse.linalg
import tensorly as tl
from numpy.typing import ArrayLike, NDArray

from .. import _parallel
from .._validation import as_generator, check_choice, check_float, check_index_rows, check_int
from ..cp import CPTensor, as_cp, check_dense_size, concatenate, cp_shape, from_dense
from ..exceptions import ConvergenceWarning, DenseSizeError
from ..protocols import by_state, check_batch
from ..sampling import Dataset
from ..sparse import tensor_slice
from .observations import group_observations

__all__ = [
    "AUTO_CVXPY_MAX_ENTRIES",
    "CVXPY_MAX_ENTRIES",
    "DEFAULT_MAX_ENTRIES",
    "LAM_GRID",
    "RANK_RTOL",
    "SOLVERS",
    "ConvexCVFit",
    "ConvexFit",
    "cp_unfolding",
    "fit_square_deal",
    "fit_square_deal_cv",
    "lam_max",
    "square_unfolding_split",
    "unfolding_coords",
    "unfolding_index",
    "unfolding_shape",
]

SOLVERS: tuple[str, ...] = ("auto", "cvxpy", "soft-impute")

#: Largest unfolding (rows * cols) that ``solver="cvxpy"`` accepts: the SDP behind
#: ``cp.normNuc`` has a (rows + cols)^2 semidefinite block; SCS takes about 1.5 s at 100 x 100.
CVXPY_MAX_ENTRIES = 20_000

#: ``solver="auto"`` uses cvxpy up to this many entries (50 x 50, well under a second) and
#: Soft-Impute above.
AUTO_CVXPY_MAX_ENTRIES = 2_500

#: Default size guard for the dense unfolding of Soft-Impute (one SVD per iteration).
DEFAULT_MAX_ENTRIES = 10**6

#: Numerical rank: singular values above ``RANK_RTOL * sigma_max`` count. Soft-Impute's
#: iterates are exactly thresholded (their tail is zero); cvxpy's SCS solutions at
#: eps = 1e-9 have tails below about 1e-9 sigma_max when the program is well posed.
RANK_RTOL = 1e-6

#: Default lam grid of `fit_square_deal_cv`, in units of `lam_max` (where the
#: solution becomes zero), descending: 10^0 down to 10^-3 in eighth decades.
LAM_GRID: tuple[float, ...] = tuple(float(x) for x in np.logspace(0.0, -3.0, 25))

#: Soft-Impute computes every SVD densely for matrices with min(rows, cols) up to this;
#: above it a truncated SVD (ARPACK) of the leading singular triplets is used.
DENSE_SVD_MAX_DIM = 300

#: cvxpy's solver is SCS (splitting conic solver) with these tolerances (absolute and relative
#: primal / dual residuals and gap) and iteration cap; measured here it solves the 16 x 16 to
#: 100 x 100 Square Deal SDPs in 0.02-1.6 s with recovered tensors exact to 1e-10. Clarabel
#: (interior point) was slower (0.3 s at 16 x 16, 16 s at 40 x 40) and at its default
#: tolerances reported "optimal_inaccurate" on instances SCS solves to 1e-13, so it is not used.
SCS_EPS = 1e-9
SCS_MAX_ITERS = 100_000

#: lam=None with Soft-Impute ends its path at this fraction of lam_max (the constrained
#: program is the limit lam -> 0 of the penalised one).
NOISE_FREE_LAM_RATIO = 1e-4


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


# ---------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class ConvexFit:
    """Result of `fit_square_deal`: the completed square unfolding.

    Attributes
    ----------
    matrix : float array (rows, cols), read-only
        The estimate's unfolding ``X_[split]``; ``matrix.reshape(shape)`` is the tensor.
    shape : tuple of int
        Shape of the tensor.
    split : int
        Modes ``0..split-1`` index the rows, the others the columns.
    singular_values : float array
        Singular values of ``matrix``, descending (Soft-Impute: the thresholded ones, zeros
        dropped).
    rank : int
        Numerical rank: singular values above ``rank_rtol * singular_values[0]``.
    rank_rtol : float
    solver : {"cvxpy", "soft-impute"}
        The solver used ("auto" resolved).
    backend : str
        cvxpy's conic solver ("SCS"), or how Soft-Impute's SVT computed its SVDs: "svd"
        (LAPACK), "gram-eigh" (eigenpairs of the small Gram matrix of an oblong unfolding) or
        "svds" (ARPACK's truncated SVD, min(rows, cols) > 300).
    lam : float or None
        The penalty (None: the noise-free, equality-constrained program; for Soft-Impute it
        is approximated by the path's end ``NOISE_FREE_LAM_RATIO * lam_max``).
    n_iter : int
        Solver iterations (Soft-Impute: SVT steps over the whole path).
    converged : bool
    status : str
        cvxpy's status, or "converged" / "max_iter" for Soft-Impute.
    objective : float
        ``||X_[j]||_*`` (noise-free) or ``1/2 sum_j c_j (X[u_j] - y_j)^2 + lam ||X_[j]||_*``.
    """

    matrix: NDArray[np.float64]
    shape: tuple[int, ...]
    split: int
    singular_values: NDArray[np.float64]
    rank: int
    rank_rtol: float
    solver: str
    backend: str
    lam: float | None
    n_iter: int
    converged: bool
    status: str
    objective: float

    def numerical_rank(self, rtol: float = RANK_RTOL) -> int:
        """Singular values above ``rtol * sigma_max`` (0 for the zero matrix)."""
        rtol = check_float(rtol, "rtol", low=0.0, func="ConvexFit.numerical_rank")
        return _numerical_rank(self.singular_values, rtol)

    def evaluate(self, coords: ArrayLike) -> NDArray[np.float64]:
        """Entries ``X[coords[j]]`` of the estimate for an integer array (m, n)."""
        r, c = unfolding_index(coords, self.shape, self.split)
        return np.array(self.matrix[r, c], dtype=float)

    def to_tensor(self) -> NDArray[np.float64]:
        """The estimate as an order-n array (a read-only view of ``matrix``)."""
        return self.matrix.reshape(self.shape)

    def to_cp(self) -> CPTensor:
        """The estimate in CP form, exact to 1e-12 of its largest entry (`from_dense`)."""
        return from_dense(self.to_tensor(), max_entries=None, name="ConvexFit").cp

    def distance_cp(self, cp: CPTensor) -> float:
        """``||X - T||_F`` for a CP tensor T of the same shape.

        T's unfolding comes from `cp_unfolding` (Khatri-Rao products of the factors), so
        nothing larger than the unfolding is formed, and the difference is taken entry by
        entry (no cancellation: exact to rounding, also for tiny errors).
        """
        return self._distance_and_norm(cp, "distance_cp")[0]

    def relative_error(self, cp: CPTensor) -> float:
        """``||X - T||_F / ||T||_F`` (infinite if T is zero and X is not)."""
        d, t = self._distance_and_norm(cp, "relative_error")
        if t == 0.0:
            return 0.0 if d == 0.0 else math.inf
        return d / t

    def _distance_and_norm(self, cp: CPTensor, method: str) -> tuple[float, float]:
        cp = as_cp(cp)
        if cp_shape(cp) != self.shape:
            raise ValueError(
                f"The 'cp' parameter of ConvexFit.{method} must have shape {self.shape}. "
                f"Got shape {cp_shape(cp)} instead."
            )
        t = cp_unfolding(cp, self.split, max_entries=self.matrix.size)
        t_norm = float(np.linalg.norm(t))
        t -= self.matrix
        return float(np.linalg.norm(t)), t_norm


@dataclass(frozen=True, eq=False)
class ConvexCVFit:
    """Result of `fit_square_deal_cv`: the refit on all data and the validation curve.

    Attributes
    ----------
    fit : ConvexFit
        Fit on every observed entry with the selected lam.
    lams, scores : float arrays
        The candidate lams (descending) and their count-weighted squared errors on the
        held-out entries (NaN for lams not fitted after the early stop, see ``patience``).
    lam : float
        The selected lam.
    """

    fit: ConvexFit
    lams: NDArray[np.float64]
    scores: NDArray[np.float64]
    lam: float

    def evaluate(self, coords: ArrayLike) -> NDArray[np.float64]:
        """Entries of the refitted estimate (see `ConvexFit.evaluate`)."""
        return self.fit.evaluate(coords)

    def distance_cp(self, cp: CPTensor) -> float:
        """``||X - T||_F`` (see `ConvexFit.distance_cp`)."""
        return self.fit.distance_cp(cp)

    def relative_error(self, cp: CPTensor) -> float:
        """``||X - T||_F / ||T||_F``."""
        return self.fit.relative_error(cp)


def _numerical_rank(s: NDArray[np.float64], rtol: float) -> int:
    if s.size == 0 or s[0] <= 0:
        return 0
    return int(np.count_nonzero(s > rtol * s[0]))


# ---------------------------------------------------------------------- problem checks
@dataclass(frozen=True)
class _Problem:
    """Distinct observed entries of the unfolding, sorted by flat index."""

    shape: tuple[int, ...]
    split: int
    mshape: tuple[int, int]
    rows: NDArray[np.int64]
    cols: NDArray[np.int64]
    y: NDArray[np.float64]
    c: NDArray[np.float64]

    @property
    def m(self) -> int:
        return int(self.y.shape[0])

    def subset(self, idx: NDArray[np.intp]) -> _Problem:
        return _Problem(
            self.shape,
            self.split,
            self.mshape,
            self.rows[idx],
            self.cols[idx],
            self.y[idx],
            self.c[idx],
        )


def _check_problem(
    coords: ArrayLike,
    values: ArrayLike,
    shape: Any,
    counts: ArrayLike | None,
    max_entries: Any,
    func: str,
) -> _Problem:
    """Validate, size-guard, and merge duplicate joint actions (summed counts, mean values)."""
    shape = _check_shape(shape, func)
    if max_entries is not None:
        max_entries = check_int(max_entries, "max_entries", low=1, func=func)
    j = square_unfolding_split(shape)
    mshape = unfolding_shape(shape, j)
    check_dense_size(mshape, max_entries, what=f"square unfolding (split {j}) in {func}")
    idx = check_index_rows(coords, shape, "coords", func)
    m = idx.shape[0]
    if m == 0:
        raise ValueError(f"The 'coords' parameter of {func} is empty: no observed entry.")
    y = np.asarray(values)
    if not (np.issubdtype(y.dtype, np.number) or y.dtype == bool):
        raise TypeError(
            f"The 'values' parameter of {func} must be a float array. Got dtype {y.dtype}."
        )
    y = y.astype(float)
    if y.shape != (m,):
        raise ValueError(
            f"The 'values' parameter of {func} must have shape ({m},) to match 'coords'. "
            f"Got shape {y.shape} instead."
        )
    if not np.all(np.isfinite(y)):
        raise ValueError(f"The 'values' parameter of {func} contains NaN or infinity.")
    if counts is None:
        c = np.ones(m)
    else:
        c = np.asarray(counts)
        if not np.issubdtype(c.dtype, np.number):
            raise TypeError(
                f"The 'counts' parameter of {func} must be a numeric array. Got dtype {c.dtype}."
            )
        c = c.astype(float)
        if c.shape != (m,):
            raise ValueError(
                f"The 'counts' parameter of {func} must have shape ({m},) to match 'coords'. "
                f"Got shape {c.shape} instead."
            )
        if not np.all(np.isfinite(c)) or c.min() <= 0:
            raise ValueError(
                f"The 'counts' parameter of {func} must hold finite positive weights. "
                f"Got values in [{c.min()}, {c.max()}] instead."
            )
    flat = np.ravel_multi_index(tuple(idx.T), shape)
    keys, inverse = np.unique(flat, return_inverse=True)
    inverse = inverse.ravel()
    csum = np.asarray(np.bincount(inverse, weights=c, minlength=keys.size), dtype=np.float64)
    ysum = np.asarray(np.bincount(inverse, weights=c * y, minlength=keys.size), dtype=np.float64)
    r, q = np.divmod(keys.astype(np.int64), mshape[1])
    return _Problem(shape, j, mshape, r, q, ysum / csum, csum)


def _check_lam(lam: Any, func: str) -> float | None:
    if lam is None:
        return None
    lam = check_float(lam, "lam", low=0.0, low_open=True, func=func)
    return lam


def _resolve_solver(solver: Any, mshape: tuple[int, int], func: str) -> str:
    check_choice(solver, "solver", SOLVERS, func=func)
    size = mshape[0] * mshape[1]
    if solver == "auto":
        return "cvxpy" if size <= AUTO_CVXPY_MAX_ENTRIES else "soft-impute"
    if solver == "cvxpy" and size > CVXPY_MAX_ENTRIES:
        # Not an allocation guard (check_dense_size has passed): the SDP is the limit.
        raise DenseSizeError(
            f"The 'solver' parameter of {func} is 'cvxpy', which is limited to unfoldings of "
            f"at most CVXPY_MAX_ENTRIES={CVXPY_MAX_ENTRIES} entries; the square unfolding is "
            f"{mshape[0]} x {mshape[1]} = {size} entries. Use solver='soft-impute'."
        )
    return str(solver)


def lam_max(
    coords: ArrayLike,
    values: ArrayLike,
    shape: Sequence[int],
    *,
    counts: ArrayLike | None = None,
    max_entries: int | None = DEFAULT_MAX_ENTRIES,
) -> float:
    """The smallest lam whose noisy Square Deal solution is zero: ``||P_Om(c * y)||_2``.

    Zero is optimal iff the gradient of the loss at zero, the count-weighted observed
    matrix, lies in lam times the nuclear norm's unit subdifferential (spectral norm <= lam).
    """
    p = _check_problem(coords, values, shape, counts, max_entries, "lam_max")
    return _lam_max(p)


def _lam_max(p: _Problem) -> float:
    g = np.zeros(p.mshape)
    g[p.rows, p.cols] = p.c * p.y
    small = min(p.mshape)
    if small <= DENSE_SVD_MAX_DIM:
        return float(np.linalg.norm(g, 2))
    return float(scipy.sparse.linalg.svds(g, k=1, return_singular_vectors=False)[0])


def _objective(
    x: NDArray[np.float64], s: NDArray[np.float64], p: _Problem, lam: float | None
) -> float:
    nuc = float(np.sum(s))
    if lam is None:
        return nuc
    r = x[p.rows, p.cols] - p.y
    return 0.5 * float(np.sum(p.c * r * r)) + lam * nuc


# ---------------------------------------------------------------------- cvxpy
def _solve_cvxpy(p: _Problem, lam: float | None) -> tuple[NDArray[np.float64], str, str, int, bool]:
    """Solve with SCS at eps 1e-9: (X, backend, status, iterations, solved accurately)."""
    # Imported here (cvxpy takes about a second to import) and typed Any: cvxpy's atoms are
    # re-exported dynamically, which static checkers do not see.
    cvx: Any = importlib.import_module("cvxpy")

    x = cvx.Variable(p.mshape)
    flat = p.rows * p.mshape[1] + p.cols
    at = cvx.vec(x, order="C")[flat]
    if lam is None:
        prob = cvx.Problem(cvx.Minimize(cvx.normNuc(x)), [at == p.y])
    else:
        loss = 0.5 * cvx.sum_squares(cvx.multiply(np.sqrt(p.c), at - p.y))
        prob = cvx.Problem(cvx.Minimize(loss + lam * cvx.normNuc(x)))
    with warnings.catch_warnings():
        # cvxpy warns "Solution may be inaccurate" on status optimal_inaccurate; that status
        # is returned (and raised as a ConvergenceWarning by the caller), so the duplicate
        # UserWarning is silenced here.
        warnings.filterwarnings(
            "ignore", message="Solution may be inaccurate", category=UserWarning
        )
        try:
            prob.solve(solver="SCS", eps_abs=SCS_EPS, eps_rel=SCS_EPS, max_iters=SCS_MAX_ITERS)
        except cvx.error.SolverError as exc:
            raise RuntimeError(
                f"cvxpy (SCS) failed on the Square Deal program ({p.mshape[0]} x "
                f"{p.mshape[1]} unfolding, {p.m} observed entries): {exc}. "
                "Try solver='soft-impute'."
            ) from exc
    status = str(prob.status)
    if status not in (cvx.OPTIMAL, cvx.OPTIMAL_INACCURATE) or x.value is None:
        raise RuntimeError(
            f"cvxpy (SCS) could not solve the Square Deal program ({p.mshape[0]} x "
            f"{p.mshape[1]} unfolding, {p.m} observed entries): status {status!r}. "
            "Try solver='soft-impute'."
        )
    n_iter = int(prob.solver_stats.num_iters or 0)
    value = np.ascontiguousarray(x.value, dtype=float)
    return value, "SCS", status, n_iter, status == cvx.OPTIMAL


# ---------------------------------------------------------------------- Soft-Impute
def _svt(
    z: NDArray[np.float64], thresh: float, k_hint: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], str]:
    """Singular value thresholding: U, max(s - thresh, 0) > 0 (descending), V^T, backend.

    Dense thin SVD for small matrices; otherwise ARPACK's truncated SVD of the leading
    k singular triplets, k doubled until the k-th falls below the threshold.
    """
    small = min(z.shape)
    k = k_hint + 8
    if small > DENSE_SVD_MAX_DIM and 2 * k < small:
        while True:
            v0 = rng.standard_normal(small)
            u, s, vt = scipy.sparse.linalg.svds(z, k=k, v0=v0, solver="arpack")
            order = np.argsort(s)[::-1]
            u, s, vt = u[:, order], s[order], vt[order]
            if s[-1] <= thresh:
                keep = s > thresh
                return u[:, keep], s[keep] - thresh, vt[keep], "svds"
            k *= 2
            if 2 * k >= small:
                break
    if max(z.shape) >= 2 * small:
        return _svt_gram(z, thresh)
    u, s, vt = np.linalg.svd(z, full_matrices=False)
    keep = s > thresh
    return u[:, keep], s[keep] - thresh, vt[keep], "svd"


def _svt_gram(
    z: NDArray[np.float64], thresh: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], str]:
    """SVT of an oblong matrix through the eigenpairs of its small Gram matrix.

    For a (r x c) matrix with c >= 2 r, ``eigh(Z Z^T)`` is 4-6 times faster than LAPACK's
    SVD (64 x 512: 0.5 ms against 2.4 ms). Its eigenvalues carry an absolute error of about
    eps sigma_1^2, i.e. a singular value error of eps sigma_1^2 / sigma_i, negligible for the
    singular values above the threshold that SVT keeps.
    """
    wide = z.shape[0] <= z.shape[1]
    a = z if wide else z.T
    w, u = np.linalg.eigh(a @ a.T)
    s = np.sqrt(np.maximum(w[::-1], 0.0))
    u = u[:, ::-1]
    keep = s > thresh
    u, s = u[:, keep], s[keep]
    vt = (u.T @ a) / s[:, None]
    if wide:
        return u, s - thresh, vt, "gram-eigh"
    return vt.T, s - thresh, u.T, "gram-eigh"


@dataclass
class _PathState:
    x: NDArray[np.float64]
    s: NDArray[np.float64]
    n_iter: int = 0
    backend: str = "svd"


def _soft_impute_stage(
    st: _PathState,
    p: _Problem,
    lam: float,
    *,
    max_iter: int,
    tol: float,
    rng: np.random.Generator,
) -> bool:
    """Soft-Impute at one lam: X <- SVT_{lam / L}(Z + P_Om(c (Y - Z)) / L) until it settles.

    With Z = X and unit counts (L = max(c) = 1) this is Mazumder et al.'s iteration
    ``SVT_lam(P_Om(Y) + P_Om^perp(X))``; with counts it is the proximal gradient step of step
    size 1 / max(c). Z extrapolates the last two iterates (Nesterov momentum, as in Yao &
    Kwok's accelerated Soft-Impute), reset whenever the objective would increase (O'Donoghue
    & Candes' adaptive restart): same fixed point, far fewer SVDs at small lam. Stops when
    ``||X_new - X||_F <= tol ||X_new||_F``.
    """
    step = 1.0 / float(p.c.max())
    x_prev = st.x
    t = 1.0
    obj = _objective(st.x, st.s, p, lam)
    for _ in range(max_iter):
        t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        z = st.x + ((t - 1.0) / t_next) * (st.x - x_prev) if t > 1.0 else st.x.copy()
        z[p.rows, p.cols] += step * p.c * (p.y - z[p.rows, p.cols])
        u, s, vt, st.backend = _svt(z, step * lam, st.s.size, rng)
        new = (u * s) @ vt
        st.n_iter += 1
        new_obj = _objective(new, s, p, lam)
        if new_obj > obj and t > 1.0:
            # Momentum overshot: drop it and redo the plain step from X.
            x_prev, t = st.x, 1.0
            continue
        change = float(np.linalg.norm(new - st.x))
        size = float(np.linalg.norm(new))
        x_prev, st.x, st.s, obj, t = st.x, new, s, new_obj, t_next
        if change <= tol * size or (size == 0.0 and change == 0.0):
            return True
    return False


def _lam_path(lam_top: float, lam: float, path_length: int) -> NDArray[np.float64]:
    if lam >= lam_top or path_length == 1:
        return np.array([lam])
    return np.geomspace(lam_top, lam, path_length)


# ---------------------------------------------------------------------- public fits
def _finish(
    p: _Problem,
    x: NDArray[np.float64],
    s: NDArray[np.float64] | None,
    *,
    solver: str,
    backend: str,
    lam: float | None,
    n_iter: int,
    converged: bool,
    status: str,
) -> ConvexFit:
    if s is None:
        s = np.asarray(np.linalg.svd(x, compute_uv=False), dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=float)
    x.setflags(write=False)
    s = np.asarray(s, dtype=float)
    s.setflags(write=False)
    return ConvexFit(
        matrix=x,
        shape=p.shape,
        split=p.split,
        singular_values=s,
        rank=_numerical_rank(s, RANK_RTOL),
        rank_rtol=RANK_RTOL,
        solver=solver,
        backend=backend,
        lam=lam,
        n_iter=n_iter,
        converged=converged,
        status=status,
        objective=_objective(x, s, p, lam),
    )


def _fit(
    p: _Problem,
    lam: float | None,
    solver: str,
    *,
    path_length: int,
    max_iter: int,
    tol: float,
    rng: np.random.Generator,
    warm: NDArray[np.float64] | None = None,
) -> ConvexFit:
    if solver == "cvxpy":
        x, backend, status, n_iter, ok = _solve_cvxpy(p, lam)
        return _finish(
            p, x, None, solver=solver, backend=backend, lam=lam, n_iter=n_iter, converged=ok,
            status=status,
        )  # fmt: skip
    top = _lam_max(p)
    target = NOISE_FREE_LAM_RATIO * top if lam is None else lam
    if warm is None:
        st = _PathState(np.zeros(p.mshape), np.zeros(0))
        path = _lam_path(top, target, path_length)
    else:
        st = _PathState(warm.copy(), np.asarray(np.linalg.svd(warm, compute_uv=False), float))
        st.s = st.s[st.s > 0]
        path = np.array([target])
    ok = True
    for stage_lam in path:
        ok = _soft_impute_stage(st, p, float(stage_lam), max_iter=max_iter, tol=tol, rng=rng)
    return _finish(
        p, st.x, st.s, solver=solver, backend=st.backend, lam=lam, n_iter=st.n_iter,
        converged=ok, status="converged" if ok else "max_iter",
    )  # fmt: skip


def _warn_unconverged(fit: ConvexFit, func: str, max_iter: int, tol: float) -> None:
    if fit.converged:
        return
    if fit.solver == "cvxpy":
        msg = f"{func}: cvxpy ({fit.backend}) returned status {fit.status!r}."
    else:
        msg = (
            f"{func}: Soft-Impute stopped at max_iter={max_iter} at its final lam before the "
            f"relative change of X fell below tol={tol:g}."
        )
    _parallel.warn(msg, ConvergenceWarning)


def _check_iter_args(
    path_length: Any, max_iter: Any, tol: Any, func: str
) -> tuple[int, int, float]:
    return (
        check_int(path_length, "path_length", low=1, func=func),
        check_int(max_iter, "max_iter", low=1, func=func),
        check_float(tol, "tol", low=0.0, low_open=True, func=func),
    )


def fit_square_deal(
    coords: ArrayLike,
    values: ArrayLike,
    shape: Sequence[int],
    *,
    counts: ArrayLike | None = None,
    lam: float | None = None,
    solver: str = "auto",
    max_entries: int | None = DEFAULT_MAX_ENTRIES,
    path_length: int = 10,
    max_iter: int = 2000,
    tol: float = 1e-7,
    rng: int | np.random.Generator | None = None,
) -> ConvexFit:
    """Square Deal: complete a low-CP-rank tensor by the nuclear norm of its square unfolding.

    Parameters
    ----------
    coords : int array (m, n)
        Observed joint actions. Repeated rows are merged (counts summed, values averaged with
        the counts as weights), which leaves the objective unchanged up to a constant.
    values : float array (m,)
        Mean observation at each.
    shape : sequence of int >= 1, length n >= 2
        Shape of the tensor.
    counts : float array (m,), optional
        Positive weights c_j (visit counts); default ones. Ignored by the noise-free program
        except for merging duplicates.
    lam : float > 0 or None, default None
        None: ``min ||X_[j]||_*`` subject to ``X[u_j] = y_j``. A float: minimise
        ``1/2 sum_j c_j (X[u_j] - y_j)^2 + lam ||X_[j]||_*`` (see `fit_square_deal_cv`
        to choose it, and `lam_max` for the value above which the solution is zero).
    solver : {"auto", "cvxpy", "soft-impute"}, default "auto"
        "cvxpy": SCS with eps_abs = eps_rel = 1e-9 and at most 10^5 iterations, allowed up to
        `CVXPY_MAX_ENTRIES` entries. "soft-impute":
        singular value thresholding along ``path_length`` geometric lam values from
        `lam_max` down to ``lam`` (``lam=None``: down to 1e-4 lam_max, which
        approximates the constrained program). "auto": cvxpy up to
        `AUTO_CVXPY_MAX_ENTRIES` entries, Soft-Impute above.
    max_entries : int >= 1 or None, default 10**6
        Size guard on the dense (rows x cols) unfolding (None: the package default 10**7).
    path_length : int >= 1, default 10
        Number of lam values of the Soft-Impute path (warm-started).
    max_iter : int >= 1, default 2000
        Soft-Impute iterations per lam value.
    tol : float > 0, default 1e-7
        Soft-Impute moves to the next lam when ``||X_new - X||_F <= tol ||X_new||_F``.
    rng : int, Generator or None
        Seeds the truncated SVD's starting vectors (large unfoldings only).

    Returns
    -------
    ConvexFit

    Raises
    ------
    TypeError, ValueError
        On bad input, naming the parameter.
    tesseract_mb.cp.DenseSizeError
        If the unfolding exceeds ``max_entries``, or `CVXPY_MAX_ENTRIES` with
        ``solver="cvxpy"``.
    RuntimeError
        If cvxpy returns no solution.

    Warns
    -----
    ConvergenceWarning
        If Soft-Impute hit ``max_iter`` at the final lam, or cvxpy's solution is inaccurate.

    References
    ----------
    Mu, Huang, Wright & Goldfarb (2014), "Square Deal: lower bounds and improved relaxations
    for tensor recovery"; Mazumder, Hastie & Tibshirani (2010), "Spectral regularization
    algorithms for learning large incomplete matrices" (Soft-Impute); ALGORITHMS.md sec. 6.

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate
    >>> rng = np.random.default_rng(0)
    >>> truth = random_cp((4, 4, 4, 4), 1, rng=rng, nonnegative=True)
    >>> coords = np.argwhere(rng.random((4, 4, 4, 4)) < 0.8)
    >>> fit = fit_square_deal(coords, evaluate(truth, coords), (4, 4, 4, 4), solver="cvxpy")
    >>> fit.split, fit.matrix.shape, fit.rank
    (2, (16, 16), 1)
    >>> bool(fit.relative_error(truth) < 1e-4)
    True
    """
    f = "fit_square_deal"
    lam = _check_lam(lam, f)
    check_choice(solver, "solver", SOLVERS, func=f)
    path_length, max_iter, tol = _check_iter_args(path_length, max_iter, tol, f)
    p = _check_problem(coords, values, shape, counts, max_entries, f)
    resolved = _resolve_solver(solver, p.mshape, f)
    gen = as_generator(rng)
    fit = _fit(p, lam, resolved, path_length=path_length, max_iter=max_iter, tol=tol, rng=gen)
    _warn_unconverged(fit, f, max_iter, tol)
    return fit


def fit_square_deal_cv(
    coords: ArrayLike,
    values: ArrayLike,
    shape: Sequence[int],
    *,
    counts: ArrayLike | None = None,
    lams: ArrayLike | None = None,
    holdout: float = 0.2,
    solver: str = "auto",
    max_entries: int | None = DEFAULT_MAX_ENTRIES,
    patience: int | None = 3,
    max_iter: int = 2000,
    tol: float = 1e-6,
    rng: int | np.random.Generator | None = None,
) -> ConvexCVFit:
    """Square Deal with lam chosen on held-out observed entries, then refit on all of them.

    A random ``holdout`` fraction of the distinct observed joint actions is set aside; every
    lam of the grid (descending) is fitted on the rest (one warm-started Soft-Impute path, or
    one cvxpy solve per lam) and scored by the count-weighted squared error
    ``sum_j c_j (X[u_j] - y_j)^2`` on the held-out entries; the best lam is refitted on
    every entry (Soft-Impute: warm-started from its training solution).

    Parameters not listed below are those of `fit_square_deal`.

    Parameters
    ----------
    lams : array of float > 0, optional
        Absolute lam values; default `LAM_GRID` times `lam_max` of the
        training entries (1 down to 1e-3 in eighth decades).
    holdout : float in (0, 0.5], default 0.2
    patience : int >= 1 or None, default 3
        Stop the path once the held-out error has risen this many lams in a row past its
        minimum (their scores are NaN); None fits the whole grid.
    tol : float > 0, default 1e-6
        Soft-Impute's stopping rule at every lam (see `fit_square_deal`).
    rng : int, Generator or None
        Seeds the split (and the truncated SVDs).

    Returns
    -------
    ConvexCVFit

    Raises
    ------
    ValueError
        On bad input, or fewer than 2 distinct observed entries (nothing to hold out).

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate
    >>> rng = np.random.default_rng(0)
    >>> truth = random_cp((6, 6, 6), 1, rng=rng, nonnegative=True)
    >>> coords = rng.integers(0, 6, size=(150, 3))
    >>> y = evaluate(truth, coords) + 0.01 * rng.standard_normal(150)
    >>> cv = fit_square_deal_cv(coords, y, (6, 6, 6), solver="soft-impute", rng=1)
    >>> bool(cv.relative_error(truth) < 0.2), cv.fit.split
    (True, 1)
    """
    f = "fit_square_deal_cv"
    check_choice(solver, "solver", SOLVERS, func=f)
    holdout = check_float(holdout, "holdout", low=0.0, high=0.5, low_open=True, func=f)
    _, max_iter, tol = _check_iter_args(1, max_iter, tol, f)
    if patience is not None:
        patience = check_int(patience, "patience", low=1, func=f)
    grid = None
    if lams is not None:
        grid = np.asarray(lams, dtype=float)
        if grid.ndim != 1 or grid.size == 0 or not np.all(np.isfinite(grid)) or grid.min() <= 0:
            raise ValueError(
                f"The 'lams' parameter of {f} must be a non-empty 1-d array of finite "
                f"positive floats. Got {lams!r} instead."
            )
        grid = np.sort(grid)[::-1]
    p = _check_problem(coords, values, shape, counts, max_entries, f)
    resolved = _resolve_solver(solver, p.mshape, f)
    n_val = int(round(holdout * p.m))
    if p.m < 2 or n_val < 1 or p.m - n_val < 1:
        raise ValueError(
            f"{f} needs at least 2 distinct observed entries to hold out a fraction "
            f"{holdout:g} of them. Got {p.m}."
        )
    gen = as_generator(rng)
    split_rng, fit_rng = gen.spawn(2)
    perm = split_rng.permutation(p.m)
    val, train = p.subset(perm[:n_val]), p.subset(perm[n_val:])
    if grid is None:
        grid = np.asarray(LAM_GRID) * _lam_max(train)
    scores, best_x = _cv_path(
        train, val, grid, resolved, patience=patience, max_iter=max_iter, tol=tol, rng=fit_rng
    )
    best = int(np.nanargmin(scores))
    fit = _fit(
        p,
        float(grid[best]),
        resolved,
        path_length=1,
        max_iter=max_iter,
        tol=tol,
        rng=fit_rng,
        warm=best_x if resolved == "soft-impute" else None,
    )
    _warn_unconverged(fit, f, max_iter, tol)
    return ConvexCVFit(fit=fit, lams=grid, scores=scores, lam=float(grid[best]))


def _cv_path(
    train: _Problem,
    val: _Problem,
    grid: NDArray[np.float64],
    solver: str,
    *,
    patience: int | None,
    max_iter: int,
    tol: float,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Held-out scores along the grid (NaN where not fitted), and the best training solution."""
    scores = np.full(grid.size, np.nan)
    best_x: NDArray[np.float64] | None = None
    best, worse = math.inf, 0
    st = _PathState(np.zeros(train.mshape), np.zeros(0))
    for i, lam in enumerate(grid):
        if solver == "cvxpy":
            xm = _fit(train, float(lam), solver, path_length=1, max_iter=1, tol=tol, rng=rng).matrix
        else:
            _soft_impute_stage(st, train, float(lam), max_iter=max_iter, tol=tol, rng=rng)
            xm = st.x
        r = xm[val.rows, val.cols] - val.y
        scores[i] = float(np.sum(val.c * r * r))
        if scores[i] <= best:
            best, worse = scores[i], 0
            best_x = np.array(xm, copy=True)
        else:
            worse += 1
            # The small-lam end of the path is the slow one; once the held-out error has
            # risen `patience` times in a row past its minimum, the rest is not fitted.
            if patience is not None and worse >= patience:
                break
    return scores, best_x


@dataclass(frozen=True)
class SlicedEstimate:
    """An order-(n+1) estimate P-hat(s) given by one fit per slice P-hat(s, s')."""

    slices: tuple[ConvexFit, ...]

    def slice(self, index: int) -> ConvexFit:
        """The fit of slice ``index``."""
        return self.slices[int(index)]

    def distance_cp(self, cp: CPTensor) -> float:
        """``||P-hat - P||_F`` for an order-(n+1) CP tensor P: the slices' distances combined."""
        sq = sum(fit.distance_cp(tensor_slice(cp, i)) ** 2 for i, fit in enumerate(self.slices))
        return float(np.sqrt(sq))

    def to_cp(self) -> CPTensor:
        """The order-(n+1) estimate in CP form: every slice's exact CP with e_{s'} appended."""
        parts = []
        d = len(self.slices)
        for sn, fit in enumerate(self.slices):
            cp = fit.to_cp()
            e = np.zeros((d, cp.weights.shape[0]))
            e[sn] = 1.0
            parts.append(CPTensor((cp.weights, [*cp.factors, e])))
        return concatenate(*parts)


@dataclass(frozen=True, eq=False)
class SquareDealModel:
    """Square Deal estimates of R-hat(s) and of every slice P-hat(s, s'), for every state.

    A `tesseract_mb.protocols.Model`: ``rewards`` and ``transitions`` convert the dense
    estimates to CP form exactly (`tesseract_mb.cp.from_dense`, verified to 1e-12 of the
    largest entry); ``native_rewards`` / ``native_transitions`` are the fits themselves.
    """

    reward_fits: tuple[ConvexFit, ...]
    transition_fits: tuple[SlicedEstimate, ...]
    method: str = "square-deal"
    gamma: float | None = None

    @property
    def n_states(self) -> int:
        """|S|."""
        return len(self.reward_fits)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|)."""
        return tuple(self.reward_fits[0].shape)

    @property
    def native_rewards(self) -> tuple[ConvexFit, ...]:
        """The dense fits (exact distances use them)."""
        return self.reward_fits

    @property
    def native_transitions(self) -> tuple[SlicedEstimate, ...]:
        """The dense fits of every slice (exact distances use them)."""
        return self.transition_fits

    @cached_property
    def rewards(self) -> tuple[CPTensor, ...]:
        """R-hat(s) in exact CP form."""
        return tuple(fit.to_cp() for fit in self.reward_fits)

    @cached_property
    def transitions(self) -> tuple[CPTensor, ...]:
        """P-hat(s) in exact CP form (next state last)."""
        return tuple(fit.to_cp() for fit in self.transition_fits)

    def reward_at(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """R-hat(s_j)(u_j) for a batch, read off the dense fits: (N,)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)
        return by_state(st, ac, self.n_states, lambda s, a: self.reward_fits[s].evaluate(a))

    def next_state_probs(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """P-hat(s_j)(u_j, .) for a batch, read off the dense slice fits: (N, |S|)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)

        def rows(s: int, a: NDArray[np.intp]) -> NDArray[np.float64]:
            return np.stack([fit.evaluate(a) for fit in self.transition_fits[s].slices], axis=1)

        return by_state(st, ac, self.n_states, rows, self.n_states)


def _fit_state(
    o: Any, values: NDArray[np.float64], rng: np.random.Generator, max_entries: int | None
) -> ConvexFit:
    # Soft-Impute: cvxpy's interior/conic solvers are exact but far slower for a model-sized
    # batch of fits (one per state and per next state).
    return fit_square_deal_cv(
        o.coords,
        values,
        o.shape,
        counts=o.counts,
        solver="soft-impute",
        max_entries=max_entries,
        rng=rng,
    ).fit


def _as_distribution(fits: Sequence[ConvexFit], default: NDArray[np.float64]) -> list[ConvexFit]:
    """The slices of one P-hat(s) clipped at zero, every row renormalised over s'.

    Dense, as Square Deal is: the slices' unfoldings are stacked, clipped and divided by
    their row sums (a row that clips to zero everywhere takes ``default``, the state's
    next-state frequencies); singular values and ranks are recomputed for the new matrices.
    """
    p = np.clip(np.stack([f.matrix for f in fits], axis=-1), 0.0, None)
    sums = p.sum(axis=-1, keepdims=True)
    p = np.where(sums > 0, p / np.where(sums > 0, sums, 1.0), default)
    out = []
    for sn, f in enumerate(fits):
        m = np.ascontiguousarray(p[..., sn])
        m.setflags(write=False)
        sv = np.linalg.svd(m, compute_uv=False)
        out.append(replace(f, matrix=m, singular_values=sv, rank=_numerical_rank(sv, f.rank_rtol)))
    return out


def estimate_square_deal(
    dataset: Dataset,
    *,
    max_entries: int | None = DEFAULT_MAX_ENTRIES,
    gamma: float | None = None,
    project: bool = True,
    rng: int | np.random.Generator | None = None,
) -> SquareDealModel:
    """Square Deal (lam by held-out entries) for R(s) and every P(s, s') of every state.

    A reference for small problems: each fit holds a dense square unfolding, refused above
    ``max_entries`` entries (`DenseSizeError`). Every state needs
    at least two distinct observed joint actions. With ``project`` (default) every P-hat(s)
    is made a distribution: the slices, fitted one next state at a time, are clipped at
    zero and every row renormalised (`_as_distribution`; dense, like the fits).
    """
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"The 'dataset' parameter must be a Dataset. Got {type(dataset).__name__} instead."
        )
    if gamma is not None:
        gamma = check_float(
            gamma, "gamma", low=0.0, high=1.0, high_open=True, func="estimate_square_deal"
        )
    obs = group_observations(dataset)
    check_dense_size(unfolding_shape(obs.shape), max_entries, what="square unfolding")
    streams = as_generator(rng).spawn(obs.n_states)
    rewards, transitions = [], []
    for s in range(obs.n_states):
        o = obs[s]
        if o.n_distinct < 2:
            raise ValueError(
                f"State {s} has {o.n_distinct} distinct observed joint actions; Square Deal "
                "needs at least two per state."
            )
        r_stream, *p_streams = streams[s].spawn(obs.n_states + 1)

        rewards.append(_fit_state(o, o.reward_mean, r_stream, max_entries))
        freq = o.next_freq
        slices = [
            _fit_state(o, freq[:, sn], p_streams[sn], max_entries) for sn in range(obs.n_states)
        ]
        if project:
            slices = _as_distribution(slices, o.smoothed_next)
        transitions.append(SlicedEstimate(tuple(slices)))
    return SquareDealModel(tuple(rewards), tuple(transitions), gamma=gamma)
