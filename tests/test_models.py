"""The Model protocol, the estimator registry, fitted-model files and held-out metrics.

Every estimator's output is a `Model`: its CP tensors, batched evaluation and planning are
checked against dense references; the registry is the one door to the estimators; fitted
models survive a save / load bit for bit; held-out metrics equal a hand computation.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tesseract_mb import (
    MMDP,
    evaluate_policy,
    generate_mmdp,
    model_errors,
    policy_iteration,
    random_policy,
    sample_transitions,
    uniform_policy,
)
from tesseract_mb.cp import to_dense
from tesseract_mb.estimators.files import (
    MODEL_FORMAT_VERSION,
    load_model,
    read_model_metadata,
    save_model,
)
from tesseract_mb.estimators.heldout import (
    PROB_FLOOR,
    heldout_metrics,
    heldout_report,
    split_holdout,
)
from tesseract_mb.estimators.registry import (
    ESTIMATORS,
    estimator_names,
    fit_model,
    get_estimator,
)
from tesseract_mb.planning import PlanningModel
from tesseract_mb.protocols import Model
from tesseract_mb.sampling import Dataset, save_dataset
from tesseract_mb.theory import dense_model, dense_q_values

pytestmark = pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)


@pytest.fixture(scope="module")
def problem() -> tuple[MMDP, Dataset]:
    m = generate_mmdp(3, 3, 2, reward_rank=2, transition_rank=2, rng=0)
    data = sample_transitions(m, random_policy(2, 3, 3, delta=0.1, rng=1), 3000, rng=2)
    return m, data


@pytest.fixture(scope="module")
def fitted(problem: tuple[MMDP, Dataset]) -> dict[str, Model]:
    _, data = problem
    return {
        name: fit_model(name, data, reward_rank=2, transition_rank=2, gamma=0.8, rng=3)
        for name in ESTIMATORS
    }


# ---------------------------------------------------------------------- the protocol
def test_every_estimator_returns_a_model(fitted: dict[str, Model]) -> None:
    assert set(fitted) == {"tabular", "rtpm", "als", "als-mom", "square-deal"}
    for name, model in fitted.items():
        assert isinstance(model, Model), name
        assert model.n_states == 2, name
        assert tuple(model.action_shape) == (3, 3, 3), name
        assert model.gamma == 0.8, name
        assert getattr(model, "method", None) == name


def test_the_truth_and_planning_view_are_models(problem: tuple[MMDP, Dataset]) -> None:
    m, _ = problem
    assert isinstance(m, Model)
    pm = PlanningModel(tuple(m.rewards), tuple(m.transitions), 0.5)
    assert isinstance(pm, Model)
    st = np.array([0, 1, 1])
    ac = np.array([[0, 1, 2], [2, 2, 0], [1, 0, 1]])
    np.testing.assert_allclose(pm.reward_at(st, ac), m.reward_at(st, ac), rtol=1e-13)
    np.testing.assert_allclose(pm.next_state_probs(st, ac), m.next_state_probs(st, ac), rtol=1e-13)


def test_batched_evaluation_equals_the_dense_tensors(
    problem: tuple[MMDP, Dataset], fitted: dict[str, Model]
) -> None:
    _, data = problem
    rng = np.random.default_rng(4)
    st = rng.integers(0, 2, size=200)
    ac = rng.integers(0, 3, size=(200, 3))
    for name, model in fitted.items():
        r = np.stack([to_dense(x) for x in model.rewards])
        p = np.stack([to_dense(x) for x in model.transitions])
        np.testing.assert_allclose(
            model.reward_at(st, ac), r[(st, *ac.T)], rtol=1e-9, atol=1e-12, err_msg=name
        )
        np.testing.assert_allclose(
            model.next_state_probs(st, ac), p[(st, *ac.T)], rtol=1e-9, atol=1e-12, err_msg=name
        )


def test_cp_forms_of_tabular_and_convex_models_are_exact(fitted: dict[str, Model]) -> None:
    tab = fitted["tabular"]
    for s in range(2):
        np.testing.assert_allclose(
            to_dense(tab.rewards[s]), tab.reward_tables[s].to_dense(), atol=1e-15
        )
        np.testing.assert_allclose(
            to_dense(tab.transitions[s]), tab.transition_tables[s].to_dense(), atol=1e-15
        )
        # one component per observed joint action, plus the fill
        assert tab.rewards[s].weights.shape[0] == 1 + tab.reward_tables[s].nnz
    sd = fitted["square-deal"]
    for s in range(2):
        dense_r = sd.reward_fits[s].to_tensor()
        assert np.abs(to_dense(sd.rewards[s]) - dense_r).max() <= 1e-12 * np.abs(dense_r).max()
        dense_p = np.stack([f.to_tensor() for f in sd.transition_fits[s].slices], axis=-1)
        err = np.abs(to_dense(sd.transitions[s]) - dense_p).max()
        assert err <= 1e-12 * np.abs(dense_p).max()


@pytest.mark.parametrize("name", ["tabular", "als", "rtpm", "square-deal"])
def test_every_model_plans_like_its_dense_reference(
    name: str, problem: tuple[MMDP, Dataset], fitted: dict[str, Model]
) -> None:
    model = fitted[name]
    pi = random_policy(2, 3, 3, rng=5)
    ev = evaluate_policy(model, pi)  # gamma from the model
    ref = dense_q_values(model, pi, gamma=0.8, normalise=False)
    for s in range(2):
        np.testing.assert_allclose(to_dense(ev.q[s]), ref[s], rtol=1e-8, atol=1e-10)
    res = policy_iteration(model)
    # the greedy joint action of Q^pi of the final policy is the policy itself
    q = dense_q_values(model, res.policy, gamma=0.8)
    for s in range(2):
        assert np.isclose(q[s][tuple(res.actions[s])], q[s].max(), rtol=1e-9), (name, s)
    # and its value is the optimum of the dense model, by value iteration over joint actions
    r, p = dense_model(model)
    r, p = r.reshape(2, -1), p.reshape(2, -1, 2)
    v = np.zeros(2)
    for _ in range(400):
        v = (r + 0.8 * p @ v).max(axis=1)
    np.testing.assert_allclose(res.evaluation.v, v, rtol=1e-8, atol=1e-10)


def test_model_errors_use_the_native_tables(
    problem: tuple[MMDP, Dataset], fitted: dict[str, Model]
) -> None:
    m, _ = problem
    for name, model in fitted.items():
        err = model_errors(m, model)
        r_true, p_true = dense_model(m)
        r_hat, p_hat = dense_model(model)
        exact = math.sqrt(float(((r_hat - r_true) ** 2).sum()))
        assert err.reward_error == pytest.approx(exact, rel=1e-7), name
        assert err.transition_error == pytest.approx(
            math.sqrt(float(((p_hat - p_true) ** 2).sum())), rel=1e-7
        ), name


# ---------------------------------------------------------------------- registry
def test_registry_lists_each_method_once_with_its_options() -> None:
    assert estimator_names() == tuple(ESTIMATORS)
    assert set(estimator_names(uses_ranks=False)) == {"tabular", "square-deal"}
    assert estimator_names(dense=True) == ("square-deal",)
    assert get_estimator("rtpm").needs_behaviour_prob
    assert ESTIMATORS["als-mom"].defaults()["n_folds"] == 5
    flags = [o.flag for e in ESTIMATORS.values() for o in e.options]
    names = {o.flag: o.name for e in ESTIMATORS.values() for o in e.options}
    assert len(set(flags)) == len(names)  # one flag, one option


def test_fit_model_forwards_options_and_rejects_foreign_ones(
    problem: tuple[MMDP, Dataset],
) -> None:
    _, data = problem
    mean_fill = fit_model("tabular", data, reward_fill="mean")
    zero_fill = fit_model("tabular", data)
    assert mean_fill.reward_tables[0].fill[0] > 0 == zero_fill.reward_tables[0].fill[0]
    with pytest.raises(TypeError, match=r"'als' has no option 'n_folds'.*'holdout'"):
        fit_model("als", data, reward_rank=2, transition_rank=2, n_folds=3)
    with pytest.raises(ValueError, match="'method' parameter of fit_model must be one of"):
        fit_model("pca", data)
    with pytest.raises(ValueError, match="needs 'reward_rank' and 'transition_rank'"):
        fit_model("als", data)
    a = fit_model("als-mom", data, reward_rank=2, transition_rank=2, n_folds=3, rng=1)
    b = fit_model("als-mom", data, reward_rank=2, transition_rank=2, n_folds=4, rng=1)
    assert not np.allclose(to_dense(a.rewards[0]), to_dense(b.rewards[0]))


def test_methods_that_need_behaviour_probabilities_say_so(
    problem: tuple[MMDP, Dataset],
) -> None:
    _, data = problem
    logged = Dataset.from_arrays(data.states, data.actions, data.rewards, data.next_states)
    assert not logged.has_behaviour_prob
    with pytest.raises(ValueError, match="'rtpm' needs the behaviour probabilities"):
        fit_model("rtpm", logged, reward_rank=2, transition_rank=2)
    assert "no behaviour probabilities" in (get_estimator("rtpm").skip_reason(logged) or "")
    assert get_estimator("rtpm").skip_reason(data) is None
    assert get_estimator("als").skip_reason(logged) is None
    reason = get_estimator("square-deal").skip_reason(data, {"max_entries": 10})
    assert reason is not None
    assert "square unfolding" in reason
    # ALS needs none, and fits the same model from the same transitions
    a = fit_model("als", logged, reward_rank=2, transition_rank=2, rng=7)
    b = fit_model("als", data, reward_rank=2, transition_rank=2, rng=7)
    for s in range(2):
        np.testing.assert_array_equal(to_dense(a.rewards[s]), to_dense(b.rewards[s]))


# ---------------------------------------------------------------------- files
def test_every_model_survives_save_and_load(
    tmp_path: Path, problem: tuple[MMDP, Dataset], fitted: dict[str, Model]
) -> None:
    m, data = problem
    for name, model in fitted.items():
        path = save_model(model, tmp_path / f"{name}.npz", n_samples=data.n_samples, seed=3)
        back = load_model(path)
        assert type(back) is type(model)
        assert back.gamma == 0.8
        pairs = zip(
            (*model.rewards, *model.transitions), (*back.rewards, *back.transitions), strict=True
        )
        for a, b in pairs:
            np.testing.assert_array_equal(to_dense(a), to_dense(b))
        assert model_errors(m, back).summary() == model_errors(m, model).summary()
        meta = read_model_metadata(path)
        assert (meta["method"], meta["n_samples"], meta["seed"]) == (name, 3000, 3)
        assert meta["package_version"]
    cp = load_model(tmp_path / "als.npz")
    np.testing.assert_array_equal(cp.diagnostics.row_sum_rms, fitted["als"].diagnostics.row_sum_rms)


def test_load_model_reads_mmdp_files_too(tmp_path: Path, problem: tuple[MMDP, Dataset]) -> None:
    from tesseract_mb import save_mmdp

    m, _ = problem
    back = load_model(save_mmdp(m, tmp_path / "m.npz"))
    assert isinstance(back, MMDP)
    assert back.gamma == m.gamma


def test_bad_model_files_are_clear_errors(
    tmp_path: Path, problem: tuple[MMDP, Dataset], fitted: dict[str, Model]
) -> None:
    _, data = problem
    good = save_model(fitted["als"], tmp_path / "good.npz")
    raw = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a tesseract-mb model file"):
        load_model(tmp_path / "cut.npz")
    with np.load(good, allow_pickle=False) as z:
        fields = {k: z[k] for k in z.files}
    np.savez(tmp_path / "v9.npz", **{**fields, "format_version": np.array(9)})
    with pytest.raises(ValueError, match=f"version 9.*reads version {MODEL_FORMAT_VERSION}"):
        load_model(tmp_path / "v9.npz")
    fields_missing = {k: v for k, v in fields.items() if k != "transition_1_factor_2"}
    np.savez(tmp_path / "miss.npz", **fields_missing)
    with pytest.raises(ValueError, match="'transition_1_factor_2' is missing"):
        load_model(tmp_path / "miss.npz")
    np.savez(tmp_path / "kind.npz", **{**fields, "kind": np.array("neural")})
    with pytest.raises(ValueError, match="unknown model kind 'neural'"):
        load_model(tmp_path / "kind.npz")
    np.savez(tmp_path / "nan.npz", **{**fields, "reward_0_weights": np.array([np.nan, 1.0])})
    with pytest.raises(ValueError, match="'reward_0_weights' contains NaN"):
        load_model(tmp_path / "nan.npz")
    save_dataset(data, tmp_path / "data.npz")
    with pytest.raises(ValueError, match="format tag 'tesseract-mb/dataset'"):
        load_model(tmp_path / "data.npz")
    with pytest.raises(ValueError, match="does not exist"):
        load_model(tmp_path / "none.npz")
    with pytest.raises(TypeError, match="save an MMDP with save_mmdp"):
        save_model(problem[0], tmp_path / "mmdp.npz")  # type: ignore[arg-type]
    assert zipfile.is_zipfile(good)


# ---------------------------------------------------------------------- held-out metrics
def test_heldout_metrics_equal_a_hand_computation() -> None:
    # Two states, one agent with two actions; the model is the truth of a tiny MMDP.
    m = MMDP.from_dense(
        np.array([[0.2, 0.9], [0.5, 0.5]]),
        np.array([[[0.7, 0.3], [0.1, 0.9]], [[0.5, 0.5], [0.0, 1.0]]]),
        0.5,
    )
    st = np.array([0, 0, 0, 1, 1])
    ac = np.array([[0], [0], [1], [1], [0]])
    rw = np.array([0.0, 1.0, 1.0, 0.5, 0.3])
    nx = np.array([0, 1, 1, 0, 1])
    test = Dataset.from_arrays(st, ac, rw, nx, n_states=2, n_actions=2)
    got = heldout_metrics(m, test, method="truth")
    r_hat = np.array([0.2, 0.2, 0.9, 0.5, 0.5])
    assert got.reward_rmse == pytest.approx(math.sqrt(np.mean((rw - r_hat) ** 2)), rel=1e-12)
    # P(1 | s=1, u=1) is 0 -> the row (0, 1) is clipped at the floor and renormalised
    p_next = [0.7, 0.3, 0.9, PROB_FLOOR / (1 + PROB_FLOOR), 0.5]
    assert got.next_state_loglik == pytest.approx(np.mean(np.log(p_next)), rel=1e-9)
    # TV per distinct (s, u): (0,0) twice with frequencies (1/2, 1/2) vs (0.7, 0.3): 0.2;
    # (0,1) once, s'=1 vs (0.1, 0.9): 0.1; (1,1) once, s'=0 vs (~0, ~1): ~1; (1,0) s'=1: 0.5
    tv = (2 * 0.2 + 0.1 + (1 - PROB_FLOOR / (1 + PROB_FLOOR)) + 0.5) / 5
    assert got.next_state_tv == pytest.approx(tv, rel=1e-9)
    assert got.clipped_fraction == pytest.approx(1 / 5)


def test_split_holdout_partitions_the_data(problem: tuple[MMDP, Dataset]) -> None:
    _, data = problem
    train, test = split_holdout(data, 0.1, rng=0)
    assert (train.n_samples, test.n_samples) == (2700, 300)
    both = np.sort(np.concatenate([train.rewards, test.rewards]))
    np.testing.assert_array_equal(both, np.sort(data.rewards))
    again = split_holdout(data, 0.1, rng=0)[1]
    np.testing.assert_array_equal(again.states, test.states)
    with pytest.raises(ValueError, match="both splits need at least one"):
        split_holdout(data.subset(np.arange(3)), 0.1)


def test_als_beats_tabular_on_heldout_rewards_of_a_low_rank_model() -> None:
    # The check: n = 5, |U| = 10, rank 2, 2 x 10^4 samples (10^5 joint actions).
    m = generate_mmdp(5, 10, 3, reward_rank=2, transition_rank=2, rng=0)
    data = sample_transitions(m, uniform_policy(3, 5, 10), 20_000, rng=1)
    rep = heldout_report(data, ["als"], reward_rank=2, transition_rank=2, rng=0)
    als, tab = rep.get("als"), rep.baseline
    assert tab.method == "baseline"
    assert als.reward_rmse < tab.reward_rmse, (als, tab)
    assert als.next_state_loglik > tab.next_state_loglik
    assert "als predicts held-out rewards better" in rep.comparison("als")
    # Bernoulli rewards: no model can go below the noise, sqrt(mean R(1 - R)) on the test set
    r = m.reward_at(data.states, data.actions)
    assert als.reward_rmse >= 0.9 * math.sqrt(float(np.mean(r * (1 - r))))


@pytest.mark.filterwarnings("ignore::tesseract_mb.estimators.als.ConvergenceWarning")
def test_als_structure_option_fits_joint_and_auto_and_round_trips(tmp_path: Path) -> None:
    m = generate_mmdp(3, 4, 6, structure="shared", rng=0)
    data = sample_transitions(m, uniform_policy(6, 3, 4), 3000, rng=1)
    kw = dict(reward_rank=2, transition_rank=2, rng=0, gamma=0.9)
    per_state = fit_model("als", data, **kw)
    joint = fit_model("als", data, structure="joint", **kw)
    auto = fit_model("als", data, structure="auto", **kw)
    assert per_state.method == "als"
    assert joint.method == "als-joint"
    # states that share factors: the joint fit is the better P-hat, and auto finds it
    err = {
        k: model_errors(m, v).transition_relative
        for k, v in (("per-state", per_state), ("joint", joint), ("auto", auto))
    }
    assert err["joint"] < err["per-state"], err
    assert auto.method.startswith("als-")
    path = save_model(joint, tmp_path / "joint.npz")
    back = load_model(path)
    assert back.method == "als-joint"
    np.testing.assert_array_equal(policy_iteration(back).actions, policy_iteration(joint).actions)
    with pytest.raises(ValueError, match="'structure'"):
        fit_model("als", data, structure="both", **kw)
