"""Levenberg-Marquardt CP completion: damped Gauss-Newton on the observed entries only.

The objective is that of `fit_cp_als`,

    F(A) = 1/2 sum_j c_j (y_j - sum_r prod_i A_i[u_{j,i}, r])^2 + ridge/2 sum_i ||A_i||_F^2,

but all factors move at once: each step solves ``(J^T W J + ridge I + mu D) delta = g`` with
the Jacobian J of the residuals with respect to every factor entry (Tomasi & Bro 2005,
"PARAFAC and missing values"; Tensorlab's ``cpd_nls`` for full tensors, ALGORITHMS.md sec. 9).
Residual j depends on the n rows ``A_i[u_{j,i}]`` only, with gradient blocks
``prod_{l != i} A_l[u_{j,l}]``, so J has n k non-zeros per row: ``J^T W J`` (size
``sum_i |U_i| k``) is assembled by one scatter-sum over the m observations in O(m (n k)^2),
the gradient in O(m n k), and the step is one Cholesky solve of that size. The damping
(Marquardt's ``D = diag(J^T W J)``, Nielsen's update of mu) also absorbs the scale
indeterminacy of CP. Where ALS swamps or stalls (signed or collinear factors; measured in
``benchmarks/bench_recovery.py``), second-order steps converge in tens of iterations.

Signed factors defeat every local start from n = 5 (a sign flip of a factor entry passes
through zero, so the sign pattern is a parity puzzle no descent solves). For signed values
the default start (``init="auto"`` -> ``"signs"``, `_sign_start`) takes the magnitudes from
a nonnegative fit of |y|, where the landscape is benign, and solves each component's signs
exactly, as parity equations over GF(2) from the entries it dominates, before LM polishes:
10/10 planted tensors at 8 D for n = 4-6, k = 2-3 where LM from its SVD start recovered
none (``benchmarks/bench_recovery.py``, docs/estimators.md).

Restarts are compared on held-out observed entries, not on the training objective (a fit
that interpolates the entries it saw can be wrong everywhere else, ALGORITHMS.md sec. 9); the
winner is refined on all entries, and a fit whose held-out error is far above its training
error says so in its result (``suspect``) and in a warning.

The size of ``J^T W J`` grows with ``n |U| k``, not with ``|U|^n``; `lm_cost` gives the
work per iteration, which ``fit_cp_als(solver="auto")`` uses to choose between this solver
and ALS. tensorly has no CP completion from observed entries (its ``parafac`` with a mask is
dense ALS/EM over all |U|^n entries): that is the gap this module fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _parallel
from .._validation import (
    MAX_ITER,
    MAX_RESTARTS,
    SEED,
    Checked,
    Int,
    Real,
    as_generator,
    check_choice,
    check_int,
    validate_params,
)
from ..cp import CPTensor
from ..exceptions import ConvergenceWarning, SuspectFitWarning

# The LM iteration and the starts live in private modules (issue 16). What other files
# import from here still comes from here, re-exported explicitly ("as" form).
from ._lm_core import _flat as _flat  # re-exported (tests)
from ._lm_core import _Layout as _Layout  # re-exported (tests)
from ._lm_core import _lm, _Run
from ._lm_core import _normal_equations as _normal_equations  # re-exported (tests)
from ._lm_core import _partials as _partials  # re-exported (tests)
from ._lm_core import _unflat as _unflat  # re-exported (tests)
from ._lm_starts import DOMINANCE as DOMINANCE  # re-exported
from ._lm_starts import SIGN_EPS, _initial, _sign_start
from ._lm_starts import SIGN_POLISH_ITER as SIGN_POLISH_ITER  # re-exported
from ._lm_starts import SIGN_ROUNDS as SIGN_ROUNDS  # re-exported
from ._lm_starts import _gf2_solve as _gf2_solve  # re-exported (tests)
from .als import PROBLEM_CONSTRAINTS, CPFit, _check_problem

__all__ = ["LM_INITS", "LMFit", "SuspectFitWarning", "fit_cp_lm", "lm_cost"]

LM_INITS: tuple[str, ...] = ("auto", "svd", "random", "signs")

#: Iteration cap of each restart on the training entries: LM converges in tens of steps
#: where it converges at all (measured: 12-17 at n = 6, k = 3); the winner is then refined
#: on every entry up to ``max_iter``.
RESTART_ITER = 60

#: A restart whose held-out relative error is below this has found the tensor (noise-free
#: data): the remaining restarts are skipped.
EXACT = 1e-6


@dataclass(frozen=True)
class LMFit(CPFit):
    """Result of `fit_cp_lm`: a `CPFit` with the held-out diagnostics of the restarts.

    Attributes
    ----------
    train_error, heldout_error : float
        Relative root-mean-square errors ``sqrt(sum c (y - yhat)^2 / sum c y^2)`` of the
        winning restart on the entries it was fitted on and on the held-out entries (NaN when
        nothing was held out: a single restart, or too few entries).
    restart_errors : float array
        Held-out relative error of every restart (what chose the winner).
    suspect : bool
        The held-out error is far above the training error (more than 10x and above 1e-3):
        the fit interpolates what it saw and is not to be trusted elsewhere.
    """

    train_error: float = math.nan
    heldout_error: float = math.nan
    restart_errors: NDArray[np.float64] | None = None
    suspect: bool = False


def lm_cost(n_observed: int, shape: tuple[int, ...], rank: int) -> float:
    """Floating-point work of one LM iteration: assembly m (n k)^2 plus the solve P^3 / 3."""
    n_params = sum(shape) * rank
    return float(n_observed) * (len(shape) * rank) ** 2 + n_params**3 / 3.0


def _relative(
    a: list[NDArray[np.float64]], lay: _Layout, y: NDArray[np.float64], c: NDArray[np.float64]
) -> float:
    pred, _ = _partials(a, lay)
    power = float(c @ (y * y))
    err = float(c @ ((y - pred) ** 2))
    return math.sqrt(err / power) if power > 0 else (0.0 if err == 0 else math.inf)


def _to_cp(a: list[NDArray[np.float64]]) -> CPTensor:
    norms = np.array([np.linalg.norm(f, axis=0) for f in a])
    safe = np.where(norms > 0, norms, 1.0)
    return CPTensor((np.prod(norms, axis=0), [f / s for f, s in zip(a, safe, strict=True)]))


@validate_params(
    **PROBLEM_CONSTRAINTS,
    ridge=Real(0.0),
    init=Checked(f"one of {', '.join(map(repr, LM_INITS))}, or a CP tensor"),
    n_restarts=Int(1, MAX_RESTARTS),
    holdout=Real(0.0, 0.5, low_open=True),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    rng=SEED,
)
def fit_cp_lm(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    ridge: float = 0.0,
    init: str | CPTensor = "auto",
    n_restarts: int = 3,
    holdout: float = 0.1,
    max_iter: int = 200,
    tol: float = 1e-8,
    rng: int | np.random.Generator | None = None,
) -> LMFit:
    """Fit a rank-``rank`` CP tensor to observed entries by Levenberg-Marquardt.

    Parameters
    ----------
    coords : int array (m, n)
        Observed joint actions (repeats allowed; their squared errors add up).
    values : float array (m,)
        Observation at each.
    shape : tuple of int
        Sizes of the n modes.
    rank : int >= 1
    counts : array (m,), optional
        Weights (visit counts); default ones.
    ridge : float >= 0, default 0
        Penalty on the squared Frobenius norms of the factors, as in `fit_cp_als`.
    init : {"auto", "svd", "random", "signs"} or CPTensor, default "auto"
        Start of the first restart ("svd": leading eigenvectors of the zero-filled
        unfoldings' Gram matrices; "random": Gaussian, signed factors; a CPTensor: warm
        start); restarts after the first are random. "signs" (every restart): magnitudes
        from a nonnegative fit of |values|, each component's signs solved exactly from the
        entries it dominates (parity equations over GF(2)), then LM on the values
        (`_sign_start`); the eps of `SIGN_EPS` cycles over the restarts. "auto": "signs" if
        any value is negative, else "svd".
    n_restarts : int >= 1, default 3
        With more than one, each restart is fitted on all but a ``holdout`` fraction of the
        entries (at most ``RESTART_ITER`` iterations each) and the restart with the lowest
        held-out error wins; it is then refined on every entry. A restart that predicts the
        held-out entries to ``EXACT`` (relative) ends the search.
    holdout : float in (0, 0.5], default 0.1
    max_iter : int >= 1, default 200
        LM iterations per restart (each one Cholesky solve of size ``sum(shape) * rank``).
    tol : float > 0, default 1e-8
        Stop when a step changes the fitted values by less than ``tol`` relative to their
        norm, or when the relative residual is below ``tol``.
    rng : int, Generator or None

    Returns
    -------
    LMFit

    Warns
    -----
    ConvergenceWarning
        If the final refinement hit ``max_iter``.
    SuspectFitWarning
        If the winner's held-out error is more than 10x its training error (and above 1e-3).

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate, relative_error
    >>> rng = np.random.default_rng(0)
    >>> truth = random_cp((6, 6, 6), 2, rng=rng)  # Gaussian (signed) factors
    >>> coords = np.unique(rng.integers(0, 6, size=(120, 3)), axis=0)
    >>> fit = fit_cp_lm(coords, evaluate(truth, coords), (6, 6, 6), 2, rng=1)
    >>> bool(relative_error(fit.cp, truth) < 1e-6)
    True
    """
    f = "fit_cp_lm"
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, init = _check_lm_problem(coords, values, shape, counts, init, f)
    sp = _Spec(idx, y, c, shape, rank, ridge, max_iter, tol)
    gen = as_generator(rng)
    split_rng, *streams = gen.spawn(n_restarts + 1)
    full = _Layout(idx, shape, rank)
    m = idx.shape[0]
    n_val = int(round(holdout * m)) if n_restarts > 1 else 0
    errors = np.full(n_restarts, np.nan)
    if n_val >= 1 and m - n_val >= 1:
        perm = split_rng.permutation(m)
        best, final, losses, train_err, val_err = _restart_search(
            sp, init, full, (perm[:n_val], perm[n_val:]), streams, errors
        )
    else:
        best, val_err = 0, math.nan
        final, losses, train_err = _single_start(sp, init, full, streams[0])
    suspect = _warn_lm(final, train_err, val_err, max_iter, tol)
    return LMFit(
        cp=_to_cp(final.a),
        n_iter=len(losses) - 1,
        losses=np.asarray(losses),
        converged=final.converged,
        ridge=ridge,
        restart=best,
        train_error=train_err,
        heldout_error=val_err,
        restart_errors=errors,
        suspect=suspect,
    )


def _check_lm_problem(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    counts: ArrayLike | None,
    init: str | CPTensor,
    f: str,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], str | CPTensor]:
    """Validated entries, scalar values and weights, and the start that "auto" stands for."""
    idx, y2, c, trailing = _check_problem(coords, values, shape, counts, f)
    if trailing:
        raise ValueError(
            f"The 'values' parameter of {f} must have shape ({idx.shape[0]},): one value per "
            f"entry. Got {np.shape(values)}."
        )
    y = y2[:, 0]
    if isinstance(init, str):
        check_choice(init, "init", LM_INITS, func=f)
    if isinstance(init, str) and init == "auto":
        # signed data: the sign-solving start; nonnegative: the SVD one
        init = "signs" if bool(np.any(y < 0)) else "svd"
    return idx, y, c, init


@dataclass(frozen=True, eq=False)
class _Spec:
    """A validated `fit_cp_lm` problem (entries, values, weights, shape, rank) and its settings."""

    idx: NDArray[np.int64]
    y: NDArray[np.float64]
    c: NDArray[np.float64]
    shape: tuple[int, ...]
    rank: int
    ridge: float
    max_iter: int
    tol: float


def _restart_search(
    sp: _Spec,
    init: str | CPTensor,
    full: _Layout,
    split: tuple[NDArray[np.intp], NDArray[np.intp]],
    streams: list[np.random.Generator],
    errors: NDArray[np.float64],
) -> tuple[int, _Run, list[float], float, float]:
    """Restarts on the training entries, the winner on held-out ones, refined on all entries.

    ``split`` is (held-out, training) rows; ``errors`` receives every restart's held-out
    relative error. Returns the winner, its refinement, the losses of both, and the winner's
    training and held-out errors.
    """
    val, train = split
    lay_t, lay_v = full.subset(train, sp.idx), full.subset(val, sp.idx)
    runs = []
    for r, stream in enumerate(streams):
        run = _restart(sp, init, r, train, lay_t, stream)
        errors[r] = _relative(run.a, lay_v, sp.y[val], sp.c[val])
        runs.append(run)
        if errors[r] <= EXACT:  # predicts unseen entries exactly: no restart can beat it
            break
    best = int(np.nanargmin(np.where(np.isfinite(errors), errors, np.inf)))
    train_err = _relative(runs[best].a, lay_t, sp.y[train], sp.c[train])
    val_err = float(errors[best])
    final = _lm(runs[best].a, full, sp.y, sp.c, sp.ridge, sp.max_iter, sp.tol)
    return best, final, runs[best].losses + final.losses[1:], train_err, val_err


def _restart(
    sp: _Spec,
    init: str | CPTensor,
    r: int,
    train: NDArray[np.intp],
    lay_t: _Layout,
    stream: np.random.Generator,
) -> _Run:
    """Restart ``r`` of the search, on the training entries (at most `RESTART_ITER` LM steps)."""
    idx_t, yt, ct = sp.idx[train], sp.y[train], sp.c[train]
    if init == "signs":
        eps = SIGN_EPS[r % len(SIGN_EPS)]
        return _sign_start(idx_t, yt, ct, sp.shape, sp.rank, lay_t, sp.ridge, stream, eps, sp.tol)
    start = _initial(init if r == 0 else "random", idx_t, yt, ct, sp.shape, sp.rank, stream)
    return _lm(start, lay_t, yt, ct, sp.ridge, min(sp.max_iter, RESTART_ITER), sp.tol)


def _single_start(
    sp: _Spec, init: str | CPTensor, full: _Layout, stream: np.random.Generator
) -> tuple[_Run, list[float], float]:
    """The fit from one start on every entry (one restart, or too few entries to hold out).

    Returns the final run, its losses and its relative training error.
    """
    if init == "signs":
        run = _sign_start(
            sp.idx, sp.y, sp.c, sp.shape, sp.rank, full, sp.ridge, stream, SIGN_EPS[0], sp.tol
        )
        final = _lm(run.a, full, sp.y, sp.c, sp.ridge, sp.max_iter, sp.tol)
        losses = run.losses + final.losses[1:]
    else:
        start = _initial(init, sp.idx, sp.y, sp.c, sp.shape, sp.rank, stream)
        final = _lm(start, full, sp.y, sp.c, sp.ridge, sp.max_iter, sp.tol)
        losses = final.losses
    return final, losses, _relative(final.a, full, sp.y, sp.c)


def _warn_lm(final: _Run, train_err: float, val_err: float, max_iter: int, tol: float) -> bool:
    """Warn if the final refinement did not converge or the fit is suspect; whether it is."""
    suspect = bool(val_err > max(10.0 * train_err, 1e-3))
    if not final.converged:
        _parallel.warn(
            f"fit_cp_lm stopped at max_iter={max_iter} before a step changed the fitted "
            f"values by less than tol={tol:g} (relative).",
            ConvergenceWarning,
        )
    if suspect:
        _parallel.warn(
            f"fit_cp_lm: the held-out relative error {val_err:.3g} is far above the training "
            f"error {train_err:.3g}; the fit interpolates the entries it saw (too few entries "
            "for this rank?).",
            SuspectFitWarning,
        )
    return suspect
