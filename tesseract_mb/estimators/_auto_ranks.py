"""The ``"auto"`` ranks of `estimate_model`: each state's candidates, from the constant
tensor up to the rank its data identify, chosen by held-out error (`select_rank`).

Used by `tesseract_mb.estimators.model` (method "als" with ranks "auto").
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from ..cp import CPTensor, evaluate, evaluate_fibers
from ..exceptions import ConvergenceWarning
from ._state_fits import _constant_reward, _constant_transition, _identifiable_rank
from .als import CVFit, fit_cp_als_cv
from .observations import StateObservations
from .ranks import select_rank

__all__ = ["_choose_ranks"]


def _choose_ranks(
    obs: StateObservations,
    holdout: float,
    max_rank: int,
    n_states: int,
    rng: np.random.Generator,
    init: tuple[CPTensor, CPTensor] | None = None,
) -> tuple[int | None, int | None, Any, Any]:
    """Per-state ranks by held-out error and the one-standard-error rule (`select_rank`).

    Reward candidates run from 1 (whose ridge path includes the constant tensor) and the
    transition tensor's free components (besides q_0) from 0, to the largest identifiable
    rank up to ``max_rank`` (0 for both when nothing is identifiable); they are chosen
    separately, on the same split of the state's distinct joint actions.
    ``init`` (an earlier fit's R-hat(s), P-hat(s)) warm-starts the candidate of its own rank
    (competing with a fresh start on held-out entries), so a rank that fitted well before
    is not lost to a bad fresh start. Returns (k1, k2 free, the chosen candidates' fits on
    the training entries: `CVFit` results, refitted at their ridges, or the constant tensor
    at rank 0), with None where there is nothing to choose (no samples). A candidate whose
    ridge path chose the constant counts as the constant (`_effective_rank`).
    """
    if obs.n_samples == 0:
        return None, None, None, None
    shape = obs.shape
    top = max(_identifiable_rank(max_rank, obs.n_distinct, shape), 0)
    r_rng, p_rng = rng.spawn(2)

    candidates = range(top + 1)
    with _parallel.suppress(ConvergenceWarning):
        r_choice = select_rank(
            functools.partial(_rank_candidate, shape, holdout, init, False),
            _entries,
            obs.coords,
            obs.reward_mean,
            obs.counts,
            range(min(1, top), top + 1),
            holdout=holdout,
            rng=r_rng,
        )
        k2, p_fit = 0, None
        if n_states > 1:
            p_choice = select_rank(
                functools.partial(_rank_candidate, shape, holdout, init, True),
                _fibres,
                obs.coords,
                obs.next_freq,
                obs.counts,
                candidates,
                holdout=holdout,
                rng=p_rng,
            )
            k2, p_fit = _effective_rank(p_choice.rank, p_choice.fit, 0), p_choice.fit
    return _effective_rank(r_choice.rank, r_choice.fit, 1), k2, r_choice.fit, p_fit


def _effective_rank(rank: int, fit: object, constant: int) -> int:
    """The rank a chosen candidate really has: a candidate whose own ridge path chose the
    constant tensor (ridge inf) is the constant (rank 1 for R-hat, no free component for
    P-hat), and is refitted and reported as one."""
    if isinstance(fit, CVFit) and not np.isfinite(fit.ridge):
        return min(rank, constant)
    return rank


def _rank_candidate(
    shape: tuple[int, ...],
    holdout: float,
    init: tuple[CPTensor, CPTensor] | None,
    simplex: bool,
    coords: Any,
    values: Any,
    counts: Any,
    rank: int,
    stream: Any,
) -> CPTensor | CVFit:
    """One candidate of `_choose_ranks`: the constant at rank 0, else ridge-validated ALS
    (warm-started from ``init``'s tensor of the same kind if it has the rank)."""
    if rank == 0:
        mean = (counts @ (values if simplex else values[:, None])) / counts.sum()
        if simplex:
            return _constant_transition(mean, shape)
        return _constant_reward(float(mean[0]), shape)
    prev = None if init is None else init[1 if simplex else 0]
    warm = prev.weights.shape[0] == rank + simplex if prev is not None else False
    return fit_cp_als_cv(
        coords,
        values,
        shape,
        rank,
        counts=counts,
        simplex_rows=simplex,
        holdout=holdout,
        init=prev if warm else "svd",
        rng=stream,
    )


def _fibres(fit: CPTensor | CVFit, coords: Any) -> NDArray[np.float64]:
    return evaluate_fibers(fit.cp if isinstance(fit, CVFit) else fit, coords, mode=-1)


def _entries(fit: CPTensor | CVFit, coords: Any) -> NDArray[np.float64]:
    return evaluate(fit.cp if isinstance(fit, CVFit) else fit, coords)[:, None]
