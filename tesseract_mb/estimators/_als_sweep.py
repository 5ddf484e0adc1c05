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

from .._paged import Arena
from ._als_problem import _PAIRWISE_MAX_RANK, _add_up, _Block, _Cells, _Problem, _Work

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
    cells: _Cells,
    pos: int,
    sums: tuple[NDArray[np.float64], NDArray[np.float64] | None],
    others: list[NDArray[np.float64]],
    ws: _Work,
    scale: NDArray[np.float64],
    ctc: NDArray[np.float64] | None,
    ridge: float,
) -> NDArray[np.float64]:
    """Mode ``cells.modes[pos]``'s new factor: per action a, (sum z z^T * S + ridge I)^-1 sum z t.

    The true row products are z = h * (scale * o): ``h`` the current rows of the block's
    other modes (``others``, the block's factors; empty for a one-mode block) at each cell,
    ``o`` the other blocks' products whose cell sums `_block_sums` took (``sums``, over
    the block's observed ``cells``), ``scale`` their rebalancing multipliers since they were
    gathered (applied to the k x k sums instead); S = C^T C with a trailing
    mode (``ctc``) and ones without. The sums over an action's cells are a bincount over
    the cells, and the |U| systems are solved as one stacked array.
    """
    k = scale.shape[0]
    size = cells.sizes[pos]
    weight = np.outer(scale, scale)
    if ctc is not None:
        weight *= ctc
    out = np.zeros((size, k))  # an action never observed gets a zero row
    cell, cell_gram = sums
    pairwise = cell_gram is None
    npair = len(ws.pairs) if pairwise else 0
    if len(cells.modes) == 1:
        actions, agg = cells.actions, cell
    else:
        h = np.ones((k, cell.shape[1]))
        for q, f in enumerate(others):
            if q != pos:
                h *= _table(f).take(cells.digits[q], axis=1)
        wsum = np.empty_like(cell)
        for i, (p, q) in enumerate(ws.pairs):
            np.multiply(cell[i], h[p] * h[q], out=wsum[i])
        np.multiply(cell[npair:], h, out=wsum[npair:])
        dig, actions = cells.digits[pos], cells.seen[pos]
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


def _tables(st: _State, cells: list[_Cells]) -> list[NDArray[np.float64]]:
    """Each block's table: the rows of its cells, the Khatri-Rao product of its factors."""
    return [tl.tenalg.khatri_rao([st.a[i] for i in c.modes]) for c in cells]


def _objective(
    st: _State,
    pb: _Problem,
    ridge: float,
    ws: _Work,
    out: list[NDArray[np.float64]] | None = None,
) -> tuple[float, list[NDArray[np.float64]], float]:
    """`_piece_loss` of the state from scratch, summed over the pieces: objective, weighted
    fitted values w T(u_j, .) (d, m) of each piece (written to ``out``'s arrays, one per
    piece, if given) and the power of their free part."""
    layout = pb.pieces[0].blocks()
    tables = [tl.tenalg.khatri_rao([st.a[i] for i in modes]) for modes, _ in layout]
    resid, free, fits = 0.0, 0.0, []
    for piece in pb.passing():
        wsp = ws.sized(piece.m)
        x = wsp.z
        for b, (_, col) in enumerate(piece.blocks()):
            if b == 0:
                _gather(tables[b], col, x)
            else:
                _gather(tables[b], col, wsp.gath)
                x *= wsp.gath
        x *= piece.w
        fitted = st.c @ x if out is None else np.matmul(st.c, x, out=out[len(fits)])
        r, f = _piece_loss(piece, fitted, st.q0)
        resid, free = resid + r, free + f
        fits.append(fitted)
        if out is not None:
            Arena.release(fitted)
    pen = sum(float(np.vdot(f, f)) for f in st.a)
    if pb.trailing:
        pen += float(np.vdot(st.c, st.c))
    return resid + ridge * pen, fits, free


def _piece_loss(
    piece: _Problem, fitted: NDArray[np.float64], q0: NDArray[np.float64]
) -> tuple[float, float]:
    """Squared residual and the power of the free part of one piece, given C z weighted
    (d, m) and the intercept (the free part is C z: without q_0, added to ``fitted`` here)."""
    free = float(np.vdot(fitted, fitted))
    if piece.simplex_rows:
        fitted += q0[:, None] * piece.w[None, :]
    resid = piece.yw - fitted
    return float(np.vdot(resid, resid)), free


def _sweep(
    st: _State,
    pb: _Problem,
    ridge: float,
    ws: _Work,
    out: list[NDArray[np.float64]] | None = None,
) -> tuple[float, list[NDArray[np.float64]], float]:
    """One ALS sweep over every mode, block by block (`_Block`); returns `_objective`'s
    triple after it (the fitted values in ``out``'s arrays, if given).

    Per block, the other blocks' row products of each piece come from a prefix (updated
    blocks) and a suffix (blocks not yet updated) product of gathered block tables, and the
    pieces' cell sums are added (`_block_sums`). After every update the components are
    rebalanced; the multipliers are not applied to the gathered products but tracked per
    mode (``acc``: since the mode's table was last taken) and folded into the k x k normal
    equations, so rebalancing costs O(n k) per update.
    """
    n = pb.n
    k = st.c.shape[1]
    trailing = pb.trailing
    cells = pb.cells(k)
    norms = np.array([_col_norms(f) for f in st.a + ([st.c] if trailing else [])])
    # acc[i]: the rebalancing multipliers not yet applied to factor i, nor to its gathered
    # values (row n, trailing: to C and to t). True factor i = st.a[i] * acc[i].
    acc = np.ones_like(norms)
    tables = _tables(st, cells)
    ctc = st.c.T @ st.c if trailing else None
    # One piece: its t and the other blocks' products are taken once per sweep and kept
    # (the suffixes at the start, the prefix grown block by block), as an uncut problem's
    # sweep does. Several pieces share the buffers, so each block takes them again.
    one = len(pb.pieces) == 1
    if one:
        _start_one_piece(st, pb, tables, ws)
    for b, cl in enumerate(cells):
        sums = _block_sums(st, pb, b, tables, ws, one)
        # The multipliers of o (every mode outside the block) and, with a trailing mode, of
        # C and t (row n of acc) since they were gathered.
        outside = [i for i in range(acc.shape[0]) if i not in cl.modes]
        several = len(cl.modes) > 1
        for pos, j in enumerate(cl.modes):
            others = [st.a[i] * acc[i] for i in cl.modes] if several else []
            dj = acc[outside].prod(axis=0)
            st.a[j] = _update_mode(cl, pos, sums, others, ws, dj, ctc, ridge)
            norms[j] = _col_norms(st.a[j])
            acc[j] = 1.0
            scales = _balance(norms)
            norms *= scales
            acc *= scales
        for i in cl.modes:  # applied to the block's factors before their table is taken
            st.a[i] *= acc[i]
            acc[i] = 1.0
        tables[b] = tl.tenalg.khatri_rao([st.a[i] for i in cl.modes])
        if one:
            _advance_prefix(b, tables[b], pb, ws)
    d_all = acc[:n].prod(axis=0)  # x times d_all is the product of the current factors
    rows = _Rows(pb, tables, ws, one)
    if trailing:
        d_all = _update_trailing(st, pb, rows, d_all, ridge, norms, acc)
    for f, sc in zip(st.a + ([st.c] if trailing else []), acc, strict=True):
        f *= sc
    resid, fits, free = _final_losses(st, pb, rows, st.c * d_all[None, :], out)
    return resid + ridge * float(np.sum(norms * norms)), fits, free


def _final_losses(
    st: _State,
    pb: _Problem,
    rows: _Rows,
    coef: NDArray[np.float64],
    out: list[NDArray[np.float64]] | None,
) -> tuple[float, list[NDArray[np.float64]], float]:
    """After a sweep: the squared residual, the fitted values ``coef`` x of each piece (in
    ``out``'s arrays, if given) and the power of their free part, summed over the pieces."""
    resid, free = 0.0, 0.0
    fits: list[NDArray[np.float64]] = [] if out is None else list(out)
    for j in rows.order():
        x = rows.x(j)
        if out is None:
            fitted = coef @ x
            fits.append(fitted)
        else:
            fitted = np.matmul(coef, x, out=out[j])
        piece = pb.pieces[j]
        r, f = _piece_loss(piece, fitted, st.q0)
        resid, free = resid + r, free + f
        piece.release()
        if out is not None:
            Arena.release(fitted)
    if rows.reversed and out is None:
        fits.reverse()
    return resid, fits, free


class _Rows:
    """The full weighted row products x (k, m) of each piece after a sweep's block updates.

    The pieces share one buffer, ``ws.z``: x of the piece taken last is still there (of a
    one-piece problem, `_advance_prefix` leaves it), the others' are gathered again.
    ``order`` lists the pieces so that the one held comes first on a second pass.
    """

    def __init__(
        self, pb: _Problem, tables: list[NDArray[np.float64]], ws: _Work, one: bool
    ) -> None:
        self.pb, self.tables, self.ws = pb, tables, ws
        self.held: int | None = 0 if one else None  # the piece whose x is in ws.z
        self.reversed = False

    def order(self) -> list[int]:
        """The pieces, the last first if its x is held (then ``reversed`` is set)."""
        idx = list(range(len(self.pb.pieces)))
        self.reversed = self.held == idx[-1]
        return idx[::-1] if self.reversed else idx

    def x(self, j: int) -> NDArray[np.float64]:
        piece = self.pb.pieces[j]
        wsp = self.ws.sized(piece.m)
        if self.held == j:
            return wsp.z
        blocks = piece.sweep_blocks(self.tables[0].shape[1])
        nb = len(blocks)
        # As `_advance_prefix` forms it: the prefix of every block but the last, times w,
        # times the last block's rows.
        _gather(self.tables[0], blocks[0].col, wsp.prefix)
        for bb in range(1, nb - 1):
            _gather(self.tables[bb], blocks[bb].col, wsp.gath)
            wsp.prefix *= wsp.gath
        np.multiply(wsp.prefix, piece.w, out=wsp.z)
        if nb > 1:
            _gather(self.tables[nb - 1], blocks[nb - 1].col, wsp.gath)
            wsp.z *= wsp.gath
        self.held = j
        return wsp.z


def _block_sums(
    st: _State,
    pb: _Problem,
    b: int,
    tables: list[NDArray[np.float64]],
    ws: _Work,
    one: bool,
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """`_cell_sums` of block ``b`` added over the pieces, over the block's observed cells
    (``one``: a one-piece problem's kept products and t, `_start_one_piece`)."""
    k = st.c.shape[1]
    cl = pb.cells(k)[b]
    cell_total: NDArray[np.float64] | None = None
    gram_total: NDArray[np.float64] | None = None
    for j, piece in enumerate(pb.passing()):
        blk = piece.sweep_blocks(k)[b]
        wsp = ws.sized(piece.m)
        o = (
            _kept_outside(b, len(tables), piece.w, wsp)
            if one
            else _outside_rows(piece, b, tables, wsp)
        )
        if pb.trailing:
            if not one:
                _trailing_rhs(st, piece, wsp)
            wsp.t.take(blk.groups.perm, axis=1, out=wsp.ts, mode="clip")
            rhs = wsp.ts
        else:
            assert blk.yw is not None  # built for scalar values
            rhs = blk.yw
        cell, gram = _cell_sums(blk, o, rhs, wsp)
        if cl.where is None:  # one piece
            return cell, gram
        if cell_total is None:
            cell_total = np.zeros((cell.shape[0], cl.actions.shape[0]))
            if gram is not None:
                gram_total = np.zeros((cl.actions.shape[0], k, k))
        cell_total[:, cl.where[j]] += cell
        if gram_total is not None:
            gram_total[cl.where[j]] += gram
    assert cell_total is not None  # a problem has a piece
    return cell_total, gram_total


def _trailing_rhs(st: _State, piece: _Problem, ws: _Work) -> None:
    """ws.t = C^T (w y - w q_0) of a piece, (k, m)."""
    np.matmul(st.c.T, piece.yw, out=ws.t)
    if piece.simplex_rows:
        ws.t -= np.outer(st.q0 @ st.c, piece.w)


def _start_one_piece(
    st: _State, pb: _Problem, tables: list[NDArray[np.float64]], ws: _Work
) -> None:
    """At the start of a one-piece sweep: its t, and ws.suffixes[b] = w * prod_{b' > b}
    (block b' table)[cols] for b < blocks - 1 (blocks not yet updated)."""
    piece = pb.pieces[0]
    if pb.trailing:
        _trailing_rhs(st, piece, ws)
    blocks = piece.sweep_blocks(st.c.shape[1])
    suffixes = ws.suffixes(len(blocks))
    run = piece.w[None, :]
    for b in range(len(blocks) - 1, 0, -1):
        _gather(tables[b], blocks[b].col, ws.gath)
        np.multiply(run, ws.gath, out=suffixes[b - 1])
        run = suffixes[b - 1]


def _kept_outside(b: int, nb: int, w: NDArray[np.float64], ws: _Work) -> NDArray[np.float64]:
    """`_outside_rows` of a one-piece sweep from its kept prefix and suffixes."""
    if nb == 1:
        return np.broadcast_to(w[None, :], ws.z.shape)
    if b == 0:
        return ws.suffixes(nb)[0]
    if b == nb - 1:
        return np.multiply(ws.prefix, w, out=ws.z)
    return np.multiply(ws.prefix, ws.suffixes(nb)[b], out=ws.z)


def _advance_prefix(b: int, table: NDArray[np.float64], pb: _Problem, ws: _Work) -> None:
    """Fold block ``b``'s updated table into a one-piece sweep's prefix; after the last
    block ``ws.z`` holds the full weighted row product x."""
    piece = pb.pieces[0]
    blocks = piece.sweep_blocks(table.shape[1])
    nb, col = len(blocks), blocks[b].col
    if b == 0:
        _gather(table, col, ws.prefix)
        if nb == 1:
            np.multiply(ws.prefix, piece.w, out=ws.z)
    else:
        _gather(table, col, ws.gath)
        if b < nb - 1:
            ws.prefix *= ws.gath
        else:  # o (prefix * w, in ws.z) times the last block: the full row product
            ws.z *= ws.gath


def _outside_rows(
    piece: _Problem, b: int, tables: list[NDArray[np.float64]], ws: _Work
) -> NDArray[np.float64]:
    """The (k, m) product of one piece's rows of every block but ``b``, weighted by w: the
    prefix (blocks already updated this sweep) times the suffix (blocks after ``b``)."""
    blocks = piece.sweep_blocks(tables[0].shape[1])
    nb, w = len(blocks), piece.w
    if nb == 1:
        return np.broadcast_to(w[None, :], ws.z.shape)
    if b < nb - 1:  # the suffix, w times the tables of blocks nb - 1, ..., b + 1
        _gather(tables[nb - 1], blocks[nb - 1].col, ws.gath)
        np.multiply(w[None, :], ws.gath, out=ws.suffix)
        for bb in range(nb - 2, b, -1):
            _gather(tables[bb], blocks[bb].col, ws.gath)
            np.multiply(ws.suffix, ws.gath, out=ws.suffix)
        if b == 0:
            return ws.suffix
    _gather(tables[0], blocks[0].col, ws.prefix)  # the prefix, tables of blocks 0, ..., b - 1
    for bb in range(1, b):
        _gather(tables[bb], blocks[bb].col, ws.gath)
        ws.prefix *= ws.gath
    if b == nb - 1:
        return np.multiply(ws.prefix, w, out=ws.z)
    return np.multiply(ws.prefix, ws.suffix, out=ws.z)


def _update_trailing(
    st: _State,
    pb: _Problem,
    rows: _Rows,
    d_all: NDArray[np.float64],
    ridge: float,
    norms: NDArray[np.float64],
    acc: NDArray[np.float64],
) -> NDArray[np.float64]:
    """The trailing factor C (and q_0 with simplex rows) given the full row products.

    ``rows.x(j) * d_all`` is the weighted product of the action factors (k, m) of piece j.
    Rebalances after the update and returns the new ``d_all``; ``norms`` and ``acc`` are
    updated in place.
    """
    n = pb.n
    k = st.c.shape[1]
    terms = []
    for j in rows.order():
        x, piece = rows.x(j), pb.pieces[j]
        terms.append((x @ x.T, x @ piece.w, piece.yw @ x.T))
        piece.release()
    xx, xw, yx = (_add_up([t[i] for t in terms]) for i in range(3))
    gram = xx * (d_all[:, None] * d_all[None, :])
    xw = xw * d_all  # sum_j c_j z_j
    rhs = yx * d_all[None, :] - np.outer(st.q0, xw)  # (d, k)
    st.c = np.asarray(np.linalg.solve(gram + ridge * np.eye(k), rhs.T).T, dtype=float)
    if pb.simplex_rows:
        st.c -= st.c.mean(axis=0, keepdims=True)
        st.q0 = (pb.yw_w - st.c @ xw) / pb.c_total
        st.q0 += (1.0 - st.q0.sum()) / st.q0.shape[0]
    acc[n] = 1.0
    norms[n] = _col_norms(st.c)
    scales = _balance(norms)
    acc *= scales
    norms *= scales
    return d_all * scales[:n].prod(axis=0)
