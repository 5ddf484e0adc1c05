"""CP-ALS on observed entries: alternating least squares over the sampled joint actions only.

This is Jain & Oh's (2014) alternating minimisation for tensor completion extended to order n
(ALGORITHMS.md section 2): the objective is

    sum_j c_j ||y_j - T(u_j, .)||^2 + ridge * sum_i ||A_i||_F^2

over the m distinct observed joint actions u_j with visit counts c_j and mean observations
y_j (a scalar reward, or a whole next-state fibre for a transition tensor). A full factor
matrix is updated at a time by |U| independent k x k ridge systems whose normal equations are
scatter-sums over the observations (``np.bincount``): a sweep costs O(m n^2 k + m k^2 +
n |U| k^3), never |U|^n. After every update the components are rebalanced across modes (same
tensor, smallest ridge penalty), so the objective decreases monotonically.

``simplex_rows=True`` fits P(s) as ``q_0(s') + sum_r (x)_i a_{r,i}(u_i) c_r(s')`` with
``sum_{s'} q_0 = 1`` and every ``c_r`` summing to zero, so every fibre P-hat(s)(u, .) sums to
one for every joint action u, exactly (DESIGN.md, "Estimators"). When every observed row sums
to one, the least-squares updates preserve both constraints by themselves; they are also
re-imposed after each update against rounding drift.

tensorly's ``parafac`` with a mask needs the dense tensor and mask (|U|^n entries): that is the
gap this module fills.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from .._validation import as_generator, check_choice, check_float, check_int
from ..cp import CPTensor, as_cp, cp_shape
from ..sparse import row_keys

__all__ = ["INITS", "CPFit", "ConvergenceWarning", "fit_cp_als", "unfolding_gram"]

INITS: tuple[str, ...] = ("svd", "random")


class ConvergenceWarning(UserWarning):
    """An iterative fit stopped at ``max_iter`` before meeting its tolerance."""


@dataclass(frozen=True)
class CPFit:
    """Result of :func:`fit_cp_als`.

    Attributes
    ----------
    cp : CPTensor
        The fitted tensor (with ``simplex_rows``, component 0 is the intercept q_0).
    n_iter : int
        Sweeps run by the winning restart.
    losses : float array
        Objective after every sweep of the winning restart (non-increasing).
    converged : bool
    ridge : float
    restart : int
        Which restart won (lowest final objective).
    """

    cp: CPTensor
    n_iter: int
    losses: NDArray[np.float64]
    converged: bool
    ridge: float
    restart: int

    @property
    def loss(self) -> float:
        """Final objective."""
        return float(self.losses[-1])


@dataclass
class _State:
    """Factors being fitted: action factors A_i (|U_i|, k), trailing factor C (d, k), q_0 (d,)."""

    a: list[NDArray[np.float64]]
    c: NDArray[np.float64]
    q0: NDArray[np.float64]


def _check_problem(
    coords: ArrayLike, values: ArrayLike, shape: tuple[int, ...], counts: ArrayLike | None
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], bool]:
    idx = np.asarray(coords)
    n = len(shape)
    if (
        idx.ndim != 2
        or idx.shape[1] != n
        or (idx.size and not np.issubdtype(idx.dtype, np.integer))
    ):
        raise ValueError(
            f"The 'coords' parameter of fit_cp_als must be an integer array (m, {n}). "
            f"Got {idx.dtype} array of shape {idx.shape}."
        )
    m = idx.shape[0]
    if m == 0:
        raise ValueError("fit_cp_als needs at least one observed entry; 'coords' is empty.")
    if idx.min() < 0 or np.any(idx.max(axis=0) >= np.asarray(shape)):
        raise ValueError(f"The 'coords' parameter of fit_cp_als must lie inside shape {shape}.")
    y = np.asarray(values, dtype=float)
    trailing = y.ndim == 2
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2 or y.shape[0] != m:
        raise ValueError(
            f"The 'values' parameter of fit_cp_als must have shape ({m},) or ({m}, d). "
            f"Got {np.shape(values)}."
        )
    if not np.all(np.isfinite(y)):
        raise ValueError("The 'values' parameter of fit_cp_als contains NaN or infinity.")
    if counts is None:
        c = np.ones(m)
    else:
        c = np.asarray(counts, dtype=float)
        if c.shape != (m,) or not np.all(np.isfinite(c)) or c.min() < 0:
            raise ValueError(
                f"The 'counts' parameter of fit_cp_als must be {m} finite non-negative weights."
            )
    return idx.astype(np.int64, copy=False), y, c, trailing


def _row_product(
    a: list[NDArray[np.float64]], cols: list[NDArray[np.int64]], skip: int
) -> NDArray[np.float64]:
    """prod_{i != skip} A_i[cols[i]]: (m, k), O(m n k)."""
    out = np.ones((cols[0].shape[0], a[0].shape[1]))
    for i, f in enumerate(a):
        if i != skip:
            # np.take along axis 0 is many times faster than f[cols[i]] for short, wide rows.
            out *= np.take(f, cols[i], axis=0)
    return out


def _one_hot(rows: NDArray[np.int64], size: int) -> scipy.sparse.csr_matrix:
    """The (size, m) matrix E with E[rows[j], j] = 1: E @ X sums the rows of X by group."""
    m = rows.shape[0]
    return scipy.sparse.csr_matrix((np.ones(m), (rows, np.arange(m))), shape=(size, m))


def _scatter_normal_equations(
    onehot: scipy.sparse.csr_matrix,
    z: NDArray[np.float64],
    c: NDArray[np.float64],
    rhs: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-row Gram sum_{j: rows_j = a} c_j z_j z_j^T (size, k, k) and sum c_j rhs_j (size, k).

    A scatter-sum written as a sparse one-hot matrix product (one pass over the m entries).
    """
    m, k = z.shape
    wz = c[:, None] * z
    gram = np.asarray(onehot @ (wz[:, :, None] * z[:, None, :]).reshape(m, k * k))
    b = np.asarray(onehot @ (c[:, None] * rhs))
    return gram.reshape(-1, k, k), b


def _objective(
    st: _State,
    cols: list[NDArray[np.int64]],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    ridge: float,
    trailing: bool,
) -> float:
    z = _row_product(st.a, cols, skip=-1)
    resid = y - st.q0[None, :] - z @ st.c.T
    pen = sum(float(np.sum(f * f)) for f in st.a)
    if trailing:
        pen += float(np.sum(st.c * st.c))
    return float(np.sum(c[:, None] * resid * resid)) + ridge * pen


def _rebalance(st: _State, trailing: bool) -> None:
    """Give every component equal column norms across the updated modes (same tensor)."""
    mats = st.a + ([st.c] if trailing else [])
    norms = np.array([np.linalg.norm(f, axis=0) for f in mats])  # (modes, k)
    alive = np.all(norms > 0, axis=0)
    target = np.prod(np.where(alive, norms, 1.0), axis=0) ** (1.0 / len(mats))
    for f, nrm in zip(mats, norms, strict=True):
        f *= np.where(alive, target / np.where(alive, nrm, 1.0), 1.0)


def _sweep(
    st: _State,
    cols: list[NDArray[np.int64]],
    onehots: list[scipy.sparse.csr_matrix],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    ridge: float,
    trailing: bool,
    simplex_rows: bool,
) -> None:
    k = st.c.shape[1]
    eye = np.eye(k)
    ctc = st.c.T @ st.c
    for j in range(len(cols)):
        z = _row_product(st.a, cols, skip=j)
        rhs = z * ((y - st.q0[None, :]) @ st.c)
        gram, b = _scatter_normal_equations(onehots[j], z, c, rhs)
        gram *= ctc[None, :, :]
        st.a[j] = np.linalg.solve(gram + ridge * eye[None], b[..., None])[..., 0]
        _rebalance(st, trailing)
        ctc = st.c.T @ st.c
    if trailing:
        z = _row_product(st.a, cols, skip=-1)
        wz = c[:, None] * z
        gram = z.T @ wz
        b = (y - st.q0[None, :]).T @ wz  # (d, k)
        st.c = np.linalg.solve(gram + ridge * eye, b.T).T
        if simplex_rows:
            st.c -= st.c.mean(axis=0, keepdims=True)
            resid = y - z @ st.c.T
            st.q0 = (c @ resid) / c.sum()
            st.q0 += (1.0 - st.q0.sum()) / st.q0.shape[0]
        _rebalance(st, trailing)


def unfolding_gram(
    coords: NDArray[np.int64], values: NDArray[np.float64], shape: tuple[int, ...], mode: int
) -> NDArray[np.float64]:
    """Gram matrix X_(mode) X_(mode)^T of the mode-``mode`` unfolding of a sparse tensor.

    The zero-filled tensor has ``values`` (m,) or (m, d) at ``coords``; with a trailing
    dimension it is order n+1 and ``mode = n`` unfolds the trailing mode. Built by grouping
    entries on the other modes' keys (one sort), O(m log m + m |U|): an |U| x |U| matrix,
    never the |U|^(n-1) columns.
    """
    y = values if values.ndim == 2 else values[:, None]
    n = len(shape)
    if mode == n:
        return y.T @ y
    others = [i for i in range(n) if i != mode]
    size = shape[mode]
    if others:
        keys = row_keys(coords[:, others], tuple(shape[i] for i in others))
        _, col = np.unique(keys, return_inverse=True)
        col = col.ravel()
    else:
        col = np.zeros(coords.shape[0], dtype=np.int64)
    n_cols = int(col.max()) + 1 if col.size else 0
    out = np.zeros((size, size))
    for t in range(y.shape[1]):
        # Sparse (|U| x columns) unfolding; duplicates are summed by the COO -> CSR conversion.
        x = scipy.sparse.csr_matrix((y[:, t], (coords[:, mode], col)), shape=(size, n_cols))
        out += (x @ x.T).toarray()
    return out


def _init_state(
    init: Any,
    coords: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    trailing: bool,
    simplex_rows: bool,
    rng: np.random.Generator,
) -> _State:
    d = y.shape[1]
    order = len(shape) + (1 if trailing else 0)
    q0 = np.zeros(d)
    target = y
    if simplex_rows:
        q0 = (c @ y) / c.sum()
        q0 += (1.0 - q0.sum()) / d
        target = y - q0[None, :]
    rms = float(np.sqrt(np.average(np.sum(target**2, axis=1), weights=c) / max(d, 1))) or 1.0
    scale = (rms / rank) ** (1.0 / order)
    if isinstance(init, str) and init == "random":
        a = [scale * rng.uniform(0.2, 1.0, size=(s, rank)) for s in shape]
        cm = scale * rng.standard_normal((d, rank)) if trailing else np.ones((1, rank))
    elif isinstance(init, str):  # "svd": leading eigenvectors of each unfolding's Gram matrix
        a = []
        for j, s in enumerate(shape):
            g = unfolding_gram(coords, target, shape, j)
            vals, vecs = np.linalg.eigh(g)
            lead = vecs[:, ::-1][:, :rank]
            if lead.shape[1] < rank:  # fewer actions than the rank: pad randomly
                lead = np.hstack([lead, rng.uniform(0.2, 1.0, (s, rank - lead.shape[1]))])
            lead = lead * np.where(lead.sum(axis=0) < 0, -1.0, 1.0)
            a.append(scale * np.sqrt(s) * (lead + 0.01 * rng.standard_normal(lead.shape)))
        cm = scale * rng.standard_normal((d, rank)) if trailing else np.ones((1, rank))
    else:
        cp = as_cp(init, name="init")
        want = (*shape, d) if trailing else shape
        if cp_shape(cp) != want:
            raise ValueError(f"The 'init' CP tensor has shape {cp_shape(cp)}; expected {want}.")
        w = cp.weights
        factors = [f.copy() for f in cp.factors]
        if simplex_rows:  # drop an intercept-like component 0 if present, keep the rest
            factors = [f[:, 1:] for f in factors]
            w = w[1:]
        if factors[0].shape[1] != rank:
            raise ValueError(
                f"The 'init' CP tensor has {factors[0].shape[1]} free components; expected {rank}."
            )
        factors[0] = factors[0] * w[None, :]
        a = factors[: len(shape)]
        cm = factors[-1] if trailing else np.ones((1, rank))
    if simplex_rows:
        cm = cm - cm.mean(axis=0, keepdims=True)
    st = _State(a=[np.array(f, dtype=float) for f in a], c=np.array(cm, dtype=float), q0=q0)
    _rebalance(st, trailing)
    return st


def _to_cp(st: _State, trailing: bool, simplex_rows: bool) -> CPTensor:
    mats = st.a + ([st.c] if trailing else [])
    norms = np.array([np.linalg.norm(f, axis=0) for f in mats])
    safe = np.where(norms > 0, norms, 1.0)
    weights = np.prod(norms, axis=0)
    factors = [f / s for f, s in zip(mats, safe, strict=True)]
    if simplex_rows:
        ones = [np.ones((f.shape[0], 1)) for f in st.a]
        factors = [np.hstack([o, f]) for o, f in zip(ones, factors[:-1], strict=True)] + [
            np.hstack([st.q0[:, None], factors[-1]])
        ]
        weights = np.concatenate([[1.0], weights])
    return CPTensor((weights, factors))


def fit_cp_als(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    ridge: float = 1e-9,
    simplex_rows: bool = False,
    init: str | CPTensor = "svd",
    n_restarts: int = 1,
    max_iter: int = 500,
    tol: float = 1e-8,
    rng: int | np.random.Generator | None = None,
) -> CPFit:
    """Fit a rank-``rank`` CP tensor to observed entries by alternating least squares.

    Parameters
    ----------
    coords : int array (m, n)
        Distinct observed joint actions.
    values : float array (m,) or (m, d)
        Mean observation at each; with shape (m, d) the tensor has a trailing dense mode of
        size d (the next state) and every fibre ``T(u_j, .)`` is observed.
    shape : tuple of int
        Sizes of the n joint-action modes.
    rank : int >= 1
        Number of free components (with ``simplex_rows`` the intercept q_0 comes on top).
    counts : array (m,), optional
        Weights (visit counts); default ones.
    ridge : float >= 0, default 1e-9
        Penalty on the squared Frobenius norms of the factors (absolute, in units of the
        count-weighted squared error). Noisy data needs a larger, data-chosen value: see
        :func:`fit_cp_als_cv`.
    simplex_rows : bool, default False
        Constrain every fibre over the trailing mode to sum to one (needs (m, d) values).
    init : {"svd", "random"} or CPTensor, default "svd"
        "svd": leading eigenvectors of the Gram matrices of the zero-filled unfoldings
        (Jain & Oh's initialisation); "random": uniform positive factors; a CPTensor: warm
        start. Restarts after the first are random.
    n_restarts : int >= 1, default 1
        Independent fits; the lowest objective wins.
    max_iter : int >= 1, default 500
    tol : float > 0, default 1e-8
        Stop when the objective changes by less than ``tol`` relative to its value.
    rng : int, Generator or None

    Returns
    -------
    CPFit

    Warns
    -----
    ConvergenceWarning
        If the winning restart hit ``max_iter``.

    References
    ----------
    Jain & Oh (2014), "Provable tensor factorization with missing data"; ALGORITHMS.md sec. 2.

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate, relative_error
    >>> rng = np.random.default_rng(0)
    >>> truth = random_cp((6, 6, 6), 2, rng=rng)
    >>> coords = np.unique(rng.integers(0, 6, size=(150, 3)), axis=0)
    >>> fit = fit_cp_als(coords, evaluate(truth, coords), (6, 6, 6), 2, n_restarts=3, rng=1)
    >>> bool(relative_error(fit.cp, truth) < 1e-6)
    True
    """
    f = "fit_cp_als"
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    rank = check_int(rank, "rank", low=1, func=f)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    ridge = check_float(ridge, "ridge", low=0.0, func=f)
    n_restarts = check_int(n_restarts, "n_restarts", low=1, func=f)
    max_iter = check_int(max_iter, "max_iter", low=1, func=f)
    tol = check_float(tol, "tol", low=0.0, low_open=True, func=f)
    if isinstance(init, str):
        check_choice(init, "init", INITS, func=f)
    if simplex_rows and not trailing:
        raise ValueError("simplex_rows=True needs values of shape (m, d) with a trailing mode.")
    if simplex_rows and np.abs(y.sum(axis=1) - 1.0).max() > 1e-9:
        raise ValueError("simplex_rows=True needs every observed row of 'values' to sum to one.")
    gen = as_generator(rng)
    streams = gen.spawn(n_restarts)
    cols = [np.ascontiguousarray(idx[:, i]) for i in range(len(shape))]
    onehots = [_one_hot(col, size) for col, size in zip(cols, shape, strict=True)]

    best: tuple[_State, list[float], bool, int] | None = None
    for r, stream in enumerate(streams):
        st = _init_state(
            init if r == 0 else "random", idx, y, c, shape, rank, trailing, simplex_rows, stream
        )
        losses = [_objective(st, cols, y, c, ridge, trailing)]
        # An exact fit drives the objective to rounding level, where relative changes stay
        # large: count that as converged too.
        floor = 1e-26 * float(np.sum(c[:, None] * y * y))
        converged = False
        for _ in range(max_iter):
            _sweep(st, cols, onehots, y, c, ridge, trailing, simplex_rows)
            losses.append(_objective(st, cols, y, c, ridge, trailing))
            if losses[-1] <= floor or abs(losses[-2] - losses[-1]) <= tol * abs(losses[-1]):
                converged = True
                break
        if best is None or losses[-1] < best[1][-1]:
            best = (st, losses, converged, r)
    assert best is not None  # n_restarts >= 1
    st, losses, converged, r = best
    if not converged:
        warnings.warn(
            f"fit_cp_als stopped at max_iter={max_iter} before the objective changed by less "
            f"than tol={tol:g} (last relative change "
            f"{abs(losses[-2] - losses[-1]) / max(abs(losses[-1]), 1e-300):.2g}).",
            ConvergenceWarning,
            stacklevel=2,
        )
    return CPFit(
        cp=_to_cp(st, trailing, simplex_rows),
        n_iter=len(losses) - 1,
        losses=np.asarray(losses),
        converged=converged,
        ridge=ridge,
        restart=r,
    )
