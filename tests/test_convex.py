"""Square Deal (``tesseract_mb.estimators.convex``): unfoldings, exact and noisy recovery, scaling.

Dense numpy references check every index mapping and the CP comparison on small shapes;
recovery tests plant random CP tensors with fixed seeds and state their tolerances inline.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from tesseract_mb.cp import (
    DenseSizeError,
    evaluate,
    max_entry,
    random_cp,
    scale,
    to_dense,
)
from tesseract_mb.estimators import _convex_solvers, convex
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.convex import (
    CVXPY_MAX_ENTRIES,
    ConvexFit,
    cp_unfolding,
    fit_square_deal,
    fit_square_deal_cv,
    lam_max,
    square_unfolding_split,
    unfolding_coords,
    unfolding_index,
    unfolding_shape,
)


def all_coords(shape: tuple[int, ...]) -> np.ndarray:
    return np.indices(shape).reshape(len(shape), -1).T


def bernoulli_mask_coords(shape: tuple[int, ...], frac: float, rng: np.random.Generator):
    """Every entry observed independently with probability ``frac``."""
    return np.argwhere(rng.random(shape) < frac)


# ---------------------------------------------------------------------- unfoldings
@pytest.mark.parametrize(
    ("shape", "expected"),
    [
        ((10,) * 5, 2),  # 100 x 1000 and 1000 x 100 tie: the smaller split wins
        ((4, 4, 4, 4), 2),
        ((2, 3), 1),
        ((3, 100, 2), 1),  # 3 x 200 beats 300 x 2
        ((100, 2, 3), 1),  # 100 x 6
        ((2, 2, 2, 50), 3),  # 8 x 50
        ((5, 7, 3, 2, 9), 2),  # 35 x 54
    ],
)
def test_square_split_is_most_square(shape, expected):
    j = square_unfolding_split(shape)
    assert j == expected
    sizes = [max(math.prod(shape[:i]), math.prod(shape[i:])) for i in range(1, len(shape))]
    assert max(unfolding_shape(shape)) == min(sizes)
    assert unfolding_shape(shape) == (math.prod(shape[:j]), math.prod(shape[j:]))


@pytest.mark.parametrize("shape", [(2, 3, 4, 5), (3, 2), (4, 1, 3), (2, 2, 3, 2, 2)])
def test_unfolding_index_matches_numpy_reshape(shape):
    rng = np.random.default_rng(0)
    x = rng.standard_normal(shape)
    coords = all_coords(shape)
    rng.shuffle(coords)
    for split in [None, *range(1, len(shape))]:
        rows, cols = unfolding_shape(shape, split)
        mat = x.reshape(rows, cols)  # numpy's C-order reshape is the reference
        r, c = unfolding_index(coords, shape, split)
        np.testing.assert_array_equal(mat[r, c], x[tuple(coords.T)])
        np.testing.assert_array_equal(unfolding_coords(r, c, shape, split), coords)


def test_unfolding_index_of_one_row_and_empty():
    r, c = unfolding_index([1, 2, 3, 0], (4, 4, 4, 4))
    assert (int(r[0]), int(c[0])) == (1 * 4 + 2, 3 * 4 + 0)
    r, c = unfolding_index(np.zeros((0, 3), dtype=int), (2, 2, 2))
    assert r.shape == c.shape == (0,)


@pytest.mark.parametrize("shape", [(2, 3, 4, 5), (3, 4), (2, 3, 2, 2, 3)])
def test_cp_unfolding_matches_dense(shape):
    """Khatri-Rao row order (first factor slowest) must match np.ravel_multi_index."""
    cp = random_cp(shape, 3, rng=np.random.default_rng(1))
    cp = type(cp)((np.array([0.5, -2.0, 1.5]), cp.factors))
    dense = to_dense(cp)
    for split in range(1, len(shape)):
        rows, cols = unfolding_shape(shape, split)
        np.testing.assert_allclose(
            cp_unfolding(cp, split), dense.reshape(rows, cols), rtol=1e-12, atol=1e-12
        )
    with pytest.raises(DenseSizeError, match="unfolding"):
        cp_unfolding(cp, max_entries=10)


def small_fit(shape=(3, 4, 2, 3), seed=0) -> tuple[ConvexFit, np.ndarray]:
    rng = np.random.default_rng(seed)
    coords = bernoulli_mask_coords(shape, 0.5, rng)
    y = rng.standard_normal(coords.shape[0])
    fit = fit_square_deal(coords, y, shape, lam=0.3, solver="soft-impute")
    return fit, coords


def test_distance_to_cp_matches_dense_frobenius():
    fit, coords = small_fit()
    shape = fit.shape
    dense_fit = fit.matrix.reshape(shape)
    np.testing.assert_array_equal(fit.to_tensor(), dense_fit)
    np.testing.assert_array_equal(fit.evaluate(coords), dense_fit[tuple(coords.T)])
    for seed, rank in [(2, 1), (3, 4)]:
        cp = random_cp(shape, rank, rng=np.random.default_rng(seed))
        want = float(np.linalg.norm(dense_fit - to_dense(cp)))
        assert fit.distance_cp(cp) == pytest.approx(want, rel=1e-12)
        assert fit.relative_error(cp) == pytest.approx(
            want / np.linalg.norm(to_dense(cp)), rel=1e-12
        )
    with pytest.raises(ValueError, match="'cp'.*shape"):
        fit.distance_cp(random_cp((3, 4, 2, 2), 1, rng=np.random.default_rng(0)))


def test_distance_is_exact_for_a_perfect_estimate():
    """Entry-wise differences: no sqrt(eps) floor from ||X||^2 + ||T||^2 - 2 <X, T>."""
    shape = (3, 3, 3)
    truth = random_cp(shape, 1, rng=np.random.default_rng(0), nonnegative=True)
    coords = all_coords(shape)
    fit = fit_square_deal(coords, evaluate(truth, coords), shape, solver="cvxpy")
    assert fit.distance_cp(truth) < 1e-7 * np.linalg.norm(to_dense(truth))


def test_result_is_frozen_and_read_only():
    fit, _ = small_fit()
    with pytest.raises(dataclasses.FrozenInstanceError):
        fit.rank = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        fit.matrix[0, 0] = 1.0
    assert fit.rank == fit.numerical_rank() == int(np.sum(fit.singular_values > 0))
    assert fit.numerical_rank(0.99) <= fit.rank


# ---------------------------------------------------------------------- noise-free recovery
@pytest.mark.parametrize(("rank", "frac"), [(1, 0.7), (2, 0.7)])
def test_noise_free_exact_recovery_cvxpy(rank, frac):
    """Rank-1 / rank-2 (4,4,4,4) tensors, 70 % of the entries (16 x 16 unfolding).

    At 70 % the nuclear-norm program is past its phase transition for most draws: measured
    over seeds 0-9, 8 of 10 recover to relative error 1e-9 or better (SCS at eps 1e-9); the
    other two (rank 1: 1.6e-2, 3.5e-2; rank 2: 4.2e-2, 1.7e-1) have a genuinely different
    minimiser (Soft-Impute finds the same one). The test asks for >= 7 of 10 below 1e-4,
    with the correct numerical rank.
    """
    shape = (4, 4, 4, 4)
    errors, ranks = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        truth = random_cp(shape, rank, rng=rng, nonnegative=True)
        coords = bernoulli_mask_coords(shape, frac, rng)
        fit = fit_square_deal(coords, evaluate(truth, coords), shape, solver="cvxpy")
        assert fit.solver == "cvxpy"
        assert fit.matrix.shape == (16, 16)
        errors.append(fit.relative_error(truth))
        ranks.append(fit.rank)
    errors_arr = np.array(errors)
    ok = errors_arr < 1e-4
    msg = f"relative errors {np.array2string(errors_arr, precision=1)}, ranks {ranks}"
    assert ok.sum() >= 7, msg
    assert np.median(errors_arr) < 1e-6, msg
    assert all(r == rank for r, good in zip(ranks, ok, strict=True) if good), msg


def test_noise_free_soft_impute_approximates_the_constrained_program():
    """lam=None with Soft-Impute ends at 1e-4 lam_max: a relative bias of about 1e-4."""
    shape = (4, 4, 4, 4)
    rng = np.random.default_rng(0)
    truth = random_cp(shape, 2, rng=rng, nonnegative=True)
    coords = bernoulli_mask_coords(shape, 0.8, rng)
    fit = fit_square_deal(coords, evaluate(truth, coords), shape, solver="soft-impute")
    assert fit.lam is None
    assert fit.converged
    assert fit.solver == "soft-impute"
    assert fit.relative_error(truth) < 1e-3
    assert fit.rank == 2


# ---------------------------------------------------------------------- Soft-Impute vs cvxpy
@pytest.mark.parametrize(
    ("shape", "backend"),
    [((4, 4, 4, 4), "svd"), ((4, 4, 8), "gram-eigh"), ((2, 4, 4, 4), "gram-eigh")],
)
@pytest.mark.parametrize("lam_frac", [0.3, 0.05])
def test_soft_impute_matches_cvxpy(shape, backend, lam_frac):
    """Same noisy, count-weighted program: matrices within 1e-5, objectives within 1e-7.

    16 x 16 uses LAPACK's SVD, 16 x 8 and 8 x 16 the Gram-matrix SVT (tall and wide). SCS
    runs at eps 1e-9, Soft-Impute to a relative change of 1e-11; measured differences are
    1e-9 to 1e-7.
    """
    rng = np.random.default_rng(5)
    truth = random_cp(shape, 2, rng=rng)
    coords = bernoulli_mask_coords(shape, 0.5, rng)
    counts = rng.integers(1, 4, size=coords.shape[0])
    y = evaluate(truth, coords) + 0.1 * rng.standard_normal(coords.shape[0])
    lam = lam_frac * lam_max(coords, y, shape, counts=counts)
    ref = fit_square_deal(coords, y, shape, counts=counts, lam=lam, solver="cvxpy")
    si = fit_square_deal(
        coords, y, shape, counts=counts, lam=lam, solver="soft-impute", tol=1e-11, max_iter=50000
    )
    assert si.backend == backend
    assert ref.status == "optimal"
    diff = np.linalg.norm(si.matrix - ref.matrix) / np.linalg.norm(ref.matrix)
    assert diff < 1e-5, f"relative difference {diff:.2e}"
    assert si.objective == pytest.approx(ref.objective, rel=1e-7)
    assert si.objective <= ref.objective * (1 + 1e-9)  # SVT is exact, SCS slightly inexact
    assert si.rank == ref.rank


def test_truncated_svd_path_matches_dense(monkeypatch):
    """Above DENSE_SVD_MAX_DIM the SVT uses ARPACK's truncated SVD; same fixed point."""
    shape = (6, 6, 6, 6)
    rng = np.random.default_rng(0)
    truth = random_cp(shape, 2, rng=rng, nonnegative=True)
    coords = bernoulli_mask_coords(shape, 0.4, rng)
    y = evaluate(truth, coords) + 0.01 * rng.standard_normal(coords.shape[0])
    lam = 0.05 * lam_max(coords, y, shape)
    dense = fit_square_deal(coords, y, shape, lam=lam, solver="soft-impute", tol=1e-10)
    monkeypatch.setattr(_convex_solvers, "DENSE_SVD_MAX_DIM", 8)
    trunc = fit_square_deal(coords, y, shape, lam=lam, solver="soft-impute", tol=1e-10, rng=3)
    assert dense.backend == "svd"
    assert trunc.backend == "svds"
    np.testing.assert_allclose(trunc.matrix, dense.matrix, atol=1e-7 * np.abs(dense.matrix).max())


def test_lam_max_gives_zero_and_below_does_not():
    shape = (4, 4, 4, 4)
    rng = np.random.default_rng(0)
    coords = bernoulli_mask_coords(shape, 0.5, rng)
    y = rng.random(coords.shape[0])
    top = lam_max(coords, y, shape)
    for solver in ("cvxpy", "soft-impute"):
        at = fit_square_deal(coords, y, shape, lam=top * 1.001, solver=solver)
        below = fit_square_deal(coords, y, shape, lam=top * 0.9, solver=solver)
        assert np.abs(at.matrix).max() < 1e-6
        assert below.rank >= 1
        assert np.abs(below.matrix).max() > 1e-3


def test_duplicates_are_merged_with_counts():
    shape = (3, 4, 5)
    rng = np.random.default_rng(2)
    coords = bernoulli_mask_coords(shape, 0.6, rng)
    y = rng.random(coords.shape[0])
    reps = rng.integers(1, 4, size=coords.shape[0])
    dup_coords = np.repeat(coords, reps, axis=0)
    dup_y = np.repeat(y, reps) + rng.normal(0, 0.1, reps.sum())
    # Merged: counts summed, values averaged.
    mean_y = np.bincount(np.repeat(np.arange(len(y)), reps), weights=dup_y) / reps
    a = fit_square_deal(dup_coords, dup_y, shape, lam=0.2, solver="soft-impute", tol=1e-10)
    b = fit_square_deal(
        coords, mean_y, shape, counts=reps, lam=0.2, solver="soft-impute", tol=1e-10
    )
    np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-9)


def test_same_seed_same_result():
    shape = (4, 4, 4, 4)
    rng = np.random.default_rng(0)
    coords = bernoulli_mask_coords(shape, 0.5, rng)
    y = rng.random(coords.shape[0])
    a = fit_square_deal_cv(coords, y, shape, solver="soft-impute", rng=7)
    b = fit_square_deal_cv(coords, y, shape, solver="soft-impute", rng=7)
    assert a.lam == b.lam
    np.testing.assert_array_equal(a.fit.matrix, b.fit.matrix)
    np.testing.assert_array_equal(a.scores, b.scores)


def test_auto_solver_choice():
    rng = np.random.default_rng(0)
    small = (4, 4, 4, 4)
    coords = bernoulli_mask_coords(small, 0.5, rng)
    fit = fit_square_deal(coords, rng.random(len(coords)), small, lam=0.1)
    assert fit.solver == "cvxpy"
    big = (3, 1000)  # 3000 entries > AUTO_CVXPY_MAX_ENTRIES
    coords = bernoulli_mask_coords(big, 0.5, rng)
    fit = fit_square_deal(coords, rng.random(len(coords)), big, lam=0.1)
    assert fit.solver == "soft-impute"


def test_max_iter_warns():
    fit, coords = small_fit()
    with pytest.warns(ConvergenceWarning, match="max_iter=2"):
        out = fit_square_deal(
            coords, fit.evaluate(coords) + 1.0, fit.shape, lam=0.01, solver="soft-impute",
            max_iter=2,
        )  # fmt: skip
    assert not out.converged
    assert out.status == "max_iter"


def test_inaccurate_cvxpy_solution_warns(monkeypatch):
    monkeypatch.setattr(_convex_solvers, "SCS_MAX_ITERS", 5)
    shape = (4, 4, 4, 4)
    rng = np.random.default_rng(0)
    truth = random_cp(shape, 1, rng=rng, nonnegative=True)
    coords = bernoulli_mask_coords(shape, 0.7, rng)
    with pytest.warns(ConvergenceWarning, match="optimal_inaccurate"):
        fit = fit_square_deal(coords, evaluate(truth, coords), shape, solver="cvxpy")
    assert not fit.converged
    assert fit.status == "optimal_inaccurate"


# ---------------------------------------------------------------------- noisy recovery
def test_noisy_recovery_beats_tabular():
    """(8,)^5 rank 2, Bernoulli rewards: CV Square Deal improves with N and beats tabular.

    Measured (seed 0): N = 4000 / 16000 / 64000 give Square Deal 0.89 / 0.65 / 0.38 against
    tabular 1.14 / 1.36 / 1.42 (zero-filled) and 0.96 / 1.26 / 1.40 (mean-filled); the
    tabular error grows with N as more joint actions carry a one- or two-sample Bernoulli
    mean. Seeds 1-4 give the same ordering (Square Deal 0.80-0.87 at N = 4000).
    """
    shape = (8,) * 5
    rng = np.random.default_rng(0)
    truth = random_cp(shape, 2, rng=rng, nonnegative=True)
    truth = scale(truth, 1.0 / max_entry(truth)[0])
    dense = to_dense(truth).ravel()
    tnorm = np.linalg.norm(dense)
    sd, tab0, tabm = [], [], []
    for n_samples in (4000, 16000, 64000):
        u = rng.integers(0, 8, size=(n_samples, 5))
        r = (rng.random(n_samples) < evaluate(truth, u)).astype(float)
        keys, inverse, counts = np.unique(
            np.ravel_multi_index(tuple(u.T), shape), return_inverse=True, return_counts=True
        )
        ybar = np.bincount(inverse.ravel(), weights=r) / counts
        coords = np.stack(np.unravel_index(keys, shape), axis=1)
        cv = fit_square_deal_cv(coords, ybar, shape, counts=counts, rng=0)
        assert cv.fit.solver == "soft-impute"
        assert cv.fit.matrix.shape == (64, 512)
        sd.append(cv.relative_error(truth))
        zero = np.zeros(dense.size)
        zero[keys] = ybar
        mean = np.full(dense.size, r.mean())
        mean[keys] = ybar
        tab0.append(np.linalg.norm(zero - dense) / tnorm)
        tabm.append(np.linalg.norm(mean - dense) / tnorm)
    msg = (
        f"Square Deal {np.round(sd, 3)}, tabular zero {np.round(tab0, 3)}, mean {np.round(tabm, 3)}"
    )
    assert sd[0] > sd[1] > sd[2], msg
    assert all(s < min(a, b) for s, a, b in zip(sd, tab0, tabm, strict=True)), msg
    assert sd[2] < 0.5, msg


def test_cv_selects_an_interior_lam_and_refits():
    """(6,)^4 rank 2, 40 % observed, noise 0.3 std: measured best lam index 10 of 25, error 0.20."""
    shape = (6,) * 4
    rng = np.random.default_rng(1)
    truth = random_cp(shape, 2, rng=rng, nonnegative=True)
    coords = bernoulli_mask_coords(shape, 0.4, rng)
    y = evaluate(truth, coords)
    y = y + 0.3 * y.std() * rng.standard_normal(y.shape)
    cv = fit_square_deal_cv(coords, y, shape, solver="soft-impute", rng=0, patience=None)
    assert np.all(np.isfinite(cv.scores))
    assert cv.lams.size == len(convex.LAM_GRID)
    best = int(np.argmin(cv.scores))
    assert 0 < best < cv.lams.size - 1  # noise makes the smallest lam overfit
    assert cv.lam == cv.lams[best] == cv.fit.lam
    err = cv.relative_error(truth)
    assert err < 0.3
    overfit = fit_square_deal(coords, y, shape, lam=float(cv.lams[-1]), solver="soft-impute")
    assert err < overfit.relative_error(truth)
    np.testing.assert_array_equal(cv.evaluate(coords), cv.fit.evaluate(coords))
    # Early stopping leaves the tail unfitted but picks the same lam here.
    early = fit_square_deal_cv(coords, y, shape, solver="soft-impute", rng=0)
    assert np.isnan(early.scores[-1])
    assert early.lam == cv.lam


def test_cv_with_cvxpy_matches_soft_impute_choice():
    shape = (4, 4, 4, 4)
    rng = np.random.default_rng(3)
    truth = random_cp(shape, 1, rng=rng, nonnegative=True)
    coords = bernoulli_mask_coords(shape, 0.6, rng)
    y = evaluate(truth, coords) + 0.02 * rng.standard_normal(len(coords))
    lams = np.geomspace(1.0, 1e-3, 7) * lam_max(coords, y, shape)
    a = fit_square_deal_cv(coords, y, shape, lams=lams, solver="cvxpy", rng=0, patience=None)
    b = fit_square_deal_cv(
        coords, y, shape, lams=lams, solver="soft-impute", rng=0, patience=None, tol=1e-10,
        max_iter=50000,
    )  # fmt: skip
    np.testing.assert_allclose(a.scores, b.scores, rtol=1e-5)
    assert a.lam == b.lam
    assert a.fit.solver == "cvxpy"


# ---------------------------------------------------------------------- sample scaling
def samples_to_reach(n_actions: int, seed: int, *, order: int = 4, rank: int = 2) -> int:
    """Fewest uniform samples (nested prefixes of one stream) for relative error < 0.1.

    Doubling from the degrees of freedom k (n |U| - n + 1) until success, then three
    bisections in log scale: resolution 2^(1/8). Noise-free observations, Soft-Impute.
    """
    shape = (n_actions,) * order
    rng = np.random.default_rng(seed)
    truth = random_cp(shape, rank, rng=rng, nonnegative=True)
    stream = rng.integers(0, n_actions, size=(64 * n_actions**order, order))

    def ok(n: int) -> bool:
        u = stream[:n]
        with warnings.catch_warnings():
            # Under-sampled problems converge slowly; hitting max_iter there only means
            # the criterion is (correctly) not met.
            warnings.simplefilter("ignore", ConvergenceWarning)
            fit = fit_square_deal(
                u, evaluate(truth, u), shape, solver="soft-impute", path_length=5, tol=1e-4
            )
        return fit.relative_error(truth) < 0.1

    lo = rank * (order * n_actions - order + 1)
    hi = 2 * lo
    while not ok(hi):
        lo, hi = hi, 2 * hi
    for _ in range(3):
        mid = int(round(math.sqrt(lo * hi)))
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def tabular_samples_to_reach(n_actions: int, seed: int, *, order: int = 4, rank: int = 2):
    """The same search for the zero-filled tabular estimate (noise-free: exact where seen)."""
    shape = (n_actions,) * order
    rng = np.random.default_rng(seed)
    dense = to_dense(random_cp(shape, rank, rng=rng, nonnegative=True)).ravel()
    flat = rng.integers(0, dense.size, size=64 * dense.size)
    # First time each entry is seen; the error after n samples is the unseen energy.
    first = np.full(dense.size, flat.size)
    np.minimum.at(first, flat, np.arange(flat.size))
    order_ = np.argsort(first)
    seen_energy = np.cumsum(dense[order_] ** 2)
    need = 0.99 * np.sum(dense**2)  # relative error < 0.1 <=> unseen energy < 1 %
    return int(first[order_][np.searchsorted(seen_energy, need, side="right")]) + 1


def scaling_exponent(sizes, seeds) -> tuple[float, float, dict[int, float]]:
    med = {u: float(np.median([samples_to_reach(u, s) for s in seeds])) for u in sizes}
    tab = {u: float(np.median([tabular_samples_to_reach(u, s) for s in seeds])) for u in sizes}
    logu = np.log(np.array(sizes, dtype=float))
    expo = float(np.polyfit(logu, np.log([med[u] for u in sizes]), 1)[0])
    tab_expo = float(np.polyfit(logu, np.log([tab[u] for u in sizes]), 1)[0])
    return expo, tab_expo, med


def test_sample_scaling_exponent_quick():
    """n = 4, |U| in {4, 5, 6}: samples to reach 0.1 grow like |U|^2, not |U|^4.

    Measured: medians 208 / 324 / 435 samples (3 seeds), exponent 1.83; tabular 5.1.
    """
    expo, tab_expo, med = scaling_exponent([4, 5, 6], range(3))
    print(f"\nSquare Deal samples-to-0.1 {med}, exponent {expo:.2f}; tabular {tab_expo:.2f}")
    assert 1.5 <= expo <= 3.5, (expo, med)
    assert tab_expo > expo + 1.0, (tab_expo, expo)


@pytest.mark.slow
def test_sample_scaling_exponent():
    """n = 4, |U| in {4, 5, 6, 8}, 5 seeds: measured exponent 2.18 (ceil(n/2) = 2), tabular 4.4."""
    expo, tab_expo, med = scaling_exponent([4, 5, 6, 8], range(5))
    print(f"\nSquare Deal samples-to-0.1 {med}, exponent {expo:.2f}; tabular {tab_expo:.2f}")
    assert 1.5 <= expo <= 3.5, (expo, med)
    assert tab_expo > expo + 1.0, (tab_expo, expo)


# ---------------------------------------------------------------------- bad input
SHAPE = (3, 3, 3)


def good_args():
    coords = all_coords(SHAPE)[::2]
    return coords, np.linspace(0.0, 1.0, coords.shape[0])


@pytest.mark.parametrize(
    ("change", "exc", "match"),
    [
        ({"values": "nan"}, ValueError, "'values'.*NaN"),
        ({"values": "short"}, ValueError, "'values'.*shape"),
        ({"values": "text"}, TypeError, "'values'"),
        ({"coords": "float"}, TypeError, "'coords'.*integers"),
        ({"coords": "cols"}, ValueError, "'coords'.*shape"),
        ({"coords": "range"}, ValueError, "'coords'.*inside"),
        ({"coords": "empty"}, ValueError, "'coords'.*empty"),
        ({"shape": (3,)}, ValueError, "'shape'.*at least 2"),
        ({"shape": (3, 0, 3)}, ValueError, "'shape'"),
        ({"shape": (3, 3.5, 3)}, TypeError, "'shape'"),
        ({"shape": "abc"}, TypeError, "'shape'"),
        ({"counts": "nan"}, ValueError, "'counts'"),
        ({"counts": "zero"}, ValueError, "'counts'.*positive"),
        ({"counts": "short"}, ValueError, "'counts'.*shape"),
        ({"lam": -1.0}, ValueError, "'lam'"),
        ({"lam": 0.0}, ValueError, "'lam'"),
        ({"lam": float("nan")}, ValueError, "'lam'"),
        ({"lam": "big"}, TypeError, "'lam'"),
        ({"solver": "scs"}, ValueError, "'solver'.*'soft-impute'"),
        ({"max_entries": 0}, ValueError, "'max_entries'"),
        ({"max_entries": 10}, DenseSizeError, "27 entries > max_entries=10"),
        ({"max_iter": 0}, ValueError, "'max_iter'"),
        ({"tol": 0.0}, ValueError, "'tol'"),
        ({"path_length": 0}, ValueError, "'path_length'"),
        ({"rng": "seed"}, TypeError, "'rng'"),
    ],
)
def test_bad_input_names_the_parameter(change, exc, match):
    coords, values = good_args()
    kwargs = {"shape": SHAPE, "lam": 0.1, "solver": "soft-impute"}
    (key, val), = change.items()  # fmt: skip
    if key == "values":
        values = {
            "nan": np.where(np.arange(values.size) == 2, np.nan, values),
            "short": values[:-1],
            "text": np.array(["a"] * values.size),
        }[val]
    elif key == "coords":
        coords = {
            "float": coords.astype(float),
            "cols": coords[:, :2],
            "range": coords + 1,
            "empty": np.zeros((0, 3), dtype=int),
        }[val]
        if val == "empty":
            values = np.zeros(0)
    elif key == "counts":
        kwargs["counts"] = {
            "nan": np.full(values.size, np.nan),
            "zero": np.zeros(values.size),
            "short": np.ones(values.size - 1),
        }[val]
    else:
        kwargs[key] = val
    shape = kwargs.pop("shape")
    with pytest.raises(exc, match=match):
        fit_square_deal(coords, values, shape, **kwargs)


def test_cvxpy_size_guard_names_the_size():
    shape = (12, 12, 12, 12)  # 144 x 144 = 20736 > CVXPY_MAX_ENTRIES
    assert CVXPY_MAX_ENTRIES < 144 * 144
    coords = np.zeros((1, 4), dtype=int)
    with pytest.raises(DenseSizeError, match=r"'solver'.*'cvxpy'.*144 x 144 = 20736 entries"):
        fit_square_deal(coords, [1.0], shape, solver="cvxpy")


def test_soft_impute_size_guard():
    shape = (10,) * 7  # 1000 x 10^4 unfolding, above the default 10^6
    with pytest.raises(DenseSizeError, match="square unfolding"):
        fit_square_deal(np.zeros((1, 7), dtype=int), [1.0], shape, lam=1.0)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"lams": [1.0, -1.0]}, ValueError, "'lams'"),
        ({"lams": []}, ValueError, "'lams'"),
        ({"holdout": 0.0}, ValueError, "'holdout'"),
        ({"holdout": 0.7}, ValueError, "'holdout'"),
        ({"patience": 0}, ValueError, "'patience'"),
        ({"solver": "none"}, ValueError, "'solver'"),
    ],
)
def test_cv_bad_input(kwargs, exc, match):
    coords, values = good_args()
    with pytest.raises(exc, match=match):
        fit_square_deal_cv(coords, values, SHAPE, **kwargs)


def test_cv_needs_entries_to_hold_out():
    with pytest.raises(ValueError, match="at least 2 distinct"):
        fit_square_deal_cv(np.zeros((3, 3), dtype=int), [1.0, 1.0, 1.0], SHAPE)


def test_helpers_bad_input():
    with pytest.raises(ValueError, match="'split'"):
        unfolding_shape((2, 3, 4), 3)
    with pytest.raises(TypeError, match="'coords'"):
        unfolding_index(np.zeros((2, 3)), (2, 3, 4))
    with pytest.raises(ValueError, match="'rows'"):
        unfolding_coords([0, 6], [0, 0], (2, 3, 4), 2)
    with pytest.raises(ValueError, match="equal lengths"):
        unfolding_coords([0, 1], [0], (2, 3, 4), 2)
    fit, _ = small_fit()
    with pytest.raises(ValueError, match="'coords'"):
        fit.evaluate([[5, 0, 0, 0]])
    with pytest.raises(ValueError, match="'rtol'"):
        fit.numerical_rank(-1.0)


def test_square_deal_transitions_are_distributions_unless_asked_for_the_slices() -> None:
    from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    from tesseract_mb.theory import dense_model

    m = generate_mmdp(3, 5, 3, rng=1)
    data = sample_transitions(m, uniform_policy(3, 3, 5), 3000, rng=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        est = convex.estimate_square_deal(data, rng=1)
        raw = convex.estimate_square_deal(data, project=False, rng=1)
    _, p = dense_model(est)
    _, p_raw = dense_model(raw)
    _, truth = dense_model(m)
    np.testing.assert_allclose(p.sum(axis=-1), 1.0, rtol=0, atol=1e-12)
    assert p.min() >= -1e-12  # the exact CP conversion's rounding, nothing more
    assert p_raw.min() < -1e-3, "the slices as fitted have negative entries here"
    assert np.abs(p_raw.sum(axis=-1) - 1.0).max() > 0.1, "and rows that do not sum to one"
    coords = np.argwhere(np.ones(m.action_shape, dtype=bool))
    probs = est.next_state_probs(np.zeros(len(coords), dtype=int), coords)
    assert probs.min() >= 0.0  # read off the dense fits: exactly nonnegative
    assert np.linalg.norm(p - truth) <= 1.05 * np.linalg.norm(p_raw - truth)
