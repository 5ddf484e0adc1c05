"""CP-ALS on observed entries (``fit_cp_als``) and its ridge-validated variant (``fit_cp_als_cv``).

Planted recovery from noise-free entries, the monotone objective, the normal equations
against a generic optimiser, exact row normalisation with ``simplex_rows``, the Gram
matrices of sparse unfoldings against tensorly, and noisy recovery against the parametric
floor sqrt(mean(R(1 - R)) D / N) / rms(R) and the zero-filled tabular estimate.

Measured tables (``python -m pytest -m slow tests/test_als.py -s``) are quoted in the
docstrings of the tests that print them.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.optimize
from tensorly.base import unfold

from tesseract_mb import generate_mmdp
from tesseract_mb.cp import (
    CPTensor,
    constant_cp,
    cp_rank,
    evaluate,
    evaluate_fibers,
    random_cp,
    relative_error,
    to_dense,
)
from tesseract_mb.estimators.als import (
    INITS,
    RIDGE_GRID,
    ConvergenceWarning,
    CPFit,
    CVFit,
    fit_cp_als,
    fit_cp_als_cv,
    refit_cp_als,
    ridge_unit,
    unfolding_gram,
)
from tesseract_mb.estimators.model import degrees_of_freedom, row_sum_deviation


# ---------------------------------------------------------------------- planted problems
@dataclass(frozen=True)
class Planted:
    truth: CPTensor
    coords: np.ndarray
    values: np.ndarray
    shape: tuple[int, ...]
    rank: int


def planted(n: int, nu: int, k: int, ratio: float, seed: int, *, nonnegative: bool) -> Planted:
    """A random rank-k CP tensor observed (noise-free) at N = ratio * D distinct entries."""
    rng = np.random.default_rng([n, nu, k, seed, int(nonnegative)])
    shape = (nu,) * n
    truth = random_cp(shape, k, rng=rng, nonnegative=nonnegative)
    size = min(int(ratio * degrees_of_freedom(k, n, nu)), nu**n)
    lin = rng.choice(nu**n, size=size, replace=False)
    coords = np.stack(np.unravel_index(lin, shape), axis=1).astype(np.int64)
    return Planted(truth, coords, evaluate(truth, coords), shape, k)


def recovery_errors(
    n: int,
    nu: int,
    k: int,
    ratio: float,
    *,
    nonnegative: bool,
    seeds: range = range(10),
    n_restarts: int = 3,
    max_iter: int = 500,
) -> np.ndarray:
    """Relative errors of fit_cp_als over seeds (a run stopped at max_iter just counts)."""
    out = []
    for seed in seeds:
        p = planted(n, nu, k, ratio, seed, nonnegative=nonnegative)
        with warnings.catch_warnings():
            # Failures are measured by the error; a stalled run is one of them.
            warnings.simplefilter("ignore", ConvergenceWarning)
            fit = fit_cp_als(
                p.coords,
                p.values,
                p.shape,
                k,
                n_restarts=n_restarts,
                tol=1e-9,
                max_iter=max_iter,
                rng=seed,
            )
        out.append(relative_error(fit.cp, p.truth))
    return np.array(out)


RECOVERY_TOL = 1e-6

# Representative subset (the full grid is in the slow test below). Measured with 3
# restarts, tol 1e-9, 10 seeds: each of these recovers to < 1e-7 in 10 of 10 seeds.
# Gaussian factors are much harder at order >= 4 (see the slow tests): at N = 8 D only
# 2-7 of 10 seeds recover at n = 4 and none at n = 5, so they are not asserted at 8 D.
FAST_RECOVERY = [
    pytest.param(4, 8, 2, True, id="nonneg-n4-U8-k2"),
    pytest.param(5, 8, 2, True, id="nonneg-n5-U8-k2"),
    pytest.param(3, 10, 4, False, id="gauss-n3-U10-k4"),
]


@pytest.mark.parametrize(("n", "nu", "k", "nonnegative"), FAST_RECOVERY)
def test_planted_noise_free_recovery(n: int, nu: int, k: int, nonnegative: bool) -> None:
    errs = recovery_errors(n, nu, k, 8, nonnegative=nonnegative)
    ok = int(np.sum(errs < RECOVERY_TOL))
    assert ok >= 9, (
        f"n={n}, |U|={nu}, k={k}, nonnegative={nonnegative}, N = 8 D, 3 restarts: only {ok}/10 "
        f"seeds below {RECOVERY_TOL:g}; errors {np.array2string(errs, precision=2)}"
    )


# Gaussian order >= 4 at 8 D is a measured limitation (coherent, heavy-tailed entries:
# ALS from the svd and positive random starts lands in degenerate minima with one huge
# component); the slow tests print where Gaussian factors do recover.
FULL_GRID = [(n, nu, k) for n in (3, 4, 5) for nu in (8, 9, 10) for k in (2, 3, 4)]


@pytest.mark.slow
def test_planted_recovery_full_grid() -> None:
    """Every (n, |U|, k) in {3,4,5} x {8,9,10} x {2,3,4}, both factor families, N = 8 D.

    Asserted: >= 9/10 seeds below 1e-6 for nonnegative factors everywhere and for Gaussian
    factors at n = 3; the Gaussian n >= 4 counts are printed (they fall far short).
    Measured (max_iter 1000, extrapolated ALS, about 10 min): nonnegative 10/10 in 26 of
    the 27 configurations and 9/10 at (5, 8, 4) (one seed in a wrong minimum, error 0.18);
    Gaussian n = 3 10/10 everywhere, n = 4 2/10 to 8/10, n = 5 0/10 (errors up to 1e7:
    diverging, cancelling components; random Gaussian restarts, ridge continuation,
    reweighted least squares and Levenberg-Marquardt (scipy's trf) did no better at 8 D).
    """
    rows = []
    failures = []
    for nonneg in (True, False):
        for n, nu, k in FULL_GRID:
            errs = recovery_errors(n, nu, k, 8, nonnegative=nonneg, max_iter=1000)
            ok = int(np.sum(errs < RECOVERY_TOL))
            family = "nonneg" if nonneg else "gauss"
            rows.append(
                f"{family:7s} n={n} |U|={nu:2d} k={k}  {ok:2d}/10  max err {errs.max():.1e}"
            )
            if (nonneg or n == 3) and ok < 9:
                failures.append(rows[-1])
    print("\nplanted recovery at N = 8 D, 3 restarts\n" + "\n".join(rows))
    assert not failures, "recovery below 9/10:\n" + "\n".join(failures)


TABLE_CONFIGS = [(3, 10, 3), (4, 9, 3), (5, 10, 2), (5, 10, 4)]
TABLE_RATIOS = (1, 2, 4, 8, 16)


@pytest.mark.slow
def test_planted_success_rate_table() -> None:
    """Success rate (error < 1e-6, 10 seeds, 3 restarts) as N/D goes over 1, 2, 4, 8, 16.

    Measured (max_iter 1000, extrapolated ALS, about 9 min)::

        family  n |U| k   N= 1D  N= 2D  N= 4D  N= 8D  N=16D
        nonneg  3  10 3      0/10   9/10  10/10  10/10  10/10
        nonneg  4   9 3      0/10   8/10  10/10  10/10  10/10
        nonneg  5  10 2      0/10   3/10   9/10  10/10  10/10
        nonneg  5  10 4      0/10   8/10  10/10  10/10  10/10
        gauss   3  10 3      0/10   1/10   9/10  10/10  10/10
        gauss   4   9 3      0/10   0/10   0/10   2/10  10/10
        gauss   5  10 2      0/10   0/10   0/10   0/10   1/10
        gauss   5  10 4      0/10   0/10   0/10   0/10   0/10
    """
    lines = ["family  n |U| k   " + "  ".join(f"N={r:>2d}D" for r in TABLE_RATIOS)]
    table: dict[tuple[bool, int, int, int], list[int]] = {}
    for nonneg in (True, False):
        for n, nu, k in TABLE_CONFIGS:
            rates = [
                int(
                    np.sum(
                        recovery_errors(n, nu, k, r, nonnegative=nonneg, max_iter=1000)
                        < RECOVERY_TOL
                    )
                )
                for r in TABLE_RATIOS
            ]
            table[(nonneg, n, nu, k)] = rates
            family = "nonneg" if nonneg else "gauss"
            lines.append(f"{family:7s} {n} {nu:3d} {k}   " + "  ".join(f"{x:4d}/10" for x in rates))
    print("\n" + "\n".join(lines))
    for (nonneg, n, _, _), rates in table.items():
        # N = D entries cannot identify a generic tensor with missing slices; 8 D must.
        assert rates[0] <= 2, f"implausible recovery from N = D entries: {rates}"
        if nonneg:
            assert min(rates[3:]) >= 9, f"nonnegative, n={n}: {rates}"


# ---------------------------------------------------------------------- small problems
def small_problem(
    seed: int = 0,
    *,
    trailing: int = 0,
    noise: float = 0.05,
    shape: tuple[int, ...] = (5, 4, 3),
    samples: int = 45,
) -> dict[str, Any]:
    """A noisy rank-2 problem on ``shape`` (plus a trailing mode of size ``trailing``)."""
    rng = np.random.default_rng(seed)
    coords = np.unique(np.column_stack([rng.integers(0, s, samples) for s in shape]), axis=0)
    counts = rng.integers(1, 5, coords.shape[0])
    m = coords.shape[0]
    if trailing:
        dense = to_dense(random_cp((*shape, trailing), 2, rng=rng))
        values = dense[tuple(coords.T)] + noise * rng.standard_normal((m, trailing))
    else:
        truth = random_cp(shape, 2, rng=rng, nonnegative=True)
        values = evaluate(truth, coords) + noise * rng.standard_normal(m)
    return {"coords": coords, "values": values, "shape": shape, "counts": counts}


def simplex_problem(seed: int, d: int = 4, noise: float = 0.05) -> dict[str, Any]:
    """Noisy next-state rows of a generated P(s) (3 agents, |U| = 5, |S| = d)."""
    rng = np.random.default_rng(seed)
    mmdp = generate_mmdp(3, 5, d, transition_rank=3, rng=seed)
    coords = np.unique(rng.integers(0, 5, size=(60, 3)), axis=0)
    rows = mmdp.next_state_probs(np.zeros(coords.shape[0], np.int64), coords)
    noisy = rows + noise * rng.dirichlet(np.ones(d), coords.shape[0])
    return {
        "coords": coords,
        "values": noisy / noisy.sum(axis=1, keepdims=True),
        "shape": (5, 5, 5),
        "counts": rng.integers(1, 5, coords.shape[0]),
        "simplex": True,
    }


BLOCK_SHAPE = (40, 40, 3, 2)

VARIANTS: dict[str, Callable[[], dict[str, Any]]] = {
    "scalar": lambda: small_problem(0),
    "trailing": lambda: small_problem(1, trailing=3),
    "simplex": lambda: simplex_problem(2),
    # Sweeps take blocks of modes whose joint actions number <= 4096: (40, 40) and (3, 2).
    "blocks": lambda: small_problem(3, shape=BLOCK_SHAPE, samples=150),
    "blocks-trailing": lambda: small_problem(4, trailing=3, shape=BLOCK_SHAPE, samples=150),
    # With blocks of at most 12 cells: (5,), (4, 3) and (3, 2), a middle block of two modes.
    "three-blocks": lambda: {
        **small_problem(5, shape=(5, 4, 3, 3, 2), samples=120),
        "block_cells": 12,
        "block_modes": [(0,), (1, 2), (3, 4)],
    },
}


def fit_quietly(pb: dict[str, Any], rank: int, **kw: Any) -> CPFit:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return fit_cp_als(
            pb["coords"],
            pb["values"],
            pb["shape"],
            rank,
            counts=pb["counts"],
            simplex_rows=pb.get("simplex", False),
            **kw,
        )


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("init", [*INITS, "cp"])
@pytest.mark.parametrize("ridge", [1e-3, 0.3])
def test_objective_is_monotone(variant: str, init: str, ridge: float) -> None:
    pb = VARIANTS[variant]()
    start: Any = init
    if init == "cp":  # a warm start from a short fit with a different ridge
        start = fit_quietly(pb, 2, ridge=3.0, max_iter=3, rng=5).cp
    fit = fit_quietly(pb, 2, ridge=ridge, init=start, max_iter=60, tol=1e-14, rng=3)
    losses = fit.losses
    assert losses.shape == (fit.n_iter + 1,)
    rises = np.flatnonzero(losses[1:] > losses[:-1] * (1 + 1e-10) + 1e-12)
    assert rises.size == 0, (
        f"{variant}/{init}/ridge={ridge}: objective rose at sweeps {rises[:5]}: "
        f"{losses[rises[0]]:.15g} -> {losses[rises[0] + 1]:.15g}"
    )
    if init != "cp":
        assert losses[-1] < 0.9 * losses[0], "the sweeps must improve on the initialisation"
    assert fit.loss == losses[-1]


def balanced_factors(cp: CPTensor, trailing: bool) -> list[np.ndarray]:
    """The fit's internal parametrisation: weights spread evenly over the (updated) modes."""
    mats = list(cp.factors)  # the trailing factor C is one of the balanced modes too
    w = cp.weights
    per = np.abs(w) ** (1.0 / len(mats))
    out = [f * per[None, :] for f in mats]
    out[0] = out[0] * np.sign(w)[None, :]
    return out


def objective_and_grad(
    mats: list[np.ndarray],
    coords: np.ndarray,
    y: np.ndarray,
    c: np.ndarray,
    ridge: float,
    trailing: bool,
) -> tuple[float, list[np.ndarray]]:
    """sum_j c_j ||y_j - T(u_j, .)||^2 + ridge sum_i ||A_i||^2 and its gradient, by hand."""
    n = coords.shape[1]
    acts = mats[:n]
    cmat = mats[n] if trailing else np.ones((1, acts[0].shape[1]))
    y2 = y if y.ndim == 2 else y[:, None]
    rows = [a[coords[:, i]] for i, a in enumerate(acts)]
    z = np.prod(rows, axis=0)  # (m, k)
    resid = y2 - z @ cmat.T  # (m, d)
    f = float(np.sum(c[:, None] * resid**2)) + ridge * sum(float(np.sum(a * a)) for a in mats)
    g_z = -2.0 * (c[:, None] * resid) @ cmat  # d f / d z, (m, k)
    grads = []
    for i, a in enumerate(acts):
        others = np.prod([rows[j] for j in range(n) if j != i], axis=0)
        g = np.zeros_like(a)
        np.add.at(g, coords[:, i], g_z * others)
        grads.append(g + 2.0 * ridge * a)
    if trailing:
        grads.append(-2.0 * (c[:, None] * resid).T @ z + 2.0 * ridge * cmat)
    return f, grads


@pytest.mark.parametrize("variant", ["scalar", "trailing"])
def test_fit_is_the_minimiser_of_its_objective(variant: str) -> None:
    """Dense reference for the normal equations: gradient ~ 0, and BFGS finds nothing lower."""
    pb = VARIANTS[variant]()
    trailing = variant == "trailing"
    ridge = 0.05
    coords, y, c = pb["coords"], pb["values"], pb["counts"].astype(float)
    fit = fit_quietly(pb, 2, ridge=ridge, max_iter=20000, tol=1e-13, rng=0)
    mats = balanced_factors(fit.cp, trailing)
    f0, g0 = objective_and_grad(mats, coords, y, c, ridge, trailing)
    assert f0 == pytest.approx(fit.loss, rel=1e-9), "reported loss is not the stated objective"

    shapes = [m.shape for m in mats]
    sizes = [math.prod(s) for s in shapes]

    def unpack(x: np.ndarray) -> list[np.ndarray]:
        parts = np.split(x, np.cumsum(sizes)[:-1])
        return [p.reshape(s) for p, s in zip(parts, shapes, strict=True)]

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        val, grads = objective_and_grad(unpack(x), coords, y, c, ridge, trailing)
        return val, np.concatenate([g.ravel() for g in grads])

    x0 = np.concatenate([m.ravel() for m in mats])
    # The hand-written gradient is itself checked against finite differences.
    rng = np.random.default_rng(1)
    xr = x0 + 0.3 * rng.standard_normal(x0.shape)
    num = scipy.optimize.approx_fprime(xr, lambda x: fun(x)[0], 1e-7)
    np.testing.assert_allclose(fun(xr)[1], num, rtol=1e-4, atol=1e-4 * np.abs(num).max())

    g_fit = fun(x0)[1]
    g_far = fun(xr)[1]
    assert np.linalg.norm(g_fit) < 1e-6 * np.linalg.norm(g_far), (
        f"ALS fixed point is not stationary: |grad| = {np.linalg.norm(g_fit):.2e} "
        f"(vs {np.linalg.norm(g_far):.2e} at a perturbed point)"
    )
    res = scipy.optimize.minimize(fun, x0, jac=True, method="BFGS", options={"gtol": 1e-10})
    assert res.fun >= f0 * (1 - 1e-9), f"BFGS went lower than ALS: {res.fun} < {f0}"
    # From a perturbed start BFGS comes back to the same tensor.
    res = scipy.optimize.minimize(
        fun,
        x0 + 1e-3 * rng.standard_normal(x0.shape),
        jac=True,
        method="BFGS",
        options={"gtol": 1e-10, "maxiter": 5000},
    )
    back = CPTensor((np.ones(2), unpack(res.x)))
    assert relative_error(back, fit.cp) < 1e-5, "BFGS minimiser differs from the ALS fit"
    assert abs(res.fun - f0) <= 1e-8 * f0


@pytest.mark.parametrize("seed", range(4))
def test_extrapolation_saves_sweeps_and_keeps_the_loss_monotone(seed: int) -> None:
    """Fully observed rank-4 tensors with collinear uniform factors, same random start.

    Measured (6 seeds): 340-843 sweeps plain, 202-497 extrapolated (0.58-0.61x), both to
    relative error < 1e-7.
    """
    shape = (10, 10, 10)
    coords = np.stack(np.unravel_index(np.arange(1000), shape), axis=1).astype(np.int64)
    truth = random_cp(shape, 4, rng=np.random.default_rng(seed), nonnegative=True)
    values = evaluate(truth, coords)
    fits = {
        ex: fit_cp_als(
            coords,
            values,
            shape,
            4,
            init="random",
            max_iter=5000,
            tol=1e-9,
            extrapolate=ex,
            rng=seed,
        )
        for ex in (False, True)
    }
    for fit in fits.values():
        assert fit.converged
        assert relative_error(fit.cp, truth) < 1e-6
        assert np.all(np.diff(fit.losses) <= 1e-12 * fit.losses[:-1])
    assert fits[True].n_iter <= 0.75 * fits[False].n_iter, (fits[True].n_iter, fits[False].n_iter)


def test_more_restarts_never_hurt() -> None:
    pb = VARIANTS["scalar"]()
    one = fit_quietly(pb, 2, ridge=1e-3, n_restarts=1, max_iter=300, rng=4)
    many = fit_quietly(pb, 2, ridge=1e-3, n_restarts=4, max_iter=300, rng=4)
    # Restart 0 is the same run in both (streams come from rng.spawn).
    assert many.loss <= one.loss * (1 + 1e-12)
    assert 0 <= many.restart < 4
    assert one.restart == 0


# ---------------------------------------------------------------------- determinism, warnings
@pytest.mark.parametrize("init", INITS)
def test_seed_determinism(init: str) -> None:
    pb = VARIANTS["trailing"]()
    a = fit_quietly(pb, 2, init=init, n_restarts=2, max_iter=40, rng=11)
    b = fit_quietly(pb, 2, init=init, n_restarts=2, max_iter=40, rng=np.random.default_rng(11))
    for fa, fb in zip(a.cp.factors, b.cp.factors, strict=True):
        np.testing.assert_array_equal(fa, fb)
    np.testing.assert_array_equal(a.cp.weights, b.cp.weights)
    np.testing.assert_array_equal(a.losses, b.losses)
    c = fit_quietly(pb, 2, init=init, n_restarts=2, max_iter=40, rng=12)
    assert not np.array_equal(a.losses, c.losses), "a different seed must change the fit"


def test_cv_seed_determinism() -> None:
    pb = VARIANTS["scalar"]()
    args = (pb["coords"], pb["values"], pb["shape"], 2)
    a = fit_cp_als_cv(*args, counts=pb["counts"], rng=5)
    b = fit_cp_als_cv(*args, counts=pb["counts"], rng=5)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.cp.weights, b.cp.weights)
    assert a.ridge == b.ridge


def test_convergence_warning_at_max_iter() -> None:
    pb = VARIANTS["scalar"]()
    with pytest.warns(ConvergenceWarning, match=r"max_iter=2\b") as record:
        fit = fit_cp_als(pb["coords"], pb["values"], pb["shape"], 2, max_iter=2, tol=1e-12, rng=0)
    assert not fit.converged
    assert fit.n_iter == 2
    assert fit.losses.shape == (3,)
    assert record[0].filename == __file__, "stacklevel must point at the caller"


def test_cv_convergence_warning_points_at_caller() -> None:
    pb = VARIANTS["scalar"]()
    with pytest.warns(ConvergenceWarning, match="max_iter=1") as record:
        fit_cp_als_cv(pb["coords"], pb["values"], pb["shape"], 2, max_iter=1, tol=1e-12, rng=0)
    assert record[0].filename == __file__


def test_converged_fit_does_not_warn() -> None:
    pb = VARIANTS["scalar"]()
    fit = fit_cp_als(pb["coords"], pb["values"], pb["shape"], 2, tol=1e-4, rng=0)
    assert fit.converged
    assert fit.n_iter < 500


# ---------------------------------------------------------------------- simplex rows
def all_joint_actions(shape: tuple[int, ...]) -> np.ndarray:
    return np.stack(np.unravel_index(np.arange(math.prod(shape)), shape), axis=1)


@pytest.mark.parametrize("cv", [False, True])
def test_simplex_rows_sum_to_one_everywhere_small(cv: bool) -> None:
    pb = VARIANTS["simplex"]()
    args = (pb["coords"], pb["values"], pb["shape"], 2)
    if cv:
        est = fit_cp_als_cv(*args, counts=pb["counts"], simplex_rows=True, rng=0).cp
    else:
        est = fit_quietly(pb, 2, ridge=1e-3, max_iter=200, rng=0).cp
    dense = to_dense(est)
    assert dense.shape == (*pb["shape"], pb["values"].shape[1])
    dev = np.abs(dense.sum(axis=-1) - 1.0).max()
    assert dev < 1e-12, f"fibres do not sum to one: max deviation {dev:.2e}"
    assert row_sum_deviation(est) < 1e-12
    check_intercept(est)


def check_intercept(cp: CPTensor) -> None:
    """Component 0 is q_0: weight 1, constant action factors, a distribution over s'."""
    *acts, last = cp.factors
    assert cp.weights[0] == 1.0
    for f in acts:
        np.testing.assert_array_equal(f[:, 0], 1.0)
    assert abs(last[:, 0].sum() - 1.0) < 1e-12, "q_0 must sum to one"
    free = last[:, 1:].sum(axis=0)
    assert np.abs(free).max() < 1e-12, f"free components must sum to zero over s': {free}"


def test_simplex_rows_large_without_densifying() -> None:
    """(10,)*6 x 3: 3 10^6 entries; the row sums are checked in CP form only."""
    m = generate_mmdp(6, 10, 3, transition_rank=3, rng=0)
    p = m.transition(0)
    rng = np.random.default_rng(1)
    coords = np.unique(rng.integers(0, 10, size=(3000, 6)), axis=0)
    rows = m.next_state_probs(np.zeros(coords.shape[0], np.int64), coords)
    np.testing.assert_allclose(rows.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    # ALS is slow on the generator's weak gates (thousands of sweeps to converge): 30 sweeps
    # are enough to check the constraint, which holds after every sweep.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_cp_als(coords, rows, (10,) * 6, 2, simplex_rows=True, max_iter=30, rng=2)
    dev = row_sum_deviation(fit.cp)
    assert dev < 1e-10, f"row sums off by {dev:.2e} (RMS over all 10^6 joint actions)"
    check_intercept(fit.cp)
    assert fit.loss < fit.losses[0]
    assert p.factors[-1].shape == fit.cp.factors[-1].shape


# ---------------------------------------------------------------------- unfolding_gram
@pytest.mark.parametrize("trailing", [0, 2])
def test_unfolding_gram_equals_dense(trailing: int) -> None:
    rng = np.random.default_rng(0)
    shape = (3, 4, 5)
    coords = np.unique(np.column_stack([rng.integers(0, s, 40) for s in shape]), axis=0)
    values = rng.standard_normal((coords.shape[0], trailing) if trailing else coords.shape[0])
    dense = np.zeros((*shape, trailing) if trailing else shape)
    dense[tuple(coords.T)] = values
    for mode in range(dense.ndim):
        x = unfold(dense, mode)
        got = unfolding_gram(coords, values, shape, mode)
        np.testing.assert_allclose(got, x @ x.T, rtol=1e-12, atol=1e-12, err_msg=f"mode {mode}")


def test_ridge_unit_formula() -> None:
    y = np.array([0.5, 1.5, 2.0])
    c = np.array([1.0, 2.0, 3.0])
    power = float(np.sum(c * y * y) / c.sum())
    want = power / (math.sqrt(power) / 2) ** (2.0 / 3)
    assert ridge_unit(y, c, 2, 3) == pytest.approx(want, rel=1e-14)
    rows = np.array([[0.2, 0.8], [0.5, 0.5]])
    p2 = float(np.mean(np.sum(rows**2, axis=1)))
    assert ridge_unit(rows, None, 1, 4) == pytest.approx(p2 / math.sqrt(p2) ** 0.5, rel=1e-14)
    assert ridge_unit(np.zeros(4), None, 2, 3) == 1.0


# ---------------------------------------------------------------------- bad input
GOOD = {
    "coords": np.array([[0, 1], [1, 2], [2, 0]]),
    "values": np.array([0.1, 0.2, 0.3]),
    "shape": (3, 3),
    "rank": 1,
}

BAD_INPUT = [
    ({"rank": 0}, ValueError, "'rank' parameter of fit_cp_als"),
    ({"rank": 1.5}, TypeError, "'rank' parameter of fit_cp_als"),
    ({"values": np.array([0.1, np.nan, 0.3])}, ValueError, "'values'.*NaN"),
    ({"values": np.array([0.1, np.inf, 0.3])}, ValueError, "'values'.*infinity"),
    ({"values": np.ones(4)}, ValueError, "'values'"),
    ({"coords": np.array([0, 1, 2])}, ValueError, "'coords'"),
    ({"coords": np.array([[0, 1, 2], [1, 2, 0], [0, 0, 0]])}, ValueError, "'coords'"),
    ({"coords": np.array([[0.0, 1.0], [1.0, 2.0], [2.0, 0.0]])}, ValueError, "'coords'"),
    ({"coords": np.array([[0, 1], [1, 3], [2, 0]])}, ValueError, "'coords'.*inside the shape"),
    ({"coords": np.array([[0, 1], [-1, 2], [2, 0]])}, ValueError, "'coords'.*inside the shape"),
    ({"coords": np.zeros((0, 2), int), "values": np.zeros(0)}, ValueError, "'coords' is empty"),
    ({"counts": np.array([1.0, -1.0, 2.0])}, ValueError, "'counts'"),
    ({"counts": np.array([1.0, 2.0])}, ValueError, "'counts'"),
    ({"counts": np.array([1.0, np.nan, 2.0])}, ValueError, "'counts'"),
    ({"shape": (3, 0)}, ValueError, "'shape'"),
    ({"max_iter": 0}, ValueError, "'max_iter'"),
    ({"tol": 0.0}, ValueError, "'tol'"),
    ({"init": "kmeans"}, ValueError, "'init' parameter of fit_cp_als must be one of"),
    ({"init": CPTensor((np.ones(1), [np.ones((3, 1))] * 3))}, ValueError, "'init'.*shape"),
    ({"init": CPTensor((np.ones(2), [np.ones((3, 2))] * 2))}, ValueError, "'init'.*components"),
    ({"simplex_rows": True}, ValueError, "simplex_rows"),
    (
        {"simplex_rows": True, "values": np.array([[0.5, 0.4], [0.5, 0.5], [1.0, 0.0]])},
        ValueError,
        "simplex_rows.*'values' to sum to one",
    ),
]


@pytest.mark.parametrize("fit", [fit_cp_als, fit_cp_als_cv], ids=["als", "cv"])
@pytest.mark.parametrize(("change", "error", "match"), BAD_INPUT)
def test_bad_input(
    fit: Callable[..., Any], change: dict[str, Any], error: type, match: str
) -> None:
    kw = {**GOOD, **change}
    if fit is fit_cp_als_cv:
        if "ridge" in kw or "n_restarts" in kw:
            pytest.skip("not a parameter of fit_cp_als_cv")
        match = match.replace("of fit_cp_als", "of fit_cp_als_cv")
    args = [kw.pop(k) for k in ("coords", "values", "shape", "rank")]
    with pytest.raises(error, match=match):
        fit(*args, **kw, rng=0)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"holdout": 0.0}, "'holdout'"),
        ({"holdout": 0.7}, "'holdout'"),
        ({"ridges": [1.0, -1.0]}, "'ridges'"),
        ({"ridges": [np.nan]}, "'ridges'"),
        ({"ridges": []}, "'ridges'"),
        ({"path_tol": 0.0}, "'path_tol'"),
    ],
)
def test_cv_bad_input(change: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        fit_cp_als_cv(GOOD["coords"], GOOD["values"], GOOD["shape"], 1, **change)


# ---------------------------------------------------------------------- fit_cp_als_cv
def test_cv_candidate_zero_is_the_constant_tensor() -> None:
    """Pure noise around a constant: the constant candidate (ridge inf) must win."""
    rng = np.random.default_rng(0)
    coords = np.unique(rng.integers(0, 6, size=(200, 3)), axis=0)
    y = 3.0 + rng.standard_normal(coords.shape[0])
    c = rng.integers(1, 4, coords.shape[0])
    cv = fit_cp_als_cv(coords, y, (6, 6, 6), 2, counts=c, rng=0)
    assert isinstance(cv, CVFit)
    assert cv.ridges.shape == cv.scores.shape == (len(RIDGE_GRID) + 1,)
    assert cv.ridges[0] == np.inf
    assert np.all(np.diff(cv.ridges[1:]) < 0)
    assert int(np.argmin(cv.scores)) == 0, f"constant did not win on pure noise: {cv.scores}"
    assert cv.ridge == cv.fit.ridge == np.inf
    assert cv.fit.converged
    assert cp_rank(cv.cp) == 1
    probe = rng.integers(0, 6, size=(50, 3))
    np.testing.assert_allclose(evaluate(cv.cp, probe), (c @ y) / c.sum(), rtol=1e-13)


@pytest.mark.parametrize("simplex", [False, True])
def test_cv_constant_candidate_is_exact_on_constant_data(simplex: bool) -> None:
    """Constant data: candidate 0 fits the held-out entries exactly (score ~0) and wins."""
    rng = np.random.default_rng(1)
    coords = np.unique(rng.integers(0, 5, size=(80, 3)), axis=0)
    c = rng.integers(1, 4, coords.shape[0])
    q = np.array([0.2, 0.5, 0.3])
    values = np.tile(q, (coords.shape[0], 1)) if simplex else np.full(coords.shape[0], 0.7)
    cv = fit_cp_als_cv(coords, values, (5, 5, 5), 2, counts=c, simplex_rows=simplex, rng=0)
    assert cv.scores[0] < 1e-25, f"the constant candidate misfits constant data: {cv.scores}"
    # Whichever candidate wins (ALS fits can tie at rounding level), the fit is the constant.
    dense = to_dense(cv.cp)
    want = np.broadcast_to(q, dense.shape) if simplex else np.full(dense.shape, 0.7)
    np.testing.assert_allclose(dense, want, rtol=1e-12, atol=1e-14)
    if simplex:
        assert row_sum_deviation(cv.cp) < 1e-12


@pytest.mark.parametrize("seed", range(3))
def test_cv_noise_free_picks_tiny_ridge_and_recovers(seed: int) -> None:
    p = planted(4, 8, 2, 8, seed, nonnegative=True)
    cv = fit_cp_als_cv(p.coords, p.values, p.shape, 2, tol=1e-10, max_iter=3000, rng=seed)
    err = relative_error(cv.cp, p.truth)
    assert cv.ridge == cv.ridges[-1], f"noise-free data should pick the smallest ridge: {cv.ridge}"
    assert err < RECOVERY_TOL, f"seed {seed}: CV fit error {err:.2e}; scores {cv.scores}"
    # The final refit keeps all k components (a collapsed one is a fixed point of ALS).
    assert np.all(np.abs(cv.cp.weights) > 1e-3 * np.abs(cv.cp.weights).max())


@pytest.mark.parametrize("simplex", [False, True])
def test_refit_keeps_the_validated_ridge_and_uses_every_entry(simplex: bool) -> None:
    """A fit validated on 80 % of the entries, refitted on all of them at its ridge: the
    ridge and validation curve are kept, the refit (warm-started) fits every entry at least
    as well as the candidate, and the candidate is what a drifted refit falls back to."""
    rng = np.random.default_rng(4)
    shape, k = (6, 5, 4), 2
    if simplex:
        truth = random_cp((*shape, 3), k, rng=rng, nonnegative=True)
        coords = np.unique(rng.integers(0, shape, size=(100, 3)), axis=0)
        values = evaluate_fibers(truth, coords, mode=-1)
        values = values / values.sum(axis=1, keepdims=True)
        values = values + 0.02 * rng.standard_normal(values.shape)
        values = np.abs(values) / np.abs(values).sum(axis=1, keepdims=True)
    else:
        truth = random_cp(shape, k, rng=rng, nonnegative=True)
        coords = np.unique(rng.integers(0, shape, size=(100, 3)), axis=0)
        values = evaluate(truth, coords) * (1.0 + 0.02 * rng.standard_normal(coords.shape[0]))
    m = coords.shape[0]
    c = rng.integers(1, 4, m).astype(float)
    train = rng.permutation(m)[: int(0.8 * m)]
    kw: dict[str, Any] = {"simplex_rows": simplex, "max_iter": 3000}
    cand = fit_cp_als_cv(coords[train], values[train], shape, k, counts=c[train], rng=0, **kw)
    assert np.isfinite(cand.ridge), cand.scores
    out = refit_cp_als(coords, values, shape, cand, counts=c, rng=1, **kw)
    assert out.ridge == cand.ridge
    assert out.fit.ridge == cand.ridge
    np.testing.assert_array_equal(out.scores, cand.scores)
    assert out.cp.weights.shape == cand.cp.weights.shape

    def loss(cp: CPTensor) -> float:
        pred = evaluate_fibers(cp, coords, mode=-1) if simplex else evaluate(cp, coords)
        return float(c @ ((pred - values) ** 2).reshape(m, -1).sum(axis=1))

    assert loss(out.cp) < loss(cand.cp)
    # The constant candidate (ridge inf) is recomputed on all the entries.
    const = CVFit(
        CPFit(constant_cp(0.0, shape), 0, np.array([np.nan]), True, np.inf, 0),
        cand.ridges,
        cand.scores,
        np.inf,
    )
    if not simplex:
        out0 = refit_cp_als(coords, values, shape, const, counts=c, rng=1)
        np.testing.assert_allclose(evaluate(out0.cp, coords[:3]), (c @ values) / c.sum())
        assert out0.ridge == np.inf
    with pytest.raises(TypeError, match="'chosen' parameter of refit_cp_als must be a fit_cp"):
        refit_cp_als(coords, values, shape, cand.cp, counts=c)
    other = (*shape[:-1], shape[-1] + 1)
    with pytest.raises(ValueError, match="'chosen' parameter of refit_cp_als must be a fit of"):
        refit_cp_als(coords, values, other, cand, counts=c, **kw)
    # Warm-started: one sweep from the candidate stays next to it (a fresh start does not).
    with pytest.warns(ConvergenceWarning):
        one = refit_cp_als(coords, values, shape, cand, counts=c, rng=1, **{**kw, "max_iter": 1})
    assert loss(one.cp) <= loss(cand.cp) * (1 + 1e-9)


def test_refit_that_drifts_into_a_wild_extrapolation_keeps_the_candidate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from tesseract_mb.estimators import _als_path

    p = planted(3, 6, 2, 4, 0, nonnegative=True)
    train = np.arange(p.coords.shape[0]) % 5 != 0
    cand = fit_cp_als_cv(p.coords[train], p.values[train], p.shape, 2, max_iter=3000, rng=0)
    monkeypatch.setattr(_als_path, "_extrapolates", lambda cp, y_max: True)
    out = refit_cp_als(p.coords, p.values, p.shape, cand, rng=0)
    assert out.fit is cand.fit


# ---------------------------------------------------------------------- noisy recovery
@dataclass(frozen=True)
class NoisyRun:
    ratio: float
    seed: int
    als: float
    floor: float
    tabular: float


N5, U10, K2 = 5, 10, 2
D_REWARD = degrees_of_freedom(K2, N5, U10)  # 92


def noisy_run(ratio: float, seed: int) -> NoisyRun:
    """Bernoulli rewards of a generated rank-2 R at N = ratio D uniform joint actions."""
    r_cp = generate_mmdp(N5, U10, 1, reward_rank=K2, rng=seed).reward(0)
    dense = to_dense(r_cp)  # 10^5 entries: fine in a test
    rms = math.sqrt(float(np.mean(dense**2)))
    n_samples = int(ratio * D_REWARD)
    floor = math.sqrt(float(np.mean(dense * (1 - dense))) * D_REWARD / n_samples) / rms
    rng = np.random.default_rng([seed, int(ratio)])
    acts = rng.integers(0, U10, size=(n_samples, N5))
    y = (rng.random(n_samples) < dense[tuple(acts.T)]).astype(float)
    lin = np.ravel_multi_index(tuple(acts.T), dense.shape)
    keys, inv, cnt = np.unique(lin, return_inverse=True, return_counts=True)
    means = np.bincount(inv.ravel(), weights=y) / cnt
    coords = np.stack(np.unravel_index(keys, dense.shape), axis=1)
    tab = np.zeros(dense.size)
    tab[keys] = means  # zero-filled tabular estimate
    tab_err = float(np.linalg.norm(tab - dense.ravel()) / np.linalg.norm(dense))
    cv = fit_cp_als_cv(coords, means, dense.shape, K2, counts=cnt, rng=seed)
    return NoisyRun(ratio, seed, relative_error(cv.cp, r_cp), floor, tab_err)


@pytest.mark.parametrize("seed", range(5))
def test_cv_beats_tabular_on_scarce_bernoulli_data(seed: int) -> None:
    run = noisy_run(5, seed)
    assert run.als < run.tabular, f"N = 5 D, seed {seed}: ALS {run.als:.3f} >= tabular"


def noisy_table(ratios: tuple[float, ...], seeds: range, slope_from: float) -> float:
    runs = [noisy_run(r, s) for r in ratios for s in seeds]
    lines = [" N/D   seed    ALS    floor  ALS/floor  tabular"]
    lines += [
        f"{r.ratio:5g}  {r.seed:4d}  {r.als:.4f}  {r.floor:.4f}  {r.als / r.floor:8.2f}  "
        f"{r.tabular:.3f}"
        for r in runs
    ]
    means = {q: float(np.mean([r.als for r in runs if r.ratio == q])) for q in ratios}
    floors = {q: float(np.mean([r.floor for r in runs if r.ratio == q])) for q in ratios}
    lines.append(
        "mean: " + ", ".join(f"{q:g}D {means[q]:.4f} (floor {floors[q]:.4f})" for q in ratios)
    )
    fit_n = [q for q in ratios if q >= slope_from]
    slope = float(np.polyfit(np.log(fit_n), np.log([means[q] for q in fit_n]), 1)[0])
    lines.append(
        f"log-log slope of the mean ALS error over N = {fit_n[0]:g}D..{fit_n[-1]:g}D: {slope:.3f}"
    )
    print("\n" + "\n".join(lines))
    for r in runs:
        tag = f"N = {r.ratio:g} D, seed {r.seed}"
        assert r.als <= r.tabular, f"{tag}: ALS {r.als:.4f} above tabular {r.tabular:.4f}"
        if r.ratio >= 50:
            assert r.als <= 2 * r.floor, f"{tag}: ALS {r.als:.4f} > 2 x floor {r.floor:.4f}"
        if r.ratio == 1000:
            assert r.als * 10 <= r.tabular, f"{tag}: ALS {r.als:.4f} not 10x below tabular"
    assert -0.75 <= slope <= -0.3, f"slope {slope:.3f} outside [-0.75, -0.3]"
    return slope


def test_noisy_recovery_acceptance() -> None:
    """n = 5, |U| = 10, k = 2, Bernoulli rewards, 2 seeds (the slow test has the full table)."""
    noisy_table((5, 20, 50, 200, 1000), range(2), slope_from=50)


@pytest.mark.slow
def test_noisy_recovery_acceptance_full() -> None:
    """6 seeds, slope fitted over 50 D..2000 D. Measured mean ALS error (floor):

    5 D 0.307 (0.572), 20 D 0.236 (0.286), 50 D 0.135 (0.181), 100 D 0.090 (0.128),
    200 D 0.073 (0.090), 500 D 0.048 (0.057), 1000 D 0.036 (0.040), 2000 D 0.031 (0.029);
    ALS / floor 0.61-0.91 from 50 D to 200 D, <= 1.14 at 1000 D, 0.85-1.35 at 2000 D;
    tabular 0.91-1.16 throughout; slope -0.405 (the fast variant, 2 seeds over
    50 D..1000 D: -0.444). The flattening at 2000 D is the validation keeping a rank-1 fit
    (second weight 0): the generator's second component (weight ~0.19, factors nearly
    collinear with the first) does not pay for itself on held-out entries yet, and refits
    of 5000 sweeps, or from the truth, end no better. Asserted: the acceptance range
    [-0.6, -0.4] for the slope, besides the per-run bounds of noisy_table.
    """
    slope = noisy_table((5, 20, 50, 100, 200, 500, 1000, 2000), range(6), slope_from=50)
    assert -0.6 <= slope <= -0.4, f"slope {slope:.3f}"


# ---------------------------------------------------------------------- fast paths vs plain
# The sweep works on sqrt(c)-weighted (k, m) products from prefix / suffix gathers, sorts each
# mode once (a training split inherits the sort), folds the rebalancing multipliers into the
# k x k normal equations, assembles them pairwise (k <= 3) or by one GEMM per action (k > 3)
# and solves 1x1 / 2x2 systems in closed form. The reference below is the textbook sweep:
# per action a dense least-squares system, then an explicit rebalancing of every factor.
def plain_rebalance(mats: list[np.ndarray]) -> list[np.ndarray]:
    norms = np.array([np.linalg.norm(f, axis=0) for f in mats])
    alive = np.all(norms > 0, axis=0)
    safe = np.where(alive, norms, 1.0)
    target = np.prod(safe, axis=0) ** (1.0 / len(mats))
    return [f * np.where(alive, target / s, 1.0) for f, s in zip(mats, safe, strict=True)]


def plain_sweep(
    a: list[np.ndarray],
    cmat: np.ndarray,
    q0: np.ndarray,
    pb: dict[str, Any],
    ridge: float,
    trailing: bool,
    simplex: bool,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    coords, c = pb["coords"], pb["counts"].astype(float)
    y = pb["values"] if trailing else pb["values"][:, None]
    n, k = len(a), cmat.shape[1]
    for j in range(n):
        z = np.prod([a[i][coords[:, i]] for i in range(n) if i != j], axis=0)
        z = z if n > 1 else np.ones((coords.shape[0], k))
        t = (y - q0) @ cmat
        new = np.zeros_like(a[j])
        for u in range(a[j].shape[0]):
            rows = coords[:, j] == u
            if rows.any():
                gram = (z[rows].T * c[rows]) @ z[rows] * (cmat.T @ cmat) + ridge * np.eye(k)
                new[u] = np.linalg.solve(gram, (c[rows, None] * z[rows] * t[rows]).sum(axis=0))
        a[j] = new
        mats = plain_rebalance(a + ([cmat] if trailing else []))
        a, cmat = mats[:n], (mats[n] if trailing else cmat)
    if trailing:
        z = np.prod([a[i][coords[:, i]] for i in range(n)], axis=0)
        rhs = ((y - q0) * c[:, None]).T @ z
        cmat = np.linalg.solve((z.T * c) @ z + ridge * np.eye(k), rhs.T).T
        if simplex:
            cmat = cmat - cmat.mean(axis=0, keepdims=True)
            q0 = ((y - z @ cmat.T).T @ c) / c.sum()
            q0 = q0 + (1.0 - q0.sum()) / q0.shape[0]
        mats = plain_rebalance([*a, cmat])
        a, cmat = mats[:n], mats[n]
    return a, cmat, q0


def plain_dense(
    a: list[np.ndarray], cmat: np.ndarray, q0: np.ndarray, shape: tuple[int, ...], trailing: bool
) -> np.ndarray:
    u = all_joint_actions(shape)
    z = np.prod([f[u[:, i]] for i, f in enumerate(a)], axis=0)
    if not trailing:
        return z.sum(axis=1).reshape(shape)
    return (q0[None, :] + z @ cmat.T).reshape(*shape, cmat.shape[0])


SWEEP_CASES = [
    pytest.param(variant, k, ridge, id=f"{variant}-k{k}-ridge{ridge:g}")
    for variant in ("scalar", "trailing", "simplex", "blocks", "blocks-trailing", "three-blocks")
    for k in (1, 2, 3, 4)
    for ridge in (1e-3, 0.3)
    if not (variant == "simplex" and k == 4)  # (5, 5, 5): k <= 3 free components fit
]


@pytest.mark.parametrize("piece_rows", [None, 7], ids=["one-piece", "pieces-of-7"])
@pytest.mark.parametrize(("variant", "k", "ridge"), SWEEP_CASES)
def test_sweeps_match_the_plain_reference(
    variant: str, k: int, ridge: float, piece_rows: int | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With pieces of 7 rows the sweeps sum every normal equation over the pieces."""
    import tesseract_mb.estimators._als_problem as problem_module
    import tesseract_mb.estimators.als as als_module

    if piece_rows is not None:
        monkeypatch.setattr(problem_module, "PIECE_ROWS", piece_rows)
    pb = VARIANTS[variant]()
    if "block_cells" in pb:
        # _BLOCK_CELLS is read by _Problem.blocks, in _als_problem since the split of als.py
        monkeypatch.setattr(problem_module, "_BLOCK_CELLS", pb["block_cells"])
        layout = als_module._Problem(
            pb["coords"].astype(np.int64),
            pb["values"],
            pb["counts"].astype(float),
            pb["shape"],
            False,
            False,
        ).cells(k)
        want = pb["block_modes"] if k <= 3 else [(j,) for j in range(len(pb["shape"]))]
        assert [b.modes for b in layout] == want
    trailing, simplex = pb["values"].ndim == 2, variant == "simplex"
    d = pb["values"].shape[1] if trailing else 1
    rng = np.random.default_rng(k)
    a = [rng.uniform(0.2, 1.0, (s, k)) for s in pb["shape"]]
    cmat = rng.standard_normal((d, k)) if trailing else np.ones((1, k))
    q0 = np.zeros(d)
    if simplex:
        cmat -= cmat.mean(axis=0, keepdims=True)
        q0 = np.full(d, 1.0 / d)
    factors = [*a, cmat] if trailing else a
    weights = np.ones(k)
    if simplex:  # the intercept is component 0, with constant action factors
        factors = [np.hstack([np.ones((f.shape[0], 1)), f]) for f in a] + [
            np.hstack([q0[:, None], cmat])
        ]
        weights = np.ones(k + 1)
    init = CPTensor((weights, factors))
    mats = plain_rebalance(a + ([cmat] if trailing else []))  # as the fit starts
    ref_a, ref_c = mats[: len(a)], (mats[-1] if trailing else cmat)
    for sweeps in (1, 2, 3):
        ref_a, ref_c, q0 = plain_sweep(ref_a, ref_c, q0, pb, ridge, trailing, simplex)
        fit = fit_quietly(pb, k, ridge=ridge, init=init, max_iter=sweeps, extrapolate=False)
        want = plain_dense(ref_a, ref_c, q0, pb["shape"], trailing)
        err = np.linalg.norm(to_dense(fit.cp) - want) / np.linalg.norm(want)
        assert err < 1e-10, f"{variant}, k={k}, ridge={ridge}: sweep {sweeps} off by {err:.1e}"


@pytest.mark.parametrize("k", [2, 4])
def test_objective_is_monotone_at_higher_rank(k: int) -> None:
    """k = 4 takes the per-action GEMM path of the normal equations (k = 2: pairwise)."""
    p = planted(4, 6, k, 3, 0, nonnegative=True)
    noisy = p.values + 0.05 * np.random.default_rng(0).standard_normal(p.values.shape)
    for ridge in (1e-6, 0.1):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            fit = fit_cp_als(p.coords, noisy, p.shape, k, ridge=ridge, max_iter=80, rng=1)
        rises = np.flatnonzero(fit.losses[1:] > fit.losses[:-1] * (1 + 1e-10) + 1e-12)
        assert rises.size == 0, f"k={k}, ridge={ridge}: objective rose at sweeps {rises[:5]}"


@pytest.mark.parametrize("rank", [2, 4])  # blocks of modes, and one mode per block
@pytest.mark.parametrize("variant", ["trailing", "blocks"])
def test_training_split_inherits_the_grouping(variant: str, rank: int) -> None:
    """A subset's per-block segments hold the rows a fresh sort of the subset would give."""
    from tesseract_mb.estimators.als import _Problem

    pb = VARIANTS[variant]()
    coords = pb["coords"].astype(np.int64)
    y, c = pb["values"], pb["counts"].astype(float)
    trailing = y.ndim == 2
    full = _Problem(coords, y, c, pb["shape"], trailing, False)
    rows = np.random.default_rng(0).permutation(coords.shape[0])[:30]
    sub, fresh = (
        full.subset(rows),
        _Problem(coords[rows], y[rows], c[rows], pb["shape"], trailing, False),
    )
    pairs = zip(sub.sweep_blocks(rank), fresh.sweep_blocks(rank), strict=True)
    for b, (g, h) in enumerate(pairs):
        assert g.modes == h.modes
        np.testing.assert_array_equal(g.groups.actions, h.groups.actions)
        np.testing.assert_array_equal(g.groups.starts, h.groups.starts)
        for digits, other in zip(g.digits, h.digits, strict=True):
            np.testing.assert_array_equal(digits, other)
        for lo, hi in zip(g.groups.starts, g.groups.stops, strict=True):
            assert set(g.groups.perm[lo:hi]) == set(h.groups.perm[lo:hi]), f"block {b}"
            assert np.all(g.col[g.groups.perm[lo:hi]] == g.col[g.groups.perm[lo]])
    if rank == 2:
        assert len(sub.sweep_blocks(rank)) < len(pb["shape"])  # some block has several modes
    else:  # above _PAIRWISE_MAX_RANK: one mode per block
        assert [b.modes for b in sub.sweep_blocks(rank)] == [(j,) for j in range(len(pb["shape"]))]
    np.testing.assert_array_equal(sub.yw, fresh.yw)


@pytest.mark.parametrize("variant", ["trailing", "blocks", "three-blocks"])
def test_a_cut_problem_is_cut_into_consecutive_pieces_and_subsets_inherit_them(
    variant: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Pieces are views of consecutive rows; a subset's pieces are those of its parent's
    pieces, grouped as a fresh sort of each would group them; the union of the cells."""
    import tesseract_mb.estimators._als_problem as problem_module
    from tesseract_mb.estimators.als import _Problem

    pb = VARIANTS[variant]()
    if "block_cells" in pb:
        monkeypatch.setattr(problem_module, "_BLOCK_CELLS", pb["block_cells"])
    monkeypatch.setattr(problem_module, "PIECE_ROWS", 16)
    coords = pb["coords"].astype(np.int64)
    y, c = pb["values"], pb["counts"].astype(float)
    trailing = y.ndim == 2
    full = _Problem(coords, y, c, pb["shape"], trailing, False)
    m = coords.shape[0]
    assert [p.m for p in full.pieces] == [16] * (m // 16) + ([m % 16] if m % 16 else [])
    assert all(np.shares_memory(p.idx, full.idx) for p in full.pieces)
    np.testing.assert_array_equal(
        np.concatenate([p.yw for p in full.pieces], axis=1),
        np.ascontiguousarray(y.reshape(m, -1).T * np.sqrt(c)),
    )
    rows = np.random.default_rng(0).permutation(m)[: m // 2]
    sub = full.subset(rows)
    piece_of = rows // 16
    kept = np.argsort(piece_of, kind="stable")
    np.testing.assert_array_equal(sub.idx, coords[rows[kept]])
    assert [p.m for p in sub.pieces] == np.bincount(piece_of)[np.unique(piece_of)].tolist()
    lo = 0
    for piece in sub.pieces:
        fresh = _Problem(
            sub.idx[lo : lo + piece.m],
            sub.y[lo : lo + piece.m],
            sub.c[lo : lo + piece.m],
            pb["shape"],
            trailing,
            False,
        )
        lo += piece.m
        for g, h in zip(piece.sweep_blocks(2), fresh.sweep_blocks(2), strict=True):
            np.testing.assert_array_equal(g.groups.actions, h.groups.actions)
            for a, b in zip(g.groups.starts, g.groups.stops, strict=True):
                assert set(g.groups.perm[a:b]) == set(h.groups.perm[a:b])
    for b, cells in enumerate(sub.cells(2)):
        union = np.unique(np.concatenate([p.sweep_blocks(2)[b].groups.actions for p in sub.pieces]))
        np.testing.assert_array_equal(cells.actions, union)


@pytest.mark.parametrize("variant", ["scalar", "simplex", "blocks-trailing"])
def test_fits_of_a_cut_problem_are_those_of_the_uncut_one(
    variant: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """fit_cp_als and fit_cp_als_cv with pieces of 9 rows: the same fit up to rounding."""
    import tesseract_mb.estimators._als_problem as problem_module
    from tesseract_mb.estimators.als import fit_cp_als_cv

    pb = VARIANTS[variant]()
    kw = dict(counts=pb["counts"], simplex_rows=pb.get("simplex", False), rng=3)
    args = (pb["coords"], pb["values"], pb["shape"], 2)
    whole = fit_quietly(pb, 2, ridge=1e-3, max_iter=60, rng=3)
    whole_cv = fit_cp_als_cv(*args, **kw)
    monkeypatch.setattr(problem_module, "PIECE_ROWS", 9)
    cut = fit_quietly(pb, 2, ridge=1e-3, max_iter=60, rng=3)
    cut_cv = fit_cp_als_cv(*args, **kw)
    assert cut.n_iter == whole.n_iter
    np.testing.assert_allclose(cut.losses, whole.losses, rtol=1e-9)
    np.testing.assert_allclose(to_dense(cut.cp), to_dense(whole.cp), rtol=1e-7, atol=1e-9)
    # The split's rows are regrouped piece by piece: the same entries, another order.
    if variant == "simplex":
        # The path's fits at the largest ridges collapse onto the constant, and where that
        # stops depends on rounding (a tie: with rng 5 or 6 the cut and uncut paths part
        # at one ridge, with or without the sorted split). The constant's score is exact.
        assert cut_cv.scores[0] == pytest.approx(whole_cv.scores[0], rel=1e-12)
        return
    np.testing.assert_allclose(cut_cv.scores, whole_cv.scores, rtol=1e-7)
    assert cut_cv.ridge == whole_cv.ridge
    np.testing.assert_allclose(to_dense(cut_cv.cp), to_dense(whole_cv.cp), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("variant", ["scalar", "simplex", "blocks-trailing"])
def test_paged_fits_are_those_held_in_memory_to_the_last_bit(
    variant: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Under paged_fits, a cut problem's arrays live on files whose pages every pass hands
    back: fit_cp_als, fit_cp_als_cv and refit_cp_als give the in-memory fits bit for bit."""
    import tesseract_mb.estimators._als_problem as problem_module
    from tesseract_mb._paged import Arena
    from tesseract_mb.estimators.als import fit_cp_als_cv, paged_fits, refit_cp_als

    pb = VARIANTS[variant]()
    kw = dict(counts=pb["counts"], simplex_rows=pb.get("simplex", False), rng=3)
    args = (pb["coords"], pb["values"], pb["shape"], 2)
    monkeypatch.setattr(problem_module, "PIECE_ROWS", 9)
    runs = []
    for paged in (False, True):
        with contextlib.ExitStack() as stack:
            if paged:
                assert stack.enter_context(paged_fits(tmp_path)) == Arena.available()
                assert problem_module._ARENA is not None or not Arena.available()
            plain = fit_quietly(pb, 2, ridge=1e-3, max_iter=60, rng=3)
            cv = fit_cp_als_cv(*args, **kw)
            re = refit_cp_als(*args[:3], cv, **kw)
            if paged and Arena.available():  # the problems were paged
                problem = problem_module._Problem(
                    np.asarray(pb["coords"]),
                    np.asarray(pb["values"], dtype=float).reshape(len(pb["coords"]), -1),
                    np.ones(len(pb["coords"])),
                    pb["shape"],
                    False,
                    False,
                )
                assert len(problem.pieces) > problem_module.RESIDENT_PIECES
                assert Arena.holds(problem.idx)
                assert Arena.holds(problem.pieces[-1].w)
                assert problem.pieces[0]._kept
                assert not problem.pieces[1]._kept  # more than two pieces: one resident
                assert not problem.pieces[-1]._kept
        runs.append((plain, cv, re))
    assert problem_module._ARENA is None
    assert list(tmp_path.iterdir()) == []  # the files are unlinked once mapped
    (plain, cv, re), (p_plain, p_cv, p_re) = runs
    np.testing.assert_array_equal(p_plain.losses, plain.losses)
    for a, b in ((p_plain.cp, plain.cp), (p_cv.cp, cv.cp), (p_re.cp, re.cp)):
        np.testing.assert_array_equal(a.weights, b.weights)
        for f, g in zip(a.factors, b.factors, strict=True):
            np.testing.assert_array_equal(f, g)
    np.testing.assert_array_equal(p_cv.scores, cv.scores)


def test_unfolding_gram_sums_repeated_entries_and_shared_columns() -> None:
    """Duplicate joint actions are summed; columns with one entry and with several mix."""
    rng = np.random.default_rng(3)
    shape = (4, 3, 5)
    coords = np.concatenate([rng.integers(0, s, (25, 1)) for s in shape], axis=1)
    coords = np.concatenate([coords, coords[:4]])  # four repeated joint actions
    values = rng.standard_normal((coords.shape[0], 2))
    dense = np.zeros((*shape, 2))
    np.add.at(dense, tuple(coords.T), values)
    for mode in range(len(shape)):  # the joint-action modes (the trailing one is y^T y)
        x = unfold(dense, mode)
        got = unfolding_gram(coords, values, shape, mode)
        np.testing.assert_allclose(got, x @ x.T, rtol=1e-12, atol=1e-12, err_msg=f"mode {mode}")
    # Sparse: hardly two of 60 entries of a (10,)^6 tensor share their other five modes.
    sparse = np.stack(np.unravel_index(rng.choice(10**6, 60, replace=False), (10,) * 6), axis=1)
    yv = rng.standard_normal(60)
    dense6 = np.zeros((10,) * 6)
    dense6[tuple(sparse.T)] = yv
    for mode in (0, 3, 5):
        x = unfold(dense6, mode)
        got = unfolding_gram(sparse, yv, (10,) * 6, mode)
        np.testing.assert_allclose(got, x @ x.T, rtol=1e-12, atol=1e-12, err_msg=f"mode {mode}")


def test_cv_patience_ends_the_path_early() -> None:
    """Noisy data: the path stops after `patience` rises; None fits every ridge; same scores."""
    rng = np.random.default_rng(0)
    coords = np.unique(rng.integers(0, 6, size=(200, 3)), axis=0)
    truth = random_cp((6, 6, 6), 2, rng=rng, nonnegative=True)
    y = evaluate(truth, coords) + 0.3 * rng.standard_normal(coords.shape[0])
    full = fit_cp_als_cv(coords, y, (6, 6, 6), 2, patience=None, rng=4)
    early = fit_cp_als_cv(coords, y, (6, 6, 6), 2, rng=4)
    assert np.all(np.isfinite(full.scores)), full.scores
    fitted = np.isfinite(early.scores)
    assert not fitted.all(), f"the default patience fitted every ridge: {early.scores}"
    assert fitted[: int(np.argmin(~fitted))].all(), "unfitted ridges are the tail of the path"
    np.testing.assert_array_equal(early.scores[fitted], full.scores[fitted])
    assert early.ridge == early.ridges[int(np.argmin(early.scores))]
    with pytest.raises(ValueError, match="'patience'"):
        fit_cp_als_cv(coords, y, (6, 6, 6), 2, patience=0)


def test_extrapolation_guard_matches_the_dense_rms() -> None:
    from tesseract_mb.estimators.als import EXTRAPOLATION_GUARD, _extrapolates

    for seed in range(4):
        cp = random_cp((4, 5, 3), 3, rng=np.random.default_rng(seed))
        rms = float(np.sqrt(np.mean(to_dense(cp) ** 2)))
        assert _extrapolates(cp, 0.99 * rms / EXTRAPOLATION_GUARD)
        assert not _extrapolates(cp, 1.01 * rms / EXTRAPOLATION_GUARD)
