"""The robust tensor power method and its whitened, sparse, order-n extension (``rtpm``).

Planted-model recovery with explicit tolerances: Theorem 5.1 of Anandkumar et al. (2014) for
the symmetric method; exact recovery of non-orthogonal asymmetric CP tensors of order 3-5 from
all entries, and its failure without whitening; consistency of the importance-weighted moment
estimate from samples; RTPM as an initialisation of CP-ALS. Measured numbers are quoted in the
comments (fixed seeds, so they are reproducible).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from numpy.typing import NDArray

import tesseract_mb.cp as cp_module
from tesseract_mb import sample_transitions, uniform_policy
from tesseract_mb.cp import CPTensor, evaluate, make_cp, random_cp, relative_error
from tesseract_mb.estimators.als import ConvergenceWarning, fit_cp_als
from tesseract_mb.estimators.observations import StateObservations, group_observations
from tesseract_mb.estimators.rtpm import (
    RTPMFit,
    RTPMResult,
    moment_entries,
    symmetric_rtpm,
    whitened_rtpm,
)
from tesseract_mb.mmdp import generate_mmdp

PERMS = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]


# ---------------------------------------------------------------------- helpers
def symmetrise(t: NDArray[np.float64]) -> NDArray[np.float64]:
    return sum(np.transpose(t, p) for p in PERMS) / 6.0


def odeco(lam: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """sum_i lam_i v_i^(x3) for the columns v_i of v."""
    return np.einsum("r,ir,jr,kr->ijk", lam, v, v, v)


def operator_norm(e: NDArray[np.float64], rng: np.random.Generator) -> float:
    """max_{||x|| = 1} |E(x, x, x)|, the spectral norm of a symmetric tensor (Banach 1938).

    Shifted symmetric higher-order power method (Kolda & Mayo 2011) on E and -E from many
    starts; a shift of 2 ||E||_F >= 2 ||E||_op makes every step increase E(x, x, x). It is
    independent of the code under test, and checked against a tensor of known norm below.
    """
    alpha = 2.0 * float(np.linalg.norm(e))
    best = 0.0
    for sign in (1.0, -1.0):
        x = rng.standard_normal((128, e.shape[0]))
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        for _ in range(300):
            x = sign * np.einsum("ijk,lj,lk->li", e, x, x) + alpha * x
            x /= np.linalg.norm(x, axis=1, keepdims=True)
        best = max(best, float(np.max(sign * np.einsum("ijk,li,lj,lk->l", e, x, x, x))))
    return best


def all_entries(shape: tuple[int, ...]) -> NDArray[np.int64]:
    return np.indices(shape).reshape(len(shape), -1).T.astype(np.int64)


def entry_error(fit: CPTensor, truth: CPTensor, coords: NDArray[np.int64]) -> float:
    """Relative error over the given entries (exact to rounding, unlike Gram distances)."""
    t = evaluate(truth, coords)
    return float(np.linalg.norm(evaluate(fit, coords) - t) / np.linalg.norm(t))


def congruence(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    """min over true columns of max |cos| with an estimated column (1 = all recovered)."""
    a = a / np.linalg.norm(a, axis=0)
    b = b / np.linalg.norm(b, axis=0)
    return float(np.abs(a.T @ b).max(axis=1).min())


def degrees_of_freedom(n: int, nu: int, k: int) -> int:
    return k * (n * nu - n + 1)  # ALGORITHMS.md section 5


def uniform_moment(
    truth: CPTensor, n_samples: int, rng: np.random.Generator
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Uniformly sampled joint actions: distinct coords, counts, exact entries, IPW moment.

    The IPW moment (1/N) sum_t y_t / pi(u_t) with pi = 1 / |U|^n and noise-free y is
    count(u) |U|^n T(u) / N at the observed u, zero elsewhere: unbiased for T.
    """
    shape = tuple(f.shape[0] for f in truth.factors)
    u = np.stack([rng.integers(0, s, size=n_samples) for s in shape], axis=1)
    coords, counts = np.unique(u, axis=0, return_counts=True)
    entries = evaluate(truth, coords)
    moment = entries * counts * (math.prod(shape) / n_samples)
    return coords, counts, entries, moment


# ---------------------------------------------------------------------- symmetric RTPM
def test_operator_norm_helper_is_exact_on_a_tensor_of_known_norm() -> None:
    rng = np.random.default_rng(0)
    w = np.linalg.qr(rng.standard_normal((5, 5)))[0]
    e = odeco(np.array([0.3, -0.7, 0.1, 0.5, -0.2]), w)  # odeco: norm = max |e_i| = 0.7
    assert operator_norm(e, rng) == pytest.approx(0.7, rel=1e-8)


@pytest.mark.parametrize("noise", ["gaussian", "odeco"])
@pytest.mark.parametrize("eps", [1e-3, 1e-2, 5e-2])
@pytest.mark.parametrize("k", [3, 4, 5, 6])
def test_symmetric_rtpm_meets_theorem_5_1(k: int, eps: float, noise: str) -> None:
    """||v_i - v^_i|| <= 8 eps / lambda_i and |lambda_i - lambda^_i| <= 5 eps (Thm 5.1).

    Measured over these 72 problems: the worst vector error is 0.11 of its bound and the
    worst eigenvalue error 0.18 of its bound.
    """
    for seed in range(3):
        rng = np.random.default_rng([seed, k, round(eps * 1e4)])
        v = np.linalg.qr(rng.standard_normal((k, k)))[0]
        lam = rng.uniform(1.0, 3.0, size=k)
        if noise == "gaussian":
            e = symmetrise(rng.standard_normal((k, k, k)))
            e *= eps / operator_norm(e, rng)
        else:  # orthogonally decomposable in an unrelated basis: the norm is known exactly
            w = np.linalg.qr(rng.standard_normal((k, k)))[0]
            ev = rng.uniform(-1.0, 1.0, size=k)
            e = odeco(eps * ev / np.abs(ev).max(), w)
        res = symmetric_rtpm(odeco(lam, v) + e, k, rng=seed)
        assert isinstance(res, RTPMResult)
        match = np.argmax(np.abs(v.T @ res.eigenvectors), axis=1)
        assert sorted(match.tolist()) == list(range(k)), f"components not matched: {match}"
        for i in range(k):
            vh = res.eigenvectors[:, match[i]]
            vh = vh * np.sign(vh @ v[:, i])
            err_v = float(np.linalg.norm(v[:, i] - vh))
            err_l = abs(lam[i] - res.eigenvalues[match[i]])
            assert err_v <= 8 * eps / lam[i], f"seed {seed}, comp {i}: ||v - v^|| = {err_v:.2e}"
            assert err_l <= 5 * eps, f"seed {seed}, comp {i}: |lambda - lambda^| = {err_l:.2e}"


def test_symmetric_rtpm_is_exact_without_noise_and_sorted() -> None:
    rng = np.random.default_rng(3)
    v = np.linalg.qr(rng.standard_normal((6, 6)))[0]
    lam = np.array([1.2, 2.9, 1.7, 2.2, 1.0, 2.5])
    res = symmetric_rtpm(odeco(lam, v), 6, rng=0)
    np.testing.assert_allclose(res.eigenvalues, np.sort(lam)[::-1], rtol=1e-10)
    assert res.residual_norm < 1e-10
    assert congruence(v, res.eigenvectors) > 1 - 1e-12
    # Fewer components: the largest ones, and the rest is left in the residual.
    part = symmetric_rtpm(odeco(lam, v), 2, rng=0)
    np.testing.assert_allclose(part.eigenvalues, [2.9, 2.5], rtol=1e-10)
    assert part.residual_norm == pytest.approx(float(np.linalg.norm(lam[lam < 2.4])), rel=1e-8)


def test_symmetric_rtpm_is_seeded() -> None:
    rng = np.random.default_rng(5)
    t = symmetrise(rng.standard_normal((5, 5, 5)))  # no structure: the path depends on the seed
    a = symmetric_rtpm(t, 3, rng=11)
    b = symmetric_rtpm(t, 3, rng=np.random.default_rng(11))
    np.testing.assert_array_equal(a.eigenvalues, b.eigenvalues)
    np.testing.assert_array_equal(a.eigenvectors, b.eigenvectors)


# ---------------------------------------------------------------------- whitened RTPM, all entries
CASES = [(3, 10, 4), (4, 9, 3), (4, 8, 2), (5, 8, 4), (5, 9, 3)]


@pytest.mark.parametrize("custom_c", [False, True])
@pytest.mark.parametrize(("n", "nu", "k"), CASES)
def test_whitened_rtpm_recovers_nonorthogonal_factors(
    n: int, nu: int, k: int, custom_c: bool
) -> None:
    """Noise-free, every entry given: relative error < 1e-8 (measured 1e-15 to 1e-14)."""
    rng = np.random.default_rng(n * 100 + k)
    shape = (nu,) * n
    truth = random_cp(shape, k, rng=rng, nonnegative=True)
    coords = all_entries(shape)
    c = [rng.uniform(0.1, 1.0, size=nu) for _ in shape] if custom_c else None
    fit = whitened_rtpm(coords, evaluate(truth, coords), shape, k, contraction=c, rng=0)
    assert isinstance(fit, RTPMFit)
    assert fit.method == "rtpm"
    err = entry_error(fit.cp, truth, coords)
    assert err < 1e-8, f"relative error {err:.2e}"
    for i in range(n):
        assert congruence(truth.factors[i], fit.cp.factors[i]) > 1 - 1e-8, f"mode {i}"
    assert np.all(fit.whitening_eigenvalues > 0)
    np.testing.assert_allclose(np.linalg.norm(fit.cp.factors[1], axis=0), 1.0)


@pytest.mark.parametrize(("n", "nu", "k"), CASES)
def test_whitened_rtpm_is_stable_under_additive_noise(n: int, nu: int, k: int) -> None:
    """Additive noise of relative size 1e-3: error < 1e-2 (measured 1e-4 to 6e-4)."""
    rng = np.random.default_rng(n * 10 + k)
    shape = (nu,) * n
    truth = random_cp(shape, k, rng=rng, nonnegative=True)
    coords = all_entries(shape)
    vals = evaluate(truth, coords)
    noise = rng.standard_normal(vals.shape)
    noise *= 1e-3 * np.linalg.norm(vals) / np.linalg.norm(noise)
    fit = whitened_rtpm(coords, vals + noise, shape, k, rng=1)
    err = entry_error(fit.cp, truth, coords)
    assert err < 1e-2, f"relative error {err:.2e}"


def _unwhitened_fit(truth: CPTensor, k: int, seed: int) -> tuple[CPTensor, NDArray[np.float64]]:
    """The same pipeline with the whitening step removed (dense reference, small sizes).

    Symmetrise view 3 exactly as whitened_rtpm does, then run the symmetric power method
    straight on the |U| x |U| x |U| tensor S3 = T3(V1, V2, I), take its eigenvectors as A_3,
    and recover the other modes and weights as before.
    """
    dense = cp_module.to_dense(truth)
    n, nu = dense.ndim, dense.shape[0]
    c = np.full(nu, 1.0 / nu)

    def contract_all_but(keep: tuple[int, ...]) -> NDArray[np.float64]:
        out = dense
        for mode in reversed(range(n)):
            if mode not in keep:
                out = np.tensordot(out, c, axes=([mode], [0]))
        return out

    def pinv(m: NDArray[np.float64]) -> NDArray[np.float64]:
        u, s, vt = np.linalg.svd(m)
        return (vt[:k].T / s[:k]) @ u[:, :k].T

    t3 = contract_all_but((0, 1, 2))
    m12, m13, m23 = (contract_all_but(p) for p in ((0, 1), (0, 2), (1, 2)))
    v1 = (m23.T @ pinv(m12)).T
    v2 = (m13.T @ pinv(m12.T)).T
    s3 = symmetrise(np.einsum("ijc,ia,jb->abc", t3, v1, v2))
    a3 = symmetric_rtpm(s3, k, rng=seed).eigenvectors
    factors = []
    for j in range(n):
        mj3 = a3 if j == 2 else np.linalg.lstsq(a3, contract_all_but((j, 2)).T, rcond=None)[0].T
        factors.append(mj3 / np.linalg.norm(mj3, axis=0))
    coords = all_entries(dense.shape)
    z = np.ones((coords.shape[0], k))
    for j, f in enumerate(factors):
        z *= f[coords[:, j]]
    w = np.linalg.lstsq(z, dense.reshape(-1), rcond=None)[0]
    return make_cp(w, factors), a3


@pytest.mark.parametrize(("n", "nu", "k"), [(3, 8, 3), (4, 8, 3), (4, 10, 4), (5, 8, 4)])
def test_whitening_is_what_makes_it_work(n: int, nu: int, k: int) -> None:
    """Without whitening, the power method on the symmetrised (non-orthogonal) tensor finds
    neither the factors nor the tensor.

    Measured (seed 0): mode-3 congruence without whitening 0.90 / 0.90 / 0.92 / 0.90 and
    reconstruction error 0.26 / 0.43 / 1.0 / 0.74, against congruence 1 - 2e-16 and error
    1e-15 with it.
    """
    shape = (nu,) * n
    truth = random_cp(shape, k, rng=np.random.default_rng(0), nonnegative=True)
    coords = all_entries(shape)
    fit = whitened_rtpm(coords, evaluate(truth, coords), shape, k, rng=0)
    plain, a3_plain = _unwhitened_fit(truth, k, seed=0)
    white_c = congruence(truth.factors[2], fit.cp.factors[2])
    plain_c = congruence(truth.factors[2], a3_plain)
    white_e = entry_error(fit.cp, truth, coords)
    plain_e = entry_error(plain, truth, coords)
    assert white_c > 1 - 1e-10
    assert white_e < 1e-10
    assert plain_c < 0.99, f"unwhitened congruence {plain_c:.4f}"
    assert plain_e > 1e-2, f"unwhitened error {plain_e:.2e}"


def test_moment_and_entries_kinds_agree_on_all_entries() -> None:
    shape = (7, 7, 7, 7)
    truth = random_cp(shape, 3, rng=np.random.default_rng(2), nonnegative=True)
    coords = all_entries(shape)
    vals = evaluate(truth, coords)
    a = whitened_rtpm(coords, vals, shape, 3, values_kind="moment", rng=0)
    b = whitened_rtpm(coords, vals, shape, 3, values_kind="entries", rng=0)
    np.testing.assert_allclose(a.cp.weights, b.cp.weights, rtol=1e-9)


def test_order_two_falls_back_to_the_svd() -> None:
    rng = np.random.default_rng(4)
    truth = random_cp((9, 7), 3, rng=rng, nonnegative=True)
    coords = all_entries((9, 7))
    fit = whitened_rtpm(coords, evaluate(truth, coords), (9, 7), 3, rng=0)
    assert fit.method == "svd"
    assert entry_error(fit.cp, truth, coords) < 1e-12
    dense = cp_module.to_dense(truth)
    np.testing.assert_allclose(fit.eigenvalues, np.linalg.svd(dense, compute_uv=False)[:3])


# ---------------------------------------------------------------------- from samples
def test_moment_estimate_from_samples_is_consistent() -> None:
    """Importance-weighted moment of uniform samples, n = 4, |U| = 8, rank 2, noise-free.

    Median relative error over 8 seeds (measured): 0.70 / 0.30 / 0.10 at N = 8 D / 50 D /
    300 D (D = 58), i.e. about 1 / sqrt(N), as in ALGORITHMS.md section 8 (0.8 / 0.4 / 0.13).
    """
    n, nu, k = 4, 8, 2
    d = degrees_of_freedom(n, nu, k)
    medians = []
    for mult in (8, 50, 300):
        errs = []
        for seed in range(8):
            rng = np.random.default_rng(seed)
            truth = random_cp((nu,) * n, k, rng=rng, nonnegative=True)
            coords, _, _, moment = uniform_moment(truth, mult * d, rng)
            fit = whitened_rtpm(coords, moment, (nu,) * n, k, rng=seed)
            errs.append(relative_error(fit.cp, truth))
        medians.append(float(np.median(errs)))
    assert medians[0] > medians[1] > medians[2], f"median errors {medians}"
    assert medians[2] < 0.2, f"median errors {medians}"
    assert medians[0] / medians[2] > 3.0, f"median errors {medians}"  # sqrt(300 / 8) = 6.1


def test_behaviour_marginals_as_contraction_vectors() -> None:
    """Non-uniform factorised behaviour: the IPW moment with c_j = pi_j is consistent too.

    Median relative error over 6 seeds (measured): 0.83 at N = 8 D, 0.15 at N = 300 D.
    """
    n, nu, k = 4, 8, 2
    d = degrees_of_freedom(n, nu, k)
    medians = []
    for mult in (8, 300):
        errs = []
        for seed in range(6):
            rng = np.random.default_rng(seed)
            truth = random_cp((nu,) * n, k, rng=rng, nonnegative=True)
            pis = [0.05 + 0.6 * rng.dirichlet(np.ones(nu)) for _ in range(n)]
            pis = [p / p.sum() for p in pis]
            u = np.stack([rng.choice(nu, size=mult * d, p=p) for p in pis], axis=1)
            coords, counts = np.unique(u, axis=0, return_counts=True)
            prob = np.prod([p[coords[:, i]] for i, p in enumerate(pis)], axis=0)
            moment = evaluate(truth, coords) * counts / (mult * d) / prob
            fit = whitened_rtpm(coords, moment, (nu,) * n, k, contraction=pis, rng=seed)
            errs.append(relative_error(fit.cp, truth))
        medians.append(float(np.median(errs)))
    assert medians[1] < 0.25, f"median errors {medians}"
    assert medians[1] < medians[0] / 2, f"median errors {medians}"


def test_never_densifies_at_ten_agents(monkeypatch: pytest.MonkeyPatch) -> None:
    """n = 10, |U| = 10 (10^10 joint actions) from 5.5e4 samples, with the dense guard armed.

    Measured: relative error 0.25 at N = 300 D, in about 0.2 s.
    """

    def refuse(*args: object, **kwargs: object) -> int:
        raise AssertionError("a dense code path was taken")

    monkeypatch.setattr(cp_module, "check_dense_size", refuse)
    monkeypatch.setattr("tesseract_mb.estimators.rtpm.check_dense_size", refuse)
    n, nu, k = 10, 10, 2
    rng = np.random.default_rng(0)
    truth = random_cp((nu,) * n, k, rng=rng, nonnegative=True)
    coords, _, _, moment = uniform_moment(truth, 300 * degrees_of_freedom(n, nu, k), rng)
    fit = whitened_rtpm(coords, moment, (nu,) * n, k, rng=0)
    err = relative_error(fit.cp, truth)
    assert err < 0.5, f"relative error {err:.2f}"


def _restarts_to_converge(
    first: CPTensor | None,
    coords: NDArray[np.int64],
    entries: NDArray[np.float64],
    counts: NDArray[np.int64] | None,
    truth: CPTensor,
    rng: np.random.Generator,
    max_restarts: int = 8,
    max_iter: int = 500,
) -> int:
    """Fits until one reaches relative error < 1e-6: ``first`` (if given), then random inits.

    Each fit may run ``max_iter`` sweeps. Returns the number of fits used (max_restarts + 1
    if none succeeded).
    """
    shape = tuple(f.shape[0] for f in truth.factors)
    k = truth.factors[0].shape[1]
    for r, stream in enumerate(rng.spawn(max_restarts)):
        init: str | CPTensor = first if (r == 0 and first is not None) else "random"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # a failed restart may stall
            fit = fit_cp_als(
                coords, entries, shape, k, counts=counts, init=init, max_iter=max_iter, rng=stream
            )
        if relative_error(fit.cp, truth) < 1e-6:
            return r + 1
    return max_restarts + 1


def _compare_inits_full(
    n: int, nu: int, k: int, max_iter: int, seeds: range
) -> tuple[list[int], list[int], list[float]]:
    """Fully observed, noise-free nonnegative rank-k tensors: restarts from random inits and
    from the whitened-RTPM fit (then random), each fit allowed ``max_iter`` sweeps."""
    shape = (nu,) * n
    coords = np.stack(np.unravel_index(np.arange(nu**n), shape), axis=1).astype(np.int64)
    random_counts, rtpm_counts, rtpm_errors = [], [], []
    for seed in seeds:
        truth = random_cp(shape, k, rng=np.random.default_rng([n, nu, k, seed]), nonnegative=True)
        entries = evaluate(truth, coords)
        start = whitened_rtpm(coords, entries, shape, k, values_kind="entries", rng=seed).cp
        rtpm_errors.append(relative_error(start, truth))
        args = (coords, entries, None, truth)
        for first, out in ((None, random_counts), (start, rtpm_counts)):
            out.append(
                _restarts_to_converge(first, *args, np.random.default_rng(seed), max_iter=max_iter)
            )
    return random_counts, rtpm_counts, rtpm_errors


def test_rtpm_initialisation_of_als_needs_fewer_restarts() -> None:
    """Whitened RTPM as the initialiser of CP-ALS on non-orthogonal (collinear) factors.

    Uniform [0, 1) factors are strongly collinear (column cosines about 0.75), the regime
    where ALS from random starts crawls through swamps. On the fully observed noise-free
    tensor whitening makes RTPM exact (error < 1e-7), so ALS from it converges at once;
    random starts need restarts when each fit gets a fixed sweep budget. Measured (``-m
    slow``, 8 seeds each; restarts to reach error 1e-6, 9 = none of 8 succeeded)::

        n |U| k  sweeps/fit   random init (mean)   RTPM init (mean)
        3  10 3      100            7.0                 1.0
        3  10 4      100            9.0                 1.0
        3  10 5      100            9.0                 1.0
        3  10 4      300            1.0                 1.0
        4   8 4      100            3.0                 1.0

    With 300 sweeps per fit the extrapolated ALS gets out of the swamps from random starts
    too (plain ALS needed 4.1 restarts there), so the saving is in sweeps: 100 sweeps from
    the RTPM start do what random starts need up to 300 for. Asserted here: n = 3, k = 4,
    100 sweeps, 4 seeds.
    """
    random_counts, rtpm_counts, rtpm_errors = _compare_inits_full(3, 10, 4, 100, range(4))
    print(f"restarts: random {random_counts}, RTPM init {rtpm_counts}, RTPM errors {rtpm_errors}")
    assert max(rtpm_errors) < 1e-6, rtpm_errors
    assert rtpm_counts == [1, 1, 1, 1], rtpm_counts
    assert np.mean(random_counts) >= 2 * np.mean(rtpm_counts), (random_counts, rtpm_counts)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "nu", "k", "max_iter"),
    [(3, 10, 3, 100), (3, 10, 4, 100), (3, 10, 5, 100), (3, 10, 4, 300), (4, 8, 4, 100)],
)
def test_rtpm_initialisation_table_full_observation(n: int, nu: int, k: int, max_iter: int) -> None:
    """The table above."""
    random_counts, rtpm_counts, rtpm_errors = _compare_inits_full(n, nu, k, max_iter, range(8))
    print(
        f"n={n} |U|={nu} k={k} {max_iter} sweeps: random {np.mean(random_counts):.1f} "
        f"{random_counts}, RTPM {np.mean(rtpm_counts):.1f}; RTPM error max {max(rtpm_errors):.1e}"
    )
    assert max(rtpm_counts) == 1, rtpm_counts
    if max_iter <= 100:
        assert np.mean(random_counts) > np.mean(rtpm_counts), random_counts


def _compare_inits(
    n: int, nu: int, k: int, mult: int, n_seeds: int
) -> tuple[list[int], list[int], list[float]]:
    """Sampled entries: restarts from random inits and from the RTPM fit of the IPW moment."""
    n_samples = mult * degrees_of_freedom(n, nu, k)
    random_counts, rtpm_counts, rtpm_errors = [], [], []
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        truth = random_cp((nu,) * n, k, rng=rng, nonnegative=True)
        coords, counts, entries, moment = uniform_moment(truth, n_samples, rng)
        start = whitened_rtpm(coords, moment, (nu,) * n, k, rng=seed).cp
        rtpm_errors.append(relative_error(start, truth))
        args = (coords, entries, counts, truth)
        random_counts.append(_restarts_to_converge(None, *args, np.random.default_rng(seed)))
        rtpm_counts.append(_restarts_to_converge(start, *args, np.random.default_rng(seed)))
    return random_counts, rtpm_counts, rtpm_errors


@pytest.mark.slow
@pytest.mark.parametrize("mult", [8, 20, 50, 150])
@pytest.mark.parametrize(("n", "k"), [(4, 3), (5, 4)])
def test_rtpm_initialisation_of_als_sampled_entries(n: int, k: int, mult: int) -> None:
    """Sampled noise-free entries (N = mult D), 500 sweeps per fit: a tie, not a win.

    Here random positive starts almost always succeed at the first try, and the moment
    estimate from N samples is rough (median relative error 0.2-0.7), so the RTPM start
    saves nothing; with plain ALS it was a worse start at N = 8 D (1.2-1.6 restarts against
    1.0). Asserted: the RTPM start followed by random restarts always converges within 8
    restarts, and from N = 50 D on it needs at most one restart more in total over 10 seeds.
    """
    random_counts, rtpm_counts, rtpm_errors = _compare_inits(n, 10, k, mult, n_seeds=10)
    print(
        f"n={n} k={k} N={mult}D: restarts random {np.mean(random_counts):.1f}, "
        f"RTPM {np.mean(rtpm_counts):.1f}; RTPM error {np.median(rtpm_errors):.2f}"
    )
    assert max(rtpm_counts) <= 8, rtpm_counts
    if mult >= 50:
        assert sum(rtpm_counts) <= sum(random_counts) + 1, (random_counts, rtpm_counts)


# ---------------------------------------------------------------------- observations
def _state_obs() -> StateObservations:
    return StateObservations(
        state=0,
        shape=(2, 2),
        coords=np.array([[0, 1], [1, 1]]),
        counts=np.array([1, 3]),
        reward_sum=np.array([1.0, 1.5]),
        reward_sq_sum=np.array([1.0, 1.0]),
        next_counts=np.array([[1, 0], [2, 1]]),
        inv_prob_sum=np.array([4.0, 12.0]),
        reward_ipw_sum=np.array([4.0, 6.0]),
        next_ipw_sum=np.array([[4.0, 0.0], [8.0, 4.0]]),
    )


def test_moment_entries_matches_the_per_sample_formula() -> None:
    mmdp = generate_mmdp(3, 4, 2, rng=0)
    data = sample_transitions(mmdp, uniform_policy(2, 3, 4), 3000, rng=1)
    obs = group_observations(data)
    for s in range(2):
        here = data.states == s
        n_s = int(here.sum())
        for target in ["reward", 0, 1]:
            coords, values = moment_entries(obs[s], target)
            y = data.rewards if target == "reward" else (data.next_states == target) * 1.0
            for u, val in zip(coords[:5], values[:5], strict=True):
                rows = here & np.all(data.actions == u, axis=1)
                want = float(np.sum(y[rows] / data.behaviour_prob[rows])) / n_s
                assert val == pytest.approx(want, rel=1e-12)
        assert coords.shape == (obs[s].n_distinct, 3)


def test_moment_entries_bad_input() -> None:
    obs = _state_obs()
    with pytest.raises(TypeError, match="'state_obs'"):
        moment_entries("not observations")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'target'"):
        moment_entries(obs, "next")
    with pytest.raises(ValueError, match="'target'"):
        moment_entries(obs, 2)
    with pytest.raises(TypeError, match="'target'"):
        moment_entries(obs, 1.0)


# ---------------------------------------------------------------------- determinism, bad input
def test_whitened_rtpm_is_seeded() -> None:
    shape = (8, 8, 8, 8)
    rng = np.random.default_rng(7)
    truth = random_cp(shape, 3, rng=rng, nonnegative=True)
    coords, _, _, moment = uniform_moment(truth, 2000, rng)
    a = whitened_rtpm(coords, moment, shape, 3, rng=3)
    b = whitened_rtpm(coords, moment, shape, 3, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.cp.weights, b.cp.weights)
    for fa, fb in zip(a.cp.factors, b.cp.factors, strict=True):
        np.testing.assert_array_equal(fa, fb)
    np.testing.assert_array_equal(a.eigenvalues, b.eigenvalues)


def test_symmetric_rtpm_bad_input() -> None:
    t = np.zeros((3, 3, 3))
    with pytest.raises(ValueError, match="'tensor3'"):
        symmetric_rtpm(np.zeros((3, 3, 2)), 1)
    with pytest.raises(ValueError, match="'tensor3'"):
        symmetric_rtpm(np.zeros((3, 3)), 1)
    with pytest.raises(ValueError, match="'tensor3'"):
        symmetric_rtpm(np.full((2, 2, 2), np.nan), 1)
    with pytest.raises(TypeError, match="'tensor3'"):
        symmetric_rtpm([["a"]], 1)  # type: ignore[list-item]
    with pytest.raises(ValueError, match="'n_components'"):
        symmetric_rtpm(t, 0)
    with pytest.raises(ValueError, match="'n_components'"):
        symmetric_rtpm(t, 4)
    with pytest.raises(TypeError, match="'n_components'"):
        symmetric_rtpm(t, 1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'n_restarts'"):
        symmetric_rtpm(t, 1, n_restarts=0)
    with pytest.raises(ValueError, match="'n_iter'"):
        symmetric_rtpm(t, 1, n_iter=0)
    with pytest.raises(ValueError, match="'tol'"):
        symmetric_rtpm(t, 1, tol=0.0)
    with pytest.raises(TypeError, match="'rng'"):
        symmetric_rtpm(t, 1, rng="seed")  # type: ignore[arg-type]


def test_whitened_rtpm_bad_input() -> None:
    shape = (4, 4, 4)
    coords = all_entries(shape)
    vals = np.ones(coords.shape[0])
    with pytest.raises(ValueError, match="'rank'"):
        whitened_rtpm(coords, vals, shape, 0)
    with pytest.raises(ValueError, match="'rank'"):
        whitened_rtpm(coords, vals, shape, 5)
    with pytest.raises(ValueError, match="'rank'"):
        whitened_rtpm(all_entries((4, 3, 4)), np.ones(48), (4, 3, 4), 4)
    with pytest.raises(ValueError, match="'coords'"):
        whitened_rtpm(coords[:, :2], vals, shape, 1)
    with pytest.raises(ValueError, match="'coords'"):
        whitened_rtpm(coords + 1, vals, shape, 1)
    with pytest.raises(ValueError, match="'coords'"):
        whitened_rtpm(np.zeros((0, 3), dtype=int), np.zeros(0), shape, 1)
    with pytest.raises(TypeError, match="'coords'"):
        whitened_rtpm(coords * 1.0, vals, shape, 1)
    with pytest.raises(ValueError, match="'values'"):
        whitened_rtpm(coords, vals[:-1], shape, 1)
    bad = vals.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="'values'"):
        whitened_rtpm(coords, bad, shape, 1)
    with pytest.raises(TypeError, match="'shape'"):
        whitened_rtpm(coords, vals, 4, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="order"):
        whitened_rtpm(coords[:, :1], vals, (4,), 1)
    with pytest.raises(ValueError, match="'contraction'"):
        whitened_rtpm(coords, vals, shape, 1, contraction=[np.ones(4)] * 2)
    with pytest.raises(ValueError, match=r"'contraction\[1\]'"):
        whitened_rtpm(coords, vals, shape, 1, contraction=[np.ones(4), np.zeros(4), np.ones(4)])
    with pytest.raises(ValueError, match=r"'contraction\[2\]'"):
        whitened_rtpm(coords, vals, shape, 1, contraction=[np.ones(4)] * 2 + [np.ones(3)])
    with pytest.raises(TypeError, match="'contraction'"):
        whitened_rtpm(coords, vals, shape, 1, contraction=np.ones((3, 4)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'values_kind'"):
        whitened_rtpm(coords, vals, shape, 1, values_kind="dense")
    with pytest.raises(ValueError, match="'n_restarts'"):
        whitened_rtpm(coords, vals, shape, 1, n_restarts=0)
    with pytest.raises(TypeError, match="'rng'"):
        whitened_rtpm(coords, vals, shape, 1, rng=1.5)  # type: ignore[arg-type]
    # A rank-1 tensor does not support rank 2: the pairwise moment says so.
    with pytest.raises(ValueError, match="rank"):
        whitened_rtpm(coords, vals, shape, 2)
