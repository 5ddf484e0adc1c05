"""The estimator registry: every method of the toolkit, by name, with its own options.

One table, `ESTIMATORS`, maps a method name to an `Estimator`: the function that fits a
whole model from a `Dataset` (returning a `tesseract_mb.protocols.Model`), the options
that method takes (with their defaults, ranges and command-line flags), and what it needs.
The command line, the experiments, the theory checks, the scaling sweeps and Algorithm 1
all look methods up here, so adding an estimator means adding one entry below.

Examples
--------
>>> sorted(ESTIMATORS)
['als', 'als-mom', 'rtpm', 'square-deal', 'tabular']
>>> ESTIMATORS["als"].option_names
('holdout', 'structure', 'reward_loss', 'max_rank')
>>> ESTIMATORS["als-mom"].option_names
('holdout', 'reward_loss', 'n_folds', 'fold_mode', 'rule', 'eps')
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from .._validation import (
    MAX_RANK,
    NONE,
    SEED,
    Checked,
    Implements,
    Instance,
    Int,
    Options,
    Real,
    check_choice,
    validate_params,
)
from ..cp import constant_cp
from ..protocols import Model
from ..sampling import Dataset
from ..sparse import Tensor
from .als import fit_cp_als_cv
from .convex import estimate_square_deal, unfolding_shape
from .joint import choose_structure, fit_joint_model
from .model import AUTO_MAX_RANK, FOLD_MODES, MAX_JOBS, REWARD_LOSSES, CPModel, estimate_model
from .mom import MOM_RULES
from .observations import Observations, StateObservations
from .rtpm import moment_entries, whitened_rtpm
from .tabular import REWARD_FILLS, TRANSITION_FILLS, fit_tabular

__all__ = [
    "ESTIMATORS",
    "Estimator",
    "Option",
    "estimator_names",
    "fit_model",
    "get_estimator",
]


@dataclass(frozen=True)
class Option:
    """One option of an estimator: its keyword, default, allowed values and CLI flag.

    ``kind`` is "int", "float" or "choice"; ``low`` / ``high`` bound numbers (inclusive
    unless ``high_open``); ``choices`` lists the allowed strings. The value itself is
    validated by the estimator's function, which names the parameter. ``default_from`` names
    an `MMDP` attribute whose value is the default when a true model is at hand (``estimate
    --model``), e.g. rtpm's slice rank from the model's declared k2.
    """

    name: str
    flag: str
    default: Any
    help: str
    kind: Literal["int", "float", "choice"]
    low: float | None = None
    high: float | None = None
    high_open: bool = False
    choices: tuple[str, ...] = ()
    default_from: str | None = None


@dataclass(frozen=True)
class Estimator:
    """A registered method.

    Attributes
    ----------
    name : str
    summary : str
        One line for help texts.
    fit : callable
        ``fit(dataset, *, reward_rank, transition_rank, gamma, rng, **options) -> Model``.
    options : tuple of Option
    uses_ranks : bool
        Whether ``reward_rank`` / ``transition_rank`` mean anything to it.
    needs_behaviour_prob : bool
        Whether it needs the samples' behaviour probabilities (importance weights).
    sample_scale : {"dof", "joint"}
        What its sample needs grow with: the degrees of freedom k (sum_i |U_i| - n + 1) of
        a CP tensor, or the |U|^n joint actions (a method that ignores tensor structure).
    fit_reward : callable or None
        ``fit_reward(obs, rank, rng) -> CPTensor``: one reward tensor from one state's
        observations (Theorem 2's sample-scaling sweeps); None if only whole models.
    dense : bool
        Whether it holds a dense |U|^n unfolding (a reference for small problems; see
        `skip_reason`).
    max_rank : callable or None
        ``max_rank(action_shape) -> int``: the largest rank it can fit (None: no limit).
    warm_start : bool
        Whether ``fit`` takes ``init=`` (an earlier model of its own kind to start from).
    threads : bool
        Whether ``fit`` takes ``n_jobs=`` (threads fitting the states side by side, the
        result the same for every value).
    grouped : bool
        Whether ``fit`` also takes the grouping of the samples (`Observations`, e.g. of a log
        streamed in chunks) in place of a Dataset, with the same result: what it fits from
        is the per-(s, u) counts and sums. (als: its per-state structure.)
    """

    name: str
    summary: str
    fit: Callable[..., Model]
    options: tuple[Option, ...] = ()
    uses_ranks: bool = True
    needs_behaviour_prob: bool = False
    sample_scale: Literal["dof", "joint"] = "dof"
    fit_reward: Callable[[StateObservations, int, np.random.Generator], Tensor] | None = None
    dense: bool = False
    max_rank: Callable[[tuple[int, ...]], int] | None = None
    warm_start: bool = False
    threads: bool = False
    grouped: bool = False

    @property
    def option_names(self) -> tuple[str, ...]:
        """The keywords ``fit`` accepts besides the ranks, gamma and rng."""
        return tuple(o.name for o in self.options)

    def defaults(self) -> dict[str, Any]:
        """Every option at its default."""
        return {o.name: o.default for o in self.options}

    def skip_reason(self, dataset: Dataset, options: Mapping[str, Any] | None = None) -> str | None:
        """Why the method cannot run on ``dataset`` (None: it can): behaviour probabilities
        it needs and the data lack, or a joint space too large for a dense method."""
        if self.needs_behaviour_prob and not getattr(dataset, "has_ipw", True):
            return (
                f"{self.name} skipped: the grouping was made without the importance-weighted "
                "sums (ipw=False)"
            )
        if self.needs_behaviour_prob and not dataset.has_behaviour_prob:
            return (
                f"{self.name} skipped: the data have no behaviour probabilities (importance "
                "weights)"
            )
        if not self.dense:
            return None
        action_shape = dataset.action_shape
        if len(action_shape) < 2:
            return f"{self.name} skipped: a square unfolding needs at least two agents"
        limit = {**self.defaults(), **(options or {})}.get("max_entries")
        rows, cols = unfolding_shape(tuple(action_shape))
        if limit is not None and rows * cols > limit:
            return (
                f"{self.name} skipped: its square unfolding is {rows} x {cols} "
                f"(> max_entries {limit})"
            )
        return None


# ---------------------------------------------------------------------- the fits
def _fit_tabular(
    dataset: Dataset | Observations,
    *,
    reward_rank: int | None = None,
    transition_rank: int | None = None,
    gamma: float | None = None,
    rng: Any = None,
    reward_fill: str = "zero",
    transition_fill: str = "uniform",
) -> Model:
    del reward_rank, transition_rank, rng  # the empirical means have neither ranks nor noise
    return fit_tabular(
        dataset, reward_fill=reward_fill, transition_fill=transition_fill, gamma=gamma
    )


def _cp_fit(method: str) -> Callable[..., Model]:
    def fit(
        dataset: Dataset | Observations,
        *,
        reward_rank: int,
        transition_rank: int,
        gamma: float | None = None,
        rng: int | np.random.Generator | None = None,
        **options: Any,
    ) -> Model:
        if "rows" in options:  # rtpm: P-hat made a distribution, or its slices as fitted
            options = dict(options)
            options["project"] = options.pop("rows") == "distribution"
        return estimate_model(
            dataset,
            reward_rank=reward_rank,
            transition_rank=transition_rank,
            method=method,
            gamma=gamma,
            rng=rng,
            **options,
        )

    fit.__name__ = f"fit_{method.replace('-', '_')}"
    fit.__doc__ = f"`estimate_model` with ``method={method!r}``."
    return fit


STRUCTURES: tuple[str, ...] = ("per-state", "joint", "auto")
RTPM_ROWS: tuple[str, ...] = ("distribution", "as-fitted")


def _fit_als(
    dataset: Dataset | Observations,
    *,
    reward_rank: int | str,
    transition_rank: int,
    gamma: float | None = None,
    rng: int | np.random.Generator | None = None,
    holdout: float = 0.2,
    structure: str = "per-state",
    reward_loss: str = "squared",
    max_rank: int = AUTO_MAX_RANK,
    init: Model | None = None,
    n_jobs: int = 1,
) -> Model:
    """ALS per state, one joint fit with the state as a mode, or the better on held-out."""
    check_choice(structure, "structure", STRUCTURES, func="fit_model('als')")
    check_choice(reward_loss, "reward_loss", REWARD_LOSSES, func="fit_model('als')")
    if reward_loss != "squared" and structure != "per-state":
        raise ValueError(
            f"fit_model('als'): reward_loss={reward_loss!r} needs structure='per-state' "
            f"(the joint fit has least squares only); got structure={structure!r}."
        )
    if structure != "per-state" and "auto" in (reward_rank, transition_rank):
        raise ValueError(
            f"fit_model('als'): ranks 'auto' are chosen per state; structure={structure!r} "
            "needs int 'reward_rank' and 'transition_rank' (CLI: --fit-structure with "
            "--reward-rank K --transition-rank K)."
        )
    kw: dict[str, Any] = dict(
        reward_rank=reward_rank, transition_rank=transition_rank, holdout=holdout, gamma=gamma
    )
    if structure != "per-state" and isinstance(dataset, Observations):
        raise ValueError(
            f"fit_model('als'): structure={structure!r} needs the samples (a Dataset); its "
            "grouping (Observations) is fitted with structure='per-state' only."
        )
    if structure == "joint":
        return fit_joint_model(dataset, rng=rng, **kw)
    if structure == "auto":
        return choose_structure(dataset, rng=rng, n_jobs=n_jobs, **kw).model
    init_cp = init if isinstance(init, CPModel) else None
    if reward_rank == "auto":
        kw["max_rank"] = max_rank
    return estimate_model(
        dataset,
        method="als",
        init=init_cp,
        reward_loss=reward_loss,
        n_jobs=n_jobs,
        rng=rng,
        **kw,
    )


def _fit_square_deal(
    dataset: Dataset,
    *,
    reward_rank: int | None = None,
    transition_rank: int | None = None,
    gamma: float | None = None,
    rng: int | np.random.Generator | None = None,
    max_entries: int = 20_000,
) -> Model:
    del reward_rank, transition_rank  # the nuclear norm chooses the rank (lam on held-out)
    return estimate_square_deal(dataset, max_entries=max_entries, gamma=gamma, rng=rng)


def _als_reward(obs: StateObservations, rank: int, rng: np.random.Generator) -> Tensor:
    cv = fit_cp_als_cv(obs.coords, obs.reward_mean, obs.shape, rank, counts=obs.counts, rng=rng)
    return cv.cp


def _rtpm_reward(obs: StateObservations, rank: int, rng: np.random.Generator) -> Tensor:
    coords, values = moment_entries(obs, "reward")
    try:
        return whitened_rtpm(coords, values, obs.shape, rank, rng=rng).cp
    except ValueError:  # pairwise moments below rank k: estimate_model's fallback
        mean = float(obs.total("reward_sum") / obs.n_samples)
        return constant_cp(mean, obs.shape)


# ---------------------------------------------------------------------- options
_HOLDOUT = Option(
    "holdout",
    "--ridge-holdout",
    0.2,
    "fraction of the distinct observed joint actions of a state held out to choose each "
    "ALS ridge (0.2)",
    "float",
    low=0.0,
    high=0.5,
)
_REWARD_LOSS = Option(
    "reward_loss",
    "--fit-reward-loss",
    "squared",
    "loss of the R-hat fits: least squares, or huber (IRLS) for logs with gross reward "
    "errors (squared)",
    "choice",
    choices=REWARD_LOSSES,
)

ESTIMATORS: Mapping[str, Estimator] = MappingProxyType(
    {
        "tabular": Estimator(
            "tabular",
            "empirical mean reward and next-state frequencies per observed (s, u)",
            _fit_tabular,
            (
                Option(
                    "reward_fill",
                    "--reward-fill",
                    "zero",
                    "tabular R-hat at unobserved joint actions: zero or the state's mean (zero)",
                    "choice",
                    choices=REWARD_FILLS,
                ),
                Option(
                    "transition_fill",
                    "--transition-fill",
                    "uniform",
                    "tabular P-hat row at unobserved joint actions (uniform)",
                    "choice",
                    choices=TRANSITION_FILLS,
                ),
            ),
            uses_ranks=False,
            sample_scale="joint",
            grouped=True,
        ),
        "rtpm": Estimator(
            "rtpm",
            "whitening + robust tensor power method on importance-weighted moments",
            _cp_fit("rtpm"),
            (
                Option(
                    "slice_rank",
                    "--fit-slice-rank",
                    None,
                    "rank of every slice P-hat(s, s') for rtpm (default: the model's k2, "
                    "else the transition rank)",
                    "int",
                    low=1,
                    default_from="transition_rank",
                ),
                Option(
                    "rows",
                    "--fit-rtpm-rows",
                    "distribution",
                    "rtpm's P-hat rows: 'distribution' completes them to sum to one (default "
                    "q_0: the state's next-state frequencies) and shrinks toward q_0 where an "
                    "entry would be negative; 'as-fitted' keeps the slices (Lemma 1's f)",
                    "choice",
                    choices=RTPM_ROWS,
                ),
            ),
            needs_behaviour_prob=True,
            fit_reward=_rtpm_reward,
            max_rank=lambda shape: min(shape),  # whitening projects each mode onto k vectors
            threads=True,
            grouped=True,
        ),
        "als": Estimator(
            "als",
            "CP-ALS on the observed entries, ridge chosen on held-out entries",
            _fit_als,
            (
                _HOLDOUT,
                Option(
                    "structure",
                    "--fit-structure",
                    "per-state",
                    "one CP fit per state, one joint fit with the state as a mode "
                    "(states sharing factors; P-hat a certified distribution), or auto: "
                    "the better on held-out transitions (per-state)",
                    "choice",
                    choices=STRUCTURES,
                ),
                _REWARD_LOSS,
                Option(
                    "max_rank",
                    "--fit-max-rank",
                    AUTO_MAX_RANK,
                    "largest rank tried with ranks 'auto' (R-hat; P-hat gets one more "
                    f"component for its intercept) ({AUTO_MAX_RANK})",
                    "int",
                    low=1,
                ),
            ),
            fit_reward=_als_reward,
            warm_start=True,
            threads=True,
            grouped=True,
        ),
        "als-mom": Estimator(
            "als-mom",
            "ALS on M folds, one fit selected by median-of-means (Theorem 2's proof)",
            _cp_fit("als-mom"),
            (
                _HOLDOUT,
                _REWARD_LOSS,
                Option(
                    "n_folds", "--folds", 5, "median-of-means folds M of als-mom (5)", "int", low=3
                ),
                Option(
                    "fold_mode",
                    "--fold-mode",
                    "contiguous",
                    "how als-mom splits the samples into folds: blocks of the recording order "
                    "(robust to a burst of bad data), groups of whole chains (robust to bad "
                    "chains), or at random (contiguous)",
                    "choice",
                    choices=FOLD_MODES,
                ),
                Option(
                    "rule",
                    "--mom-rule",
                    "ball",
                    "median-of-means selection rule of als-mom; cluster needs --mom-eps (ball)",
                    "choice",
                    choices=MOM_RULES,
                ),
                Option(
                    "eps",
                    "--mom-eps",
                    None,
                    "target Frobenius accuracy of the cluster rule",
                    "float",
                    low=0.0,
                ),
            ),
            warm_start=True,
            threads=True,
        ),
        "square-deal": Estimator(
            "square-deal",
            "convex reference: nuclear norm of the most square unfolding (dense)",
            _fit_square_deal,
            (
                Option(
                    "max_entries",
                    "--square-deal-max-entries",
                    20_000,
                    "run the convex reference only if its dense square unfolding has at most "
                    "this many entries (20000)",
                    "int",
                    low=1,
                ),
            ),
            uses_ranks=False,
            dense=True,
        ),
    }
)


# ---------------------------------------------------------------------- lookup
def estimator_names(
    *, uses_ranks: bool | None = None, dense: bool | None = None
) -> tuple[str, ...]:
    """Registered method names, optionally only those that use ranks / are dense."""
    return tuple(
        name
        for name, e in ESTIMATORS.items()
        if (uses_ranks is None or e.uses_ranks == uses_ranks)
        and (dense is None or e.dense == dense)
    )


def chooses_ranks(method: str, options: Mapping[str, Any] | None = None) -> bool:
    """Whether ``method`` with ``options`` can choose its ranks from data (ranks "auto"):
    als fitted per state (a joint fit, or the choice of structure, takes int ranks). Callers
    with no ranks given (`fit`, `run_tesseract` without a judge) default to "auto" then."""
    return method == "als" and (options or {}).get("structure", "per-state") == "per-state"


def get_estimator(name: str, *, func: str | None = None) -> Estimator:
    """The registered `Estimator` called ``name`` (a clear error listing the others)."""
    check_choice(name, "method", tuple(ESTIMATORS), func=func)
    return ESTIMATORS[name]


@validate_params(
    method=Checked("a registered estimator's name (ESTIMATORS)"),
    dataset=Instance((Dataset, Observations), "a Dataset, or its grouping (Observations)"),
    reward_rank=(Int(1, MAX_RANK), Options(("auto",)), NONE),
    transition_rank=(Int(1, MAX_RANK), Options(("auto",)), NONE),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
    init=(Implements(Model, "an earlier fit (a Model) to warm-start from"), NONE),
    n_jobs=Int(1, MAX_JOBS),
    rng=SEED,
    options=Checked("the method's own options (ESTIMATORS[method].options)"),
)
def fit_model(
    method: str,
    dataset: Dataset | Observations,
    *,
    reward_rank: int | str | None = None,
    transition_rank: int | None = None,
    gamma: float | None = None,
    init: Model | None = None,
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
    **options: Any,
) -> Model:
    """Fit a whole model (R-hat(s), P-hat(s) for every state) with a registered method.

    Parameters
    ----------
    method : str
        A name of `ESTIMATORS`.
    dataset : Dataset or Observations
        The samples, or their grouping for the methods that fit from one
        (``Estimator.grouped``: a log grouped in chunks, the same model).
    reward_rank, transition_rank : int >= 1
        Needed by the methods that use ranks (``Estimator.uses_ranks``), ignored by the
        others.
    gamma : float in [0, 1), optional
        Stored with the model for planning.
    init : Model, optional
        An earlier fit to warm-start from, for the methods that can
        (``Estimator.warm_start``); ignored by the others.
    n_jobs : int >= 1, default 1
        Threads fitting the states side by side, for the methods that can
        (``Estimator.threads``: als, als-mom, rtpm); the model is the same for every value.
        Ignored by the others.
    rng : int, Generator or None
    **options
        The method's own options (``ESTIMATORS[method].options``); an option the method
        does not take is an error that lists the ones it does.

    Returns
    -------
    Model

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> data = sample_transitions(m, uniform_policy(2, 3, 4), 2000, rng=1)
    >>> model = fit_model("als", data, reward_rank=2, transition_rank=2, rng=2)
    >>> model.n_states, model.action_shape
    (2, (4, 4, 4))
    """
    f = "fit_model"
    est = get_estimator(method, func=f)
    unknown = sorted(set(options) - set(est.option_names))
    if unknown:
        takes = ", ".join(repr(n) for n in est.option_names) or "none"
        raise TypeError(
            f"The estimator {method!r} has no option {', '.join(repr(u) for u in unknown)}; "
            f"its options are: {takes}."
        )
    if est.uses_ranks and (reward_rank is None or transition_rank is None):
        raise ValueError(
            f"The estimator {method!r} needs 'reward_rank' and 'transition_rank' (ints >= 1)."
        )
    if isinstance(dataset, Observations) and not est.grouped:
        can = ", ".join(n for n, e in ESTIMATORS.items() if e.grouped)
        raise ValueError(
            f"The estimator {method!r} needs the samples (a Dataset), not their grouping "
            f"(Observations); the estimators that fit from a grouping are: {can}."
        )
    if est.needs_behaviour_prob:
        dataset.require_behaviour_prob(f"The estimator {method!r}")
    if init is not None and est.warm_start:
        options = {**options, "init": init}
    if est.threads:
        options = {**options, "n_jobs": n_jobs}
    return est.fit(
        dataset,
        reward_rank=reward_rank,
        transition_rank=transition_rank,
        gamma=gamma,
        rng=rng,
        **options,
    )
