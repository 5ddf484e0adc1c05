"""Algorithm 1 of the paper (model-based Tesseract), end to end.

For each episodic iteration: roll out the behaviour policy (``n_chains`` parallel episodes of
``episode_length`` steps), add the transitions to the dataset D, re-estimate R-hat and P-hat
in CP form from all of D (`estimate_model`), run the internal
Bellman iterations Q <- Pi_k T^pi Q under the estimated model (or evaluate pi exactly), and
improve pi greedily. The behaviour policy mixes the greedy policy with the uniform one so that
every agent's every action keeps probability at least ``delta``; every joint action then has
probability at least ``delta ** n``, which is Theorem 2's floor Delta on pi(u|s).

The true MMDP is the environment and the judge: every iteration records the samples so far,
the Frobenius errors of the model, the value of the greedy policy under the true model and,
where the optimum can be computed (exact greedy steps), the regret against it.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._validation import as_generator, check_choice, check_float, check_int
from .cp import CPTensor, evaluate
from .estimators import InsufficientDataWarning, model_errors
from .estimators.als import ConvergenceWarning
from .estimators.registry import estimator_names, fit_model
from .mmdp import MMDP
from .planning import (
    bellman_iteration,
    evaluate_policy,
    greedy_actions,
    improve_policy,
    policy_iteration,
)
from .policies import deterministic_policy, mix_policies, uniform_policy
from .protocols import Model
from .sampling import REWARD_NOISES, Dataset, sample_transitions

__all__ = ["BEHAVIOURS", "EpisodeRecord", "TesseractResult", "run_tesseract"]


@dataclass(frozen=True)
class EpisodeRecord:
    """One episodic iteration of Algorithm 1.

    Attributes
    ----------
    episode : int
    samples : int
        Environment steps recorded so far (|D|).
    reward_error, transition_error : float
        Relative Frobenius errors of R-hat and P-hat over all states (model_errors).
    value : float
        Mean over states of V^pi under the TRUE model, pi the greedy policy after the step.
    regret : float
        Mean over states of V* - V^pi (nan if the optimum is not computable).
    greedy_reward : float
        Mean over states of the true R(s, u*(s)) at the greedy joint actions (for a tensor
        game, the reward the greedy joint action earns).
    seconds : float
    """

    episode: int
    samples: int
    reward_error: float
    transition_error: float
    value: float
    regret: float
    greedy_reward: float
    seconds: float


@dataclass(frozen=True, eq=False)
class TesseractResult:
    """Result of `run_tesseract`.

    Attributes
    ----------
    policy : float array (|S|, n, |U|)
        The final greedy (deterministic, factorised) policy.
    actions : int array (|S|, n)
        Its joint action per state.
    q : tuple of CPTensor
        The final Q estimate under the estimated model.
    model : Model
        The last R-hat, P-hat (the chosen estimator's model).
    dataset : Dataset
        Everything sampled.
    history : tuple of EpisodeRecord
    optimal_value : float array (|S|,) or None
        V* of the true model, when computable.
    """

    policy: NDArray[np.float64]
    actions: NDArray[np.intp]
    q: tuple[CPTensor, ...]
    model: Model
    dataset: Dataset
    history: tuple[EpisodeRecord, ...]
    optimal_value: NDArray[np.float64] | None

    def history_columns(self) -> dict[str, list[float]]:
        """The history as columns (JSON- and CSV-ready)."""
        names = EpisodeRecord.__dataclass_fields__
        return {k: [getattr(r, k) for r in self.history] for k in names}


BEHAVIOURS: tuple[str, ...] = ("epsilon-greedy", "softmax")


def _behaviour(
    base: NDArray[np.float64], delta: float, shape: tuple[int, ...]
) -> NDArray[np.float64]:
    """(1 - delta |U|) base + delta |U| uniform: every action has probability >= delta.

    |U| is the largest action count; an agent with fewer actions gets more than delta.
    """
    ns, n, nu = base.shape
    return mix_policies(base, uniform_policy(ns, n, shape), min(1.0, delta * nu))


def run_tesseract(
    mmdp: MMDP,
    *,
    n_episodes: int = 10,
    episode_length: int = 10,
    n_chains: int = 100,
    reset: bool = False,
    reward_rank: int | None = None,
    transition_rank: int | None = None,
    q_rank: int | None = None,
    internal_iterations: int = 20,
    delta: float | None = None,
    method: str = "als",
    behaviour: str = "epsilon-greedy",
    temperature: float = 0.1,
    reward_noise: str = "bernoulli",
    exact_max_entries: int = 10**6,
    rng: int | np.random.Generator | None = None,
    callback: Callable[[EpisodeRecord], None] | None = None,
) -> TesseractResult:
    """Algorithm 1: rollouts, CP estimation of R and P, internal Bellman iterations, greedy steps.

    Parameters
    ----------
    mmdp : MMDP
        The environment (and the true model used only to report errors and values).
    n_episodes : int >= 1, default 10
        Episodic iterations.
    episode_length : int >= 1, default 10
        L, steps per episode; each iteration rolls out ``n_chains`` episodes in parallel, so
        it adds ``n_chains * episode_length`` transitions to D.
    n_chains : int >= 1, default 100
    reset : bool, default False
        Start every iteration's episodes from uniformly drawn states (the paper's episodic
        rollouts); by default each chain continues from where its last episode stopped (one
        long run per chain, which keeps the state distribution near stationarity).
    reward_rank, transition_rank : int >= 1, optional
        Ranks of R-hat and P-hat (default: the MMDP's declared k1 and its number of P(s)
        components).
    q_rank : int >= 1, optional
        k of Pi_k in the internal iterations Q <- Pi_k T^pi Q; default None evaluates pi
        exactly under the estimated model (rank k1 + rank(P-hat(s)), Theorem 1).
    internal_iterations : int >= 1, default 20
        Bellman iterations per episodic iteration when ``q_rank`` is given (warm-started).
    delta : float in (0, 1/|U|], default 1/(2|U|)
        Per-agent probability floor of every action in the behaviour policy (the joint
        floor of Theorem 2 is ``delta ** n``).
    method : str, default "als"
        Estimator of R-hat and P-hat: a name of the estimator registry
        (`tesseract_mb.estimators.registry`; "als", "als-mom", "rtpm", "tabular", ...).
    behaviour : {"epsilon-greedy", "softmax"}, default "epsilon-greedy"
        The behaviour policy of the next rollouts, before the ``delta`` floor is mixed in:
        the greedy policy (so epsilon = delta |U|), or the factorised softmax of
        `improve_policy` at ``temperature``.
    temperature : float > 0, default 0.1
        Of the softmax behaviour, in units of Q.
    reward_noise : {"bernoulli", "gaussian", "none"}, default "bernoulli"
        How the environment reports rewards.
    exact_max_entries : int, default 10^6
        Joint spaces up to this size use the exact greedy step (and the optimum is computed
        by exact policy iteration); larger ones use per-agent best responses.
    rng : int, Generator or None
    callback : callable, optional
        Called with every EpisodeRecord (e.g. a progress bar).

    Returns
    -------
    TesseractResult

    Examples
    --------
    >>> from tesseract_mb import tensor_game
    >>> game = tensor_game(3, 5, 2, rng=0)
    >>> res = run_tesseract(game, n_episodes=3, episode_length=1, n_chains=100,
    ...                     reward_noise="none", rng=1)
    >>> len(res.history), res.history[-1].samples
    (3, 300)
    """
    f = "run_tesseract"
    if not isinstance(mmdp, MMDP):
        raise TypeError(f"The 'mmdp' parameter of {f} must be an MMDP. Got {type(mmdp).__name__}.")
    n_episodes = check_int(n_episodes, "n_episodes", low=1, func=f)
    episode_length = check_int(episode_length, "episode_length", low=1, func=f)
    n_chains = check_int(n_chains, "n_chains", low=1, func=f)
    k1 = check_int(
        mmdp.reward_rank if reward_rank is None else reward_rank, "reward_rank", low=1, func=f
    )
    k2 = check_int(
        int(mmdp.transition_weights.shape[1]) if transition_rank is None else transition_rank,
        "transition_rank",
        low=1,
        func=f,
    )
    if q_rank is not None:
        q_rank = check_int(q_rank, "q_rank", low=1, func=f)
    internal_iterations = check_int(internal_iterations, "internal_iterations", low=1, func=f)
    nu, ns, n = mmdp.n_actions, mmdp.n_states, mmdp.n_agents
    delta = 0.5 / nu if delta is None else delta
    delta = check_float(delta, "delta", low=0.0, high=1.0 / nu, low_open=True, func=f)
    check_choice(method, "method", estimator_names(), func=f)
    check_choice(behaviour, "behaviour", BEHAVIOURS, func=f)
    temperature = check_float(temperature, "temperature", low=0.0, low_open=True, func=f)
    check_choice(reward_noise, "reward_noise", REWARD_NOISES, func=f)
    exact_max_entries = check_int(exact_max_entries, "exact_max_entries", low=1, func=f)
    gen = as_generator(rng)
    opt_rng, *streams = gen.spawn(1 + 3 * n_episodes)

    optimal: NDArray[np.float64] | None = None
    if mmdp.n_joint_actions <= exact_max_entries:
        optimal = policy_iteration(
            mmdp, exact_max_entries=exact_max_entries, rng=opt_rng
        ).evaluation.v

    shape = mmdp.action_shape
    greedy = uniform_policy(ns, n, shape)  # no estimate yet: the first rollouts are uniform
    rollout = greedy
    states = gen.integers(0, ns, size=n_chains)
    data: Dataset | None = None
    q: tuple[CPTensor, ...] | None = None
    model: Model | None = None
    acts = np.zeros((ns, n), dtype=np.intp)
    history = []
    for ep in range(n_episodes):
        start = time.perf_counter()
        roll_rng, fit_rng, plan_rng = streams[3 * ep : 3 * ep + 3]
        new = sample_transitions(
            mmdp,
            rollout,
            n_chains * episode_length,
            n_chains=n_chains,
            burn_in=0,
            reward_noise=reward_noise,
            initial_states=states,
            rng=roll_rng,
        )
        # By default episodes continue where the last ones stopped (a long run per chain).
        states = gen.integers(0, ns, size=n_chains) if reset else new.next_states[-n_chains:]
        data = new if data is None else data.concatenate(new)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InsufficientDataWarning)
            warnings.simplefilter("ignore", ConvergenceWarning)
            model = fit_model(
                method, data, reward_rank=k1, transition_rank=k2, rng=fit_rng
            )
        q = _plan(model, mmdp.gamma, greedy, q, q_rank, internal_iterations, plan_rng)
        acts, _ = greedy_actions(q, exact_max_entries=exact_max_entries, rng=plan_rng)
        greedy = deterministic_policy(acts, shape)
        if behaviour == "softmax":
            base = improve_policy(q, kind="softmax", temperature=temperature, actions=acts)
        else:
            base = greedy
        rollout = _behaviour(base, delta, shape)
        record = _record(mmdp, model, greedy, acts, optimal, ep, data.n_samples, start)
        history.append(record)
        if callback is not None:
            callback(record)
    assert model is not None
    assert q is not None
    assert data is not None
    return TesseractResult(greedy, acts, q, model, data, tuple(history), optimal)


def _plan(
    model: Model,
    gamma: float,
    policy: NDArray[np.float64],
    q: tuple[CPTensor, ...] | None,
    q_rank: int | None,
    iterations: int,
    rng: np.random.Generator,
) -> tuple[CPTensor, ...]:
    """Q of ``policy`` under the estimated model: exact, or ``iterations`` of Pi_k T^pi."""
    if q_rank is None:
        return evaluate_policy(model, policy, gamma=gamma).q
    warm = q if q is not None and all(x.weights.shape[0] == q_rank for x in q) else None
    return bellman_iteration(
        model, policy, q_rank, gamma=gamma, n_iter=iterations, q0=warm, track_errors=False, rng=rng
    ).q


def _record(
    mmdp: MMDP,
    model: Model,
    greedy: NDArray[np.float64],
    acts: NDArray[np.intp],
    optimal: NDArray[np.float64] | None,
    episode: int,
    samples: int,
    start: float,
) -> EpisodeRecord:
    errors = model_errors(mmdp, model)
    v = evaluate_policy(mmdp, greedy).v
    r_star = np.array([float(evaluate(mmdp.reward(s), acts[s][None, :])[0]) for s in range(len(v))])
    return EpisodeRecord(
        episode=episode,
        samples=samples,
        reward_error=float(errors.reward_relative),
        transition_error=float(errors.transition_relative),
        value=float(v.mean()),
        regret=float((optimal - v).mean()) if optimal is not None else math.nan,
        greedy_reward=float(r_star.mean()),
        seconds=time.perf_counter() - start,
    )
