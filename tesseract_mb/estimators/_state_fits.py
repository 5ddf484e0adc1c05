"""One state's fit for `estimate_model`: the ranks its data identify, the plan of its
ridge-validated ALS fits (or the fallback), and its whitened-RTPM fit.

Used by `tesseract_mb.estimators.model`, which runs the plans of every state (and fold), and
by `tesseract_mb.estimators._auto_ranks` (the identifiable rank, the constant tensors).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from .._memory import release_memory
from ..cp import CPTensor, concatenate, constant_cp
from ..exceptions import InsufficientDataWarning
from ._als_problem import paged_inputs
from .als import CVFit, fit_cp_als_cv, refit_cp_als
from .observations import StateObservations
from .robust import fit_cp_huber
from .rtpm import moment_entries, whitened_rtpm
from .stored import state_rows

__all__ = [
    "degrees_of_freedom",
    "_StateFit",
    "_StatePlan",
    "_constant_reward",
    "_constant_transition",
    "_fit_state_rtpm",
    "_fitted_ranks",
    "_identifiable_rank",
    "_plan_state",
    "_run_plans",
]


def degrees_of_freedom(rank: int, n_agents: int, n_actions: int | Sequence[int]) -> int:
    """D = k (n |U| - n + 1): parameters of a rank-k order-n CP tensor up to scalings.

    With per-agent action counts ``n_actions = (|U_1|, ..., |U_n|)``, D = k (sum_i |U_i| - n + 1).
    """
    if isinstance(n_actions, Sequence):
        return rank * (sum(int(u) for u in n_actions) - n_agents + 1)
    return rank * (n_agents * n_actions - n_agents + 1)


def _constant_reward(mean: float, shape: tuple[int, ...]) -> CPTensor:
    return constant_cp(mean, shape)


def _constant_transition(dist: NDArray[np.float64], shape: tuple[int, ...]) -> CPTensor:
    return constant_cp(1.0, shape, last=dist)


def _identifiable_rank(rank: int, distinct: int, shape: tuple[int, ...]) -> int:
    k = rank
    while k >= 1 and degrees_of_freedom(k, len(shape), shape) > distinct:
        k -= 1
    return k


def _fitted_ranks(
    obs: StateObservations, reward_rank: int, transition_rank: int
) -> tuple[int, int]:
    """The ranks a state's data can identify: R-hat's, and P-hat's free components.

    The intercept q_0 is one component of P-hat; the other ``transition_rank - 1`` carry
    the action dependence. Below the requested values the state is fitted by a fallback.
    """
    k1 = _identifiable_rank(reward_rank, obs.n_distinct, obs.shape)
    k2 = _identifiable_rank(transition_rank - 1, obs.n_distinct, obs.shape)
    return k1, k2


@dataclass
class _StateFit:
    reward: CPTensor
    transition: CPTensor
    reward_ridge: float
    transition_ridge: float
    reward_rank: int
    transition_rank: int
    fallback: bool


#: A fit of one tensor, deferred so that the fits of several states (and folds) can share
#: threads: it returns the tensor and its chosen ridge.
_Task = Callable[[], tuple[CPTensor, float]]


@dataclass(frozen=True, eq=False)
class _StatePlan:
    """One state's fits to run (`tasks`, independent) and how their results become its fit.

    ``finish`` takes the tasks' results in order.
    """

    tasks: tuple[_Task, ...]
    finish: Callable[[Sequence[tuple[CPTensor, float]]], _StateFit]
    cost: int  # the distinct observed joint actions: what one task's time grows with

    def run(self) -> _StateFit:
        return self.finish([task() for task in self.tasks])


def _run_plans(plans: Sequence[_StatePlan], n_jobs: int) -> list[_StateFit]:
    """Every plan's tasks on up to ``n_jobs`` threads (the largest first), then its fit."""
    tasks = [task for plan in plans for task in plan.tasks]
    costs = [plan.cost for plan in plans for _ in plan.tasks]
    # The set-up before (held-out scores, planning) leaves free heap pages; hand them back
    # before the fits' own buffers are added (trimming's thread would, within a second).
    release_memory()
    results = _parallel.thread_map(lambda task: task(), tasks, n_jobs, costs=costs)
    fits, i = [], 0
    for plan in plans:
        fits.append(plan.finish(results[i : i + len(plan.tasks)]))
        i += len(plan.tasks)
    return fits


def _plan_state(
    obs: StateObservations,
    reward_rank: int,
    transition_rank: int,
    n_states: int,
    holdout: float,
    rng: np.random.Generator,
    global_reward: float,
    global_next: NDArray[np.float64],
    warn: bool,
    init: tuple[CPTensor | CVFit | None, CPTensor | CVFit | None] | None = None,
    reward_loss: str = "squared",
) -> _StatePlan:
    """Plan one state's fit: ridge-validated ALS for R-hat(s) and P-hat(s), or a fallback.

    ``init`` = (R-hat(s), P-hat(s)) of an earlier fit warm-starts each fit whose number of
    components matches (k1, and the intercept plus k2 - 1 for P-hat); a `CVFit` there (the
    candidate an "auto" rank choice validated) is refitted at its ridge instead of choosing
    one again (`_warm`, `refit_cp_als`). With ``reward_loss``
    "huber", R-hat(s) is fitted by `fit_cp_huber` instead (IRLS over the same ridge-validated
    ALS, no warm start). The fallback warnings are issued here, the fits' own when the
    tasks run.
    """
    shape = obs.shape
    if obs.n_samples == 0:
        return _unvisited_plan(obs, global_reward, global_next, warn)
    mean_r = float(obs.total("reward_sum") / obs.n_samples)  # a piece at a time if stored
    marginal = obs.total("next_counts") / obs.n_samples
    k1, k2 = _fitted_ranks(obs, reward_rank, transition_rank)
    fallback = k1 < reward_rank or k2 < transition_rank - 1
    if fallback and warn:
        _warn_fallback(obs, reward_rank, k1, k2)
    r_stream, p_stream = rng.spawn(2)
    tasks: list[_Task] = []
    if k1 >= 1:
        warm_r = _warm(None if init is None else init[0], k1)
        tasks.append(_reward_task(obs, k1, holdout, r_stream, warm_r, reward_loss))
    fit_p = k2 >= 1 and n_states > 1
    if fit_p:
        warm_p = _warm(None if init is None else init[1], k2 + 1)
        tasks.append(
            functools.partial(_fit_cp, obs, "next_freq", k2, True, holdout, p_stream, warm_p)
        )

    def finish(results: Sequence[tuple[CPTensor, float]]) -> _StateFit:
        done = list(results)
        reward, r_ridge = done.pop(0) if k1 >= 1 else (_constant_reward(mean_r, shape), np.inf)
        transition, p_ridge = (
            done.pop(0) if fit_p else (_constant_transition(marginal, shape), np.inf)
        )
        return _StateFit(reward, transition, r_ridge, p_ridge, max(k1, 0), max(k2, 0) + 1, fallback)

    return _StatePlan(tuple(tasks), finish, obs.n_distinct)


def _unvisited_plan(
    obs: StateObservations, global_reward: float, global_next: NDArray[np.float64], warn: bool
) -> _StatePlan:
    """A state never visited: the dataset's mean reward and next-state frequencies."""
    s = obs.state
    if warn:
        _parallel.warn(
            f"State {s} was never visited: R-hat({s}) is the dataset's mean reward and "
            f"P-hat({s}) its overall next-state frequencies.",
            InsufficientDataWarning,
        )
    fit = _StateFit(
        _constant_reward(global_reward, obs.shape),
        _constant_transition(global_next, obs.shape),
        np.nan,
        np.nan,
        0,
        1,
        True,
    )
    return _StatePlan((), lambda _: fit, 0)


def _warn_fallback(obs: StateObservations, reward_rank: int, k1: int, k2: int) -> None:
    s, shape = obs.state, obs.shape
    _parallel.warn(
        f"State {s} has {obs.n_distinct} distinct joint actions ({obs.n_samples} samples), "
        f"fewer than the degrees of freedom of the requested ranks (D = "
        f"{degrees_of_freedom(reward_rank, len(shape), shape)} for reward rank "
        f"{reward_rank}): fitting "
        f"R-hat({s}) at rank {max(k1, 0)} and P-hat({s}) with {max(k2, 0) + 1} components "
        "(rank 0 means the constant tensor).",
        InsufficientDataWarning,
    )


def _reward_task(
    obs: StateObservations,
    rank: int,
    holdout: float,
    rng: np.random.Generator,
    warm: str | CPTensor | CVFit,
    reward_loss: str,
) -> _Task:
    """The fit of R-hat(s): ridge-validated ALS, or Huber IRLS (no warm start, its own ridge
    choice: a validated `CVFit` in ``warm`` is not used)."""
    if reward_loss != "huber":
        return functools.partial(_fit_cp, obs, "reward_mean", rank, False, holdout, rng, warm)

    def task() -> tuple[CPTensor, float]:
        cv = fit_cp_huber(
            obs.coords,
            obs.reward_mean,
            obs.shape,
            rank,
            counts=obs.counts,
            holdout=holdout,
            rng=rng,
        )
        return cv.cp, math.nan

    return task


def _warm(cp: CPTensor | CVFit | None, n_components: int) -> str | CPTensor | CVFit:
    """An earlier fit as a warm start if it has the components asked for, else "svd".

    A `CVFit` (a rank candidate validated on part of the data) is refitted at its ridge
    (one whose ridge path chose the constant has one component: `_choose_ranks` reports it
    at rank 1).
    """
    tensor = cp.cp if isinstance(cp, CVFit) else cp
    return cp if tensor is not None and tensor.weights.shape[0] == n_components else "svd"


def _fit_cp(
    obs: StateObservations,
    target: str,
    rank: int,
    simplex_rows: bool,
    holdout: float,
    rng: np.random.Generator,
    init: str | CPTensor | CVFit = "svd",
) -> tuple[CPTensor, float]:
    """Ridge-CV ALS over the default grid of ``obs``'s ``target`` ("reward_mean" or
    "next_freq"): the fitted tensor and the chosen ridge (a validated `CVFit` as ``init``:
    refitted at its ridge, `refit_cp_als`). The values are computed here, when the task
    runs, not when it is planned: every state's tasks are planned at once, and the (m, |S|)
    next-state frequencies of all of them would be held until the last task ends."""
    if isinstance(init, CVFit):
        cv = _call(refit_cp_als, obs, target, init, simplex_rows=simplex_rows, rng=rng)
        return cv.cp, cv.ridge
    cv = _call(
        fit_cp_als_cv,
        obs,
        target,
        rank,
        simplex_rows=simplex_rows,
        holdout=holdout,
        init=init,
        rng=rng,
    )
    return cv.cp, cv.ridge


def _call(
    fit: Callable[..., CVFit], obs: StateObservations, target: str, *args: Any, **kw: Any
) -> CVFit:
    """``fit(coords, values, obs.shape, *args, counts=..., **kw)`` on ``obs``'s ``target``.

    Inside `paged_fits`, a state of more than one piece has its inputs written to the
    arena's files a piece at a time (`paged_inputs`): its whole arrays are never in memory.
    Otherwise the arrays are passed without a name, and to ``fit`` unwrapped from its
    validation (whose frame would hold them): a paged fit copies them to its files and lets
    go of them, so they are not held while it fits.
    """
    fn = fit.__wrapped__  # type: ignore[attr-defined]
    paged = paged_inputs(obs.n_distinct, len(obs.shape), functools.partial(_piece, obs, target))
    if paged is not None:
        return fn(paged[0], paged[1], obs.shape, *args, counts=paged[2], **kw)  # type: ignore[no-any-return]
    return fn(obs.coords, getattr(obs, target), obs.shape, *args, counts=obs.counts, **kw)  # type: ignore[no-any-return]


def _piece(obs: StateObservations, target: str, lo: int, hi: int) -> tuple[NDArray[Any], ...]:
    """Rows [lo, hi) of ``obs``'s coords, ``target`` and counts (read from its files)."""
    part = state_rows(obs, lo, hi)
    return part.coords, getattr(part, target), part.counts


def _fit_state_rtpm(
    obs: StateObservations,
    reward_rank: int,
    slice_rank: int,
    n_states: int,
    rng: np.random.Generator,
    global_reward: float,
    global_next: NDArray[np.float64],
) -> _StateFit:
    """Whitened RTPM on the importance-weighted moments: R-hat(s) and every slice P-hat(s, s').

    P-hat(s) is assembled from the |S| slice estimates (each of rank ``slice_rank``) with
    e_{s'} as next-state factors, as in the proof of Theorem 2; its fibres need not sum to one
    (the diagnostics report Lemma 1's f).
    """
    shape = obs.shape
    s = obs.state
    streams = rng.spawn(n_states + 1)

    def fit(target: Any, rank: int, stream: np.random.Generator) -> CPTensor | None:
        coords, values = moment_entries(obs, target)
        try:
            return whitened_rtpm(coords, values, shape, rank, rng=stream).cp
        except ValueError:
            return None

    reward = fit("reward", reward_rank, streams[-1]) if obs.n_samples else None
    slices = [fit(sn, slice_rank, streams[sn]) for sn in range(n_states)] if obs.n_samples else []
    failed = reward is None or any(sl is None for sl in slices)
    if failed:
        _parallel.warn(
            f"Whitened RTPM could not fit state {s} ({obs.n_samples} samples, "
            f"{obs.n_distinct} distinct joint actions): its pairwise moments do not have the "
            "requested rank. Using the constant fit (mean reward, next-state frequencies).",
            InsufficientDataWarning,
        )
    n_s = obs.n_samples
    mean_r = float(obs.total("reward_sum") / n_s) if n_s else global_reward
    marginal = obs.total("next_counts") / n_s if n_s else global_next
    if reward is None:
        reward = _constant_reward(mean_r, shape)
    if any(sl is None for sl in slices) or not slices:
        transition = _constant_transition(marginal, shape)
    else:
        parts = []
        for sn, sl in enumerate(slices):
            assert sl is not None
            e = np.zeros((n_states, sl.weights.shape[0]))
            e[sn] = 1.0
            parts.append(CPTensor((sl.weights, [*sl.factors, e])))
        transition = concatenate(*parts)
    return _StateFit(reward, transition, np.nan, np.nan, reward_rank, slice_rank, failed)
