"""The two Square Deal programs' kernels: the observed entries, cvxpy's SDP and Soft-Impute.

`_Problem` holds the distinct observed entries of the square unfolding; `_solve_cvxpy`
hands the nuclear-norm program to SCS, `_soft_impute_stage` runs singular value
thresholding at one lam. Private to the fits of `tesseract_mb.estimators.convex`.
"""

from __future__ import annotations

import importlib
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from .._validation import check_index_rows, check_int
from ..cp import check_dense_size
from ._convex_unfolding import _check_shape, square_unfolding_split, unfolding_shape

__all__ = [
    "DENSE_SVD_MAX_DIM",
    "SCS_EPS",
    "SCS_MAX_ITERS",
]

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
