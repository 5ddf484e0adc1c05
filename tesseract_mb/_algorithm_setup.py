"""The validated settings of one `run_tesseract` call: environment, judge, discount, ranks
and the floor delta (`_setup`), the limits on a run's size, and what every episode reads
(`_Run`).

Used by `tesseract_mb.algorithm` (Algorithm 1's loop).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validation import check_choice, check_float, check_int
from .environment import as_environment
from .estimators.registry import chooses_ranks, estimator_names
from .mmdp import MMDP
from .protocols import Environment

__all__ = [
    "DEFAULT_RANK",
    "MAX_EPISODES",
    "MAX_SEQUENTIAL_STEPS",
    "MAX_TOTAL_STEPS",
    "_Run",
    "_Setup",
    "_check_run_sizes",
    "_setup",
]


#: Ranks of R-hat and P-hat when neither they nor a judge (whose declared ranks serve) are given.
DEFAULT_RANK = 2


@dataclass(frozen=True)
class _Setup:
    """The validated settings of one run."""

    env: Environment
    judge: MMDP | None
    gamma: float
    k1: int | str
    k2: int | str
    delta: float
    options: dict[str, Any]


def _setup(
    env: Any,
    gamma: float | None,
    judge: MMDP | None,
    reward_rank: int | str | None,
    transition_rank: int | str | None,
    delta: float | None,
    method: str,
    method_options: Mapping[str, Any] | None,
    reward_noise: str,
) -> _Setup:
    f = "run_tesseract"
    if isinstance(env, MMDP):
        judge = env if judge is None else judge
        gamma = env.gamma if gamma is None else gamma
    environment = as_environment(env, reward_noise=reward_noise)
    if judge is not None:
        if not isinstance(judge, MMDP):
            raise TypeError(
                f"The 'judge' parameter of {f} must be an MMDP. Got {type(judge).__name__}."
            )
        if (judge.n_states, judge.action_shape) != (
            environment.n_states,
            tuple(environment.action_shape),
        ):
            raise ValueError(
                f"The 'judge' of {f} has {judge.n_states} states and joint actions "
                f"{judge.action_shape}; the environment has {environment.n_states} and "
                f"{tuple(environment.action_shape)}."
            )
    if gamma is None:
        raise ValueError(
            f"The 'gamma' parameter of {f} is needed: the environment has no discount."
        )
    gamma = check_float(gamma, "gamma", low=0.0, high=1.0, high_open=True, func=f)
    k1, k2 = _ranks(judge, reward_rank, transition_rank, method, method_options)
    nu = max(environment.action_shape)
    delta = 0.5 / nu if delta is None else delta
    delta = check_float(delta, "delta", low=0.0, high=1.0 / nu, low_open=True, func=f)
    check_choice(method, "method", estimator_names(), func=f)
    return _Setup(environment, judge, gamma, k1, k2, delta, dict(method_options or {}))


def _ranks(
    judge: MMDP | None,
    reward_rank: int | str | None,
    transition_rank: int | str | None,
    method: str,
    method_options: Mapping[str, Any] | None,
) -> tuple[int | str, int | str]:
    """The fitted ranks: given, else the judge's declared ones, else "auto" where the method
    chooses them from data, else `DEFAULT_RANK`."""
    f = "run_tesseract"
    k1: int | str | None = reward_rank
    k2: int | str | None = transition_rank
    if judge is not None:
        k1_default: int | str = judge.reward_rank
        k2_default: int | str = int(judge.transition_weights.shape[1])
    elif k1 is None and k2 is None and chooses_ranks(method, method_options):
        k1_default = k2_default = "auto"  # nothing declares the ranks: chosen from data
    else:
        k1_default = k2_default = DEFAULT_RANK
    k1 = k1_default if k1 is None else k1
    k2 = k2_default if k2 is None else k2
    if "auto" not in (k1, k2):
        return check_int(k1, "reward_rank", low=1, func=f), check_int(
            k2, "transition_rank", low=1, func=f
        )
    if (k1, k2) != ("auto", "auto") or method != "als":
        raise ValueError(
            f"{f}: ranks 'auto' (chosen from data every iteration) are given together, "
            f"reward_rank='auto' and transition_rank='auto', with method='als'; got "
            f"{k1!r} and {k2!r} with method={method!r}."
        )
    return "auto", "auto"


#: Most environment steps a run may take (n_episodes x episode_length x n_chains): every
#: step is kept in the dataset, about 8 (n + 4) bytes each.
MAX_TOTAL_STEPS = 10**8
#: Largest number of sequential steps (n_episodes * episode_length): a step of even the
#: smallest game costs about 0.1 ms (an environment's own step usually more), so 2 x 10^5
#: take tens of seconds.
MAX_SEQUENTIAL_STEPS = 2 * 10**5


#: Largest ``n_episodes``: every episode refits the model on all the data so far and plans,
#: so the cost grows with the square of the episodes (1600 one-step episodes of the smallest
#: game take about 12 s); far beyond the paper's 20 iterations.
MAX_EPISODES = 10**4


def _check_run_sizes(n_episodes: int, episode_length: int, n_chains: int, callback: Any) -> None:
    """The limits of `run_tesseract` that relate its sizes (each is bounded on its own)."""
    f = "run_tesseract"
    steps = n_episodes * episode_length * n_chains
    if steps > MAX_TOTAL_STEPS:
        raise ValueError(
            f"{f}: n_episodes={n_episodes} x episode_length={episode_length} x "
            f"n_chains={n_chains} make {steps:.3g} environment steps, all kept in the dataset "
            f"(about {steps * 8 * 9 / 2**30:.3g} GiB for 5 agents); at most "
            f"{MAX_TOTAL_STEPS:.0e}."
        )
    if n_episodes * episode_length > MAX_SEQUENTIAL_STEPS:
        raise ValueError(
            f"{f}: n_episodes={n_episodes} x episode_length={episode_length} make "
            f"{n_episodes * episode_length:.3g} steps one after the other (the chains run side "
            f"by side); at most {MAX_SEQUENTIAL_STEPS:.0e} (more chains and shorter episodes "
            "collect as much data faster)."
        )
    if callback is not None and not callable(callback):
        raise TypeError(f"The 'callback' parameter of {f} must be callable or None.")


@dataclass(frozen=True)
class _Run:
    """The settings of one `run_tesseract` call that every episode reads."""

    episode_length: int
    n_chains: int
    reset: bool
    q_rank: int | None
    internal_iterations: int
    method: str
    warm_start: bool
    behaviour: str
    temperature: float
    exact_max_entries: int
    n_jobs: int
    gen: np.random.Generator
