"""Levenberg-Marquardt CP completion: damped Gauss-Newton on the observed entries only.

The objective is that of `fit_cp_als`,

    F(A) = 1/2 sum_j c_j (y_j - sum_r prod_i A_i[u_{j,i}, r])^2 + ridge/2 sum_i ||A_i||_F^2,

but all factors move at once: each step solves ``(J^T W J + ridge I + mu D) delta = g`` with
the Jacobian J of the residuals with respect to every factor entry (Tomasi & Bro 2005,
"PARAFAC and missing values"; Tensorlab's ``cpd_nls`` for full tensors, ALGORITHMS.md sec. 9).
Residual j depends on the n rows ``A_i[u_{j,i}]`` only, with gradient blocks
``prod_{l != i} A_l[u_{j,l}]``, so J has n k non-zeros per row: ``J^T W J`` (size
``sum_i |U_i| k``) is assembled by one scatter-sum over the m observations in O(m (n k)^2),
the gradient in O(m n k), and the step is one Cholesky solve of that size. The damping
(Marquardt's ``D = diag(J^T W J)``, Nielsen's update of mu) also absorbs the scale
indeterminacy of CP. Where ALS swamps or stalls (signed or collinear factors; measured in
``benchmarks/bench_recovery.py``), second-order steps converge in tens of iterations.

Signed factors defeat every local start from n = 5 (a sign flip of a factor entry passes
through zero, so the sign pattern is a parity puzzle no descent solves). For signed values
the default start (``init="auto"`` -> ``"signs"``, `_sign_start`) takes the magnitudes from
a nonnegative fit of |y|, where the landscape is benign, and solves each component's signs
exactly, as parity equations over GF(2) from the entries it dominates, before LM polishes:
10/10 planted tensors at 8 D for n = 4-6, k = 2-3 where LM from its SVD start recovered
none (``benchmarks/bench_recovery.py``, docs/estimators.md).

Restarts are compared on held-out observed entries, not on the training objective (a fit
that interpolates the entries it saw can be wrong everywhere else, ALGORITHMS.md sec. 9); the
winner is refined on all entries, and a fit whose held-out error is far above its training
error says so in its result (``suspect``) and in a warning.

The size of ``J^T W J`` grows with ``n |U| k``, not with ``|U|^n``; `lm_cost` gives the
work per iteration, which ``fit_cp_als(solver="auto")`` uses to choose between this solver
and ALS. tensorly has no CP completion from observed entries (its ``parafac`` with a mask is
dense ALS/EM over all |U|^n entries): that is the gap this module fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from .. import _parallel
from .._validation import (
    MAX_ITER,
    MAX_RESTARTS,
    SEED,
    Checked,
    Int,
    Real,
    as_generator,
    check_choice,
    check_int,
    validate_params,
)
from ..cp import CPTensor, as_cp, cp_shape
from ..exceptions import ConvergenceWarning, SuspectFitWarning
from .als import PROBLEM_CONSTRAINTS, CPFit, _check_problem, unfolding_gram

__all__ = ["LM_INITS", "LMFit", "SuspectFitWarning", "fit_cp_lm", "lm_cost"]

LM_INITS: tuple[str, ...] = ("auto", "svd", "random", "signs")

#: init="signs": the weights 1 / (|y| + eps median|y|)^2 of the magnitude fits, cycled over
#: the restarts (None: unweighted). Heavy-tailed entries (products of n signed factors)
#: would otherwise leave the small entries, which pin down the signs, no weight.
SIGN_EPS: tuple[float | None, ...] = (1.0, None, 0.1)

#: init="signs": an entry's sign constrains component r's factor signs when r's predicted
#: magnitude exceeds this many times the others' together.
DOMINANCE = 2.0

#: init="signs": sign-assignment and polish rounds per restart, and LM iterations per polish.
SIGN_ROUNDS = 3
SIGN_POLISH_ITER = 100

#: Iteration cap of each restart on the training entries: LM converges in tens of steps
#: where it converges at all (measured: 12-17 at n = 6, k = 3); the winner is then refined
#: on every entry up to ``max_iter``.
RESTART_ITER = 60

#: A restart whose held-out relative error is below this has found the tensor (noise-free
#: data): the remaining restarts are skipped.
EXACT = 1e-6


@dataclass(frozen=True)
class LMFit(CPFit):
    """Result of `fit_cp_lm`: a `CPFit` with the held-out diagnostics of the restarts.

    Attributes
    ----------
    train_error, heldout_error : float
        Relative root-mean-square errors ``sqrt(sum c (y - yhat)^2 / sum c y^2)`` of the
        winning restart on the entries it was fitted on and on the held-out entries (NaN when
        nothing was held out: a single restart, or too few entries).
    restart_errors : float array
        Held-out relative error of every restart (what chose the winner).
    suspect : bool
        The held-out error is far above the training error (more than 10x and above 1e-3):
        the fit interpolates what it saw and is not to be trusted elsewhere.
    """

    train_error: float = math.nan
    heldout_error: float = math.nan
    restart_errors: NDArray[np.float64] | None = None
    suspect: bool = False


def lm_cost(n_observed: int, shape: tuple[int, ...], rank: int) -> float:
    """Floating-point work of one LM iteration: assembly m (n k)^2 plus the solve P^3 / 3."""
    n_params = sum(shape) * rank
    return float(n_observed) * (len(shape) * rank) ** 2 + n_params**3 / 3.0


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


def _initial(
    init: str | CPTensor,
    idx: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    rng: np.random.Generator,
) -> list[NDArray[np.float64]]:
    rms = float(np.sqrt(np.average(y * y, weights=c))) if c.sum() > 0 else 1.0
    scale = ((rms or 1.0) / math.sqrt(rank)) ** (1.0 / len(shape))
    nonneg = bool(np.all(y >= 0))
    if isinstance(init, str) and init == "random":
        # Nonnegative data: positive factors (ALS's start, the right orthant for them);
        # otherwise signed, Gaussian ones.
        if nonneg:
            return [scale * rng.uniform(0.2, 1.0, size=(s, rank)) for s in shape]
        return [scale * rng.standard_normal((s, rank)) for s in shape]
    if isinstance(init, str):  # "svd": leading eigenvectors of each zero-filled unfolding
        a = []
        for j, s in enumerate(shape):
            lead = np.linalg.eigh(unfolding_gram(idx, y, shape, j))[1][:, ::-1][:, :rank]
            if lead.shape[1] < rank:
                lead = np.hstack([lead, rng.standard_normal((s, rank - lead.shape[1])) / s])
            if nonneg:  # eigenvectors have no sign: point them into the positive orthant
                lead = lead * np.where(lead.sum(axis=0) < 0, -1.0, 1.0)
            a.append(scale * math.sqrt(s) * (lead + 0.01 * rng.standard_normal(lead.shape)))
        return a
    cp = as_cp(init, name="init")
    if cp_shape(cp) != shape:
        raise ValueError(f"The 'init' CP tensor has shape {cp_shape(cp)}; expected {shape}.")
    if cp.factors[0].shape[1] != rank:
        raise ValueError(
            f"The 'init' CP tensor has {cp.factors[0].shape[1]} components; expected {rank}."
        )
    factors = [np.array(f, dtype=float) for f in cp.factors]
    factors[0] = factors[0] * cp.weights[None, :]
    return factors


def _gf2_solve(rows: list[int], rhs: list[int]) -> int:
    """A solution of the parity equations popcount(rows[j] & x) = rhs[j] (mod 2), greedy.

    Equations are taken in order and each is kept only if it is consistent with those kept
    before it (incremental Gaussian elimination over GF(2), one Python int bitmask per
    equation, pivot on the highest set bit); free bits are 0. numpy and scipy have no GF(2)
    elimination, and the greedy rule (drop the contradicted, later = less trusted equations)
    is sequential by nature: this loop over equations is the gap it fills.
    """
    basis: dict[int, tuple[int, int]] = {}
    for v, b in zip(rows, rhs, strict=True):
        while v:
            p = v.bit_length() - 1
            if p not in basis:
                basis[p] = (v, b)
                break
            bv, bb = basis[p]
            v, b = v ^ bv, b ^ bb
    x = 0
    for p in sorted(basis):  # back-substitution: lower pivots are already set
        v, b = basis[p]
        if b ^ (bin(v & ~(1 << p) & x).count("1") & 1):
            x |= 1 << p
    return x


def _assign_signs(
    mags: list[NDArray[np.float64]], idx: NDArray[np.int64], y: NDArray[np.float64]
) -> list[NDArray[np.float64]]:
    """Signed factors with magnitudes ``mags``, signs solved from the entries' signs.

    Where component r dominates entry j (its magnitude prod_i M_i[u_ji, r] above
    `DOMINANCE` times the others' sum), sign(y_j) = prod_i sign(A_i[u_ji, r]): one parity
    equation in component r's sign bits (one per factor entry), the most dominated entries
    first (`_gf2_solve`).
    """
    n, k = len(mags), mags[0].shape[1]
    offsets = np.concatenate([[0], np.cumsum([f.shape[0] for f in mags])])
    bits = (idx + offsets[:-1][None, :]).astype(object)
    masks = (np.ones_like(bits) << bits).sum(axis=1)  # one bit per mode: the sum is the OR
    comp = _components(mags, idx)
    out = [np.array(f, dtype=float) for f in mags]
    for r in range(k):
        dominance = comp[:, r] / (comp.sum(axis=1) - comp[:, r] + 1e-300)
        sel = np.flatnonzero((dominance > DOMINANCE) & (y != 0))
        sel = sel[np.argsort(-dominance[sel], kind="stable")]
        x = _gf2_solve(masks[sel].tolist(), (y[sel] < 0).astype(int).tolist())
        flips = np.array([(x >> b) & 1 for b in range(int(offsets[-1]))], dtype=float)
        for i in range(n):
            out[i][:, r] *= 1.0 - 2.0 * flips[offsets[i] : offsets[i + 1]]
    return out


def _magnitudes(
    idx: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    rng: np.random.Generator,
    eps: float | None,
) -> list[NDArray[np.float64]]:
    """|A_i| of a nonnegative-start LM fit of |y| (weighted, see `SIGN_EPS`)."""
    ay = np.abs(y)
    w = c if eps is None else c / (ay + eps * float(np.median(ay)) + 1e-300) ** 2
    start = _initial("random", idx, ay, c, shape, rank, rng)  # positive: |y| >= 0
    run = _lm(start, _Layout(idx, shape, rank), ay, w, 0.0, SIGN_POLISH_ITER, 1e-10)
    return [np.abs(f) for f in run.a]


def _sign_start(
    idx: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    lay: _Layout,
    ridge: float,
    rng: np.random.Generator,
    eps: float | None,
    tol: float,
) -> _Run:
    """One restart of init="signs": magnitudes, signs, polish; repeated, best run kept.

    Products of n signed factors behave like a parity puzzle for local methods: flipping a
    factor entry's sign passes it through zero, which empties its predictions, so LM from a
    random start stalls in wrong sign patterns (0 of 20 restarts at n = 5 even at rank one).
    Nonnegative fits have no such barrier. So: (1) fit |y| from a positive start, M_i =
    |A_i|; (2) solve every component's signs from the entries it dominates
    (`_assign_signs`); (3) polish with LM on y. If that does not interpolate, (4) replace
    one component's magnitudes by a rank-one fit of |y - the other components| (the |y| fit
    tends to miss one component) and redo 2-3, for each component; then start 2 again from
    the magnitudes of the polished fit (`SIGN_ROUNDS` rounds).
    """
    power = float(c @ (y * y)) or 1.0
    mags = _magnitudes(idx, y, c, shape, rank, rng, eps)
    best: _Run | None = None

    def polish(m: list[NDArray[np.float64]]) -> _Run:
        nonlocal best
        run = _lm(_assign_signs(m, idx, y), lay, y, c, ridge, SIGN_POLISH_ITER, tol)
        if best is None or run.losses[-1] < best.losses[-1]:
            best = run
        return run

    def done() -> bool:
        return best is not None and best.losses[-1] <= tol * tol * power

    for _ in range(SIGN_ROUNDS):
        run = polish(mags)
        if done():
            break
        for r in range(rank if rank > 1 else 0):
            others = _predict_without(run.a, idx, r)
            single = _magnitudes(idx, y - others, c, shape, 1, rng, eps)
            swapped = [np.abs(f).copy() for f in run.a]
            for i, f in enumerate(swapped):
                f[:, r] = single[i][:, 0]
            polish(swapped)
            if done():
                break
        if done():
            break
        mags = [np.abs(f) for f in run.a]
    assert best is not None
    return best


def _components(a: list[NDArray[np.float64]], idx: NDArray[np.int64]) -> NDArray[np.float64]:
    """Every component's value at every observed entry: (m, k), prod_i A_i[u_ji, r]."""
    comp = np.ones((idx.shape[0], a[0].shape[1]))
    for i, f in enumerate(a):
        comp *= f[idx[:, i]]
    return comp


def _predict_without(
    a: list[NDArray[np.float64]], idx: NDArray[np.int64], r: int
) -> NDArray[np.float64]:
    """The entries of every component but r at ``idx``."""
    comp = _components(a, idx)
    return comp.sum(axis=1) - comp[:, r]


def _relative(
    a: list[NDArray[np.float64]], lay: _Layout, y: NDArray[np.float64], c: NDArray[np.float64]
) -> float:
    pred, _ = _partials(a, lay)
    power = float(c @ (y * y))
    err = float(c @ ((y - pred) ** 2))
    return math.sqrt(err / power) if power > 0 else (0.0 if err == 0 else math.inf)


def _to_cp(a: list[NDArray[np.float64]]) -> CPTensor:
    norms = np.array([np.linalg.norm(f, axis=0) for f in a])
    safe = np.where(norms > 0, norms, 1.0)
    return CPTensor((np.prod(norms, axis=0), [f / s for f, s in zip(a, safe, strict=True)]))


@validate_params(
    **PROBLEM_CONSTRAINTS,
    ridge=Real(0.0),
    init=Checked(f"one of {', '.join(map(repr, LM_INITS))}, or a CP tensor"),
    n_restarts=Int(1, MAX_RESTARTS),
    holdout=Real(0.0, 0.5, low_open=True),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    rng=SEED,
)
def fit_cp_lm(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    ridge: float = 0.0,
    init: str | CPTensor = "auto",
    n_restarts: int = 3,
    holdout: float = 0.1,
    max_iter: int = 200,
    tol: float = 1e-8,
    rng: int | np.random.Generator | None = None,
) -> LMFit:
    """Fit a rank-``rank`` CP tensor to observed entries by Levenberg-Marquardt.

    Parameters
    ----------
    coords : int array (m, n)
        Observed joint actions (repeats allowed; their squared errors add up).
    values : float array (m,)
        Observation at each.
    shape : tuple of int
        Sizes of the n modes.
    rank : int >= 1
    counts : array (m,), optional
        Weights (visit counts); default ones.
    ridge : float >= 0, default 0
        Penalty on the squared Frobenius norms of the factors, as in `fit_cp_als`.
    init : {"auto", "svd", "random", "signs"} or CPTensor, default "auto"
        Start of the first restart ("svd": leading eigenvectors of the zero-filled
        unfoldings' Gram matrices; "random": Gaussian, signed factors; a CPTensor: warm
        start); restarts after the first are random. "signs" (every restart): magnitudes
        from a nonnegative fit of |values|, each component's signs solved exactly from the
        entries it dominates (parity equations over GF(2)), then LM on the values
        (`_sign_start`); the eps of `SIGN_EPS` cycles over the restarts. "auto": "signs" if
        any value is negative, else "svd".
    n_restarts : int >= 1, default 3
        With more than one, each restart is fitted on all but a ``holdout`` fraction of the
        entries (at most ``RESTART_ITER`` iterations each) and the restart with the lowest
        held-out error wins; it is then refined on every entry. A restart that predicts the
        held-out entries to ``EXACT`` (relative) ends the search.
    holdout : float in (0, 0.5], default 0.1
    max_iter : int >= 1, default 200
        LM iterations per restart (each one Cholesky solve of size ``sum(shape) * rank``).
    tol : float > 0, default 1e-8
        Stop when a step changes the fitted values by less than ``tol`` relative to their
        norm, or when the relative residual is below ``tol``.
    rng : int, Generator or None

    Returns
    -------
    LMFit

    Warns
    -----
    ConvergenceWarning
        If the final refinement hit ``max_iter``.
    SuspectFitWarning
        If the winner's held-out error is more than 10x its training error (and above 1e-3).

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, evaluate, relative_error
    >>> rng = np.random.default_rng(0)
    >>> truth = random_cp((6, 6, 6), 2, rng=rng)  # Gaussian (signed) factors
    >>> coords = np.unique(rng.integers(0, 6, size=(120, 3)), axis=0)
    >>> fit = fit_cp_lm(coords, evaluate(truth, coords), (6, 6, 6), 2, rng=1)
    >>> bool(relative_error(fit.cp, truth) < 1e-6)
    True
    """
    f = "fit_cp_lm"
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, init = _check_lm_problem(coords, values, shape, counts, init, f)
    sp = _Spec(idx, y, c, shape, rank, ridge, max_iter, tol)
    gen = as_generator(rng)
    split_rng, *streams = gen.spawn(n_restarts + 1)
    full = _Layout(idx, shape, rank)
    m = idx.shape[0]
    n_val = int(round(holdout * m)) if n_restarts > 1 else 0
    errors = np.full(n_restarts, np.nan)
    if n_val >= 1 and m - n_val >= 1:
        perm = split_rng.permutation(m)
        best, final, losses, train_err, val_err = _restart_search(
            sp, init, full, (perm[:n_val], perm[n_val:]), streams, errors
        )
    else:
        best, val_err = 0, math.nan
        final, losses, train_err = _single_start(sp, init, full, streams[0])
    suspect = _warn_lm(final, train_err, val_err, max_iter, tol)
    return LMFit(
        cp=_to_cp(final.a),
        n_iter=len(losses) - 1,
        losses=np.asarray(losses),
        converged=final.converged,
        ridge=ridge,
        restart=best,
        train_error=train_err,
        heldout_error=val_err,
        restart_errors=errors,
        suspect=suspect,
    )


def _check_lm_problem(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    counts: ArrayLike | None,
    init: str | CPTensor,
    f: str,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], str | CPTensor]:
    """Validated entries, scalar values and weights, and the start that "auto" stands for."""
    idx, y2, c, trailing = _check_problem(coords, values, shape, counts, f)
    if trailing:
        raise ValueError(
            f"The 'values' parameter of {f} must have shape ({idx.shape[0]},): one value per "
            f"entry. Got {np.shape(values)}."
        )
    y = y2[:, 0]
    if isinstance(init, str):
        check_choice(init, "init", LM_INITS, func=f)
    if isinstance(init, str) and init == "auto":
        # signed data: the sign-solving start; nonnegative: the SVD one
        init = "signs" if bool(np.any(y < 0)) else "svd"
    return idx, y, c, init


@dataclass(frozen=True, eq=False)
class _Spec:
    """A validated `fit_cp_lm` problem (entries, values, weights, shape, rank) and its settings."""

    idx: NDArray[np.int64]
    y: NDArray[np.float64]
    c: NDArray[np.float64]
    shape: tuple[int, ...]
    rank: int
    ridge: float
    max_iter: int
    tol: float


def _restart_search(
    sp: _Spec,
    init: str | CPTensor,
    full: _Layout,
    split: tuple[NDArray[np.intp], NDArray[np.intp]],
    streams: list[np.random.Generator],
    errors: NDArray[np.float64],
) -> tuple[int, _Run, list[float], float, float]:
    """Restarts on the training entries, the winner on held-out ones, refined on all entries.

    ``split`` is (held-out, training) rows; ``errors`` receives every restart's held-out
    relative error. Returns the winner, its refinement, the losses of both, and the winner's
    training and held-out errors.
    """
    val, train = split
    lay_t, lay_v = full.subset(train, sp.idx), full.subset(val, sp.idx)
    runs = []
    for r, stream in enumerate(streams):
        run = _restart(sp, init, r, train, lay_t, stream)
        errors[r] = _relative(run.a, lay_v, sp.y[val], sp.c[val])
        runs.append(run)
        if errors[r] <= EXACT:  # predicts unseen entries exactly: no restart can beat it
            break
    best = int(np.nanargmin(np.where(np.isfinite(errors), errors, np.inf)))
    train_err = _relative(runs[best].a, lay_t, sp.y[train], sp.c[train])
    val_err = float(errors[best])
    final = _lm(runs[best].a, full, sp.y, sp.c, sp.ridge, sp.max_iter, sp.tol)
    return best, final, runs[best].losses + final.losses[1:], train_err, val_err


def _restart(
    sp: _Spec,
    init: str | CPTensor,
    r: int,
    train: NDArray[np.intp],
    lay_t: _Layout,
    stream: np.random.Generator,
) -> _Run:
    """Restart ``r`` of the search, on the training entries (at most `RESTART_ITER` LM steps)."""
    idx_t, yt, ct = sp.idx[train], sp.y[train], sp.c[train]
    if init == "signs":
        eps = SIGN_EPS[r % len(SIGN_EPS)]
        return _sign_start(idx_t, yt, ct, sp.shape, sp.rank, lay_t, sp.ridge, stream, eps, sp.tol)
    start = _initial(init if r == 0 else "random", idx_t, yt, ct, sp.shape, sp.rank, stream)
    return _lm(start, lay_t, yt, ct, sp.ridge, min(sp.max_iter, RESTART_ITER), sp.tol)


def _single_start(
    sp: _Spec, init: str | CPTensor, full: _Layout, stream: np.random.Generator
) -> tuple[_Run, list[float], float]:
    """The fit from one start on every entry (one restart, or too few entries to hold out).

    Returns the final run, its losses and its relative training error.
    """
    if init == "signs":
        run = _sign_start(
            sp.idx, sp.y, sp.c, sp.shape, sp.rank, full, sp.ridge, stream, SIGN_EPS[0], sp.tol
        )
        final = _lm(run.a, full, sp.y, sp.c, sp.ridge, sp.max_iter, sp.tol)
        losses = run.losses + final.losses[1:]
    else:
        start = _initial(init, sp.idx, sp.y, sp.c, sp.shape, sp.rank, stream)
        final = _lm(start, full, sp.y, sp.c, sp.ridge, sp.max_iter, sp.tol)
        losses = final.losses
    return final, losses, _relative(final.a, full, sp.y, sp.c)


def _warn_lm(final: _Run, train_err: float, val_err: float, max_iter: int, tol: float) -> bool:
    """Warn if the final refinement did not converge or the fit is suspect; whether it is."""
    suspect = bool(val_err > max(10.0 * train_err, 1e-3))
    if not final.converged:
        _parallel.warn(
            f"fit_cp_lm stopped at max_iter={max_iter} before a step changed the fitted "
            f"values by less than tol={tol:g} (relative).",
            ConvergenceWarning,
        )
    if suspect:
        _parallel.warn(
            f"fit_cp_lm: the held-out relative error {val_err:.3g} is far above the training "
            f"error {train_err:.3g}; the fit interpolates the entries it saw (too few entries "
            "for this rank?).",
            SuspectFitWarning,
        )
    return suspect
