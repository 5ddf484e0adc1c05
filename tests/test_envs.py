"""Environments: the protocol, the MMDP as one, rollouts, and PettingZoo / Gymnasium in and out.

PettingZoo's own `parallel_api_test` / `parallel_seed_test` and Gymnasium's `check_env` judge
the exported environments; Algorithm 1 runs on environments that ship with both libraries.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import tesseract_mb as tm
from tesseract_mb.cli import main
from tesseract_mb.environment import MMDPEnvironment, collect_transitions
from tesseract_mb.protocols import Environment

gymnasium = pytest.importorskip("gymnasium")
pettingzoo = pytest.importorskip("pettingzoo")
envs = pytest.importorskip("tesseract_mb.envs")

pytestmark = [
    pytest.mark.filterwarnings("ignore::DeprecationWarning"),  # pettingzoo's own imports
    pytest.mark.filterwarnings("ignore::tesseract_mb.estimators.als.ConvergenceWarning"),
    pytest.mark.filterwarnings("ignore::tesseract_mb.estimators.model.InsufficientDataWarning"),
]


def _pz_tests() -> tuple[Any, Any]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from pettingzoo.test import parallel_api_test, parallel_seed_test
    return parallel_api_test, parallel_seed_test


@pytest.fixture(scope="module")
def mixture() -> tm.MMDP:
    return tm.generate_mmdp(3, 4, 5, rng=0)


@pytest.fixture(scope="module")
def game() -> tm.MMDP:
    return tm.tensor_game(5, 10, 8, rng=0)


# ---------------------------------------------------------------------- the MMDP steps
def test_mmdp_step_draws_from_its_model(mixture: tm.MMDP) -> None:
    rng = np.random.default_rng(0)
    n = 40_000
    states = np.zeros(n, dtype=int)
    actions = np.tile([[1, 2, 3]], (n, 1))
    r, nxt = mixture.step(states, actions, rng=rng)
    p = mixture.next_state_probs(states[:1], actions[:1])[0]
    np.testing.assert_allclose(np.bincount(nxt, minlength=5) / n, p, atol=0.01)
    assert abs(r.mean() - mixture.reward_at(states[:1], actions[:1])[0]) < 0.01
    assert set(np.unique(r)) <= {0.0, 1.0}
    mean = mixture.observe_rewards(states[:3], actions[:3], rng, noise="none")
    np.testing.assert_array_equal(mean, mixture.reward_at(states[:3], actions[:3]))
    with pytest.raises(ValueError, match="'noise' parameter"):
        mixture.observe_rewards(states[:3], actions[:3], rng, noise="poisson")
    with pytest.raises(ValueError, match="'actions' must hold integers"):
        mixture.step(states[:2], np.array([[0, 0, 4], [0, 0, 0]]), rng=rng)


def test_mmdp_environment_follows_the_protocol(mixture: tm.MMDP) -> None:
    env = MMDPEnvironment(mixture, reward_noise="none")
    assert isinstance(env, Environment)
    start = env.reset(n=7, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(start, env.states)
    r, nxt, done = env.step(np.zeros((7, 3), dtype=int))
    np.testing.assert_array_equal(nxt, env.states)
    np.testing.assert_allclose(r, mixture.reward_at(start, np.zeros((7, 3), dtype=int)))
    assert not done.any()
    with pytest.raises(TypeError, match="must be an MMDP"):
        MMDPEnvironment("model")  # type: ignore[arg-type]


class Corridor:
    """A tiny environment with termination: walk right (action 1) to the goal at the end."""

    n_states, n_agents, action_shape = 4, 1, (2,)

    def __init__(self, bad: str = "") -> None:
        self.bad = bad
        self._s = np.zeros(0, dtype=np.int64)

    @property
    def states(self) -> np.ndarray:
        return self._s.copy()

    def reset(self, *, n: int, rng: np.random.Generator) -> np.ndarray:
        self._s = np.zeros(n, dtype=np.int64)
        return self.states

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nxt = np.clip(self._s + np.where(actions[:, 0] == 1, 1, -1), 0, 3)
        done = nxt == 3
        rewards = done.astype(float)
        if self.bad == "nan":
            rewards[0] = np.nan
        if self.bad == "state":
            nxt = nxt + 10
        self._s = np.where(done, 0, nxt)
        return rewards, nxt, done


def test_rollouts_mark_terminal_transitions_and_restart() -> None:
    env = Corridor()
    env.reset(n=5, rng=np.random.default_rng(0))
    always_right = np.zeros((4, 1, 2))
    always_right[:, 0, 1] = 1.0
    data = collect_transitions(env, always_right, 8, rng=0)
    assert data.n_samples == 40
    # 0 -> 1 -> 2 -> 3 (terminal), restart at 0: steps 2 and 5 of every episode end it
    np.testing.assert_array_equal(
        data.terminal_flags.reshape(8, 5).all(axis=1),
        [False, False, True, False, False, True, False, False],
    )
    np.testing.assert_array_equal(data.states.reshape(8, 5)[3], 0)
    np.testing.assert_array_equal(data.terminal_states(), [3])
    np.testing.assert_allclose(data.behaviour_prob, 1.0)
    for bad, match in (("nan", "reward of nan"), ("state", "next states outside")):
        env = Corridor(bad)
        env.reset(n=2, rng=np.random.default_rng(0))
        with pytest.raises(ValueError, match=match):
            collect_transitions(env, always_right, 1, rng=0)


def test_algorithm_1_learns_a_terminating_environment() -> None:
    # Absorbing terminal states: the corridor's value is gamma^2 from state 0 (reward on
    # entering the goal, three steps away), and the greedy policy walks right.
    res = tm.run_tesseract(
        Corridor(), gamma=0.9, n_episodes=4, episode_length=8, n_chains=20, method="tabular", rng=0
    )
    np.testing.assert_array_equal(res.actions[:3, 0], [1, 1, 1])
    # episodes start in state 0; the reward comes on the third step: V = gamma^2
    assert res.history[-1].predicted_value == pytest.approx(0.81, abs=1e-9)
    assert res.history[-1].episode_return > 0.5
    assert np.isnan(res.history[-1].value)  # no judge
    assert not np.isnan(res.history[-1].heldout_reward_rmse)
    with pytest.raises(ValueError, match="'gamma' parameter of run_tesseract is needed"):
        tm.run_tesseract(Corridor(), n_episodes=1)


def test_without_a_judge_als_chooses_its_ranks_from_data() -> None:
    # Nothing declares an environment's ranks, so als picks them (ranks "auto"): the default
    # run is the explicit auto run, not the rank-2 one; an int for one rank keeps 2 for the
    # other.
    game = tm.tensor_game(3, 4, 3, rng=1)
    env = envs.from_pettingzoo(lambda: envs.to_pettingzoo(game, episode_length=1), reward="shared")
    kw: dict = dict(gamma=0.0, n_episodes=1, episode_length=1, n_chains=60, method="als", rng=0)
    res, auto, two = (
        tm.run_tesseract(env, **kw, **ranks)
        for ranks in ({}, {"reward_rank": "auto", "transition_rank": "auto"}, {"reward_rank": 2})
    )
    np.testing.assert_array_equal(
        tm.cp.to_dense(res.model.rewards[0]), tm.cp.to_dense(auto.model.rewards[0])
    )
    ranks = [r.model.diagnostics.reward_ranks.tolist() for r in (res, auto, two)]  # type: ignore[attr-defined]
    assert ranks[0] == ranks[1] != ranks[2] == [2]
    assert two.model.transition_rank == 2


# ---------------------------------------------------------------------- out
def test_exported_pettingzoo_envs_pass_pettingzoo_tests(mixture: tm.MMDP, game: tm.MMDP) -> None:
    api, seed = _pz_tests()
    api(envs.to_pettingzoo(mixture, episode_length=20, reward_noise="bernoulli"), 200)
    seed(lambda: envs.to_pettingzoo(mixture, episode_length=20, reward_noise="bernoulli"), 100)
    api(envs.to_pettingzoo(game, episode_length=1), 10)
    seed(lambda: envs.to_pettingzoo(game, episode_length=1), 10)
    env = envs.to_pettingzoo(mixture, episode_length=3)
    obs, _ = env.reset(seed=4)
    assert env.observation_space("agent_0").n == 5
    assert [env.action_space(a).n for a in env.possible_agents] == [4, 4, 4]
    assert int(env.state()) == int(obs["agent_0"])
    with pytest.raises(ValueError, match="'render_mode'"):
        envs.to_pettingzoo(mixture, episode_length=3, render_mode="human")


def test_exported_gymnasium_envs_pass_check_env(mixture: tm.MMDP, game: tm.MMDP) -> None:
    from gymnasium.utils.env_checker import check_env

    check_env(
        envs.to_gymnasium(mixture, episode_length=10, reward_noise="bernoulli"),
        skip_render_check=True,
    )
    # check_env refuses an env that truncates after one step: the game repeated twice
    check_env(envs.to_gymnasium(game, episode_length=2), skip_render_check=True)
    env = envs.to_gymnasium(mixture, episode_length=10)
    assert env.action_space.nvec.tolist() == [4, 4, 4]


# ---------------------------------------------------------------------- in
def test_round_trip_through_pettingzoo_equals_the_game(game: tm.MMDP) -> None:
    # Algorithm 1 on the game, and on the game exported to PettingZoo and wrapped back: the
    # same seed draws the same actions, so the runs agree; both find the optimum.
    kw: dict[str, Any] = dict(n_episodes=10, episode_length=1, n_chains=500, rng=1)
    direct = tm.run_tesseract(game, reward_noise="none", **kw)
    env = envs.from_pettingzoo(lambda: envs.to_pettingzoo(game, episode_length=1), reward="shared")
    wrapped = tm.run_tesseract(env, gamma=0.0, judge=game, **kw)
    a = [h.greedy_reward for h in direct.history]
    b = [h.greedy_reward for h in wrapped.history]
    assert a == b
    assert max(b) == pytest.approx(1.0)  # the optimum, within 5 x 10^3 steps
    np.testing.assert_array_equal(direct.actions, wrapped.actions)


@pytest.mark.parametrize("kind", ["parallel", "aec"])
def test_algorithm_1_on_pettingzoo_rock_paper_scissors(kind: str) -> None:
    rps = pytest.importorskip("pettingzoo.classic.rps_v2")
    make = rps.parallel_env if kind == "parallel" else rps.env
    env = envs.from_pettingzoo(make, reward="mean")
    assert env.action_shape == (3, 3)
    assert env.n_states == 16  # each player observes the other's last move (4 values)
    res = tm.run_tesseract(
        env, gamma=0.5, n_episodes=2, episode_length=5, n_chains=4, method="tabular", rng=0
    )
    assert res.history[-1].samples == 40
    assert res.dataset.actions.max() <= 2
    # zero-sum: the mean of the two players' rewards is always 0
    np.testing.assert_array_equal(res.dataset.rewards, 0.0)


def test_multidiscrete_gymnasium_env_as_n_agents(mixture: tm.MMDP) -> None:
    env = envs.from_gymnasium(lambda: envs.to_gymnasium(mixture, episode_length=50))
    assert (env.n_states, env.n_agents, env.action_shape) == (5, 3, (4, 4, 4))
    res = tm.run_tesseract(
        env, gamma=0.9, judge=mixture, n_episodes=3, episode_length=10, n_chains=20, rng=0
    )
    assert res.history[-1].samples == 600
    assert np.isfinite(res.history[-1].value)
    # What crosses the round trip is the MMDP itself: noise-free rewards exactly, next states
    # at P's frequencies (joint action decoded agent by agent from the MultiDiscrete vector).
    env.reset(n=200, rng=1)
    data = collect_transitions(env, tm.uniform_policy(5, 3, 4), 50, rng=2)
    np.testing.assert_allclose(
        data.rewards, mixture.reward_at(data.states, data.actions), atol=1e-12
    )
    probs = mixture.next_state_probs(data.states, data.actions)
    expected = probs.sum(axis=0)
    observed = np.bincount(data.next_states, minlength=5)
    assert np.abs(observed - expected).max() < 5 * np.sqrt(expected.max())


def test_algorithm_1_on_frozen_lake_reaches_90_percent_of_optimal() -> None:
    # FrozenLake-v1 4x4, slippery: the judge is the env's own dense model (env.unwrapped.P),
    # imported exactly; Algorithm 1 sees only the env.
    def make() -> Any:
        return gymnasium.make("FrozenLake-v1", map_name="4x4", is_slippery=True)

    gamma = 0.95
    judge = envs.gymnasium_mmdp(make(), gamma)
    env = envs.from_gymnasium(make)
    assert env.initial_distribution[0] == 1.0
    best = tm.policy_iteration(judge).evaluation.v[0]
    res = tm.run_tesseract(
        env,
        gamma=gamma,
        judge=judge,
        n_episodes=10,
        episode_length=20,
        n_chains=100,
        method="tabular",
        rng=0,
    )
    assert res.history[-1].samples == 20_000
    got = tm.evaluate_policy(judge, res.policy).v[0]
    assert got >= 0.9 * best, (got, best)


def test_unsupported_environments_say_what_is_unsupported() -> None:
    spaces = gymnasium.spaces

    class Continuous(gymnasium.Env):  # type: ignore[misc]
        observation_space = spaces.Discrete(3)
        action_space = spaces.Box(-1.0, 1.0, (2,))

        def reset(self, *, seed: Any = None, options: Any = None) -> Any:
            return 0, {}

        def step(self, a: Any) -> Any:
            return 0, 0.0, False, False, {}

    with pytest.raises(TypeError, match="Discrete .*action spaces; got Box"):
        envs.from_gymnasium(Continuous)
    with pytest.raises(TypeError, match="Discrete observations only; got Box.*state_fn"):
        envs.from_gymnasium(lambda: gymnasium.make("CartPole-v1"))
    cart = envs.from_gymnasium(
        lambda: gymnasium.make("CartPole-v1"), state_fn=lambda obs, env: int(obs[0] > 0), n_states=2
    )
    assert cart.n_states == 2
    with pytest.raises(ValueError, match="needs n_states"):
        envs.from_gymnasium(lambda: gymnasium.make("CartPole-v1"), state_fn=lambda o, e: 0)

    game = tm.tensor_game(2, 3, 1, rng=0)

    class Dropper(envs.to_pettingzoo(game, episode_length=5).__class__):  # type: ignore[misc]
        def step(self, actions: Any) -> Any:
            obs, rew, term, trunc, info = super().step(actions)
            rew.pop("agent_1")
            return obs, rew, term, trunc, info

    env = envs.from_pettingzoo(Dropper)
    env.reset(n=2, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"reward dict misses the agents \['agent_1'\]"):
        env.step(np.zeros((2, 2), dtype=int))

    class NaNReward(envs.to_pettingzoo(game, episode_length=5).__class__):  # type: ignore[misc]
        def step(self, actions: Any) -> Any:
            obs, rew, term, trunc, info = super().step(actions)
            return obs, {a: float("nan") for a in rew}, term, trunc, info

    env = envs.from_pettingzoo(NaNReward)
    env.reset(n=1, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.zeros((1, 2), dtype=int))
    with pytest.raises(TypeError, match="'env' parameter of from_pettingzoo"):
        envs.from_pettingzoo(42)
    with pytest.raises(TypeError, match="'env' parameter must be an Environment"):
        tm.run_tesseract(object(), gamma=0.5)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- CLI
def test_cli_runs_a_pettingzoo_env_and_saves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("pettingzoo.classic.rps_v2")
    model, policy = tmp_path / "m.npz", tmp_path / "p.csv"
    code = main(
        [
            "run",
            "--env",
            "pettingzoo.classic.rps_v2:parallel_env",
            "--episodes",
            "2",
            "--episode-length",
            "3",
            "--chains",
            "4",
            "--method",
            "tabular",
            "--team-reward",
            "mean",
            "--save-model",
            str(model),
            "--save-policy",
            str(policy),
            "--json",
        ]
    )
    out, err = capsys.readouterr()
    assert code == 0, err
    doc = json.loads(out)
    assert doc["history"]["samples"] == [12, 24]
    assert all(v is None for v in doc["history"]["value"])  # no judge
    assert len(doc["final_actions"]) == 16
    assert tm.load_model(model).n_states == 16
    assert policy.read_text().startswith("state,action_0,action_1,value")
    code = main(["run", "--env", "no.such.module:make"])
    _, err = capsys.readouterr()
    assert code == 2
    assert "cannot import 'no.such.module'" in err
    code = main(["run", "--env-kwargs", "{}"])
    _, err = capsys.readouterr()
    assert code == 2
    assert "--env-kwargs: only with --env" in err


def test_the_main_path_does_not_import_pettingzoo_or_gymnasium() -> None:
    import subprocess
    import sys

    code = (
        "import sys, tesseract_mb, tesseract_mb.cli, tesseract_mb.algorithm;"
        "print(sorted(m for m in ('gymnasium', 'pettingzoo') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


# ---------------------------------------------------------------------- review: edge cases
class Stick:
    """Blackjack-like: episodes end in states visited mid-episode. State s = 0..3; action 0
    sticks (reward s / 3, the episode ends, the state stays s); action 1 hits (s + 1; from 3
    it busts: reward 0, the episode ends)."""

    n_states, n_agents, action_shape = 4, 1, (2,)

    def __init__(self) -> None:
        self._s = np.zeros(0, dtype=np.int64)

    @property
    def states(self) -> np.ndarray:
        return self._s.copy()

    def reset(self, *, n: int, rng: np.random.Generator) -> np.ndarray:
        self._s = np.zeros(n, dtype=np.int64)
        return self.states

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        stick = actions[:, 0] == 0
        bust = ~stick & (self._s == 3)
        rewards = np.where(stick, self._s / 3.0, 0.0)
        nxt = np.where(stick | bust, self._s, self._s + 1)
        done = stick | bust
        self._s = np.where(done, 0, nxt)
        return rewards, nxt, done


def test_episodes_ending_in_visited_states_get_an_end_state() -> None:
    gamma = 0.9
    res = tm.run_tesseract(
        Stick(), gamma=gamma, n_episodes=6, episode_length=8, n_chains=30, method="tabular", rng=0
    )
    assert res.model.n_states == 5  # the end state |S| = 4
    np.testing.assert_array_equal(res.actions[:, 0], [1, 1, 1, 0])  # hit to 3, then stick
    # from state 0: three hits, then a stick worth 1, so V = gamma^3 (never more than 1)
    assert res.history[-1].predicted_value == pytest.approx(gamma**3, rel=1e-9)
    ends = res.model.next_state_probs(np.array([3]), np.array([[0]]))[0]
    assert ends[4] == pytest.approx(1.0)  # sticking in 3 ends the episode


class Short:
    """One state, one agent with two actions, reward 1 per step, truncated every 2 steps."""

    n_states, n_agents, action_shape = 1, 1, (2,)

    def __init__(self) -> None:
        self._s = np.zeros(0, dtype=np.int64)
        self._t = np.zeros(0, dtype=np.int64)
        self.truncated = np.zeros(0, dtype=bool)

    @property
    def states(self) -> np.ndarray:
        return self._s.copy()

    def reset(self, *, n: int, rng: np.random.Generator) -> np.ndarray:
        self._s, self._t = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        return self.states

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._t += 1
        done = self._t >= 2
        self.truncated = done.copy()
        self._t[done] = 0
        return np.ones(actions.shape[0]), self._s.copy(), done


def test_truncations_restart_without_ending_and_returns_are_per_episode() -> None:
    env = Short()
    env.reset(n=3, rng=np.random.default_rng(0))
    data = collect_transitions(env, np.full((1, 1, 2), 0.5), 10, rng=0)
    assert not data.terminal_flags.any()
    assert np.unique(data.chain).size == 15  # 3 copies x 5 episodes of 2 steps
    res = tm.run_tesseract(
        Short(), gamma=0.5, n_episodes=2, episode_length=10, n_chains=3, method="tabular", rng=0
    )
    assert res.history[-1].episode_return == pytest.approx(2.0)
    assert res.model.n_states == 1


def test_gymnasium_adapter_truncation_starts_and_determinism() -> None:
    spaces = gymnasium.spaces

    class Shifted(gymnasium.Env):  # type: ignore[misc]
        """Discrete(3, start=1) observations and actions; the action becomes the state."""

        observation_space = spaces.Discrete(3, start=1)
        action_space = spaces.Discrete(3, start=1)

        def reset(self, *, seed: Any = None, options: Any = None) -> Any:
            super().reset(seed=seed)
            return int(self.np_random.integers(1, 4)), {}

        def step(self, a: Any) -> Any:
            assert 1 <= int(a) <= 3
            return int(a), float(int(a) == 3), False, False, {}

    def make() -> Any:
        return gymnasium.wrappers.TimeLimit(Shifted(), max_episode_steps=3)

    env = envs.from_gymnasium(make)
    assert (env.n_states, env.action_shape) == (3, (3,))
    env.reset(n=4, rng=np.random.default_rng(5))
    data = collect_transitions(env, np.full((3, 1, 3), 1 / 3), 9, rng=1)
    np.testing.assert_array_equal(data.next_states, data.actions[:, 0])  # start subtracted
    assert not data.terminal_flags.any()  # TimeLimit truncates, never terminates
    assert np.unique(data.chain).size == 12
    again = envs.from_gymnasium(make)
    again.reset(n=4, rng=np.random.default_rng(5))
    same = collect_transitions(again, np.full((3, 1, 3), 1 / 3), 9, rng=1)
    np.testing.assert_array_equal(same.states, data.states)
    np.testing.assert_array_equal(same.rewards, data.rewards)


def test_pettingzoo_rewards_states_and_departures() -> None:
    spaces = gymnasium.spaces
    parallel = pettingzoo.utils.env.ParallelEnv

    class Duo(parallel):  # type: ignore[misc]
        """Two agents; rewards 1 and 3; a Discrete(5, start=2) state; agent b leaves at t=2."""

        metadata: dict[str, Any] = {"name": "duo"}

        def __init__(self, leave: bool = False) -> None:
            self.possible_agents = ["a", "b"]
            self.leave = leave
            self.state_space = spaces.Discrete(5, start=2)
            self._space = spaces.Discrete(2)

        def observation_space(self, agent: str) -> Any:
            return self._space

        def action_space(self, agent: str) -> Any:
            return self._space

        def state(self) -> Any:
            return 2 + self.t

        def reset(self, seed: Any = None, options: Any = None) -> Any:
            self.agents, self.t = list(self.possible_agents), 0
            return {a: 0 for a in self.agents}, {a: {} for a in self.agents}

        def step(self, actions: Any) -> Any:
            self.t += 1
            rew = {"a": 1.0, "b": 3.0}
            gone = self.leave and self.t == 2
            term = {a: gone and a == "b" for a in self.agents}
            trunc = {a: self.t >= 4 for a in self.agents}
            obs = {a: 0 for a in self.agents}
            if gone:
                self.agents = ["a"]
            if self.t >= 4:
                self.agents = []
            return obs, rew, term, trunc, {a: {} for a in rew}

    for how, want in (("sum", 4.0), ("mean", 2.0)):
        env = envs.from_pettingzoo(Duo, reward=how)
        env.reset(n=2, rng=np.random.default_rng(0))
        r, nxt, done = env.step(np.zeros((2, 2), dtype=int))
        np.testing.assert_array_equal(r, want)
        np.testing.assert_array_equal(nxt, [1, 1])  # state() 3 minus the space's start 2
    env = envs.from_pettingzoo(Duo, reward="shared")
    env.reset(n=1, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="reward='shared' needs one reward"):
        env.step(np.zeros((1, 2), dtype=int))
    env = envs.from_pettingzoo(lambda: Duo(leave=True))
    env.reset(n=1, rng=np.random.default_rng(0))
    env.step(np.zeros((1, 2), dtype=int))
    _, _, done = env.step(np.zeros((1, 2), dtype=int))  # b leaves, a would go on
    assert done[0]
    assert env.truncated[0]  # a departure restarts the episode; it does not end it
    np.testing.assert_array_equal(env.states, [0])


def test_gymnasium_mmdp_refuses_what_it_cannot_judge() -> None:
    judge = envs.gymnasium_mmdp(gymnasium.make("FrozenLake-v1", map_name="4x4"), 0.9)
    for hole in (5, 7, 11, 12, 15):  # holes and goal: absorbing with zero reward
        p = judge.next_state_probs(np.array([hole]), np.array([[1]]))[0]
        assert p[hole] == pytest.approx(1.0)
        assert judge.reward_at(np.array([hole]), np.array([[1]]))[0] == pytest.approx(0.0)
    for name, match in (
        ("CliffWalking-v1", "an affine map would change"),
        ("Taxi-v4", "also continues into"),
    ):
        try:
            env = gymnasium.make(name)
        except gymnasium.error.Error:  # pragma: no cover - other Gymnasium versions
            pytest.skip(f"{name} is not in this Gymnasium")
        with pytest.raises(ValueError, match=match):
            envs.gymnasium_mmdp(env, 0.9)
    with pytest.raises(TypeError, match="toy-text env"):
        envs.gymnasium_mmdp(gymnasium.make("CartPole-v1"), 0.9)


def test_warm_starts_run_and_change_nothing_else(
    game: tm.MMDP, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tesseract_mb.algorithm as algorithm

    inits: list[Any] = []
    real_fit = algorithm.fit_model

    def spy(*args: Any, init: Any = None, **kwargs: Any) -> Any:
        inits.append(init)
        return real_fit(*args, init=init, **kwargs)

    monkeypatch.setattr(algorithm, "fit_model", spy)
    kw: dict[str, Any] = dict(
        n_episodes=3, episode_length=1, n_chains=200, reward_noise="none", rng=2
    )
    warm = tm.run_tesseract(game, warm_start=True, **kw)
    # The first fit starts cold; every later one from the previous iteration's fitted model.
    assert inits[0] is None
    assert all(isinstance(m, tm.CPModel) for m in inits[1:])
    assert len(inits) == 3
    inits.clear()
    cold = tm.run_tesseract(game, warm_start=False, **kw)
    assert inits == [None, None, None]
    np.testing.assert_array_equal(warm.dataset.actions[:200], cold.dataset.actions[:200])
    assert [h.samples for h in warm.history] == [200, 400, 600]


def test_user_code_failures_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "userenvs.py").write_text(
        "def broken():\n    raise RuntimeError('no licence')\n"
        "def tictactoe():\n    from pettingzoo.classic import tictactoe_v3\n"
        "    return tictactoe_v3.env()\n"
    )
    monkeypatch.chdir(tmp_path)
    for spec, match in (
        ("userenvs:broken", "raised RuntimeError: no licence"),
        ("userenvs:tictactoe", "turn-based AEC environment"),
    ):
        code = main(["run", "--env", spec, "--episodes", "1"])
        _, err = capsys.readouterr()
        assert code == 2, err
        assert match in err
        assert len(err.strip().splitlines()) == 1
    code = main(["run", "--env", "pettingzoo.classic.rps_v2:parallel_env", "--n-states", "3"])
    _, err = capsys.readouterr()
    assert code == 2
    assert "--state-fn and --n-states go together" in err
