"""Sparse-plus-constant tensors over joint actions, and distances to CP tensors.

Estimates built from samples (the tabular baseline, moment tensors) are known at the joint
actions that were observed and take a constant ``fill`` elsewhere. `SparseTensor`
stores exactly that: ``m`` distinct joint actions with their values, optionally with a dense
trailing mode (the next state of P(s)). Norms, inner products with CP tensors and Frobenius
distances cost O(m n k), never the |U|^n entries (DESIGN.md, "Never densify"): for a CP
tensor T, ``<X, T> = sum_j <x_j - fill, T(u_j, .)> + <fill-tensor, T>``, and the second term
is a rank-1 inner product.

scipy.sparse and pydata/sparse hold order-2 or dense-index COO arrays; neither gives inner
products with CP tensors or a non-zero fill, which is the gap this module fills.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import check_index_rows
from .cp import (
    CPTensor,
    as_cp,
    check_dense_size,
    contract,
    cp_shape,
    distance,
    evaluate,
    evaluate_fibers,
    inner_rank1,
)
from .cp import norm as cp_norm

__all__ = [
    "SparseTensor",
    "frobenius_distance",
    "frobenius_norm",
    "row_keys",
    "tensor_slice",
]


def row_keys(rows: ArrayLike, shape: tuple[int, ...]) -> NDArray[Any]:
    """Sortable keys, one per row of non-negative integer ``rows`` (N, len(shape)).

    Linear indices (int64) when ``prod(shape)`` fits, else the rows' big-endian bytes, whose
    byte order is the lexicographic order of the rows, so equal rows get equal keys and
    ``np.unique``/``np.searchsorted`` work either way.
    """
    r = np.ascontiguousarray(rows, dtype=np.int64)
    if math.prod(shape) < 2**62:
        if r.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        return np.ravel_multi_index(tuple(r.T), shape).astype(np.int64)
    be = np.ascontiguousarray(r.astype(">i8"))
    return be.view(np.dtype((np.void, 8 * r.shape[1]))).ravel()


@dataclass(frozen=True, eq=False)
class SparseTensor:
    """A tensor equal to ``values[j]`` at joint action ``coords[j]`` and ``fill`` elsewhere.

    Parameters
    ----------
    shape : tuple of int
        Sizes of the sparse (joint-action) modes.
    coords : int array (m, len(shape))
        Distinct joint actions.
    values : float array (m, d)
        Values at those joint actions; ``d`` is the size of the trailing dense mode.
    fill : float array (d,)
        Value of every other joint action.
    trailing : bool
        If True the tensor has order len(shape) + 1 with a last mode of size d (P(s), whose
        last mode is the next state); if False d must be 1 and the order is len(shape).
    """

    shape: tuple[int, ...]
    coords: NDArray[np.int64]
    values: NDArray[np.float64]
    fill: NDArray[np.float64]
    trailing: bool = False

    @classmethod
    def _trusted(
        cls,
        shape: tuple[int, ...],
        coords: NDArray[np.int64],
        values: NDArray[np.float64],
        fill: NDArray[np.float64],
        trailing: bool,
    ) -> SparseTensor:
        """Build without the O(m log m) checks, for arrays this package has just computed."""
        obj = object.__new__(cls)
        for name, val in (
            ("shape", tuple(shape)),
            ("coords", coords),
            ("values", values if values.ndim == 2 else values[:, None]),
            ("fill", np.asarray(fill, dtype=float).reshape(-1)),
            ("trailing", trailing),
        ):
            if isinstance(val, np.ndarray):
                val = val.view()
                val.setflags(write=False)
            object.__setattr__(obj, name, val)
        return obj

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        shape = tuple(int(s) for s in self.shape)
        if not shape or min(shape) < 1:
            raise ValueError(f"SparseTensor 'shape' must be non-empty positive sizes. Got {shape}.")
        coords = check_index_rows(self.coords, shape, "coords", "SparseTensor").copy()
        values = np.array(self.values, dtype=float, copy=True)
        if values.ndim == 1:
            values = values[:, None]
        if values.ndim != 2:
            raise ValueError(
                f"SparseTensor 'values' must be a 1-d or 2-d array (m,) or (m, d). "
                f"Got shape {values.shape}."
            )
        fill = np.array(self.fill, dtype=float, copy=True).reshape(-1)
        if values.shape[0] != coords.shape[0] or values.shape[1] != fill.shape[0]:
            raise ValueError(
                f"SparseTensor needs values of shape (m, d) = ({coords.shape[0]}, {fill.shape[0]}) "
                f"to match coords and fill. Got {values.shape}."
            )
        if not self.trailing and fill.shape[0] != 1:
            raise ValueError("A SparseTensor without a trailing mode has scalar values (d = 1).")
        if not (np.all(np.isfinite(values)) and np.all(np.isfinite(fill))):
            raise ValueError("SparseTensor values and fill must be finite.")
        keys = row_keys(coords, shape)
        if np.unique(keys).shape[0] != keys.shape[0]:
            raise ValueError("SparseTensor coords must be distinct joint actions.")
        for name, val in (("shape", shape), ("coords", coords), ("values", values), ("fill", fill)):
            if isinstance(val, np.ndarray):
                val.setflags(write=False)
            set_(self, name, val)

    # ------------------------------------------------------------------ sizes
    @property
    def full_shape(self) -> tuple[int, ...]:
        """Shape of the whole tensor (including the trailing mode if any)."""
        return (*self.shape, self.fill.shape[0]) if self.trailing else self.shape

    @property
    def nnz(self) -> int:
        """Number of stored joint actions m."""
        return int(self.coords.shape[0])

    # ------------------------------------------------------------------ algebra
    def norm_sq(self) -> float:
        """``||X||_F^2 = sum_j ||x_j||^2 + (|U|^n - m) ||fill||^2``, O(m d)."""
        f2 = float(self.fill @ self.fill)
        total = float(math.prod(self.shape))
        return float(np.sum(self.values**2)) + (total - self.nnz) * f2

    def norm(self) -> float:
        """Frobenius norm."""
        return math.sqrt(max(self.norm_sq(), 0.0))

    def _check_cp(self, cp: CPTensor) -> CPTensor:
        cp = as_cp(cp)
        if cp_shape(cp) != self.full_shape:
            raise ValueError(
                f"CP tensor of shape {cp_shape(cp)} does not match the sparse tensor's "
                f"shape {self.full_shape}."
            )
        return cp

    def inner_cp(self, cp: CPTensor) -> float:
        """``<X, T>`` for a CP tensor T of the same shape, in O(m n k + n |U| k)."""
        cp = self._check_cp(cp)
        ones = [np.ones(s) for s in self.shape]
        if self.trailing:
            at = evaluate_fibers(cp, self.coords, mode=-1) if self.nnz else np.zeros((0, 1))
            base = inner_rank1(cp, [*ones, self.fill])
        else:
            at = evaluate(cp, self.coords)[:, None] if self.nnz else np.zeros((0, 1))
            base = float(self.fill[0]) * inner_rank1(cp, ones)
        return float(np.sum((self.values - self.fill) * at)) + base

    def distance_cp(self, cp: CPTensor) -> float:
        """``||X - T||_F`` for a CP tensor T, via ``||X||^2 + ||T||^2 - 2 <X, T>``."""
        cp = self._check_cp(cp)
        sq = self.norm_sq() + cp_norm(cp) ** 2 - 2.0 * self.inner_cp(cp)
        return math.sqrt(max(sq, 0.0))

    def slice_distances_cp(self, cp: CPTensor) -> NDArray[np.float64]:
        """``||X[..., j] - T[..., j]||_F`` for every index j of the trailing mode: shape (d,).

        All d slices at once in O(m n k + m k d + n k^2 |U| + d k^2), never densifying.
        """
        if not self.trailing:
            raise ValueError("Only a SparseTensor with a trailing mode has slice distances.")
        cp = self._check_cp(cp)
        *heads, last = cp.factors
        total = float(math.prod(self.shape))
        x_sq = np.sum(self.values**2, axis=0) + (total - self.nnz) * self.fill**2
        at = evaluate_fibers(cp, self.coords, mode=-1)
        coef = cp.weights.copy()
        gram = np.outer(cp.weights, cp.weights)
        for f in heads:
            coef *= f.sum(axis=0)
            gram *= f.T @ f
        xt = np.sum((self.values - self.fill) * at, axis=0) + self.fill * (last @ coef)
        t_sq = np.einsum("jr,rq,jq->j", last, gram, last)
        return np.asarray(np.sqrt(np.maximum(x_sq + t_sq - 2.0 * xt, 0.0)), dtype=float)

    def slice(self, index: int) -> SparseTensor:
        """The order-n slice at ``index`` of the trailing mode (e.g. P-hat(s, s'))."""
        if not self.trailing:
            raise ValueError("Only a SparseTensor with a trailing mode can be sliced.")
        d = self.fill.shape[0]
        if not 0 <= int(index) < d:
            raise ValueError(f"Slice index must lie in [0, {d - 1}]. Got {index}.")
        return SparseTensor(
            self.shape,
            self.coords,
            self.values[:, int(index)],
            self.fill[int(index) : int(index) + 1],
            trailing=False,
        )

    def evaluate(self, indices: ArrayLike) -> NDArray[np.float64]:
        """Values at joint actions ``indices`` (N, n): shape (N,) or (N, d) with a trailing mode."""
        idx = check_index_rows(indices, self.shape, "indices", "SparseTensor.evaluate")
        keys = row_keys(self.coords, self.shape)
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
        q = row_keys(idx, self.shape)
        pos = np.searchsorted(sorted_keys, q)
        pos_c = np.minimum(pos, max(self.nnz - 1, 0))
        hit = (pos < self.nnz) & (sorted_keys[pos_c] == q) if self.nnz else np.zeros(len(q), bool)
        out = np.broadcast_to(self.fill, (idx.shape[0], self.fill.shape[0])).copy()
        out[hit] = self.values[order[pos_c[hit]]]
        return out if self.trailing else out[:, 0]

    def to_cp(self) -> CPTensor:
        """The same tensor in CP form, exactly: the fill plus one component per stored entry.

        ``X = fill-tensor + sum_j e_{u_j} (x) (x_j - fill)``: component 0 is the constant
        (all-ones action factors, the fill as the trailing factor or weight), component
        j + 1 has one-hot action factors at ``coords[j]``. Rank 1 + m, O(m sum_i |U_i|)
        memory; `tesseract_mb.cp.max_entry` handles the one-hot components in O(1) each.
        """
        m = self.nnz
        factors = []
        for i, size in enumerate(self.shape):
            f = np.zeros((size, m + 1))
            f[:, 0] = 1.0
            f[self.coords[:, i], np.arange(1, m + 1)] = 1.0
            factors.append(f)
        diff = self.values - self.fill[None, :]
        if self.trailing:
            factors.append(np.concatenate([self.fill[:, None], diff.T], axis=1))
            return CPTensor((np.ones(m + 1), factors))
        return CPTensor((np.concatenate([self.fill, diff[:, 0]]), factors))

    def to_dense(self, *, max_entries: int | None = None) -> NDArray[np.float64]:
        """Dense array, refused above ``max_entries`` entries (a reference for tests)."""
        check_dense_size(self.full_shape, max_entries, what="sparse tensor")
        out = np.broadcast_to(self.fill, (*self.shape, self.fill.shape[0])).copy()
        if self.nnz:
            out[tuple(self.coords.T)] = self.values
        return out if self.trailing else out[..., 0]


#: Either kind of tensor the estimators return.
Tensor: TypeAlias = CPTensor | SparseTensor


def tensor_slice(t: Tensor, index: int) -> Tensor:
    """Slice of the last mode at ``index`` (P(s, s') from P(s)), for CP or sparse tensors.

    Any other estimate type that has a ``slice(index)`` method (the dense-unfolding reference
    estimates of `tesseract_mb.estimators.convex`) is sliced by it.
    """
    if isinstance(t, SparseTensor) or (not isinstance(t, CPTensor) and hasattr(t, "slice")):
        return t.slice(index)
    cp = as_cp(t)
    d = cp.factors[-1].shape[0]
    if not 0 <= int(index) < d:
        raise ValueError(f"Slice index must lie in [0, {d - 1}]. Got {index}.")
    e = np.zeros(d)
    e[int(index)] = 1.0
    out = contract(cp, -1, e)
    if not isinstance(out, CPTensor):
        raise ValueError("Cannot slice an order-1 tensor into an order-0 tensor.")
    return out


def frobenius_norm(t: Tensor) -> float:
    """Frobenius norm of a CP or sparse tensor, without densifying."""
    return t.norm() if isinstance(t, SparseTensor) else cp_norm(t)


def frobenius_distance(a: Tensor, b: Tensor) -> float:
    """``||A - B||_F`` where each of A, B is a CP tensor or a `SparseTensor`.

    At least one of them must be a CP tensor (the truth, in every use in this package).
    """
    if isinstance(a, SparseTensor) and isinstance(b, SparseTensor):
        raise TypeError("frobenius_distance needs at least one CP tensor; got two SparseTensors.")
    # Other estimate types (dense-unfolding references) measure themselves against a CP tensor.
    if not isinstance(a, (CPTensor, SparseTensor, tuple)) and hasattr(a, "distance_cp"):
        return float(a.distance_cp(b))
    if isinstance(a, SparseTensor):
        return a.distance_cp(b)
    if isinstance(b, SparseTensor):
        return b.distance_cp(a)
    return distance(a, b)
