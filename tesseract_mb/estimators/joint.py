"""Structure shared across states: one CP fit with the state as a mode, sliced per state.

`estimate_model` fits |S| separate problems: R-hat(s) over (u_1..u_n) and P-hat(s) over
(u_1..u_n, s') for every state s. When the states share their factors (the ``"shared"``
generator structure: one CP tensor over (s, u_1..u_n, s')), that throws the sharing away,
and each state's fit sees only its own samples. `fit_joint_model` fits

- R-hat as ONE order-(n+1) CP tensor over (s, u_1..u_n) of rank ``reward_rank``, and
- P-hat as ONE order-(n+2) CP tensor over (s, u_1..u_n, s') with ``transition_rank``
  components, the intercept q_0 one of them, every fibre over s' summing to one
  (`fit_cp_als_cv` with the state as an extra leading mode and ``simplex_rows=True``),

then slices them per state: slicing the state mode multiplies the component weights by that
state's factor row, which is exact and keeps every R-hat(s) and P-hat(s) at rank <= the joint
rank (Assumptions 1-2). The cost is that of the sparse ALS on the distinct observed (s, u),
O(m (n + 1) k^2) per sweep, never |U|^n.

P-hat a distribution (issue 13 item 6)
--------------------------------------
The ALS factors are signed, so a fitted fibre can have negative entries even though it sums
to one (the ``simplex_rows`` intercept-plus-zero-sum form). Every P-hat(s) = q_0 + D(u, s')
is therefore *shrunk toward its intercept* where it is negative (`shrink_to_distribution`):
for one agent j, P'(s) = q_0 + m(u_j) D with m(a) in [0, 1], i.e. the mixture of P-hat(s)
with the data-chosen default q_0 (the fit's count-weighted mean next-state row, > 0) with
weight 1 - m(u_j) depending on agent j's action. It scales agent j's factor rows of D, so
P'(s) is an exact CP tensor with the same components, and its rows still sum to one.
m(a) is the largest factor that a *certified* lower bound of D over the joint actions with
u_j = a allows (`fibre_lower_bounds` with ``keep=j``), less a relative margin `MARGIN`; the
agent with the largest mean m is used. Actions whose slices are nonnegative keep m = 1, so a
defect at a few rarely tried actions costs only those slices, not the whole state.

The bound never enumerates |U|^n: the joint actions of as many agents as fit in
`BOUND_ENTRIES` / |S| head entries are enumerated, and each component's part over the
remaining agents is bounded by its exact range (a product over agents of independent factor
entries, whose extremes a running min / max finds in O(n |U| k)). With every agent
enumerated (n = 3, |U| = 10, |S| = 20) the bound is the exact minimum; otherwise it is
conservative and the shrink stronger than needed. Cost per state O(n H k |S| + n^2 |U| k)
with H <= BOUND_ENTRIES / |S|: 10-20 ms for all 20 states of the benchmark.

Measured (benchmarks/bench_joint.py's instances: |S| = 20, n = 3, |U| = 10, joint rank 5,
epsilon-greedy with epsilon 0.3, 5 seeds; all-entry MSE of P-hat against the truth,
medians). At 2 x 10^4 samples the raw joint fit has 0.08 % of its 4 x 10^5 entries below
zero, the most negative -0.15 (worst seed -0.35); its MSE is 8.5e-5; clipping at zero and
renormalising every row (not a CP tensor) gives 7.5e-5; the smallest mixture with a fixed
distribution that is nonnegative (`lift_to_distribution`: add each column's certified
deficit, renormalise; the fallback when there is no positive intercept) 1.9e-4, since one bad
joint action sets the weight for the whole state; mixing each state with its add-one
smoothed next-state frequencies at the smallest nonnegative weight 5.8e-5; the shrink
4.9e-5. At 10^5 samples the fit is good and all but the lift are within 3 % (1.5-1.6e-5),
except on one seed whose ridge choice blew up (raw 3.8e-4: clipped 2.1e-4, shrink 6.9e-5,
smoothed-frequency mixing 3.9e-5).

Choosing between per-state and joint
------------------------------------
`choose_structure` fits both on a training split of the transitions (`split_holdout`) and
scores them on the held-out ones with `heldout_metrics`: the transitions by the next-state
log-likelihood (rows floored at `PROB_FLOOR` and renormalised), the rewards by their squared
error, each by the one-standard-error rule on the paired per-transition differences (the
structure with fewer degrees of freedom, the joint one at equal ranks, wins unless the other
is better by more than one standard error). The two parts are chosen separately (they are
separate fits): a model whose transitions share structure across states while its rewards do
not gets joint transitions and per-state rewards. The winners are refitted on all the data.
The held-out transitions follow the behaviour policy, so the choice judges prediction where
the data are; the benchmark also reports the error at never-observed joint actions.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from .._validation import as_generator, check_float, check_int
from ..exceptions import ConvergenceWarning, InsufficientDataWarning
from ..sampling import Dataset

# re-exported: the joint fit itself lives in ._joint_fit; every name keeps importing from here.
from ._joint_fit import PROBE_ACTIONS as PROBE_ACTIONS
from ._joint_fit import JointDiagnostics, _check_common, fit_joint_model
from .distributions import (
    BOUND_ENTRIES,
    MARGIN,
    FibreBounds,
    Projection,
    fibre_lower_bounds,
    lift_to_distribution,
    shrink_to_distribution,
)
from .model import (
    MAX_JOBS,
    CPModel,
    ModelDiagnostics,
    degrees_of_freedom,
    estimate_model,
)

__all__ = [
    "BOUND_ENTRIES",
    "MARGIN",
    "STRUCTURE_CHOICES",
    "Comparison",
    "FibreBounds",
    "JointDiagnostics",
    "Projection",
    "StructureChoice",
    "choose_structure",
    "fibre_lower_bounds",
    "fit_joint_model",
    "lift_to_distribution",
    "shrink_to_distribution",
]

#: The two structures `choose_structure` compares.
STRUCTURE_CHOICES: tuple[str, ...] = ("per-state", "joint")


# ---------------------------------------------------------------------- choosing the structure
@dataclass(frozen=True)
class Comparison:
    """One part's held-out comparison in `choose_structure`, by the one-standard-error rule.

    Attributes
    ----------
    criterion : str
        "next_state_loglik" (higher is better) or "reward_mse" (lower is better).
    joint_minus_per_state : float
        Mean over the held-out transitions of the joint fit's per-transition score minus the
        per-state fit's (log-likelihood, or squared reward error).
    standard_error : float
        Standard error of that mean of paired differences.
    simpler : {"per-state", "joint"}
        The structure with fewer degrees of freedom (the joint one unless its ranks are
        much larger): it wins unless the other is better by more than one standard error.
    winner : {"per-state", "joint"}
    """

    criterion: str
    joint_minus_per_state: float
    standard_error: float
    simpler: str
    winner: str


@dataclass(frozen=True)
class StructureChoice:
    """Result of `choose_structure`.

    Attributes
    ----------
    transition_structure : {"per-state", "joint"}
        The winner on the held-out next-state log-likelihood (`Comparison`).
    reward_structure : {"per-state", "joint"}
        The winner on the held-out squared reward error.
    scores : tuple of HeldoutMetrics
        The per-state and the joint fit on the training split, scored on the held-out
        transitions (``method`` is the structure's name).
    transitions, rewards : Comparison
        The two comparisons behind the choices.
    n_train, n_test : int
        Transitions in the two splits.
    refit_seconds : float
        Time of the winner's refit on all the data (0 without a refit).
    model : CPModel or None
        The winner refitted on all the data: P-hat from the transition winner, R-hat from
        the reward winner (``method`` "als", "als-joint", or "als-mixed" when they differ);
        None with ``refit=False``.
    """

    transition_structure: str
    reward_structure: str
    scores: tuple[Any, ...]
    transitions: Comparison
    rewards: Comparison
    n_train: int
    n_test: int
    refit_seconds: float
    model: CPModel | None

    @property
    def structure(self) -> str:
        """The structure both parts chose ("per-state" or "joint"), else "mixed"."""
        if self.transition_structure == self.reward_structure:
            return self.transition_structure
        return "mixed"

    def score(self, structure: str) -> Any:
        """The `HeldoutMetrics` of ``structure`` ("per-state" or "joint")."""
        for m in self.scores:
            if m.method == structure:
                return m
        raise KeyError(f"No scores for {structure!r}; choose from {list(STRUCTURE_CHOICES)}.")

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the choices, the split sizes and every candidate's scores."""
        return {
            "transition_structure": self.transition_structure,
            "reward_structure": self.reward_structure,
            "structure": self.structure,
            "n_train": self.n_train,
            "n_test": self.n_test,
            "refit_seconds": self.refit_seconds,
            "scores": [asdict(m) for m in self.scores],
            "transitions": asdict(self.transitions),
            "rewards": asdict(self.rewards),
        }


def _quiet_fit(fit: Any, *args: Any, **kwargs: Any) -> tuple[CPModel, float]:
    """A fit whose fallbacks and unconverged refits are its answer on this split."""
    start = time.perf_counter()
    with _parallel.suppress(InsufficientDataWarning, ConvergenceWarning):
        model = fit(*args, **kwargs)
    return model, time.perf_counter() - start


def _combine(reward_model: CPModel, transition_model: CPModel, reward_structure: str) -> CPModel:
    """R-hat of one model with P-hat of the other (the transition side's diagnostics, with
    the reward fields of the reward side)."""
    rd, td = reward_model.diagnostics, transition_model.diagnostics
    ns = transition_model.n_states
    if not isinstance(td, JointDiagnostics):
        nan = np.full(ns, np.nan)
        td = JointDiagnostics(
            **{name: getattr(td, name) for name in _BASE_FIELDS},
            reward_structure=reward_structure,
            transition_structure="per-state",
            raw_lower_bound=nan,
            certified_min=nan,
            shrink_agent=np.full(ns, -1, dtype=np.int64),
            shrink_min=np.ones(ns),
            bound_exact=np.zeros(ns, dtype=bool),
        )
    diagnostics = replace(
        td,
        reward_structure=reward_structure,
        reward_ranks=rd.reward_ranks,
        reward_ridges=rd.reward_ridges,
        fallback_states=tuple(sorted(set(rd.fallback_states) | set(td.fallback_states))),
    )
    return CPModel(
        rewards=reward_model.rewards,
        transitions=transition_model.transitions,
        method="als-mixed",
        reward_rank=reward_model.reward_rank,
        transition_rank=transition_model.transition_rank,
        diagnostics=diagnostics,
        gamma=transition_model.gamma,
    )


_BASE_FIELDS = tuple(f.name for f in fields(ModelDiagnostics))


def _dof(rank: int, shape: tuple[int, ...]) -> int:
    return degrees_of_freedom(rank, len(shape), shape)


def _per_transition(
    model: CPModel, test: Dataset
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per held-out transition: log P-hat(s'|s, u) (rows floored at `PROB_FLOOR` and
    renormalised, as `heldout_metrics` scores them) and the squared reward error."""
    from .heldout import PROB_FLOOR

    p = np.maximum(model.next_state_probs(test.states, test.actions), PROB_FLOOR)
    p /= p.sum(axis=1, keepdims=True)
    ll = np.log(p[np.arange(test.n_samples), test.next_states])
    sq = (test.rewards - model.reward_at(test.states, test.actions)) ** 2
    return ll, sq


def _compare(
    criterion: str, diff: NDArray[np.float64], dof: tuple[int, int], *, higher: bool
) -> Comparison:
    """The one-standard-error rule on paired differences (joint minus per-state)."""
    mean = float(diff.mean())
    se = float(diff.std(ddof=1) / math.sqrt(diff.size)) if diff.size > 1 else math.inf
    simpler = "joint" if dof[1] <= dof[0] else "per-state"
    gain = mean if higher else -mean  # how much better the joint fit is
    if simpler == "joint":
        winner = "per-state" if -gain > se else "joint"
    else:
        winner = "joint" if gain > se else "per-state"
    return Comparison(criterion, mean, se, simpler, winner)


def choose_structure(
    dataset: Dataset,
    *,
    reward_rank: int,
    transition_rank: int,
    joint_reward_rank: int | None = None,
    joint_transition_rank: int | None = None,
    test_fraction: float = 0.2,
    holdout: float = 0.2,
    refit: bool = True,
    gamma: float | None = None,
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
) -> StructureChoice:
    """Per-state or joint: fit both on a training split, compare on held-out transitions.

    ``estimate_model(method="als")`` (one CP fit per state) and `fit_joint_model` (one fit
    with the state as a mode) are fitted on the same random ``1 - test_fraction`` of the
    transitions (`split_holdout`) and scored on the rest by `heldout_metrics`: the
    transitions by the next-state log-likelihood (rows floored at `PROB_FLOOR` and
    renormalised), the rewards by their squared error. The two parts are chosen
    separately, each by the one-standard-error rule on the paired per-transition
    differences: the structure with fewer degrees of freedom (the joint one at equal ranks,
    |S| times fewer) wins unless the other's mean score is better by more than one
    standard error (`Comparison`). The held-out transitions follow the behaviour policy,
    so this judges prediction where the data are, not at joint actions it never tries.

    Parameters
    ----------
    dataset : Dataset
    reward_rank, transition_rank : int >= 1
        The per-state fit's ranks (as in `estimate_model`).
    joint_reward_rank, joint_transition_rank : int >= 1, optional
        The joint fit's ranks (over (s, u) and (s, u, s')); default the per-state ones.
        A joint rank bounds every state's rank, so independent per-state rewards of rank
        k1 need up to |S| k1 jointly.
    test_fraction : float in (0, 1), default 0.2
        Fraction of the transitions held out for the comparison.
    holdout : float in (0, 0.5], default 0.2
        Each fit's own ridge-validation fraction (of its distinct observed entries).
    refit : bool, default True
        Refit the winners on all the data (`StructureChoice.model`).
    gamma : float in [0, 1), optional
        A discount to store with the refitted model.
    n_jobs : int >= 1, default 1
        Threads of the per-state fits (`estimate_model`'s ``n_jobs``; same result).
    rng : int, Generator or None
        Drives the split and every fit (independent streams).

    Returns
    -------
    StructureChoice

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> m = generate_mmdp(2, 3, 6, transition_rank=3, structure="shared", rng=0)
    >>> data = sample_transitions(m, uniform_policy(6, 2, 3), 3000, rng=1)
    >>> choice = choose_structure(data, reward_rank=2, transition_rank=3, refit=False, rng=2)
    >>> choice.transition_structure in STRUCTURE_CHOICES, choice.n_test
    (True, 600)
    """
    # heldout imports the registry, which may import this module: import it when used.
    from .heldout import split_holdout

    f = "choose_structure"
    k1, k2, holdout, gamma = _check_common(f, dataset, reward_rank, transition_rank, holdout, gamma)
    jk1, jk2, test_fraction, n_jobs = _check_structure_args(
        f, (k1, k2), (joint_reward_rank, joint_transition_rank), test_fraction, refit, n_jobs
    )
    split_rng, per_rng, joint_rng, per_refit, joint_refit = as_generator(rng).spawn(5)
    train, test = split_holdout(dataset, test_fraction, rng=split_rng)
    fits = _Candidates(k1, k2, jk1, jk2, holdout, gamma, n_jobs)
    scores, transitions, rewards = fits.compare(train, test, (per_rng, joint_rng))
    p_winner, r_winner = transitions.winner, rewards.winner
    model: CPModel | None = None
    refit_seconds = 0.0
    if refit:
        model, refit_seconds = fits.refit(dataset, p_winner, r_winner, (per_refit, joint_refit))
    return StructureChoice(
        transition_structure=p_winner,
        reward_structure=r_winner,
        scores=tuple(scores),
        transitions=transitions,
        rewards=rewards,
        n_train=train.n_samples,
        n_test=test.n_samples,
        refit_seconds=refit_seconds,
        model=model,
    )


def _check_structure_args(
    f: str,
    ranks: tuple[int, int],
    joint_ranks: tuple[Any, Any],
    test_fraction: Any,
    refit: Any,
    n_jobs: Any,
) -> tuple[int, int, float, int]:
    """Check `choose_structure`'s own arguments; the joint ranks default to the per-state ones."""
    (k1, k2), (joint_reward_rank, joint_transition_rank) = ranks, joint_ranks
    jk1 = (
        k1
        if joint_reward_rank is None
        else check_int(joint_reward_rank, "joint_reward_rank", low=1, func=f)
    )
    jk2 = (
        k2
        if joint_transition_rank is None
        else check_int(joint_transition_rank, "joint_transition_rank", low=1, func=f)
    )
    test_fraction = check_float(
        test_fraction, "test_fraction", low=0.0, high=1.0, low_open=True, high_open=True, func=f
    )
    if not isinstance(refit, bool):
        raise TypeError(f"The 'refit' parameter of {f} must be a bool. Got {refit!r} instead.")
    n_jobs = check_int(n_jobs, "n_jobs", low=1, high=MAX_JOBS, func=f)
    return jk1, jk2, test_fraction, n_jobs


@dataclass(frozen=True)
class _Candidates:
    """The per-state and the joint fit of `choose_structure`, with their settings."""

    k1: int
    k2: int
    jk1: int
    jk2: int
    holdout: float
    gamma: float | None
    n_jobs: int

    def fit(
        self, structure: str, data: Dataset, stream: np.random.Generator
    ) -> tuple[CPModel, float]:
        """The fit of ``structure`` ("per-state" or "joint") on ``data``, and its seconds."""
        if structure == "joint":
            return _quiet_fit(
                fit_joint_model,
                data,
                reward_rank=self.jk1,
                transition_rank=self.jk2,
                holdout=self.holdout,
                gamma=self.gamma,
                rng=stream,
            )
        return _quiet_fit(
            estimate_model,
            data,
            reward_rank=self.k1,
            transition_rank=self.k2,
            method="als",
            holdout=self.holdout,
            gamma=self.gamma,
            n_jobs=self.n_jobs,
            rng=stream,
        )

    def compare(
        self,
        train: Dataset,
        test: Dataset,
        streams: tuple[np.random.Generator, np.random.Generator],
    ) -> tuple[list[Any], Comparison, Comparison]:
        """Fit both structures on ``train``, score them on ``test``: metrics and comparisons.

        Per-state first, then joint (``streams`` in that order); returns their
        `HeldoutMetrics` and the transition and the reward `Comparison`.
        """
        from .heldout import heldout_metrics  # see choose_structure

        scores, loglik, sq_err = [], [], []
        for name, stream in (("per-state", streams[0]), ("joint", streams[1])):
            candidate, seconds = self.fit(name, train, stream)
            scored = heldout_metrics(candidate, test, method=name)
            scores.append(replace(scored, fit_seconds=seconds))
            ll, sq = _per_transition(candidate, test)
            loglik.append(ll)
            sq_err.append(sq)
        shape = (train.n_states, *train.action_shape)
        ns = train.n_states
        # Degrees of freedom: |S| per-state tensors against one tensor with a state mode.
        r_dof = (ns * degrees_of_freedom(self.k1, len(shape) - 1, shape[1:]), _dof(self.jk1, shape))
        p_dof = (
            ns * degrees_of_freedom(self.k2, len(shape), (*shape[1:], ns)),
            _dof(self.jk2, (*shape, ns)),
        )
        transitions = _compare("next_state_loglik", loglik[1] - loglik[0], p_dof, higher=True)
        rewards = _compare("reward_mse", sq_err[1] - sq_err[0], r_dof, higher=False)
        return scores, transitions, rewards

    def refit(
        self,
        dataset: Dataset,
        p_winner: str,
        r_winner: str,
        streams: tuple[np.random.Generator, np.random.Generator],
    ) -> tuple[CPModel, float]:
        """Refit the winners on all of ``dataset``: the model and the refits' seconds.

        P-hat comes from the transition winner, R-hat from the reward winner (`_combine`
        when they differ); ``streams`` are the per-state and the joint refit's.
        """
        fitted = {}
        refit_seconds = 0.0
        for name in dict.fromkeys((p_winner, r_winner)):
            stream = streams[1] if name == "joint" else streams[0]
            fitted[name], seconds = self.fit(name, dataset, stream)
            refit_seconds += seconds
        if p_winner == r_winner:
            return fitted[p_winner], refit_seconds
        return _combine(fitted[r_winner], fitted[p_winner], r_winner), refit_seconds
