"""Ranks chosen from data (estimators/ranks.py): the one-standard-error rule and select_rank."""

from __future__ import annotations

import numpy as np
import pytest

from tesseract_mb.cp import evaluate, random_cp
from tesseract_mb.estimators.als import fit_cp_als
from tesseract_mb.estimators.ranks import one_standard_error, select_rank


def test_one_standard_error_takes_the_smallest_rank_within_one_se_of_the_best() -> None:
    w = np.ones(400)
    rng = np.random.default_rng(0)
    common = rng.normal(0, 0.5, 400)  # the held-out noise every candidate sees
    own = {k: rng.normal(0, 0.02, 400) for k in range(1, 5)}  # each candidate's own
    own = {k: x - x.mean() for k, x in own.items()}  # mean zero: the gains are as planted

    def errors(means: dict[int, float]) -> dict[int, np.ndarray]:
        return {k: m + common + own[k] for k, m in means.items()}

    e = errors({1: 2.0, 2: 1.0, 3: 0.9995, 4: 0.999})
    choice = one_standard_error(list(e), list(e.values()), w)
    assert choice.best == 4
    assert choice.rank == 2  # 3 and 4 improve on 2 by less than the paired standard error
    # A gain of 0.02 is below the unpaired standard error (0.5 / sqrt(400) = 0.025) but
    # about 14 paired ones: the common noise cancels in the difference, so it is taken.
    e = errors({1: 2.0, 2: 1.0, 3: 0.98, 4: 0.98})
    choice = one_standard_error(list(e), list(e.values()), w)
    assert choice.standard_errors[1] < 0.1 * 0.025 < 0.02
    assert one_standard_error(list(e), list(e.values()), w).rank == 3
    # order of the candidates does not matter
    keys = [4, 1, 3, 2]
    assert one_standard_error(keys, [e[k] for k in keys], w).rank == 3


def test_exact_candidates_tie_and_the_smallest_wins() -> None:
    # Two candidates interpolate noise-free entries to rounding error (rank 8 and the
    # over-parameterised rank 9): the differences are rounding noise, so rank 8 is chosen;
    # without the scale floor the rule would follow the noise to rank 9.
    w = np.ones(50)
    rng = np.random.default_rng(0)
    errors = {
        7: 1e-4 * (1.0 + rng.random(50)),
        8: 1e-13 * rng.random(50),
        9: 1e-14 * rng.random(50),
    }
    ranks, per_entry = list(errors), list(errors.values())
    assert one_standard_error(ranks, per_entry, w).rank == 9
    assert one_standard_error(ranks, per_entry, w, scale=0.02).rank == 8
    # A real improvement (rank 8 off by 1e-6 of the scale, above the floor) is still seen.
    errors[8] = 1e-6 * 0.02 * (1.0 + rng.random(50))
    assert one_standard_error(ranks, list(errors.values()), w, scale=0.02).rank == 9


def test_an_exact_best_decides_against_a_heavy_tailed_miss() -> None:
    # Measured in Algorithm 1 (tests/test_algorithm.py): a rank-7 fit of noise-free entries
    # near-exact on most of them and off on a few, an exact rank-8 fit; the behaviour
    # policy's greedy joint action holds most of the samples, so the effective sample size
    # is small. The paired standard error of rank 7's difference is then its own
    # heavy-tailed spread, above its mean, and the rule alone takes rank 7; an exact best
    # admits only exact ties.
    w = np.ones(400)
    w[0] = 300.0  # the greedy joint action
    rng = np.random.default_rng(1)
    miss = 1e-8 * rng.random(400)
    miss[1:4] = 1e-2 * (1.0 + rng.random(3))  # three entries missed badly
    errors = {7: miss, 8: 1e-14 * rng.random(400), 9: 1e-14 * rng.random(400)}
    ranks, per_entry = list(errors), list(errors.values())
    plain = one_standard_error(ranks, per_entry, w)  # no scale: the standard-error rule
    assert plain.rank == 7
    assert plain.errors[0] - plain.errors[1] <= plain.standard_errors[0]
    assert one_standard_error(ranks, per_entry, w, scale=0.05).rank == 8
    # Not exact (held-out noise): the standard-error rule applies as before.
    noisy = {k: e + 1e-3 * (1.0 + rng.random(400)) for k, e in errors.items()}
    assert one_standard_error(list(noisy), list(noisy.values()), w, scale=0.05).rank == 7


def _fit(coords, values, counts, rank, rng):
    if rank == 0:
        from tesseract_mb.cp import CPTensor

        mean = float(counts @ values / counts.sum())
        return CPTensor((np.array([mean]), [np.ones((10, 1))] * 4))
    return fit_cp_als(coords, values, (10,) * 4, rank, counts=counts, n_restarts=2, rng=rng).cp


def _predict(cp, coords):
    return evaluate(cp, coords)[:, None]


@pytest.mark.filterwarnings("ignore::tesseract_mb.estimators.als.ConvergenceWarning")
@pytest.mark.parametrize("true_rank", [1, 2, 3])
def test_select_rank_finds_the_planted_rank(true_rank: int) -> None:
    rng = np.random.default_rng(true_rank)
    truth = random_cp((10,) * 4, true_rank, rng=rng, nonnegative=True)
    coords = np.unique(rng.integers(0, 10, size=(1500, 4)), axis=0)
    values = evaluate(truth, coords)
    values = values + 0.01 * values.std() * rng.standard_normal(values.shape)
    choice = select_rank(
        _fit,
        _predict,
        coords,
        values,
        np.ones(len(values)),
        range(5),
        holdout=0.2,
        rng=np.random.default_rng(5),
    )
    assert choice.rank == true_rank, choice
    assert choice.errors[0] > choice.errors[true_rank]  # the constant tensor is worse
    assert choice.summary()["rank"] == true_rank


@pytest.mark.filterwarnings("ignore::tesseract_mb.estimators.als.ConvergenceWarning")
def test_pure_noise_chooses_the_constant_tensor() -> None:
    rng = np.random.default_rng(3)
    coords = np.unique(rng.integers(0, 10, size=(800, 4)), axis=0)
    values = 0.5 + rng.standard_normal(coords.shape[0])
    choice = select_rank(
        _fit,
        _predict,
        coords,
        values,
        np.ones(len(values)),
        range(4),
        holdout=0.2,
        rng=np.random.default_rng(0),
    )
    assert choice.rank == 0


def test_too_few_entries_returns_the_largest_unscored() -> None:
    coords = np.array([[0, 0, 0, 0], [1, 1, 1, 1]])
    choice = select_rank(
        _fit,
        _predict,
        coords,
        np.array([1.0, 2.0]),
        np.ones(2),
        [0, 1, 2],
        holdout=0.2,
        rng=np.random.default_rng(0),
    )
    assert choice.rank == 2
    assert np.all(np.isnan(choice.errors))


@pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)
def test_estimate_model_auto_ranks_are_reported_and_fit_as_well() -> None:
    from tesseract_mb import generate_mmdp, model_errors, sample_transitions, uniform_policy
    from tesseract_mb.estimators import estimate_model

    m = generate_mmdp(4, 6, 2, reward_rank=3, transition_rank=2, rng=3)
    data = sample_transitions(m, uniform_policy(2, 4, 6), 20_000, rng=1)
    auto = estimate_model(data, reward_rank="auto", transition_rank="auto", rng=0)
    given = estimate_model(data, reward_rank=3, transition_rank=2, rng=0)
    d = auto.diagnostics
    assert d.reward_ranks.shape == (2,)
    assert np.all((d.reward_ranks >= 0) & (d.reward_ranks <= 6))
    assert auto.reward_rank == max(1, int(d.reward_ranks.max()))
    assert auto.transition_rank == int(d.transition_ranks.max())
    e_auto, e_given = model_errors(m, auto), model_errors(m, given)
    assert e_auto.reward_relative < 1.5 * e_given.reward_relative
    assert e_auto.transition_relative < 1.5 * e_given.transition_relative
    with pytest.raises(ValueError, match="'auto' together"):
        estimate_model(data, reward_rank="auto", transition_rank=2)
    with pytest.raises(ValueError, match="method='als' only"):
        estimate_model(data, reward_rank="auto", transition_rank="auto", method="als-mom")


@pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)
def test_cli_fit_with_auto_ranks(tmp_path, capsys) -> None:
    from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    from tesseract_mb.cli import main
    from tesseract_mb.estimators.files import load_model
    from tesseract_mb.logs import write_transitions

    m = generate_mmdp(4, 6, 2, rng=0)
    write_transitions(
        sample_transitions(m, uniform_policy(2, 4, 6), 5000, rng=1), tmp_path / "l.csv"
    )
    out = tmp_path / "m.npz"
    args = ["fit", "--data", str(tmp_path / "l.csv"), "--output", str(out)]
    assert main([*args, "--reward-rank", "auto", "--transition-rank", "auto"]) == 0
    assert "ranks chosen per state" in capsys.readouterr().out
    model = load_model(out)
    assert model.reward_rank >= 1
    out.unlink()
    assert main([*args, "--reward-rank", "auto", "--transition-rank", "2"]) == 2
    assert "go together" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit) as info:
        main([*args, "--reward-rank", "two"])
    assert info.value.code == 2
    assert "int >= 1 or 'auto'" in capsys.readouterr().err


@pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)
@pytest.mark.parametrize("seed", [1, 6])
def test_auto_ranks_refit_every_chosen_candidate_at_its_ridge(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With ranks "auto" the refit on all entries never chooses a ridge again, also when the
    winning candidate's own ridge path chose the constant tensor at rank >= 2 (seeds 1 and
    6: scarce Bernoulli rewards); such a state is fitted and reported as the constant."""
    from tesseract_mb import generate_mmdp, sample_transitions
    from tesseract_mb.estimators import _state_fits, estimate_model

    def second_path(*args: object, **kwargs: object) -> None:
        raise AssertionError("the refit ran a second ridge path")

    monkeypatch.setattr(_state_fits, "fit_cp_als_cv", second_path)
    m = generate_mmdp(3, 4, 3, reward_rank=2, transition_rank=2, rng=seed)
    data = sample_transitions(m, np.full((3, 3, 4), 0.25), 300, reward_noise="bernoulli", rng=seed)
    fit = estimate_model(data, reward_rank="auto", transition_rank="auto", max_rank=4, rng=seed)
    d = fit.diagnostics
    for s in range(3):
        if not np.isfinite(d.reward_ridges[s]):  # the constant tensor
            assert d.reward_ranks[s] == 1
            assert fit.rewards[s].weights.shape == (1,)
    assert not np.all(np.isfinite(d.reward_ridges)), "no constant state: the case is not met"
