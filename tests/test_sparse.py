"""Tests of tesseract_mb.sparse (sparse-plus-constant tensors) against dense numpy references."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import tensorly as tl
from hypothesis import given, settings
from hypothesis import strategies as st

import tesseract_mb.cp as cp_mod
import tesseract_mb.sparse as sparse_mod
from tesseract_mb.cp import (
    DenseSizeError,
    concatenate,
    cp_shape,
    distance,
    evaluate,
    evaluate_fibers,
    inner_rank1,
    make_cp,
    norm,
    random_cp,
)
from tesseract_mb.sparse import (
    SparseTensor,
    frobenius_distance,
    frobenius_norm,
    row_keys,
    tensor_slice,
)

RTOL = 1e-9  # relative to the norms involved
DIST_RTOL = 1e-7  # distances are square roots of differences of squares


# ---------------------------------------------------------------------------- helpers
def random_coords(rng, shape, m):
    """``m`` distinct rows inside ``shape`` (small shapes only: draws linear indices)."""
    lin = rng.choice(math.prod(shape), size=m, replace=False)
    return np.stack(np.unravel_index(lin, shape), axis=1).astype(np.int64)


def random_sparse(seed, shape, m, *, d=1, trailing=False, fill=None):
    rng = np.random.default_rng(seed)
    coords = random_coords(rng, shape, m)
    values = rng.standard_normal((m, d))
    fill = rng.standard_normal(d) if fill is None else np.broadcast_to(fill, (d,))
    return SparseTensor(shape, coords, values, fill, trailing=trailing)


def dense_of(x: SparseTensor) -> np.ndarray:
    """Dense reference built entry by entry, independent of SparseTensor.to_dense."""
    out = np.empty((*x.shape, x.fill.shape[0]))
    out[...] = x.fill
    for c, v in zip(x.coords, x.values, strict=True):
        out[tuple(c)] = v
    return out if x.trailing else out[..., 0]


def dense_cp(cp) -> np.ndarray:
    return np.asarray(tl.cp_to_tensor(cp))


def rand_cp(shape, rank, seed):
    rng = np.random.default_rng(seed)
    return make_cp(rng.standard_normal(rank), [rng.standard_normal((s, rank)) for s in shape])


def assert_close(got, want, scale, rtol=RTOL, what="value"):
    tol = rtol * scale + 1e-300
    assert abs(got - want) <= tol, f"{what}: got {got!r}, want {want!r} (tol {tol:.3g})"


CASES = [
    # shape, m, d, trailing, fill
    ((4, 3), 5, 1, False, 0.0),
    ((4, 3), 5, 1, False, 0.7),
    ((3, 2, 4), 10, 1, False, -1.3),
    ((3, 2, 4), 0, 1, False, 0.4),  # no observed entry: the constant tensor
    ((3, 2, 4), 24, 1, False, 2.0),  # every entry observed: fill is irrelevant
    ((4, 3), 6, 3, True, None),
    ((2, 3, 2), 7, 4, True, 0.0),
    ((2, 3, 2), 0, 2, True, None),
    ((5,), 3, 2, True, None),
]


def case_tensor(case, seed=0):
    shape, m, d, trailing, fill = case
    return random_sparse(seed, shape, m, d=d, trailing=trailing, fill=fill)


def matching_cp(x, rank=3, seed=1):
    return rand_cp(x.full_shape, rank, seed)


# ---------------------------------------------------------------------------- validation
def test_constructor_normalises_inputs_and_copies():
    coords = [[0, 1], [2, 0]]
    values = np.array([1.5, -2.0])
    x = SparseTensor((3, 2), coords, values, 0.25)
    assert x.shape == (3, 2)
    assert x.full_shape == (3, 2)
    assert x.nnz == 2
    assert x.coords.dtype == np.int64
    assert x.values.shape == (2, 1)
    np.testing.assert_array_equal(x.fill, [0.25])
    values[0] = 100.0  # the tensor holds its own copy
    assert x.values[0, 0] == 1.5
    with pytest.raises(ValueError, match="read-only"):
        x.values[0, 0] = 3.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        x.fill = np.zeros(1)  # type: ignore[misc]
    np.testing.assert_array_equal(x.to_dense(), [[0.25, 1.5], [0.25, 0.25], [-2.0, 0.25]])


def test_full_shape_with_trailing_mode():
    x = random_sparse(0, (3, 2), 2, d=4, trailing=True)
    assert x.full_shape == (3, 2, 4)
    assert x.to_dense().shape == (3, 2, 4)


def test_rejects_duplicate_coords():
    with pytest.raises(ValueError, match="coords must be distinct"):
        SparseTensor((3, 3), [[0, 1], [2, 2], [0, 1]], [1.0, 2.0, 3.0], [0.0])


def test_rejects_duplicate_coords_in_bytes_key_path():
    shape = (10,) * 20  # 10^20 entries > 2^62: keys are row bytes
    rows = np.random.default_rng(0).integers(0, 10, size=(4, 20))
    rows[3] = rows[1]
    with pytest.raises(ValueError, match="coords must be distinct"):
        SparseTensor(shape, rows, np.ones(4), [0.0])
    rows[3, -1] = (rows[1, -1] + 1) % 10  # differ in the last mode only
    assert SparseTensor(shape, rows, np.ones(4), [0.0]).nnz == 4


@pytest.mark.parametrize(
    "coords", [[[0, 3]], [[3, 0]], [[-1, 0]], [[0, -2]], [[0, 0], [0, 5]]], ids=str
)
def test_rejects_out_of_range_coords(coords):
    with pytest.raises(
        ValueError, match=r"'coords' parameter of SparseTensor must lie inside the shape \(3, 3\)"
    ):
        SparseTensor((3, 3), coords, np.ones(len(coords)), [0.0])


@pytest.mark.parametrize(
    ("values", "fill"),
    [
        ([np.nan, 1.0], [0.0]),
        ([1.0, np.inf], [0.0]),
        ([1.0, 2.0], [np.nan]),
        ([1.0, 2.0], [-np.inf]),
    ],
)
def test_rejects_non_finite(values, fill):
    with pytest.raises(ValueError, match="values and fill must be finite"):
        SparseTensor((3, 3), [[0, 1], [1, 0]], values, fill)


def test_rejects_wrong_value_shapes():
    coords = [[0, 1], [1, 0]]
    with pytest.raises(ValueError, match=r"values of shape \(m, d\) = \(2, 1\).*Got \(3, 1\)"):
        SparseTensor((3, 3), coords, [1.0, 2.0, 3.0], [0.0])
    with pytest.raises(ValueError, match=r"\(m, d\) = \(2, 3\).*Got \(2, 2\)"):
        SparseTensor((3, 3), coords, np.ones((2, 2)), np.zeros(3), trailing=True)
    with pytest.raises(ValueError, match="without a trailing mode has scalar values"):
        SparseTensor((3, 3), coords, np.ones((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match=r"1-d or 2-d array.*Got shape \(2, 1, 2\)"):
        SparseTensor((3, 3), coords, np.ones((2, 1, 2)), np.zeros(1))
    with pytest.raises(ValueError, match=r"1-d or 2-d array.*Got shape \(\)"):
        SparseTensor((3, 3), [[0, 1]], 1.0, np.zeros(1))


def test_rejects_wrong_coords_shapes_and_types():
    # three rows of 2 indices for an order-3 shape must not be reinterpreted as two rows of 3
    with pytest.raises(
        ValueError,
        match=r"'coords' parameter of SparseTensor must be an integer array of shape \(m, 3\)"
        r".*Got shape \(3, 2\)",
    ):
        SparseTensor((3, 3, 3), [[0, 1], [1, 2], [2, 2]], np.ones(2), [0.0])
    with pytest.raises(
        ValueError,
        match=r"'coords' parameter of SparseTensor must be an integer array of shape \(m, 2\)",
    ):
        SparseTensor((3, 3), [0, 1, 2, 0], np.ones(2), [0.0])
    with pytest.raises(TypeError, match="'coords' parameter of SparseTensor must hold integers"):
        SparseTensor((3, 3), [[0.5, 1.7]], [1.0], [0.0])


def test_flat_single_row_and_empty_coords_are_accepted():
    one = SparseTensor((3, 4), [2, 3], [5.0], [0.0])
    assert one.coords.tolist() == [[2, 3]]
    assert one.to_dense()[2, 3] == 5.0
    empty = SparseTensor((3, 4), [], np.zeros(0), [1.5])
    assert empty.nnz == 0
    np.testing.assert_array_equal(empty.to_dense(), np.full((3, 4), 1.5))


@pytest.mark.parametrize("shape", [(), (3, 0), (0,)])
def test_rejects_empty_shape(shape):
    with pytest.raises(ValueError, match="'shape' must be non-empty positive sizes"):
        SparseTensor(shape, np.zeros((0, len(shape)), dtype=int), np.zeros(0), [0.0])


# ---------------------------------------------------------------------------- algebra vs dense
@pytest.mark.parametrize("case", CASES, ids=str)
def test_to_dense_and_evaluate_match_reference(case):
    x = case_tensor(case)
    ref = dense_of(x)
    np.testing.assert_array_equal(x.to_dense(), ref)
    idx = np.array(list(np.ndindex(*x.shape)))
    got = x.evaluate(idx)
    np.testing.assert_array_equal(got, ref[tuple(idx.T)])
    assert got.shape == ((len(idx), x.fill.shape[0]) if x.trailing else (len(idx),))


@pytest.mark.parametrize("case", CASES, ids=str)
def test_norm_inner_distance_match_dense(case):
    x = case_tensor(case)
    t = matching_cp(x)
    dx, dt = dense_of(x), dense_cp(t)
    nx, nt = float(np.linalg.norm(dx)), float(np.linalg.norm(dt))
    assert_close(x.norm_sq(), nx**2, nx**2, what="norm_sq")
    assert_close(x.norm(), nx, nx, what="norm")
    assert_close(x.inner_cp(t), float(np.sum(dx * dt)), nx * nt, what="inner_cp")
    assert_close(x.distance_cp(t), float(np.linalg.norm(dx - dt)), nx + nt, DIST_RTOL, "distance")


def test_distance_cp_of_an_exact_copy_is_zero():
    t = rand_cp((3, 4), 2, 5)
    idx = np.array(list(np.ndindex(3, 4)))
    x = SparseTensor((3, 4), idx, evaluate(t, idx), [0.0])
    assert x.distance_cp(t) <= DIST_RTOL * norm(t)
    # fully observed except one entry: the error is exactly that entry
    x2 = SparseTensor((3, 4), idx[1:], evaluate(t, idx[1:]), [0.0])
    assert_close(x2.distance_cp(t), abs(float(evaluate(t, idx[:1])[0])), norm(t), DIST_RTOL)


def test_inner_cp_rejects_mismatched_shapes():
    x = random_sparse(0, (3, 4), 3, d=2, trailing=True)
    with pytest.raises(ValueError, match=r"shape \(3, 4\) does not match.*\(3, 4, 2\)"):
        x.inner_cp(rand_cp((3, 4), 2, 0))
    with pytest.raises(ValueError, match="does not match"):
        x.distance_cp(rand_cp((3, 4, 3), 2, 0))
    with pytest.raises(ValueError, match="does not match"):
        x.slice_distances_cp(rand_cp((4, 3, 2), 2, 0))


@pytest.mark.parametrize("case", [c for c in CASES if c[3]], ids=str)
def test_slice_matches_dense(case):
    x = case_tensor(case)
    ref = dense_of(x)
    for j in range(x.fill.shape[0]):
        s = x.slice(j)
        assert not s.trailing
        assert s.full_shape == x.shape
        np.testing.assert_array_equal(s.to_dense(), ref[..., j])
        np.testing.assert_array_equal(tensor_slice(x, j).to_dense(), ref[..., j])


@pytest.mark.parametrize("case", [c for c in CASES if c[3]], ids=str)
def test_slice_distances_cp_match_dense(case):
    x = case_tensor(case)
    t = matching_cp(x)
    dx, dt = dense_of(x), dense_cp(t)
    got = x.slice_distances_cp(t)
    d = x.fill.shape[0]
    assert got.shape == (d,)
    for j in range(d):
        want = float(np.linalg.norm(dx[..., j] - dt[..., j]))
        sc = float(np.linalg.norm(dx[..., j]) + np.linalg.norm(dt[..., j]))
        assert_close(got[j], want, sc, DIST_RTOL, f"slice {j}")
        assert_close(got[j], x.slice(j).distance_cp(tensor_slice(t, j)), sc, DIST_RTOL)
    # the slices partition the tensor
    assert_close(float(np.sum(got**2)), x.distance_cp(t) ** 2, float(np.sum(dx**2 + dt**2)), 1e-7)


def test_slice_errors():
    flat = random_sparse(0, (3, 3), 2)
    with pytest.raises(ValueError, match="Only a SparseTensor with a trailing mode can be sliced"):
        flat.slice(0)
    with pytest.raises(ValueError, match="trailing mode has slice distances"):
        flat.slice_distances_cp(rand_cp((3, 3), 1, 0))
    x = random_sparse(0, (3, 3), 2, d=3, trailing=True)
    for bad in (-1, 3):
        with pytest.raises(ValueError, match=r"Slice index must lie in \[0, 2\]"):
            x.slice(bad)


def test_evaluate_off_support_returns_fill_and_validates():
    x = SparseTensor((3, 4), [[1, 2], [0, 0]], [[1.0, 2.0], [3.0, 4.0]], [0.5, -0.5], trailing=True)
    got = x.evaluate([[0, 0], [2, 3], [1, 2], [1, 1]])
    np.testing.assert_array_equal(got, [[3.0, 4.0], [0.5, -0.5], [1.0, 2.0], [0.5, -0.5]])
    np.testing.assert_array_equal(x.evaluate([1, 2]), [[1.0, 2.0]])
    assert x.evaluate(np.zeros((0, 2), dtype=int)).shape == (0, 2)
    for bad in ([[3, 0]], [[0, 4]], [[0, -1]]):
        with pytest.raises(
            ValueError,
            match=r"'indices' parameter of SparseTensor.evaluate must lie inside the shape "
            r"\(3, 4\)",
        ):
            x.evaluate(bad)
    with pytest.raises(
        ValueError,
        match=r"'indices' parameter of SparseTensor.evaluate must be an integer array of "
        r"shape \(m, 2\)",
    ):
        x.evaluate([[0, 1, 2]])


def test_evaluate_with_bytes_keys():
    shape = (10,) * 20
    rng = np.random.default_rng(3)
    coords = rng.integers(0, 10, size=(50, 20))
    values = rng.standard_normal(50)
    x = SparseTensor(shape, coords, values, [-0.25])
    np.testing.assert_array_equal(x.evaluate(coords[::-1]), values[::-1])
    others = coords.copy()
    others[:, 7] = (others[:, 7] + 1) % 10  # one index off: not observed (almost surely)
    assert not {tuple(r) for r in others} & {tuple(r) for r in coords}
    np.testing.assert_array_equal(x.evaluate(others), np.full(50, -0.25))
    with pytest.raises(
        ValueError, match="'indices' parameter of SparseTensor.evaluate must lie inside the shape"
    ):
        x.evaluate(np.full((1, 20), 10))
    with pytest.raises(
        ValueError, match="'indices' parameter of SparseTensor.evaluate must lie inside the shape"
    ):
        x.evaluate(np.full((1, 20), -1))


def test_to_dense_size_guard():
    x = random_sparse(0, (3, 4), 2, d=2, trailing=True)
    assert x.to_dense(max_entries=24).shape == (3, 4, 2)
    with pytest.raises(DenseSizeError, match=r"sparse tensor of shape \(3, 4, 2\) \(24 entries"):
        x.to_dense(max_entries=23)
    big = SparseTensor((10,) * 8, np.zeros((1, 8), dtype=int), [1.0], [0.0])
    with pytest.raises(DenseSizeError, match="1e\\+08 entries"):
        big.to_dense()


# ---------------------------------------------------------------------------- dispatch
def test_frobenius_dispatch():
    x = random_sparse(0, (3, 4), 5, d=2, trailing=True)
    a, b = rand_cp((3, 4, 2), 2, 1), rand_cp((3, 4, 2), 3, 2)
    dx, da, db = dense_of(x), dense_cp(a), dense_cp(b)
    sc = float(np.linalg.norm(dx) + np.linalg.norm(da) + np.linalg.norm(db))
    want_xa = float(np.linalg.norm(dx - da))
    assert_close(frobenius_distance(x, a), want_xa, sc, DIST_RTOL, "sparse - cp")
    assert_close(frobenius_distance(a, x), want_xa, sc, DIST_RTOL, "cp - sparse")
    assert_close(frobenius_distance(a, b), float(np.linalg.norm(da - db)), sc, DIST_RTOL)
    assert_close(frobenius_norm(x), float(np.linalg.norm(dx)), sc, what="sparse norm")
    assert_close(frobenius_norm(a), float(np.linalg.norm(da)), sc, what="cp norm")
    with pytest.raises(TypeError, match="at least one CP tensor; got two SparseTensors"):
        frobenius_distance(x, x)


def test_tensor_slice_of_cp():
    t = rand_cp((3, 4, 5), 2, 4)
    dt = dense_cp(t)
    for j in range(5):
        s = tensor_slice(t, j)
        assert cp_shape(s) == (3, 4)
        np.testing.assert_allclose(dense_cp(s), dt[..., j], rtol=1e-12, atol=1e-14)
    for bad in (-1, 5):
        with pytest.raises(ValueError, match=r"Slice index must lie in \[0, 4\]"):
            tensor_slice(t, bad)
    with pytest.raises(ValueError, match="order-1 tensor"):
        tensor_slice(rand_cp((4,), 2, 0), 1)


# ---------------------------------------------------------------------------- row_keys
def _check_keys_group_rows(rows, shape):
    keys = row_keys(rows, shape)
    assert keys.shape == (len(rows),)
    same_key = keys[:, None] == keys[None, :]
    same_row = np.all(rows[:, None, :] == rows[None, :, :], axis=2)
    np.testing.assert_array_equal(same_key, same_row)
    # np.unique on the keys groups exactly as np.unique on the rows, in lexicographic order
    uk, inv_k = np.unique(keys, return_inverse=True)
    ur, inv_r = np.unique(rows, axis=0, return_inverse=True)
    assert len(uk) == len(ur)
    np.testing.assert_array_equal(inv_k.ravel(), inv_r.ravel())
    # searchsorted finds every row's key
    pos = np.searchsorted(uk, keys)
    np.testing.assert_array_equal(uk[pos], keys)
    return keys


def _rows_with_repeats(rng, shape, n):
    rows = np.stack([rng.integers(0, s, size=n) for s in shape], axis=1)
    rows[n // 2 :] = rows[rng.integers(0, n // 2, size=n - n // 2)]  # plant duplicates
    rows[-1] = rows[0]
    rows[-2] = rows[0]
    rows[-2, -1] = (rows[0, -1] + 1) % shape[-1]  # differs from rows[0] in the last index only
    return rows


@pytest.mark.parametrize("seed", range(3))
def test_row_keys_int64_path(seed):
    shape = (3, 5, 2, 4)
    rows = _rows_with_repeats(np.random.default_rng(seed), shape, 40)
    keys = _check_keys_group_rows(rows, shape)
    assert keys.dtype == np.int64
    np.testing.assert_array_equal(keys, np.ravel_multi_index(tuple(rows.T), shape))


@pytest.mark.parametrize("shape", [(10,) * 20, (2,) * 62, (7, 2**40, 2**30)], ids=str)
def test_row_keys_bytes_path(shape):
    assert math.prod(shape) >= 2**62
    rows = _rows_with_repeats(np.random.default_rng(1), shape, 60)
    keys = _check_keys_group_rows(rows, shape)
    assert keys.dtype.kind == "V"
    # the keys' order is the rows' lexicographic order (the tabular estimator relies on it)
    order = np.argsort(keys, kind="stable")
    lex = np.lexsort(rows.T[::-1])
    np.testing.assert_array_equal(rows[order], rows[lex])


def test_row_keys_just_below_the_switch_uses_linear_indices():
    shape = (2,) * 61  # 2^61 < 2^62
    rows = _rows_with_repeats(np.random.default_rng(2), shape, 30)
    keys = _check_keys_group_rows(rows, shape)
    assert keys.dtype == np.int64
    np.testing.assert_array_equal(keys, rows @ (2 ** np.arange(60, -1, -1, dtype=np.int64)))


def test_row_keys_empty():
    assert row_keys(np.zeros((0, 3), dtype=int), (3, 3, 3)).shape == (0,)
    assert row_keys(np.zeros((0, 20), dtype=int), (10,) * 20).shape == (0,)


# ---------------------------------------------------------------------------- _trusted
@pytest.mark.parametrize("case", [CASES[1], CASES[2], CASES[5], CASES[6]], ids=str)
def test_trusted_matches_validated_constructor(case):
    x = case_tensor(case)
    values = x.values[:, 0].copy() if not x.trailing else x.values.copy()  # 1-d when d = 1
    y = SparseTensor._trusted(x.shape, x.coords.copy(), values, x.fill.copy(), x.trailing)
    t = matching_cp(x)
    assert y.full_shape == x.full_shape
    assert y.nnz == x.nnz
    assert y.values.shape == x.values.shape
    np.testing.assert_array_equal(y.to_dense(), x.to_dense())
    np.testing.assert_array_equal(y.evaluate(x.coords), x.evaluate(x.coords))
    assert y.norm_sq() == x.norm_sq()
    assert y.inner_cp(t) == x.inner_cp(t)
    assert y.distance_cp(t) == x.distance_cp(t)
    if x.trailing:
        np.testing.assert_array_equal(y.slice_distances_cp(t), x.slice_distances_cp(t))
        np.testing.assert_array_equal(y.slice(0).to_dense(), x.slice(0).to_dense())
    for arr in (y.coords, y.values, y.fill):
        assert not arr.flags.writeable
    values[...] = 0.0  # _trusted keeps a read-only view; the caller's array stays writable
    with pytest.raises(ValueError, match="read-only"):
        y.values[...] = 1.0


# ---------------------------------------------------------------------------- never densify
@pytest.fixture
def no_densify(monkeypatch):
    """Make every dense code path fail, so a passing test proves none was taken."""

    def refuse(shape, max_entries=None, *, what="tensor"):
        raise AssertionError(f"densified a {what} of shape {tuple(shape)}")

    monkeypatch.setattr(cp_mod, "check_dense_size", refuse)
    monkeypatch.setattr(sparse_mod, "check_dense_size", refuse)


def _cp_at(cp, coords):
    """``T[coords[j]]`` straight from the factors (an independent re-implementation)."""
    prod = np.tile(cp.weights, (len(coords), 1))
    for i, f in enumerate(cp.factors[: coords.shape[1]]):
        prod = prod * f[coords[:, i]]
    return prod  # (m, k); sum over k, or multiply by the trailing factor


@pytest.mark.usefixtures("no_densify")
@pytest.mark.parametrize("fill", [0.0, 0.3])
def test_huge_sparse_tensor_against_closed_forms(fill):
    shape = (10,) * 10  # 10^10 entries
    m = 3000
    rng = np.random.default_rng(20)
    coords = rng.integers(0, 10, size=(m, 10))
    coords = np.unique(coords, axis=0)  # distinct (collisions are vanishingly rare anyway)
    m = len(coords)
    values = rng.standard_normal(m)
    x = SparseTensor(shape, coords, values, [fill])
    t = random_cp(shape, 3, rng=rng)
    total = 10.0**10

    want_sq = float(values @ values) + (total - m) * fill**2
    assert_close(x.norm_sq(), want_sq, want_sq, what="norm_sq")

    t_at = _cp_at(t, coords).sum(axis=1)
    sum_t = float(np.prod([f.sum(axis=0) for f in t.factors], axis=0) @ t.weights)  # <T, 1>
    assert_close(sum_t, inner_rank1(t, [np.ones(10)] * 10), abs(sum_t) + norm(t) * 1e5)
    want_inner = float((values - fill) @ t_at) + fill * sum_t
    nt = norm(t)
    assert_close(x.inner_cp(t), want_inner, math.sqrt(want_sq) * nt, what="inner_cp")

    # ||X - T||^2 = sum_j (x_j - T_j)^2 + ||fill - T||^2 - sum_j (fill - T_j)^2, with the middle
    # term a distance between two CP tensors (the constant tensor is rank 1).
    const = make_cp([fill], [np.ones((10, 1))] * 10)
    want_dist_sq = (
        float(np.sum((values - t_at) ** 2))
        + distance(const, t) ** 2
        - float(np.sum((fill - t_at) ** 2))
    )
    got = x.distance_cp(t)
    assert_close(got, math.sqrt(want_dist_sq), math.sqrt(want_sq) + nt, DIST_RTOL, "distance")
    assert_close(frobenius_distance(t, x), got, math.sqrt(want_sq) + nt, DIST_RTOL)
    if fill == 0.0:
        assert_close(x.inner_cp(t), float(values @ evaluate(t, coords)), math.sqrt(want_sq) * nt)
        np.testing.assert_array_equal(x.evaluate(coords[:5]), values[:5])


@pytest.mark.usefixtures("no_densify")
def test_huge_trailing_sparse_tensor_against_closed_forms():
    shape, d = (10,) * 10, 3
    rng = np.random.default_rng(21)
    coords = np.unique(rng.integers(0, 10, size=(2000, 10)), axis=0)
    m = len(coords)
    values = rng.random((m, d))
    fill = np.array([0.2, 0.5, 0.3])
    x = SparseTensor(shape, coords, values, fill, trailing=True)
    t = random_cp((*shape, d), 3, rng=rng, nonnegative=True)
    total = 10.0**10
    t_at = _cp_at(t, coords) @ t.factors[-1].T  # (m, d) fibres
    np.testing.assert_allclose(t_at, evaluate_fibers(t, coords), rtol=1e-12)

    want_sq = float(np.sum(values**2)) + (total - m) * float(fill @ fill)
    assert_close(x.norm_sq(), want_sq, want_sq, what="norm_sq")
    base = inner_rank1(t, [np.ones(10)] * 10 + [fill])
    want_inner = float(np.sum((values - fill) * t_at)) + base
    nt = norm(t)
    assert_close(x.inner_cp(t), want_inner, math.sqrt(want_sq) * nt, what="inner_cp")

    const = make_cp([1.0], [np.ones((10, 1))] * 10 + [fill[:, None]])
    diff_sq = np.sum((values - t_at) ** 2, axis=0) - np.sum((fill - t_at) ** 2, axis=0)
    per_slice = [
        math.sqrt(diff_sq[j] + distance(tensor_slice(const, j), tensor_slice(t, j)) ** 2)
        for j in range(d)
    ]
    got = x.slice_distances_cp(t)
    for j in range(d):
        assert_close(got[j], per_slice[j], math.sqrt(want_sq) + nt, DIST_RTOL, f"slice {j}")
    assert_close(
        x.distance_cp(t),
        math.sqrt(sum(p**2 for p in per_slice)),
        math.sqrt(want_sq) + nt,
        DIST_RTOL,
        "distance",
    )


# ---------------------------------------------------------------------------- properties
@st.composite
def sparse_and_cp(draw):
    order = draw(st.integers(1, 4))
    shape = tuple(draw(st.integers(1, 5)) for _ in range(order))
    trailing = draw(st.booleans())
    d = draw(st.integers(1, 3)) if trailing else 1
    m = draw(st.integers(0, math.prod(shape)))
    seed = draw(st.integers(0, 2**32 - 1))
    fill = draw(st.sampled_from([0.0, None]))
    x = random_sparse(seed, shape, m, d=d, trailing=trailing, fill=fill)
    ranks = draw(st.lists(st.integers(1, 4), min_size=1, max_size=2))
    t = concatenate(*(rand_cp(x.full_shape, k, seed + 1 + i) for i, k in enumerate(ranks)))
    return x, t


@settings(max_examples=200, deadline=None)
@given(pair=sparse_and_cp())
def test_sparse_matches_dense_property(pair):
    x, t = pair
    dx, dt = dense_of(x), dense_cp(t)
    nx, nt = float(np.linalg.norm(dx)), float(np.linalg.norm(dt))
    np.testing.assert_array_equal(x.to_dense(), dx)
    assert_close(x.norm_sq(), nx**2, nx**2 + 1e-300, what="norm_sq")
    assert_close(x.inner_cp(t), float(np.sum(dx * dt)), nx * nt * 10, what="inner_cp")
    assert_close(x.distance_cp(t), float(np.linalg.norm(dx - dt)), 10 * (nx + nt), DIST_RTOL)
    if x.trailing:
        want = np.linalg.norm((dx - dt).reshape(-1, x.fill.shape[0]), axis=0)
        np.testing.assert_allclose(x.slice_distances_cp(t), want, rtol=0, atol=1e-6 * (nx + nt))
