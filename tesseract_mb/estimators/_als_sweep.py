"""One CP-ALS sweep: the per-cell sums of the normal equations, the stacked mode updates,
the trailing factor, the rebalancing and the objective.

The kernels of `tesseract_mb.estimators.als` (its docstring gives the algorithm), run on a
`._als_problem._Problem`; the restarts of `._als_descent` call `_sweep` and `_objective`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import tensorly as tl
from numpy.typing import NDArray

from ._als_problem import _PAIRWISE_MAX_RANK, _Block, _Problem, _Work

__all__ = ["_State", "_objective", "_rebalance", "_sweep"]


@dataclass
class _State:
    """Factors being fitted: action factors A_i (|U_i|, k), trailing factor C (d, k), q_0 (d,)."""

    a: list[NDArray[np.float64]]
    c: NDArray[np.float64]
    q0: NDArray[np.float64]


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
