"""PettingZoo and Gymnasium, in and out: the MARL ecosystems' environments for Algorithm 1.

Out (our models as their environments, checked by their own API tests):

- `to_pettingzoo`: an `MMDP` or tensor game as a PettingZoo ``ParallelEnv``: the state as
  every agent's `Discrete` observation, one `Discrete` action space per agent, the shared team
  reward to every agent, truncation at ``episode_length``, seeded through ``reset(seed=...)``.
- `to_gymnasium`: an `MMDP` as a Gymnasium ``Env`` with a `Discrete` observation and a
  `MultiDiscrete` joint action.

In (their environments as our batched `tesseract_mb.protocols.Environment`, n copies
stepped side by side, every finished episode restarted by itself):

- `from_pettingzoo`: a ``ParallelEnv`` (or an AEC env, converted) with `Discrete` action
  spaces; the state is ``state_fn(observations)``, the env's own `Discrete` ``state()``, or
  the joint index of the agents' `Discrete` observations; the team reward is the sum or the
  mean of the agents' rewards, or the reward they all share.
- `from_gymnasium`: a Gymnasium env with a `Discrete` observation (or ``state_fn``) and a
  `Discrete` (one agent) or `MultiDiscrete` (one agent per entry) action space.
- `gymnasium_mmdp`: the dense model of a toy-text env (FrozenLake, Taxi, CliffWalking: the
  ``P[s][a] = [(prob, s', reward, done), ...]`` table) as an exact CP `MMDP`, a judge for
  Algorithm 1 runs on the env itself.

pettingzoo and gymnasium are imported only here, and only when these functions are called.
External environments are Python objects stepped one copy at a time: that loop over copies is
the one cost here that grows with the batch, and it is theirs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._envs_batch import (  # the shared machinery (envs._Batch, envs._import)
    _Batch,
    _call_state_fn,
    _discrete,
    _factory,
    _import,
    _state_count,
)
from ._envs_out import to_gymnasium, to_pettingzoo  # re-exported: the exports (out)
from ._validation import as_generator, check_choice, check_int
from .mmdp import MMDP
from .sampling import MAX_STATES

__all__ = [
    "REWARD_AGGREGATIONS",
    "GymnasiumEnvironment",
    "environment_kind",
    "PettingZooEnvironment",
    "from_gymnasium",
    "from_pettingzoo",
    "gymnasium_mmdp",
    "to_gymnasium",
    "to_pettingzoo",
]

REWARD_AGGREGATIONS: tuple[str, ...] = ("sum", "mean", "shared")


# ====================================================================== in: PettingZoo
class PettingZooEnvironment(_Batch):
    """A PettingZoo ``ParallelEnv`` as a batched `Environment` (see `from_pettingzoo`)."""

    def __init__(
        self,
        make: Callable[[], Any],
        first: Any,
        state_fn: Callable[[Mapping[str, Any], Any], int] | None,
        n_states: int | None,
        reward: str,
    ) -> None:
        f = "from_pettingzoo"
        agents = list(first.possible_agents)
        if not agents:
            raise ValueError(f"The environment given to {f} has no possible_agents.")
        acts = [_discrete(first.action_space(a), f"action spaces (agent {a!r})", f) for a in agents]
        self.agent_ids = agents
        self.starts = np.array([start for _, start in acts], dtype=np.int64)
        self.reward = check_choice(reward, "reward", REWARD_AGGREGATIONS, func=f)
        self.state_fn = state_fn
        self._obs_shape: tuple[int, ...] | None = None
        self._state_start = 0
        if state_fn is not None:
            ns = _state_count(n_states, f)
        elif _has_discrete_state(first):
            ns, self._state_start = _discrete(first.state_space, "state spaces", f)
        else:
            obs = [
                _discrete(first.observation_space(a), f"observations (agent {a!r})", f)
                for a in agents
            ]
            self._obs_shape = tuple(n for n, _ in obs)
            self._obs_starts = np.array([start for _, start in obs], dtype=np.int64)
            ns = int(np.prod(self._obs_shape, dtype=np.int64))
            if ns > MAX_STATES:
                raise ValueError(
                    f"{f}: the joint observation space of {len(agents)} agents has {ns} states "
                    f"(> {MAX_STATES}); give a state_fn that numbers the states."
                )
        super().__init__(make, first, ns, tuple(n for n, _ in acts), type(first).__name__)

    def _state_of(self, env: Any, obs: Mapping[str, Any], i: int) -> int:
        if self.state_fn is not None:
            return self._check_state(_call_state_fn(self.state_fn, obs, env), i)
        if self._obs_shape is None:
            return self._check_state(np.asarray(env.state()).item() - self._state_start, i)
        missing = [a for a in self.agent_ids if a not in obs]
        if missing:
            raise ValueError(f"{self.name}: no observation for agents {missing} (episode {i}).")
        idx = [
            int(np.asarray(obs[a]).item()) - s
            for a, s in zip(self.agent_ids, self._obs_starts, strict=True)
        ]
        return int(np.ravel_multi_index(idx, self._obs_shape))

    def _restart(self, env: Any, i: int) -> int:
        obs, _ = env.reset(seed=self._seed())
        return self._state_of(env, obs, i)

    def reset(self, *, n: int, rng: np.random.Generator) -> NDArray[np.int64]:
        n = check_int(n, "n", low=1, func="PettingZooEnvironment.reset")
        self._rng = as_generator(rng)
        self._states = np.array(
            [self._restart(env, i) for i, env in enumerate(self._copies(n))], dtype=np.int64
        )
        self.truncated = np.zeros(n, dtype=bool)
        return self.states

    def step(
        self, actions: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
        acts, rewards, nxt, done, trunc = self._begin_step(actions)
        n = acts.shape[0]
        for i, env in enumerate(self._pool[:n]):
            live = list(env.agents)
            step = {
                a: int(acts[i, j] + self.starts[j])
                for j, a in enumerate(self.agent_ids)
                if a in live
            }
            obs, rew, terminations, truncations, _ = env.step(step)
            missing = [a for a in live if a not in rew]
            if missing:
                raise ValueError(
                    f"{self.name}: the reward dict misses the agents {missing} (episode {i})."
                )
            values = np.array([float(rew[a]) for a in live])
            if not np.all(np.isfinite(values)):
                raise ValueError(f"{self.name}: a reward is not finite: {dict(rew)} (episode {i}).")
            if self.reward == "sum":
                rewards[i] = float(values.sum())
            elif self.reward == "mean":
                rewards[i] = float(values.mean())
            else:
                if not np.all(values == values[0]):
                    raise ValueError(
                        f"{self.name}: reward='shared' needs one reward for all agents; got "
                        f"{dict(rew)}. Use reward='sum' or 'mean'."
                    )
                rewards[i] = float(values[0])
            # The episode ends for the team when any agent leaves (a joint action needs every
            # agent); it is terminal only if every agent was terminated, a truncation (or a
            # partial departure) otherwise, so its last state is not made absorbing.
            term = all(bool(terminations.get(a, False)) for a in live)
            cut = any(
                bool(truncations.get(a, False)) or bool(terminations.get(a, False)) for a in live
            )
            over = term or cut or not env.agents
            # The last observation gives the state the episode ended in; an env that drops
            # every agent's observation at the end leaves the state where it was.
            nxt[i] = self._state_of(env, obs, i) if obs else self._states[i]
            done[i], trunc[i] = over, over and not term
            self._states[i] = self._restart(env, i) if over else nxt[i]
        self.truncated = trunc
        return rewards, nxt, done


def _has_discrete_state(env: Any) -> bool:
    try:
        space = env.state_space
    except (AttributeError, NotImplementedError):
        return False
    spaces = _import("gymnasium.spaces")
    return isinstance(space, spaces.Discrete) and callable(getattr(env, "state", None))


def environment_kind(env: Any) -> str | None:
    """ "pettingzoo" (ParallelEnv or AECEnv), "gymnasium" (gymnasium.Env) or None."""
    pz = _import("pettingzoo.utils.env")
    if isinstance(env, pz.ParallelEnv | pz.AECEnv):
        return "pettingzoo"
    if isinstance(env, _import("gymnasium").Env):
        return "gymnasium"
    return None


def from_pettingzoo(
    env: Any,
    *,
    state_fn: Callable[[Mapping[str, Any], Any], int] | None = None,
    n_states: int | None = None,
    reward: str = "sum",
) -> PettingZooEnvironment:
    """A PettingZoo environment as a batched `Environment` for Algorithm 1.

    Parameters
    ----------
    env : ParallelEnv, AECEnv, or a function making one
        Every agent needs a ``Discrete`` action space. The batch's copies come from the
        function, or from deep copies of the env given. AEC envs are converted with
        PettingZoo's ``aec_to_parallel``.
    state_fn : callable, optional
        ``state_fn(observations, env) -> int`` numbering the states 0..n_states-1; without
        it the env's ``Discrete`` ``state()`` is used if it has one, else the joint index
        of the agents' ``Discrete`` observations.
    n_states : int, optional
        Needed with ``state_fn``.
    reward : {"sum", "mean", "shared"}, default "sum"
        The team reward from the agents' rewards: their sum, their mean, or the one reward
        they all receive (checked).

    Returns
    -------
    PettingZooEnvironment
        Reset it (``reset(n=..., rng=...)``) to start n episodes; finished ones restart by
        themselves, each copy seeded from ``rng``.

    Raises
    ------
    TypeError
        For non-Discrete action spaces, or observations without a state_fn.
    """
    f = "from_pettingzoo"
    make, first = _factory(env, f, "PettingZoo")
    aec = _import("pettingzoo.utils.env").AECEnv
    if isinstance(first, aec):
        if not first.metadata.get("is_parallelizable", False):
            raise ValueError(
                f"{type(first).__name__} is a turn-based AEC environment (not "
                "'is_parallelizable'): Algorithm 1 needs every agent to act at every step."
            )
        to_parallel = _import("pettingzoo.utils.conversions").aec_to_parallel
        make_aec = make
        first = to_parallel(first)

        def make() -> Any:
            return to_parallel(make_aec())

    first.reset(seed=0)  # spaces and agents are defined after a reset for some envs
    return PettingZooEnvironment(make, first, state_fn, n_states, reward)


# ====================================================================== in: Gymnasium
class GymnasiumEnvironment(_Batch):
    """A Gymnasium env as a batched `Environment` (see `from_gymnasium`)."""

    def __init__(
        self,
        make: Callable[[], Any],
        first: Any,
        state_fn: Callable[[Any, Any], int] | None,
        n_states: int | None,
    ) -> None:
        f = "from_gymnasium"
        spaces = _import("gymnasium.spaces")
        act = first.action_space
        shape: tuple[int, ...]
        if isinstance(act, spaces.Discrete):
            shape, self._starts, self._multi = (int(act.n),), np.array([int(act.start)]), False
        elif isinstance(act, spaces.MultiDiscrete) and np.ndim(act.nvec) == 1:
            shape = tuple(int(u) for u in act.nvec)
            self._starts = np.asarray(getattr(act, "start", np.zeros(len(shape))), dtype=np.int64)
            self._multi = True
        else:
            raise TypeError(
                f"{f} supports Discrete (one agent) or 1-d MultiDiscrete (one agent per entry) "
                f"action spaces; got {act!r}. Continuous actions need discretising first."
            )
        self.state_fn = state_fn
        if state_fn is not None:
            ns, self._obs_start = _state_count(n_states, f), 0
        else:
            ns, self._obs_start = _discrete(first.observation_space, "observations", f)
            if ns > MAX_STATES:
                raise ValueError(f"{f}: {ns} states (> {MAX_STATES}); give a state_fn.")
        super().__init__(make, first, ns, shape, type(first.unwrapped).__name__)
        self.initial_distribution = _toy_text_start(first, ns)

    def _state_of(self, env: Any, obs: Any, i: int) -> int:
        if self.state_fn is not None:
            return self._check_state(_call_state_fn(self.state_fn, obs, env), i)
        return self._check_state(int(np.asarray(obs).item()) - self._obs_start, i)

    def reset(self, *, n: int, rng: np.random.Generator) -> NDArray[np.int64]:
        n = check_int(n, "n", low=1, func="GymnasiumEnvironment.reset")
        self._rng = as_generator(rng)
        self._states = np.array(
            [
                self._state_of(env, env.reset(seed=self._seed())[0], i)
                for i, env in enumerate(self._copies(n))
            ],
            dtype=np.int64,
        )
        self.truncated = np.zeros(n, dtype=bool)
        return self.states

    def step(
        self, actions: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
        acts, rewards, nxt, done, trunc = self._begin_step(actions)
        n = acts.shape[0]
        for i, env in enumerate(self._pool[:n]):
            a = acts[i] + self._starts
            obs, r, term, cut, _ = env.step(a if self._multi else int(a[0]))
            if not np.isfinite(float(r)):
                raise ValueError(f"{self.name}: step returned the reward {r!r} (episode {i}).")
            rewards[i] = float(r)
            nxt[i] = self._state_of(env, obs, i)
            over = bool(term) or bool(cut)
            done[i], trunc[i] = over, over and not bool(term)
            if over:
                self._states[i] = self._state_of(env, env.reset(seed=self._seed())[0], i)
            else:
                self._states[i] = nxt[i]
        self.truncated = trunc
        return rewards, nxt, done


def _self_loops(table: Mapping[int, Any], ns: int) -> NDArray[np.bool_]:
    """States whose every outcome is themselves, ended (already absorbing, as FrozenLake's)."""
    out = np.zeros(ns, dtype=bool)
    for s, row in table.items():
        out[s] = all(s2 == s and done for outcomes in row.values() for _, s2, _, done in outcomes)
    return out


def _toy_text_start(env: Any, ns: int) -> NDArray[np.float64] | None:
    """The start distribution of a toy-text env (``initial_state_distrib``), if it has one."""
    dist = getattr(env.unwrapped, "initial_state_distrib", None)
    if dist is None:
        return None
    d = np.asarray(dist, dtype=float)
    return d / d.sum() if d.shape == (ns,) and d.sum() > 0 else None


def from_gymnasium(
    env: Any,
    *,
    state_fn: Callable[[Any, Any], int] | None = None,
    n_states: int | None = None,
) -> GymnasiumEnvironment:
    """A Gymnasium environment as a batched `Environment` for Algorithm 1.

    Parameters
    ----------
    env : gymnasium.Env, or a function making one
        With a ``Discrete`` observation space (or a ``state_fn``) and a ``Discrete`` (one
        agent) or ``MultiDiscrete`` (one agent per entry) action space; e.g.
        ``gymnasium.make("FrozenLake-v1")``. The batch's copies come from the function, or
        from deep copies of the env given.
    state_fn : callable, optional
        ``state_fn(observation, env) -> int`` numbering the states 0..n_states-1.
    n_states : int, optional
        Needed with ``state_fn``.

    Returns
    -------
    GymnasiumEnvironment
        Terminated and truncated episodes restart by themselves; a toy-text env's start
        distribution is reported as ``initial_distribution``.
    """
    make, first = _factory(env, "from_gymnasium", "Gymnasium")
    return GymnasiumEnvironment(make, first, state_fn, n_states)


def gymnasium_mmdp(
    env: Any, gamma: float, *, rescale_rewards: bool = False, max_entries: int | None = 10**7
) -> MMDP:
    """The dense model of a Gymnasium toy-text env as an exact CP `MMDP` (a judge).

    Reads ``env.unwrapped.P[s][a] = [(prob, s', reward, done), ...]`` (FrozenLake, Taxi,
    CliffWalking): R[s, a] = sum prob * reward and P[s, a, s'] = sum prob. Every state a
    transition ends the episode in is made absorbing with zero reward (the episode is over
    there: V = 0, as Algorithm 1 treats it; Taxi's and CliffWalking's tables let such
    states go on), which needs those states to be reached only by ending transitions. One
    agent, or the agents of a ``MultiDiscrete`` action space with a flat ``a``.

    The toolkit's models have rewards in [0, 1]. An affine map onto [0, 1] keeps the optimal
    policy only when episodes do not end (the shift accrues per step until the end), so
    rewards outside [0, 1] are refused here when the table ends episodes; ``rescale_rewards``
    applies to tables that never do.

    Raises
    ------
    ValueError
        If a state is reached both by ending and by continuing transitions, or rewards leave
        [0, 1] in a table that ends episodes.
    """

    table = getattr(getattr(env, "unwrapped", env), "P", None)
    if not isinstance(table, Mapping) or not table:
        raise TypeError(
            "gymnasium_mmdp needs a toy-text env with a transition table env.unwrapped.P "
            f"(FrozenLake, Taxi, CliffWalking). {type(env).__name__} has none."
        )
    ns = len(table)
    na = len(table[0])
    r = np.zeros((ns, na))
    p = np.zeros((ns, na, ns))
    ends = np.zeros(ns, dtype=bool)
    goes_on = np.zeros(ns, dtype=bool)
    for s, row in table.items():
        for a, outcomes in row.items():
            for prob, s2, rew, done in outcomes:
                p[s, a, s2] += prob
                r[s, a] += prob * rew
                if prob > 0:
                    (ends if done else goes_on)[s2] = True
    terminal = np.flatnonzero(ends)
    both = np.flatnonzero(ends & goes_on & ~_self_loops(table, ns))
    if both.size:
        raise ValueError(
            f"gymnasium_mmdp: the table ends episodes in states it also continues into "
            f"({both[:5].tolist()}...): the end depends on the transition, which a judge over "
            "the same states cannot represent."
        )
    if terminal.size:
        p[terminal] = 0.0
        p[terminal, :, terminal] = 1.0
        r[terminal] = 0.0
        if r.min() < 0 or r.max() > 1:
            raise ValueError(
                f"gymnasium_mmdp: rewards range over [{r.min():.6g}, {r.max():.6g}] in a table "
                "that ends episodes; the toolkit's models need [0, 1], and an affine map "
                "would change which policy is optimal once episodes end."
            )
    space = env.action_space
    counts = tuple(int(u) for u in getattr(space, "nvec", [na]))
    flat_p = np.transpose(p, (1, 0, 2))
    return MMDP.from_dense(
        r,
        flat_p,
        gamma,
        action_counts=counts,
        layout="mdptoolbox",
        rescale_rewards=rescale_rewards,
        max_entries=max_entries,
    )
