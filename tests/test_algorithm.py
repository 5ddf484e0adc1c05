"""Algorithm 1 end to end: tensor games (Appendix C.3) and small MMDPs against their optimum."""

from __future__ import annotations

import numpy as np
import pytest

from tesseract_mb import generate_mmdp, tensor_game
from tesseract_mb.algorithm import run_tesseract
from tesseract_mb.planning import evaluate_policy, policy_iteration

# ---------------------------------------------------------------------- tensor games
GAME = {"n_agents": 5, "n_actions": 10, "rank": 8}


def game_run(seed: int, approx_rank: int, steps: int) -> list[float]:
    """Greedy-joint-action rewards after every episode of 500 steps (deterministic rewards)."""
    game = tensor_game(GAME["n_agents"], GAME["n_actions"], GAME["rank"], rng=seed)
    res = run_tesseract(
        game,
        n_episodes=steps // 500,
        episode_length=1,
        n_chains=500,
        reward_rank=approx_rank,
        reward_noise="none",
        rng=seed + 100,
    )
    assert [h.samples for h in res.history] == list(range(500, steps + 1, 500))
    return [h.greedy_reward for h in res.history]


def test_tensor_game_rank_8_finds_the_optimum() -> None:
    """n = 5, |U| = 10, game rank 8, approximation rank 8: reward 1 within 5000 steps.

    Every iteration's fit warm-started (the default): at 5000 steps all five greedy joint
    actions earn 1 (the CLI's seeds: docs/planning.md).
    """
    finals = []
    for seed in range(5):
        curve = game_run(seed, 8, 5000)
        finals.append(curve[-1])
        print(f"seed {seed}: " + " ".join(f"{x:.3f}" for x in curve))
    assert all(abs(x - 1.0) <= 1e-9 for x in finals), finals


def test_tensor_game_rank_2_approximation() -> None:
    """Approximation rank 2 (the paper's setting) on the rank-8 game, 10^4 steps.

    Measured (seeds 0-4): final greedy rewards 0.985, 1, 0.894, 1, 1 (mean 0.976); the
    adaptive behaviour policy concentrates samples where the rank-2 fit must be right.
    """
    finals = [game_run(seed, 2, 10_000)[-1] for seed in range(5)]
    print("final greedy rewards", finals)
    assert float(np.mean(finals)) >= 0.9, finals


@pytest.mark.parametrize("seed", [0, 1])
def test_warm_started_auto_ranks_keep_an_exact_fit(seed: int) -> None:
    """Ranks chosen every iteration, each fit warm-started from the last: the model error
    never grows 10x between iterations, and once R-hat is exact it stays so.

    The CLI's runs (`run --game tensor --agents 5 --actions 10 --reward-rank 8
    --fit-reward-rank auto --fit-transition-rank auto --fit-max-rank 10 --chains 500
    --episode-length 1 --seed S`) jumped before the fixes: seed 1 from 0.55 to 7.7 at 1500
    samples (the refit on all entries chose its ridge again, and its winner was a swamp fit
    extrapolating wildly; the refit now keeps the ridge the rank's candidate was validated
    at), seed 0 from 1e-5 to 0.10 at 2500 (a rank-7 candidate "within one standard error"
    of an exact rank-8 one: an exact best now decides the rank choice). Earlier: rank 9
    beating rank 8 on rounding noise (exact candidates tie), and the previous fit starting
    only at the largest ridge."""
    from tesseract_mb.cli import _streams

    game_rng, run_rng = _streams(seed, 2)
    game = tensor_game(5, 10, 8, rng=game_rng)
    res = run_tesseract(
        game,
        n_episodes=6,
        episode_length=1,
        n_chains=500,
        reward_rank="auto",
        transition_rank="auto",
        method_options={"max_rank": 10},
        warm_start=True,
        reward_noise="none",
        rng=run_rng,
    )
    errors = [h.reward_error for h in res.history]
    # The bound is 10x; measured at most 2.34x over seeds 0-9 (docs/planning.md). 3x
    # also catches the refit fix alone (seed 0: 9.0x), not only the old code.
    assert max(b / a for a, b in zip(errors, errors[1:], strict=False)) < 3.0, errors
    first = next(i for i, e in enumerate(errors) if e < 1e-4)
    assert first <= 4, errors
    assert max(errors[first:]) < 1e-4, errors
    assert res.history[-1].regret < 1e-9


# ---------------------------------------------------------------------- small MMDPs
@pytest.fixture(scope="module")
def small_run() -> tuple[object, object]:
    m = generate_mmdp(2, 3, 3, reward_rank=2, transition_rank=2, gamma=0.8, rng=0)
    res = run_tesseract(m, n_episodes=8, episode_length=20, n_chains=100, rng=1)
    return m, res


def test_small_mmdp_reaches_low_regret(small_run: tuple) -> None:
    m, res = small_run
    opt = policy_iteration(m).evaluation.v
    np.testing.assert_allclose(res.optimal_value, opt, atol=1e-12)
    last = res.history[-1]
    v = evaluate_policy(m, res.policy).v
    assert last.value == pytest.approx(float(v.mean()), abs=1e-12)
    assert last.regret == pytest.approx(float((opt - v).mean()), abs=1e-12)
    assert last.regret <= 0.02 * float(opt.mean()), [h.regret for h in res.history]
    # More data, better model: the last model beats the first one.
    assert res.history[-1].reward_error < res.history[0].reward_error


def test_history_and_behaviour_floor(small_run: tuple) -> None:
    m, res = small_run
    assert [h.samples for h in res.history] == [2000 * (i + 1) for i in range(8)]
    assert res.dataset.n_samples == 16_000
    # Every behaviour policy used keeps each action at probability >= delta = 1 / (2 |U|).
    assert res.dataset.policies.min() >= 0.5 / m.n_actions - 1e-12
    cols = res.history_columns()
    assert set(cols) >= {"samples", "reward_error", "value", "regret", "greedy_reward"}
    assert len(cols["samples"]) == 8
    # The final policy is deterministic and factorised.
    assert set(np.unique(res.policy).tolist()) <= {0.0, 1.0}
    np.testing.assert_array_equal(res.policy.argmax(axis=2), res.actions)


def test_internal_bellman_iterations_with_rank() -> None:
    m = generate_mmdp(2, 3, 2, gamma=0.5, rng=3)
    res = run_tesseract(
        m, n_episodes=3, episode_length=10, n_chains=100, q_rank=2, internal_iterations=5, rng=4
    )
    assert all(x.weights.shape[0] <= 2 for x in res.q)
    assert np.isfinite(res.history[-1].regret)


def test_softmax_behaviour_keeps_the_floor() -> None:
    m = generate_mmdp(2, 3, 2, gamma=0.5, rng=7)
    res = run_tesseract(
        m,
        n_episodes=3,
        episode_length=10,
        n_chains=50,
        behaviour="softmax",
        temperature=0.5,
        delta=0.05,
        rng=8,
    )
    pols = res.dataset.policies
    assert pols.min() >= 0.05 - 1e-12
    # Not the epsilon-greedy mixture: some rollout policy has more than two distinct values.
    assert max(len(np.unique(np.round(p, 12))) for p in pols[1:]) > 2
    assert np.isfinite(res.history[-1].regret)


def test_softmax_behaviour_is_centred_on_the_greedy_actions() -> None:
    """The softmax rollouts build on the greedy joint actions of the step before.

    Streams are spawned per episode, so a one-episode run reproduces the first episode of a
    two-episode run, and its final greedy actions are those the second rollout builds on.
    """
    m = generate_mmdp(6, 6, 2, gamma=0.5, rng=9)  # 46656 joint actions: best responses
    kw = {
        "episode_length": 5,
        "n_chains": 100,
        "behaviour": "softmax",
        "temperature": 1e-6,
        "exact_max_entries": 10,
        "rng": 10,
    }
    one = run_tesseract(m, n_episodes=1, **kw)
    two = run_tesseract(m, n_episodes=2, **kw)
    np.testing.assert_array_equal(two.dataset.policies[-1].argmax(axis=2), one.actions)


def test_reset_draws_fresh_start_states() -> None:
    m = generate_mmdp(2, 3, 4, rng=11)
    a = run_tesseract(m, n_episodes=2, episode_length=3, n_chains=200, reset=True, rng=12)
    b = run_tesseract(m, n_episodes=2, episode_length=3, n_chains=200, rng=12)
    first_a = a.dataset.states[600:800]
    first_b = b.dataset.states[600:800]
    np.testing.assert_array_equal(first_b, b.dataset.next_states[400:600])
    assert not np.array_equal(first_a, a.dataset.next_states[400:600])


def test_seeded() -> None:
    m = generate_mmdp(2, 3, 2, rng=5)
    a = run_tesseract(m, n_episodes=2, episode_length=5, n_chains=50, rng=6)
    b = run_tesseract(m, n_episodes=2, episode_length=5, n_chains=50, rng=6)
    np.testing.assert_array_equal(a.dataset.actions, b.dataset.actions)
    assert [h.value for h in a.history] == [h.value for h in b.history]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_episodes": 0}, "'n_episodes'"),
        ({"delta": 0.5}, "'delta'"),
        ({"delta": 0.0}, "'delta'"),
        ({"q_rank": 0}, "'q_rank'"),
        ({"reward_rank": 0}, "'reward_rank'"),
        ({"transition_rank": 0}, "'transition_rank'"),
        ({"reward_rank": "auto"}, "ranks 'auto'"),
        ({"reward_rank": "auto", "transition_rank": "auto", "method": "tabular"}, "ranks 'auto'"),
        ({"method": "nope"}, "'method'"),
        ({"reward_noise": "loud"}, "'reward_noise'"),
        ({"behaviour": "greedy"}, "'behaviour'"),
        ({"temperature": 0.0}, "'temperature'"),
    ],
)
def test_bad_input(kwargs: dict, match: str) -> None:
    m = generate_mmdp(2, 3, 2, rng=0)
    with pytest.raises(ValueError, match=match):
        run_tesseract(m, **kwargs)


def test_needs_an_environment() -> None:
    with pytest.raises(TypeError, match="'env' parameter must be an Environment"):
        run_tesseract("game.npz")  # type: ignore[arg-type]
