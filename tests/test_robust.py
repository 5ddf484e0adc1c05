"""Huber CP completion by IRLS (estimators/robust.py) against least squares, with outliers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tesseract_mb import generate_mmdp, model_errors, sample_transitions, uniform_policy
from tesseract_mb.cp import evaluate, random_cp, relative_error
from tesseract_mb.estimators.als import ConvergenceWarning, fit_cp_als_cv
from tesseract_mb.estimators.model import REWARD_LOSSES, estimate_model
from tesseract_mb.estimators.registry import fit_model
from tesseract_mb.estimators.robust import fit_cp_huber, huber_weights
from tesseract_mb.sampling import Dataset

pytestmark = pytest.mark.filterwarnings("ignore::tesseract_mb.estimators.als.ConvergenceWarning")


def test_huber_weights() -> None:
    w = huber_weights([0.0, 0.5, -1.0, 4.0, -8.0], 1.0)
    np.testing.assert_allclose(w, [1.0, 1.0, 1.0, 0.25, 0.125])


def test_huber_beats_least_squares_under_gross_outliers() -> None:
    # 5 % of the entries off by +5 (the entries are ~0.1-1): least squares is pulled far
    # off; Huber down-weights them. Medians over four seeds (one seed fails for Huber too).
    huber, ls, found = [], [], []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        truth = random_cp((8, 8, 8), 2, rng=rng, nonnegative=True)
        coords = np.unique(rng.integers(0, 8, size=(450, 3)), axis=0)
        y = evaluate(truth, coords) + 0.01 * rng.standard_normal(len(coords))
        bad = rng.choice(len(y), len(y) // 20, replace=False)
        y[bad] += 5.0
        fit = fit_cp_huber(coords, y, (8, 8, 8), 2, rng=1)
        huber.append(relative_error(fit.cp, truth))
        ls.append(relative_error(fit_cp_als_cv(coords, y, (8, 8, 8), 2, rng=1).cp, truth))
        found.append(set(bad) <= set(fit.outliers))
    assert np.median(huber) < 0.05, huber
    assert np.median(ls) > 0.5, ls
    assert sum(found) >= 3


def test_clean_data_keeps_every_entry() -> None:
    rng = np.random.default_rng(7)
    truth = random_cp((6, 6, 6), 2, rng=rng, nonnegative=True)
    coords = np.unique(rng.integers(0, 6, size=(200, 3)), axis=0)
    fit = fit_cp_huber(coords, evaluate(truth, coords), (6, 6, 6), 2, rng=0)
    assert relative_error(fit.cp, truth) < 1e-3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delta": 0.0}, "delta"),
        ({"n_irls": 0}, "n_irls"),
        ({"values": np.ones((3, 2))}, "one value per entry"),
        ({"holdout": 0.7}, "holdout"),
    ],
)
def test_bad_input_names_the_parameter(kwargs: dict, match: str) -> None:
    args = {
        "coords": np.array([[0, 1, 2], [1, 1, 1], [2, 0, 1]]),
        "values": np.array([1.0, 2.0, 3.0]),
        "shape": (3, 3, 3),
        "rank": 1,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        fit_cp_huber(**args)


@pytest.mark.parametrize("seed", [0, 1])
def test_estimate_model_huber_rewards_resist_gross_errors(seed: int) -> None:
    # 1 % of the logged rewards replaced by 100 (a logging fault): least squares follows them
    # (relative reward error about 2-2.5 at these seeds), the Huber loss does not.
    m = generate_mmdp(4, 6, 2, reward_rank=2, transition_rank=2, rng=seed)
    clean = sample_transitions(m, uniform_policy(2, 4, 6), 20000, rng=seed + 10)
    r = clean.rewards.copy()
    r[np.random.default_rng(seed).random(r.size) < 0.01] = 100.0
    bad = Dataset.from_arrays(
        clean.states, clean.actions, r, clean.next_states, n_states=2, n_actions=6
    )
    err = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for name, data in (("clean", clean), ("bad", bad)):
            for loss in REWARD_LOSSES:
                est = estimate_model(
                    data, reward_rank=2, transition_rank=2, reward_loss=loss, rng=1
                )
                err[name, loss] = model_errors(m, est).reward_relative
    assert err["bad", "squared"] > 1.0, "the test needs outliers that hurt least squares"
    assert err["bad", "huber"] < 0.1 * err["bad", "squared"]
    assert err["clean", "huber"] < 1.5 * err["clean", "squared"] + 0.01  # little lost on clean
    # The registry and its CLI flag reach the same fit.
    via = fit_model("als", bad, reward_rank=2, transition_rank=2, reward_loss="huber", rng=1)
    assert model_errors(m, via).reward_relative == pytest.approx(err["bad", "huber"])


def test_huber_rewards_bad_combinations_are_refused() -> None:
    m = generate_mmdp(3, 4, 2, rng=0)
    data = sample_transitions(m, uniform_policy(2, 3, 4), 2000, rng=1)
    with pytest.raises(ValueError, match="'reward_loss' parameter of estimate_model"):
        estimate_model(data, reward_rank=2, transition_rank=2, reward_loss="l1")
    with pytest.raises(ValueError, match="method='rtpm' estimates moments"):
        estimate_model(data, reward_rank=2, transition_rank=2, method="rtpm", reward_loss="huber")
    with pytest.raises(ValueError, match="needs structure='per-state'"):
        fit_model(
            "als", data, reward_rank=2, transition_rank=2, reward_loss="huber", structure="joint"
        )
