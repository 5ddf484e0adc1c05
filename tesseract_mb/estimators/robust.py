"""Huber loss for CP completion by iteratively reweighted least squares (IRLS).

A reward log with a few gross errors (a sensor glitch, a logging bug) pulls a least-squares
fit toward them. The Huber loss is quadratic for residuals up to ``delta`` and linear beyond,
so an outlier's pull is bounded. IRLS minimises it by a sequence of weighted least-squares
fits: entry j gets weight ``c_j * min(1, delta / |r_j|)`` from the residual of the previous
fit, each fit warm-started from the last (Holland & Welsch 1977). ``delta`` defaults to
1.345 times a robust scale of the residuals (the median absolute deviation / 0.6745), the
usual choice with 95 % efficiency on Gaussian noise.

Any weighted CP completion solver can be reweighted this way; `fit_cp_huber` drives
the ridge-validated `fit_cp_als_cv` through its ``counts`` and ``init`` parameters. The first
round weighs entries by their distance from the median value, so gross errors cannot shape
the tensor the later rounds start from.
median-of-means (``method="als-mom"``) is the other defence and keeps the paper's rules;
Huber guards each fit against outlying entries, median-of-means against corrupted folds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _parallel
from .._validation import as_generator, check_float, check_int
from ..cp import CPTensor, evaluate
from ..exceptions import ConvergenceWarning
from .als import fit_cp_als_cv

__all__ = ["HuberFit", "fit_cp_huber", "huber_weights"]

#: delta = HUBER_K * robust scale: 95 % efficiency under Gaussian noise (Huber 1964).
HUBER_K = 1.345


@dataclass(frozen=True)
class HuberFit:
    """Result of `fit_cp_huber`.

    Attributes
    ----------
    cp : CPTensor
    delta : float
        The Huber threshold used in the last reweighting.
    weights : float array (m,)
        Final IRLS weights relative to the counts (1 = inlier, < 1 = down-weighted).
    n_irls : int
        Reweighting rounds run.
    """

    cp: CPTensor
    delta: float
    weights: NDArray[np.float64]
    n_irls: int

    @property
    def outliers(self) -> NDArray[np.intp]:
        """Entries the loss treated as outliers (weight below one half)."""
        return np.flatnonzero(self.weights < 0.5)


def huber_weights(residuals: ArrayLike, delta: float) -> NDArray[np.float64]:
    """IRLS weights of the Huber loss: 1 where |r| <= delta, delta / |r| beyond."""
    r = np.abs(np.asarray(residuals, dtype=float))
    return np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))


def _robust_scale(r: NDArray[np.float64]) -> float:
    mad = float(np.median(np.abs(r - np.median(r)))) / 0.6745
    return mad if mad > 0 else float(np.sqrt(np.mean(r * r)))


def fit_cp_huber(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    delta: float | None = None,
    holdout: float = 0.2,
    n_irls: int = 10,
    tol: float = 1e-4,
    rng: int | np.random.Generator | None = None,
) -> HuberFit:
    """Fit a rank-``rank`` CP tensor to observed scalar entries under the Huber loss.

    Parameters
    ----------
    coords, values, shape, rank, counts
        As in `fit_cp_als` (scalar values only).
    delta : float > 0, optional
        Huber threshold in the units of ``values``; default 1.345 times the robust scale
        (MAD) of the least-squares fit's residuals, re-estimated every round.
    holdout : float in (0, 0.5], default 0.2
        Held-out fraction of each round's ridge choice (`fit_cp_als_cv`).
    n_irls : int >= 1, default 10
        Maximum reweighting rounds.
    tol : float > 0, default 1e-4
        Stop when no weight changes by more than ``tol``.
    rng : int, Generator or None

    Returns
    -------
    HuberFit

    Examples
    --------
    A rank-2 tensor observed at 299 entries with small noise, 14 of them (5 %) off by +5:

    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate, relative_error
    >>> rng = np.random.default_rng(1)
    >>> truth = random_cp((8, 8, 8), 2, rng=rng, nonnegative=True)
    >>> coords = np.unique(rng.integers(0, 8, size=(450, 3)), axis=0)
    >>> y = evaluate(truth, coords) + 0.01 * rng.standard_normal(len(coords))
    >>> bad = rng.choice(len(y), len(y) // 20, replace=False)
    >>> y[bad] += 5.0
    >>> fit = fit_cp_huber(coords, y, (8, 8, 8), 2, rng=1)
    >>> bool(relative_error(fit.cp, truth) < 0.05), bool(set(bad) <= set(fit.outliers))
    (True, True)
    """
    f = "fit_cp_huber"
    holdout = check_float(holdout, "holdout", low=0.0, high=0.5, low_open=True, func=f)
    n_irls = check_int(n_irls, "n_irls", low=1, func=f)
    tol = check_float(tol, "tol", low=0.0, low_open=True, func=f)
    if delta is not None:
        delta = check_float(delta, "delta", low=0.0, low_open=True, func=f)
    idx = np.asarray(coords)
    y = np.asarray(values, dtype=float)
    if y.ndim != 1:
        raise ValueError(
            f"The 'values' parameter of {f} must be one value per entry (shape (m,)); "
            f"got shape {y.shape}."
        )
    c = np.ones(y.shape[0]) if counts is None else np.asarray(counts, dtype=float)
    gen = as_generator(rng)
    streams = gen.spawn(n_irls + 1)

    def solve(weights: NDArray[np.float64], init: str | CPTensor, stream: np.random.Generator):
        # Each round is a ridge-validated fit (the ridge chosen on held-out entries, weighted
        # like the rest): without it, noisy scarce data makes any solver overfit and blow up.
        with _parallel.suppress(ConvergenceWarning):
            # The previous round's fit only seeds the ridge path here (refine_init=False):
            # a round is a reweighted problem, not the same one with more data.
            return fit_cp_als_cv(
                idx,
                y,
                shape,
                rank,
                counts=weights,
                init=init,
                holdout=holdout,
                refine_init=False,
                rng=stream,
            ).cp

    # Round 0 reweights around the median (a constant fit that outliers cannot move), so a
    # few gross errors never shape the first tensor that the later rounds start from.
    resid0 = y - float(np.median(y))
    w = huber_weights(resid0, delta if delta is not None else HUBER_K * _robust_scale(resid0))
    cp = solve(c * w, "svd", streams[0])
    used = math.nan
    rounds = 0
    for stream in streams[1:]:
        rounds += 1
        resid = y - evaluate(cp, idx)
        used = delta if delta is not None else HUBER_K * _robust_scale(resid)
        if used <= 0:
            break
        new = huber_weights(resid, used)
        done = float(np.max(np.abs(new - w))) <= tol
        w = new
        if done:
            break
        cp = solve(c * w, cp, stream)
    return HuberFit(cp=cp, delta=float(used), weights=w, n_irls=rounds)
