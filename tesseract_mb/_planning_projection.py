"""Pi_k: the rank-k approximation of a CP tensor by ALS on its factors, never densified.

The projection of `tesseract_mb.planning` (re-exported there): `project_rank`, its
`ProjectionResult` and the limits on its input. `bellman_iteration` projects every backup
with it; the MTTKRP goes through K x k Gram matrices, never |U|^n entries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._validation import (
    MAX_ITER,
    MAX_RESTARTS,
    SEED,
    Checked,
    Int,
    Real,
    as_generator,
    validate_params,
)
from .cp import CPTensor, as_cp, cp_rank, cp_shape, distance, norm

__all__ = ["MAX_PLAN_RANK", "PROJECT_MAX_COMPONENTS", "ProjectionResult", "project_rank"]

#: Largest rank of Pi_k: Q^pi(s) has rank at most k1 + k2 |S| (Theorem 1), and a projection
#: onto more components than that is the identity; far above, the request is a mistake.
MAX_PLAN_RANK = 10**6
#: Largest number of input components `project_rank` accepts (its Gram matrices are K x K).
PROJECT_MAX_COMPONENTS = 4096


# ---------------------------------------------------------------------- Pi_k
@dataclass(frozen=True, eq=False)
class ProjectionResult:
    """Result of `project_rank`.

    Attributes
    ----------
    cp : CPTensor
        The rank-k approximation (the input itself if its rank is at most k).
    error : float
        ||cp - input||_F.
    relative_error : float
        error / ||input||_F.
    n_iter : int
    converged : bool
    """

    cp: CPTensor
    error: float
    relative_error: float
    n_iter: int
    converged: bool


def _merge_parallel(t: CPTensor, tol: float = 1e-13) -> CPTensor:
    """The same tensor with parallel components (equal up to scale) merged into one.

    Components r, q are parallel when the cosine prod_i <a_ri, a_qi> / (|a_ri| |a_qi|) of
    their rank-1 terms is +-1 (to ``tol``); e.g. Bellman backups of a CP Q repeat the action
    factors of P(s) state after state. O(K^2 n |U|). Zero components are dropped.
    """
    norms = np.prod([np.linalg.norm(f, axis=0) for f in t.factors], axis=0)
    w = t.weights * norms
    live = np.flatnonzero(np.abs(w) > 0)
    if live.size == 0:
        return CPTensor((np.zeros(1), [f[:, :1].copy() for f in t.factors]))
    unit = [f[:, live] / np.linalg.norm(f[:, live], axis=0) for f in t.factors]
    cos = np.prod([u.T @ u for u in unit], axis=0)
    taken = np.zeros(live.size, dtype=bool)
    keep, weights = [], []
    for r in range(live.size):
        if taken[r]:
            continue
        group = (~taken) & (np.abs(np.abs(cos[r]) - 1.0) <= tol)
        taken |= group
        keep.append(r)
        weights.append(float(np.sum(w[live][group] * np.sign(cos[r][group]))))
    return CPTensor((np.array(weights), [u[:, keep].copy() for u in unit]))


def _projection_init(
    t: CPTensor, rank: int, rng: np.random.Generator, random: bool
) -> list[NDArray[np.float64]]:
    k_in = cp_rank(t)
    if random:
        return [rng.standard_normal((f.shape[0], rank)) for f in t.factors]
    # The `rank` heaviest components (weight times factor norms), the rest random and small.
    size = np.abs(t.weights) * np.prod([np.linalg.norm(f, axis=0) for f in t.factors], axis=0)
    top = np.argsort(size)[::-1][: min(rank, k_in)]
    factors = [f[:, top].copy() for f in t.factors]
    factors[0] = factors[0] * t.weights[top][None, :]
    if rank > top.size:
        factors = [
            np.hstack([f, 1e-3 * rng.standard_normal((f.shape[0], rank - top.size))])
            for f in factors
        ]
    return factors


def _project_als(
    t: CPTensor, factors: list[NDArray[np.float64]], max_iter: int, tol: float
) -> tuple[list[NDArray[np.float64]], int, bool]:
    """ALS for min ||X - T||_F over rank-k X: A_j = T_j diag(w) H_j (G_j)^+, Gram-matrix MTTKRP.

    H_j = prod_{i != j} (T_i^T X_i) (K x k) and G_j = prod_{i != j} (X_i^T X_i) (k x k): a
    mode update costs O(n |U| k K + k^3).
    """
    n = len(factors)
    cross = [tf.T @ xf for tf, xf in zip(t.factors, factors, strict=True)]  # (K, k)
    gram = [xf.T @ xf for xf in factors]
    t_sq = float(
        (np.outer(t.weights, t.weights) * np.prod([f.T @ f for f in t.factors], axis=0)).sum()
    )
    prev = math.inf
    for it in range(1, max_iter + 1):
        for j in range(n):
            h = np.prod([cross[i] for i in range(n) if i != j], axis=0)
            g = np.prod([gram[i] for i in range(n) if i != j], axis=0)
            rhs = t.factors[j] @ (t.weights[:, None] * h)  # (|U_j|, k)
            # lstsq: G is singular when components vanish or duplicate.
            factors[j] = np.linalg.lstsq(g, rhs.T, rcond=None)[0].T
            cross[j] = t.factors[j].T @ factors[j]
            gram[j] = factors[j].T @ factors[j]
        # ||X - T||^2 = ||X||^2 - 2 <X, T> + ||T||^2, all through the Gram matrices.
        x_sq = float(np.prod(gram, axis=0).sum())
        xt = float((t.weights[:, None] * np.prod(cross, axis=0)).sum())
        err_sq = max(x_sq - 2 * xt + t_sq, 0.0)
        if abs(prev - err_sq) <= tol * max(t_sq, 1e-300):
            return factors, it, True
        prev = err_sq
    return factors, max_iter, False


def _check_projectable(components: int, what: str, func: str) -> None:
    """Pi_k compares every pair of its input's K components: refuse K above the limit."""
    if components > PROJECT_MAX_COMPONENTS:
        raise ValueError(
            f"{what} of {func} has {components} components; Pi_k compares every pair of them "
            f"(K x K Gram matrices), which is refused above {PROJECT_MAX_COMPONENTS}. The exact "
            "CP form of a tabular model has one component per observed joint action: evaluate "
            "its policies exactly (no rank), or plan on a CP model."
        )


@validate_params(
    cp=Checked("a CP tensor"),
    rank=Int(1, MAX_PLAN_RANK),
    init=Checked("a CP tensor of rank components, or None"),
    n_restarts=Int(1, MAX_RESTARTS),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    rng=SEED,
)
def project_rank(
    cp: CPTensor,
    rank: int,
    *,
    init: CPTensor | None = None,
    n_restarts: int = 1,
    max_iter: int = 500,
    tol: float = 1e-14,
    rng: int | np.random.Generator | None = None,
) -> ProjectionResult:
    """Pi_k: a rank-``rank`` approximation of a CP tensor by ALS on its factors, never densified.

    A tensor with at most ``rank`` components is returned as it is (its own best rank-k
    approximation), and so is one whose parallel components, once merged, are at most
    ``rank``. Otherwise the first fit starts from ``init`` (a warm start of ``rank``
    components, e.g. the previous Bellman iterate) or from the ``rank`` heaviest input
    components; further restarts start at random; the smallest error wins.

    Parameters
    ----------
    cp : CPTensor
    rank : int >= 1
    init : CPTensor, optional
    n_restarts : int >= 1, default 1
    max_iter : int >= 1, default 500
    tol : float > 0, default 1e-14
        Stop when the squared error changes by less than ``tol * ||cp||^2`` in a sweep.
    rng : int, Generator or None

    Returns
    -------
    ProjectionResult

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, concatenate
    >>> t = random_cp((5, 5, 5), 2, rng=np.random.default_rng(0))
    >>> res = project_rank(concatenate(t, t), 2)  # 4 components, rank 2 really
    >>> res.cp.weights.shape[0], bool(res.relative_error < 1e-7)
    (2, True)
    """
    f = "project_rank"
    t = as_cp(cp)
    if cp_rank(t) <= rank:
        return ProjectionResult(t, 0.0, 0.0, 0, True)
    _check_projectable(cp_rank(t), "The 'cp' parameter", f)
    original = t
    t_norm = norm(original)
    merged = _merge_parallel(t)
    if cp_rank(merged) <= rank:
        err = distance(merged, original)
        return ProjectionResult(merged, err, err / t_norm if t_norm > 0 else 0.0, 0, True)
    t = merged
    gen = as_generator(rng)
    best: ProjectionResult | None = None
    for r, stream in enumerate(gen.spawn(n_restarts)):
        if r == 0 and init is not None:
            w = as_cp(init, name="init")
            if cp_shape(w) != cp_shape(t) or cp_rank(w) != rank:
                raise ValueError(
                    f"The 'init' of {f} must have shape {cp_shape(t)} and {rank} components. "
                    f"Got {cp_shape(w)} with {cp_rank(w)}."
                )
            factors = [x.copy() for x in w.factors]
            factors[0] = factors[0] * w.weights[None, :]
        else:
            factors = _projection_init(t, rank, stream, random=r > 0)
        factors, it, conv = _project_als(t, factors, max_iter, tol)
        x = CPTensor((np.ones(rank), factors))
        err = distance(x, original)  # against the input, not the merged tensor
        res = ProjectionResult(x, err, err / t_norm if t_norm > 0 else 0.0, it, conv)
        if best is None or res.error < best.error:
            best = res
    assert best is not None
    return best
