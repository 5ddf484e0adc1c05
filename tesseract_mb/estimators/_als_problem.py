"""The observations of a CP-ALS problem, validated and laid out once for every sweep.

The per-block counting sort of the rows (`_Groups`, `_Block`), the reused (k, m) buffers
(`_Work`), `_Problem` holding them (cut into pieces, and paged to files inside `paged_fits`,
whose inputs `paged_inputs` writes there a piece at a time); the inputs' checks are
`._als_checks`' (`_check_problem`); the Gram matrices of the zero-filled unfoldings
behind the SVD start are `._als_grams`' (`unfolding_gram`, re-exported here). Used by
`tesseract_mb.estimators.als` (which re-exports the public names) and its private modules.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._memory import trimming
from .._paged import Arena
from ._als_grams import _unfolding_grams, sorted_unfolding_grams, unfolding_gram

__all__ = [
    "PIECE_ROWS",
    "_PAIRWISE_MAX_RANK",
    "_Block",
    "_Cells",
    "_Problem",
    "_Work",
    "_add_up",
    "mean_power",
    "paged_fits",
    "paged_inputs",
    "unfolding_gram",
]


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


#: Most observations a sweep handles at once: a problem of more is cut into pieces of
#: consecutive rows, each with its own per-block sort, whose normal equations are summed
#: (`_Problem.pieces`). The (k, m) work buffers are one piece long and shared by the pieces,
#: so they cost O(k PIECE_ROWS), not O(k m); a problem of at most PIECE_ROWS rows is its own
#: one piece, and its sweeps are those of an uncut problem to the last bit (a subset of a
#: cut problem, such as its training split, keeps its parent's pieces, however small).
#: 2^17 rows: the buffers of a rank-2 sweep are about 20 MB.
PIECE_ROWS = 2**17

#: Where problems of more than one piece keep their per-observation arrays (`paged_fits`).
_ARENA: Arena | None = None

#: A paged problem of at most this many pieces keeps them all in memory while it is swept
#: (their pages are handed back only between the phases of a fit, see `_Problem.release`),
#: and sweeps as fast as unpaged; a larger one keeps its first piece only and pages the
#: rest, so what it holds does not grow with its size (two pieces: the resident one and
#: the one being swept).
RESIDENT_PIECES = 2


@contextlib.contextmanager
def paged_fits(directory: str | os.PathLike[str] | None = None) -> Iterator[bool]:
    """Within the block, CP-ALS problems of more than `PIECE_ROWS` observations (more than
    one piece) keep their per-observation arrays in files under ``directory``
    (`tesseract_mb._paged.Arena`); a problem of more than `RESIDENT_PIECES` pieces hands the
    pages of every piece but its first back once a pass is done with it, the others'
    between the phases of a fit.

    A fit then holds about two pieces' arrays, however many observations it has, and
    reads the others from the page cache (or the disk) on every pass; its results are those
    of the same fit in memory, to the last bit. Problems of one piece are not paged.
    Yields whether paging is on (False where the platform cannot drop mapped pages:
    nothing changes). The heap's free memory is handed back to the system every second
    within the block too (`tesseract_mb._memory.trimming`, glibc): without it the freed
    temporaries of the fits' threads stay resident (about 200 MiB at 2 x 10^7 rows).
    Set for every thread: `fit` wraps its fits in it, with its temporary directory.
    """
    global _ARENA
    before = _ARENA
    _ARENA = Arena(directory) if Arena.available() else None
    try:
        with trimming():  # the fits' threads' freed temporaries handed back as they go
            yield _ARENA is not None
    finally:
        _ARENA = before


class _Work:
    """The (k, m) buffers of one problem and rank, reused by every sweep, restart and ridge.

    Allocating them per sweep costs more than the arithmetic at m ~ 10^5: every fresh large
    array is page-faulted in again. ``m`` is the largest piece of the problem; `sized` gives
    the C-contiguous buffers of a piece of ``mp`` rows, carved from the same memory.
    """

    def __init__(self, n: int, k: int, m: int, trailing: bool) -> None:
        # The pairs p <= q in row-major order; entry (p, q) of a k x k Gram block is pairwise
        # product number full[p k + q].
        self.iu, self.ju = np.triu_indices(k)
        self.pairs = list(zip(self.iu.tolist(), self.ju.tolist(), strict=True))
        number = np.empty((k, k), dtype=np.intp)
        number[self.iu, self.ju] = number[self.ju, self.iu] = np.arange(self.iu.size)
        self.full = number.ravel()
        self.k, self.m, self.trailing = k, m, trailing
        rows = len(self.pairs) + k if k <= _PAIRWISE_MAX_RANK else k
        self._rows = {"suffix": k, "prefix": k, "z": k, "zs": k, "gath": k, "prods": rows}
        if trailing:
            self._rows.update(t=k, ts=k)
        self._flat = np.empty(sum(self._rows.values()) * m)
        self._sized: dict[int, _Work] = {}
        self._suffixes: NDArray[np.float64] | None = None
        self._carve(m)

    def suffixes(self, blocks: int) -> NDArray[np.float64]:
        """The (blocks - 1, k, m) suffix products a one-piece sweep keeps (made on first use:
        a cut problem's sweeps take them again per block instead)."""
        need = max(blocks - 1, 1)
        if self._suffixes is None or self._suffixes.shape[0] < need:
            self._suffixes = np.empty((need, self.k, self.m))
        return self._suffixes

    def _carve(self, mp: int) -> None:
        off = 0
        for name, rows in self._rows.items():
            setattr(self, name, self._flat[off : off + rows * mp].reshape(rows, mp))
            off += rows * mp
        if not self.trailing:
            self.t = self.ts = self.gath[:0]

    def sized(self, mp: int) -> _Work:
        """The buffers of a piece of ``mp`` <= m rows (views of this work's memory)."""
        if mp == self.m:
            return self
        if mp not in self._sized:
            view = object.__new__(_Work)
            view.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_sized",)})
            view._sized, view.m, view._suffixes = {}, mp, None
            view._carve(mp)
            self._sized[mp] = view
        return self._sized[mp]


@dataclass(frozen=True, eq=False)
class _Cells:
    """A block's observed cells over every piece of a problem: what its mode updates read."""

    modes: tuple[int, ...]
    sizes: tuple[int, ...]
    actions: NDArray[np.intp]  # the observed cells, ascending
    digits: tuple[NDArray[np.intp], ...]  # per mode of the block: each observed cell's action
    seen: tuple[NDArray[np.intp], ...]  # per mode of the block: its actions in some cell
    #: Per piece, where its observed cells sit in ``actions`` (None for a one-piece problem).
    where: tuple[NDArray[np.intp], ...] | None


@dataclass
class _Problem:
    """Validated observations, with everything the sweeps reuse built once.

    Every (m,) quantity is held weighted by w = sqrt(c): the objective is then the plain
    squared distance ||w y - w T(u)||^2, and the count weights never need a pass of their own.
    A problem of more than `PIECE_ROWS` rows is cut into ``pieces`` (problems of consecutive
    rows, views of this one's arrays) whose normal equations the sweeps sum; a smaller one
    is its own one piece.
    """

    idx: NDArray[np.int64]
    y: NDArray[np.float64]
    c: NDArray[np.float64]
    shape: tuple[int, ...]
    trailing: bool
    simplex_rows: bool
    #: How to group a subset from its parent's groups (parent, new_row), instead of sorting.
    _parent: tuple[_Problem, NDArray[np.intp]] | None = None
    #: A subset of a cut problem: its pieces' (start, stop, parent link), one per parent piece.
    _cuts: list[tuple[int, int, tuple[_Problem, NDArray[np.intp]]]] | None = None
    cols: list[NDArray[np.intp]] = field(init=False)
    _pieces: list[_Problem] | None = field(init=False, default=None)  # None: one piece
    #: Where a paged problem (`paged_fits`) and its pieces keep their per-observation arrays.
    _arena: Arena | None = field(init=False, default=None)
    _slots: list[list[NDArray[np.float64]]] = field(init=False, default_factory=list)
    #: A paged problem's resident piece: its pages stay while sweeps pass over it (only the
    #: whole problem's `release`, between the phases of a fit, hands them back).
    _kept: bool = field(init=False, default=False)
    _svd_dirs: dict[int, NDArray[np.float64]] = field(init=False, default_factory=dict)
    _sweep_blocks: dict[bool, list[_Block]] = field(init=False, default_factory=dict)
    _cells: dict[bool, list[_Cells]] = field(init=False, default_factory=dict)
    _work: dict[int, _Work] = field(init=False, default_factory=dict)
    _blocks: list[tuple[tuple[int, ...], NDArray[np.intp]]] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        m, cuts = self.m, self._cuts
        if cuts is None and m > PIECE_ROWS:
            cuts = [(lo, min(lo + PIECE_ROWS, m), None) for lo in range(0, m, PIECE_ROWS)]
        if cuts is not None and len(cuts) <= 1:  # one piece (or no rows): itself
            self._parent, cuts = (cuts[0][2] if cuts else None), None
        if cuts is not None and _ARENA is not None:  # paged: the arrays go to files
            arena = self._arena = _ARENA
            self.idx, self.y, self.c = (
                a if arena.holds(a) else arena.copy(a) for a in (self.idx, self.y, self.c)
            )
        # Views of idx's columns, not copies: only the set-up reads them (block indices,
        # counting sorts, unfolding Grams); what the sweeps gather through is each block's
        # own contiguous index (`blocks`, `sweep_blocks`), a copy of the column only for a
        # block of one mode. Blocks of several modes (n = 6, |U| = 10: two blocks of three)
        # save 8 bytes per entry and mode.
        self.cols = [self.idx[:, i].astype(np.intp, copy=False) for i in range(self.n)]
        if cuts is None:
            return
        self._pieces = [
            _Problem(
                self.idx[lo:hi],
                self.y[lo:hi],
                self.c[lo:hi],
                self.shape,
                self.trailing,
                self.simplex_rows,
                link,
            )
            for lo, hi, link in cuts
        ]
        resident = RESIDENT_PIECES if len(self._pieces) <= RESIDENT_PIECES else 1
        for j, piece in enumerate(self._pieces):
            piece._arena, piece._kept = self._arena, j < resident

    def keep(self, a: NDArray[Any]) -> NDArray[Any]:
        """``a``, or for a paged problem a copy of it on the arena (its pages handed back)."""
        return a if self._arena is None else self._arena.copy(a)

    def fit_slots(self, count: int) -> list[list[NDArray[np.float64]]] | None:
        """For a paged problem, ``count`` sets of (d, m) arrays, one per piece, on the arena,
        for the fitted values of its sweeps (made once, reused by every fit); else None."""
        if self._arena is None:
            return None
        d = self.y.shape[1]
        while len(self._slots) < count:
            self._slots.append(
                [_empty(None if p._kept else p._arena, (d, p.m)) for p in self.pieces]
            )
        return self._slots[:count]

    def release(self, kept: bool = False) -> None:
        """Hand back the pages of a paged problem's arrays and its pieces' (`paged_fits`);
        the data stay in their files. Nothing for a problem held in memory; of a resident
        piece only the observations (which its sweeps do not read), unless ``kept`` (a
        whole problem's release includes everything)."""
        if self._arena is None:
            return
        arrays: list[NDArray[Any] | None] = [self.idx, self.y, self.c]
        if self._kept and not kept:
            self._arena.release(*arrays)
            return
        arrays += [self.__dict__.get(k) for k in ("w", "yw")]
        arrays += [col for _, col in self._blocks or ()]
        for blocks in self._sweep_blocks.values():
            arrays += [a for b in blocks for a in (b.col, b.groups.perm, b.yw)]
        if self._parent is not None:
            arrays.append(self._parent[1])
        self._arena.release(*arrays)
        for piece in self._pieces or ():
            piece.release(kept=True)

    @property
    def pieces(self) -> list[_Problem]:
        """The problem's pieces: itself, or problems of consecutive rows (views)."""
        # Built per call for one piece: a stored [self] would be a reference cycle, keeping
        # a training split and its buffers alive until the garbage collector runs.
        return [self] if self._pieces is None else self._pieces

    @functools.cached_property
    def w(self) -> NDArray[np.float64]:
        """sqrt(c), (m,): a piece's (a cut problem's sweeps take them piece by piece)."""
        assert self._pieces is None, "a cut problem's weights are its pieces'"
        return self.keep(np.sqrt(self.c))

    @functools.cached_property
    def yw(self) -> NDArray[np.float64]:
        """w y as a C-contiguous (d, m) array: a piece's, as `w`."""
        assert self._pieces is None, "a cut problem's values are its pieces'"
        return self.keep(np.ascontiguousarray(self.y.T * self.w[None, :]))

    @functools.cached_property
    def c_total(self) -> float:
        """sum_j c_j (read once, not at every sweep)."""
        total = float(np.sum(self.c))
        Arena.release(self.c)
        return total

    @functools.cached_property
    def yw_w(self) -> NDArray[np.float64]:
        """sum_j c_j y_j (d,), summed over the pieces (as w y w)."""
        return _add_up([p.yw @ p.w for p in self.passing()])

    @functools.cached_property
    def data_power(self) -> float:
        """||w y||^2, summed over the pieces."""
        return sum(float(np.vdot(p.yw, p.yw)) for p in self.passing())

    def passing(self) -> Iterator[_Problem]:
        """The pieces in order, each one's pages handed back once the next is asked for
        (or the loop ends), for a pass that is done with a piece when it moves on."""
        for piece in self.pieces:
            yield piece
            piece.release()

    def sweep_blocks(self, rank: int) -> list[_Block]:
        """The `_Block` s of a sweep at ``rank``: `blocks` up to rank `_PAIRWISE_MAX_RANK`,
        one mode each above it. Built when first needed (never for held-out entries, which
        are only scored): inherited from the parent problem's order, or sorted. A piece's
        own (a cut problem's sweeps take them piece by piece, `cells` their union)."""
        assert len(self.pieces) == 1, "a cut problem's blocks are its pieces'"
        joint = rank <= _PAIRWISE_MAX_RANK
        if joint not in self._sweep_blocks:
            layout = (
                self.blocks()
                if joint
                else [((j,), self.keep(np.ascontiguousarray(c))) for j, c in enumerate(self.cols)]
            )
            sizes = [tuple(self.shape[i] for i in modes) for modes, _ in layout]
            if self._parent is not None:
                parent, new_row = self._parent
                groups = [
                    b.groups.subset(new_row, col)
                    for b, (_, col) in zip(parent.sweep_blocks(rank), layout, strict=True)
                ]
                parent.release(kept=True)  # a subset's parent is not swept meanwhile
            else:
                groups = [
                    _Groups.build(col, math.prod(sz))
                    for (_, col), sz in zip(layout, sizes, strict=True)
                ]
            if self._arena is not None:
                groups = [dataclasses.replace(g, perm=self.keep(g.perm)) for g in groups]
            yw = None if self.trailing else self.yw
            blocks = [
                _Block.of(modes, sz, col, g, yw)
                for (modes, col), sz, g in zip(layout, sizes, groups, strict=True)
            ]
            if self._arena is not None and yw is not None:
                blocks = [dataclasses.replace(b, yw=self.keep(b.yw)) for b in blocks]
            self._sweep_blocks[joint] = blocks
        return self._sweep_blocks[joint]

    def cells(self, rank: int) -> list[_Cells]:
        """Per block of a sweep at ``rank``, the cells observed in any piece (`_Cells`)."""
        joint = rank <= _PAIRWISE_MAX_RANK
        if joint not in self._cells:
            per_piece = [p.sweep_blocks(rank) for p in self.passing()]
            out = []
            for b, blk in enumerate(per_piece[0]):
                if len(per_piece) == 1:
                    out.append(
                        _Cells(blk.modes, blk.sizes, blk.groups.actions, blk.digits, blk.seen, None)
                    )
                    continue
                acts = np.unique(np.concatenate([bl[b].groups.actions for bl in per_piece]))
                raw = np.unravel_index(acts, blk.sizes) if len(blk.modes) > 1 else (acts,)
                digits = tuple(np.asarray(d, dtype=np.intp) for d in raw)
                where = tuple(np.searchsorted(acts, bl[b].groups.actions) for bl in per_piece)
                seen = tuple(np.unique(d) for d in digits)
                out.append(_Cells(blk.modes, blk.sizes, acts, digits, seen, where))
            self._cells[joint] = out
        return self._cells[joint]

    @property
    def n(self) -> int:
        return len(self.shape)

    @property
    def m(self) -> int:
        return int(self.idx.shape[0])

    def subset(self, rows: NDArray[np.intp]) -> _Problem:
        """The problem on ``rows``, its groupings inherited, not re-sorted.

        In the given order for a one-piece problem; for a cut one, the rows of each piece
        (in the given order) follow those of the pieces before, and make one piece.
        """
        link: tuple[_Problem, NDArray[np.intp]] | None = None
        cuts: list[tuple[int, int, tuple[_Problem, NDArray[np.intp]]]] | None = None
        if len(self.pieces) == 1:
            new_row = np.full(self.m, -1, dtype=np.intp)
            new_row[rows] = np.arange(rows.shape[0])
            link = (self, new_row)
        else:
            starts = np.cumsum([0] + [p.m for p in self.pieces])
            if _increasing(rows):  # already piece by piece (a sorted split): no O(m) sort
                counts = np.diff(np.searchsorted(rows, starts))
            else:
                which = np.searchsorted(starts[1:], rows, side="right")  # each row's piece
                rows = rows[np.argsort(which, kind="stable")]
                counts = np.bincount(which, minlength=len(self.pieces))
                del which
            cuts, lo = [], 0
            for j, (piece, cnt) in enumerate(zip(self.pieces, counts.tolist(), strict=True)):
                if cnt:
                    new_row = np.full(piece.m, -1, dtype=np.intp)
                    new_row[rows[lo : lo + cnt] - starts[j]] = np.arange(cnt)
                    cuts.append((lo, lo + cnt, (piece, self.keep(new_row))))
                    lo += cnt
        return _Problem(
            self._take(self.idx, rows),
            self._take(self.y, rows),
            self._take(self.c, rows),
            self.shape,
            self.trailing,
            self.simplex_rows,
            link,
            cuts,
        )

    def _take(self, a: NDArray[Any], rows: NDArray[np.intp]) -> NDArray[Any]:
        """``a[rows]``; for a paged problem gathered onto the arena a piece at a time (the
        rows of a cut problem's subset come piece by piece, see `subset`)."""
        if self._arena is None:
            return a[rows]
        out = self._arena.empty((rows.shape[0], *a.shape[1:]), a.dtype)
        for lo in range(0, rows.shape[0], PIECE_ROWS):
            part = rows[lo : lo + PIECE_ROWS]
            np.take(a, part, axis=0, out=out[lo : lo + PIECE_ROWS])
            self._arena.release(out[lo : lo + PIECE_ROWS], a[part.min() : part.max() + 1])
        return out

    def work(self, rank: int) -> _Work:
        """The shared work buffers at ``rank``, one (largest) piece long (`_Work.sized`)."""
        if rank not in self._work:
            rows = max(p.m for p in self.pieces)
            self._work[rank] = _Work(self.n, rank, rows, self.trailing)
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
                self._blocks.append((tuple(modes), self.keep(np.ascontiguousarray(joint))))
                i += len(modes)
        return self._blocks

    def intercept(self) -> NDArray[np.float64]:
        """q_0 of the constant fit: the count-weighted mean row (renormalised)."""
        # piece by piece: a paged problem's pages are handed back as it goes
        q0 = _add_up([p.c @ p.y for p in self.passing()]) / self.c_total
        return q0 + (1.0 - q0.sum()) / q0.shape[0]

    @functools.cached_property
    def start(self) -> tuple[NDArray[np.float64], float]:
        """The starting q_0 (the intercept, or zeros) and the rms of the rest of the data."""
        d = self.y.shape[1]
        q0 = self.intercept() if self.simplex_rows else np.zeros(d)
        mean = mean_power(self.y, self.c, q0) / max(d, 1)
        self.release()
        return q0, float(np.sqrt(mean)) or 1.0

    @functools.cached_property
    def free_power(self) -> float:
        """sum_j c_j ||y_j - q_0||^2 (q_0 the starting intercept, zero without simplex rows)."""
        q0 = self.start[0]
        power = 0.0
        for p in self.passing():  # one piece: the whole problem's sum, as always
            power += float(np.sum(p.c @ (p.y - q0[None, :]) ** 2))
        return power

    def svd_directions(self, mode: int) -> NDArray[np.float64]:
        """Eigenvectors (descending) of the Gram matrix of the zero-filled unfolding, cached."""
        if not self._svd_dirs:
            shift = self.intercept() if self.simplex_rows else None
            full = self._sorted_index() if len(self.pieces) > 1 else None
            if full is None:
                grams = _unfolding_grams(self.cols, self.y, self.shape, shift)
            else:  # in runs of keys (no O(m) temporaries)
                grams = sorted_unfolding_grams(full, self.y, self.shape, shift, Arena.release)
            del full
            for j, g in enumerate(grams):
                self._svd_dirs[j] = np.linalg.eigh(g)[1][:, ::-1]
            self.release()
        return self._svd_dirs[mode]

    def _sorted_index(self) -> NDArray[np.int64] | None:
        """The rows' row-major joint-action index if it strictly increases (the rows of a
        grouping, and of its subsets, are sorted so), else None (or if it would overflow, or
        for one mode). Built a piece at a time; on the arena for a paged problem."""
        shape, m = self.shape, self.m
        if self.n == 1 or math.prod(shape) >= 2**62:
            return None
        full = _empty(self._arena, (m,), np.int64)
        last = -1
        for lo in range(0, m, PIECE_ROWS):
            hi = min(lo + PIECE_ROWS, m)
            part = np.ravel_multi_index([col[lo:hi] for col in self.cols], shape)
            if part[0] <= last or not _increasing(part):
                return None
            last = int(part[-1])
            full[lo:hi] = part
            Arena.release(full[lo:hi], self.idx[lo:hi])
        return full


def _increasing(rows: NDArray[np.intp]) -> bool:
    """Whether ``rows`` strictly increase (checked `PIECE_ROWS` at a time)."""
    for lo in range(0, rows.shape[0], PIECE_ROWS):
        part = rows[lo : lo + PIECE_ROWS + 1]
        if bool(np.any(part[1:] <= part[:-1])):
            return False
    return True


def _empty(arena: Arena | None, shape: tuple[int, ...], dtype: type = np.float64) -> NDArray[Any]:
    return np.empty(shape, dtype) if arena is None else arena.empty(shape, dtype)


def _add_up(parts: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """The pieces' sums added in order (one piece: its own array, to the last bit)."""
    total = parts[0]
    for part in parts[1:]:
        total = total + part
    return total


def paged_inputs(
    m: int, n: int, read: Callable[[int, int], tuple[NDArray[Any], NDArray[Any], NDArray[Any]]]
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]] | None:
    """Inside `paged_fits`, the inputs of a problem of more than one piece written to the
    arena's files a piece at a time: coords (m, n) int64, values (m,) or (m, d) and counts
    (m,), from ``read(lo, hi)``'s rows [lo, hi) of the three; each piece's pages are handed
    back once written. A fit given them (`fit_cp_als_cv`) keeps them as they are: the whole
    inputs are never in memory. None outside `paged_fits` or for one piece (nothing to
    page: read the inputs whole)."""
    if _ARENA is None or m <= PIECE_ROWS:
        return None
    out: list[NDArray[Any]] = []
    for lo in range(0, m, PIECE_ROWS):
        hi = min(lo + PIECE_ROWS, m)
        parts = read(lo, hi)
        if not out:  # the values' shape is the first piece's
            trail = np.shape(parts[1])[1:]
            out = [_ARENA.empty((m, n), np.int64), _ARENA.empty((m, *trail)), _ARENA.empty(m)]
        for whole, part in zip(out, parts, strict=True):
            # same_kind: integer coords stay integers (floats are refused, not truncated).
            np.copyto(whole[lo:hi], part, casting="same_kind")
            Arena.release(whole[lo:hi])
    return out[0], out[1], out[2]


def mean_power(
    y: NDArray[np.float64], c: NDArray[np.float64], shift: NDArray[np.float64] | None = None
) -> float:
    """sum_j c_j ||y_j - shift||^2 / sum_j c_j (0 if the weights are all zero), a piece of
    `PIECE_ROWS` rows at a time: no (m, d) temporaries, and the pages of arrays on an arena
    handed back as it goes. Of one piece, ``np.average``'s value (this sum divided by the
    weights' sum) to the last bit."""
    total = 0.0
    for lo in range(0, y.shape[0], PIECE_ROWS):
        part = y[lo : lo + PIECE_ROWS]
        part = part if shift is None else part - shift[None, :]
        total += float(np.multiply(np.sum(part * part, axis=1), c[lo : lo + PIECE_ROWS]).sum())
        Arena.release(y[lo : lo + PIECE_ROWS], c[lo : lo + PIECE_ROWS])  # if paged
    weight = float(c.sum())
    return total / weight if weight > 0 else 0.0
