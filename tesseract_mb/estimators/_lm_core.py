"""The Levenberg-Marquardt iteration of `fit_cp_lm`, from a given start.

The Jacobian's layout (`_Layout`) and values (`_partials`), the normal equations through
the sparse Jacobian, Nielsen's damped step and the loop `_lm`. Used by the starts of
`._lm_starts` and the restart search of `tesseract_mb.estimators.lm`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import NDArray

__all__ = ["_Layout", "_Run", "_flat", "_lm", "_normal_equations", "_partials", "_unflat"]


class _Layout:
    """Per-mode index columns and the Jacobian's column of every (observation, mode, r)."""

    def __init__(self, idx: NDArray[np.int64], shape: tuple[int, ...], rank: int) -> None:
        self.shape, self.rank = shape, rank
        self.cols = [np.ascontiguousarray(idx[:, i]) for i in range(len(shape))]
        self.offsets = np.concatenate([[0], np.cumsum(np.asarray(shape) * rank)])
        self.n_params = int(self.offsets[-1])
        n_cols = len(shape) * rank
        self.indptr = np.arange(0, idx.shape[0] * n_cols + 1, n_cols)
        r = np.arange(rank)
        # (m, n k): column of d residual_j / d A_i[u_{j,i}, r]
        self.jcol = np.concatenate(
            [
                (self.offsets[i] + col * rank)[:, None] + r[None, :]
                for i, col in enumerate(self.cols)
            ],
            axis=1,
        )

    def subset(self, rows: NDArray[np.intp], idx: NDArray[np.int64]) -> _Layout:
        return _Layout(idx[rows], self.shape, self.rank)


def _partials(
    a: list[NDArray[np.float64]], lay: _Layout
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Predictions (m,) and the Jacobian values (m, n k): prod_{l != i} A_l[u_{j,l}, r]."""
    g = [f[col] for f, col in zip(a, lay.cols, strict=True)]  # (m, k) each
    n = len(g)
    m, k = g[0].shape
    out = np.empty((m, n * k))
    run = np.ones((m, k))
    for i in range(n):  # prefix products
        out[:, i * k : (i + 1) * k] = run
        run = run * g[i]
    pred = run.sum(axis=1)
    run = np.ones((m, k))
    for i in range(n - 1, -1, -1):  # times suffix products
        out[:, i * k : (i + 1) * k] *= run
        run = run * g[i]
    return pred, out


def _normal_equations(
    jac: NDArray[np.float64], w: NDArray[np.float64], resid: NDArray[np.float64], lay: _Layout
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """J^T W J (P, P) and J^T W r (P,) through the sparse Jacobian (n k non-zeros per row).

    scipy's sparse product does the scatter-sum of the m outer products in C, O(m (n k)^2):
    2.5x faster than one ``np.bincount`` over the (m, n k, n k) pair keys (measured at n = 6,
    |U| = 10, k = 3, m = 1320).
    """
    root = np.sqrt(w)
    m, nk = jac.shape
    j = scipy.sparse.csr_matrix(
        ((jac * root[:, None]).ravel(), lay.jcol.ravel(), lay.indptr), shape=(m, lay.n_params)
    )
    return (j.T @ j).toarray(), j.T @ (root * resid)


def _flat(a: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    return np.concatenate([f.ravel() for f in a])


def _unflat(x: NDArray[np.float64], lay: _Layout) -> list[NDArray[np.float64]]:
    return [
        x[lay.offsets[i] : lay.offsets[i + 1]].reshape(s, lay.rank) for i, s in enumerate(lay.shape)
    ]


def _rebalance(a: list[NDArray[np.float64]]) -> None:
    """Equal column norms across modes: the same tensor with the smallest ridge penalty."""
    norms = np.array([np.linalg.norm(f, axis=0) for f in a])
    alive = np.all(norms > 0, axis=0)
    safe = np.where(alive, norms, 1.0)
    target = np.prod(safe, axis=0) ** (1.0 / len(a))
    for f, nm in zip(a, safe, strict=True):
        f *= np.where(alive, target / nm, 1.0)


@dataclass
class _Run:
    a: list[NDArray[np.float64]]
    losses: list[float]
    converged: bool


def _lm(
    a: list[NDArray[np.float64]],
    lay: _Layout,
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    ridge: float,
    max_iter: int,
    tol: float,
) -> _Run:
    """Levenberg-Marquardt from ``a`` (modified in place); Nielsen's damping update."""
    a = [f.copy() for f in a]
    _rebalance(a)
    x = _flat(a)
    pred, jac = _partials(a, lay)
    resid = y - pred
    power = float(w @ (y * y)) or 1.0
    it = _Iterate(a, x, pred, resid, _objective(w, ridge, resid, x), jac)
    losses = [2.0 * it.loss]
    converged = False
    h, grad = _normal_equations(it.jac, w, it.resid, lay)
    for _ in range(max_iter):
        if 2.0 * it.loss <= tol * tol * power:  # the entries are interpolated
            converged = True
            break
        stepped, converged = _damped_step(it, h, grad - ridge * it.x, lay, y, w, ridge, tol)
        losses.append(2.0 * it.loss)
        if converged or not stepped:
            converged = converged or not stepped  # no descent left: a stationary point
            break
        h, grad = _normal_equations(it.jac, w, it.resid, lay)
    return _Run(it.a, losses, converged)


@dataclass
class _Iterate:
    """The current LM point (factors, parameters, fit, residuals, objective, Jacobian), damping."""

    a: list[NDArray[np.float64]]
    x: NDArray[np.float64]
    pred: NDArray[np.float64]
    resid: NDArray[np.float64]
    loss: float
    jac: NDArray[np.float64]
    mu: float = 1e-3
    nu: float = 2.0


def _objective(
    w: NDArray[np.float64], ridge: float, res: NDArray[np.float64], params: NDArray[np.float64]
) -> float:
    """LM's objective: half the weighted squared residuals plus half the ridge penalty."""
    return 0.5 * float(w @ (res * res)) + 0.5 * ridge * float(params @ params)


def _damped_step(
    it: _Iterate,
    h: NDArray[np.float64],
    g: NDArray[np.float64],
    lay: _Layout,
    y: NDArray[np.float64],
    w: NDArray[np.float64],
    ridge: float,
    tol: float,
) -> tuple[bool, bool]:
    """Raise the damping until a step lowers the objective, then take it (``it`` in place).

    Returns whether a step was taken, and whether it changed the fitted values by less than
    ``tol`` (relative).
    """
    diag = np.diag(h).copy()
    floor = 1e-12 * max(float(diag.max()), 1e-300)
    damp = np.maximum(diag, floor)
    while it.mu < 1e16:
        lhs = h + np.diag(ridge + it.mu * damp)
        try:
            delta = scipy.linalg.cho_solve(scipy.linalg.cho_factor(lhs), g)
        except np.linalg.LinAlgError:
            it.mu *= it.nu
            it.nu *= 2.0
            continue
        predicted = 0.5 * float(delta @ (g + it.mu * damp * delta))
        trial = _unflat(it.x + delta, lay)
        t_pred, _ = _partials(trial, lay)
        t_resid = y - t_pred
        t_loss = _objective(w, ridge, t_resid, it.x + delta)
        rho = (it.loss - t_loss) / predicted if predicted > 0 else -1.0
        if rho > 0 and t_loss < it.loss:
            change = float(w @ ((t_pred - it.pred) ** 2))
            size = float(w @ (t_pred * t_pred)) or 1.0
            _rebalance(trial)
            it.a, it.x, it.pred, it.resid, it.loss = trial, _flat(trial), t_pred, t_resid, t_loss
            it.jac = _partials(it.a, lay)[1]  # rebalancing rescaled the Jacobian's blocks
            it.mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            it.nu = 2.0
            return True, change <= tol * tol * size
        it.mu *= it.nu
        it.nu *= 2.0
    return False, False
