"""The ridge path of `fit_cp_als_cv` and the refit of its winner on every entry.

Warm-started fits down the ridge grid, scored on held-out entries, with the constant tensor
as candidate 0, vanished components re-seeded and a guard against wild extrapolation. Used
by `fit_cp_als_cv` and `refit_cp_als` of `tesseract_mb.estimators.als`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..cp import CPTensor, constant_cp, evaluate, evaluate_fibers, norm
from ._als_checks import abs_max
from ._als_descent import CPFit, _fit, _Watch
from ._als_problem import _Problem

__all__ = ["EXTRAPOLATION_GUARD", "_extrapolates", "_refit", "_ridge_path"]


def _refit(
    pb: _Problem,
    rank: int,
    ridge: float,
    chosen: CPTensor | CPFit | None,
    stop: tuple[int, float],
    rng: np.random.Generator,
) -> CPFit:
    """The winner of the ridge path refitted on every observation (``stop``: max_iter, tol).

    A path fit is warm-started at its ridge; the constant tensor (candidate 0) is its own
    fit on all the data.
    """
    if isinstance(chosen, CPFit):
        fit = _fit(pb, rank, ridge, chosen.cp, 1, *stop, rng, warn=True).fit
        y_max = abs_max(pb.y)
        pb.release()
        if _extrapolates(fit.cp, y_max):
            fit = chosen  # the refit drifted into a wild extrapolation: keep the validated fit
        return fit
    full = _constant_cp(pb.y, pb.c, pb.shape, pb.trailing, pb.simplex_rows)
    pb.release()
    return CPFit(
        cp=full, n_iter=0, losses=np.array([np.nan]), converged=True, ridge=math.inf, restart=0
    )


def _ridge_path(
    pb: _Problem,
    val_pb: _Problem,
    grid: NDArray[np.float64],
    rank: int,
    init: str | CPTensor,
    stop: tuple[int, float],
    patience: int | None,
    rng: np.random.Generator,
    refine_init: bool = True,
) -> tuple[NDArray[np.float64], list[CPTensor | CPFit | None]]:
    """Held-out scores and fits of the constant and of each ridge, warm-started down the grid.

    ``stop`` is the (max_iter, tol) of the path fits. Scores past an early stop are inf.
    """
    trailing, simplex_rows = pb.trailing, pb.simplex_rows
    data_norm = pb.data_power
    # Candidate 0 is the constant tensor (the mean, or q_0 for simplex rows): a rank-1
    # estimate that scarce data can always afford, and the fallback when every ALS fit
    # overfits or collapses towards zero (a fixed point of ridge ALS).
    const = _constant_cp(pb.y, pb.c, pb.shape, trailing, simplex_rows)
    y_max = abs_max(pb.y)
    scores = np.full(grid.size + 1, np.inf)
    scores[0] = _score(const, val_pb.idx, val_pb.y, val_pb.c, trailing)
    pb.release()  # of a paged problem (`paged_fits`); else nothing
    val_pb.release()
    candidates: list[CPTensor | CPFit | None] = [const] + [None] * grid.size
    warm: str | CPTensor = init
    last, rises = math.inf, 0  # the previous live fit's score; rises in a row since
    best = math.inf  # the best live fit's score
    for i, lam in enumerate(grid):
        # A live warm start continues the path (its vanished components re-seeded, see
        # _revive); otherwise (first ridge, or after a total collapse) try the
        # deterministic and a random initialisation. A given init (an earlier fit, e.g.
        # Algorithm 1's previous iteration) competes with the deterministic start at the
        # first ridge, so an earlier bad minimum is not inherited.
        if isinstance(warm, str):
            starts: list[str | CPTensor] = [warm, "random"]
        elif i == 0 and not isinstance(init, str):
            starts = [warm, "svd"]
        else:
            starts = [warm]
        watch = _Watch(val_pb, min(best, float(scores[0])))
        tries = [
            _fit(pb, rank, float(lam), s, 1, *stop, rng, warn=False, watch=watch) for s in starts
        ]
        if len(tries) == 2 and not isinstance(starts[0], str):
            # The earlier fit against a fresh start: kept on the held-out entries, not the
            # training loss (a fit that interpolates the training entries can be wrong
            # elsewhere, ALGORITHMS.md sec. 9).
            fit, power, score = min(tries, key=lambda t: t.held_out)
        else:
            fit, power, score = min(tries, key=lambda t: t.fit.loss)
        if _extrapolates(fit.cp, y_max):
            score = math.inf  # not a candidate; the path goes on from it all the same
        scores[i + 1] = score
        candidates[i + 1] = fit
        alive = power > 1e-6 * data_norm
        # Past the best ridge smaller ones only overfit more, slowly: once the held-out error
        # of the live fits has risen `patience` ridges in a row, the rest of the path is not
        # fitted. A rise followed by a fall (a bump) restarts the count; a fit that collapsed
        # (to zero, or to the intercept with simplex rows: it scores as the constant) does
        # not count.
        if alive and abs(scores[i + 1] - scores[0]) > 1e-9 * scores[0]:
            rises = rises + 1 if scores[i + 1] > last else 0
            last = float(scores[i + 1])
            best = min(best, last)
        if patience is not None and rises >= patience:
            break
        revived = _revive(fit.cp, trailing, simplex_rows, rng) if alive else None
        warm = init if revived is None else revived
    if refine_init and not isinstance(init, str):
        # A given init (Algorithm 1's previous fit) also starts a fit at the smallest ridge:
        # the path meets it at the largest ridges first, whose shrinkage (and the short path
        # fits after it) loses an earlier fit that was already right; kept on held-out.
        watch = _Watch(val_pb, min(best, float(scores[0])))
        fit, power, score = _fit(
            pb, rank, float(grid[-1]), init, 1, *stop, rng, warn=False, watch=watch
        )
        if score < scores[-1] and not _extrapolates(fit.cp, y_max):
            scores[-1], candidates[-1] = score, fit
    return scores, candidates


def _revive(
    cp: CPTensor, trailing: bool, simplex_rows: bool, rng: np.random.Generator
) -> CPTensor | None:
    """Re-seed the free components that ridge ALS shrank to (numerically) zero.

    A zero component is a fixed point of ALS: left in a warm start, it would keep the rest
    of the ridge path and the final refit at a lower rank than asked for. Returns ``None``
    if every free component vanished (start afresh instead).
    """
    start = 1 if simplex_rows else 0
    w = np.abs(cp.weights[start:])
    if w.size == 0 or float(w.max()) == 0.0:
        return None
    dead = np.flatnonzero(w <= 1e-8 * float(w.max())) + start
    if dead.size == 0:
        return cp
    weights = cp.weights.copy()
    weights[dead] = 0.1 * float(w.max())
    factors = [f.copy() for f in cp.factors]
    for i, f in enumerate(factors):
        if trailing and i == len(factors) - 1:  # as in the random initialisation
            new = rng.standard_normal((f.shape[0], dead.size))
            if simplex_rows:
                new -= new.mean(axis=0, keepdims=True)
        else:
            new = rng.uniform(0.2, 1.0, size=(f.shape[0], dead.size))
        f[:, dead] = new / np.maximum(np.linalg.norm(new, axis=0), 1e-300)
    return CPTensor((weights, factors))


def _constant_cp(
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    trailing: bool,
    simplex_rows: bool,
) -> CPTensor:
    """The best constant fit: mean(y) everywhere (the mean fibre with a trailing mode)."""
    mean = (c @ y) / c.sum()
    if simplex_rows:
        mean = mean + (1.0 - mean.sum()) / mean.shape[0]
    if trailing:
        return constant_cp(1.0, shape, last=mean)
    return constant_cp(float(mean[0]), shape)


#: A path fit whose RMS over *all* entries exceeds this many times the largest observed
#: magnitude extrapolates wildly (huge components cancelling on the observed entries) and
#: is no candidate, whatever its held-out score: the held-out entries come from the same
#: behaviour distribution as the training ones, so they cannot see it.
EXTRAPOLATION_GUARD = 3.0


def _extrapolates(cp: CPTensor, y_max: float) -> bool:
    """Whether the RMS of ``cp`` over every entry exceeds `EXTRAPOLATION_GUARD` * ``y_max``.

    ||T||_F from the factor Grams (`tesseract_mb.cp.norm`): O(n |U| k^2), never dense.
    """
    rms = norm(cp) / math.sqrt(math.prod(f.shape[0] for f in cp.factors))
    return rms > EXTRAPOLATION_GUARD * y_max


def _score(
    cp: CPTensor,
    coords: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    trailing: bool,
) -> float:
    pred = _predict(cp, coords, trailing)
    return float(np.sum(c[:, None] * (y - pred) ** 2))


def _predict(cp: CPTensor, coords: NDArray[np.int64], trailing: bool) -> NDArray[np.float64]:
    if trailing:
        return evaluate_fibers(cp, coords, mode=-1)
    return evaluate(cp, coords)[:, None]
