"""CP-ALS on observed entries: alternating least squares over the sampled joint actions only.

This is Jain & Oh's (2014) alternating minimisation for tensor completion extended to order n
(ALGORITHMS.md section 2): the objective is

    sum_j c_j ||y_j - T(u_j, .)||^2 + ridge * sum_i ||A_i||_F^2

over the m distinct observed joint actions u_j with visit counts c_j and mean observations
y_j (a scalar reward, or a whole next-state fibre for a transition tensor). A full factor
matrix is updated at a time by |U| independent k x k ridge systems, solved as one stacked
array. Their normal equations are sums over the observations of each action; consecutive
modes whose joint actions number at most 4096 form a block whose rows are summed per joint
action (cell) once, while the other blocks' row products stay fixed, and each of its modes
then sums over the cells only. With prefix and suffix products over the blocks a sweep costs
O(m b k^2 + n |U| k^3) for b blocks (b = 4 at n = 10, |U| = 10), never |U|^n. After every
update the components are rebalanced across modes (same tensor, smallest ridge penalty), and
an extrapolated step is kept only when it lowers the objective, so the objective decreases
monotonically.

Speed (ALGORITHMS.md sec. 9): the per-block sort of the observations is built once per
problem (a counting sort) and inherited by the training split of `fit_cp_als_cv`, so every
sweep, restart and ridge shares it (a block sweep gives the per-mode sweep's updates up to
rounding, in fewer passes); the (k, m) work arrays are allocated once per problem and
rank; rebalancing touches only k x k numbers (its multipliers are folded into the next
normal equations); everything per observation is vectorised
(``np.take``, segment sums with ``np.add.reduceat``), with Python loops over modes and
actions only. `fit_cp_als_cv` ranks its ridges by one warm-started path of short fits and
stops the path once the held-out error keeps rising.

``simplex_rows=True`` fits P(s) as ``q_0(s') + sum_r (x)_i a_{r,i}(u_i) c_r(s')`` with
``sum_{s'} q_0 = 1`` and every ``c_r`` summing to zero, so every fibre P-hat(s)(u, .) sums to
one for every joint action u, exactly (DESIGN.md, "Estimators"). When every observed row sums
to one, the least-squares updates preserve both constraints by themselves; they are also
re-imposed after each update against rounding drift.

tensorly's ``parafac`` with a mask needs the dense tensor and mask (|U|^n entries): that is the
gap this module fills.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse
import tensorly as tl
from numpy.typing import ArrayLike, NDArray

from .. import _parallel
from .._validation import (
    MAX_ITER,
    MAX_RANK,
    MAX_RESTARTS,
    NONE,
    SEED,
    SHAPE,
    Checked,
    Flag,
    Int,
    Options,
    Real,
    as_generator,
    as_real,
    check_choice,
    check_index_rows,
    check_int,
    validate_params,
)
from ..cp import CPTensor, as_cp, constant_cp, cp_shape, evaluate, evaluate_fibers, norm
from ..exceptions import ConvergenceWarning
from ..sparse import row_keys

__all__ = [
    "INITS",
    "RIDGE_GRID",
    "SOLVERS",
    "CPFit",
    "CVFit",
    "ConvergenceWarning",
    "fit_cp_als",
    "fit_cp_als_cv",
    "refit_cp_als",
    "ridge_unit",
    "unfolding_gram",
]

INITS: tuple[str, ...] = ("svd", "random")
#: Largest |value| a fit accepts: sums of squares over 10^10 samples stay finite (1e144^2 *
#: 1e10 < 1.8e308), and no reward or probability comes near it.
MAX_ABS_VALUE = 1e144

#: The constraints of a completion problem's parameters (coords, values, shape, rank, counts),
#: shared by the solvers' `validate_params` declarations; `_check_problem` checks them.
PROBLEM_CONSTRAINTS: dict[str, Any] = dict(
    coords=Checked("an int array (m, n) of entries inside shape"),
    values=Checked("m finite values, shape (m,) or (m, d)"),
    shape=SHAPE,
    rank=Int(1, MAX_RANK),
    counts=Checked("m finite non-negative weights, not all zero, or None"),
)

#: Solvers of `fit_cp_als`: alternating least squares, or Levenberg-Marquardt (lm.py).
SOLVERS: tuple[str, ...] = ("als", "lm")


@dataclass(frozen=True)
class CPFit:
    """Result of `fit_cp_als`.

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


@dataclass(frozen=True, eq=False)
class _Groups:
    """The observations of one mode listed action by action: the scatter-sum layout.

    ``perm`` holds the rows sorted by that mode's action (a counting sort, once per problem);
    ``actions`` are the observed actions and ``starts`` / ``stops`` their segments in ``perm``
    order, so per-action sums are contiguous segment sums (``np.add.reduceat``). A subset of
    the rows (a training split) inherits the order without sorting again.
    """

    perm: NDArray[np.intp]
    actions: NDArray[np.intp]
    starts: NDArray[np.intp]
    stops: NDArray[np.intp]
    size: int

    @staticmethod
    def build(col: NDArray[np.intp], size: int) -> _Groups:
        # A 16-bit key makes numpy's stable argsort a radix sort: O(m), not O(m log m).
        key = col.astype(np.uint16) if size <= 2**16 else col
        return _Groups._segments(np.argsort(key, kind="stable"), col, size)

    @staticmethod
    def _segments(perm: NDArray[np.intp], col: NDArray[np.intp], size: int) -> _Groups:
        counts = np.bincount(col, minlength=size)
        stops = np.cumsum(counts)
        actions = np.flatnonzero(counts)
        return _Groups(
            perm.astype(np.intp, copy=False),
            actions,
            (stops - counts)[actions],
            stops[actions],
            size,
        )

    def subset(self, new_row: NDArray[np.intp], col: NDArray[np.intp]) -> _Groups:
        """The grouping of a subset of rows; ``new_row[r]`` is row r's index in it, or -1."""
        p = new_row[self.perm]
        return _Groups._segments(p[p >= 0], col, self.size)


@dataclass(frozen=True, eq=False)
class _Block:
    """Consecutive modes swept together, their rows grouped by the modes' joint action (cell).

    The other modes' row products are fixed while a block's modes are updated in turn
    (Gauss-Seidel order), so their sums of z z^T and z t per cell are taken in one pass over
    the observations per block; each mode's normal equations are then sums over the cells,
    weighted by the block's other factor rows (|cells| <= 4096, not m). At n = 10, |U| = 10
    a sweep makes 4 passes instead of 10; a one-mode block is the plain per-mode update.
    """

    modes: tuple[int, ...]
    sizes: tuple[int, ...]
    col: NDArray[np.intp]  # (m,) the joint index over the block's modes, row-major
    groups: _Groups  # rows cell by cell; groups.actions are the observed cells
    digits: tuple[NDArray[np.intp], ...]  # per mode of the block: each observed cell's action
    seen: tuple[NDArray[np.intp], ...]  # per mode of the block: its actions in some cell
    yw: NDArray[np.float64] | None  # w y in cell order (1, m) for scalar values, else None

    @staticmethod
    def of(
        modes: tuple[int, ...],
        sizes: tuple[int, ...],
        col: NDArray[np.intp],
        g: _Groups,
        yw: NDArray[np.float64] | None,
    ) -> _Block:
        raw = np.unravel_index(g.actions, sizes) if len(modes) > 1 else (g.actions,)
        digits = tuple(np.asarray(d, dtype=np.intp) for d in raw)
        seen = tuple(np.unique(d) for d in digits)
        return _Block(modes, sizes, col, g, digits, seen, None if yw is None else yw[:, g.perm])


#: Most joint actions (cells) of a block of modes swept together (`_Block`) and of a group
#: whose row products are gathered from one table (`_Problem.blocks`).
_BLOCK_CELLS = 4096


#: Largest rank whose per-action Gram matrices are summed from the k (k + 1) / 2 products
#: of factor rows (one ``np.add.reduceat`` for all actions); above it one small GEMM per
#: action is faster (measured at m = 6 10^4: 10 % faster pairwise at k = 2, 25 % slower at 4).
#: Above it a sweep also takes one mode per block: a GEMM per cell of a block (up to
#: `_BLOCK_CELLS` of them, a Python loop) would cost more than it saves.
_PAIRWISE_MAX_RANK = 3


class _Work:
    """The (k, m) buffers of one problem and rank, reused by every sweep, restart and ridge.

    Allocating them per sweep costs more than the arithmetic at m ~ 10^5: every fresh large
    array is page-faulted in again.
    """

    def __init__(self, n: int, k: int, m: int, trailing: bool) -> None:
        self.pairs = [(p, q) for p in range(k) for q in range(p, k)]
        # Entry (p, q) of a k x k Gram block is pairwise product number full[p k + q].
        self.iu = np.array([p for p, _ in self.pairs], dtype=np.intp)
        self.ju = np.array([q for _, q in self.pairs], dtype=np.intp)
        index = {pq: i for i, pq in enumerate(self.pairs)}
        self.full = np.array(
            [index[(min(p, q), max(p, q))] for p in range(k) for q in range(k)], dtype=np.intp
        )
        self.suffix = np.empty((max(n - 1, 1), k, m))
        self.prefix = np.empty((k, m))
        self.z = np.empty((k, m))
        self.zs = np.empty((k, m))
        self.gath = np.empty((k, m))
        self.t = np.empty((k, m)) if trailing else self.gath[:0]
        self.ts = np.empty((k, m)) if trailing else self.gath[:0]
        rows = len(self.pairs) + k if k <= _PAIRWISE_MAX_RANK else k
        self.prods = np.empty((rows, m))


@dataclass
class _Problem:
    """Validated observations, with everything the sweeps reuse built once.

    Every (m,) quantity is held weighted by w = sqrt(c): the objective is then the plain
    squared distance ||w y - w T(u)||^2, and the count weights never need a pass of their own.
    """

    idx: NDArray[np.int64]
    y: NDArray[np.float64]
    c: NDArray[np.float64]
    shape: tuple[int, ...]
    trailing: bool
    simplex_rows: bool
    #: How to group a subset from its parent's groups (parent, new_row), instead of sorting.
    _parent: tuple[_Problem, NDArray[np.intp]] | None = None
    cols: list[NDArray[np.intp]] = field(init=False)
    w: NDArray[np.float64] = field(init=False)
    yw: NDArray[np.float64] = field(init=False)
    _svd_dirs: dict[int, NDArray[np.float64]] = field(init=False, default_factory=dict)
    _sweep_blocks: dict[bool, list[_Block]] = field(init=False, default_factory=dict)
    _work: dict[int, _Work] = field(init=False, default_factory=dict)
    _blocks: list[tuple[tuple[int, ...], NDArray[np.intp]]] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.cols = [np.ascontiguousarray(self.idx[:, i], dtype=np.intp) for i in range(self.n)]
        self.w = np.sqrt(self.c)
        self.yw = np.ascontiguousarray(self.y.T * self.w[None, :])  # (d, m)

    def sweep_blocks(self, rank: int) -> list[_Block]:
        """The `_Block` s of a sweep at ``rank``: `blocks` up to rank `_PAIRWISE_MAX_RANK`,
        one mode each above it. Built when first needed (never for held-out entries, which
        are only scored): inherited from the parent problem's order, or sorted."""
        joint = rank <= _PAIRWISE_MAX_RANK
        if joint not in self._sweep_blocks:
            layout = self.blocks() if joint else [((j,), c) for j, c in enumerate(self.cols)]
            sizes = [tuple(self.shape[i] for i in modes) for modes, _ in layout]
            if self._parent is not None:
                parent, new_row = self._parent
                groups = [
                    b.groups.subset(new_row, col)
                    for b, (_, col) in zip(parent.sweep_blocks(rank), layout, strict=True)
                ]
            else:
                groups = [
                    _Groups.build(col, math.prod(sz))
                    for (_, col), sz in zip(layout, sizes, strict=True)
                ]
            yw = None if self.trailing else self.yw
            self._sweep_blocks[joint] = [
                _Block.of(modes, sz, col, g, yw)
                for (modes, col), sz, g in zip(layout, sizes, groups, strict=True)
            ]
        return self._sweep_blocks[joint]

    @property
    def n(self) -> int:
        return len(self.shape)

    @property
    def m(self) -> int:
        return int(self.idx.shape[0])

    def subset(self, rows: NDArray[np.intp]) -> _Problem:
        """The problem on ``rows`` (in that order), its groupings inherited, not re-sorted."""
        new_row = np.full(self.m, -1, dtype=np.intp)
        new_row[rows] = np.arange(rows.shape[0])
        return _Problem(
            self.idx[rows],
            self.y[rows],
            self.c[rows],
            self.shape,
            self.trailing,
            self.simplex_rows,
            (self, new_row),
        )

    def work(self, rank: int) -> _Work:
        if rank not in self._work:
            self._work[rank] = _Work(self.n, rank, self.m, self.trailing)
        return self._work[rank]

    def blocks(self) -> list[tuple[tuple[int, ...], NDArray[np.intp]]]:
        """Consecutive modes grouped while their joint actions number at most `_BLOCK_CELLS`,
        each group with its joint index (row-major over the group's modes).

        A full row product from the small table of a group (at most `_BLOCK_CELLS` x k)
        gathers once per group instead of once per mode: 4 gathers instead of 10 at n = 10,
        |U| = 10.
        """
        if self._blocks is None:
            self._blocks = []
            i = 0
            while i < self.n:
                modes, size, joint = [i], self.shape[i], self.cols[i]
                while i + len(modes) < self.n:
                    nxt = i + len(modes)
                    if size * self.shape[nxt] > _BLOCK_CELLS:
                        break
                    joint = joint * self.shape[nxt] + self.cols[nxt]
                    size *= self.shape[nxt]
                    modes.append(nxt)
                self._blocks.append((tuple(modes), joint))
                i += len(modes)
        return self._blocks

    def intercept(self) -> NDArray[np.float64]:
        """q_0 of the constant fit: the count-weighted mean row (renormalised)."""
        q0 = (self.c @ self.y) / self.c.sum()
        return q0 + (1.0 - q0.sum()) / q0.shape[0]

    @functools.cached_property
    def start(self) -> tuple[NDArray[np.float64], float]:
        """The starting q_0 (the intercept, or zeros) and the rms of the rest of the data."""
        d = self.y.shape[1]
        q0 = self.intercept() if self.simplex_rows else np.zeros(d)
        target = self.y - q0[None, :]
        rms = float(np.sqrt(np.average(np.sum(target**2, axis=1), weights=self.c) / max(d, 1)))
        return q0, rms or 1.0

    @functools.cached_property
    def free_power(self) -> float:
        """sum_j c_j ||y_j - q_0||^2 (q_0 the starting intercept, zero without simplex rows)."""
        q0 = self.start[0]
        return float(np.sum(self.c @ (self.y - q0[None, :]) ** 2))

    def svd_directions(self, mode: int) -> NDArray[np.float64]:
        """Eigenvectors (descending) of the Gram matrix of the zero-filled unfolding, cached."""
        if not self._svd_dirs:
            target = self.y - self.intercept()[None, :] if self.simplex_rows else self.y
            for j, g in enumerate(_unfolding_grams(self.cols, target, self.shape)):
                self._svd_dirs[j] = np.linalg.eigh(g)[1][:, ::-1]
        return self._svd_dirs[mode]


def _check_problem(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    counts: ArrayLike | None,
    func: str = "fit_cp_als",
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], bool]:
    """Validated (coords, values as (m, d), counts, whether values had a trailing mode);
    errors name ``func`` (the completion solvers share this check)."""
    idx = check_index_rows(coords, shape, "coords", func, min_rows=1)
    m = idx.shape[0]
    y = as_real(values, "values", func)
    trailing = y.ndim == 2
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2 or y.shape[0] != m:
        raise ValueError(
            f"The 'values' parameter of {func} must have shape ({m},) or ({m}, d). "
            f"Got {np.shape(values)}."
        )
    if not np.all(np.isfinite(y)):
        raise ValueError(f"The 'values' parameter of {func} contains NaN or infinity.")
    if np.max(np.abs(y)) > MAX_ABS_VALUE:
        raise ValueError(
            f"The 'values' parameter of {func} must lie in [-{MAX_ABS_VALUE:.0e}, "
            f"{MAX_ABS_VALUE:.0e}] (their squares, summed over the samples, enter the normal "
            f"equations). Got {float(np.max(np.abs(y))):.3g}; rescale them."
        )
    if counts is None:
        c = np.ones(m)
    else:
        c = as_real(counts, "counts", func)
        if c.shape != (m,) or not np.all(np.isfinite(c)) or c.min() < 0 or not c.sum() > 0:
            raise ValueError(
                f"The 'counts' parameter of {func} must be {m} finite non-negative weights, "
                "not all zero."
            )
    return idx, y, c, trailing


def _check_simplex(y: NDArray[np.float64], simplex_rows: bool, trailing: bool) -> None:
    if simplex_rows and not trailing:
        raise ValueError("simplex_rows=True needs values of shape (m, d) with a trailing mode.")
    if simplex_rows and np.abs(y.sum(axis=1) - 1.0).max() > 1e-9:
        raise ValueError("simplex_rows=True needs every observed row of 'values' to sum to one.")


def _table(f: NDArray[np.float64]) -> NDArray[np.float64]:
    """F.T as a C-contiguous (k, |U|) table: gathers from it give the (k, m) sweep layout."""
    return np.ascontiguousarray(f.T)


def _gather(f: NDArray[np.float64], col: NDArray[np.intp], out: NDArray[np.float64]) -> None:
    """out[:] = F[col].T, (k, m); ``mode="clip"`` lets numpy write into ``out`` unbuffered."""
    _table(f).take(col, axis=1, out=out, mode="clip")


def _cell_sums(
    blk: _Block, o: NDArray[np.float64], t: NDArray[np.float64], ws: _Work
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Per observed cell of the block: the sums of the products z_p z_q (p <= q) and z_p t_p
    of its rows, (P, cells) in `_Work.pairs` order then the k right-hand sides.

    ``o`` (k, m) holds the other blocks' row products in row order, ``t`` (k, m) or (1, m)
    the right-hand side already in ``blk.groups.perm`` order. One gather puts ``o`` in cell
    order; the sums are then segment sums, O(m k^2). Above rank `_PAIRWISE_MAX_RANK` (one
    mode per block) the sums are the k right-hand sides only and the Gram blocks, returned
    second (else None), come from one small GEMM per cell, (cells, k, k).
    """
    g = blk.groups
    k = o.shape[0]
    zs, prods = ws.zs, ws.prods
    o.take(g.perm, axis=1, out=zs, mode="clip")
    if k <= _PAIRWISE_MAX_RANK:
        npair = len(ws.pairs)
        for i, (p, q) in enumerate(ws.pairs):
            np.multiply(zs[p], zs[q], out=prods[i])
        np.multiply(zs, t, out=prods[npair:])
        return np.add.reduceat(prods, g.starts, axis=1), None
    gram = np.empty((g.actions.shape[0], k, k))
    for i, (lo, hi) in enumerate(zip(g.starts.tolist(), g.stops.tolist(), strict=True)):
        seg = zs[:, lo:hi]
        np.matmul(seg, seg.T, out=gram[i])
    np.multiply(zs, t, out=prods)
    return np.add.reduceat(prods, g.starts, axis=1), gram


def _update_mode(
    blk: _Block,
    pos: int,
    sums: tuple[NDArray[np.float64], NDArray[np.float64] | None],
    others: list[NDArray[np.float64]],
    ws: _Work,
    scale: NDArray[np.float64],
    ctc: NDArray[np.float64] | None,
    ridge: float,
) -> NDArray[np.float64]:
    """Mode ``blk.modes[pos]``'s new factor: per action a, (sum z z^T * S + ridge I)^-1 sum z t.

    The true row products are z = h * (scale * o): ``h`` the current rows of the block's
    other modes (``others``, the block's factors; empty for a one-mode block) at each cell,
    ``o`` the other blocks' products whose cell sums `_cell_sums` took (``sums``), ``scale``
    their rebalancing multipliers since they were gathered (applied to the k x k sums
    instead); S = C^T C with a trailing
    mode (``ctc``) and ones without. The sums over an action's cells are a bincount over
    the cells, and the |U| systems are solved as one stacked array.
    """
    k = scale.shape[0]
    size = blk.sizes[pos]
    weight = np.outer(scale, scale)
    if ctc is not None:
        weight *= ctc
    out = np.zeros((size, k))  # an action never observed gets a zero row
    cell, cell_gram = sums
    pairwise = cell_gram is None
    npair = len(ws.pairs) if pairwise else 0
    if len(blk.modes) == 1:
        actions, agg = blk.groups.actions, cell
    else:
        h = np.ones((k, cell.shape[1]))
        for q, f in enumerate(others):
            if q != pos:
                h *= _table(f).take(blk.digits[q], axis=1)
        wsum = np.empty_like(cell)
        for i, (p, q) in enumerate(ws.pairs):
            np.multiply(cell[i], h[p] * h[q], out=wsum[i])
        np.multiply(cell[npair:], h, out=wsum[npair:])
        dig, actions = blk.digits[pos], blk.seen[pos]
        agg = np.stack([np.bincount(dig, weights=row, minlength=size)[actions] for row in wsum])
    rhs = agg[npair:] * scale[:, None]  # (k, observed actions)
    if pairwise:
        if k <= 2 and ridge > 0:
            out[actions] = _solve_small(agg[:npair] * weight[ws.iu, ws.ju][:, None], rhs, ridge)
            return out
        gram = agg[ws.full].T.reshape(-1, k, k) * weight
    else:
        gram = cell_gram * weight
    gram.reshape(-1, k * k)[:, :: k + 1] += ridge
    out[actions] = np.linalg.solve(gram, rhs.T[..., None])[..., 0]
    return out


def _solve_small(
    upper: NDArray[np.float64], rhs: NDArray[np.float64], ridge: float
) -> NDArray[np.float64]:
    """Closed-form solutions of the stacked ridge systems at k = 1, 2, (s, k).

    ``upper`` holds the Gram entries (a,) or (a, b, d) of every system, (P, s), ``rhs`` the
    right-hand sides (k, s); ridge > 0 keeps the systems positive definite. A stacked LAPACK
    call costs more than this arithmetic, and Cramer's rule is forward stable for 2 x 2
    systems (Higham, Accuracy and Stability of Numerical Algorithms, ch. 1).
    """
    if rhs.shape[0] == 1:
        return (rhs / (upper + ridge)).T
    a, b, d = upper[0] + ridge, upper[1], upper[2] + ridge
    det = a * d - b * b
    x = np.empty((rhs.shape[1], 2))
    x[:, 0] = (d * rhs[0] - b * rhs[1]) / det
    x[:, 1] = (a * rhs[1] - b * rhs[0]) / det
    return x


def _col_norms(f: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.sqrt(np.einsum("ij,ij->j", f, f))


def _balance(norms: NDArray[np.float64]) -> NDArray[np.float64]:
    """Multipliers (modes, k) giving every component equal column norms across the modes.

    Their product over the modes is one (same tensor); equal norms minimise the ridge
    penalty among the rescalings. Components with a zero column are left alone.
    """
    if norms.min() > 0:
        return norms.prod(axis=0) ** (1.0 / norms.shape[0]) / norms
    alive = np.all(norms > 0, axis=0)
    safe = np.where(alive[None, :], norms, 1.0)
    target = np.prod(safe, axis=0) ** (1.0 / norms.shape[0])
    return np.where(alive[None, :], target[None, :] / safe, 1.0)


def _rebalance(st: _State, trailing: bool) -> None:
    """Rebalance the factors in place (see `_balance`)."""
    mats = st.a + ([st.c] if trailing else [])
    scales = _balance(np.array([_col_norms(f) for f in mats]))
    for f, sc in zip(mats, scales, strict=True):
        f *= sc


def _objective(
    st: _State, pb: _Problem, ridge: float, ws: _Work
) -> tuple[float, NDArray[np.float64], float]:
    """`_loss` of the state from scratch: objective, weighted fitted values w T(u_j, .) (d, m)
    and the power of their free part."""
    x = ws.z
    for b, (modes, col) in enumerate(pb.blocks()):
        f = tl.tenalg.khatri_rao([st.a[i] for i in modes])  # the group's rows, row-major
        if b == 0:
            _gather(f, col, x)
        else:
            _gather(f, col, ws.gath)
            x *= ws.gath
    x *= pb.w
    pen = sum(float(np.vdot(f, f)) for f in st.a)
    if pb.trailing:
        pen += float(np.vdot(st.c, st.c))
    return _loss(pb, st.c @ x, st.q0, ridge * pen)


def _loss(
    pb: _Problem, fitted: NDArray[np.float64], q0: NDArray[np.float64], penalty: float
) -> tuple[float, NDArray[np.float64], float]:
    """Objective, weighted fitted values and the power of their free part, given C z weighted
    (d, m) and the intercept (the free part is C z: without q_0)."""
    free = float(np.vdot(fitted, fitted))
    if pb.simplex_rows:
        fitted += q0[:, None] * pb.w[None, :]
    resid = pb.yw - fitted
    return float(np.vdot(resid, resid)) + penalty, fitted, free


def _sweep(
    st: _State, pb: _Problem, ridge: float, ws: _Work
) -> tuple[float, NDArray[np.float64], float]:
    """One ALS sweep over every mode, block by block (`_Block`); returns `_loss` after it.

    The other blocks' row products come from a prefix (updated blocks) and a suffix (blocks
    at the start of the sweep) product of gathered block tables, so a sweep gathers
    O(m (blocks) k) values. After every update the components are rebalanced; the
    multipliers are not applied to the gathered (k, m) products but tracked per mode
    (``acc``: since the mode's last gather) and folded into the k x k normal equations, so
    rebalancing costs O(n k) per update.
    """
    w, n = pb.w, pb.n
    k, m = st.c.shape[1], pb.m
    trailing = pb.trailing
    blocks = pb.sweep_blocks(k)
    nb = len(blocks)
    norms = np.array([_col_norms(f) for f in st.a + ([st.c] if trailing else [])])
    # acc[i]: the rebalancing multipliers not yet applied to factor i, nor to its gathered
    # values (row n, trailing: to C and to t). True factor i = st.a[i] * acc[i].
    acc = np.ones_like(norms)
    _suffixes(st, blocks, w, ws)
    ctc = None
    if trailing:
        ctc = st.c.T @ st.c
        np.matmul(st.c.T, pb.yw, out=ws.t)  # C^T (w y - w q_0), (k, m)
        if pb.simplex_rows:
            ws.t -= np.outer(st.q0 @ st.c, w)
    x = ws.z
    for b, blk in enumerate(blocks):
        o = _outside_rows(b, nb, w, ws, (k, m))
        if trailing:
            ws.t.take(blk.groups.perm, axis=1, out=ws.ts, mode="clip")
            rhs = ws.ts
        else:
            assert blk.yw is not None  # built for scalar values
            rhs = blk.yw
        sums = _cell_sums(blk, o, rhs, ws)
        # The multipliers of o (every mode outside the block) and, with a trailing mode, of
        # C and t (row n of acc) since they were gathered.
        outside = [i for i in range(acc.shape[0]) if i not in blk.modes]
        several = len(blk.modes) > 1
        for pos, j in enumerate(blk.modes):
            others = [st.a[i] * acc[i] for i in blk.modes] if several else []
            dj = acc[outside].prod(axis=0)
            st.a[j] = _update_mode(blk, pos, sums, others, ws, dj, ctc, ridge)
            norms[j] = _col_norms(st.a[j])
            acc[j] = 1.0
            scales = _balance(norms)
            norms *= scales
            acc *= scales
        for i in blk.modes:  # applied to the block's factors before their table is gathered
            st.a[i] *= acc[i]
            acc[i] = 1.0
        _advance_prefix(b, nb, tl.tenalg.khatri_rao([st.a[i] for i in blk.modes]), blk, w, ws)
    d_all = acc[:n].prod(axis=0)  # x times d_all is the product of the current factors
    if trailing:
        d_all = _update_trailing(st, pb, x, d_all, ridge, norms, acc)
    for f, sc in zip(st.a + ([st.c] if trailing else []), acc, strict=True):
        f *= sc
    fitted = (st.c * d_all[None, :]) @ x
    return _loss(pb, fitted, st.q0, ridge * float(np.sum(norms * norms)))


def _outside_rows(
    b: int, nb: int, w: NDArray[np.float64], ws: _Work, shape: tuple[int, int]
) -> NDArray[np.float64]:
    """The (k, m) product of the rows of every block but ``b``, weighted by w: the prefix
    (blocks already updated this sweep) times the suffix (blocks after ``b``)."""
    if nb == 1:
        return np.broadcast_to(w[None, :], shape)
    if b == 0:
        return ws.suffix[0]
    if b == nb - 1:
        return np.multiply(ws.prefix, w, out=ws.z)
    return np.multiply(ws.prefix, ws.suffix[b], out=ws.z)


def _advance_prefix(
    b: int,
    nb: int,
    table: NDArray[np.float64],
    blk: _Block,
    w: NDArray[np.float64],
    ws: _Work,
) -> None:
    """Fold block ``b``'s updated table (its joint rows, gathered) into the prefix; after
    the last block ``ws.z`` holds the full weighted row product."""
    if b == 0:
        _gather(table, blk.col, ws.prefix)
        if nb == 1:
            np.multiply(ws.prefix, w, out=ws.z)
    else:
        _gather(table, blk.col, ws.gath)
        if b < nb - 1:
            ws.prefix *= ws.gath
        else:  # o (prefix * w, in ws.z) times the last block: the full row product
            ws.z *= ws.gath


def _suffixes(st: _State, blocks: list[_Block], w: NDArray[np.float64], ws: _Work) -> None:
    """ws.suffix[b] = w * prod_{b' > b} (block b' table)[cols] for b < blocks - 1; a block's
    table holds its cells' rows, the Khatri-Rao product of its factors (row-major)."""
    run = w[None, :]
    for b in range(len(blocks) - 1, 0, -1):
        table = tl.tenalg.khatri_rao([st.a[i] for i in blocks[b].modes])
        _gather(table, blocks[b].col, ws.gath)
        np.multiply(run, ws.gath, out=ws.suffix[b - 1])
        run = ws.suffix[b - 1]


def _update_trailing(
    st: _State,
    pb: _Problem,
    x: NDArray[np.float64],
    d_all: NDArray[np.float64],
    ridge: float,
    norms: NDArray[np.float64],
    acc: NDArray[np.float64],
) -> NDArray[np.float64]:
    """The trailing factor C (and q_0 with simplex rows) given the full row product.

    ``x * d_all`` is the weighted product of the action factors (k, m). Rebalances after the
    update and returns the new ``d_all``; ``norms`` and ``acc`` are updated in place.
    """
    n = pb.n
    k = st.c.shape[1]
    gram = (x @ x.T) * (d_all[:, None] * d_all[None, :])
    xw = (x @ pb.w) * d_all  # sum_j c_j z_j
    rhs = (pb.yw @ x.T) * d_all[None, :] - np.outer(st.q0, xw)  # (d, k)
    st.c = np.asarray(np.linalg.solve(gram + ridge * np.eye(k), rhs.T).T, dtype=float)
    if pb.simplex_rows:
        st.c -= st.c.mean(axis=0, keepdims=True)
        st.q0 = (pb.yw @ pb.w - st.c @ xw) / float(np.sum(pb.c))
        st.q0 += (1.0 - st.q0.sum()) / st.q0.shape[0]
    acc[n] = 1.0
    norms[n] = _col_norms(st.c)
    scales = _balance(norms)
    acc *= scales
    norms *= scales
    return d_all * scales[:n].prod(axis=0)


def unfolding_gram(
    coords: NDArray[np.int64], values: NDArray[np.float64], shape: tuple[int, ...], mode: int
) -> NDArray[np.float64]:
    """Gram matrix X_(mode) X_(mode)^T of the mode-``mode`` unfolding of a sparse tensor.

    The zero-filled tensor has ``values`` (m,) or (m, d) at ``coords``; with a trailing
    dimension it is order n+1 and ``mode = n`` unfolds the trailing mode. Entries are grouped
    on the other modes' keys (one sort), O(m log m + m |U|): an |U| x |U| matrix, never the
    |U|^(n-1) columns. A column holding one entry only adds to the diagonal (a bincount);
    the sparse product runs over the columns holding several, few when the data are sparse.
    """
    y = values if values.ndim == 2 else values[:, None]
    n = len(shape)
    if mode == n:
        return y.T @ y
    others = [i for i in range(n) if i != mode]
    sizes = tuple(shape[i] for i in others)
    if math.prod(sizes) >= 2**62:  # byte keys
        keys: NDArray[Any] = row_keys(coords[:, others], sizes)
    else:  # the row-major index over the other modes
        keys = np.zeros(coords.shape[0], dtype=np.int64)
        for i, size in zip(others, sizes, strict=True):
            keys *= size
            keys += coords[:, i]
    return _mode_gram(coords[:, mode], keys, y, shape[mode])


def _unfolding_grams(
    cols: list[NDArray[np.intp]], y: NDArray[np.float64], shape: tuple[int, ...]
) -> list[NDArray[np.float64]]:
    """`unfolding_gram` of every joint-action mode, the column keys from one linear index."""
    n = len(shape)
    if math.prod(shape) >= 2**62 or n == 1:
        idx = np.stack(cols, axis=1)
        return [unfolding_gram(idx, y, shape, j) for j in range(n)]
    strides = [math.prod(shape[i + 1 :]) for i in range(n)]
    full = np.zeros(cols[0].shape[0], dtype=np.int64)
    for col, stride in zip(cols, strides, strict=True):
        full += col * stride
    return [_mode_gram(cols[j], full - cols[j] * strides[j], y, shape[j]) for j in range(n)]


def _mode_gram(
    act: NDArray[Any], keys: NDArray[Any], y: NDArray[np.float64], size: int
) -> NDArray[np.float64]:
    """sum over columns (equal ``keys``) of x x^T, x the column's values at rows ``act``."""
    if keys.dtype == np.int64:
        srt = np.sort(keys)
        repeated = srt[1:][srt[1:] == srt[:-1]]
        shared = np.isin(keys, repeated) if repeated.size else np.zeros(keys.shape[0], bool)
    else:  # byte keys (more than 2^62 columns)
        _, inv, per = np.unique(keys, return_inverse=True, return_counts=True)
        shared = per[inv.ravel()] > 1
    out = np.zeros((size, size))
    sq = np.einsum("ij,ij->i", y, y)
    sq[shared] = 0.0
    out[np.diag_indices(size)] = np.bincount(act, weights=sq, minlength=size)
    if shared.any():
        d = y.shape[1]
        _, sub = np.unique(keys[shared], return_inverse=True)
        n_cols = int(sub.max()) + 1
        # Columns (other-mode key, t): duplicates are summed by the COO -> CSR conversion.
        keys_t = (sub.ravel()[:, None] * d + np.arange(d)[None, :]).ravel()
        rows_t = np.repeat(act[shared], d)
        x = scipy.sparse.csr_matrix((y[shared].ravel(), (rows_t, keys_t)), shape=(size, n_cols * d))
        out += (x @ x.T).toarray()
    return out


def _init_state(init: Any, pb: _Problem, rank: int, rng: np.random.Generator) -> _State:
    shape, trailing = pb.shape, pb.trailing
    d = pb.y.shape[1]
    order = len(shape) + (1 if trailing else 0)
    q0, rms = pb.start
    q0 = q0.copy()
    scale = (rms / rank) ** (1.0 / order)
    if isinstance(init, str) and init == "random":
        a = [scale * rng.uniform(0.2, 1.0, size=(s, rank)) for s in shape]
        cm = scale * rng.standard_normal((d, rank)) if trailing else np.ones((1, rank))
    elif isinstance(init, str):  # "svd": leading eigenvectors of each unfolding's Gram matrix
        a = []
        for j, s in enumerate(shape):
            lead = pb.svd_directions(j)[:, :rank]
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
        if pb.simplex_rows:  # component 0 is the intercept: keep its q_0, fit the rest
            q0 = w[0] * factors[-1][:, 0] * np.prod([f[0, 0] for f in factors[:-1]])
            q0 = q0 + (1.0 - q0.sum()) / d
            factors = [f[:, 1:] for f in factors]
            w = w[1:]
        if factors[0].shape[1] != rank:
            raise ValueError(
                f"The 'init' CP tensor has {factors[0].shape[1]} free components; expected {rank}."
            )
        factors[0] = factors[0] * w[None, :]
        a = factors[: len(shape)]
        cm = factors[-1] if trailing else np.ones((1, rank))
    if pb.simplex_rows:
        cm = cm - cm.mean(axis=0, keepdims=True)
    st = _State(a=[np.array(f, dtype=float) for f in a], c=np.array(cm, dtype=float), q0=q0)
    _rebalance(st, trailing)
    return st


def _copy_state(st: _State) -> _State:
    return _State(a=[f.copy() for f in st.a], c=st.c.copy(), q0=st.q0.copy())


def _extrapolate(st: _State, prev: _State, beta: float) -> _State:
    """st + beta (st - prev), factor by factor (keeps sum(q_0) = 1 and zero-sum columns)."""
    return _State(
        a=[f + beta * (f - g) for f, g in zip(st.a, prev.a, strict=True)],
        c=st.c + beta * (st.c - prev.c),
        q0=st.q0 + beta * (st.q0 - prev.q0),
    )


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


@validate_params(
    **PROBLEM_CONSTRAINTS,
    ridge=Real(0.0),
    simplex_rows=Flag(),
    init=Checked("'svd', 'random' (with solver='lm' also 'auto', 'signs') or a CP tensor"),
    n_restarts=Int(1, MAX_RESTARTS),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    extrapolate=Flag(),
    solver=Options(SOLVERS),
    rng=SEED,
)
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
    extrapolate: bool = True,
    solver: str = "als",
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
        `fit_cp_als_cv`.
    simplex_rows : bool, default False
        Constrain every fibre over the trailing mode to sum to one (needs (m, d) values).
    init : {"svd", "random"} or CPTensor, default "svd"
        "svd": leading eigenvectors of the Gram matrices of the zero-filled unfoldings
        (Jain & Oh's initialisation); "random": uniform positive factors; a CPTensor: warm
        start. Restarts after the first are random. With ``solver="lm"``, "svd" is LM's
        "auto" start (`tesseract_mb.estimators.lm.fit_cp_lm`: for signed values, magnitudes
        from a nonnegative fit and signs solved exactly).
    n_restarts : int >= 1, default 1
        Independent fits; the lowest objective wins.
    max_iter : int >= 1, default 500
    tol : float > 0, default 1e-8
        Stop when a sweep changes the fitted values at the observed entries by less than
        ``tol`` relative to their norm (count-weighted).
    extrapolate : bool, default True
        After each sweep try the extrapolated point ``x + beta (x - x_prev)`` and keep it
        if it lowers the objective (Ang & Gillis' HER, step adapted between 0 and 1): the
        objective still never increases, and on nearly collinear factors the tolerance is
        met in about 0.6 times the sweeps (measured on fully observed rank-4 tensors).
    solver : {"als", "lm"}, default "als"
        "lm": Levenberg-Marquardt (`tesseract_mb.estimators.lm.fit_cp_lm`, all factors at
        once, restarts chosen on held-out entries; scalar values without ``simplex_rows``
        only; ``extrapolate`` does not apply). On nonnegative noise-free problems it
        recovers as often as ALS at 1-7x its speed (``benchmarks/bench_recovery.py``).
    rng : int, Generator or None

    Returns
    -------
    CPFit
        With ``solver="lm"`` an `~tesseract_mb.estimators.lm.LMFit` (held-out diagnostics).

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
    if solver == "lm":
        if simplex_rows or np.ndim(values) != 1:
            raise ValueError(
                "solver='lm' of fit_cp_als fits scalar values (shape (m,)) without "
                "simplex_rows; use solver='als' for tensors with a trailing mode."
            )
        from .lm import fit_cp_lm  # lm builds on this module's CPFit: imported on use

        return fit_cp_lm(
            coords,
            values,
            shape,
            rank,
            counts=counts,
            ridge=ridge,
            # "svd", the default here, is LM's default there: its SVD start for nonnegative
            # values, its sign-solving start for signed ones.
            init="auto" if isinstance(init, str) and init == "svd" else init,
            n_restarts=n_restarts,
            max_iter=max_iter,
            tol=tol,
            rng=rng,
        )
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    if isinstance(init, str):
        check_choice(init, "init", INITS, func=f)
    _check_simplex(y, simplex_rows, trailing)
    pb = _Problem(idx, y, c, shape, trailing, simplex_rows)
    return _fit(
        pb,
        rank,
        ridge,
        init,
        n_restarts,
        max_iter,
        tol,
        as_generator(rng),
        warn=True,
        accelerate=bool(extrapolate),
    ).fit


#: Path fits whose held-out error stays above the best candidate's this many sweeps in a
#: row are stopped (see `_Watch`).
WATCH_SWEEPS = 3


class _Run(NamedTuple):
    """A fit, the power sum_j c_j ||T(u_j, .)||^2 of its fitted values, its held-out error.

    The held-out error is NaN for a fit that was not watched.
    """

    fit: CPFit
    power: float
    held_out: float


@dataclass(frozen=True, eq=False)
class _Watch:
    """Held-out entries watched during a path fit, and the error that makes it a loser.

    A fit whose held-out error stays above ``above`` (the best candidate's so far) for
    ``sweeps`` sweeps in a row is stopped there: along the path such fits are the slow
    drifts into overfitting at ridges past the best, and their ranking is already plain.
    """

    val: _Problem
    above: float
    sweeps: int = WATCH_SWEEPS

    def held_out(self, st: _State) -> float:
        """sum_j c_j ||y_j - T(u_j, .)||^2 over the held-out entries."""
        return _objective(st, self.val, 0.0, self.val.work(st.c.shape[1]))[0]


def _fit(
    pb: _Problem,
    rank: int,
    ridge: float,
    init: Any,
    n_restarts: int,
    max_iter: int,
    tol: float,
    rng: np.random.Generator,
    *,
    warn: bool,
    accelerate: bool = True,
    watch: _Watch | None = None,
) -> _Run:
    ws = pb.work(rank)
    best: tuple[_State, list[float], bool, int, float] | None = None
    for r, stream in enumerate(rng.spawn(n_restarts)):
        st = _init_state(init if r == 0 else "random", pb, rank, stream)
        st, losses, converged, power = _descend(
            st, pb, ridge, ws, (max_iter, tol), accelerate, watch
        )
        if best is None or losses[-1] < best[1][-1]:
            best = (st, losses, converged, r, power)
    assert best is not None  # n_restarts >= 1
    st, losses, converged, r, power = best
    if not converged and warn:
        _parallel.warn(
            f"fit_cp_als stopped at max_iter={max_iter} before the fitted values changed by "
            f"less than tol={tol:g} (relative) in a sweep.",
            ConvergenceWarning,
        )
    fit = CPFit(
        cp=_to_cp(st, pb.trailing, pb.simplex_rows),
        n_iter=len(losses) - 1,
        losses=np.asarray(losses),
        converged=converged,
        ridge=ridge,
        restart=r,
    )
    return _Run(fit, power, math.nan if watch is None else watch.held_out(st))


def _descend(
    st: _State,
    pb: _Problem,
    ridge: float,
    ws: _Work,
    stop: tuple[int, float],
    accelerate: bool,
    watch: _Watch | None,
) -> tuple[_State, list[float], bool, float]:
    """One restart of `_fit`: sweeps to ``stop`` (max_iter, tol); state, losses, converged, power.

    The power is sum_j c_j ||T(u_j, .)||^2 of the final fitted values; a ``watch`` may end
    the sweeps early.
    """
    max_iter, tol = stop
    loss, pred, _ = _objective(st, pb, ridge, ws)
    losses = [loss]
    converged = False
    beta, beta_max = 0.5, 1.0
    above = 0
    for _ in range(max_iter):
        prev = _copy_state(st) if accelerate else None
        loss, new, free = _sweep(st, pb, ridge, ws)
        if prev is not None:
            # Extrapolation (Ang & Gillis' HER): try st + beta (st - prev); keep it only
            # if it lowers the objective, so the loss still never increases. It shortens
            # the swamps of ALS on nearly collinear factors.
            trial = _extrapolate(st, prev, beta)
            t_loss, t_pred, t_free = _objective(trial, pb, ridge, ws)
            if t_loss < loss:
                st, loss, new, free = trial, t_loss, t_pred, t_free
                beta = min(beta_max, 1.05 * beta)
                beta_max = min(1.0, 1.01 * beta_max)
            else:
                beta_max = beta
                beta = beta / 1.5
        losses.append(loss)
        # Stop on the relative change of the fitted values: with noisy data the loss is
        # dominated by the noise and barely moves while the fit still does. (The fitted
        # values are weighted by sqrt(c): these are the count-weighted sums.)
        pred -= new
        change = float(np.vdot(pred, pred))
        pred = new
        # A fit whose free components died (their fitted power is at rounding level) sits
        # at a fixed point of ridge ALS: the next sweeps keep it there.
        if change <= tol * tol * float(np.vdot(new, new)) or free <= 1e-20 * pb.free_power:
            converged = True
            break
        if watch is not None:
            above = above + 1 if watch.held_out(st) > watch.above else 0
            if above >= watch.sweeps:
                break
    return st, losses, converged, float(np.vdot(pred, pred))


@dataclass(frozen=True)
class CVFit:
    """Result of `fit_cp_als_cv`: the refit on all data and the validation curve.

    Attributes
    ----------
    fit : CPFit
        Fit on every observation with the selected ridge.
    ridges, scores : float arrays
        The candidates' ridges and held-out count-weighted squared errors; candidate 0
        (ridge ``inf``) is the constant tensor. Ridges past the path's early stop (see
        ``patience`` in `fit_cp_als_cv`) are not fitted: their scores are ``inf`` (never
        selected; ``np.argmin(scores)`` stays the selected candidate).
    ridge : float
        The selected ridge (``inf`` if the constant tensor won).
    """

    fit: CPFit
    ridges: NDArray[np.float64]
    scores: NDArray[np.float64]
    ridge: float

    @property
    def cp(self) -> CPTensor:
        """The fitted tensor."""
        return self.fit.cp


#: Sweep cap of the fits along the ridge path: they only rank the ridges (the final refit
#: runs to ``tol``), and a revived component can otherwise spend 100 sweeps per ridge.
#: Measured on the n = 10 job of issue 13 (N = 2.5e4 to 1e6): 15 sweeps choose the ridges
#: that 30 do, or better ones; 10 lose 30 % accuracy at N = 1e5, 6 pick a tiny ridge.
PATH_MAX_ITER = 15

#: Default ridge grid, in units of mean(y^2) / tau^2 (tau: the typical factor entry).
RIDGE_GRID: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0, 0.3, 0.1, 0.01, 1e-9)


def ridge_unit(values: ArrayLike, counts: ArrayLike | None, rank: int, order: int) -> float:
    """The natural scale of the ridge: mean(y^2) / tau^2 with tau = (rms(y) / rank)^(1/order).

    With balanced factors, each factor entry of a rank-k order-n tensor whose entries have
    root mean square rms is about (rms / k)^(1/n); a ridge of this unit weighs one squared
    factor entry like one squared observation.
    """
    y = np.asarray(values, dtype=float)
    y2 = np.sum(y * y, axis=1) if y.ndim == 2 else y * y
    c = np.ones(y2.shape[0]) if counts is None else np.asarray(counts, dtype=float)
    power = float(np.average(y2, weights=c)) if c.sum() > 0 else 0.0
    if power <= 0:
        return 1.0
    tau2 = (np.sqrt(power) / rank) ** (2.0 / order)
    return power / tau2


@validate_params(
    **PROBLEM_CONSTRAINTS,
    ridges=Checked("non-negative finite ridge values, or None"),
    holdout=Real(0.0, 0.5, low_open=True),
    simplex_rows=Flag(),
    init=Checked("'svd', 'random' or a CP tensor"),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    path_tol=Real(0.0, low_open=True),
    patience=(Int(1, MAX_ITER), NONE),
    refine_init=Flag(),
    rng=SEED,
)
def fit_cp_als_cv(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    rank: int,
    *,
    counts: ArrayLike | None = None,
    ridges: ArrayLike | None = None,
    holdout: float = 0.2,
    simplex_rows: bool = False,
    init: str | CPTensor = "svd",
    max_iter: int = 300,
    tol: float = 1e-7,
    path_tol: float = 1e-4,
    patience: int | None = 2,
    refine_init: bool = True,
    rng: int | np.random.Generator | None = None,
) -> CVFit:
    """CP-ALS with the ridge chosen on held-out observed entries, then refit on all of them.

    Scarce, noisy data is where plain ALS overfits and blows up (ALGORITHMS.md section 8):
    the ridge has to grow with the noise. A random ``holdout`` fraction of the distinct
    observed joint actions is set aside; each ridge of the grid (descending, warm-started)
    is fitted on the rest and scored by the count-weighted squared error on the held-out
    entries; the best is refitted on everything, warm-started from its training fit.

    The path is one warm-started sequence of short fits, not a grid of full refits
    (ALGORITHMS.md sec. 9): each fit stops at ``path_tol`` or ``PATH_MAX_ITER`` sweeps, or
    as soon as its held-out error has stayed above the best candidate's (the constant
    included) for ``WATCH_SWEEPS`` sweeps; and the path ends once the live fits' held-out
    error has risen ``patience`` ridges in a row. The slow fits are those at ridges past
    the best, drifting into overfitting: they are the ones cut short.

    Parameters not listed below are those of `fit_cp_als`.

    Parameters
    ----------
    ridges : array, optional
        Absolute ridge values to try; default `RIDGE_GRID` times `ridge_unit`.
    holdout : float in (0, 0.5], default 0.2
    path_tol : float > 0, default 1e-4
        Looser tolerance (and at most ``PATH_MAX_ITER`` sweeps) for the fits along the
        ridge path: they only rank the ridges; the final refit uses ``tol`` and ``max_iter``.
    patience : int >= 1 or None, default 2
        Stop the path once the held-out error of the live (not collapsed) fits has risen
        this many ridges in a row; the ridges left are not fitted (their scores are
        ``inf``). None fits the whole grid.
    refine_init : bool, default True
        With a CP tensor as ``init`` (an earlier fit to the same kind of data, e.g.
        Algorithm 1's previous iteration), also start a fit from it at the smallest ridge,
        kept if it scores better there on held-out entries: the path meets ``init`` at the
        largest ridge first, whose shrinkage can lose an earlier fit that was already
        right. False only seeds the path with it.

    Returns
    -------
    CVFit
    """
    f = "fit_cp_als_cv"
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    grid = _ridge_grid(ridges, y, c, shape, rank, trailing, simplex_rows)
    _check_simplex(y, simplex_rows, trailing)
    if isinstance(init, str):
        check_choice(init, "init", INITS, func=f)
    gen = as_generator(rng)
    split_rng, fit_rng = gen.spawn(2)
    full_pb = _Problem(idx, y, c, shape, trailing, simplex_rows)
    m = idx.shape[0]
    n_val = int(round(holdout * m))
    if n_val < 1 or m - n_val < 1:
        fit = _fit(full_pb, rank, float(grid[-1]), init, 1, max_iter, tol, fit_rng, warn=True).fit
        return CVFit(fit, grid, np.full(grid.shape, np.nan), float(grid[-1]))
    perm = split_rng.permutation(m)
    val, train = perm[:n_val], perm[n_val:]
    scores, candidates = _ridge_path(
        full_pb.subset(train),
        full_pb.subset(val),
        grid,
        rank,
        init,
        (min(max_iter, PATH_MAX_ITER), max(tol, path_tol)),
        patience,
        fit_rng,
        refine_init,
    )
    best = int(np.argmin(scores))
    all_ridges = np.concatenate([[np.inf], grid])
    ridge = float(all_ridges[best])
    fit = _refit(full_pb, rank, ridge, candidates[best], (max_iter, tol), fit_rng)
    return CVFit(fit, all_ridges, scores, ridge)


def refit_cp_als(
    coords: ArrayLike,
    values: ArrayLike,
    shape: tuple[int, ...],
    chosen: CVFit,
    *,
    counts: ArrayLike | None = None,
    simplex_rows: bool = False,
    max_iter: int = 300,
    tol: float = 1e-7,
    rng: int | np.random.Generator | None = None,
) -> CVFit:
    """A validated fit refitted on more entries at the ridge it was validated at.

    ``chosen`` is a `fit_cp_als_cv` result on part of these entries (the training side of a
    rank choice, `tesseract_mb.estimators.ranks.select_rank`). Its ridge is kept: choosing
    it again by a second split of all the entries would validate a second time what the
    first split already did, and at a tiny ridge the second path's winner can be a swamp
    fit that interpolates the behaviour policy's entries and extrapolates wildly elsewhere
    (measured in Algorithm 1 on the rank-8 tensor game, docs/planning.md: a whole-tensor
    error of 7.4 from a candidate at 0.14). The refit starts from ``chosen``'s tensor; as
    in `fit_cp_als_cv`, one that drifts into a wild extrapolation is replaced by it. The
    constant tensor (ridge ``inf``) is recomputed on all the entries.
    """
    f = "refit_cp_als"
    if not isinstance(chosen, CVFit):
        raise TypeError(
            f"The 'chosen' parameter of {f} must be a CVFit (a fit_cp_als_cv result); "
            f"got {type(chosen).__name__}."
        )
    shape = tuple(check_int(s, "shape", low=1, func=f) for s in shape)
    idx, y, c, trailing = _check_problem(coords, values, shape, counts)
    _check_simplex(y, simplex_rows, trailing)
    pb = _Problem(idx, y, c, shape, trailing, simplex_rows)
    rank = int(chosen.cp.weights.shape[0]) - (1 if simplex_rows else 0)
    winner = chosen.fit if math.isfinite(chosen.ridge) else None
    fit = _refit(pb, rank, chosen.ridge, winner, (max_iter, tol), as_generator(rng))
    return CVFit(fit, chosen.ridges, chosen.scores, chosen.ridge)


def _ridge_grid(
    ridges: ArrayLike | None,
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    trailing: bool,
    simplex_rows: bool,
) -> NDArray[np.float64]:
    """The ridges of `fit_cp_als_cv`, descending: the given ones (checked), or the default grid."""
    if ridges is None:
        order = len(shape) + (1 if trailing else 0)
        # With simplex rows the free components fit y - q_0, so that is the signal's scale.
        target = y - (c @ y)[None, :] / c.sum() if simplex_rows else y
        unit = ridge_unit(target if trailing else target[:, 0], c, rank, order)
        return np.array(RIDGE_GRID) * unit
    grid = np.sort(np.asarray(ridges, dtype=float))[::-1]
    if grid.ndim != 1 or grid.size == 0 or not np.all(np.isfinite(grid)) or grid.min() < 0:
        raise ValueError(
            "The 'ridges' parameter of fit_cp_als_cv must be non-negative finite numbers."
        )
    return grid


def _refit(
    pb: _Problem,
    rank: int,
    ridge: float,
    chosen: CPTensor | CPFit | None,
    stop: tuple[int, float],
    rng: np.random.Generator,
) -> CPFit:
    """The winner of the ridge path refitted on every observation (``stop``: max_iter, tol).

    A path fit is warm-started at its ridge; the constant tensor (candidate 0) is its own
    fit on all the data.
    """
    if isinstance(chosen, CPFit):
        fit = _fit(pb, rank, ridge, chosen.cp, 1, *stop, rng, warn=True).fit
        if _extrapolates(fit.cp, float(np.abs(pb.y).max())):
            fit = chosen  # the refit drifted into a wild extrapolation: keep the validated fit
        return fit
    full = _constant_cp(pb.y, pb.c, pb.shape, pb.trailing, pb.simplex_rows)
    return CPFit(
        cp=full, n_iter=0, losses=np.array([np.nan]), converged=True, ridge=math.inf, restart=0
    )


def _ridge_path(
    pb: _Problem,
    val_pb: _Problem,
    grid: NDArray[np.float64],
    rank: int,
    init: str | CPTensor,
    stop: tuple[int, float],
    patience: int | None,
    rng: np.random.Generator,
    refine_init: bool = True,
) -> tuple[NDArray[np.float64], list[CPTensor | CPFit | None]]:
    """Held-out scores and fits of the constant and of each ridge, warm-started down the grid.

    ``stop`` is the (max_iter, tol) of the path fits. Scores past an early stop are inf.
    """
    trailing, simplex_rows = pb.trailing, pb.simplex_rows
    data_norm = float(np.vdot(pb.yw, pb.yw))
    # Candidate 0 is the constant tensor (the mean, or q_0 for simplex rows): a rank-1
    # estimate that scarce data can always afford, and the fallback when every ALS fit
    # overfits or collapses towards zero (a fixed point of ridge ALS).
    const = _constant_cp(pb.y, pb.c, pb.shape, trailing, simplex_rows)
    y_max = float(np.abs(pb.y).max()) if pb.y.size else 0.0
    scores = np.full(grid.size + 1, np.inf)
    scores[0] = _score(const, val_pb.idx, val_pb.y, val_pb.c, trailing)
    candidates: list[CPTensor | CPFit | None] = [const] + [None] * grid.size
    warm: str | CPTensor = init
    last, rises = math.inf, 0  # the previous live fit's score; rises in a row since
    best = math.inf  # the best live fit's score
    for i, lam in enumerate(grid):
        # A live warm start continues the path (its vanished components re-seeded, see
        # _revive); otherwise (first ridge, or after a total collapse) try the
        # deterministic and a random initialisation. A given init (an earlier fit, e.g.
        # Algorithm 1's previous iteration) competes with the deterministic start at the
        # first ridge, so an earlier bad minimum is not inherited.
        if isinstance(warm, str):
            starts: list[str | CPTensor] = [warm, "random"]
        elif i == 0 and not isinstance(init, str):
            starts = [warm, "svd"]
        else:
            starts = [warm]
        watch = _Watch(val_pb, min(best, float(scores[0])))
        tries = [
            _fit(pb, rank, float(lam), s, 1, *stop, rng, warn=False, watch=watch) for s in starts
        ]
        if len(tries) == 2 and not isinstance(starts[0], str):
            # The earlier fit against a fresh start: kept on the held-out entries, not the
            # training loss (a fit that interpolates the training entries can be wrong
            # elsewhere, ALGORITHMS.md sec. 9).
            fit, power, score = min(tries, key=lambda t: t.held_out)
        else:
            fit, power, score = min(tries, key=lambda t: t.fit.loss)
        if _extrapolates(fit.cp, y_max):
            score = math.inf  # not a candidate; the path goes on from it all the same
        scores[i + 1] = score
        candidates[i + 1] = fit
        alive = power > 1e-6 * data_norm
        # Past the best ridge smaller ones only overfit more, slowly: once the held-out error
        # of the live fits has risen `patience` ridges in a row, the rest of the path is not
        # fitted. A rise followed by a fall (a bump) restarts the count; a fit that collapsed
        # (to zero, or to the intercept with simplex rows: it scores as the constant) does
        # not count.
        if alive and abs(scores[i + 1] - scores[0]) > 1e-9 * scores[0]:
            rises = rises + 1 if scores[i + 1] > last else 0
            last = float(scores[i + 1])
            best = min(best, last)
        if patience is not None and rises >= patience:
            break
        revived = _revive(fit.cp, trailing, simplex_rows, rng) if alive else None
        warm = init if revived is None else revived
    if refine_init and not isinstance(init, str):
        # A given init (Algorithm 1's previous fit) also starts a fit at the smallest ridge:
        # the path meets it at the largest ridges first, whose shrinkage (and the short path
        # fits after it) loses an earlier fit that was already right; kept on held-out.
        watch = _Watch(val_pb, min(best, float(scores[0])))
        fit, power, score = _fit(
            pb, rank, float(grid[-1]), init, 1, *stop, rng, warn=False, watch=watch
        )
        if score < scores[-1] and not _extrapolates(fit.cp, y_max):
            scores[-1], candidates[-1] = score, fit
    return scores, candidates


def _revive(
    cp: CPTensor, trailing: bool, simplex_rows: bool, rng: np.random.Generator
) -> CPTensor | None:
    """Re-seed the free components that ridge ALS shrank to (numerically) zero.

    A zero component is a fixed point of ALS: left in a warm start, it would keep the rest
    of the ridge path and the final refit at a lower rank than asked for. Returns ``None``
    if every free component vanished (start afresh instead).
    """
    start = 1 if simplex_rows else 0
    w = np.abs(cp.weights[start:])
    if w.size == 0 or float(w.max()) == 0.0:
        return None
    dead = np.flatnonzero(w <= 1e-8 * float(w.max())) + start
    if dead.size == 0:
        return cp
    weights = cp.weights.copy()
    weights[dead] = 0.1 * float(w.max())
    factors = [f.copy() for f in cp.factors]
    for i, f in enumerate(factors):
        if trailing and i == len(factors) - 1:  # as in the random initialisation
            new = rng.standard_normal((f.shape[0], dead.size))
            if simplex_rows:
                new -= new.mean(axis=0, keepdims=True)
        else:
            new = rng.uniform(0.2, 1.0, size=(f.shape[0], dead.size))
        f[:, dead] = new / np.maximum(np.linalg.norm(new, axis=0), 1e-300)
    return CPTensor((weights, factors))


def _constant_cp(
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    trailing: bool,
    simplex_rows: bool,
) -> CPTensor:
    """The best constant fit: mean(y) everywhere (the mean fibre with a trailing mode)."""
    mean = (c @ y) / c.sum()
    if simplex_rows:
        mean = mean + (1.0 - mean.sum()) / mean.shape[0]
    if trailing:
        return constant_cp(1.0, shape, last=mean)
    return constant_cp(float(mean[0]), shape)


#: A path fit whose RMS over *all* entries exceeds this many times the largest observed
#: magnitude extrapolates wildly (huge components cancelling on the observed entries) and
#: is no candidate, whatever its held-out score: the held-out entries come from the same
#: behaviour distribution as the training ones, so they cannot see it.
EXTRAPOLATION_GUARD = 3.0


def _extrapolates(cp: CPTensor, y_max: float) -> bool:
    """Whether the RMS of ``cp`` over every entry exceeds `EXTRAPOLATION_GUARD` * ``y_max``.

    ||T||_F from the factor Grams (`tesseract_mb.cp.norm`): O(n |U| k^2), never dense.
    """
    rms = norm(cp) / math.sqrt(math.prod(f.shape[0] for f in cp.factors))
    return rms > EXTRAPOLATION_GUARD * y_max


def _score(
    cp: CPTensor,
    coords: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    trailing: bool,
) -> float:
    pred = _predict(cp, coords, trailing)
    return float(np.sum(c[:, None] * (y - pred) ** 2))


def _predict(cp: CPTensor, coords: NDArray[np.int64], trailing: bool) -> NDArray[np.float64]:
    if trailing:
        return evaluate_fibers(cp, coords, mode=-1)
    return evaluate(cp, coords)[:, None]
