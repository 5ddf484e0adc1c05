"""CP algebra on tensorly's `CPTensor`, without densifying.

A CP tensor of order n and rank k is ``T = sum_r w_r a_{r,1} (x) ... (x) a_{r,n}`` (the paper's
Eq. 2); ``factors[i]`` has shape ``(I_i, k)``. Everything here costs a polynomial in the mode
sizes, the rank and the number of queried entries, never the number of entries ``prod_i I_i``
(DESIGN.md, "Never densify"). The only dense operations, `to_dense` and
`max_entry`, sit behind `check_dense_size`, a single guard that raises
`DenseSizeError` naming the size.

tensorly provides the container, ``cp_to_tensor`` (used by `to_dense`), ``cp_norm``
and ``cp_mode_dot``; this module fills its gaps: the inner product of two different CP tensors,
distances, inner products with rank-1 tensors, evaluation at a list of entries and fibres, and
validation with messages that name the parameter.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import tensorly as tl
from numpy.typing import ArrayLike, NDArray
from tensorly.cp_tensor import CPTensor

from ._validation import (
    Flag,
    as_array,
    as_real,
    check_finite_array,
    check_float,
    check_int,
    check_param,
    shown,
)
from .exceptions import DenseSizeError, InvalidParameterError

if TYPE_CHECKING:
    from ._dense_cp import DenseCP

__all__ = [
    "DEFAULT_MAX_DENSE",
    "CPTensor",
    "DenseSizeError",
    "as_cp",
    "check_dense_size",
    "concatenate",
    "constant_cp",
    "contract",
    "cp_rank",
    "cp_shape",
    "distance",
    "evaluate",
    "evaluate_fibers",
    "from_dense",
    "inner",
    "inner_rank1",
    "make_cp",
    "max_entry",
    "norm",
    "random_cp",
    "relative_error",
    "scale",
    "to_dense",
]

#: Largest number of entries that a dense reference may allocate unless told otherwise.
DEFAULT_MAX_DENSE = 10**7


def check_dense_size(
    shape: Sequence[int], max_entries: int | None = None, *, what: str = "tensor"
) -> int:
    """Return ``prod(shape)`` or raise `DenseSizeError` if it exceeds ``max_entries``.

    Every dense code path in the package goes through this one function, so a test can prove
    that a pipeline never densifies by patching it.
    """
    if max_entries is not None:
        max_entries = check_int(max_entries, "max_entries", low=1)
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Iterable):
        raise TypeError(f"The 'shape' of the {what} must be a sequence of ints.")
    limit = DEFAULT_MAX_DENSE if max_entries is None else max_entries
    size = math.prod(check_int(s, "shape", low=0) for s in shape)
    if size > limit:
        raise DenseSizeError(
            f"Refusing to densify a {what} of shape {tuple(int(s) for s in shape)} "
            f"({size:.3g} entries > max_entries={limit:.3g}); dense code is a reference "
            "for small problems only."
        )
    return size


def make_cp(
    weights: ArrayLike | None, factors: Sequence[ArrayLike], *, name: str = "cp"
) -> CPTensor:
    """Build a validated float ``CPTensor`` from weights (``None`` means ones) and factors."""
    if isinstance(factors, (str, bytes, np.ndarray)) or not isinstance(factors, Iterable):
        raise TypeError(
            f"The 'factors' parameter of make_cp must be a sequence of 2-d arrays. "
            f"Got {type(factors).__name__} instead."
        )
    return as_cp((weights, list(factors)), name=name)


def _real(value: Any, what: str, allowed: str) -> NDArray[np.float64]:
    """``value`` as a float array; complex, string, object and ragged values refused."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.dtype.kind not in "biuf":
        raise InvalidParameterError(f"{what} must be {allowed}. Got {shown(value)} instead.")
    return arr.astype(float, copy=False)


def as_cp(cp: Any, *, name: str = "cp") -> CPTensor:
    """Validate ``cp`` (a ``CPTensor`` or a ``(weights, factors)`` pair) and return a CPTensor.

    Factors are converted to 2-d float arrays; every factor must have the same number of
    columns (the rank), weights must have shape ``(rank,)`` and all values must be finite.

    Raises
    ------
    TypeError
        If ``cp`` is not a pair of weights and a sequence of factors.
    ValueError
        On mismatched shapes or non-finite values.
    """
    try:
        weights, factors = cp
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"The {name!r} parameter must be a CPTensor or a (weights, factors) pair. "
            f"Got {type(cp).__name__} instead."
        ) from exc
    if isinstance(factors, np.ndarray) or not isinstance(factors, Sequence) or len(factors) == 0:
        raise TypeError(
            f"The factors of {name!r} must be a non-empty list of 2-d arrays. "
            f"Got {type(factors).__name__} instead."
        )
    mats = []
    for i, f in enumerate(factors):
        arr = _real(f, f"factors[{i}] of {name!r}", "a 2-d array of real numbers")
        if arr.ndim != 2:
            raise ValueError(
                f"factors[{i}] of {name!r} must be a 2-d array of shape (mode size, rank). "
                f"Got shape {arr.shape} instead."
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"factors[{i}] of {name!r} contains NaN or infinity.")
        mats.append(arr)
    rank = mats[0].shape[1]
    for i, arr in enumerate(mats):
        if arr.shape[1] != rank:
            raise ValueError(
                f"All factors of {name!r} must have the same number of columns (the rank): "
                f"factors[0] has {rank}, factors[{i}] has {arr.shape[1]}."
            )
        if arr.shape[0] < 1:
            raise ValueError(f"factors[{i}] of {name!r} has an empty mode.")
    if weights is None:
        w = np.ones(rank)
    else:
        w = _real(weights, f"The weights of {name!r}", f"{rank} real numbers")
        if w.shape != (rank,):
            raise ValueError(
                f"The weights of {name!r} must have shape ({rank},) to match the factors. "
                f"Got shape {w.shape} instead."
            )
        if not np.all(np.isfinite(w)):
            raise ValueError(f"The weights of {name!r} contain NaN or infinity.")
    return CPTensor((w, mats))


def cp_shape(cp: CPTensor) -> tuple[int, ...]:
    """Shape of the full tensor."""
    if not isinstance(cp, CPTensor):
        cp = as_cp(cp)
    return tuple(int(f.shape[0]) for f in cp.factors)


def cp_rank(cp: CPTensor) -> int:
    """Number of components (the rank of the decomposition, an upper bound on the CP rank)."""
    if not isinstance(cp, CPTensor):
        cp = as_cp(cp)
    return int(cp.factors[0].shape[1])


def _check_same_shape(a: CPTensor, b: CPTensor, names: tuple[str, str] = ("a", "b")) -> None:
    if cp_shape(a) != cp_shape(b):
        raise ValueError(
            f"CP tensors have different shapes: {cp_shape(a)} and {cp_shape(b)} (the "
            f"{names[0]!r} and {names[1]!r} parameters)."
        )


def inner_rank1(cp: CPTensor, vectors: Sequence[ArrayLike]) -> float:
    """``<T, v_1 (x) ... (x) v_n> = sum_r w_r prod_i <a_{r,i}, v_i>``, in O(n k I).

    ``vectors[i]`` has length ``I_i``; a factorised policy is such a rank-1 tensor.
    """
    cp = as_cp(cp)
    if isinstance(vectors, (str, bytes)) or not isinstance(vectors, Sequence | np.ndarray):
        raise TypeError(
            f"The 'vectors' parameter must be a sequence of {len(cp.factors)} vectors. "
            f"Got {type(vectors).__name__} instead."
        )
    if len(vectors) != len(cp.factors):
        raise ValueError(
            f"The 'vectors' parameter must hold one vector per mode ({len(cp.factors)}). "
            f"Got {len(vectors)} instead."
        )
    prod = cp.weights.copy()
    for i, (f, v) in enumerate(zip(cp.factors, vectors, strict=True)):
        try:
            v = np.asarray(v, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"vectors[{i}] must be a vector of numbers.") from exc
        if v.shape != (f.shape[0],):
            raise ValueError(
                f"vectors[{i}] must have shape ({f.shape[0]},) to match mode {i}. "
                f"Got shape {v.shape} instead."
            )
        if not np.all(np.isfinite(v)):
            raise ValueError(f"vectors[{i}] contains NaN or infinity.")
        prod *= v @ f
    return float(prod.sum())


def _gram_product(a: CPTensor, b: CPTensor) -> NDArray[np.float64]:
    """Hadamard product over modes of ``A_i^T B_i``, scaled by ``w_a w_b^T``: shape (ka, kb)."""
    g = np.outer(a.weights, b.weights)
    for fa, fb in zip(a.factors, b.factors, strict=True):
        g *= fa.T @ fb
    return g


def inner(a: CPTensor, b: CPTensor) -> float:
    """Frobenius inner product ``<A, B> = sum_{r,q} w_r v_q prod_i (A_i^T B_i)_{rq}``.

    Costs O(n k^2 I), never the number of entries.
    """
    a, b = as_cp(a, name="a"), as_cp(b, name="b")
    _check_same_shape(a, b)
    return float(_gram_product(a, b).sum())


def norm(cp: CPTensor) -> float:
    """Frobenius norm through the Gram matrices (tensorly's ``cp_norm``), O(n k^2 I)."""
    cp = as_cp(cp)
    # cp_norm can return a tiny negative square before the root through rounding; clamp it.
    return float(np.sqrt(max(float(_gram_product(cp, cp).sum()), 0.0)))


def distance(a: CPTensor, b: CPTensor) -> float:
    """Frobenius distance ``||A - B||_F`` through Gram matrices, never densifying.

    Computed as ``sqrt(||A||^2 + ||B||^2 - 2 <A, B>)`` (clamped at zero), so its absolute
    accuracy is about ``1e-8 * max(||A||, ||B||)``.
    """
    a, b = as_cp(a, name="a"), as_cp(b, name="b")
    _check_same_shape(a, b)
    sq = _gram_product(a, a).sum() + _gram_product(b, b).sum() - 2.0 * _gram_product(a, b).sum()
    return float(np.sqrt(max(float(sq), 0.0)))


def relative_error(estimate: CPTensor, truth: CPTensor) -> float:
    """``||estimate - truth||_F / ||truth||_F`` (infinite if the truth is zero and they differ)."""
    estimate, truth = as_cp(estimate, name="estimate"), as_cp(truth, name="truth")
    _check_same_shape(truth, estimate, ("truth", "estimate"))
    d = distance(estimate, truth)
    t = norm(truth)
    if t == 0.0:
        return 0.0 if d == 0.0 else math.inf
    return d / t


def concatenate(*cps: CPTensor) -> CPTensor:
    """The sum ``A + B + ...`` as one CP tensor whose components are all of theirs."""
    if not cps:
        raise ValueError("concatenate needs at least one CP tensor.")
    parts = [as_cp(c, name=f"cps[{i}]") for i, c in enumerate(cps)]
    for i, p in enumerate(parts[1:], start=1):
        _check_same_shape(parts[0], p, ("cps[0]", f"cps[{i}]"))
    weights = np.concatenate([p.weights for p in parts])
    factors = [
        np.concatenate([p.factors[i] for p in parts], axis=1) for i in range(len(parts[0].factors))
    ]
    return CPTensor((weights, factors))


def scale(cp: CPTensor, c: float) -> CPTensor:
    """``c * T``, by scaling the weights."""
    cp = as_cp(cp)
    c = check_float(c, "c", func="scale")
    return CPTensor((cp.weights * c, [f.copy() for f in cp.factors]))


def contract(cp: CPTensor, mode: int, vector: ArrayLike) -> CPTensor | float:
    """Contract one mode with a vector: ``T x_mode v``, an order n-1 CP tensor of the same rank.

    The factor ``v^T A_mode`` is folded into the weights, so the other factors are unchanged
    (tensorly's ``cp_mode_dot`` folds it into a neighbouring factor and, unless asked to copy,
    modifies its input). Contracting the only mode of an order-1 tensor returns a float.
    """
    cp = as_cp(cp)
    order = len(cp.factors)
    mode = check_int(mode, "mode", low=-order, high=order - 1)
    mode %= order
    v = as_real(vector, "vector")
    size = cp.factors[mode].shape[0]
    if v.shape != (size,):
        raise ValueError(
            f"The 'vector' parameter must have shape ({size},) to contract mode {mode}. "
            f"Got shape {v.shape} instead."
        )
    if not np.all(np.isfinite(v)):
        raise ValueError("The 'vector' parameter contains NaN or infinity.")
    w = cp.weights * (v @ cp.factors[mode])
    if order == 1:
        return float(w.sum())
    return CPTensor((w, [f.copy() for i, f in enumerate(cp.factors) if i != mode]))


def _check_indices(cp: CPTensor, indices: ArrayLike, modes: Sequence[int]) -> NDArray[np.intp]:
    idx = as_array(indices, "indices")
    if idx.ndim == 1 and len(modes) > 0:
        idx = idx.reshape(1, -1) if idx.size == len(modes) else idx
    if idx.ndim != 2 or idx.shape[1] != len(modes):
        raise ValueError(
            f"The 'indices' parameter must have shape (N, {len(modes)}). "
            f"Got shape {idx.shape} instead."
        )
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise TypeError(
            f"The 'indices' parameter must hold integers. Got dtype {idx.dtype} instead."
        )
    idx = idx.astype(np.intp, copy=False)
    for col, m in enumerate(modes):
        size = cp.factors[m].shape[0]
        if idx.shape[0] and (idx[:, col].min() < 0 or idx[:, col].max() >= size):
            raise ValueError(
                f"Column {col} of 'indices' (mode {m}) must lie in [0, {size - 1}]. "
                f"Got values in [{idx[:, col].min()}, {idx[:, col].max()}] instead."
            )
    return idx


def _row_products(cp: CPTensor, idx: NDArray[np.intp], modes: Sequence[int]) -> NDArray[np.float64]:
    """``w_r * prod_{m in modes} A_m[idx[:, m], r]`` for every row: shape (N, k), O(N n k)."""
    out = np.broadcast_to(cp.weights, (idx.shape[0], cp.weights.shape[0])).copy()
    for col, m in enumerate(modes):
        out *= np.take(cp.factors[m], idx[:, col], axis=0)  # much faster than fancy rows
    return out


def evaluate(cp: CPTensor, indices: ArrayLike) -> NDArray[np.float64]:
    """Entries ``T[indices[j]]`` for an ``(N, order)`` integer array, in O(N n k)."""
    cp = as_cp(cp)
    modes = list(range(len(cp.factors)))
    idx = _check_indices(cp, indices, modes)
    return _row_products(cp, idx, modes).sum(axis=1)


def evaluate_fibers(cp: CPTensor, indices: ArrayLike, mode: int = -1) -> NDArray[np.float64]:
    """Mode-``mode`` fibres at the given indices of the other modes: shape ``(N, I_mode)``.

    For a transition tensor P(s) with the next state as the last mode, ``evaluate_fibers(P,
    actions)`` returns the next-state distributions ``P(s)(u_j, .)``; O(N n k + N k I_mode).
    """
    cp = as_cp(cp)
    order = len(cp.factors)
    mode = check_int(mode, "mode", low=-order, high=order - 1) % order
    modes = [m for m in range(order) if m != mode]
    idx = _check_indices(cp, indices, modes)
    return _row_products(cp, idx, modes) @ cp.factors[mode].T


def to_dense(cp: CPTensor, *, max_entries: int | None = None) -> NDArray[np.float64]:
    """The full array (tensorly's ``cp_to_tensor``), refused above ``max_entries`` entries."""
    cp = as_cp(cp)
    check_dense_size(cp_shape(cp), max_entries, what="CP tensor")
    return np.asarray(tl.cp_to_tensor(cp), dtype=float)


def max_entry(
    cp: CPTensor, *, max_entries: int | None = 10**8, chunk: int = 2**20
) -> tuple[float, tuple[int, ...]]:
    """Largest entry and its index, by exhaustive search in chunks of ``chunk`` entries.

    Memory stays O(chunk k) but time is O(prod_i I_i n k): a reference for small joint spaces
    (the tensor games of Appendix C.3), guarded by ``max_entries`` entries. Components that
    are single entries (one non-zero in every factor, as in the exact CP form of a tabular
    estimate) are scatter-added instead, so they cost O(1) each, not O(prod_i I_i).
    """
    cp = as_cp(cp)
    chunk = check_int(chunk, "chunk", low=1, high=2**40, func="max_entry")
    shape = cp_shape(cp)
    check_dense_size(shape, max_entries, what="CP tensor (exhaustive max)")
    point = np.ones(cp.weights.shape[0], dtype=bool)
    for f in cp.factors:
        point &= np.count_nonzero(f, axis=0) == 1
    dense = CPTensor((cp.weights[~point], [f[:, ~point] for f in cp.factors]))
    # Split the modes into a head enumerated densely (at most `chunk` entries) and a tail
    # enumerated by a loop over its joint indices.
    head = 0
    size = 1
    while head < len(shape) and size * shape[head] <= max(chunk, shape[0]):
        size *= shape[head]
        head += 1
    head = max(head, 1)
    head_shape = shape[:head]
    tail_shape = shape[head:]
    factors = dense.factors
    if dense.weights.shape[0] == 0:  # only single entries: tensorly's khatri_rao needs columns
        head_kr = np.zeros((math.prod(head_shape), 0))
    elif head > 1:
        head_kr = tl.tenalg.khatri_rao(list(factors[:head]))
    else:
        head_kr = factors[0]
    head_lin, tail_lin, point_val = _point_entries(cp, point, head_shape, tail_shape)
    best, best_idx = -math.inf, (0,) * len(shape)
    for t_lin, tail in enumerate(np.ndindex(*tail_shape) if tail_shape else [()]):
        coef = dense.weights.copy()
        for m, t in zip(range(head, len(shape)), tail, strict=True):
            coef *= factors[m][t]
        vals = head_kr @ coef
        lo, hi = np.searchsorted(tail_lin, [t_lin, t_lin + 1])
        if hi > lo:
            vals = vals.copy()
            vals[head_lin[lo:hi]] += point_val[lo:hi]
        j = int(np.argmax(vals))
        if vals[j] > best:
            best = float(vals[j])
            best_idx = tuple(int(x) for x in np.unravel_index(j, head_shape)) + tuple(tail)
    return best, best_idx


def _point_entries(
    cp: CPTensor,
    point: NDArray[np.bool_],
    head_shape: tuple[int, ...],
    tail_shape: tuple[int, ...],
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Single-entry components summed per entry: head and tail linear indices (sorted by
    tail, then head) and values."""
    if not point.any():
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros(0)
    idx = np.stack([np.argmax(f[:, point] != 0, axis=0) for f in cp.factors], axis=1)
    val = cp.weights[point] * np.prod(
        [f[idx[:, i], np.flatnonzero(point)] for i, f in enumerate(cp.factors)], axis=0
    )
    n_head = len(head_shape)
    h = np.ravel_multi_index(tuple(idx[:, :n_head].T), head_shape)
    t = np.ravel_multi_index(tuple(idx[:, n_head:].T), tail_shape) if tail_shape else 0 * h
    key = t * math.prod(head_shape) + h
    uniq, inverse = np.unique(key, return_inverse=True)
    summed = np.bincount(inverse.ravel(), weights=val, minlength=uniq.shape[0]).astype(float)
    size = math.prod(head_shape)
    return (uniq % size).astype(np.intp), (uniq // size).astype(np.intp), summed


#: Largest number of factor entries `constant_cp` and `random_cp` allocate (8 GB of floats).
MAX_FACTOR_ENTRIES = 10**9


def constant_cp(value: float, shape: Sequence[int], *, last: ArrayLike | None = None) -> CPTensor:
    """The rank-1 CP tensor equal to ``value`` everywhere on ``shape``; with ``last`` (a
    vector), an extra final mode carrying ``value * last`` (e.g. one next-state row for
    every joint action).

    Examples
    --------
    >>> to_dense(constant_cp(0.5, (2, 3))).tolist()
    [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]
    >>> to_dense(constant_cp(1.0, (2,), last=[0.25, 0.75])).tolist()
    [[0.25, 0.75], [0.25, 0.75]]
    """
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Iterable):
        raise TypeError("The 'shape' parameter of constant_cp must be a sequence of ints >= 1.")
    shape = [check_int(s, "shape", low=1, func="constant_cp") for s in shape]
    value = check_float(value, "value", func="constant_cp")
    if not shape and last is None:
        raise ValueError("The 'shape' parameter of constant_cp needs at least one mode.")
    if sum(shape) > MAX_FACTOR_ENTRIES:
        raise ValueError(
            f"The 'shape' parameter of constant_cp makes {sum(shape):.3g} factor entries; at "
            f"most {MAX_FACTOR_ENTRIES:.0e}."
        )
    factors = [np.ones((s, 1)) for s in shape]
    if last is not None:
        last = check_finite_array(last, "last", ndim=1, func="constant_cp")
        if last.size == 0:
            raise ValueError("The 'last' parameter of constant_cp must not be empty.")
        factors.append(last.reshape(-1, 1))
    return CPTensor((np.array([float(value)]), factors))


def from_dense(
    tensor: ArrayLike,
    *,
    rtol: float = 1e-12,
    max_entries: int | None = DEFAULT_MAX_DENSE,
    name: str = "tensor",
) -> DenseCP:
    """The exact CP form of a dense array, with as few components as can be certified.

    Returns a ``DenseCP`` (``cp``, ``rank``, ``lower_bound``, ``method``, ``max_error``)
    whose CP tensor matches ``tensor`` to ``rtol`` times its largest entry; see
    `tesseract_mb._dense_cp.cp_from_dense` for the algorithm (unfolding-rank lower bound,
    simultaneous diagonalisation at increasing ranks, a Tucker expansion as the exact
    fallback). Refused above ``max_entries`` entries.

    Examples
    --------
    >>> t = to_dense(random_cp((4, 5, 3), 2, rng=np.random.default_rng(0)))
    >>> conv = from_dense(t)
    >>> conv.rank, conv.certified_minimal, bool(conv.max_error < 1e-12 * abs(t).max())
    (2, True, True)
    """
    from ._dense_cp import cp_from_dense  # it builds on this module's CP algebra

    return cp_from_dense(tensor, rtol=rtol, max_entries=max_entries, name=name)


def random_cp(
    shape: Sequence[int],
    rank: int,
    *,
    rng: np.random.Generator,
    nonnegative: bool = False,
) -> CPTensor:
    """A random CP tensor with weights one and Gaussian (uniform [0, 1) if nonnegative) factors."""
    rank = check_int(rank, "rank", low=1, func="random_cp")
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Iterable):
        raise TypeError("The 'shape' parameter of random_cp must be a sequence of ints >= 1.")
    shape = [check_int(s, "shape", low=1, func="random_cp") for s in shape]
    if not shape:
        raise ValueError("The 'shape' parameter of random_cp needs at least one mode.")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"The 'rng' parameter of random_cp must be a numpy.random.Generator. "
            f"Got {type(rng).__name__} instead."
        )
    entries = sum(shape) * rank
    if entries > MAX_FACTOR_ENTRIES:
        raise ValueError(
            f"random_cp: shape and rank={rank} make {entries:.3g} factor entries "
            f"({entries * 8 / 2**30:.3g} GiB); at most {MAX_FACTOR_ENTRIES:.0e}."
        )
    if check_param(nonnegative, "nonnegative", Flag(), "random_cp"):
        factors = [rng.random((s, rank)) for s in shape]
    else:
        factors = [rng.standard_normal((s, rank)) for s in shape]
    return CPTensor((np.ones(rank), factors))
