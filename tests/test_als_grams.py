"""The unfolding Grams of rows sorted by joint action, a run of keys at a time
(`sorted_unfolding_grams`, `_column_runs`), against tensorly's dense unfoldings and the
whole-array `_unfolding_grams`; and how a cut problem uses them (`_Problem.svd_directions`,
`_Problem._sorted_index`) and takes a sorted subset without sorting (`_Problem.subset`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tensorly.base import unfold

import tesseract_mb.estimators._als_grams as grams_module
import tesseract_mb.estimators._als_problem as problem_module
from tesseract_mb.estimators._als_grams import (
    _column_runs,
    _unfolding_grams,
    sorted_unfolding_grams,
)
from tesseract_mb.estimators._als_problem import _Problem


def _sorted_entries(rng: np.random.Generator, shape: tuple[int, ...], m: int) -> np.ndarray:
    total = math.prod(shape)
    return np.sort(rng.choice(total, size=min(m, total), replace=False)).astype(np.int64)


@settings(max_examples=60, deadline=None)
@given(
    shape=st.lists(st.integers(1, 6), min_size=1, max_size=5).map(tuple),
    fill=st.floats(0.05, 1.0),
    d=st.integers(1, 3),
    shifted=st.booleans(),
    chunk=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
)
def test_sorted_grams_equal_the_dense_unfoldings(
    shape: tuple[int, ...], fill: float, d: int, shifted: bool, chunk: int, seed: int
) -> None:
    """Any shape, fill, trailing size, shift and run length: X_(j) X_(j)^T of the zero-filled
    tensor of the values minus the shift (tensorly's unfold), and `_unfolding_grams`."""
    rng = np.random.default_rng(seed)
    full = _sorted_entries(rng, shape, max(1, int(fill * math.prod(shape))))
    coords = np.stack(np.unravel_index(full, shape), axis=1)
    y = rng.standard_normal((full.shape[0], d))
    shift = rng.standard_normal(d) if shifted else None
    got = sorted_unfolding_grams(full, y, shape, shift, chunk=chunk)
    dense = np.zeros((*shape, d))
    dense[tuple(coords.T)] = y if shift is None else y - shift
    cols = [coords[:, i].astype(np.intp) for i in range(len(shape))]
    whole = _unfolding_grams(cols, y, shape, shift)
    for j in range(len(shape)):
        x = unfold(dense, j)
        np.testing.assert_allclose(got[j], x @ x.T, rtol=1e-12, atol=1e-12, err_msg=f"mode {j}")
        np.testing.assert_allclose(got[j], whole[j], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape", [(10, 10, 10, 10), (3, 1, 4), (2, 50, 3), (7,)])
@pytest.mark.parametrize("step", [1, 5, 64])
def test_column_runs_partition_the_rows_into_whole_columns(
    shape: tuple[int, ...], step: int
) -> None:
    """Every row once per mode; a column's entries in one yield; yields of at most `step`
    rows, or `step` + |U_j| - 1 where one prefix of the earlier modes is cut."""
    rng = np.random.default_rng(1)
    full = _sorted_entries(rng, shape, 700)
    for j, size in enumerate(shape):
        stride = math.prod(shape[j + 1 :])
        seen = np.zeros(full.shape[0], dtype=int)
        owner: dict[int, int] = {}
        for k, runs in enumerate(_column_runs(full, size, stride, step)):
            rows = np.concatenate([np.arange(a, b) for a, b in runs])
            assert 0 < rows.size <= step + size - 1
            seen[rows] += 1
            keys = (full[rows] // (size * stride)) * stride + full[rows] % stride
            for key in np.unique(keys).tolist():
                assert owner.setdefault(key, k) == k, f"mode {j}: column {key} split"
        np.testing.assert_array_equal(seen, 1)


def _problem(full: np.ndarray, shape: tuple[int, ...], seed: int = 0) -> _Problem:
    rng = np.random.default_rng(seed)
    coords = np.stack(np.unravel_index(full, shape), axis=1).astype(np.int64)
    y = rng.random((full.shape[0], 3))
    y /= y.sum(axis=1, keepdims=True)
    return _Problem(coords, y, rng.integers(1, 4, full.shape[0]).astype(float), shape, True, True)


def test_a_cut_sorted_problem_takes_the_runs_and_the_same_directions(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Pieces of 50 rows: sorted rows go through `sorted_unfolding_grams` (unsorted ones
    and uncut problems do not), with the uncut problem's SVD directions up to sign."""
    shape = (6, 5, 7, 4)
    full = _sorted_entries(np.random.default_rng(2), shape, 600)
    whole = _problem(full, shape)
    calls: list[int] = []
    real = grams_module.sorted_unfolding_grams

    def spy(*args: object, **kw: object) -> list[np.ndarray]:
        calls.append(1)
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(problem_module, "sorted_unfolding_grams", spy)
    want = [whole.svd_directions(j) for j in range(len(shape))]
    assert not calls
    monkeypatch.setattr(problem_module, "PIECE_ROWS", 50)
    cut = _problem(full, shape)
    assert len(cut.pieces) == 12
    np.testing.assert_array_equal(cut._sorted_index(), full)
    for j, w in enumerate(want):
        got = cut.svd_directions(j)
        np.testing.assert_allclose(np.abs(np.sum(got * w, axis=0)), 1.0, rtol=1e-9)
    assert calls == [1]
    # Unsorted (or repeated) rows: no sorted index, the whole-array Grams.
    shuffled = _problem(full[::-1].copy(), shape)
    assert shuffled._sorted_index() is None
    assert _problem(np.repeat(full, 2), shape)._sorted_index() is None
    shuffled.svd_directions(0)
    assert calls == [1]


def test_a_sorted_subset_of_a_cut_problem_is_the_regrouped_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Increasing rows skip the regrouping sort: the same arrays and pieces as through it."""
    monkeypatch.setattr(problem_module, "PIECE_ROWS", 40)
    shape = (6, 5, 7, 4)
    pb = _problem(_sorted_entries(np.random.default_rng(3), shape, 300), shape)
    rows = np.sort(np.random.default_rng(4).choice(pb.m, 170, replace=False))
    fast = pb.subset(rows)
    increasing = problem_module._increasing
    monkeypatch.setattr(problem_module, "_increasing", lambda r: False)
    slow = pb.subset(rows)
    for a, b in ((fast.idx, slow.idx), (fast.y, slow.y), (fast.c, slow.c)):
        np.testing.assert_array_equal(a, b)
    assert [p.m for p in fast.pieces] == [p.m for p in slow.pieces]
    for p, q in zip(fast.pieces, slow.pieces, strict=True):
        np.testing.assert_array_equal(p._parent[1], q._parent[1])  # type: ignore[index]
    assert increasing(rows)
    assert increasing(np.arange(5))
    assert not increasing(rows[::-1])
    assert not increasing(np.array([1, 1, 2]))
