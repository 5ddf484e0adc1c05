"""Levenberg-Marquardt CP completion (estimators/lm.py): Jacobian, recovery, restarts, errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tesseract_mb.cp import evaluate, random_cp, relative_error
from tesseract_mb.estimators import lm as L
from tesseract_mb.estimators.als import ConvergenceWarning, fit_cp_als
from tesseract_mb.estimators.lm import SuspectFitWarning, fit_cp_lm, lm_cost


def _observed(shape: tuple[int, ...], k: int, fraction: float, seed: int, nonneg: bool = False):
    rng = np.random.default_rng(seed)
    truth = random_cp(shape, k, rng=rng, nonnegative=nonneg)
    size = int(np.prod(shape))
    flat = rng.choice(size, size=int(fraction * size), replace=False)
    coords = np.stack(np.unravel_index(flat, shape), axis=1)
    return truth, coords, evaluate(truth, coords)


def test_jacobian_matches_finite_differences() -> None:
    shape = (4, 5, 3)
    _, coords, _ = _observed(shape, 2, 0.5, 0)
    rng = np.random.default_rng(1)
    lay = L._Layout(coords.astype(np.int64), shape, 2)
    a = [rng.standard_normal((s, 2)) for s in shape]
    pred, jac = L._partials(a, lay)
    np.testing.assert_allclose(pred, evaluate(L._to_cp(a), coords), rtol=1e-12)
    x = L._flat(a)
    dense = np.zeros((coords.shape[0], lay.n_params))
    np.put_along_axis(dense, lay.jcol, jac, axis=1)
    for p in range(lay.n_params):
        step = np.zeros_like(x)
        step[p] = 1e-6
        hi, _ = L._partials(L._unflat(x + step, lay), lay)
        lo, _ = L._partials(L._unflat(x - step, lay), lay)
        np.testing.assert_allclose((hi - lo) / 2e-6, dense[:, p], atol=1e-7)
    # the assembled normal equations are J^T W J and J^T W r of the dense Jacobian
    w = rng.random(coords.shape[0])
    r = rng.standard_normal(coords.shape[0])
    h, g = L._normal_equations(jac, w, r, lay)
    np.testing.assert_allclose(h, dense.T @ (w[:, None] * dense), atol=1e-10)
    np.testing.assert_allclose(g, dense.T @ (w * r), atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_signed_factors_recovered_from_random_starts_when_well_sampled(seed: int) -> None:
    # Gaussian (signed) factors, 40 % of a (6,)^4 tensor observed, rank 2
    shape = (6, 6, 6, 6)
    truth, coords, values = _observed(shape, 2, 0.4, seed)
    fit = fit_cp_lm(coords, values, shape, 2, init="random", n_restarts=3, rng=seed)
    assert fit.converged
    assert relative_error(fit.cp, truth) < 1e-6
    assert fit.train_error < 1e-6
    assert fit.heldout_error < 1e-5
    assert not fit.suspect
    losses = fit.losses[len(fit.losses) - fit.n_iter :]
    assert np.all(np.diff(losses) <= 1e-12 * losses[0])  # each refinement step descends


def test_warm_start_at_the_truth_stops_at_once() -> None:
    shape = (5, 5, 5)
    truth, coords, values = _observed(shape, 3, 0.6, 4)
    fit = fit_cp_lm(coords, values, shape, 3, init=truth, n_restarts=1)
    assert fit.n_iter <= 1
    assert relative_error(fit.cp, truth) < 1e-6  # the CP-form distance resolves ~1e-8


def test_lm_matches_als_where_both_converge() -> None:
    shape = (6, 6, 6)
    truth, coords, values = _observed(shape, 2, 0.5, 5, nonneg=True)
    lm_fit = fit_cp_lm(coords, values, shape, 2, rng=0)
    als_fit = fit_cp_als(coords, values, shape, 2, ridge=0.0, n_restarts=3, rng=0)
    assert relative_error(lm_fit.cp, truth) < 1e-6
    assert relative_error(als_fit.cp, truth) < 1e-6
    assert lm_fit.n_iter < als_fit.n_iter  # second-order steps: fewer iterations


def test_restarts_are_chosen_on_heldout_entries() -> None:
    shape = (6, 6, 6, 6)
    truth, coords, values = _observed(shape, 2, 0.4, 7)
    fit = fit_cp_lm(coords, values, shape, 2, init="random", n_restarts=4, rng=3)
    errs = fit.restart_errors
    assert errs is not None
    assert errs.shape == (4,)
    assert fit.restart == int(np.nanargmin(errs))


def test_too_few_entries_for_the_rank_is_flagged() -> None:
    # 60 entries for a rank-4 tensor with 4 * (3 * 8 - 2) = 88 degrees of freedom
    shape = (8, 8, 8)
    _, coords, values = _observed(shape, 4, 60 / 512, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        with pytest.warns(SuspectFitWarning, match="held-out relative error"):
            fit = fit_cp_lm(coords, values, shape, 4, n_restarts=2, rng=0)
    assert fit.suspect
    assert fit.heldout_error > 10 * fit.train_error


def test_same_seed_same_fit() -> None:
    shape = (5, 5, 5)
    _, coords, values = _observed(shape, 2, 0.5, 9)
    a = fit_cp_lm(coords, values, shape, 2, rng=11)
    b = fit_cp_lm(coords, values, shape, 2, rng=11)
    for fa, fb in zip(a.cp.factors, b.cp.factors, strict=True):
        np.testing.assert_array_equal(fa, fb)


def test_cost_grows_with_n_u_k_not_u_to_the_n() -> None:
    assert lm_cost(10**4, (10,) * 10, 4) < 1e9  # a 10^10-entry tensor
    assert lm_cost(10**4, (10,) * 10, 8) > lm_cost(10**4, (10,) * 10, 4)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"coords": np.zeros((3, 2), int)}, "'coords' parameter of fit_cp_lm must be an integer"),
        ({"coords": np.full((3, 3), 9)}, "must lie inside the shape"),
        ({"values": np.array([1.0, np.nan, 0.0])}, "NaN or infinity"),
        ({"values": np.ones((3, 2))}, "'values' parameter of fit_cp_lm must have shape"),
        ({"rank": 0}, "rank"),
        ({"init": "spectral"}, "init"),
        ({"counts": -np.ones(3)}, "'counts' parameter of fit_cp_lm"),
        ({"holdout": 0.9}, "holdout"),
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
        fit_cp_lm(**args)


@pytest.mark.parametrize("seed", [0, 1])
def test_nonnegative_factors_recovered_from_few_entries(seed: int) -> None:
    # 4 D entries of a (10,)^5 rank-3 tensor with uniform factors: 0.55 % of its entries
    shape = (10,) * 5
    rng = np.random.default_rng(seed)
    truth = random_cp(shape, 3, rng=rng, nonnegative=True)
    dof = 3 * (5 * 10 - 5 + 1)
    coords = np.unique(rng.integers(0, 10, size=(4 * dof, 5)), axis=0)
    fit = fit_cp_lm(coords, evaluate(truth, coords), shape, 3, rng=seed)
    assert relative_error(fit.cp, truth) < 1e-4


def test_fit_cp_als_dispatches_to_lm() -> None:
    shape = (6, 6, 6, 6)
    truth, coords, values = _observed(shape, 2, 0.4, 0)
    fit = fit_cp_als(coords, values, shape, 2, n_restarts=3, solver="lm", rng=0)
    assert isinstance(fit, L.LMFit)
    assert relative_error(fit.cp, truth) < 1e-6
    with pytest.raises(ValueError, match="solver='lm' of fit_cp_als fits scalar values"):
        fit_cp_als(coords, np.stack([values, values], 1), shape, 2, solver="lm")
    with pytest.raises(ValueError, match="'solver'"):
        fit_cp_als(coords, values, shape, 2, solver="newton")


def _planted_dof(n: int, k: int, ratio: float, seed: int, nonneg: bool = False):
    """As benchmarks/bench_recovery.py: |U| = 10, N = ratio * D entries (repeats removed)."""
    rng = np.random.default_rng([seed, n, k, int(ratio * 10), not nonneg])
    truth = random_cp((10,) * n, k, rng=rng, nonnegative=nonneg)
    coords = np.unique(rng.integers(0, 10, size=(int(ratio * k * (9 * n + 1)), n)), axis=0)
    return truth, coords, evaluate(truth, coords)


@pytest.mark.parametrize(("n", "k", "seed"), [(5, 3, 0), (6, 2, 1), (5, 1, 2)])
def test_signed_factors_at_high_order_are_solved_by_the_sign_start(
    n: int, k: int, seed: int
) -> None:
    # Products of n >= 5 Gaussian factors: LM from random or SVD starts recovered 0 of 10
    # seeds here (docs/estimators.md); magnitudes from a nonnegative fit of |y| plus signs
    # solved over GF(2) recover them (init="auto" picks it for signed values).
    truth, coords, values = _planted_dof(n, k, 8.0, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        warnings.simplefilter("ignore", SuspectFitWarning)  # the old start's fits are
        fit = fit_cp_lm(coords, values, (10,) * n, k, rng=seed)
        old = fit_cp_lm(coords, values, (10,) * n, k, init="svd", rng=seed)
    assert relative_error(fit.cp, truth) < 1e-6
    assert fit.heldout_error < 1e-6
    assert not fit.suspect
    assert relative_error(old.cp, truth) > 1e-2, "the old start was expected to fail here"


def test_gf2_solver_keeps_consistent_equations_and_drops_contradictions() -> None:
    rng = np.random.default_rng(0)
    x_true = int(rng.integers(0, 2**20))
    rows = [int(v) for v in rng.integers(1, 2**20, size=60)]
    rhs = [bin(r & x_true).count("1") & 1 for r in rows]
    x = L._gf2_solve(rows, rhs)
    assert all(bin(r & x).count("1") & 1 == b for r, b in zip(rows, rhs, strict=True))
    # A later equation contradicting the earlier ones is dropped, an earlier one is kept.
    x = L._gf2_solve([0b11, 0b01, 0b10], [1, 1, 1])
    assert (x & 0b01, (x >> 1) & 1) == (1, 0)


def test_auto_init_keeps_the_svd_start_for_nonnegative_values() -> None:
    truth, coords, values = _planted_dof(4, 2, 4.0, 0, nonneg=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        warnings.simplefilter("ignore", SuspectFitWarning)
        auto = fit_cp_lm(coords, values, (10,) * 4, 2, rng=3)
        svd = fit_cp_lm(coords, values, (10,) * 4, 2, init="svd", rng=3)
    np.testing.assert_array_equal(auto.losses, svd.losses)
    with pytest.raises(ValueError, match="'init' parameter of fit_cp_lm"):
        fit_cp_lm(coords, values, (10,) * 4, 2, init="magic")
