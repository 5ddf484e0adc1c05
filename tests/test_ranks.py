"""Ranks chosen from data (estimators/ranks.py): the one-standard-error rule and select_rank."""

from __future__ import annotations

import numpy as np
import pytest

from tesseract_mb.cp import evaluate, random_cp
from tesseract_mb.estimators.als import fit_cp_als
from tesseract_mb.estimators.ranks import one_standard_error, select_rank


def test_one_standard_error_takes_the_smallest_rank_within_one_se_of_the_best() -> None:
    w = np.ones(100)
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.1, 100)
    errors = {1: 2.0 + noise, 2: 1.0 + noise, 3: 0.998 + noise, 4: 0.996 + noise}
    choice = one_standard_error(list(errors), list(errors.values()), w)
    assert choice.best == 4
    assert choice.rank == 2  # 3 and 4 improve on 2 by less than the standard error
    # with a clear improvement at rank 3 it is taken
    errors[3] = 0.5 + noise
    errors[4] = 0.5 + noise
    assert one_standard_error(list(errors), list(errors.values()), w).rank == 3
    # order of the candidates does not matter
    keys = [4, 1, 3, 2]
    assert one_standard_error(keys, [errors[k] for k in keys], w).rank == 3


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
