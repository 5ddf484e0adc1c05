"""Median-of-means selection (ball and cluster rules), CP distances, and ALS+MoM models.

The robustness experiment at the end measures what median-of-means buys against gross reward
outliers under three contamination patterns (uniform, a burst in time, bad chains) and two
fold designs (contiguous blocks, whole chains); numbers are printed (run with ``-s``).
"""

from __future__ import annotations

import dataclasses
import itertools
import warnings
from typing import Any

import numpy as np
import pytest

from tesseract_mb import (
    Dataset,
    fit_tabular,
    generate_mmdp,
    model_errors,
    random_policy,
    sample_transitions,
)
from tesseract_mb.cp import CPTensor, distance, random_cp, to_dense
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.model import (
    FOLD_MODES,
    CPModel,
    _split_folds,
    estimate_model,
    row_sum_deviation,
)
from tesseract_mb.estimators.mom import (
    MOM_RULES,
    MoMSelection,
    pairwise_distances,
    select_median_of_means,
)

SHAPE = (4, 5, 3)


def fit_model(data: Dataset, **kw: Any) -> CPModel:
    """estimate_model, tolerating ConvergenceWarning: its final ALS refits may stop at their
    (fixed) max_iter on slowly converging problems, which the CLI ignores too; any other
    warning (InsufficientDataWarning in particular) still fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return estimate_model(data, **kw)


def perturbed(truth: CPTensor, radius: float, rng: np.random.Generator) -> CPTensor:
    """truth + a rank-1 tensor of Frobenius norm exactly ``radius``."""
    vecs = [rng.standard_normal(s) for s in SHAPE]
    scale = radius / np.prod([np.linalg.norm(v) for v in vecs])
    return CPTensor(
        (
            np.concatenate([truth.weights, [scale]]),
            [np.column_stack([f, v]) for f, v in zip(truth.factors, vecs, strict=True)],
        )
    )


def padded(cp: CPTensor, rank: int) -> CPTensor:
    """The same tensor with zero-weight components appended (so all estimates share a rank)."""
    extra = rank - cp.weights.shape[0]
    return CPTensor(
        (
            np.concatenate([cp.weights, np.zeros(extra)]),
            [np.column_stack([f, np.ones((f.shape[0], extra))]) for f in cp.factors],
        )
    )


@pytest.fixture
def truth() -> CPTensor:
    return random_cp(SHAPE, 2, rng=np.random.default_rng(0))


# ---------------------------------------------------------------------- pairwise distances
def test_pairwise_distances_equal_dense(truth: CPTensor) -> None:
    rng = np.random.default_rng(1)
    ests = [perturbed(truth, r, rng) for r in (0.1, 0.5, 2.0, 7.0)] + [truth]
    d = pairwise_distances(ests)
    dense = [to_dense(e) for e in ests]
    want = np.array([[np.linalg.norm(a - b) for b in dense] for a in dense])
    assert d.shape == (5, 5)
    np.testing.assert_array_equal(d, d.T)
    np.testing.assert_array_equal(np.diag(d), 0.0)
    scale = max(np.linalg.norm(x) for x in dense)
    np.testing.assert_allclose(d, want, rtol=1e-6, atol=1e-7 * scale)
    # The perturbations have exactly the requested norms.
    np.testing.assert_allclose(d[4, :4], [0.1, 0.5, 2.0, 7.0], rtol=1e-6)


def test_pairwise_distances_of_one_and_none() -> None:
    assert pairwise_distances([]).shape == (0, 0)
    one = pairwise_distances([random_cp(SHAPE, 1, rng=np.random.default_rng(0))])
    np.testing.assert_array_equal(one, [[0.0]])


# ---------------------------------------------------------------------- ball rule
def planted_estimates(
    truth: CPTensor, n_good: int, n_bad: int, eps: float, seed: int, *, bad_cluster: bool
) -> tuple[list[CPTensor], list[bool]]:
    """``n_good`` estimates within eps of the truth, ``n_bad`` far away, shuffled."""
    rng = np.random.default_rng(seed)
    good = [perturbed(truth, eps * rng.uniform(0.1, 1.0), rng) for _ in range(n_good)]
    if bad_cluster:  # the adversary agrees with itself: a tight cluster 20 eps away
        centre = perturbed(truth, 20 * eps, rng)
        bad = [perturbed(centre, 0.01 * eps, rng) for _ in range(n_bad)]
    else:
        bad = [perturbed(truth, eps * rng.uniform(10, 50), rng) for _ in range(n_bad)]
    ests = good + bad
    rank = max(e.weights.shape[0] for e in ests)
    ests = [padded(e, rank) for e in ests]
    order = rng.permutation(len(ests))
    is_good = [i < n_good for i in order]
    return [ests[i] for i in order], is_good


@pytest.mark.parametrize("bad_cluster", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_ball_rule_picks_a_good_estimate(truth: CPTensor, seed: int, bad_cluster: bool) -> None:
    eps = 0.3
    ests, is_good = planted_estimates(truth, 5, 2, eps, seed, bad_cluster=bad_cluster)
    sel = select_median_of_means(ests)
    assert isinstance(sel, MoMSelection)
    assert sel.rule == "ball"
    assert is_good[sel.index], f"ball rule picked a far estimate (index {sel.index})"
    assert distance(ests[sel.index], truth) <= 3 * eps
    # r_m = distance to the (floor(M/2) + 1)-th closest estimate, itself included.
    d = pairwise_distances(ests)
    np.testing.assert_allclose(sel.distances, d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sel.scores, np.sort(d, axis=1)[:, len(ests) // 2], rtol=0)
    assert sel.scores[sel.index] == sel.scores.min()


@pytest.mark.parametrize("seed", range(20))
def test_ball_rule_guarantee_with_a_bare_majority(truth: CPTensor, seed: int) -> None:
    """4 of 7 within eps (the adversary's 3 agree with each other): output within 3 eps."""
    eps = 1.0
    ests, _ = planted_estimates(truth, 4, 3, eps, seed, bad_cluster=True)
    sel = select_median_of_means(ests)
    assert distance(ests[sel.index], truth) <= 3 * eps


def test_ball_rule_minority_cannot_win(truth: CPTensor) -> None:
    """Control: with the adversary in the majority, the ball rule follows it."""
    ests, is_good = planted_estimates(truth, 3, 4, 0.3, 0, bad_cluster=True)
    assert not is_good[select_median_of_means(ests).index]


# ---------------------------------------------------------------------- cluster rule
@pytest.mark.parametrize("seed", range(4))
def test_cluster_rule_picks_the_largest_cluster(truth: CPTensor, seed: int) -> None:
    eps = 0.9
    rng = np.random.default_rng(seed)
    # Clusters of sizes 4, 2 and 1, each of diameter < 2 eps / 3, far apart.
    centres = [truth, perturbed(truth, 10.0, rng), perturbed(truth, 20.0, rng)]
    sizes = (4, 2, 1)
    ests, label = [], []
    for c, (centre, size) in enumerate(zip(centres, sizes, strict=True)):
        for _ in range(size):
            ests.append(perturbed(centre, eps / 3.5, rng))
            label.append(c)
    rank = max(e.weights.shape[0] for e in ests)
    order = rng.permutation(len(ests))
    ests = [padded(ests[i], rank) for i in order]
    label = [label[i] for i in order]
    sel = select_median_of_means(ests, rule="cluster", eps=eps)
    assert sel.rule == "cluster"
    assert sel.eps == eps
    assert label[sel.index] == 0, f"picked cluster {label[sel.index]}, not the largest"
    # Scores: neighbours within 2 eps / 3, itself included = the size of its own cluster.
    np.testing.assert_array_equal(sel.scores, [sizes[c] for c in label])


def test_cluster_rule_with_large_eps_sees_one_cluster(truth: CPTensor) -> None:
    ests, _ = planted_estimates(truth, 3, 2, 0.1, 0, bad_cluster=False)
    sel = select_median_of_means(ests, rule="cluster", eps=1e6)
    np.testing.assert_array_equal(sel.scores, 5.0)
    assert sel.index == 0  # ties go to the first


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kw", "error", "match"),
    [
        ({"rule": "cluster"}, ValueError, "'eps'"),
        ({"rule": "cluster", "eps": 0.0}, ValueError, "'eps' parameter of select_median_of_means"),
        ({"rule": "cluster", "eps": -1.0}, ValueError, "'eps'"),
        ({"rule": "cluster", "eps": np.inf}, ValueError, "'eps'"),
        ({"rule": "cluster", "eps": "1"}, TypeError, "'eps'"),
        ({"rule": "median"}, ValueError, "'rule' parameter of select_median_of_means"),
        ({"rule": None}, ValueError, "'rule'"),
    ],
)
def test_select_bad_input(truth: CPTensor, kw: dict[str, Any], error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        select_median_of_means([truth, truth], **kw)


def test_select_needs_an_estimate() -> None:
    with pytest.raises(ValueError, match="at least one estimate"):
        select_median_of_means([])


@pytest.mark.parametrize("rule", MOM_RULES)
def test_single_estimate(truth: CPTensor, rule: str) -> None:
    sel = select_median_of_means([truth], rule=rule, eps=1.0)
    assert sel.index == 0


def test_shapes_must_agree(truth: CPTensor) -> None:
    other = random_cp((4, 5, 4), 2, rng=np.random.default_rng(3))
    with pytest.raises(ValueError, match="different shapes"):
        select_median_of_means([truth, other])


# ---------------------------------------------------------------------- estimate_model(als-mom)
@pytest.fixture(scope="module")
def mom_problem() -> dict[str, Any]:
    m = generate_mmdp(3, 5, 2, rng=0)
    pi = random_policy(2, 3, 5, delta=0.1, rng=1)
    data = sample_transitions(m, pi, 8000, n_chains=100, rng=2)
    return {"mmdp": m, "data": data}


@pytest.mark.parametrize(("rule", "eps"), [("ball", None), ("cluster", 2.0)])
def test_estimate_model_als_mom_runs_and_is_near_the_truth(
    mom_problem: dict[str, Any], rule: str, eps: float | None
) -> None:
    m, data = mom_problem["mmdp"], mom_problem["data"]
    est = fit_model(
        data,
        reward_rank=m.reward_rank,
        transition_rank=m.transition_rank,
        method="als-mom",
        rule=rule,
        eps=eps,
        rng=3,
    )
    assert isinstance(est, CPModel)
    assert est.method == "als-mom"
    err = model_errors(m, est)
    tab = model_errors(m, fit_tabular(data))
    # Measured (ball and cluster alike): reward 0.19, transition 0.073; plain ALS 0.079 /
    # 0.078; tabular 0.24 / 0.25. Each fold has 1/5 of the samples, so the selected fold fit
    # is ~2.4x less accurate than plain ALS on all the data (for rewards).
    assert err.reward_relative < 0.3, f"ALS+MoM reward error {err.reward_relative:.3f}"
    assert err.transition_relative < 0.12, f"ALS+MoM transition error {err.transition_relative}"
    assert err.reward_relative < tab.reward_relative
    assert err.transition_relative < 0.5 * tab.transition_relative
    for p in est.transitions:
        assert row_sum_deviation(p) < 1e-10
    assert np.all(est.diagnostics.row_sum_rms < 1e-10)
    assert est.diagnostics.fallback_states == ()


@pytest.mark.parametrize("mode", FOLD_MODES)
def test_folds_partition_the_samples(mode: str) -> None:
    m = generate_mmdp(2, 3, 2, rng=0)
    d = sample_transitions(m, random_policy(2, 2, 3, delta=0.1, rng=1), 1003, n_chains=20, rng=2)
    folds = _split_folds(d, 5, mode, np.random.default_rng(3))
    sizes = [f.n_samples for f in folds]
    assert sum(sizes) == d.n_samples, sizes
    assert min(sizes) >= 150, sizes
    # Every sample lands in exactly one fold: the folds' rewards and next states add up.
    assert np.isclose(sum(f.rewards.sum() for f in folds), d.rewards.sum())
    assert sum(np.bincount(f.next_states, minlength=2) for f in folds).tolist() == (
        np.bincount(d.next_states, minlength=2).tolist()
    )
    if mode == "contiguous":  # blocks of the recording order
        np.testing.assert_array_equal(np.concatenate([f.rewards for f in folds]), d.rewards)
    if mode == "chains":  # whole chains, 4 per fold, in order
        for i, f in enumerate(folds):
            assert set(np.unique(f.chain).tolist()) == set(range(4 * i, 4 * i + 4)), i


def test_chain_folds_need_enough_chains() -> None:
    m = generate_mmdp(2, 3, 2, rng=0)
    d = sample_transitions(m, random_policy(2, 2, 3, delta=0.1, rng=1), 500, n_chains=3, rng=2)
    with pytest.raises(ValueError, match="fold_mode='chains' needs at least n_folds=5 chains"):
        estimate_model(d, reward_rank=1, transition_rank=2, method="als-mom", fold_mode="chains")


def test_estimate_model_als_mom_is_deterministic(mom_problem: dict[str, Any]) -> None:
    m, data = mom_problem["mmdp"], mom_problem["data"]
    kw = {"reward_rank": 2, "transition_rank": 2, "method": "als-mom", "rng": 9}
    a, b = fit_model(data, **kw), fit_model(data, **kw)
    for x, y in itertools.chain(
        zip(a.rewards, b.rewards, strict=True), zip(a.transitions, b.transitions, strict=True)
    ):
        np.testing.assert_array_equal(x.weights, y.weights)
        for fx, fy in zip(x.factors, y.factors, strict=True):
            np.testing.assert_array_equal(fx, fy)
    assert m.n_states == len(a.rewards)


# ---------------------------------------------------------------------- robustness experiment
OUTLIER = 20.0


def with_rewards(d: Dataset, rewards: np.ndarray) -> Dataset:
    """A copy of ``d`` with other observed rewards (same states, actions, policies)."""
    return dataclasses.replace(d, rewards=rewards, reward_noise="none")


PATTERNS = ("clean", "random", "burst", "chains")
MOM_VARIANTS = (
    ("als", {}),
    ("mom-contig", {"fold_mode": "contiguous"}),
    ("mom-chains", {"fold_mode": "chains"}),
)


def outlier_experiment(sizes: tuple[int, ...], seeds: range) -> list[dict[str, Any]]:
    """Relative reward errors, clean and with 5 % of the rewards replaced by 20.

    Contamination patterns, each 5 % of the samples: "random", uniformly over the samples;
    "burst", a contiguous 5 % of the recording order (a faulty sensor for a while; the
    recording is time-major, so every chain is hit); "chains", every sample of 5 of the 100
    chains (a faulty logger).
    """
    rows = []
    for size, seed in itertools.product(sizes, seeds):
        m = generate_mmdp(3, 5, 2, rng=seed)
        k1, k2 = m.reward_rank, m.transition_rank
        pi = random_policy(2, 3, 5, delta=0.1, rng=seed + 1)
        d = sample_transitions(m, pi, size, n_chains=100, rng=seed + 2)
        rng = np.random.default_rng(seed + 3)
        bad = {
            "clean": np.zeros(size, dtype=bool),
            "random": np.isin(np.arange(size), rng.choice(size, size // 20, replace=False)),
            "burst": (np.arange(size) >= size // 2) & (np.arange(size) < size // 2 + size // 20),
            "chains": d.chain < 5,
        }
        row: dict[str, Any] = {"N": size, "seed": seed}
        for name in PATTERNS:
            assert abs(np.mean(bad[name]) - (0.0 if name == "clean" else 0.05)) < 1e-9
            data = with_rewards(d, np.where(bad[name], OUTLIER, d.rewards))
            for label, kw in MOM_VARIANTS:
                method = "als" if label == "als" else "als-mom"
                est = fit_model(
                    data, reward_rank=k1, transition_rank=k2, method=method, rng=4, **kw
                )
                row[f"{name}/{label}"] = model_errors(m, est).reward_relative
        row["tabular"] = model_errors(m, fit_tabular(d)).reward_relative
        rows.append(row)
    keys = [k for k in rows[0] if "/" in k]
    print("\nrelative reward error (n=3, |U|=5, |S|=2; outliers = 20 in 5 % of the rewards)")
    for r in rows:
        print(f"N={r['N']} seed={r['seed']} (clean tabular {r['tabular']:.3f})")
        for name in PATTERNS:
            cells = "  ".join(f"{lab} {r[f'{name}/{lab}']:.3f}" for lab, _ in MOM_VARIANTS)
            print(f"  {name:7s} {cells}")
    del keys
    return rows


def check_outlier_rows(rows: list[dict[str, Any]]) -> None:
    for r in rows:
        tag = f"N={r['N']}, seed={r['seed']}"
        for name in ("random", "burst", "chains"):
            # Plain ALS has no defence: every outlier enters the least squares.
            assert r[f"{name}/als"] > 2 * r["clean/als"], (tag, name)
        # The acceptance claim holds when the fold design keeps the corruption in a minority
        # of the folds: contiguous folds against a burst, chain folds against bad chains.
        assert r["burst/mom-contig"] <= 2 * r["clean/mom-contig"], tag
        assert r["chains/mom-chains"] <= 2 * r["clean/mom-chains"], tag
        # And it fails when the corruption reaches every fold: uniformly spread outliers
        # defeat every fold design; a burst defeats chain folds, bad chains contiguous ones.
        assert r["random/mom-contig"] > 2 * r["clean/mom-contig"], tag
        assert r["random/mom-chains"] > 2 * r["clean/mom-chains"], tag
        assert r["burst/mom-chains"] > 2 * r["clean/mom-chains"], tag
        assert r["chains/mom-contig"] > 2 * r["clean/mom-contig"], tag


def test_outlier_robustness_experiment() -> None:
    """N = 8000, one seed. Measured with ``-m slow`` (N = 8000 and 32000, 3 seeds each):

    relative reward error, clean -> contaminated (ratio range over the 6 runs):

    ============  ===================  ======================  =====================
    pattern       ALS                  ALS+MoM, contiguous     ALS+MoM, chain folds
    ============  ===================  ======================  =====================
    clean         0.035-0.097          0.054-0.196             0.067-0.168
    random        x19-x51              x11-x32 (fails)         x8.9-x26 (fails)
    burst         x19-x52              x0.85-x1.18 (holds)     x11-x29 (fails)
    chains        x19-x52              x7.6-x28 (fails)        x0.72-x1.19 (holds)
    ============  ===================  ======================  =====================

    So median-of-means keeps its error within 2x of its outlier-free error, while plain ALS
    degrades many-fold, exactly when the fold design confines the corruption to fewer than
    M/2 folds (contiguous folds for a burst, chain folds for bad chains). Outliers spread
    uniformly over the samples contaminate every fold alike and defeat it: that case needs
    a robust loss, not median-of-means.
    """
    check_outlier_rows(outlier_experiment((8000,), range(1)))


@pytest.mark.slow
def test_outlier_robustness_experiment_full() -> None:
    check_outlier_rows(outlier_experiment((8000, 32000), range(3)))
