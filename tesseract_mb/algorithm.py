"""Algorithm 1 of the paper (model-based Tesseract), end to end, on any discrete environment.

For each episodic iteration: roll out the behaviour policy in the environment (``n_chains``
parallel episodes of ``episode_length`` steps, `collect_transitions`), add the transitions
to the dataset D, re-estimate R-hat and P-hat in CP form from all of D with a registered
estimator (`fit_model`, warm-started from the previous iteration's fit by default), run the
internal
Bellman iterations Q <- Pi_k T^pi Q under the estimated model (or evaluate pi exactly), and
improve pi greedily. The behaviour policy mixes the greedy policy with the uniform one so that
every agent's every action keeps probability at least ``delta``; every joint action then has
probability at least ``delta ** n``, which is Theorem 2's floor Delta on pi(u|s).

The environment, the model and the truth are kept apart (DESIGN.md, "Interfaces"). Without
a judge every iteration records what an experimenter can see: the samples so far, the
previous model's errors on the transitions it had not seen (this iteration's rollouts: the
held-out metrics of ``fit``), the value the fitted model predicts for the greedy policy and
the observed mean episode return. With ``judge=mmdp`` (the default when the environment is
an MMDP) it adds the Frobenius errors of the model, the true value of the greedy policy and,
where the optimum can be computed (exact greedy steps), the regret against it.

Episodes the environment ends (``done``, not a truncation) restart by themselves. Where
they end in states that are never left in the data, those states are made absorbing with
zero reward (V = 0), which is what termination means. Where an episode ends in a state that
is visited mid-episode too (the end is then a property of the transition, as in Blackjack),
the model gets one more state |S| that every terminal transition leads to
(`Dataset.with_end_state`), absorbing with zero reward; the judge compares the model on the
environment's states.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _parallel
from ._algorithm_setup import (  # re-exported: DEFAULT_RANK
    DEFAULT_RANK,
    MAX_EPISODES,
    MAX_TOTAL_STEPS,
    _check_run_sizes,
    _Run,
    _Setup,
    _setup,
)
from ._validation import (
    MAX_EXHAUSTIVE,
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
from .cp import CPTensor, constant_cp, evaluate
from .environment import collect_transitions
from .estimators import model_errors
from .estimators.heldout import heldout_metrics
from .estimators.model import MAX_JOBS, CPModel
from .estimators.registry import fit_model
from .estimators.tabular import TabularModel
from .exceptions import ConvergenceWarning, InsufficientDataWarning
from .mmdp import MMDP
from .planning import (
    MAX_BELLMAN_ITER,
    PlanningModel,
    bellman_iteration,
    evaluate_policy,
    greedy_actions,
    improve_policy,
    policy_iteration,
)
from .policies import deterministic_policy, mix_policies, uniform_policy
from .protocols import Environment, Model
from .sampling import REWARD_NOISES, Dataset
from .sparse import SparseTensor

__all__ = ["BEHAVIOURS", "DEFAULT_RANK", "EpisodeRecord", "TesseractResult", "run_tesseract"]


@dataclass(frozen=True)
class EpisodeRecord:
    """One episodic iteration of Algorithm 1.

    Attributes
    ----------
    episode : int
    samples : int
        Environment steps recorded so far (|D|).
    reward_error, transition_error : float
        Relative Frobenius errors of R-hat and P-hat over all states (`model_errors`
        against the judge; nan without one).
    value : float
        V^pi of the greedy policy after the step under the judge, averaged over the
        environment's start states (uniform for an MMDP); nan without a judge.
    regret : float
        The same average of V* - V^pi (nan if the optimum is not computable).
    greedy_reward : float
        Mean over states of the judge's R(s, u*(s)) at the greedy joint actions (for a
        tensor game, the reward the greedy joint action earns); nan without a judge.
    seconds : float
    heldout_reward_rmse, heldout_next_state_loglik, heldout_next_state_tv : float
        The previous iteration's model scored on this iteration's rollouts, which it did not
        see (`tesseract_mb.estimators.heldout.heldout_metrics`); nan in the first iteration.
    predicted_value : float
        V^pi of the greedy policy under the fitted model, averaged over the start states.
    episode_return : float
        Mean over this iteration's rollouts of the rewards summed up to the first terminal
        step (all ``episode_length`` steps if none).
    """

    episode: int
    samples: int
    reward_error: float
    transition_error: float
    value: float
    regret: float
    greedy_reward: float
    seconds: float
    heldout_reward_rmse: float = math.nan
    heldout_next_state_loglik: float = math.nan
    heldout_next_state_tv: float = math.nan
    predicted_value: float = math.nan
    episode_return: float = math.nan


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
        The last R-hat, P-hat (the chosen estimator's model), with the states where episodes
        ended made absorbing with zero reward, as planned on. If an episode ended in a state
        that is also visited mid-episode, it has one more state, |S|, standing for the end
        of an episode (every terminal transition leads there).
    dataset : Dataset
        Everything sampled.
    history : tuple of EpisodeRecord
    optimal_value : float array (|S|,) or None
        V* of the judge, when there is one and it is computable.
    fit_warnings : tuple of (int, str)
        (episode, message) of every `InsufficientDataWarning` and `ConvergenceWarning` of
        the refits (states fitted by a fallback, fits stopped at their iteration cap):
        reported here instead of shown, since every iteration refits.
    """

    policy: NDArray[np.float64]
    actions: NDArray[np.intp]
    q: tuple[CPTensor, ...]
    model: Model
    dataset: Dataset
    history: tuple[EpisodeRecord, ...]
    optimal_value: NDArray[np.float64] | None
    fit_warnings: tuple[tuple[int, str], ...] = ()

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


_RANK = (Int(1, MAX_RANK), Options(("auto",)), NONE)


@validate_params(
    env=Checked("an Environment, an MMDP, or a PettingZoo / Gymnasium environment"),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
    judge=Checked("an MMDP of the environment's sizes, or None"),
    n_episodes=Int(1, MAX_EPISODES),
    episode_length=Int(1, MAX_TOTAL_STEPS),
    n_chains=Int(1, MAX_TOTAL_STEPS),
    reset=Flag(),
    reward_rank=_RANK,
    transition_rank=_RANK,
    q_rank=(Int(1, MAX_RANK), NONE),
    internal_iterations=Int(1, MAX_BELLMAN_ITER),
    delta=(Real(0.0, 1.0, low_open=True), NONE),  # and at most 1 / |U|, checked below
    method=Checked("a registered estimator's name (tesseract_mb.ESTIMATORS)"),
    method_options=(Instance(Mapping, "the method's options as a mapping"), NONE),
    warm_start=Flag(),
    behaviour=Options(BEHAVIOURS),
    temperature=Real(0.0, low_open=True),
    reward_noise=Options(REWARD_NOISES),
    exact_max_entries=Int(1, MAX_EXHAUSTIVE),
    n_jobs=Int(1, MAX_JOBS),
    rng=SEED,
    callback=Checked("a callable taking each EpisodeRecord, or None"),
)
def run_tesseract(
    env: Environment | MMDP,
    *,
    gamma: float | None = None,
    judge: MMDP | None = None,
    n_episodes: int = 10,
    episode_length: int = 10,
    n_chains: int = 100,
    reset: bool = False,
    reward_rank: int | str | None = None,
    transition_rank: int | str | None = None,
    q_rank: int | None = None,
    internal_iterations: int = 20,
    delta: float | None = None,
    method: str = "als",
    method_options: Mapping[str, Any] | None = None,
    warm_start: bool = True,
    behaviour: str = "epsilon-greedy",
    temperature: float = 0.1,
    reward_noise: str = "bernoulli",
    exact_max_entries: int = 10**6,
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
    callback: Callable[[EpisodeRecord], None] | None = None,
) -> TesseractResult:
    """Algorithm 1: rollouts, CP estimation of R and P, internal Bellman iterations, greedy steps.

    Parameters
    ----------
    env : Environment or MMDP
        Where the rollouts happen: any `tesseract_mb.protocols.Environment`
        (`tesseract_mb.envs` wraps PettingZoo and Gymnasium ones), or an MMDP, which is
        then also the judge by default and gives the discount.
    gamma : float in [0, 1), optional
        The discount (default: the MMDP's; needed for any other environment).
    judge : MMDP, optional
        The true model, for reporting only: true errors, values and regret. Nothing on the
        estimation or planning path reads it.
    n_episodes : int >= 1, default 10
        Episodic iterations.
    episode_length : int >= 1, default 10
        L, steps per episode; each iteration rolls out ``n_chains`` episodes in parallel, so
        it adds ``n_chains * episode_length`` transitions to D.
    n_chains : int >= 1, default 100
    reset : bool, default False
        Restart every iteration's episodes (the paper's episodic rollouts); by default each
        episode continues from where the last iteration stopped (one long run per chain,
        which keeps the state distribution near stationarity). Episodes the environment
        ends restart by themselves either way.
    reward_rank, transition_rank : int >= 1 or "auto", optional
        Ranks of R-hat and P-hat (default: the judge's declared k1 and number of P(s)
        components; without a judge "auto" for method "als" when neither is given, else
        2). "auto" (both, method "als"): every iteration chooses each
        state's ranks on held-out entries (`estimate_model`'s one-standard-error rule, up to
        the ``max_rank`` option, default `AUTO_MAX_RANK`).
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
    method_options : mapping, optional
        The estimator's own options.
    warm_start : bool, default True
        Start every iteration's fit from the previous one as well as afresh (for the
        estimators that can, `fit_model`'s ``init``; the two compete on held-out entries,
        at the largest and at the smallest ridge). On the n = 5, |U| = 10, rank-8 tensor game
        (fit rank 8 or auto, seeds 0-4, 500 steps per iteration, docs/planning.md) a fit that
        was exact stays exact with it; from scratch, four of five rank-8 runs lost an exact
        fit at some later iteration (relative reward error back to 0.1-800).
    behaviour : {"epsilon-greedy", "softmax"}, default "epsilon-greedy"
        The behaviour policy of the next rollouts, before the ``delta`` floor is mixed in:
        the greedy policy (so epsilon = delta |U|), or the factorised softmax of
        `improve_policy` at ``temperature``.
    temperature : float > 0, default 0.1
        Of the softmax behaviour, in units of Q.
    reward_noise : {"bernoulli", "gaussian", "none"}, default "bernoulli"
        How an MMDP environment reports rewards (other environments report their own).
    exact_max_entries : int, default 10^6
        Joint spaces up to this size use the exact greedy step (and the judge's optimum is
        computed by exact policy iteration); larger ones use per-agent best responses.
    n_jobs : int >= 1, default 1
        Threads of every fit (`fit_model`'s ``n_jobs``; the same fits for every value).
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
    _check_run_sizes(n_episodes, episode_length, n_chains, callback)
    cfg = _setup(
        env, gamma, judge, reward_rank, transition_rank, delta, method, method_options, reward_noise
    )
    gen = as_generator(rng)
    opt_rng, *streams = gen.spawn(1 + 3 * n_episodes)
    run = _Run(
        episode_length,
        n_chains,
        reset,
        q_rank,
        internal_iterations,
        method,
        warm_start,
        behaviour,
        temperature,
        exact_max_entries,
        n_jobs,
        gen,
    )
    optimal = _optimal_values(cfg, exact_max_entries, opt_rng)
    loop = _Loop.start(cfg, n_chains, gen)
    history = []
    for ep in range(n_episodes):
        record = loop.episode(cfg, run, ep, streams[3 * ep : 3 * ep + 3], optimal)
        history.append(record)
        if callback is not None:
            callback(record)
    return loop.result(tuple(history), optimal)


def _optimal_values(
    cfg: _Setup, exact_max_entries: int, rng: np.random.Generator
) -> NDArray[np.float64] | None:
    """The judge's optimal values (exact policy iteration), where its joint space allows."""
    if cfg.judge is None or cfg.judge.n_joint_actions > exact_max_entries:
        return None
    return policy_iteration(
        cfg.judge, gamma=cfg.gamma, exact_max_entries=exact_max_entries, rng=rng
    ).evaluation.v


@dataclass
class _Loop:
    """What Algorithm 1 carries from one episode to the next."""

    greedy: NDArray[np.float64]  # the greedy policy (|S|, n, |U|)
    rollout: NDArray[np.float64]  # the behaviour policy of the next rollouts
    starts: NDArray[np.float64]  # start-state weights of the judged value
    acts: NDArray[np.intp]
    data: Dataset | None = None
    q: tuple[CPTensor, ...] | None = None
    model: Model | None = None
    end_state: bool = False  # once an episode ends in a visited state: fit with an end state
    fit_warnings: list[tuple[int, str]] = field(default_factory=list)  # (episode, message)

    @staticmethod
    def start(cfg: _Setup, n_chains: int, gen: np.random.Generator) -> _Loop:
        env = cfg.env
        shape = tuple(int(u) for u in env.action_shape)
        ns, n = int(env.n_states), len(shape)
        greedy = uniform_policy(ns, n, shape)  # no estimate yet: the first rollouts are uniform
        starts = _start_weights(env, env.reset(n=n_chains, rng=gen))
        return _Loop(greedy, greedy, starts, np.zeros((ns, n), dtype=np.intp))

    def episode(
        self,
        cfg: _Setup,
        run: _Run,
        ep: int,
        streams: Sequence[np.random.Generator],
        optimal: NDArray[np.float64] | None,
    ) -> EpisodeRecord:
        """One iteration of Algorithm 1: roll out, refit, plan, improve; its record."""
        start = time.perf_counter()
        roll_rng, fit_rng, plan_rng = streams
        env = cfg.env
        shape = tuple(int(u) for u in env.action_shape)
        ns = int(env.n_states)
        new = collect_transitions(env, self.rollout, run.episode_length, rng=roll_rng)
        if run.reset:
            env.reset(n=run.n_chains, rng=run.gen)
        seen = _unseen_scores(self.model, new)
        self.data = new if self.data is None else self.data.concatenate(new)
        self.model = self._refit(cfg, run, fit_rng, ep)
        policy = _rows(self.greedy, self.model.n_states, shape)
        self.q = _plan(
            self.model, cfg.gamma, policy, self.q, run.q_rank, run.internal_iterations, plan_rng
        )
        all_acts, _ = greedy_actions(self.q, exact_max_entries=run.exact_max_entries, rng=plan_rng)
        self.acts = all_acts[:ns]
        self.greedy = deterministic_policy(self.acts, shape)
        if run.behaviour == "softmax":
            soft = improve_policy(
                self.q, kind="softmax", temperature=run.temperature, actions=all_acts
            )
            base = soft[:ns]
        else:
            base = self.greedy
        self.rollout = _behaviour(base, cfg.delta, shape)
        greedy_all = deterministic_policy(all_acts, shape)
        return _record(
            cfg,
            self.model,
            greedy_all,
            self.acts,
            optimal,
            self.starts,
            seen,
            new,
            ep,
            self.data.n_samples,
            start,
        )

    def result(
        self, history: tuple[EpisodeRecord, ...], optimal: NDArray[np.float64] | None
    ) -> TesseractResult:
        """The `TesseractResult` after the last episode."""
        assert self.model is not None
        assert self.q is not None
        assert self.data is not None
        return TesseractResult(
            self.greedy,
            self.acts,
            self.q,
            self.model,
            self.data,
            history,
            optimal,
            tuple(self.fit_warnings),
        )

    def _refit(self, cfg: _Setup, run: _Run, rng: np.random.Generator, ep: int) -> Model:
        """R-hat and P-hat on every sample so far, warm-started from the last fit."""
        assert self.data is not None
        self.end_state = self.end_state or self.data.ends_in_visited_states
        fit_data = self.data.with_end_state() if self.end_state else self.data
        init = self.model if run.warm_start and self.model is not None else None
        if init is not None and init.n_states != fit_data.n_states:
            init = None  # the end state has just appeared
        # Fallback states and unconverged refits are this iteration's answer: reported in the
        # result (fit_warnings), not shown every iteration.
        with _parallel.collect(InsufficientDataWarning, ConvergenceWarning) as caught:
            fitted = fit_model(
                run.method,
                fit_data,
                reward_rank=cfg.k1,
                transition_rank=cfg.k2,
                init=init,
                n_jobs=run.n_jobs,
                rng=rng,
                **cfg.options,
            )
        self.fit_warnings.extend((ep, message) for message in caught)
        return _absorbing(fitted, fit_data.terminal_states(), cfg.gamma)


def _start_weights(env: Environment, first: NDArray[np.int64]) -> NDArray[np.float64]:
    """Where episodes start: the environment's distribution if it says, else the empirical
    one of its first reset."""
    known = getattr(env, "initial_distribution", None)
    if known is not None:
        w = np.asarray(known, dtype=float)
        return w / w.sum()
    counts = np.bincount(np.asarray(first, dtype=np.int64), minlength=int(env.n_states))
    return counts / counts.sum()


def _unseen_scores(model: Model | None, new: Dataset) -> tuple[float, float, float]:
    """The previous model on the new rollouts: reward RMSE, log-likelihood and TV."""
    if model is None:
        return math.nan, math.nan, math.nan
    if model.n_states == new.n_states + 1:  # a model with the end state
        new = new.with_end_state()
    m = heldout_metrics(model, new)
    return m.reward_rmse, m.next_state_loglik, m.next_state_tv


def _rows(
    policy: NDArray[np.float64], n_states: int, shape: tuple[int, ...]
) -> NDArray[np.float64]:
    """``policy`` with uniform rows appended up to ``n_states`` (the end state's)."""
    extra = n_states - policy.shape[0]
    if extra <= 0:
        return policy
    return np.concatenate([policy, uniform_policy(extra, len(shape), shape)])


def _absorbing(model: Model, terminal: NDArray[np.int64], gamma: float) -> Model:
    """The model with the states where episodes end made absorbing with zero reward.

    A CP or tabular model keeps its class (so it can be saved and planned on later);
    others become a `PlanningModel`.
    """
    if terminal.size == 0:
        return model
    shape, ns = tuple(model.action_shape), model.n_states
    if isinstance(model, TabularModel):
        rewards_t = list(model.reward_tables)
        transitions_t = list(model.transition_tables)
        counts = list(model.counts)
        for s in terminal:
            e = np.zeros(ns)
            e[int(s)] = 1.0
            none = np.zeros((0, len(shape)), dtype=np.int64)
            rewards_t[int(s)] = SparseTensor(shape, none, np.zeros(0), np.zeros(1))
            transitions_t[int(s)] = SparseTensor(shape, none, np.zeros((0, ns)), e, trailing=True)
            counts[int(s)] = np.zeros(0, dtype=np.int64)
        return dataclasses.replace(
            model,
            reward_tables=tuple(rewards_t),
            transition_tables=tuple(transitions_t),
            counts=tuple(counts),
            gamma=gamma,
        )
    rewards = list(model.rewards)
    transitions = list(model.transitions)
    for s in terminal:
        e = np.zeros((ns, 1))
        e[int(s)] = 1.0
        rewards[int(s)] = constant_cp(0.0, shape)
        transitions[int(s)] = constant_cp(1.0, shape, last=e)
    if isinstance(model, CPModel):
        return dataclasses.replace(
            model, rewards=tuple(rewards), transitions=tuple(transitions), gamma=gamma
        )
    return PlanningModel(tuple(rewards), tuple(transitions), gamma)


def _restricted(model: Model, n_states: int) -> Model:
    """The model on its first ``n_states`` states (the end state and its mass dropped)."""
    if model.n_states == n_states:
        return model
    rewards = tuple(model.rewards[:n_states])
    transitions = tuple(
        CPTensor((p.weights, [*p.factors[:-1], p.factors[-1][:n_states]]))
        for p in model.transitions[:n_states]
    )
    return PlanningModel(rewards, transitions, 0.0)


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


def _episode_return(new: Dataset) -> float:
    """Mean over the rollouts' episodes (a copy's steps between restarts within this
    iteration) of their summed rewards."""
    _, episode = np.unique(new.chain, return_inverse=True)
    return float(np.mean(np.bincount(episode.ravel(), weights=new.rewards)))


def _record(
    cfg: _Setup,
    model: Model,
    greedy_all: NDArray[np.float64],
    acts: NDArray[np.intp],
    optimal: NDArray[np.float64] | None,
    starts: NDArray[np.float64],
    seen: tuple[float, float, float],
    new: Dataset,
    episode: int,
    samples: int,
    start: float,
) -> EpisodeRecord:
    ns = starts.shape[0]
    predicted = float(evaluate_policy(model, greedy_all, gamma=cfg.gamma).v[:ns] @ starts)
    r_err = p_err = value = regret = greedy_r = math.nan
    judge = cfg.judge
    if judge is not None:
        errors = model_errors(judge, _restricted(model, ns))
        r_err, p_err = float(errors.reward_relative), float(errors.transition_relative)
        v = evaluate_policy(judge, greedy_all[:ns], gamma=cfg.gamma).v
        value = float(v @ starts)
        regret = float((optimal - v) @ starts) if optimal is not None else math.nan
        r_star = [float(evaluate(judge.reward(s), acts[s][None, :])[0]) for s in range(len(v))]
        greedy_r = float(np.mean(r_star))
    return EpisodeRecord(
        episode=episode,
        samples=samples,
        reward_error=r_err,
        transition_error=p_err,
        value=value,
        regret=regret,
        greedy_reward=greedy_r,
        seconds=time.perf_counter() - start,
        heldout_reward_rmse=seen[0],
        heldout_next_state_loglik=seen[1],
        heldout_next_state_tv=seen[2],
        predicted_value=predicted,
        episode_return=_episode_return(new),
    )
