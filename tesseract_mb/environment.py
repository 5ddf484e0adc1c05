"""Acting in environments: the MMDP as an `Environment`, and rollouts of a factorised policy.

`MMDPEnvironment` wraps an `MMDP` (its public batched `MMDP.step`) into the
`tesseract_mb.protocols.Environment` protocol: n parallel episodes that never terminate,
rewards observed with Bernoulli, Gaussian or no noise. `collect_transitions` rolls any
environment out under a factorised policy for a number of steps and returns the
transitions as a `Dataset` (with the behaviour probabilities, the episodes as chains and
which transitions were terminal), validating what the environment returns. For an
`MMDPEnvironment` it samples through `sample_transitions` itself, so Algorithm 1 on an MMDP
draws exactly the numbers it always did.

PettingZoo and Gymnasium environments enter and leave through `tesseract_mb.envs`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_generator, check_choice, check_float, check_int
from .mmdp import MMDP, draw_categorical
from .policies import check_policy, cumulative_policy
from .protocols import Environment
from .sampling import REWARD_NOISES, Dataset, _under_policy, sample_transitions

__all__ = ["MMDPEnvironment", "as_environment", "check_environment", "collect_transitions"]


class MMDPEnvironment:
    """An `MMDP` as a batched `Environment` (episodes never terminate).

    Parameters
    ----------
    mmdp : MMDP
    reward_noise : {"bernoulli", "gaussian", "none"}, default "bernoulli"
        How rewards are observed (`MMDP.observe_rewards`).
    noise_scale : float >= 0, default 0.1
        Standard deviation of the Gaussian noise.

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp
    >>> env = MMDPEnvironment(generate_mmdp(2, 3, 4, rng=0))
    >>> env.reset(n=3, rng=np.random.default_rng(0)).shape
    (3,)
    >>> r, s, done = env.step(np.zeros((3, 2), dtype=int))
    >>> r.shape, bool(done.any())
    ((3,), False)
    """

    def __init__(
        self, mmdp: MMDP, *, reward_noise: str = "bernoulli", noise_scale: float = 0.1
    ) -> None:
        f = "MMDPEnvironment"
        if not isinstance(mmdp, MMDP):
            raise TypeError(
                f"The 'mmdp' parameter of {f} must be an MMDP. Got {type(mmdp).__name__}."
            )
        self.mmdp = mmdp
        self.reward_noise = check_choice(reward_noise, "reward_noise", REWARD_NOISES, func=f)
        self.noise_scale = check_float(noise_scale, "noise_scale", low=0.0, func=f)
        self._states = np.zeros(0, dtype=np.int64)
        self._rng: np.random.Generator | None = None

    @property
    def n_states(self) -> int:
        return self.mmdp.n_states

    @property
    def n_agents(self) -> int:
        return self.mmdp.n_agents

    @property
    def action_shape(self) -> tuple[int, ...]:
        return self.mmdp.action_shape

    @property
    def states(self) -> NDArray[np.int64]:
        return self._states.copy()

    @property
    def initial_distribution(self) -> NDArray[np.float64]:
        """Episodes start uniformly over the states."""
        return np.full(self.n_states, 1.0 / self.n_states)

    def reset(self, *, n: int, rng: np.random.Generator) -> NDArray[np.int64]:
        n = check_int(n, "n", low=1, func="MMDPEnvironment.reset")
        self._rng = as_generator(rng)
        self._states = self._rng.integers(0, self.n_states, size=n)
        return self.states

    def set_states(self, states: ArrayLike) -> None:
        """Continue the episodes from ``states`` (a rollout's last next states)."""
        st = np.asarray(states, dtype=np.int64)
        if st.shape != self._states.shape:
            raise ValueError(f"Expected {self._states.shape[0]} states. Got shape {st.shape}.")
        self._states = st

    def step(
        self, actions: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
        if self._rng is None:
            raise ValueError("MMDPEnvironment.step needs a reset first.")
        rewards, nxt = self.mmdp.step(
            self._states,
            actions,
            rng=self._rng,
            reward_noise=self.reward_noise,
            noise_scale=self.noise_scale,
        )
        self._states = nxt
        return rewards, nxt.copy(), np.zeros(nxt.shape[0], dtype=bool)

    def rollout(
        self, policy: NDArray[np.float64], n_steps: int, rng: np.random.Generator
    ) -> Dataset:
        """``n_steps`` of every episode under ``policy``, drawn by `sample_transitions`
        (the sampler's streams: actions and next states step by step, then the reward noise),
        continuing from the current states."""
        n = self._states.shape[0]
        data = sample_transitions(
            self.mmdp,
            policy,
            n * n_steps,
            n_chains=n,
            burn_in=0,
            reward_noise=self.reward_noise,
            noise_scale=self.noise_scale,
            initial_states=self._states,
            rng=rng,
        )
        self._states = data.next_states[-n:].copy()
        return data


def as_environment(env: Any, *, reward_noise: str = "bernoulli") -> Environment:
    """``env`` itself if it is an `Environment`, an `MMDPEnvironment` if it is an MMDP."""
    if isinstance(env, MMDP):
        return MMDPEnvironment(env, reward_noise=reward_noise)
    check_environment(env)
    return env


def check_environment(env: Any) -> None:
    """Raise a clear TypeError / ValueError if ``env`` does not follow the protocol."""
    if not isinstance(env, Environment):
        missing = [
            name
            for name in ("n_states", "n_agents", "action_shape", "states", "reset", "step")
            if not hasattr(env, name)
        ]
        raise TypeError(
            "The 'env' parameter must be an Environment (n_states, n_agents, action_shape, "
            f"states, reset(*, n, rng), step(actions)) or an MMDP. {type(env).__name__} lacks "
            f"{missing}. PettingZoo and Gymnasium environments are wrapped by "
            "tesseract_mb.envs.from_pettingzoo / from_gymnasium."
        )
    shape = tuple(int(u) for u in env.action_shape)
    if int(env.n_states) < 1 or len(shape) != int(env.n_agents) or min(shape) < 1:
        raise ValueError(
            f"The environment declares {env.n_states} states, {env.n_agents} agents and "
            f"action counts {shape}; it needs >= 1 state and one count >= 1 per agent."
        )


def _checked_step(
    env: Environment, actions: NDArray[np.int64], n: int
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """``env.step`` with its outputs validated (shapes, finite rewards, states in range)."""
    name = type(env).__name__
    out = env.step(actions)
    if not isinstance(out, tuple) or len(out) != 3:
        raise ValueError(f"{name}.step must return (rewards, next_states, done).")
    rewards = np.asarray(out[0], dtype=float)
    nxt = np.asarray(out[1])
    done = np.asarray(out[2])
    if rewards.shape != (n,) or nxt.shape != (n,) or done.shape != (n,):
        raise ValueError(
            f"{name}.step must return arrays of shape ({n},); got rewards {rewards.shape}, "
            f"next states {nxt.shape}, done {done.shape}."
        )
    if not np.all(np.isfinite(rewards)):
        j = int(np.flatnonzero(~np.isfinite(rewards))[0])
        raise ValueError(f"{name}.step returned a reward of {rewards[j]} in episode {j}.")
    if nxt.dtype.kind not in "iu" or nxt.min() < 0 or nxt.max() >= env.n_states:
        raise ValueError(
            f"{name}.step returned next states outside 0..{env.n_states - 1} (dtype "
            f"{nxt.dtype}): {nxt[:5]}..."
        )
    return rewards, nxt.astype(np.int64), done.astype(bool)


def collect_transitions(
    env: Environment,
    policy: ArrayLike,
    n_steps: int,
    *,
    rng: int | np.random.Generator | None = None,
) -> Dataset:
    """Roll every episode of ``env`` forward ``n_steps`` under a factorised policy.

    The environment must have been reset; episodes continue from its current states (and
    restart by themselves where the environment ends them). Transitions are recorded
    step-major (step t of every copy, then t + 1), each with its behaviour probability,
    its episode as ``chain`` (a copy's episode gets a new number when it restarts) and
    whether it was terminal (``done`` and not a truncation).

    Parameters
    ----------
    env : Environment
    policy : array (|S|, n, |U|)
        Factorised policy (padded for agents with fewer actions).
    n_steps : int >= 1
    rng : int, Generator or None
        Draws the actions (the environment has its own stream from its reset).

    Returns
    -------
    Dataset
    """
    f = "collect_transitions"
    check_environment(env)
    shape = tuple(int(u) for u in env.action_shape)
    pi = check_policy(policy, n_states=int(env.n_states), action_counts=shape)
    n_steps = check_int(n_steps, "n_steps", low=1, func=f)
    gen = as_generator(rng)
    fast = getattr(env, "rollout", None)
    if isinstance(env, MMDPEnvironment) and fast is not None:
        return env.rollout(pi, n_steps, gen)
    state = np.asarray(env.states, dtype=np.int64)
    n, n_agents, nu = state.shape[0], len(shape), max(shape)
    if n == 0:
        raise ValueError(f"{f} needs a reset environment (it holds no episodes).")
    cum_pi = cumulative_policy(pi, shape)
    size = n * n_steps
    states = np.empty(size, dtype=np.int64)
    actions = np.empty((size, n_agents), dtype=np.int64)
    rewards = np.empty(size)
    nexts = np.empty(size, dtype=np.int64)
    terminal = np.empty(size, dtype=bool)
    chain = np.empty(size, dtype=np.int64)
    episode = np.arange(n)  # every copy's current episode; a restart opens a new one
    for t in range(n_steps):
        rows = slice(t * n, (t + 1) * n)
        acts = draw_categorical(cum_pi[state], gen.random((n, n_agents)))
        r, nxt, done = _checked_step(env, acts, n)
        truncated = np.asarray(getattr(env, "truncated", np.zeros(n, dtype=bool)), dtype=bool)
        states[rows], actions[rows], rewards[rows], nexts[rows] = state, acts, r, nxt
        terminal[rows] = done & ~truncated
        chain[rows] = episode
        ended = np.flatnonzero(done)
        episode[ended] = episode.max() + 1 + np.arange(ended.size)
        state = np.asarray(env.states, dtype=np.int64)
    return _under_policy(
        pi,
        states,
        actions,
        rewards,
        nexts,
        chain=chain,
        n_states=int(env.n_states),
        n_actions=nu,
        reward_noise="unknown",
        action_counts=shape,
        terminal=terminal,
    )
