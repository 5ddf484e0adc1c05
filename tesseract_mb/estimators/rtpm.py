"""Robust tensor power method (RTPM) with whitening, on sparse observations.

`symmetric_rtpm` is Algorithm 1 of Anandkumar, Ge, Hsu, Kakade and Telgarsky (JMLR 2014,
Sec. 5.2; ALGORITHMS.md section 1) for a small symmetric k x k x k tensor: random restarts on
the unit sphere, power iterations ``theta <- T(I, theta, theta) / ||.||``, keep the restart with
the largest ``T(theta, theta, theta)``, refine it, deflate, repeat.

`whitened_rtpm` decomposes an asymmetric order-n CP tensor with non-orthogonal factors,
given only as sparse entries (the importance-weighted moment of `moment_entries`, or
observed entries), by the recipe of ALGORITHMS.md section 7: contract modes 4..n with fixed
positive vectors, symmetrise the three remaining views with pairwise moments, whiten, run
`symmetric_rtpm`, un-whiten, recover the other modes from pairwise moments and fit the
weights by linear least squares. Every moment is a scatter-sum over the m entries
(``np.bincount``): the largest arrays are |U| x |U| pairwise moments and a |U| x |U| x k
partial contraction, never the |U|^3 third moment and never |U|^n (DESIGN.md, "Never
densify"). Time O(m (n + k) + n |U|^2 k + |U|^2 k^2 + |U|^3) (the last term: SVDs of the
pairwise moments), plus O(L N k^3) for the power method.

The estimate is a good initialisation for `fit_cp_als`
(``init=fit.cp``); on its own it is consistent but noisy from few samples (ALGORITHMS.md
section 8).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import (
    as_generator,
    check_choice,
    check_finite_array,
    check_float,
    check_index_rows,
    check_int,
)
from ..cp import CPTensor, check_dense_size, make_cp
from .observations import StateObservations

__all__ = [
    "VALUES_KINDS",
    "RTPMFit",
    "RTPMResult",
    "moment_entries",
    "symmetric_rtpm",
    "whitened_rtpm",
]

#: What the ``values`` passed to `whitened_rtpm` are (see its docstring).
VALUES_KINDS: tuple[str, ...] = ("moment", "entries")


# ---------------------------------------------------------------------- symmetric RTPM
@dataclass(frozen=True)
class RTPMResult:
    """Result of `symmetric_rtpm`: ``T ~ sum_i eigenvalues[i] v_i (x) v_i (x) v_i``.

    Attributes
    ----------
    eigenvalues : float array (n_components,)
        ``lambda_i = T_i(v_i, v_i, v_i)`` of the deflated tensor ``T_i``, in the order found
        (usually decreasing).
    eigenvectors : float array (k, n_components)
        Unit columns ``v_i``.
    residual_norm : float
        Frobenius norm of the tensor after the last deflation.
    """

    eigenvalues: NDArray[np.float64]
    eigenvectors: NDArray[np.float64]
    residual_norm: float


def _power_step(t: NDArray[np.float64], theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """``T(I, theta_l, theta_l)`` for every row theta_l of ``theta`` (L, k)."""
    return np.asarray(np.einsum("ijk,lj,lk->li", t, theta, theta, optimize=True))


def _iterate(
    t: NDArray[np.float64], theta: NDArray[np.float64], n_iter: int, tol: float
) -> NDArray[np.float64]:
    """Up to ``n_iter`` power updates of every row, stopping once all have settled.

    A row has settled when ``min(||th_t - th_{t-1}||, ||th_t + th_{t-1}||) < tol`` (the sign of
    an eigenvector is arbitrary).
    """
    for _ in range(n_iter):
        new = _power_step(t, theta)
        nrm = np.linalg.norm(new, axis=1, keepdims=True)
        # A zero update (a fully deflated tensor) keeps its direction.
        new = np.where(nrm > 0, new / np.where(nrm > 0, nrm, 1.0), theta)
        change = np.minimum(
            np.linalg.norm(new - theta, axis=1), np.linalg.norm(new + theta, axis=1)
        )
        theta = new
        if float(change.max()) < tol:
            break
    return theta


def symmetric_rtpm(
    tensor3: ArrayLike,
    n_components: int,
    *,
    n_restarts: int = 30,
    n_iter: int = 30,
    tol: float = 1e-8,
    rng: int | np.random.Generator | None = None,
) -> RTPMResult:
    """Robust tensor power method for a symmetric k x k x k tensor (with deflation).

    For each of ``n_components`` components: draw ``n_restarts`` starting points uniformly on
    the unit sphere, run ``n_iter`` power updates ``theta <- T(I, theta, theta) / ||.||`` from
    each (all restarts at once), keep the one with the largest ``T(theta, theta, theta)``, run
    up to ``n_iter`` more updates from it, record ``lambda = T(theta, theta, theta)`` and
    deflate ``T <- T - lambda theta^(x3)``.

    Parameters
    ----------
    tensor3 : float array (k, k, k)
        A symmetric tensor (only ``T(I, theta, theta)`` is used, so an asymmetric input is
        treated through its first mode; symmetrise it first).
    n_components : int in [1, k]
        Number of eigenpairs to extract.
    n_restarts : int >= 1, default 30
        L, the random restarts per component.
    n_iter : int >= 1, default 30
        N, the power updates per restart and of the refinement; each loop stops early once
        every iterate moves by less than ``tol`` (up to sign).
    tol : float > 0, default 1e-8
    rng : int, Generator or None

    Returns
    -------
    RTPMResult

    Raises
    ------
    TypeError
        If ``tensor3`` is not numeric or a parameter has the wrong type.
    ValueError
        If ``tensor3`` is not a finite cubic 3-d array, or a parameter is out of range.

    References
    ----------
    Anandkumar, Ge, Hsu, Kakade, Telgarsky (2014), "Tensor decompositions for learning latent
    variable models", JMLR 15, Algorithm 1 and Theorem 5.1 (Sec. 5.2); ALGORITHMS.md sec. 1.
    With orthonormal ``v_i``, ``lambda_i > 0`` and a perturbation of operator norm
    ``eps <= C lambda_min / k``: ``||v_i - v^_i|| <= 8 eps / lambda_i`` and
    ``|lambda_i - lambda^_i| <= 5 eps``.

    Examples
    --------
    >>> import numpy as np
    >>> v = np.linalg.qr(np.random.default_rng(0).standard_normal((4, 4)))[0]
    >>> t = np.einsum("r,ir,jr,kr->ijk", [3.0, 2.0, 1.5, 1.0], v, v, v)
    >>> res = symmetric_rtpm(t, 4, rng=1)
    >>> np.round(res.eigenvalues, 6).tolist()
    [3.0, 2.0, 1.5, 1.0]
    >>> bool(res.residual_norm < 1e-8)
    True
    """
    f = "symmetric_rtpm"
    t = check_finite_array(tensor3, "tensor3", ndim=3, func=f)
    k = t.shape[0]
    if t.shape != (k, k, k) or k < 1:
        raise ValueError(
            f"The 'tensor3' parameter of {f} must be a cubic array (k, k, k). "
            f"Got shape {t.shape} instead."
        )
    n_components = check_int(n_components, "n_components", low=1, high=k, func=f)
    n_restarts = check_int(n_restarts, "n_restarts", low=1, func=f)
    n_iter = check_int(n_iter, "n_iter", low=1, func=f)
    tol = check_float(tol, "tol", low=0.0, low_open=True, func=f)
    gen = as_generator(rng)
    return _rtpm(np.array(t, dtype=float), n_components, n_restarts, n_iter, tol, gen)


def _rtpm(
    t: NDArray[np.float64],
    n_components: int,
    n_restarts: int,
    n_iter: int,
    tol: float,
    gen: np.random.Generator,
) -> RTPMResult:
    """Algorithm 1 on a validated tensor ``t`` (modified in place by the deflations)."""
    k = t.shape[0]
    lambdas = np.zeros(n_components)
    vectors = np.zeros((k, n_components))
    for comp in range(n_components):
        theta = gen.standard_normal((n_restarts, k))
        theta /= np.linalg.norm(theta, axis=1, keepdims=True)
        theta = _iterate(t, theta, n_iter, tol)
        values = np.einsum("li,li->l", _power_step(t, theta), theta)
        best = theta[int(np.argmax(values))][None, :]
        best = _iterate(t, best, n_iter, tol)[0]
        lam = float(_power_step(t, best[None, :])[0] @ best)
        lambdas[comp] = lam
        vectors[:, comp] = best
        t -= lam * np.einsum("i,j,k->ijk", best, best, best)
    return RTPMResult(lambdas, vectors, float(np.linalg.norm(t)))


# ---------------------------------------------------------------------- sparse moments
@dataclass(frozen=True)
class RTPMFit:
    """Result of `whitened_rtpm`.

    Attributes
    ----------
    cp : CPTensor
        The estimate; unit-norm factor columns (signs chosen so that each column sums to a
        non-negative number), the scales in the weights.
    eigenvalues : float array (rank,)
        Eigenvalues of the whitened symmetric tensor found by the power method (for n = 2:
        the singular values of the zero-filled matrix).
    whitening_eigenvalues : float array (rank,)
        The k eigenvalues of the symmetrised second moment S2 used to whiten (for n = 2:
        the singular values). With a rank-k tensor and positive contractions they are all
        positive; a non-positive one means the data do not support the rank.
    contraction : tuple of float arrays
        The vectors c_j used to contract the modes.
    method : str
        ``"rtpm"`` (n >= 3) or ``"svd"`` (n = 2).
    """

    cp: CPTensor
    eigenvalues: NDArray[np.float64]
    whitening_eigenvalues: NDArray[np.float64]
    contraction: tuple[NDArray[np.float64], ...]
    method: str


def _check_entries(
    coords: ArrayLike, values: ArrayLike, shape: Sequence[int], func: str
) -> tuple[NDArray[np.int64], NDArray[np.float64], tuple[int, ...]]:
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Sequence):
        raise TypeError(
            f"The 'shape' parameter of {func} must be a sequence of ints. "
            f"Got {type(shape).__name__} instead."
        )
    dims = tuple(check_int(s, "shape", low=1, func=func) for s in shape)
    n = len(dims)
    if n == 0:
        raise ValueError(f"The 'shape' parameter of {func} must be non-empty. Got ().")
    idx = check_index_rows(coords, dims, "coords", func, min_rows=1)
    y = check_finite_array(values, "values", shape=(idx.shape[0],), func=func)
    return idx, y, dims


def _check_contraction(
    contraction: Sequence[ArrayLike] | None, dims: tuple[int, ...], func: str
) -> tuple[NDArray[np.float64], ...]:
    if contraction is None:
        return tuple(np.full(s, 1.0 / s) for s in dims)
    if isinstance(contraction, np.ndarray) or not isinstance(contraction, Sequence):
        raise TypeError(
            f"The 'contraction' parameter of {func} must be a sequence of {len(dims)} vectors "
            f"or None. Got {type(contraction).__name__} instead."
        )
    if len(contraction) != len(dims):
        raise ValueError(
            f"The 'contraction' parameter of {func} must hold one vector per mode "
            f"({len(dims)}). Got {len(contraction)} instead."
        )
    out = []
    for j, (c, s) in enumerate(zip(contraction, dims, strict=True)):
        arr = check_finite_array(c, f"contraction[{j}]", shape=(s,), func=func)
        if arr.min() <= 0:
            raise ValueError(
                f"The 'contraction[{j}]' parameter of {func} must be strictly positive "
                f"(a behaviour marginal). Got minimum {arr.min()!r} instead."
            )
        out.append(np.array(arr, dtype=float))
    return tuple(out)


def _pair_moment(
    cols: list[NDArray[np.int64]],
    weighted: NDArray[np.float64],
    contraction: tuple[NDArray[np.float64], ...],
    dims: tuple[int, ...],
    a: int,
    b: int,
) -> NDArray[np.float64]:
    """``M_ab``: the tensor with every mode but a and b contracted, (|U_a|, |U_b|).

    ``weighted`` holds each entry's value times ``prod_i c_i[u_i]`` (all modes); dividing out
    modes a and b leaves the contraction of the others. A weighted bincount of the pairs.
    """
    w = weighted / (np.take(contraction[a], cols[a]) * np.take(contraction[b], cols[b]))
    flat = cols[a] * dims[b] + cols[b]
    out = np.bincount(flat, weights=w, minlength=dims[a] * dims[b])
    return np.asarray(out, dtype=float).reshape(dims[a], dims[b])


def _pinv_rank(m: NDArray[np.float64], k: int, what: str) -> NDArray[np.float64]:
    """Rank-k pseudo-inverse through a truncated SVD."""
    u, s, vt = np.linalg.svd(m, full_matrices=False)
    if s[0] <= 0 or s[k - 1] <= s[0] * 1e-13 * max(m.shape):
        raise ValueError(
            f"The pairwise moment {what} has numerical rank below rank={k} (singular values "
            f"{np.array2string(s[: k + 1], precision=3)}): the 'rank' is too large for the data, "
            "or a component is orthogonal to the 'contraction' vectors."
        )
    return np.asarray((vt[:k].T / s[:k]) @ u[:, :k].T)


def _whitened_third_moment(
    cols: list[NDArray[np.int64]],
    v3: NDArray[np.float64],
    left: NDArray[np.float64],
    middle: NDArray[np.float64],
    right: NDArray[np.float64],
    dims: tuple[int, ...],
) -> NDArray[np.float64]:
    """``T3(left, middle, right)`` (k, k, k) of the 3-way tensor with entries ``v3``.

    Scatter-summing ``v3_e right[u3_e]`` over (u1, u2) first keeps the largest array at
    |U1| x |U2| x k instead of the |U|^3 tensor T3.
    """
    k = right.shape[1]
    flat = cols[0] * dims[1] + cols[1]
    y = np.empty((dims[0] * dims[1], k))
    for c in range(k):
        y[:, c] = np.bincount(
            flat, weights=v3 * np.take(right[:, c], cols[2]), minlength=dims[0] * dims[1]
        )
    y3 = y.reshape(dims[0], dims[1], k)
    return np.asarray(np.einsum("ijc,ia,jb->abc", y3, left, middle, optimize=True))


def _symmetrise(t: NDArray[np.float64]) -> NDArray[np.float64]:
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    return np.asarray(sum(np.transpose(t, p) for p in perms)) / 6.0


def _normalise_columns(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit columns whose entries sum to a non-negative number (zero columns stay zero)."""
    nrm = np.linalg.norm(a, axis=0)
    sign = np.where(a.sum(axis=0) < 0, -1.0, 1.0)
    return np.asarray(a * (sign / np.where(nrm > 0, nrm, 1.0)))


def _fit_weights(
    factors: list[NDArray[np.float64]],
    cols: list[NDArray[np.int64]],
    y: NDArray[np.float64],
    values_kind: str,
) -> NDArray[np.float64]:
    """Least-squares weights for fixed factors, a k-dimensional linear problem.

    ``"entries"``: min_w sum_e (y_e - Z_e w)^2 over the given entries, with the design
    ``Z[e, r] = prod_i A_i[u_{e,i}, r]``. ``"moment"``: the values are a zero-filled tensor
    Y, so min_w ||Y - CP(w, A)||_F^2 over all entries, whose normal equations are
    ``(Hadamard_i A_i^T A_i) w = Z^T y`` (no |U|^n sum needed).
    """
    k = factors[0].shape[1]
    z = np.ones((y.shape[0], k))
    for f, col in zip(factors, cols, strict=True):
        z *= np.take(f, col, axis=0)
    if values_kind == "entries":
        return np.asarray(np.linalg.lstsq(z, y, rcond=None)[0])
    gram = np.ones((k, k))
    for f in factors:
        gram *= f.T @ f
    return np.asarray(np.linalg.lstsq(gram, z.T @ y, rcond=None)[0])


def _svd_fit(
    cols: list[NDArray[np.int64]],
    y: NDArray[np.float64],
    dims: tuple[int, ...],
    rank: int,
    values_kind: str,
    contraction: tuple[NDArray[np.float64], ...],
) -> RTPMFit:
    """n = 2: truncated SVD of the zero-filled |U1| x |U2| matrix (no unique CP exists)."""
    check_dense_size(dims, what="zero-filled matrix")
    mat = np.bincount(cols[0] * dims[1] + cols[1], weights=y, minlength=dims[0] * dims[1])
    u, s, vt = np.linalg.svd(mat.reshape(dims), full_matrices=False)
    factors = [_normalise_columns(u[:, :rank]), _normalise_columns(vt[:rank].T)]
    weights = _fit_weights(factors, cols, y, values_kind)
    return RTPMFit(make_cp(weights, factors), s[:rank].copy(), s[:rank].copy(), contraction, "svd")


def whitened_rtpm(
    coords: ArrayLike,
    values: ArrayLike,
    shape: Sequence[int],
    rank: int,
    *,
    contraction: Sequence[ArrayLike] | None = None,
    values_kind: str = "moment",
    n_restarts: int = 30,
    n_iter: int = 30,
    tol: float = 1e-8,
    rng: int | np.random.Generator | None = None,
) -> RTPMFit:
    """Rank-``rank`` CP estimate of an order-n tensor from sparse entries, by whitened RTPM.

    The model is ``T = sum_r w_r (x)_i a_{r,i}`` with asymmetric, non-orthogonal factors, each
    of full column rank in modes 1-3. Following ALGORITHMS.md section 7 (0-based modes 0, 1, 2
    are the views):

    1. ``T3 = T(I, I, I, c_4, .., c_n)``: each entry weighted by ``prod_{j>=4} c_j[u_j]``.
    2. Pairwise moments ``M_ab`` (every other mode contracted with its c), rank-k
       pseudo-inverses, ``V1 = (M32 M12^+)^T``, ``V2 = (M31 M21^+)^T``,
       ``S2 = M32 M12^+ M13 = sum_r w''_r a_3 a_3^T`` and ``S3 = T3(V1, V2, I)``, symmetric in
       view 3.
    3. Whiten with the top-k eigenpairs ``S2 ~ U D U^T``, ``W = U D^(-1/2)``; run
       `symmetric_rtpm` on ``S3(W, W, W)`` (symmetrised against noise); un-whiten,
       ``A_3 = U D^(1/2) V diag(lambda)``.
    4. Every other mode j: ``A_j diag(.) = M_j3 (A_3^T)^+``; normalise the columns and fit the
       k weights by linear least squares (see ``values_kind``).

    Parameters
    ----------
    coords : int array (m, n)
        Joint actions (repeated rows are summed).
    values : float array (m,)
        See ``values_kind``.
    shape : sequence of int
        Mode sizes (|U_1|, .., |U_n|).
    rank : int in [1, min(|U_1|, |U_2|, |U_3|)]
    contraction : sequence of n positive float arrays, optional
        The vectors c_j (length |U_j|) contracting the modes that a moment does not keep;
        default ``ones / |U_j|``. The behaviour marginals are the natural choice. Every
        component needs ``<c_j, a_{r,j}> != 0`` (positive for the nonnegative factors of the
        generator); signed factors may need other c_j.
    values_kind : {"moment", "entries"}, default "moment"
        ``"moment"``: ``values`` are the entries of a zero-filled, unbiased estimate of T
        that is zero off ``coords`` (the importance-weighted moment of
        `moment_entries`); the weights minimise the Frobenius distance to that whole
        tensor. ``"entries"``: ``values`` are (noisy) entries of T at ``coords``, unknown
        elsewhere; the moments are taken of the zero-filled tensor, which is proportional to
        T in expectation when ``coords`` are all entries or a uniform sample, and the
        weights minimise the squared error at ``coords`` only. Both agree when every entry
        is given.
    n_restarts, n_iter, tol : see `symmetric_rtpm`.
    rng : int, Generator or None

    Returns
    -------
    RTPMFit

    Raises
    ------
    TypeError
        Non-integer ``coords``, non-numeric ``values``, or a parameter of the wrong type.
    ValueError
        Bad shapes, NaN or infinite values, ``rank`` out of range, non-positive
        ``contraction`` entries, or pairwise moments of numerical rank below ``rank``.

    Notes
    -----
    For n = 2 a matrix has no unique CP decomposition and there is nothing to whiten: the
    fit is the truncated SVD of the zero-filled matrix (orthonormal factors, ``method =
    "svd"``), with the weights fitted as above. n = 1 raises ValueError.

    References
    ----------
    Anandkumar, Ge, Hsu, Kakade, Telgarsky (2014), JMLR 15: whitening Sec. 4.3, multi-view
    symmetrisation Sec. 3.3, Algorithm 1 Sec. 5.2; ALGORITHMS.md sections 1 and 7.

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import evaluate, random_cp, relative_error
    >>> truth = random_cp((6, 6, 6, 6), 3, rng=np.random.default_rng(0), nonnegative=True)
    >>> coords = np.indices((6, 6, 6, 6)).reshape(4, -1).T  # every entry: a tiny example
    >>> fit = whitened_rtpm(coords, evaluate(truth, coords), (6, 6, 6, 6), 3, rng=1)
    >>> bool(relative_error(fit.cp, truth) < 1e-8)
    True
    """
    f = "whitened_rtpm"
    idx, y, dims = _check_entries(coords, values, shape, f)
    n = len(dims)
    if n < 2:
        raise ValueError(
            f"whitened_rtpm needs a tensor of order n >= 2 (n >= 3 for RTPM). "
            f"Got 'shape' {dims} of order {n}."
        )
    views = dims[:3]
    rank = check_int(rank, "rank", low=1, high=min(views), func=f)
    c = _check_contraction(contraction, dims, f)
    values_kind = check_choice(values_kind, "values_kind", VALUES_KINDS, func=f)
    n_restarts = check_int(n_restarts, "n_restarts", low=1, func=f)
    n_iter = check_int(n_iter, "n_iter", low=1, func=f)
    tol = check_float(tol, "tol", low=0.0, low_open=True, func=f)
    gen = as_generator(rng)
    cols = [np.ascontiguousarray(idx[:, i]) for i in range(n)]
    if n == 2:
        return _svd_fit(cols, y, dims, rank, values_kind, c)

    v3, weighted = _contracted_entries(y, c, cols)
    pair = functools.partial(_pair_moment, cols, weighted, c, dims)
    a3, res, d = _third_view(pair, cols, v3, dims, rank, (n_restarts, n_iter, tol), gen)
    factors = _other_views(a3, pair, n)
    weights = _fit_weights(factors, cols, y, values_kind)
    return RTPMFit(make_cp(weights, factors), res.eigenvalues, d.copy(), c, "rtpm")


def _contracted_entries(
    y: NDArray[np.float64], c: tuple[NDArray[np.float64], ...], cols: list[NDArray[np.int64]]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The entries of T3 (contracted over modes 4..n), and the entries contracted over all modes."""
    v3 = y.copy()
    for ci, col in zip(c[3:], cols[3:], strict=True):
        v3 *= np.take(ci, col)
    weighted = v3.copy()
    for ci, col in zip(c[:3], cols[:3], strict=True):
        weighted *= np.take(ci, col)
    return v3, weighted


def _third_view(
    pair: Callable[[int, int], NDArray[np.float64]],
    cols: list[NDArray[np.int64]],
    v3: NDArray[np.float64],
    dims: tuple[int, ...],
    rank: int,
    power: tuple[int, int, float],
    gen: np.random.Generator,
) -> tuple[NDArray[np.float64], RTPMResult, NDArray[np.float64]]:
    """Steps 2-3 of `whitened_rtpm`: A_3 (scaled), the RTPM result and the whitening eigenvalues.

    ``pair(a, b)`` is the pairwise moment M_ab; ``power`` is (n_restarts, n_iter, tol).
    """
    m12, m13, m23 = pair(0, 1), pair(0, 2), pair(1, 2)
    m32_m12p = m23.T @ _pinv_rank(m12, rank, "M12")  # (|U3|, |U1|)
    m31_m21p = m13.T @ _pinv_rank(m12.T, rank, "M21")  # (|U3|, |U2|)
    s2 = m32_m12p @ m13
    s2 = 0.5 * (s2 + s2.T)
    evals, evecs = np.linalg.eigh(s2)
    top = np.argsort(-np.abs(evals))[:rank]
    d, u = evals[top], evecs[:, top]
    # Non-positive eigenvalues only arise from noise; |D| keeps the whitening finite.
    root = np.sqrt(np.maximum(np.abs(d), np.finfo(float).tiny))
    w = u / root
    s3w = _whitened_third_moment(cols, v3, m32_m12p.T @ w, m31_m21p.T @ w, w, dims)
    res = _rtpm(_symmetrise(s3w), rank, *power, gen)
    a3 = (u * root) @ res.eigenvectors * res.eigenvalues[None, :]
    return a3, res, d


def _other_views(
    a3: NDArray[np.float64], pair: Callable[[int, int], NDArray[np.float64]], n: int
) -> list[NDArray[np.float64]]:
    """Step 4 of `whitened_rtpm`: every mode's normalised factor, from A_3 and the moments M_j3."""
    factors: list[NDArray[np.float64]] = []
    for j in range(n):
        if j == 2:
            factors.append(_normalise_columns(a3))
            continue
        # M_j3 = A_j diag(.) A_3^T, so A_j diag(.) = M_j3 (A_3^T)^+, by least squares.
        mj3 = pair(j, 2)
        aj = np.linalg.lstsq(a3, mj3.T, rcond=None)[0].T
        factors.append(_normalise_columns(aj))
    return factors


# ---------------------------------------------------------------------- observations
def moment_entries(
    state_obs: StateObservations, target: Any = "reward"
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The importance-weighted moment tensor of one state, as sparse entries.

    ``M_s(u) = (1/N_s) sum_{t: s_t = s, u_t = u} y_t / pi(u_t | s)`` at each observed joint
    action u (zero elsewhere): with ``u_t ~ pi(. | s)`` it is an unbiased estimate of R(s)
    for ``y = r`` (``target="reward"``) and of P(s, s') for ``y = 1[s_{t+1} = s']``
    (``target=s'``). Pass the result to `whitened_rtpm` with ``values_kind="moment"``.

    Parameters
    ----------
    state_obs : StateObservations
        From `group_observations`.
    target : "reward" or int in [0, |S| - 1], default "reward"

    Returns
    -------
    coords : int array (m, n)
    values : float array (m,)

    Raises
    ------
    TypeError
        If ``state_obs`` is not a StateObservations or ``target`` is neither "reward" nor
        an int.
    ValueError
        If the state has no samples or ``target`` is out of range.

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.estimators.observations import StateObservations
    >>> obs = StateObservations(
    ...     state=0, shape=(2, 2), coords=np.array([[0, 1], [1, 1]]), counts=np.array([1, 3]),
    ...     reward_sum=np.array([1.0, 1.5]), reward_sq_sum=np.array([1.0, 1.0]),
    ...     next_counts=np.array([[1, 0], [2, 1]]), inv_prob_sum=np.array([4.0, 12.0]),
    ...     reward_ipw_sum=np.array([4.0, 6.0]), next_ipw_sum=np.array([[4.0, 0.0], [8.0, 4.0]]))
    >>> moment_entries(obs)[1].tolist()
    [1.0, 1.5]
    >>> moment_entries(obs, 1)[1].tolist()
    [0.0, 1.0]
    """
    f = "moment_entries"
    if not isinstance(state_obs, StateObservations):
        raise TypeError(
            f"The 'state_obs' parameter of {f} must be a StateObservations. "
            f"Got {type(state_obs).__name__} instead."
        )
    n_samples = state_obs.n_samples
    if n_samples == 0:
        raise ValueError(
            f"The 'state_obs' parameter of {f} has no samples in state {state_obs.state}; "
            "its moment is undefined."
        )
    state_obs.require_ipw(f"The 'state_obs' parameter of {f}")
    assert state_obs.reward_ipw_sum is not None
    assert state_obs.next_ipw_sum is not None
    if isinstance(target, str):
        check_choice(target, "target", ("reward",), func=f)
        values = state_obs.reward_ipw_sum / n_samples
    else:
        n_states = state_obs.next_ipw_sum.shape[1]
        s_next = check_int(target, "target", low=0, high=n_states - 1, func=f)
        values = state_obs.next_ipw_sum[:, s_next] / n_samples
    return np.array(state_obs.coords, dtype=np.int64), np.array(values, dtype=float)
