"""Tests of tesseract_mb.cp against dense numpy references on small shapes."""

from __future__ import annotations

import math
import string

import numpy as np
import pytest
import tensorly as tl
from hypothesis import given, settings
from hypothesis import strategies as st

from tesseract_mb.cp import (
    DEFAULT_MAX_DENSE,
    CPTensor,
    DenseSizeError,
    as_cp,
    check_dense_size,
    concatenate,
    contract,
    cp_rank,
    cp_shape,
    distance,
    evaluate,
    evaluate_fibers,
    inner,
    inner_rank1,
    make_cp,
    max_entry,
    norm,
    random_cp,
    relative_error,
    scale,
    to_dense,
)

# Rounding in a Gram-matrix sum is bounded by eps times the sum of the absolute values of its
# terms, which is at most the product of the two tensors' component scales (see _scale).
RTOL = 1e-9
# Distances are square roots of a difference of squares: their absolute accuracy is about
# sqrt(eps) times the norms (documented in cp.distance), so they get a looser bound.
DIST_RTOL = 1e-7


# ---------------------------------------------------------------------------- helpers
def dense_ref(cp: CPTensor) -> np.ndarray:
    """The full tensor by one einsum, independent of tensorly and of cp.to_dense."""
    weights, factors = cp
    letters = string.ascii_lowercase[: len(factors)]
    spec = ",".join(f"{c}z" for c in letters)
    return np.einsum(f"z,{spec}->{letters}", weights, *factors)


def dense_rank1_inner(dense: np.ndarray, vectors) -> float:
    """``<dense, v_1 (x) ... (x) v_n>`` by contracting the leading mode n times."""
    out = dense
    for v in vectors:
        out = np.tensordot(out, v, axes=([0], [0]))
    return float(out)


def rand_cp(shape, rank, seed, *, weights=True):
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(rank) if weights else None
    return make_cp(w, [rng.standard_normal((s, rank)) for s in shape])


def _scale(cp: CPTensor) -> float:
    """``sum_r |w_r| prod_i ||a_{r,i}||``, an upper bound on the norm and on rounding scales."""
    weights, factors = cp
    comp = np.abs(weights).copy()
    for f in factors:
        comp *= np.linalg.norm(f, axis=0)
    return float(comp.sum())


def assert_close(got, want, scale_, rtol=RTOL, what="value"):
    tol = rtol * scale_ + 1e-300
    assert abs(got - want) <= tol, f"{what}: got {got!r}, want {want!r} (tol {tol:.3g})"


# ---------------------------------------------------------------------------- strategies
shapes = st.integers(1, 4).flatmap(lambda n: st.tuples(*[st.integers(1, 5)] * n))
seeds = st.integers(0, 2**32 - 1)
ranks = st.integers(1, 4)
scalars = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)


@st.composite
def cp_family(draw, count: int):
    """``count`` random CP tensors sharing one shape, each with its own rank and weights."""
    shape = draw(shapes)
    return [rand_cp(shape, draw(ranks), draw(seeds)) for _ in range(count)]


PROPERTY = settings(max_examples=200, deadline=None)


# ---------------------------------------------------------------------------- validation
def test_as_cp_accepts_pair_and_cptensor_and_converts_to_float():
    f0 = np.array([[1, 2], [3, 4], [5, 6]])  # integers
    f1 = np.array([[1.0, 0.5], [2.0, -1.0]])
    cp = as_cp(([2, 3], [f0, f1]))
    assert cp.weights.dtype == np.float64
    assert cp.factors[0].dtype == np.float64
    np.testing.assert_array_equal(cp.factors[0], f0.astype(float))
    again = as_cp(cp)
    np.testing.assert_array_equal(dense_ref(again), dense_ref(cp))
    np.testing.assert_allclose(
        dense_ref(cp), 2 * np.outer(f0[:, 0], f1[:, 0]) + 3 * np.outer(f0[:, 1], f1[:, 1])
    )


def test_make_cp_none_weights_are_ones():
    f = [np.arange(6.0).reshape(3, 2), np.ones((4, 2))]
    cp = make_cp(None, f)
    np.testing.assert_array_equal(cp.weights, np.ones(2))
    np.testing.assert_allclose(dense_ref(cp), np.outer(f[0].sum(axis=1), np.ones(4)))


@pytest.mark.parametrize("bad", [5, None, "x", (1, 2, 3)])
def test_as_cp_rejects_non_pairs(bad):
    with pytest.raises(TypeError, match=r"must be a CPTensor or a \(weights, factors\) pair"):
        as_cp(bad)


@pytest.mark.parametrize("factors", [[], np.ones((2, 3, 1)), 7])
def test_as_cp_rejects_bad_factor_containers(factors):
    with pytest.raises(TypeError, match="factors of 'cp' must be a non-empty list"):
        as_cp((None, factors))


def test_as_cp_rejects_non_2d_factor():
    with pytest.raises(ValueError, match=r"factors\[1\] of 'cp' must be a 2-d.*Got shape \(3,\)"):
        make_cp(None, [np.ones((2, 1)), np.ones(3)])


@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf])
def test_as_cp_rejects_non_finite_factor(bad_value):
    f = np.ones((3, 2))
    f[1, 1] = bad_value
    with pytest.raises(ValueError, match=r"factors\[1\] of 'cp' contains NaN or infinity"):
        make_cp(None, [np.ones((2, 2)), f])


def test_as_cp_rejects_mismatched_ranks():
    with pytest.raises(ValueError, match=r"factors\[0\] has 2, factors\[2\] has 3"):
        make_cp(None, [np.ones((2, 2)), np.ones((4, 2)), np.ones((3, 3))])


def test_as_cp_rejects_empty_mode():
    with pytest.raises(ValueError, match=r"factors\[1\] of 'cp' has an empty mode"):
        make_cp(None, [np.ones((2, 2)), np.ones((0, 2))])


@pytest.mark.parametrize("weights", [np.ones(3), np.ones((2, 1)), 1.0])
def test_as_cp_rejects_wrong_weights_shape(weights):
    with pytest.raises(ValueError, match=r"weights of 'cp' must have shape \(2,\)"):
        make_cp(weights, [np.ones((2, 2)), np.ones((4, 2))])


def test_as_cp_rejects_non_finite_weights():
    with pytest.raises(ValueError, match="weights of 'cp' contain NaN or infinity"):
        make_cp([1.0, np.nan], [np.ones((2, 2)), np.ones((4, 2))])


def test_messages_name_the_parameter():
    with pytest.raises(ValueError, match="'reward'"):
        make_cp([1.0], [np.ones((2, 2))], name="reward")
    good = rand_cp((2, 3), 2, 0)
    with pytest.raises(ValueError, match=r"factors\[0\] of 'b'"):
        inner(good, (None, [np.full((2, 1), np.nan), np.ones((3, 1))]))


def test_cp_shape_and_rank():
    cp = rand_cp((4, 1, 3, 2), 3, 1)
    assert cp_shape(cp) == (4, 1, 3, 2)
    assert cp_rank(cp) == 3
    assert cp_shape(cp) == dense_ref(cp).shape


# ---------------------------------------------------------------------------- algebra
@pytest.mark.parametrize("seed", range(4))
def test_inner_rank1_matches_dense(seed):
    shape = (3, 4, 2)
    cp = rand_cp(shape, 3, seed)
    rng = np.random.default_rng(100 + seed)
    vs = [rng.standard_normal(s) for s in shape]
    want = dense_rank1_inner(dense_ref(cp), vs)
    assert_close(inner_rank1(cp, vs), want, _scale(cp) * math.prod(map(np.linalg.norm, vs)))


def test_inner_rank1_validates_vectors():
    cp = rand_cp((3, 4), 2, 0)
    with pytest.raises(ValueError, match=r"one vector per mode \(2\)\. Got 3"):
        inner_rank1(cp, [np.ones(3), np.ones(4), np.ones(1)])
    with pytest.raises(ValueError, match=r"vectors\[1\] must have shape \(4,\).*Got shape \(3,\)"):
        inner_rank1(cp, [np.ones(3), np.ones(3)])


def test_inner_rank1_does_not_mutate_weights():
    cp = rand_cp((3, 4), 2, 0)
    w = cp.weights.copy()
    inner_rank1(cp, [np.full(3, 2.0), np.full(4, 3.0)])
    np.testing.assert_array_equal(cp.weights, w)


@pytest.mark.parametrize(
    ("shape", "ka", "kb"), [((5,), 2, 3), ((3, 4), 1, 4), ((2, 3, 4, 2), 3, 2)]
)
def test_inner_norm_distance_match_dense(shape, ka, kb):
    a, b = rand_cp(shape, ka, 1), rand_cp(shape, kb, 2)
    da, db = dense_ref(a), dense_ref(b)
    sa, sb = _scale(a), _scale(b)
    assert_close(inner(a, b), float(np.sum(da * db)), sa * sb, what="inner")
    assert_close(norm(a), float(np.linalg.norm(da)), sa, what="norm")
    assert_close(distance(a, b), float(np.linalg.norm(da - db)), sa + sb, DIST_RTOL, "distance")
    want_rel = np.linalg.norm(da - db) / np.linalg.norm(db)
    assert_close(relative_error(a, b), want_rel, (sa + sb) / np.linalg.norm(db), DIST_RTOL)


def test_inner_and_distance_reject_different_shapes():
    a, b = rand_cp((3, 4), 2, 0), rand_cp((4, 3), 2, 1)
    with pytest.raises(ValueError, match=r"different shapes: \(3, 4\) and \(4, 3\)"):
        inner(a, b)
    with pytest.raises(ValueError, match="different shapes"):
        distance(a, b)
    with pytest.raises(ValueError, match="different shapes"):
        distance(a, rand_cp((3, 4, 1), 2, 1))


def test_norm_of_zero_tensor_is_zero_and_relative_error_edge_cases():
    zero = make_cp([0.0, 0.0], [np.ones((3, 2)), np.ones((2, 2))])
    nonzero = rand_cp((3, 2), 2, 5)
    assert norm(zero) == 0.0
    assert distance(zero, zero) == 0.0
    assert relative_error(zero, zero) == 0.0
    assert relative_error(nonzero, zero) == math.inf
    assert_close(relative_error(zero, nonzero), 1.0, 1.0, DIST_RTOL)


def test_relative_error_of_scaled_truth():
    truth = rand_cp((3, 4, 2), 3, 9)
    assert_close(relative_error(scale(truth, 1.25), truth), 0.25, 1.25, DIST_RTOL)


def test_concatenate_is_the_sum():
    shape = (3, 2, 4)
    parts = [rand_cp(shape, k, 10 + k) for k in (1, 2, 4)]
    before = [(p.weights.copy(), [f.copy() for f in p.factors]) for p in parts]
    total = concatenate(*parts)
    assert cp_rank(total) == 7
    assert cp_shape(total) == shape
    want = sum(dense_ref(p) for p in parts)
    np.testing.assert_allclose(dense_ref(total), want, rtol=1e-12, atol=1e-12)
    for p, (w, fs) in zip(parts, before, strict=True):
        np.testing.assert_array_equal(p.weights, w)
        for f, g in zip(p.factors, fs, strict=True):
            np.testing.assert_array_equal(f, g)
    single = concatenate(parts[0])
    np.testing.assert_array_equal(dense_ref(single), dense_ref(parts[0]))


def test_concatenate_errors():
    with pytest.raises(ValueError, match="at least one CP tensor"):
        concatenate()
    with pytest.raises(ValueError, match="different shapes"):
        concatenate(rand_cp((3, 2), 1, 0), rand_cp((3, 3), 1, 1))
    with pytest.raises(ValueError, match=r"'cps\[1\]'"):
        concatenate(rand_cp((3, 2), 1, 0), (None, [np.ones((3, 1)), np.full((2, 1), np.inf)]))


@pytest.mark.parametrize("c", [2.5, -1.0, 0.0])
def test_scale_matches_dense_and_copies(c):
    cp = rand_cp((3, 4), 2, 3)
    out = scale(cp, c)
    np.testing.assert_allclose(dense_ref(out), c * dense_ref(cp), rtol=1e-12, atol=1e-15)
    out.factors[0][:] = 99.0
    assert not np.any(cp.factors[0] == 99.0), "scale must not share factors with its input"


@pytest.mark.parametrize("c", [np.nan, np.inf, -np.inf])
def test_scale_rejects_non_finite(c):
    with pytest.raises(ValueError, match="The 'c' parameter of scale must be a finite float"):
        scale(rand_cp((2, 2), 1, 0), c)


@pytest.mark.parametrize("mode", [0, 1, 2, 3, -1, -2, -3, -4])
def test_contract_matches_dense(mode):
    shape = (3, 2, 4, 5)
    cp = rand_cp(shape, 3, 4)
    before = [f.copy() for f in cp.factors]
    v = np.random.default_rng(5).standard_normal(shape[mode])
    out = contract(cp, mode, v)
    want = np.tensordot(dense_ref(cp), v, axes=([mode % 4], [0]))
    assert cp_rank(out) == 3
    assert cp_shape(out) == want.shape
    np.testing.assert_allclose(dense_ref(out), want, rtol=1e-10, atol=1e-12)
    for f, g in zip(cp.factors, before, strict=True):
        np.testing.assert_array_equal(f, g)


def test_contract_order_one_returns_float():
    cp = rand_cp((6,), 3, 7)
    v = np.random.default_rng(8).standard_normal(6)
    out = contract(cp, 0, v)
    assert isinstance(out, float)
    assert_close(out, float(dense_ref(cp) @ v), _scale(cp) * np.linalg.norm(v))
    assert contract(cp, -1, v) == out


def test_contract_validation():
    cp = rand_cp((3, 4), 2, 0)
    with pytest.raises(ValueError, match=r"'mode' parameter must be an int in \[-2, 1\]"):
        contract(cp, 2, np.ones(3))
    with pytest.raises(ValueError, match="'mode' parameter"):
        contract(cp, -3, np.ones(3))
    with pytest.raises(TypeError, match="'mode' parameter"):
        contract(cp, 1.0, np.ones(4))
    with pytest.raises(ValueError, match=r"shape \(4,\) to contract mode 1\. Got shape \(3,\)"):
        contract(cp, -1, np.ones(3))


# ---------------------------------------------------------------------------- evaluation
def test_evaluate_every_entry_matches_dense():
    shape = (3, 4, 2)
    cp = rand_cp(shape, 3, 11)
    idx = np.array(list(np.ndindex(*shape)))
    got = evaluate(cp, idx)
    np.testing.assert_allclose(got, dense_ref(cp)[tuple(idx.T)], rtol=1e-12, atol=1e-14)
    # a single index given as a flat row
    np.testing.assert_allclose(evaluate(cp, [2, 1, 0]), [dense_ref(cp)[2, 1, 0]], rtol=1e-12)
    assert evaluate(cp, np.zeros((0, 3), dtype=int)).shape == (0,)


def test_evaluate_validation():
    cp = rand_cp((3, 4, 2), 2, 0)
    with pytest.raises(ValueError, match=r"Column 1 of 'indices' \(mode 1\) must lie in \[0, 3\]"):
        evaluate(cp, [[0, 4, 0]])
    with pytest.raises(ValueError, match=r"Column 0 .* Got values in \[-1, 2\]"):
        evaluate(cp, [[-1, 0, 0], [2, 0, 0]])
    with pytest.raises(ValueError, match=r"shape \(N, 3\)\. Got shape \(2, 2\)"):
        evaluate(cp, [[0, 0], [1, 1]])
    with pytest.raises(TypeError, match="must hold integers"):
        evaluate(cp, [[0.0, 1.0, 0.0]])


@pytest.mark.parametrize("mode", [0, 1, 2, -1, -2, -3])
def test_evaluate_fibers_matches_dense(mode):
    shape = (3, 4, 2)
    cp = rand_cp(shape, 3, 12)
    m = mode % 3
    others = [s for i, s in enumerate(shape) if i != m]
    idx = np.array(list(np.ndindex(*others)))
    got = evaluate_fibers(cp, idx, mode=mode)
    want = np.moveaxis(dense_ref(cp), m, -1)[tuple(idx.T)]
    assert got.shape == (len(idx), shape[m])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_evaluate_fibers_default_is_last_mode_and_validates():
    cp = rand_cp((3, 4, 5), 2, 13)
    np.testing.assert_allclose(
        evaluate_fibers(cp, [[2, 3]]), dense_ref(cp)[2, 3][None, :], rtol=1e-12
    )
    with pytest.raises(ValueError, match=r"Column 0 of 'indices' \(mode 1\) must lie in \[0, 3\]"):
        evaluate_fibers(cp, [[4, 0]], mode=0)
    with pytest.raises(ValueError, match="'mode' parameter"):
        evaluate_fibers(cp, [[0, 0]], mode=3)


# ---------------------------------------------------------------------------- dense guard
def test_to_dense_matches_reference():
    cp = rand_cp((2, 3, 4), 3, 14)
    np.testing.assert_allclose(to_dense(cp), dense_ref(cp), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(to_dense(cp), tl.cp_to_tensor(cp), rtol=1e-12, atol=1e-14)
    assert to_dense(cp, max_entries=24).shape == (2, 3, 4)  # the limit itself is allowed


def test_check_dense_size_guard():
    assert check_dense_size((2, 3, 4)) == 24
    assert check_dense_size((10,) * 7) == DEFAULT_MAX_DENSE
    assert check_dense_size((5, 5), max_entries=25) == 25
    with pytest.raises(DenseSizeError, match=r"shape \(5, 5\) \(25 entries > max_entries=24\)"):
        check_dense_size((5, 5), max_entries=24)
    with pytest.raises(DenseSizeError, match=r"widget of shape \(10, 10, 10, 10, 10, 10, 10, 10\)"):
        check_dense_size((10,) * 8, what="widget")
    with pytest.raises(ValueError, match=r"1e\+20 entries"):  # DenseSizeError is a ValueError
        check_dense_size((10,) * 20)


def test_to_dense_refuses_large_tensors():
    big = rand_cp((10,) * 8, 2, 0)  # 10^8 entries, above the default limit of 10^7
    with pytest.raises(DenseSizeError, match=r"CP tensor of shape \(10, 10, 10, 10, 10, 10, 10"):
        to_dense(big)
    with pytest.raises(DenseSizeError, match=r"24 entries > max_entries=23"):
        to_dense(rand_cp((2, 3, 4), 1, 0), max_entries=23)


# ---------------------------------------------------------------------------- max_entry
@pytest.mark.parametrize("shape", [(7,), (3, 4), (2, 3, 4), (5, 2, 3, 2), (1, 3, 1, 2), (2, 2, 2)])
@pytest.mark.parametrize("chunk", [1, 4, 2**20])
@pytest.mark.parametrize("seed", [0, 1])
def test_max_entry_matches_dense_argmax(shape, chunk, seed):
    cp = rand_cp(shape, 3, 50 + seed)
    dense = dense_ref(cp)
    value, idx = max_entry(cp, chunk=chunk)
    want = np.unravel_index(int(np.argmax(dense)), shape)
    assert idx == tuple(int(i) for i in want), f"index {idx}, dense argmax {want}"
    assert_close(value, float(dense.max()), _scale(cp), what="max")
    assert all(isinstance(i, int) for i in idx)


@pytest.mark.parametrize("planted", [(0, 0, 0, 0), (2, 1, 3, 0), (1, 2, 0, 4), (2, 2, 3, 4)])
@pytest.mark.parametrize("chunk", [4, 7, 2**20])
def test_max_entry_finds_a_planted_spike(planted, chunk):
    shape = (3, 3, 4, 5)
    noise = scale(rand_cp(shape, 2, 0), 0.01)
    spike = make_cp([5.0], [np.eye(s)[:, [p]] for s, p in zip(shape, planted, strict=True)])
    cp = concatenate(noise, spike)
    value, idx = max_entry(cp, chunk=chunk)
    assert idx == planted
    assert_close(value, float(dense_ref(cp)[planted]), 10.0)


@pytest.mark.parametrize("chunk", [1, 4, 2**20])
@pytest.mark.parametrize("first_higher", [False, True])
def test_max_entry_separates_near_ties(chunk, first_higher):
    # two spikes 1e-9 apart, in different head and tail positions: only exact comparisons work
    shape = (3, 4, 5)
    early, late = (0, 1, 0), (2, 3, 4)
    heights = (5.0 + 1e-9, 5.0) if first_higher else (5.0, 5.0 + 1e-9)
    spikes = [
        make_cp([h], [np.eye(s)[:, [p]] for s, p in zip(shape, loc, strict=True)])
        for h, loc in zip(heights, (early, late), strict=True)
    ]
    value, idx = max_entry(concatenate(*spikes), chunk=chunk)
    assert idx == (early if first_higher else late)
    assert value == max(heights)


def test_max_entry_of_negative_tensor():
    cp = make_cp([-1.0], [np.full((3, 1), 2.0), np.arange(1.0, 5.0)[:, None]])
    value, idx = max_entry(cp, chunk=2)
    assert (value, idx) == (-2.0, (0, 0))


def test_max_entry_guard():
    with pytest.raises(DenseSizeError, match=r"exhaustive max.*24 entries > max_entries=23"):
        max_entry(rand_cp((2, 3, 4), 1, 0), max_entries=23)


# ---------------------------------------------------------------------------- random_cp
def test_random_cp_is_deterministic_per_seed():
    a = random_cp((3, 4, 2), 3, rng=np.random.default_rng(7))
    b = random_cp((3, 4, 2), 3, rng=np.random.default_rng(7))
    c = random_cp((3, 4, 2), 3, rng=np.random.default_rng(8))
    assert cp_shape(a) == (3, 4, 2)
    assert cp_rank(a) == 3
    np.testing.assert_array_equal(a.weights, np.ones(3))
    for fa, fb, fc in zip(a.factors, b.factors, c.factors, strict=True):
        np.testing.assert_array_equal(fa, fb)
        assert not np.array_equal(fa, fc)


def test_random_cp_advances_the_generator():
    rng = np.random.default_rng(3)
    a = random_cp((4, 4), 2, rng=rng)
    b = random_cp((4, 4), 2, rng=rng)
    assert not np.array_equal(a.factors[0], b.factors[0])


def test_random_cp_nonnegative_and_gaussian():
    nn = random_cp((50, 40), 3, rng=np.random.default_rng(0), nonnegative=True)
    assert all(np.all((f >= 0) & (f < 1)) for f in nn.factors)
    g = random_cp((50, 40), 3, rng=np.random.default_rng(0))
    assert any(np.any(f < 0) for f in g.factors)


def test_random_cp_validation():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"'rank' parameter of random_cp must be an int in \[1"):
        random_cp((3, 3), 0, rng=rng)
    with pytest.raises(TypeError, match="'rank' parameter of random_cp"):
        random_cp((3, 3), 2.0, rng=rng)
    with pytest.raises(ValueError, match="'shape' parameter of random_cp.*Got 0"):
        random_cp((3, 0), 2, rng=rng)


# ---------------------------------------------------------------------------- properties
@PROPERTY
@given(cps=cp_family(3), c=scalars)
def test_inner_is_bilinear(cps, c):
    a, b, d = cps
    sa, sb, sd = map(_scale, cps)
    lhs = inner(concatenate(a, b), d)
    assert_close(lhs, inner(a, d) + inner(b, d), 2 * (sa + sb) * sd, what="additivity")
    assert_close(inner(scale(a, c), b), c * inner(a, b), 2 * abs(c) * sa * sb, what="homogeneity")
    assert_close(inner(a, scale(b, c)), c * inner(a, b), 2 * abs(c) * sa * sb, what="right")


@PROPERTY
@given(cps=cp_family(2))
def test_inner_is_symmetric_and_norm_squared(cps):
    a, b = cps
    sa, sb = _scale(a), _scale(b)
    assert_close(inner(a, b), inner(b, a), sa * sb, what="symmetry")
    assert_close(norm(a) ** 2, inner(a, a), sa * sa, what="norm^2")
    assert inner(a, a) >= -RTOL * sa * sa
    assert_close(norm(a), float(np.linalg.norm(dense_ref(a))), sa, what="dense norm")


@PROPERTY
@given(cps=cp_family(3))
def test_distance_is_a_metric(cps):
    a, b, c = cps
    sa, sb, sc = map(_scale, cps)
    assert distance(a, a) <= DIST_RTOL * sa
    assert_close(distance(a, b), distance(b, a), sa + sb, DIST_RTOL, "symmetry")
    slack = DIST_RTOL * (sa + sb + sc)
    assert distance(a, c) <= distance(a, b) + distance(b, c) + slack


@PROPERTY
@given(cps=cp_family(2), c=scalars)
def test_distance_equals_dense_norm_of_difference(cps, c):
    a, b = cps
    sa, sb = _scale(a), _scale(b)
    want = float(np.linalg.norm(dense_ref(a) - dense_ref(b)))
    assert_close(distance(a, b), want, sa + sb, DIST_RTOL, "distance")
    # ||a - c a|| = |1 - c| ||a||
    assert_close(distance(a, scale(a, c)), abs(1 - c) * norm(a), (1 + abs(c)) * sa, DIST_RTOL)


@PROPERTY
@given(cps=cp_family(1), seed=seeds, mode=st.integers(-4, 3))
def test_contract_then_inner_rank1(cps, seed, mode):
    (cp,) = cps
    order = len(cp.factors)
    mode = mode % order  # every valid mode, reached from negative values too
    rng = np.random.default_rng(seed)
    vs = [rng.standard_normal(s) for s in cp_shape(cp)]
    full = inner_rank1(cp, vs)
    sc = _scale(cp) * math.prod(float(np.linalg.norm(v)) for v in vs)
    dense = dense_ref(cp)
    assert_close(full, dense_rank1_inner(dense, vs), sc, what="dense rank-1 inner")
    out = contract(cp, mode - order, vs[mode])
    if order == 1:
        assert isinstance(out, float)
        assert_close(out, full, sc, what="order-1 contraction")
        return
    rest = [v for i, v in enumerate(vs) if i != mode]
    assert_close(inner_rank1(out, rest), full, sc, what="contract then inner_rank1")
    want = np.tensordot(dense, vs[mode], axes=([mode], [0]))
    scale_c = _scale(cp) * float(np.linalg.norm(vs[mode]))
    np.testing.assert_allclose(dense_ref(out), want, rtol=0, atol=RTOL * scale_c + 1e-300)


@PROPERTY
@given(cps=cp_family(1), seed=seeds, n=st.integers(1, 8))
def test_evaluate_equals_dense(cps, seed, n):
    (cp,) = cps
    shape = cp_shape(cp)
    rng = np.random.default_rng(seed)
    idx = np.stack([rng.integers(0, s, size=n) for s in shape], axis=1)
    dense = dense_ref(cp)
    np.testing.assert_allclose(
        evaluate(cp, idx), dense[tuple(idx.T)], rtol=0, atol=RTOL * _scale(cp) + 1e-300
    )
    np.testing.assert_allclose(to_dense(cp), dense, rtol=0, atol=RTOL * _scale(cp) + 1e-300)
    if len(shape) > 1:
        fib = evaluate_fibers(cp, idx[:, :-1])
        np.testing.assert_allclose(
            fib, dense[tuple(idx[:, :-1].T)], rtol=0, atol=RTOL * _scale(cp) + 1e-300
        )
