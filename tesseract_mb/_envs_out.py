"""The exports of `tesseract_mb.envs`: an `MMDP` as a PettingZoo or Gymnasium environment.

`to_pettingzoo` (a ``ParallelEnv`` whose class is built on PettingZoo's at first use) and
`to_gymnasium` (an ``Env``), both stepped by `_one_step`; `tesseract_mb.envs` re-exports them.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._envs_batch import _import
from ._validation import check_choice, check_int
from .mmdp import MMDP


def _check_model(value: object, func: str) -> MMDP:
    """The 'model' parameter of an export, which must be an MMDP (any value is checked)."""
    if not isinstance(value, MMDP):
        raise TypeError(
            f"The 'model' parameter of {func} must be an MMDP (or a tensor game). "
            f"Got {type(value).__name__}."
        )
    return value


# ====================================================================== out: PettingZoo
def to_pettingzoo(
    model: MMDP,
    *,
    episode_length: int,
    reward_noise: str = "none",
    noise_scale: float = 0.1,
    render_mode: str | None = None,
) -> Any:
    """An MMDP (or tensor game) as a PettingZoo ``ParallelEnv``.

    Agents ``agent_0`` .. ``agent_{n-1}`` observe the state (``Discrete(|S|)``), choose from
    ``Discrete(|U_i|)``, and all receive the team reward (observed with ``reward_noise``);
    every episode starts in a uniformly drawn state and is truncated after
    ``episode_length`` steps (an MMDP never terminates). ``reset(seed=...)`` seeds it.
    The env also exposes ``state()`` and ``state_space``.

    Examples
    --------
    >>> from tesseract_mb import tensor_game
    >>> env = to_pettingzoo(tensor_game(3, 4, 2, rng=0), episode_length=1)
    >>> obs, infos = env.reset(seed=0)
    >>> env.possible_agents, int(obs["agent_0"])
    (['agent_0', 'agent_1', 'agent_2'], 0)
    """
    f = "to_pettingzoo"
    mmdp = _check_model(model, f)
    length = check_int(episode_length, "episode_length", low=1, func=f)
    check_choice(reward_noise, "reward_noise", ("bernoulli", "gaussian", "none"), func=f)
    if render_mode is not None:
        raise ValueError(f"The 'render_mode' parameter of {f} must be None (nothing renders).")

    class MMDPParallelEnv(_parallel_env_class()):  # type: ignore[misc]
        """A tesseract-mb MMDP as a PettingZoo ParallelEnv (`to_pettingzoo`); the class
        makes the same environment again when called with no arguments."""

        def __init__(self) -> None:
            super().__init__(mmdp, length, reward_noise, noise_scale)

    return MMDPParallelEnv()


@functools.cache
def _parallel_env_class() -> type:
    """`MMDPParallelEnv`: PettingZoo's ``ParallelEnv`` with `_ParallelMMDP`'s methods (built
    on first use, so PettingZoo is imported only when an MMDP is exported)."""
    parallel = _import("pettingzoo.utils.env").ParallelEnv

    class MMDPParallelEnvBase(_ParallelMMDP, parallel):  # type: ignore[misc, valid-type]
        """A tesseract-mb MMDP as a PettingZoo ParallelEnv (`to_pettingzoo`)."""

        metadata: dict[str, Any] = {
            "name": "tesseract_mb_mmdp_v0",
            "render_modes": [],
            "is_parallelizable": True,
        }

    return MMDPParallelEnvBase


class _ParallelMMDP:
    """The methods of `to_pettingzoo`'s environment (see `_parallel_env_class`)."""

    def __init__(self, mmdp: MMDP, length: int, reward_noise: str, noise_scale: float) -> None:
        spaces = _import("gymnasium.spaces")
        self.mmdp = mmdp
        self.episode_length = length
        self.render_mode = None
        self.possible_agents = [f"agent_{i}" for i in range(mmdp.n_agents)]
        self.agents: list[str] = []
        self.state_space = spaces.Discrete(mmdp.n_states)
        self._obs = {a: spaces.Discrete(mmdp.n_states) for a in self.possible_agents}
        self._act = {
            a: spaces.Discrete(u)
            for a, u in zip(self.possible_agents, mmdp.action_shape, strict=True)
        }
        self._noise = (reward_noise, noise_scale)
        self._rng = np.random.default_rng()
        self._state = 0
        self._t = 0

    def observation_space(self, agent: str) -> Any:
        return self._obs[agent]

    def action_space(self, agent: str) -> Any:
        return self._act[agent]

    def state(self) -> NDArray[np.int64]:
        return np.int64(self._state)  # type: ignore[return-value]

    def _observe(self) -> dict[str, Any]:
        return {a: np.int64(self._state) for a in self.agents}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._t = 0
        self._state = int(self._rng.integers(0, self.mmdp.n_states))
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions: Mapping[str, Any]) -> tuple[dict[str, Any], ...]:
        if not self.agents:
            raise ValueError("step() after the episode ended: call reset().")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step() needs an action for every agent; missing {missing}.")
        joint = [int(actions[a]) for a in self.possible_agents]
        reward, self._state = _one_step(self.mmdp, self._state, joint, self._rng, *self._noise)
        self._t += 1
        done = self._t >= self.episode_length
        agents = list(self.agents)
        obs = {a: np.int64(self._state) for a in agents}
        rew = {a: reward for a in agents}
        term = {a: False for a in agents}
        trunc = {a: done for a in agents}
        infos: dict[str, Any] = {a: {} for a in agents}
        if done:
            self.agents = []
        return obs, rew, term, trunc, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None


# ====================================================================== out: Gymnasium
def to_gymnasium(
    model: MMDP,
    *,
    episode_length: int,
    reward_noise: str = "none",
    noise_scale: float = 0.1,
) -> Any:
    """An MMDP as a Gymnasium ``Env``: ``Discrete(|S|)`` observations, a ``MultiDiscrete``
    joint action, the team reward, truncation after ``episode_length`` steps.

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp
    >>> env = to_gymnasium(generate_mmdp(2, 3, 4, rng=0), episode_length=5)
    >>> env.observation_space, env.action_space
    (Discrete(4), MultiDiscrete([3 3]))
    """
    f = "to_gymnasium"
    mmdp = _check_model(model, f)
    length = check_int(episode_length, "episode_length", low=1, func=f)
    check_choice(reward_noise, "reward_noise", ("bernoulli", "gaussian", "none"), func=f)
    gym = _import("gymnasium")

    class MMDPGymEnv(gym.Env):  # type: ignore[misc, name-defined]
        """A tesseract-mb MMDP as a Gymnasium Env (`to_gymnasium`)."""

        metadata: dict[str, Any] = {"render_modes": []}

        def __init__(self) -> None:
            self.mmdp = mmdp
            self.episode_length = length
            self.observation_space = gym.spaces.Discrete(mmdp.n_states)
            self.action_space = gym.spaces.MultiDiscrete(np.array(mmdp.action_shape))
            self._state = 0
            self._t = 0

        def reset(
            self, *, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[Any, dict[str, Any]]:
            super().reset(seed=seed)
            self._t = 0
            self._state = int(self.np_random.integers(0, self.mmdp.n_states))
            return np.int64(self._state), {}

        def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
            reward, self._state = _one_step(
                self.mmdp, self._state, action, self.np_random, reward_noise, noise_scale
            )
            self._t += 1
            return np.int64(self._state), reward, False, self._t >= length, {}

    return MMDPGymEnv()


def _one_step(
    mmdp: MMDP, state: int, joint: Any, rng: np.random.Generator, noise: str, scale: float
) -> tuple[float, int]:
    """One transition of one episode of an exported MMDP: (team reward, next state)."""
    rewards, nxt = mmdp.step(
        np.array([state]),
        np.asarray(joint, dtype=np.int64).reshape(1, -1),
        rng=rng,
        reward_noise=noise,
        noise_scale=scale,
    )
    return float(rewards[0]), int(nxt[0])
