"""Ranks chosen from data: held-out error over candidate ranks with the one-standard-error rule.

``select_rank`` sets a fraction of the observed entries aside, fits every candidate rank on
the rest (rank 0 is the constant tensor: the mean, or the mean next-state distribution),
and scores each on the held-out entries by its count-weighted mean squared error. The
*one-standard-error rule* (Hastie, Tibshirani & Friedman, "Elements of Statistical
Learning", sec. 7.10) then takes the smallest rank whose held-out error is within one
standard error of the best: a larger rank must earn its extra parameters by more than the
noise of the comparison itself. The standard error is *paired*: that of the weighted mean
of the entry-by-entry difference between a candidate's errors and the best's. Both see the
same held-out noise, which cancels in the difference; the standard error of either mean
alone is dominated by that noise and hides gains well below it (measured: on 2 x 10^4
Bernoulli rewards it let the constant beat every rank, benchmarks/bench_auto_rank.py;
ALGORITHMS.md sec. 9, "Ranks from data"). Noise-free entries are the exception: when the
best candidate interpolates the held-out entries to rounding error, only candidates that do
too tie with it (a miss on a few entries has a standard error as large as its mean).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["EXACT_TIE", "RankChoice", "one_standard_error", "select_rank"]

#: Held-out mean squared errors within this fraction of the values' mean square of the best
#: are ties (a relative RMS error of 1e-5: rounding error of an interpolating fit).
EXACT_TIE = 1e-10

#: fit(coords, values, counts, rank, rng) -> a fit (a CP tensor, or a result holding one);
#: predict(fit, coords) -> (m, d) values
Fit = Callable[
    [NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], int, np.random.Generator],
    Any,
]
Predict = Callable[[Any, NDArray[np.int64]], NDArray[np.float64]]


@dataclass(frozen=True)
class RankChoice:
    """The rank chosen and the validation curve behind it.

    Attributes
    ----------
    rank : int
        The chosen rank (0: the constant tensor).
    ranks, errors, standard_errors : arrays
        Every candidate, its held-out weighted mean squared error and the standard error of
        its mean difference to the best candidate's (NaN where nothing was held out).
    best : int
        The candidate with the lowest held-out error (``rank <= best``).
    fit : object or None
        `select_rank`: the chosen candidate's fit on the training entries, as ``fit``
        returned it (in `estimate_model`, a `fit_cp_als_cv` result: refitted on all the
        entries at its ridge); None where nothing was fitted.
    """

    rank: int
    ranks: NDArray[np.int64]
    errors: NDArray[np.float64]
    standard_errors: NDArray[np.float64]
    best: int
    fit: object | None = None

    def summary(self) -> dict[str, object]:
        """JSON-ready: the chosen rank and the curve."""
        return {
            "rank": self.rank,
            "best": self.best,
            "ranks": self.ranks.tolist(),
            "heldout_mse": [None if math.isnan(e) else e for e in self.errors.tolist()],
        }


def one_standard_error(
    ranks: Sequence[int],
    per_entry: Sequence[NDArray[np.float64]],
    weights: NDArray[np.float64],
    *,
    scale: float = 0.0,
) -> RankChoice:
    """Apply the one-standard-error rule to per-entry held-out errors of every candidate.

    ``per_entry[i]`` holds candidate ``ranks[i]``'s squared errors on the held-out entries
    (weighted by ``weights``). Candidates are taken in increasing rank order. ``scale``, the
    held-out values' mean square, sets a floor under the tolerance: errors within
    `EXACT_TIE` ``* scale`` of the best are ties (every candidate that interpolates
    noise-free entries to rounding error is as good as the best, so the smallest wins; the
    standard error of an exact fit's errors is itself rounding noise).
    When the best is itself exact, the standard error is not used: a candidate that is not
    exact on noise-free entries is wrong, however few entries it misses.
    """
    order = np.argsort(np.asarray(ranks))
    rk = np.asarray(ranks, dtype=np.int64)[order]
    w = np.asarray(weights, dtype=float)
    total = float(w.sum())
    n_eff = total**2 / float(w @ w)  # effective sample size of a weighted mean
    e = np.stack([np.asarray(per_entry[i], dtype=float) for i in order])
    err = e @ w / total
    best = int(np.argmin(err))
    # Paired: the standard error of the mean *difference* to the best, entry by entry. The
    # held-out noise is common to both candidates and cancels in the difference, so the
    # rule resolves gains far below the noise level of either error alone.
    diff = e - e[best]
    var = ((diff - (err - err[best])[:, None]) ** 2) @ w / total
    se = np.sqrt(var / n_eff) if n_eff > 1 else np.full(len(rk), math.inf)
    tie = EXACT_TIE * scale
    # An exact best (noise-free held-out entries interpolated to rounding error) is
    # decisive: only other exact candidates tie with it. The standard error of a worse
    # candidate's difference is then that candidate's own error spread, heavy-tailed when
    # it misses a few entries badly (measured in Algorithm 1 on the rank-8 tensor game: a
    # rank-7 fit at 6e-5 "within one standard error" of an exact rank-8 one, and the
    # model error jumping from 1e-5 to 0.1; docs/planning.md).
    tol = tie if scale > 0.0 and err[best] <= tie else np.maximum(se, tie)
    within = np.flatnonzero(err - err[best] <= tol)
    chosen = int(within.min())
    return RankChoice(int(rk[chosen]), rk, err, se, int(rk[best]))


def select_rank(
    fit: Fit,
    predict: Predict,
    coords: NDArray[np.int64],
    values: NDArray[np.float64],
    counts: NDArray[np.float64],
    ranks: Sequence[int],
    *,
    holdout: float,
    rng: np.random.Generator,
) -> RankChoice:
    """Choose among ``ranks`` on a held-out ``holdout`` fraction of the distinct entries.

    ``values`` is (m,) or (m, d); a candidate's per-entry error is the squared error summed
    over the trailing mode. With fewer than two entries to hold out the largest candidate
    is returned unscored.
    """
    y = values if values.ndim == 2 else values[:, None]
    m = coords.shape[0]
    n_val = int(round(holdout * m))
    candidates = sorted(set(int(r) for r in ranks))
    if n_val < 2 or m - n_val < 1 or len(candidates) == 1:
        nan = np.full(len(candidates), np.nan)
        top = candidates[-1]
        return RankChoice(top, np.asarray(candidates, dtype=np.int64), nan, nan, top)
    split_rng, *streams = rng.spawn(len(candidates) + 1)
    perm = split_rng.permutation(m)
    val, train = perm[:n_val], perm[n_val:]
    per_entry, fits = [], {}
    for rank, stream in zip(candidates, streams, strict=True):
        cp = fit(coords[train], values[train], counts[train], rank, stream)
        fits[rank] = cp
        pred = predict(cp, coords[val])
        per_entry.append(np.sum((y[val] - pred) ** 2, axis=1))
    w = counts[val]
    scale = float(w @ np.sum(y[val] ** 2, axis=1)) / float(w.sum())
    choice = one_standard_error(candidates, per_entry, w, scale=scale)
    return dataclasses.replace(choice, fit=fits[choice.rank])
