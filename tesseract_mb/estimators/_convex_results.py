"""Results of Square Deal: `ConvexFit` (a completed square unfolding) and `ConvexCVFit`.

The fitted objects of `tesseract_mb.estimators.convex`, with their numerical rank and
their exact comparison with a CP tensor; built by the fits, read back by ``files``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import check_float
from ..cp import CPTensor, as_cp, cp_shape, from_dense
from ._convex_unfolding import cp_unfolding, unfolding_index

__all__ = [
    "RANK_RTOL",
    "ConvexCVFit",
    "ConvexFit",
]

#: Numerical rank: singular values above ``RANK_RTOL * sigma_max`` count. Soft-Impute's
#: iterates are exactly thresholded (their tail is zero); cvxpy's SCS solutions at
#: eps = 1e-9 have tails below about 1e-9 sigma_max when the program is well posed.
RANK_RTOL = 1e-6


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
