"""CP-ALS on observed entries: alternating least squares over the sampled joint actions only.

This is Jain & Oh's (2014) alternating minimisation for tensor completion extended to order n
(ALGORITHMS.md section 2): the objective is

    sum_j c_j ||y_j - T(u_j, .)||^2 + ridge * sum_i ||A_i||_F^2

over the m distinct observed joint actions u_j with visit counts c_j and mean observations
y_j (a scalar reward, or a whole next-state fibre for a transition tensor). A full factor
matrix is updated at a time by |U| independent k x k ridge systems, solved as one stacked
array. Their normal equations are sums over the observations of each action; consecutive
modes whose joint actions number at most 4096 form a block whose rows are summed per joint
action (cell) once, while the other blocks' row products stay fixed, and each of its modes
then sums over the cells only. With prefix and suffix products over the blocks a sweep costs
O(m b k^2 + n |U| k^3) for b blocks (b = 4 at n = 10, |U| = 10), never |U|^n. After every
update the components are rebalanced across modes (same tensor, smallest ridge penalty), and
an extrapolated step is kept only when it lowers the objective, so the objective decreases
monotonically.

Speed (ALGORITHMS.md sec. 9): the per-block sort of the observations is built once per
problem (a counting sort) and inherited by the training split of `fit_cp_als_cv`, so every
sweep, restart and ridge shares it (a block sweep gives the per-mode sweep's updates up to
rounding, in fewer passes); the (k, m) work arrays are allocated once per problem and
rank, and are at most ``PIECE_ROWS`` (2^17) long: a larger problem is cut into pieces of
consecutive observations, each sorted once, whose normal equations, trailing-mode sums and
losses are added (a problem of at most 2^17 observations is one piece). Inside
`paged_fits`, a problem of more than one piece keeps its arrays on files; one of more
than ``RESIDENT_PIECES`` (2) pieces hands the pages of every piece but its first back after
every pass over it, so a fit holds about two pieces' arrays whatever its size, with the
same result to the last bit; rebalancing
touches only k x k numbers (its multipliers are folded into the next normal equations);
everything per observation is vectorised
(``np.take``, segment sums with ``np.add.reduceat``), with Python loops over modes and
actions only. `fit_cp_als_cv` ranks its ridges by one warm-started path of short fits and
stops the path once the held-out error keeps rising.

``simplex_rows=True`` fits P(s) as ``q_0(s') + sum_r (x)_i a_{r,i}(u_i) c_r(s')`` with
``sum_{s'} q_0 = 1`` and every ``c_r`` summing to zero, so every fibre P-hat(s)(u, .) sums to
one for every joint action u, exactly (DESIGN.md, "Estimators"). When every observed row sums
to one, the least-squares updates preserve both constraints by themselves; they are also
re-imposed after each update against rounding drift.

tensorly's ``parafac`` with a mask needs the dense tensor and mask (|U|^n entries): that is the
gap this module fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import (
    MAX_ITER,
    MAX_RESTARTS,
    NONE,
    SEED,
    Checked,
    Flag,
    Instance,
    Int,
    Options,
    Real,
    as_generator,
    check_choice,
    check_int,
    validate_params,
)
from ..cp import CPTensor
from ..exceptions import ConvergenceWarning
from ._als_checks import MAX_ABS_VALUE as MAX_ABS_VALUE  # re-exported
from ._als_checks import PROBLEM_CONSTRAINTS as PROBLEM_CONSTRAINTS  # re-exported (lm.py)
from ._als_checks import _check_problem as _check_problem  # re-exported (lm.py)
from ._als_checks import _check_simplex

# The layout, the sweep, the descent at one ridge and the ridge path live in private
# modules (issue 16). What other files import from here still comes from here: the names
# in __all__ (CPFit, unfolding_gram), and the others re-exported explicitly ("as" form).
from ._als_descent import WATCH_SWEEPS as WATCH_SWEEPS  # re-exported
from ._als_descent import CPFit, _fit
from ._als_path import EXTRAPOLATION_GUARD as EXTRAPOLATION_GUARD  # re-exported
from ._als_path import _extrapolates as _extrapolates  # re-exported (tests)
from ._als_path import _refit, _ridge_path
from ._als_problem import _Problem as _Problem  # re-exported (tests)
from ._als_problem import mean_power, paged_fits, unfolding_gram

__all__ = [
    "INITS",
    "RIDGE_GRID",
    "SOLVERS",
    "CPFit",
    "CVFit",
    "ConvergenceWarning",
    "fit_cp_als",
    "fit_cp_als_cv",
    "paged_fits",
    "refit_cp_als",
    "ridge_unit",
    "unfolding_gram",
]

INITS: tuple[str, ...] = ("svd", "random")

#: Solvers of `fit_cp_als`: alternating least squares, or Levenberg-Marquardt (lm.py).
SOLVERS: tuple[str, ...] = ("als", "lm")


@validate_params(
    **PROBLEM_CONSTRAINTS,
    ridge=Real(0.0),
    simplex_rows=Flag(),
    init=Checked("'svd', 'random' (with solver='lm' also 'auto', 'signs') or a CP tensor"),
    n_restarts=Int(1, MAX_RESTARTS),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    extrapolate=Flag(),
    solver=Options(SOLVERS),
    rng=SEED,
)
def fit_cp_als(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    ridge: float = 1e-9,
    simplex_rows: bool = False,
    init: str | CPTensor = "svd",
    n_restarts: int = 1,
    max_iter: int = 500,
    tol: float = 1e-8,
    extrapolate: bool = True,
    solver: str = "als",
    rng: int | np.random.Generator | None = None,
) -> CPFit:
    """Fit a rank-``rank`` CP tensor to observed entries by alternating least squares.

    Parameters
    ----------
    coords : int array (m, n)
        Distinct observed joint actions.
    values : float array (m,) or (m, d)
        Mean observation at each; with shape (m, d) the tensor has a trailing dense mode of
        size d (the next state) and every fibre ``T(u_j, .)`` is observed.
    shape : tuple of int
        Sizes of the n joint-action modes.
    rank : int >= 1
        Number of free components (with ``simplex_rows`` the intercept q_0 comes on top).
    counts : array (m,), optional
        Weights (visit counts); default ones.
    ridge : float >= 0, default 1e-9
        Penalty on the squared Frobenius norms of the factors (absolute, in units of the
        count-weighted squared error). Noisy data needs a larger, data-chosen value: see
        `fit_cp_als_cv`.
    simplex_rows : bool, default False
        Constrain every fibre over the trailing mode to sum to one (needs (m, d) values).
    init : {"svd", "random"} or CPTensor, default "svd"
        "svd": leading eigenvectors of the Gram matrices of the zero-filled unfoldings
        (Jain & Oh's initialisation); "random": uniform positive factors; a CPTensor: warm
        start. Restarts after the first are random. With ``solver="lm"``, "svd" is LM's
        "auto" start (`tesseract_mb.estimators.lm.fit_cp_lm`: for signed values, magnitudes
        from a nonnegative fit and signs solved exactly).
    n_restarts : int >= 1, default 1
        Independent fits; the lowest objective wins.
    max_iter : int >= 1, default 500
    tol : float > 0, default 1e-8
        Stop when a sweep changes the fitted values at the observed entries by less than
        ``tol`` relative to their norm (count-weighted).
    extrapolate : bool, default True
        After each sweep try the extrapolated point ``x + beta (x - x_prev)`` and keep it
        if it lowers the objective (Ang & Gillis' HER, step adapted between 0 and 1): the
        objective still never increases, and on nearly collinear factors the tolerance is
        met in about 0.6 times the sweeps (measured on fully observed rank-4 tensors).
    solver : {"als", "lm"}, default "als"
        "lm": Levenberg-Marquardt (`tesseract_mb.estimators.lm.fit_cp_lm`, all factors at
        once, restarts chosen on held-out entries; scalar values without ``simplex_rows``
        only; ``extrapolate`` does not apply). On nonnegative noise-free problems it
        recovers as often as ALS at 1-7x its speed (``benchmarks/bench_recovery.py``).
    rng : int, Generator or None

    Returns
    -------
    CPFit
        With ``solver="lm"`` an `~tesseract_mb.estimators.lm.LMFit` (held-out diagnostics).

    Warns
    -----
    ConvergenceWarning
        If the winning restart hit ``max_iter``.

    References
    ----------
    Jain & Oh (2014), "Provable tensor factorization with missing data"; ALGORITHMS.md sec. 2.

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate, relative_error
    >>> rng = np.random.default_rng(0)
    >>> truth = random_cp((6, 6, 6), 2, rng=rng)
    >>> coords = np.unique(rng.integers(0, 6, size=(150, 3)), axis=0)
    >>> fit = fit_cp_als(coords, evaluate(truth, coords), (6, 6, 6), 2, n_restarts=3, rng=1)
    >>> bool(relative_error(fit.cp, truth) < 1e-6)
    True
    """
    f = "fit_cp_als"
    if solver == "lm":
        if simplex_rows or np.ndim(values) != 1:
            raise ValueError(
                "solver='lm' of fit_cp_als fits scalar values (shape (m,)) without "
                "simplex_rows; use solver='als' for tensors with a trailing mode."
            )
        from .lm import fit_cp_lm  # lm builds on this module's CPFit: imported on use

        return fit_cp_lm(
            coords,
            values,
            shape,
            rank,
            counts=counts,
            ridge=ridge,
            # "svd", the default here, is LM's default there: its SVD start for nonnegative
            # values, its sign-solving start for signed ones.
            init="auto" if isinstance(init, str) and init == "svd" else init,
            n_restarts=n_restarts,
            max_iter=max_iter,
            tol=tol,
            rng=rng,
        )
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    if isinstance(init, str):
        check_choice(init, "init", INITS, func=f)
    _check_simplex(y, simplex_rows, trailing)
    pb = _Problem(idx, y, c, shape, trailing, simplex_rows)
    return _fit(
        pb,
        rank,
        ridge,
        init,
        n_restarts,
        max_iter,
        tol,
        as_generator(rng),
        warn=True,
        accelerate=bool(extrapolate),
    ).fit


@dataclass(frozen=True)
class CVFit:
    """Result of `fit_cp_als_cv`: the refit on all data and the validation curve.

    Attributes
    ----------
    fit : CPFit
        Fit on every observation with the selected ridge.
    ridges, scores : float arrays
        The candidates' ridges and held-out count-weighted squared errors; candidate 0
        (ridge ``inf``) is the constant tensor. Ridges past the path's early stop (see
        ``patience`` in `fit_cp_als_cv`) are not fitted: their scores are ``inf`` (never
        selected; ``np.argmin(scores)`` stays the selected candidate).
    ridge : float
        The selected ridge (``inf`` if the constant tensor won).
    """

    fit: CPFit
    ridges: NDArray[np.float64]
    scores: NDArray[np.float64]
    ridge: float

    @property
    def cp(self) -> CPTensor:
        """The fitted tensor."""
        return self.fit.cp


#: Sweep cap of the fits along the ridge path: they only rank the ridges (the final refit
#: runs to ``tol``), and a revived component can otherwise spend 100 sweeps per ridge.
#: Measured on the n = 10 job of issue 13 (N = 2.5e4 to 1e6): 15 sweeps choose the ridges
#: that 30 do, or better ones; 10 lose 30 % accuracy at N = 1e5, 6 pick a tiny ridge.
PATH_MAX_ITER = 15

#: Default ridge grid, in units of mean(y^2) / tau^2 (tau: the typical factor entry).
RIDGE_GRID: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0, 0.3, 0.1, 0.01, 1e-9)


def ridge_unit(values: ArrayLike, counts: ArrayLike | None, rank: int, order: int) -> float:
    """The natural scale of the ridge: mean(y^2) / tau^2 with tau = (rms(y) / rank)^(1/order).

    With balanced factors, each factor entry of a rank-k order-n tensor whose entries have
    root mean square rms is about (rms / k)^(1/n); a ridge of this unit weighs one squared
    factor entry like one squared observation.
    """
    y = np.asarray(values, dtype=float)
    y = y if y.ndim == 2 else y[:, None]
    c = np.ones(y.shape[0]) if counts is None else np.asarray(counts, dtype=float)
    return _unit_of_power(mean_power(y, c), rank, order)


def _unit_of_power(power: float, rank: int, order: int) -> float:
    """`ridge_unit` from the count-weighted mean power of the values."""
    if power <= 0:
        return 1.0
    tau2 = (np.sqrt(power) / rank) ** (2.0 / order)
    return power / tau2


@validate_params(
    **PROBLEM_CONSTRAINTS,
    ridges=Checked("non-negative finite ridge values, or None"),
    holdout=Real(0.0, 0.5, low_open=True),
    simplex_rows=Flag(),
    init=Checked("'svd', 'random' or a CP tensor"),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    path_tol=Real(0.0, low_open=True),
    patience=(Int(1, MAX_ITER), NONE),
    refine_init=Flag(),
    rng=SEED,
)
def fit_cp_als_cv(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    ridges: ArrayLike | None = None,
    holdout: float = 0.2,
    simplex_rows: bool = False,
    init: str | CPTensor = "svd",
    max_iter: int = 300,
    tol: float = 1e-7,
    path_tol: float = 1e-4,
    patience: int | None = 2,
    refine_init: bool = True,
    rng: int | np.random.Generator | None = None,
) -> CVFit:
    """CP-ALS with the ridge chosen on held-out observed entries, then refit on all of them.

    Scarce, noisy data is where plain ALS overfits and blows up (ALGORITHMS.md section 8):
    the ridge has to grow with the noise. A random ``holdout`` fraction of the distinct
    observed joint actions is set aside; each ridge of the grid (descending, warm-started)
    is fitted on the rest and scored by the count-weighted squared error on the held-out
    entries; the best is refitted on everything, warm-started from its training fit.

    The path is one warm-started sequence of short fits, not a grid of full refits
    (ALGORITHMS.md sec. 9): each fit stops at ``path_tol`` or ``PATH_MAX_ITER`` sweeps, or
    as soon as its held-out error has stayed above the best candidate's (the constant
    included) for ``WATCH_SWEEPS`` sweeps; and the path ends once the live fits' held-out
    error has risen ``patience`` ridges in a row. The slow fits are those at ridges past
    the best, drifting into overfitting: they are the ones cut short.

    Parameters not listed below are those of `fit_cp_als`.

    Parameters
    ----------
    ridges : array, optional
        Absolute ridge values to try; default `RIDGE_GRID` times `ridge_unit`.
    holdout : float in (0, 0.5], default 0.2
    path_tol : float > 0, default 1e-4
        Looser tolerance (and at most ``PATH_MAX_ITER`` sweeps) for the fits along the
        ridge path: they only rank the ridges; the final refit uses ``tol`` and ``max_iter``.
    patience : int >= 1 or None, default 2
        Stop the path once the held-out error of the live (not collapsed) fits has risen
        this many ridges in a row; the ridges left are not fitted (their scores are
        ``inf``). None fits the whole grid.
    refine_init : bool, default True
        With a CP tensor as ``init`` (an earlier fit to the same kind of data, e.g.
        Algorithm 1's previous iteration), also start a fit from it at the smallest ridge,
        kept if it scores better there on held-out entries: the path meets ``init`` at the
        largest ridge first, whose shrinkage can lose an earlier fit that was already
        right. False only seeds the path with it.

    Returns
    -------
    CVFit
    """
    f = "fit_cp_als_cv"
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    grid = _ridge_grid(ridges, y, c, shape, rank, trailing, simplex_rows)
    _check_simplex(y, simplex_rows, trailing)
    if isinstance(init, str):
        check_choice(init, "init", INITS, func=f)
    gen = as_generator(rng)
    split_rng, fit_rng = gen.spawn(2)
    full_pb = _Problem(idx, y, c, shape, trailing, simplex_rows)
    m = idx.shape[0]
    # A paged problem (`paged_fits`) has its own copies on files: let go of the validated
    # arrays (a copy of the caller's when their types differ) and of the caller's, held here.
    del idx, y, c, coords, values, counts
    n_val = int(round(holdout * m))
    if n_val < 1 or m - n_val < 1:
        fit = _fit(full_pb, rank, float(grid[-1]), init, 1, max_iter, tol, fit_rng, warn=True).fit
        return CVFit(fit, grid, np.full(grid.shape, np.nan), float(grid[-1]))
    perm = split_rng.permutation(m)
    # In the rows' order: a problem's rows sorted by joint action (a grouping's) keep it,
    # and a cut problem's subsets then need no sort (`_Problem.subset`, `svd_directions`).
    val, train = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    del perm
    train_pb, val_pb = full_pb.subset(train), full_pb.subset(val)
    del train, val  # m rows together: not held while the path runs
    scores, candidates = _ridge_path(
        train_pb,
        val_pb,
        grid,
        rank,
        init,
        (min(max_iter, PATH_MAX_ITER), max(tol, path_tol)),
        patience,
        fit_rng,
        refine_init,
    )
    del train_pb, val_pb  # their arrays (and files) go before the refit
    best = int(np.argmin(scores))
    all_ridges = np.concatenate([[np.inf], grid])
    ridge = float(all_ridges[best])
    fit = _refit(full_pb, rank, ridge, candidates[best], (max_iter, tol), fit_rng)
    return CVFit(fit, all_ridges, scores, ridge)


@validate_params(
    **{k: v for k, v in PROBLEM_CONSTRAINTS.items() if k != "rank"},  # the rank is chosen's
    chosen=Instance(CVFit, "a fit_cp_als_cv result (CVFit) of the same shape"),
    simplex_rows=Flag(),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    rng=SEED,
)
def refit_cp_als(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    chosen: CVFit,
    *,
    counts: ArrayLike | None = None,
    simplex_rows: bool = False,
    max_iter: int = 300,
    tol: float = 1e-7,
    rng: int | np.random.Generator | None = None,
) -> CVFit:
    """A validated fit refitted on more entries at the ridge it was validated at.

    ``chosen`` is a `fit_cp_als_cv` result on part of these entries (the training side of a
    rank choice, `tesseract_mb.estimators.ranks.select_rank`). Its ridge is kept: choosing
    it again by a second split of all the entries would validate a second time what the
    first split already did, and at a tiny ridge the second path's winner can be a swamp
    fit that interpolates the behaviour policy's entries and extrapolates wildly elsewhere
    (measured in Algorithm 1 on the rank-8 tensor game, docs/planning.md: a whole-tensor
    error of 7.4 from a candidate at 0.14). The refit starts from ``chosen``'s tensor; as
    in `fit_cp_als_cv`, one that drifts into a wild extrapolation is replaced by it. The
    constant tensor (ridge ``inf``) is recomputed on all the entries. ``chosen`` must have
    been fitted with the same ``simplex_rows``.

    Parameters not listed below are those of `fit_cp_als_cv`.

    Parameters
    ----------
    chosen : CVFit
        The validated fit, on (part of) the same joint-action space.

    Returns
    -------
    CVFit
        The refit, with ``chosen``'s ridge and validation curve.
    """
    f = "refit_cp_als"
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    _check_simplex(y, simplex_rows, trailing)
    want = shape + ((y.shape[1],) if trailing else ())
    got = tuple(int(m.shape[0]) for m in chosen.cp.factors)
    if got != want:
        raise ValueError(
            f"The 'chosen' parameter of {f} must be a fit of shape {want} (the data's); "
            f"got a fit of shape {got}."
        )
    pb = _Problem(idx, y, c, shape, trailing, simplex_rows)
    del idx, y, c, coords, values, counts  # as in fit_cp_als_cv
    rank = int(chosen.cp.weights.shape[0]) - (1 if simplex_rows else 0)
    winner = chosen.fit if math.isfinite(chosen.ridge) else None
    fit = _refit(pb, rank, chosen.ridge, winner, (max_iter, tol), as_generator(rng))
    return CVFit(fit, chosen.ridges, chosen.scores, chosen.ridge)


def _ridge_grid(
    ridges: ArrayLike | None,
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    trailing: bool,
    simplex_rows: bool,
) -> NDArray[np.float64]:
    """The ridges of `fit_cp_als_cv`, descending: the given ones (checked), or the default grid."""
    if ridges is None:
        order = len(shape) + (1 if trailing else 0)
        # With simplex rows the free components fit y - q_0, so that is the signal's scale.
        shift = (c @ y) / c.sum() if simplex_rows else None
        unit = _unit_of_power(mean_power(y, c, shift), rank, order)
        return np.array(RIDGE_GRID) * unit
    grid = np.sort(np.asarray(ridges, dtype=float))[::-1]
    if grid.ndim != 1 or grid.size == 0 or not np.all(np.isfinite(grid)) or grid.min() < 0:
        raise ValueError(
            "The 'ridges' parameter of fit_cp_als_cv must be non-negative finite numbers."
        )
    return grid
