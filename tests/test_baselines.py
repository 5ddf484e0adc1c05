"""The one-step baselines (IAC, VDN, QMIX, TAC) of Appendix C.3 on stateless tensor games.

Every explicit gradient is checked against central finite differences; VDN's fixed point
against the closed-form least-squares additive fit; every method must find the one good
joint action of a needle game; runs are reproducible; bad input raises naming the parameter.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest

import tesseract_mb as tm
from tesseract_mb.baselines import (
    BASELINES,
    IAC,
    QMIX,
    TAC,
    VDN,
    expected_critic,
    make_method,
    run_baseline,
)
from tesseract_mb.baselines._common import (
    Adam,
    Params,
    entropy_coefficient,
    epsilon,
    leave_one_out_prod,
    mlp_backward,
    mlp_forward,
    mlp_init,
)

N, U = 3, 3
NEEDLE = (2, 0, 1)


def _needle_game() -> tm.MMDP:
    r = np.full((U,) * N, 0.1)
    r[NEEDLE] = 1.0
    return tm.MMDP.from_dense(r[None], np.ones((1, *(U,) * N, 1)), 0.0)


def _all_actions(n: int, u: int) -> np.ndarray:
    return np.array(list(itertools.product(range(u), repeat=n)), dtype=np.intp)


def _fd_grad(f: Any, flat: np.ndarray, h: float = 1e-6) -> np.ndarray:
    g = np.zeros_like(flat)
    for i in range(flat.size):
        old = flat[i]
        flat[i] = old + h
        fp = f()
        flat[i] = old - h
        fm = f()
        flat[i] = old
        g[i] = (fp - fm) / (2 * h)
    return g


# ---------------------------------------------------------------------- gradients
def test_mlp_gradients_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    params = Params(mlp_init("m", 2, 3, 6, 4, rng))
    x = rng.standard_normal((2, 5, 3))
    c = rng.standard_normal((2, 5, 4))

    def loss() -> float:
        return float((mlp_forward(params.views, "m", x)[0] * c).sum())

    out, cache = mlp_forward(params.views, "m", x)
    grads, d_x = mlp_backward(params.views, "m", cache, c)
    np.testing.assert_allclose(
        params.flatten(grads), _fd_grad(loss, params.flat), rtol=1e-6, atol=1e-8
    )
    d_x_fd = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        old = x[idx]
        x[idx] = old + 1e-6
        fp = loss()
        x[idx] = old - 1e-6
        fm = loss()
        x[idx] = old
        d_x_fd[idx] = (fp - fm) / 2e-6
    np.testing.assert_allclose(d_x, d_x_fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(
    "method",
    [
        IAC(N, U, steps=20, hidden=5),
        VDN(N, U, steps=20, hidden=5),
        QMIX(N, U, steps=20, hidden=5, embed_dim=4),
        TAC(N, U, steps=20, hidden=5, critic_rank=3),
    ],
    ids=lambda m: m.name,
)
def test_loss_gradients_match_finite_differences(method: Any) -> None:
    rng = np.random.default_rng(1)
    params = Params(method.init_params(rng))
    params.flat += 0.3 * rng.standard_normal(params.flat.size)  # away from the init
    frozen = params.copy_arrays()  # semi-gradients hold these fixed
    actions = rng.integers(0, U, size=(7, N)).astype(np.intp)
    rewards = rng.random(7)
    t = 3  # entropy coefficient 0.1 * 0.5 (a tenth of 20 steps is 2)
    loss, grads = method.loss_and_grads(params.views, actions, rewards, t, frozen)

    def f() -> float:
        return method.loss_and_grads(params.views, actions, rewards, t, frozen)[0]

    assert np.isclose(loss, f())
    np.testing.assert_allclose(
        params.flatten(grads), _fd_grad(f, params.flat), rtol=1e-5, atol=1e-7
    )


def test_expected_critic_value_and_gradient() -> None:
    rng = np.random.default_rng(2)
    n, u, k = 4, 3, 2
    w = rng.standard_normal(k)
    a = rng.random((n, u, k))
    pi = rng.dirichlet(np.ones(u), size=n)
    value, grad = expected_critic(w, a, pi)
    # brute force over the 3^4 joint actions (test only)
    joint = _all_actions(n, u)
    q = np.prod(a[np.arange(n)[None, :], joint], axis=1) @ w
    prob = np.prod(pi[np.arange(n)[None, :], joint], axis=1)
    assert np.isclose(value, float(q @ prob))

    def f() -> float:
        return expected_critic(w, a, pi)[0]

    flat = pi.reshape(-1)  # a view: perturbing it perturbs pi
    np.testing.assert_allclose(grad.ravel(), _fd_grad(f, flat), rtol=1e-6, atol=1e-9)


def test_leave_one_out_product() -> None:
    c = np.random.default_rng(3).random((4, 5))
    c[1, 2] = 0.0
    want = np.stack([np.prod(np.delete(c, i, axis=0), axis=0) for i in range(4)])
    np.testing.assert_allclose(leave_one_out_prod(c, axis=0), want)


# ---------------------------------------------------------------------- fixed points
def test_vdn_converges_to_least_squares_additive_fit() -> None:
    game = tm.tensor_game(N, U, 3, rng=4)
    joint = _all_actions(N, U)
    r = game.reward_at(np.zeros(len(joint), dtype=np.intp), joint)
    # least-squares projection onto sums of per-agent terms
    design = np.zeros((len(joint), N * U))
    for i in range(N):
        design[np.arange(len(joint)), i * U + joint[:, i]] = 1.0
    coef = np.linalg.lstsq(design, r, rcond=None)[0]
    want = design @ coef
    method = VDN(N, U, steps=1)
    params = Params(method.init_params(np.random.default_rng(0)))
    # no L2 here: the fixed point of the unregularised squared loss is the projection
    adam = Adam(params.flat.size, lr=0.01, weight_decay=0.0)
    for _ in range(1500):
        _, g = method.loss_and_grads(params.views, joint, r, 0)
        adam.step(params.flat, params.flatten(g))
    adam.lr = 0.001
    for _ in range(500):
        _, g = method.loss_and_grads(params.views, joint, r, 0)
        adam.step(params.flat, params.flatten(g))
    got = method.q_total(params.views, joint)
    assert np.max(np.abs(got - want)) < 2e-3
    assert np.abs(got - r).max() > 1e-2  # the game is not additive: the fit is a projection


@pytest.mark.parametrize("name", BASELINES)
def test_every_baseline_finds_the_needle(name: str) -> None:
    game = _needle_game()
    found = [run_baseline(name, game, steps=500, rng=s).action == NEEDLE for s in range(5)]
    assert sum(found) >= 4


# ---------------------------------------------------------------------- behaviour
@pytest.mark.parametrize("name", BASELINES)
def test_same_seed_same_result(name: str) -> None:
    game = tm.tensor_game(4, 5, 3, rng=5)
    a = run_baseline(name, game, steps=120, rng=7, eval_every=10, reward_noise="bernoulli")
    b = run_baseline(
        name, game, steps=120, rng=np.random.default_rng(7), eval_every=10, reward_noise="bernoulli"
    )
    np.testing.assert_array_equal(a.steps, np.arange(10, 121, 10))
    np.testing.assert_array_equal(a.rewards, b.rewards)
    assert a.action == b.action
    assert a.reward == b.reward
    for k in a.params:
        np.testing.assert_array_equal(a.params[k], b.params[k])
    c = run_baseline(name, game, steps=120, rng=8, eval_every=10)
    assert any(not np.array_equal(a.params[k], c.params[k]) for k in a.params)


def test_result_fields_and_defaults() -> None:
    game = tm.tensor_game(3, 4, 2, rng=0)
    res = run_baseline("tac", game, steps=50, rng=0)
    assert res.name == "tac"
    assert res.steps[-1] == 50
    assert res.rewards.shape == res.steps.shape
    assert 0.0 <= res.reward <= 1.0 + 1e-12
    assert np.isclose(res.reward, game.reward_at([0], [list(res.action)])[0])
    assert res.options["critic_rank"] == 2
    assert res.options["replay"] == "recent"
    assert run_baseline("vdn", game, steps=5, rng=0).options["replay"] == "buffer"
    assert run_baseline("qmix", game, steps=5, rng=0).options["embed_dim"] == 32


def test_schedules() -> None:
    assert epsilon(0, 100) == pytest.approx(0.9)
    assert epsilon(25, 100) == pytest.approx(0.475)
    assert epsilon(50, 100) == pytest.approx(0.05)
    assert epsilon(99, 100) == pytest.approx(0.05)
    assert entropy_coefficient(0, 100) == pytest.approx(0.1)
    assert entropy_coefficient(9, 100) == pytest.approx(0.1)
    assert entropy_coefficient(10, 100) == pytest.approx(0.05)
    assert entropy_coefficient(95, 100) == pytest.approx(0.1 * 0.5**9)


def test_huge_joint_action_space_is_never_enumerated() -> None:
    # 10^12 joint actions: only sampled joint actions may be evaluated
    n, u, k = 12, 10, 3
    rng = np.random.default_rng(6)
    factors = tuple(rng.random((1, u, k)) for _ in range(n))
    game = tm.MMDP(
        reward_weights=np.full((1, k), 1.0 / k),
        reward_factors=factors,
        transition_weights=np.ones((1, 1)),
        transition_factors=tuple(np.ones((1, u, 1)) for _ in range(n)),
        next_state_factors=np.ones((1, 1, 1)),
        gamma=0.0,
        reward_rank=k,
        transition_rank=1,
    )
    for name in BASELINES:
        res = run_baseline(name, game, steps=40, rng=0)
        assert len(res.action) == n


# ---------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("kwargs", "param"),
    [
        ({"name": "dqn"}, "name"),
        ({"steps": 0}, "steps"),
        ({"lr": 0.0}, "lr"),
        ({"weight_decay": -1.0}, "weight_decay"),
        ({"batch_size": 0}, "batch_size"),
        ({"hidden": 0}, "hidden"),
        ({"eval_every": 0}, "eval_every"),
        ({"replay": "all"}, "replay"),
        ({"reward_noise": "loud"}, "reward_noise"),
        ({"critic_rank": 0}, "critic_rank"),
        ({"entropy_start": -0.1}, "entropy_start"),
        ({"name": "vdn", "epsilon_start": 1.5}, "epsilon_start"),
        ({"name": "qmix", "embed_dim": 0}, "embed_dim"),
        ({"name": "vdn", "critic_rank": 2}, "critic_rank"),  # not a VDN option
    ],
)
def test_bad_input_names_the_parameter(kwargs: dict[str, Any], param: str) -> None:
    args: dict[str, Any] = {"name": "tac", "steps": 10, **kwargs}
    with pytest.raises(ValueError, match=repr(param)):
        run_baseline(args.pop("name"), tm.tensor_game(2, 3, 1, rng=0), rng=0, **args)


def test_bad_game() -> None:
    with pytest.raises(ValueError, match="'game'.*one-state"):
        run_baseline("vdn", tm.generate_mmdp(2, 3, 2, rng=0), steps=5)
    with pytest.raises(TypeError, match="'game'"):
        run_baseline("vdn", np.ones((3, 3)), steps=5)  # type: ignore[arg-type]
    r = np.full((1, 2, 3), 0.5)
    with pytest.raises(ValueError, match="same number of actions"):
        make_method("vdn", tm.MMDP.from_dense(r, np.ones((1, 2, 3, 1)), 0.0), 5)


def test_method_options_are_read_from_init_and_reach_the_method() -> None:
    # One source of truth: a method's options are its __init__ keywords, with their defaults.
    from tesseract_mb.baselines import _CLASSES, make_method

    assert _CLASSES["tac"].options() == {"entropy_start": 0.1, "critic_rank": 2}
    assert _CLASSES["qmix"].options() == {
        "epsilon_start": 0.9,
        "epsilon_end": 0.05,
        "embed_dim": 32,
    }
    game = tm.tensor_game(3, 3, 2, rng=0)
    method, opts = make_method("tac", game, 100, critic_rank=3, lr=0.02)
    assert (method.critic_rank, opts["critic_rank"], opts["lr"]) == (3, 3, 0.02)
    with pytest.raises(ValueError, match="'embed_dim' parameter is not an option .* 'vdn'"):
        make_method("vdn", game, 100, embed_dim=8)
