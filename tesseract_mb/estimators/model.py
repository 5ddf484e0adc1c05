"""Estimating a whole model: R-hat(s) and P-hat(s) for every state, in CP form.

`estimate_model` groups a dataset by state (`group_observations`) and fits, for
each state s:

- R-hat(s), an order-n CP tensor of rank ``reward_rank``, by ridge-CV CP-ALS on the observed
  mean rewards (`fit_cp_als_cv`);
- P-hat(s), an order-(n+1) CP tensor with ``transition_rank`` components, one of them the
  intercept q_0, fitted to the observed next-state frequencies with every fibre constrained
  to sum to one over s' (``simplex_rows``), so sum_{s'} P-hat(s)(u, s') = 1 for EVERY joint
  action u, not only the observed ones.

``method="als-mom"`` adds median-of-means boosting (Theorem 2's proof): the samples of each
state are split into ``n_folds`` folds, each fold is fitted, and one fit is selected by the
ball or cluster rule (`select_median_of_means`).

Fallbacks (each announced by an `InsufficientDataWarning` naming the state): a state
never visited gets the mean reward of the whole dataset and its overall next-state
frequencies; a state whose distinct observed joint actions are fewer than the degrees of
freedom D(k) = k (n |U| - n + 1) of the requested rank is fitted at the largest rank the data
can identify (the constant tensor if even rank 1 is too much).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from .._validation import (
    MAX_RANK,
    NONE,
    SEED,
    Checked,
    Flag,
    Instance,
    Int,
    Options,
    Real,
    as_generator,
    validate_params,
)
from ..cp import CPTensor, evaluate_fibers
from ..exceptions import InsufficientDataWarning
from ..protocols import CPModelMixin
from ..sampling import Dataset
from ._auto_ranks import _choose_ranks
from ._state_fits import (  # re-exported: degrees_of_freedom
    _fit_state_rtpm,
    _fitted_ranks,
    _plan_state,
    _run_plans,
    _StateFit,
    _StatePlan,
    degrees_of_freedom,
)
from .distributions import complete_rows, shrink_to_distribution
from .mom import MOM_RULES, select_median_of_means
from .observations import Observations, StateObservations, group_observations
from .stored import MERGE_ROWS, array_rows

__all__ = [
    "CP_METHODS",
    "FOLD_MODES",
    "CPModel",
    "REWARD_LOSSES",
    "InsufficientDataWarning",
    "ModelDiagnostics",
    "degrees_of_freedom",
    "estimate_model",
    "row_sum_deviation",
]

CP_METHODS: tuple[str, ...] = ("als", "als-mom", "rtpm")
FOLD_MODES: tuple[str, ...] = ("random", "contiguous", "chains")
#: Losses of the R-hat fits (`estimate_model`'s ``reward_loss``).
REWARD_LOSSES: tuple[str, ...] = ("squared", "huber")


@dataclass(frozen=True)
class ModelDiagnostics:
    """What the fit saw and how close P-hat is to a distribution.

    Attributes
    ----------
    state_counts, distinct_counts : int arrays (|S|,)
        Samples and distinct joint actions observed per state.
    unvisited : tuple of int
        States with no sample.
    fallback_states : tuple of int
        States fitted by a fallback (see the module docstring).
    reward_ranks, transition_ranks : int arrays (|S|,)
        Ranks actually fitted (after any reduction).
    reward_ridges, transition_ridges : float arrays (|S|,)
        Ridges chosen by validation (inf: the constant tensor won; nan: not fitted).
    row_sum_rms : float array (|S|,)
        RMS over ALL joint actions of sum_{s'} P-hat(s)(u, s') - 1, computed in CP form.
    min_probability : float array (|S|,)
        Smallest entry of P-hat(s) over the observed joint actions and 1024 random ones.
    f_range : float array (|S|, 2)
        Lemma 1's f = 1 / sum_{s'} P-hat(s)(u, s'), min and max over the same joint actions.
    """

    state_counts: NDArray[np.int64]
    distinct_counts: NDArray[np.int64]
    unvisited: tuple[int, ...]
    fallback_states: tuple[int, ...]
    reward_ranks: NDArray[np.int64]
    transition_ranks: NDArray[np.int64]
    reward_ridges: NDArray[np.float64]
    transition_ridges: NDArray[np.float64]
    row_sum_rms: NDArray[np.float64]
    min_probability: NDArray[np.float64]
    f_range: NDArray[np.float64]

    def summary(self) -> dict[str, Any]:
        """JSON-ready scalars."""
        return {
            "unvisited_states": list(self.unvisited),
            "fallback_states": list(self.fallback_states),
            "reward_ranks": self.reward_ranks.tolist(),
            "transition_ranks": self.transition_ranks.tolist(),
            "max_row_sum_rms": float(np.max(self.row_sum_rms)),
            "min_probability": float(np.min(self.min_probability)),
            "f_min": float(np.min(self.f_range[:, 0])),
            "f_max": float(np.max(self.f_range[:, 1])),
        }


@dataclass(frozen=True, eq=False)
class CPModel(CPModelMixin):
    """Estimated R-hat(s) (order n) and P-hat(s) (order n + 1) for every state, as CP tensors.

    A `tesseract_mb.protocols.Model`; ``gamma`` is None unless one was given at fit time
    (planning then needs one).
    """

    rewards: tuple[CPTensor, ...]
    transitions: tuple[CPTensor, ...]
    method: str
    reward_rank: int
    transition_rank: int
    diagnostics: ModelDiagnostics = field(repr=False)
    gamma: float | None = None


def row_sum_deviation(p: CPTensor) -> float:
    """RMS over all joint actions of ``sum_{s'} P(u, s') - 1`` for an order-(n+1) CP tensor.

    The row sums form an order-n CP tensor; components whose action factors are constant
    are merged into one scalar before the Gram-matrix norm, so an exactly normalised
    intercept-plus-zero-sum fit gives a deviation at rounding level instead of the
    cancellation error of ||X||^2 - 2 <X, 1> + |U|^n.
    """
    *acts, last = p.factors
    coef = p.weights * last.sum(axis=0)
    const = np.ones(coef.shape[0], dtype=bool)
    level = np.ones(coef.shape[0])
    for f in acts:
        spread = f.max(axis=0) - f.min(axis=0)
        const &= spread <= 1e-15 * np.maximum(np.abs(f).max(axis=0), 1e-300)
        level *= f[0]
    c0 = float(np.sum(coef[const] * level[const])) - 1.0
    w = coef[~const]
    facs = [f[:, ~const] for f in acts]
    total = float(np.prod([f.shape[0] for f in acts], dtype=float))
    # ||c0 * 1 + X||^2 = c0^2 |U|^n + 2 c0 <X, 1> + ||X||^2
    x_sq = 0.0
    x_one = 0.0
    if w.size:
        g = np.outer(w, w)
        ones_prod = w.copy()
        for f in facs:
            g *= f.T @ f
            ones_prod *= f.sum(axis=0)
        x_sq = float(g.sum())
        x_one = float(ones_prod.sum())
    sq = c0 * c0 * total + 2.0 * c0 * x_one + x_sq
    return float(np.sqrt(max(sq, 0.0) / total))


def _split_folds(
    dataset: Dataset, n_folds: int, mode: str, rng: np.random.Generator
) -> list[Dataset]:
    """M folds of the samples: at random, contiguous blocks of the recording order, or whole
    chains.

    Median-of-means can only reject corruption that sits in fewer than M/2 folds.
    Contiguous folds keep a burst of corrupted data (a faulty sensor for a while) inside
    few folds; chain folds (fold i holds chains [i C / M, (i + 1) C / M)) do the same for
    corrupted chains (a faulty logger); random folds spread either over all of them.
    """
    if mode == "random":
        fold = rng.permutation(dataset.n_samples) % n_folds
    elif mode == "chains":
        n_chains = int(dataset.chain.max()) + 1
        if n_chains < n_folds:
            raise ValueError(
                f"fold_mode='chains' needs at least n_folds={n_folds} chains; the dataset has "
                f"{n_chains}. Use fold_mode='contiguous' or 'random', or fewer folds."
            )
        fold = dataset.chain * n_folds // n_chains
    else:
        fold = np.arange(dataset.n_samples) * n_folds // dataset.n_samples
    return [dataset.subset(fold == i) for i in range(n_folds)]


@dataclass(frozen=True, eq=False)
class _Context:
    """What every variant of `estimate_model` fits from: the grouped data, ranks, fallbacks."""

    obs: Any
    n_states: int
    reward_rank: int
    transition_rank: int
    holdout: float
    global_reward: float
    global_next: NDArray[np.float64]
    state_streams: tuple[np.random.Generator, ...]
    init: CPModel | None = None
    reward_loss: str = "squared"
    n_jobs: int = 1

    @staticmethod
    def of(
        dataset: Dataset | Observations,
        gen: np.random.Generator,
        reward_rank: int,
        transition_rank: int,
        holdout: float,
        init: CPModel | None,
        reward_loss: str,
        n_jobs: int,
    ) -> _Context:
        """The context of ``dataset`` (or its grouping): its grouped observations and one
        stream per state. The fallbacks' global mean reward and next-state frequencies come
        from the grouped sums, so a grouping streamed in chunks gives the same context."""
        ns = dataset.n_states
        obs = group_observations(dataset)
        n = obs.n_samples
        return _Context(
            obs=obs,
            n_states=ns,
            reward_rank=reward_rank,
            transition_rank=transition_rank,
            holdout=holdout,
            global_reward=obs.reward_total() / n,
            global_next=obs.next_state_counts() / n,
            state_streams=tuple(gen.spawn(ns)),
            init=init,
            reward_loss=reward_loss,
            n_jobs=n_jobs,
        )

    def map_states(self, func: Callable[[int], _StateFit]) -> list[_StateFit]:
        """``[func(s) for s in states]``, on up to ``n_jobs`` threads (same results)."""
        return _parallel.thread_map(func, range(self.n_states), self.n_jobs)

    def plan_state(
        self, obs: StateObservations, rng: np.random.Generator, *, warn: bool = True
    ) -> _StatePlan:
        s = obs.state
        init = None if self.init is None else (self.init.rewards[s], self.init.transitions[s])
        return _plan_state(
            obs,
            self.reward_rank,
            self.transition_rank,
            self.n_states,
            self.holdout,
            rng,
            self.global_reward,
            self.global_next,
            warn=warn,
            init=init,
            reward_loss=self.reward_loss,
        )


def _fit_rtpm_states(ctx: _Context, slice_rank: int) -> list[_StateFit]:
    """``method="rtpm"``: whitened RTPM on every state's importance-weighted moments."""
    return ctx.map_states(
        lambda s: _fit_state_rtpm(
            ctx.obs[s],
            ctx.reward_rank,
            slice_rank,
            ctx.n_states,
            ctx.state_streams[s],
            ctx.global_reward,
            ctx.global_next,
        )
    )


def _fit_als_states(ctx: _Context) -> list[_StateFit]:
    """``method="als"``: ridge-validated ALS of every state on all its data."""
    plans = [ctx.plan_state(ctx.obs[s], ctx.state_streams[s]) for s in range(ctx.n_states)]
    return _run_plans(plans, ctx.n_jobs)


#: Most median-of-means folds: each is a full fit, and the rule needs only a handful (the
#: paper's M grows as log(1/delta)).
MAX_FOLDS = 1000


#: Most threads `estimate_model` runs (``n_jobs``): more than any machine it targets has.
MAX_JOBS = 1024


#: Largest rank ``"auto"`` considers (each state's data may cap it lower: the identifiable
#: rank, degrees of freedom <= distinct observed joint actions).
AUTO_MAX_RANK = 6


def _fit_als_auto_states(ctx: _Context, max_rank: int) -> list[_StateFit]:
    """``method="als"`` with ``"auto"`` ranks: each state's ranks chosen, then fitted."""

    def fit(s: int) -> _StateFit:
        choose_rng, fit_rng = ctx.state_streams[s].spawn(2)
        obs = ctx.obs[s]
        init = None if ctx.init is None else (ctx.init.rewards[s], ctx.init.transitions[s])
        k1, k2, r_fit, p_fit = _choose_ranks(
            obs, ctx.holdout, max_rank, ctx.n_states, choose_rng, init
        )
        r = ctx.reward_rank if k1 is None else k1
        t = ctx.transition_rank if k2 is None else k2 + 1
        # The refit on all entries starts from the candidates that won the choice (fitted on
        # the training entries; a fresh start may land elsewhere, and an earlier iteration's
        # fit, if any, already competed in them), at the ridges validated with them (R-hat
        # under the Huber loss excepted: `fit_cp_huber` chooses its own ridge, at the rank
        # chosen under least squares).
        return _plan_state(
            obs,
            r,
            t,
            ctx.n_states,
            ctx.holdout,
            fit_rng,
            ctx.global_reward,
            ctx.global_next,
            warn=True,
            init=(r_fit, p_fit),
            reward_loss=ctx.reward_loss,
        ).run()

    return ctx.map_states(fit)


def _fit_als_mom_states(
    ctx: _Context,
    dataset: Dataset,
    n_folds: int,
    fold_mode: str,
    rule: str,
    eps: float | None,
    gen: np.random.Generator,
) -> list[_StateFit]:
    """``method="als-mom"``: ALS on M folds of every state, one fit kept by the MoM rule."""
    (fold_rng,) = gen.spawn(1)
    folds = [group_observations(d) for d in _split_folds(dataset, n_folds, fold_mode, fold_rng)]

    plans: list[list[_StatePlan]] = []  # per state: one plan (fallback) or one per fold
    for s in range(ctx.n_states):
        streams = ctx.state_streams[s].spawn(n_folds + 1)
        o = ctx.obs[s]
        k1, k2 = _fitted_ranks(o, ctx.reward_rank, ctx.transition_rank)
        too_few = o.n_samples == 0 or k1 < ctx.reward_rank or k2 < ctx.transition_rank - 1
        if too_few:  # too little data to split further: the fallback fit on all of it
            plans.append([ctx.plan_state(o, streams[-1])])
            continue
        # Every fold validates its own ridges: a ridge chosen on all the data would carry
        # the corruption of the bad folds into the good ones. (A fold short of data falls
        # back quietly: the rule judges its fit with the others.)
        plans.append([ctx.plan_state(folds[i][s], streams[i], warn=False) for i in range(n_folds)])
    done = _run_plans([plan for state in plans for plan in state], ctx.n_jobs)
    fits, i = [], 0
    for state in plans:
        per_fold, i = done[i : i + len(state)], i + len(state)
        if len(per_fold) == 1:
            fits.append(per_fold[0])
            continue
        r_sel = select_median_of_means([p.reward for p in per_fold], rule=rule, eps=eps)
        p_sel = select_median_of_means([p.transition for p in per_fold], rule=rule, eps=eps)
        chosen_r, chosen_p = per_fold[r_sel.index], per_fold[p_sel.index]
        fits.append(
            _StateFit(
                chosen_r.reward,
                chosen_p.transition,
                chosen_r.reward_ridge,
                chosen_p.transition_ridge,
                chosen_r.reward_rank,
                chosen_p.transition_rank,
                False,
            )
        )
    return fits


@validate_params(
    dataset=Instance((Dataset, Observations), "a Dataset, or its grouping (Observations)"),
    reward_rank=(Int(1, MAX_RANK), Options(("auto",))),
    transition_rank=(Int(1, MAX_RANK), Options(("auto",))),
    method=Options(CP_METHODS),
    n_folds=Int(3, MAX_FOLDS),  # and at most the samples with als-mom, checked below
    fold_mode=Options(FOLD_MODES),
    rule=Options(MOM_RULES),
    eps=(Real(0.0, low_open=True), NONE),
    holdout=Real(0.0, 0.5, low_open=True),
    slice_rank=(Int(1, MAX_RANK), NONE),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
    init=Checked("a CPModel of the dataset's states and joint actions, or None"),
    project=Flag(),
    max_rank=Int(1, MAX_RANK),
    reward_loss=Options(REWARD_LOSSES),
    n_jobs=Int(1, MAX_JOBS),
    rng=SEED,
)
def estimate_model(
    dataset: Dataset | Observations,
    *,
    reward_rank: int | str,
    transition_rank: int | str,
    method: str = "als",
    n_folds: int = 5,
    fold_mode: str = "contiguous",
    rule: str = "ball",
    eps: float | None = None,
    holdout: float = 0.2,
    slice_rank: int | None = None,
    gamma: float | None = None,
    init: CPModel | None = None,
    project: bool = True,
    max_rank: int = AUTO_MAX_RANK,
    reward_loss: str = "squared",
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
) -> CPModel:
    """Estimate R-hat(s) and P-hat(s) for every state of ``dataset`` in CP form.

    Parameters
    ----------
    dataset : Dataset or Observations
        The samples, or their grouping (`group_observations`, `merge_observations`: a log
        grouped in chunks); a Dataset is grouped first, so both give the same model.
        ``"als-mom"`` needs the Dataset (it splits the samples into folds).
    reward_rank : int >= 1
        k1, the CP rank of every R-hat(s).
    transition_rank : int >= 1
        Number of CP components of every P-hat(s), the intercept q_0 included (the
        "mixture" generator's P(s) has ``transition_rank`` components in this sense).
    method : {"als", "als-mom", "rtpm"}, default "als"
        ``"rtpm"``: whitened RTPM on the importance-weighted moments (R-hat(s) and every
        slice P-hat(s, s') separately; with ``project`` its rows are then completed to sum
        to one, `tesseract_mb.estimators.distributions.complete_rows`).
    n_folds : int >= 3, default 5
        M of median-of-means (``"als-mom"`` only).
    fold_mode : {"random", "contiguous", "chains"}, default "contiguous"
        How the samples are split into folds: at random, in M contiguous blocks of the
        recording order (robust to a burst of corrupted data in fewer than M/2 blocks), or
        in M groups of whole chains (robust to fewer than M/2 blocks of corrupted chains).
        No fold design helps against corruption spread uniformly over the samples: every
        fold is then contaminated alike.
    rule : {"ball", "cluster"}, default "ball"
        Median-of-means selection rule; ``"cluster"`` needs ``eps``.
    eps : float > 0, optional
        Target Frobenius accuracy of the cluster rule.
    holdout : float in (0, 0.5], default 0.2
        Fraction of distinct observed joint actions held out to choose each ridge.
    slice_rank : int >= 1, optional
        Rank of every slice P-hat(s, s') for ``"rtpm"`` (default ``transition_rank``).
    gamma : float in [0, 1), optional
        A discount to store with the model (for planning on it later).
    init : CPModel, optional
        An earlier fit on the same states and joint actions (Algorithm 1's previous
        iteration) that warm-starts every ALS fit whose ranks it matches (``"als"`` and
        ``"als-mom"``; ``"rtpm"`` has nothing to warm-start).
    max_rank : int >= 1, default `AUTO_MAX_RANK`
        With ``reward_rank="auto"`` and ``transition_rank="auto"`` (method ``"als"``): each
        state's ranks are chosen from 0 (the constant tensor) up to this (and the
        identifiable rank of its data) by held-out error with the one-standard-error rule
        (`tesseract_mb.estimators.ranks.select_rank`); the chosen ranks are in
        ``diagnostics.reward_ranks`` / ``transition_ranks`` (components, q_0 included).
    project : bool, default True
        Make every P-hat(s) a certified distribution by shrinking its action-dependent part
        toward the intercept q_0 where it would be negative
        (`tesseract_mb.estimators.distributions.shrink_to_distribution`: an exact CP tensor
        with the same components, rows still summing to one, untouched where the fit is
        already nonnegative). ``"rtpm"``'s slices, which do not sum to one, are first
        completed with the state's smoothed next-state frequencies as q_0 (`complete_rows`:
        P + q_0 (1 - sum_s' P), one more component). False leaves RTPM's P-hat as fitted
        (Lemma 1's f in the diagnostics).
    reward_loss : {"squared", "huber"}, default "squared"
        The loss of every R-hat(s) fit (``"als"`` and ``"als-mom"``): least squares, or the
        Huber loss by IRLS (`tesseract_mb.estimators.robust.fit_cp_huber`), which bounds the
        pull of joint actions whose mean reward is grossly off (a logging fault). It acts on
        the per-joint-action means, so an outlier is diluted by the other samples of its
        joint action first. With "auto" ranks, the ranks are chosen under least squares.
    n_jobs : int >= 1, default 1
        Threads fitting states side by side (the fits are independent and spend their
        time in numpy kernels that release the GIL; `tesseract_mb._parallel.thread_map`).
        The model, its diagnostics and the warnings (their order included) are the same for
        every ``n_jobs``. The CLI's ``--jobs`` defaults to the available cores.
    rng : int, Generator or None

    Returns
    -------
    CPModel
        With ``project`` (the default), every P-hat(s)(u, .) sums to one over s' for every
        joint action u and its entries are certified nonnegative (the diagnostics report the
        RMS row-sum deviation and the smallest entry seen, computed without densifying);
        without it, ALS fits still have rows summing to one and RTPM's need not.

    Warns
    -----
    InsufficientDataWarning
        For states with no samples or too few distinct joint actions (see the module
        docstring for the fallbacks).

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> data = sample_transitions(m, uniform_policy(2, 3, 4), 4000, rng=1)
    >>> est = estimate_model(data, reward_rank=2, transition_rank=2, rng=2)
    >>> len(est.rewards), bool(est.diagnostics.row_sum_rms.max() < 1e-9)
    (2, True)
    """
    auto = _check_estimate_args(
        dataset, reward_rank, transition_rank, method, n_folds, rule, eps, init, reward_loss
    )
    reward_rank = max_rank if auto else reward_rank
    transition_rank = max_rank + 1 if auto else transition_rank
    gen = as_generator(rng)
    ctx = _Context.of(
        dataset, gen, reward_rank, transition_rank, holdout, init, reward_loss, n_jobs
    )
    if method == "rtpm":
        fits = _fit_rtpm_states(ctx, slice_rank or transition_rank)
    elif method == "als" and auto:
        fits = _fit_als_auto_states(ctx, max_rank)
    elif method == "als":
        fits = _fit_als_states(ctx)
    else:
        fits = _fit_als_mom_states(ctx, dataset, n_folds, fold_mode, rule, eps, gen)
    if auto:  # the model's ranks: the largest chosen over the states
        reward_rank = max(1, max(fit.reward_rank for fit in fits))
        transition_rank = max(fit.transition_rank for fit in fits)
    if project:
        _project(fits, ctx.obs, complete=method == "rtpm")
    return CPModel(
        rewards=tuple(fit.reward for fit in fits),
        transitions=tuple(fit.transition for fit in fits),
        method=method,
        reward_rank=reward_rank,
        transition_rank=transition_rank,
        diagnostics=_diagnostics(ctx.obs, fits, gen),
        gamma=gamma,
    )


def _shape_of(data: Dataset | Observations) -> tuple[int, ...]:
    """(|U_1|, ..., |U_n|) of a dataset or of its grouping."""
    return tuple(data.shape if isinstance(data, Observations) else data.action_shape)


def _check_estimate_args(
    dataset: Dataset | Observations,
    reward_rank: int | str,
    transition_rank: int | str,
    method: str,
    n_folds: int,
    rule: str,
    eps: float | None,
    init: CPModel | None,
    reward_loss: str,
) -> bool:
    """The checks of `estimate_model` that relate its parameters; whether ranks are "auto"."""
    f = "estimate_model"
    auto = reward_rank == "auto" or transition_rank == "auto"
    if auto and (reward_rank, transition_rank) != ("auto", "auto"):
        raise ValueError(
            f"{f}: 'reward_rank' and 'transition_rank' are 'auto' together (both chosen from "
            f"data) or both integers; got {reward_rank!r} and {transition_rank!r}."
        )
    if auto and method != "als":
        raise ValueError(f"{f}: ranks 'auto' are chosen for method='als' only; got {method!r}.")
    if reward_loss != "squared" and method == "rtpm":
        raise ValueError(
            f"{f}: reward_loss={reward_loss!r} is a loss of the ALS fits ('als', 'als-mom'); "
            "method='rtpm' estimates moments and has no loss."
        )
    if method == "als-mom" and isinstance(dataset, Observations):
        raise ValueError(
            f"The 'dataset' parameter of {f} must be a Dataset with method='als-mom' (it "
            "splits the samples into folds); got their grouping (Observations), which keeps "
            "only per-joint-action sums."
        )
    if method == "als-mom" and n_folds > dataset.n_samples:
        raise ValueError(
            f"The 'n_folds' parameter of {f} must be at most the number of samples "
            f"({dataset.n_samples}) with method='als-mom' (every fold needs samples); got "
            f"{n_folds}."
        )
    if rule == "cluster" and method == "als-mom" and eps is None:
        raise ValueError("The 'cluster' rule of estimate_model needs 'eps'.")
    ns = dataset.n_states
    if dataset.n_samples == 0:
        raise ValueError("The 'dataset' parameter of estimate_model holds no samples.")
    if method == "rtpm":
        dataset.require_behaviour_prob("estimate_model(method='rtpm')")
    if init is not None and (
        not isinstance(init, CPModel)
        or init.n_states != ns
        or tuple(init.action_shape) != _shape_of(dataset)
    ):
        raise ValueError(
            f"The 'init' parameter of {f} must be a CPModel of the dataset's {ns} states and "
            f"joint actions {_shape_of(dataset)}."
        )
    return auto


def _project(fits: list[_StateFit], obs: Any, *, complete: bool) -> None:
    """Make every P-hat(s) a certified distribution, in place (``project=True``).

    RTPM's slices (``complete``) are fitted one next state at a time: every row is first
    completed to sum to one with the state's smoothed next-state frequencies as the
    default; then each P-hat(s) is shrunk toward its intercept where an entry would be
    negative.
    """
    for s, fit in enumerate(fits):
        if complete:
            fit.transition = complete_rows(fit.transition, obs[s].smoothed_next)
        fit.transition = shrink_to_distribution(fit.transition)[0]


def _diagnostics(obs: Any, fits: list[_StateFit], rng: np.random.Generator) -> ModelDiagnostics:
    ns = len(fits)
    shape = obs.shape
    probe = rng.integers(0, np.array(shape), size=(1024, len(shape)))
    row_rms = np.empty(ns)
    min_p = np.empty(ns)
    f_rng = np.empty((ns, 2))
    for s, fit in enumerate(fits):
        row_rms[s] = row_sum_deviation(fit.transition)
        # The probe and the observed joint actions a piece at a time (mins and maxes: the
        # same as of them all at once): no (m, |S|) fibres of a large state.
        m = obs[s].n_distinct
        pieces = (
            array_rows(obs[s], "coords", lo, lo + MERGE_ROWS) for lo in range(0, m, MERGE_ROWS)
        )
        low, f_low, f_high = np.inf, np.inf, -np.inf
        for pts in itertools.chain([probe], pieces):
            fib = evaluate_fibers(fit.transition, pts, mode=-1)
            with np.errstate(divide="ignore"):
                inv = 1.0 / fib.sum(axis=1)
            low = np.minimum(low, fib.min())  # NaN stays NaN, as fib.min() of them all
            f_low, f_high = np.minimum(f_low, inv.min()), np.maximum(f_high, inv.max())
        min_p[s], f_rng[s] = float(low), (float(f_low), float(f_high))
    counts = obs.state_counts
    return ModelDiagnostics(
        state_counts=counts,
        distinct_counts=np.array([o.n_distinct for o in obs.states], dtype=np.int64),
        unvisited=tuple(int(s) for s in np.flatnonzero(counts == 0)),
        fallback_states=tuple(s for s, fit in enumerate(fits) if fit.fallback),
        reward_ranks=np.array([fit.reward_rank for fit in fits], dtype=np.int64),
        transition_ranks=np.array([fit.transition_rank for fit in fits], dtype=np.int64),
        reward_ridges=np.array([fit.reward_ridge for fit in fits]),
        transition_ridges=np.array([fit.transition_ridge for fit in fits]),
        row_sum_rms=row_rms,
        min_probability=min_p,
        f_range=f_rng,
    )
