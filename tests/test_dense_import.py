"""Dense models in (tensor and mdptoolbox layouts), and agents with different action counts.

`MMDP.from_dense` must reproduce the dense arrays exactly, certify its ranks where it can,
and plan to the same optimal policy as mdptoolbox; MMDPs whose agents have different action
counts must sample, plan, save and load like the rest, against dense references.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tesseract_mb import (
    MMDP,
    evaluate_policy,
    generate_mmdp,
    load_mmdp,
    policy_iteration,
    sample_transitions,
    save_mmdp,
    uniform_policy,
)
from tesseract_mb.cp import DenseSizeError, random_cp, to_dense
from tesseract_mb.estimators.registry import fit_model
from tesseract_mb.mmdp import import_dense
from tesseract_mb.policies import check_policy, deterministic_policy, random_policy
from tesseract_mb.theory import dense_model, dense_q_values

pytestmark = pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)


def _random_dense(rng: np.random.Generator, ns: int, counts: tuple[int, ...]) -> tuple:
    r = rng.random((ns, *counts))
    p = rng.random((ns, *counts, ns)) + 0.05
    return r, p / p.sum(axis=-1, keepdims=True)


# ---------------------------------------------------------------------- tensor layout
@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("structure", ["mixture", "independent"])
def test_from_dense_reproduces_generated_mmdps(n: int, structure: str) -> None:
    m = generate_mmdp(n, 4, 3, reward_rank=2, transition_rank=3, structure=structure, rng=n)
    r, p = dense_model(m)
    imp = import_dense(r, p, m.gamma)
    r2, p2 = dense_model(imp.mmdp)
    assert np.abs(r2 - r).max() <= 1e-12
    assert np.abs(p2 - p).max() <= 1e-12
    assert imp.conversion.layout == "tensor"
    assert imp.mmdp.structure == "imported"
    # the ranks found never exceed the generator's components, and are certified
    assert imp.conversion.reward_ranks.max() <= m.reward_weights.shape[1]
    assert imp.conversion.transition_ranks.max() <= m.transition_weights.shape[1]
    assert imp.conversion.certified_minimal
    assert imp.conversion.max_error <= 1e-12


def test_from_dense_is_exact_on_full_rank_random_models() -> None:
    rng = np.random.default_rng(0)
    r, p = _random_dense(rng, 3, (3, 4))
    imp = import_dense(r, p, 0.5)
    r2, p2 = dense_model(imp.mmdp)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(p2, p, atol=1e-12)
    assert imp.mmdp.action_shape == (3, 4)  # agents with different action counts
    # a 3 x 4 matrix has rank 3 and P(s) (3 x 4 x 3) rank at least 3: both certified
    assert imp.conversion.reward_ranks.tolist() == [3, 3, 3]
    assert (imp.conversion.transition_ranks >= imp.conversion.transition_lower_bounds).all()


def test_from_dense_finds_low_ranks_of_planted_tensors() -> None:
    rng = np.random.default_rng(1)
    shape = (5, 4, 6)
    rewards = []
    for _ in range(2):
        t = to_dense(random_cp(shape, 3, rng=rng, nonnegative=True))
        rewards.append(t / t.max())
    p = np.full((2, *shape, 2), 0.5)
    imp = import_dense(np.stack(rewards), p, 0.9)
    assert imp.conversion.reward_ranks.tolist() == [3, 3]
    assert imp.conversion.transition_ranks.tolist() == [1, 1]
    assert imp.conversion.certified_minimal


def test_from_dense_rejects_bad_arrays() -> None:
    r, p = np.full((2, 3, 3), 0.5), np.full((2, 3, 3, 2), 0.5)
    bad_p = p.copy()
    bad_p[1, 2, 0, 0] = 0.7
    with pytest.raises(ValueError, match=r"sum to one.*P\[1, 2, 0\] sums to 1.2"):
        MMDP.from_dense(r, bad_p, 0.9)
    neg = p.copy()
    neg[0, 0, 0] = [-0.5, 1.5]
    with pytest.raises(ValueError, match="negative"):
        MMDP.from_dense(r, neg, 0.9)
    nan_r = r.copy()
    nan_r[1, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"'rewards'.*finite; entry \(1, 1, 1\)"):
        MMDP.from_dense(nan_r, p, 0.9)
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\].*rescale_rewards"):
        MMDP.from_dense(r * 4, p, 0.9)
    with pytest.raises(ValueError, match="gamma"):
        MMDP.from_dense(r, p, 1.0)
    with pytest.raises(ValueError, match="could not read the layout"):
        MMDP.from_dense(r[:, :2], p, 0.9)
    with pytest.raises(ValueError, match="'action_counts'.*\\(3, 4\\)"):
        MMDP.from_dense(r, p, 0.9, action_counts=(3, 4), layout="tensor")
    with pytest.raises(TypeError, match="real array"):
        MMDP.from_dense(r.astype(str), p, 0.9)
    with pytest.raises(DenseSizeError):
        MMDP.from_dense(r, p, 0.9, max_entries=10)


def test_rescaled_rewards_keep_the_optimal_policy() -> None:
    rng = np.random.default_rng(2)
    r, p = _random_dense(rng, 3, (3, 3))
    raw = 10.0 * r - 4.0
    imp = import_dense(raw, p, 0.8, rescale_rewards=True)
    low, high = imp.conversion.reward_scale
    assert (low, high) == (pytest.approx(raw.min()), pytest.approx(raw.max()))
    np.testing.assert_allclose(dense_model(imp.mmdp)[0], (raw - low) / (high - low), atol=1e-12)
    ref = import_dense(r, p, 0.8)
    a = policy_iteration(imp.mmdp).actions
    b = policy_iteration(ref.mmdp).actions
    np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------- mdptoolbox layout
def _toolbox_problem(seed: int, counts: tuple[int, ...], ns: int) -> tuple:
    rng = np.random.default_rng(seed)
    n_joint = int(np.prod(counts))
    p = rng.random((n_joint, ns, ns)) + 0.01
    p /= p.sum(axis=2, keepdims=True)
    r = rng.random((ns, n_joint))
    return p, r


def test_mdptoolbox_layout_maps_the_flat_joint_action() -> None:
    p, r = _toolbox_problem(0, (2, 3), 4)
    m = MMDP.from_dense(r, p, 0.9, action_counts=(2, 3))
    assert m.action_shape == (2, 3)
    rr, pp = dense_model(m)
    for a in range(6):
        u = np.unravel_index(a, (2, 3))  # agent 0 varies slowest
        np.testing.assert_allclose(rr[(slice(None), *u)], r[:, a], atol=1e-12)
        np.testing.assert_allclose(pp[(slice(None), *u)], p[a], atol=1e-12)
    # R[a, s, s'] (expected over s') and a state-only reward R[s]
    r_ass = np.repeat(r.T[:, :, None], 4, axis=2)
    m2 = MMDP.from_dense(r_ass, p, 0.9, action_counts=(2, 3), layout="mdptoolbox")
    np.testing.assert_allclose(dense_model(m2)[0], rr, atol=1e-12)
    m3 = MMDP.from_dense(r[:, 0], list(p), 0.9, action_counts=(2, 3), layout="mdptoolbox")
    assert np.allclose(dense_model(m3)[0], r[:, 0].reshape(4, 1, 1))
    with pytest.raises(ValueError, match="give the agents' 'action_counts'"):
        MMDP.from_dense(r, p, 0.9, layout="mdptoolbox")
    with pytest.raises(ValueError, match=r"A = prod\(action_counts\) = 4"):
        MMDP.from_dense(r, p, 0.9, action_counts=(2, 2), layout="mdptoolbox")


def test_ambiguous_layout_asks_for_it() -> None:
    p, r = _toolbox_problem(1, (3,), 3)  # one agent with 3 actions and 3 states
    with pytest.raises(ValueError, match="fit both layouts"):
        MMDP.from_dense(r, p, 0.9, action_counts=(3,))
    assert MMDP.from_dense(r, p, 0.9, action_counts=(3,), layout="mdptoolbox").n_states == 3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_imported_mdptoolbox_model_plans_like_mdptoolbox(seed: int) -> None:
    mdp = pytest.importorskip("hiive.mdptoolbox.mdp")
    counts = (2, 3)
    p, r = _toolbox_problem(seed, counts, 5)
    ref = mdp.PolicyIteration(p, r, 0.9)
    ref.run()
    m = MMDP.from_dense(r, p, 0.9, action_counts=counts)
    res = policy_iteration(m)
    flat = np.ravel_multi_index(tuple(res.actions.T), counts)
    np.testing.assert_array_equal(flat, np.asarray(ref.policy))
    np.testing.assert_allclose(res.evaluation.v, np.asarray(ref.V), rtol=1e-8)


# ---------------------------------------------------------------------- ragged action counts
@pytest.fixture(scope="module")
def ragged() -> MMDP:
    r, p = _random_dense(np.random.default_rng(5), 3, (2, 4, 3))
    return MMDP.from_dense(r, p, 0.7)


def test_padded_policies_are_checked(ragged: MMDP) -> None:
    pi = uniform_policy(3, 3, ragged.action_shape)
    assert pi.shape == (3, 3, 4)
    assert pi[0, 0].tolist() == [0.5, 0.5, 0.0, 0.0]
    check_policy(pi, action_counts=(2, 4, 3))
    bad = pi.copy()
    bad[1, 0] = [0.25, 0.25, 0.25, 0.25]
    with pytest.raises(ValueError, match=r"agent 0 \(2 actions\) probability 0.25 of action 2"):
        check_policy(bad, action_counts=(2, 4, 3))
    rp = random_policy(3, 3, (2, 4, 3), delta=0.1, rng=0)
    check_policy(rp, action_counts=(2, 4, 3))
    assert rp[:, 0, :2].min() >= 0.1
    det = deterministic_policy(np.array([[1, 3, 2]] * 3), (2, 4, 3))
    assert det[0, 0].tolist() == [0.0, 1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="n_actions"):
        deterministic_policy(np.array([[2, 0, 0]] * 3), (2, 4, 3))


def test_ragged_mmdp_samples_only_its_actions(ragged: MMDP) -> None:
    pi = uniform_policy(3, 3, ragged.action_shape)
    data = sample_transitions(ragged, pi, 20_000, rng=1)
    assert data.action_shape == (2, 4, 3)
    assert data.actions.max(axis=0).tolist() == [1, 3, 2]
    counts = np.bincount(data.actions[:, 0], minlength=2) / data.n_samples
    np.testing.assert_allclose(counts, [0.5, 0.5], atol=0.02)
    np.testing.assert_allclose(data.behaviour_prob, 1 / 24)


def test_ragged_mmdp_plans_like_the_dense_reference(ragged: MMDP) -> None:
    pi = random_policy(3, 3, ragged.action_shape, rng=2)
    ev = evaluate_policy(ragged, pi)
    ref = dense_q_values(ragged, pi)
    for s in range(3):
        np.testing.assert_allclose(to_dense(ev.q[s]), ref[s], rtol=1e-10)
    res = policy_iteration(ragged)
    q = dense_q_values(ragged, res.policy)
    for s in range(3):
        assert q[s][tuple(res.actions[s])] == pytest.approx(q[s].max(), rel=1e-10)


def test_ragged_mmdp_files_and_fits(tmp_path: Path, ragged: MMDP) -> None:
    back = load_mmdp(save_mmdp(ragged, tmp_path / "ragged.npz"))
    assert back.action_shape == (2, 4, 3)
    np.testing.assert_array_equal(dense_model(back)[1], dense_model(ragged)[1])
    data = sample_transitions(ragged, uniform_policy(3, 3, ragged.action_shape), 3000, rng=3)
    for method in ("tabular", "als", "rtpm"):
        model = fit_model(method, data, reward_rank=2, transition_rank=2, rng=4)
        assert tuple(model.action_shape) == (2, 4, 3), method
        evaluate_policy(model, uniform_policy(3, 3, (2, 4, 3)), gamma=0.7)
