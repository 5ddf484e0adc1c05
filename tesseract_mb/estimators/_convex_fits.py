"""Square Deal's public fits: `fit_square_deal`, `fit_square_deal_cv` and `lam_max`.

The driver of the completion: argument checks, the solver choice, the lam path or its
held-out choice, and the `ConvexFit` built from the solvers' answer. Used by the
model estimator of `tesseract_mb.estimators.convex`, which re-exports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _parallel
from .._validation import as_generator, check_choice, check_float, check_int
from ..exceptions import ConvergenceWarning, DenseSizeError
from ._convex_results import RANK_RTOL, ConvexCVFit, ConvexFit, _numerical_rank
from ._convex_solvers import (
    _check_problem,
    _lam_max,
    _lam_path,
    _objective,
    _PathState,
    _Problem,
    _soft_impute_stage,
    _solve_cvxpy,
)
from ._convex_unfolding import DEFAULT_MAX_ENTRIES

__all__ = [
    "AUTO_CVXPY_MAX_ENTRIES",
    "CVXPY_MAX_ENTRIES",
    "LAM_GRID",
    "NOISE_FREE_LAM_RATIO",
    "SOLVERS",
    "fit_square_deal",
    "fit_square_deal_cv",
    "lam_max",
]

SOLVERS: tuple[str, ...] = ("auto", "cvxpy", "soft-impute")

#: Largest unfolding (rows * cols) that ``solver="cvxpy"`` accepts: the SDP behind
#: ``cp.normNuc`` has a (rows + cols)^2 semidefinite block; SCS takes about 1.5 s at 100 x 100.
CVXPY_MAX_ENTRIES = 20_000

#: ``solver="auto"`` uses cvxpy up to this many entries (50 x 50, well under a second) and
#: Soft-Impute above.
AUTO_CVXPY_MAX_ENTRIES = 2_500

#: Default lam grid of `fit_square_deal_cv`, in units of `lam_max` (where the
#: solution becomes zero), descending: 10^0 down to 10^-3 in eighth decades.
LAM_GRID: tuple[float, ...] = tuple(float(x) for x in np.logspace(0.0, -3.0, 25))

#: lam=None with Soft-Impute ends its path at this fraction of lam_max (the constrained
#: program is the limit lam -> 0 of the penalised one).
NOISE_FREE_LAM_RATIO = 1e-4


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
