"""Tests of tesseract_mb._dense_cp: exact dense-to-CP conversion.

Every reconstruction is checked with tensorly's ``cp_to_tensor`` (an independent reference
for the module's own chunked reconstruction) in the max norm, relative to ``max |T|``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import tensorly as tl
from hypothesis import given, settings
from hypothesis import strategies as st

import tesseract_mb
from tesseract_mb._dense_cp import DenseCP, cp_from_dense
from tesseract_mb.cp import DenseSizeError, cp_rank, cp_shape, to_dense

RTOL = 1e-12
KINDS = ("gaussian", "nonnegative", "generator")


# ---------------------------------------------------------------------------- helpers
def planted(shape: tuple[int, ...], rank: int, kind: str, seed: int) -> np.ndarray:
    """A dense tensor of CP rank ``rank`` (generic factors; Dirichlet weights).

    ``generator`` draws factors in [1 - 1/sqrt(n), 1] like ``tesseract_mb.mmdp``'s gates
    (n = order), which are nearly parallel: the hard case for simultaneous diagonalisation.
    """
    rng = np.random.default_rng(seed)
    if kind == "gaussian":
        factors = [rng.standard_normal((s, rank)) for s in shape]
    elif kind == "nonnegative":
        factors = [rng.random((s, rank)) for s in shape]
    else:
        low = 1.0 - 1.0 / math.sqrt(len(shape))
        factors = [low + (1.0 - low) * rng.random((s, rank)) for s in shape]
    return np.asarray(tl.cp_to_tensor((rng.dirichlet(np.ones(rank)), factors)))


def rel_max_error(res: DenseCP, t: np.ndarray) -> float:
    """``max |cp_to_tensor(res.cp) - t| / max |t|`` by tensorly (independent reference)."""
    rec = np.asarray(tl.cp_to_tensor(res.cp))
    assert rec.shape == t.shape, f"reconstruction shape {rec.shape} != {t.shape}"
    return float(np.max(np.abs(rec - t)) / np.max(np.abs(t)))


def check_result(res: DenseCP, t: np.ndarray, label: str) -> None:
    """The invariants every result satisfies, for any input."""
    assert isinstance(res, DenseCP), label
    assert cp_shape(res.cp) == t.shape, label
    assert res.rank == cp_rank(res.cp) == res.cp.weights.shape[0], label
    assert res.rank >= res.lower_bound >= 0, f"{label}: rank {res.rank} < {res.lower_bound}"
    assert res.method in ("rank1", "svd", "jennrich", "tucker"), label
    for i, f in enumerate(res.cp.factors):
        norms = np.linalg.norm(f, axis=0)
        unit = np.abs(norms - 1.0) <= 1e-12
        assert np.all(unit | (res.cp.weights == 0.0)), f"{label}: factor {i} norms {norms}"
    scale = float(np.max(np.abs(t)))
    err = rel_max_error(res, t) if scale > 0 else float(np.max(np.abs(to_dense(res.cp))))
    assert err <= RTOL, f"{label}: relative max error {err:.3g} > {RTOL:g}"
    independent = float(np.max(np.abs(np.asarray(tl.cp_to_tensor(res.cp)) - t)))
    assert res.max_error <= RTOL * max(scale, 1e-300), f"{label}: reported {res.max_error:.3g}"
    assert abs(res.max_error - independent) <= 1e-14 * max(scale, 1e-300), (
        f"{label}: reported max_error {res.max_error:.3g}, measured {independent:.3g}"
    )


# ---------------------------------------------------------------------------- planted CP
PLANTED_SHAPES = [
    (4, 5, 3),
    (6, 5, 2),
    (7, 4, 5),
    (3, 4, 5, 2),
    (5, 4, 4, 3),
    (3, 3, 3, 3, 2),
    (2, 3, 4, 2, 3),
]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("rank", [1, 2, 3, 4])
@pytest.mark.parametrize("shape", PLANTED_SHAPES, ids=str)
def test_planted_cp_recovered_at_its_rank(shape: tuple[int, ...], rank: int, kind: str) -> None:
    t = planted(shape, rank, kind, seed=100 * rank + len(shape))
    res = cp_from_dense(t)
    label = f"{kind} rank {rank} shape {shape}"
    check_result(res, t, label)
    assert res.rank == rank, f"{label}: found rank {res.rank} ({res.method})"
    assert res.lower_bound == rank, f"{label}: lower bound {res.lower_bound}"
    assert res.certified_minimal, label
    assert res.method == ("tucker" if rank == 1 else "jennrich"), f"{label}: {res.method}"


@pytest.mark.parametrize(
    ("shape", "rank"),
    [((3, 4, 8), 5), ((4, 4, 9), 6), ((3, 3, 2, 5), 5)],
    ids=str,
)
def test_rank_above_two_mode_sizes_uses_rank1_detection(shape: tuple[int, ...], rank: int) -> None:
    # Jennrich needs two super-modes of size >= rank; here only one exists.
    t = planted(shape, rank, "gaussian", seed=rank)
    res = cp_from_dense(t)
    check_result(res, t, f"shape {shape}")
    assert (res.rank, res.method, res.certified_minimal) == (rank, "jennrich", True), (
        f"shape {shape}: rank {res.rank} by {res.method}"
    )


@pytest.mark.parametrize(
    ("kind", "shape", "rank", "seed"),
    [
        ("generator", (3, 5, 6), 6, 5),
        ("generator", (4, 4, 4, 2), 6, 5),
        ("generator", (3, 4, 3, 2), 6, 14),
        ("generator", (3, 4, 8), 6, 7),
        ("nonnegative", (4, 4, 6), 6, 5),
        ("nonnegative", (4, 4, 9), 5, 5),
    ],
    ids=str,
)
def test_ill_conditioned_planted_tensors_need_the_polish(
    kind: str, shape: tuple[int, ...], rank: int, seed: int
) -> None:
    # Nearly parallel factors with a rank above two mode sizes: the algebraic start is off by
    # about 1e-11 and ALS crawls; these cases were found to need ALS, some Levenberg-Marquardt.
    t = planted(shape, rank, kind, seed)
    res = cp_from_dense(t)
    check_result(res, t, f"{kind} {shape} rank {rank}")
    assert res.rank == rank, f"{kind} {shape}: rank {res.rank} by {res.method}"
    assert res.certified_minimal


def test_larger_planted_tensor_and_higher_order() -> None:
    for shape, rank in [((20, 20, 50), 5), ((2,) * 9, 6), ((4, 3, 5, 2, 3, 2), 4)]:
        t = planted(shape, rank, "nonnegative", seed=7)
        res = cp_from_dense(t)
        check_result(res, t, f"shape {shape}")
        assert res.rank == rank, f"shape {shape}: rank {res.rank} by {res.method}"
        assert res.certified_minimal, f"shape {shape}"


# ---------------------------------------------------------------------------- generated models
MODEL_PARAMS = [  # (n_actions, n_states, reward_rank, transition_rank)
    (4, 2, 2, 2),
    (5, 3, 3, 3),
    (4, 1, 2, 2),
    (6, 4, 4, 3),
    (3, 2, 1, 1),
    (5, 2, 4, 4),
]


@pytest.mark.parametrize("structure", ["mixture", "independent"])
@pytest.mark.parametrize("n_agents", [1, 2, 3])
@pytest.mark.parametrize("params", MODEL_PARAMS, ids=str)
def test_generated_mmdp_tensors_convert_exactly(
    params: tuple[int, int, int, int], n_agents: int, structure: str
) -> None:
    u, ns, k1, k2 = params
    for seed in (0, 1):
        m = tesseract_mb.generate_mmdp(
            n_agents, u, ns, reward_rank=k1, transition_rank=k2, structure=structure, rng=seed
        )
        for s in range(ns):
            for kind, cp, stored in (
                ("R", m.reward(s), m.reward_weights.shape[1]),
                ("P", m.transition(s), m.transition_weights.shape[1]),
            ):
                t = to_dense(cp)
                label = f"{structure} n={n_agents} {params} seed={seed} {kind}({s})"
                res = cp_from_dense(t)
                check_result(res, t, label)
                assert res.rank <= stored, f"{label}: rank {res.rank} > {stored} ({res.method})"


def test_mixture_with_two_next_states_has_parallel_columns() -> None:
    # With |S| = 2 every zero-sum next-state column is a multiple of (1, -1): the pencil on
    # that mode has a repeated eigenvalue, handled by an eigenspace basis or another grouping.
    m = tesseract_mb.generate_mmdp(2, 5, 2, transition_rank=4, rng=3)
    t = to_dense(m.transition(0))
    res = cp_from_dense(t)
    check_result(res, t, "mixture |S|=2")
    assert res.rank == 4, f"rank {res.rank} by {res.method}"
    assert res.certified_minimal


# ---------------------------------------------------------------------------- orders 1 and 2
def test_order_one_is_one_normalised_component() -> None:
    v = np.array([3.0, -4.0, 0.0, 12.0])
    res = cp_from_dense(v)
    check_result(res, v, "vector")
    assert (res.rank, res.lower_bound, res.method) == (1, 1, "rank1")
    np.testing.assert_allclose(res.cp.weights, [13.0], rtol=1e-15)
    np.testing.assert_allclose(res.cp.factors[0][:, 0], v / 13.0, rtol=1e-15)


@pytest.mark.parametrize(("shape", "rank"), [((6, 4), 1), ((6, 4), 3), ((5, 9), 5), ((7, 7), 7)])
def test_order_two_is_the_truncated_svd(shape: tuple[int, int], rank: int) -> None:
    t = planted(shape, rank, "gaussian", seed=rank)
    res = cp_from_dense(t)
    check_result(res, t, f"matrix {shape}")
    assert res.method == "svd"
    assert res.rank == res.lower_bound == rank == np.linalg.matrix_rank(t)
    assert np.all(np.diff(res.cp.weights) <= 0), "singular values in decreasing order"


def test_size_one_modes_are_squeezed_and_restored() -> None:
    base = planted((4, 5, 3), 3, "gaussian", seed=0)
    t = base.reshape(4, 1, 5, 3, 1)
    res = cp_from_dense(t)
    check_result(res, t, "with size-1 modes")
    assert res.rank == 3
    assert res.certified_minimal
    assert [f.shape for f in res.cp.factors] == [(4, 3), (1, 3), (5, 3), (3, 3), (1, 3)]
    row = cp_from_dense(np.arange(1.0, 6.0).reshape(1, 5))  # effectively order 1
    assert (row.rank, row.method) == (1, "rank1")
    scalar = cp_from_dense(np.full((1, 1, 1), -2.5))
    check_result(scalar, np.full((1, 1, 1), -2.5), "scalar")
    assert scalar.rank == 1
    assert scalar.cp.weights[0] == -2.5


@pytest.mark.parametrize("shape", [(3,), (2, 3), (2, 3, 4), (1, 2, 1)], ids=str)
def test_zero_tensor_is_one_component_of_weight_zero(shape: tuple[int, ...]) -> None:
    t = np.zeros(shape)
    res = cp_from_dense(t)
    check_result(res, t, f"zeros {shape}")
    assert (res.rank, res.lower_bound, res.max_error) == (1, 0, 0.0)
    assert res.cp.weights.tolist() == [0.0]
    assert not res.certified_minimal
    assert np.all(np.asarray(tl.cp_to_tensor(res.cp)) == 0.0)


# ---------------------------------------------------------------------------- fallbacks
@pytest.mark.parametrize("shape", [(3, 4, 5), (4, 4, 4), (3, 2, 4, 3), (6, 2, 7)], ids=str)
def test_random_full_rank_tensor_falls_back_to_exact_tucker(shape: tuple[int, ...]) -> None:
    t = np.random.default_rng(11).standard_normal(shape)
    res = cp_from_dense(t)
    check_result(res, t, f"random {shape}")
    ranks = [min(s, math.prod(shape) // s) for s in shape]
    assert res.method == "tucker"
    assert res.rank == math.prod(ranks) // max(ranks), f"{shape}: rank {res.rank}"
    assert not res.certified_minimal


def test_max_rank_search_zero_goes_straight_to_tucker() -> None:
    t = planted((4, 5, 3), 2, "gaussian", seed=1)
    res = cp_from_dense(t, max_rank_search=0)
    check_result(res, t, "no search")
    assert res.method == "tucker"
    assert res.rank == 4  # multilinear ranks (2, 2, 2): prod / max
    assert res.lower_bound == 2


def test_rank_deficient_in_one_mode() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.standard_normal((4, 3)), rng.standard_normal((5, 3))
    # Mode 2 of rank 1: T = M (x) c with M of rank 3; every pencil eigenvalue is the same.
    c = np.tile(rng.standard_normal((6, 1)), (1, 3))
    t = np.asarray(tl.cp_to_tensor((np.ones(3), [a, b, c])))
    res = cp_from_dense(t)
    check_result(res, t, "mode rank 1")
    assert res.rank == 3, f"rank {res.rank} by {res.method}"
    assert res.certified_minimal
    # Mode 2 of rank 2 with three components (c_3 = c_1 + c_2): still CP rank 3.
    c2 = rng.standard_normal((6, 2))
    c = np.column_stack([c2, c2.sum(axis=1)])
    t = np.asarray(tl.cp_to_tensor((np.ones(3), [a, b, c])))
    res = cp_from_dense(t)
    check_result(res, t, "mode rank 2")
    assert np.linalg.matrix_rank(t.reshape(-1, 6)) == 2
    assert res.rank == 3, f"rank {res.rank} by {res.method}"
    assert res.certified_minimal


def test_rank_beyond_reach_is_exact_but_not_minimal() -> None:
    # Documented limitation: rank 4 in (3, 3, 3) exceeds every super-mode size.
    t = planted((3, 3, 3), 4, "gaussian", seed=2)
    res = cp_from_dense(t)
    check_result(res, t, "(3, 3, 3) rank 4")
    assert res.lower_bound == 3
    assert res.rank >= 4


def test_rtol_is_honoured() -> None:
    t = planted((5, 4, 6), 3, "nonnegative", seed=4)
    res = cp_from_dense(t, rtol=1e-8)
    assert res.max_error <= 1e-8 * np.abs(t).max()
    assert res.rank == 3


def test_integer_bool_and_list_inputs() -> None:
    t = np.arange(24).reshape(2, 3, 4) % 5
    for value in (t, t.tolist(), t.astype(np.int8)):
        res = cp_from_dense(value)
        check_result(res, t.astype(float), "integers")
    flags = np.eye(3, dtype=bool)
    res = cp_from_dense(flags)
    check_result(res, flags.astype(float), "bool")
    assert res.rank == 3


# ---------------------------------------------------------------------------- errors
def test_non_finite_input_names_the_parameter() -> None:
    t = np.ones((2, 3))
    t[1, 2] = np.nan
    msg = "The 'rewards' parameter of cp_from_dense must be finite; it contains NaN or infinity."
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        cp_from_dense(t, name="rewards")
    t[1, 2] = -np.inf
    with pytest.raises(ValueError, match="'tensor' parameter of cp_from_dense must be finite"):
        cp_from_dense(t)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (np.float64(3.0), "order >= 1. Got a 0-d array"),
        (np.zeros((3, 0, 2)), r"every mode of size >= 1. Got shape \(3, 0, 2\)"),
    ],
)
def test_bad_shapes_raise_value_error(value: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        cp_from_dense(value)


@pytest.mark.parametrize(
    "value",
    [
        np.array([1.0, None]),
        np.array(["a", "b"]),
        np.ones(3) * 1j,
        [[1.0, 2.0], [3.0]],
        "abc",
    ],
    ids=["object", "string", "complex", "ragged", "str"],
)
def test_non_numeric_input_raises_type_error(value: object) -> None:
    with pytest.raises(TypeError, match="'P' parameter of cp_from_dense must be a real numeric"):
        cp_from_dense(value, name="P")  # type: ignore[arg-type]


def test_size_guard_runs_before_any_work() -> None:
    with pytest.raises(DenseSizeError, match="max_entries=999"):
        cp_from_dense(np.ones((10, 10, 10)), max_entries=999)
    # A NaN beyond the limit still reports the size: the guard comes first.
    with pytest.raises(DenseSizeError):
        cp_from_dense(np.full((10, 10, 10), np.nan), max_entries=999)
    assert cp_from_dense(np.ones((10, 10, 10)), max_entries=1000).rank == 1
    assert cp_from_dense(np.ones((10, 10, 10)), max_entries=None).rank == 1  # package default


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"rtol": 0.0}, ValueError, r"'rtol' parameter of cp_from_dense must be a finite float"),
        ({"rtol": 1.5}, ValueError, "'rtol'"),
        ({"rtol": "1e-9"}, TypeError, "'rtol'"),
        ({"max_entries": 0}, ValueError, "'max_entries'"),
        ({"max_rank_search": -1}, ValueError, "'max_rank_search'"),
        ({"max_rank_search": 2.0}, TypeError, "'max_rank_search'"),
        ({"name": 3}, TypeError, "'name'"),
    ],
)
def test_bad_parameters(kwargs: dict[str, object], exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        cp_from_dense(np.ones((2, 2, 2)), **kwargs)  # type: ignore[arg-type]


def test_result_is_frozen() -> None:
    res = cp_from_dense(np.ones((2, 3)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.rank = 5  # type: ignore[misc]


# ---------------------------------------------------------------------------- determinism
@pytest.mark.parametrize(
    "t",
    [
        planted((4, 5, 3), 3, "generator", seed=0),
        planted((3, 4, 8), 5, "gaussian", seed=5),
        np.random.default_rng(0).standard_normal((3, 4, 5)),
        to_dense(tesseract_mb.generate_mmdp(3, 4, 2, rng=0).transition(1)),
    ],
    ids=["jennrich", "rank1-detection", "tucker", "mmdp"],
)
def test_same_input_gives_identical_output(t: np.ndarray) -> None:
    a, b = cp_from_dense(t), cp_from_dense(t.copy())
    assert (a.rank, a.lower_bound, a.method, a.max_error) == (
        b.rank,
        b.lower_bound,
        b.method,
        b.max_error,
    )
    assert np.array_equal(a.cp.weights, b.cp.weights)
    for fa, fb in zip(a.cp.factors, b.cp.factors, strict=True):
        assert np.array_equal(fa, fb)


# ---------------------------------------------------------------------------- property
@settings(max_examples=50, deadline=None, derandomize=True)
@given(
    sizes=st.lists(st.integers(2, 5), min_size=3, max_size=4),
    rank_frac=st.floats(0.0, 1.0),
    kind=st.sampled_from(KINDS),
    seed=st.integers(0, 2**32 - 1),
)
def test_planted_cp_property(sizes: list[int], rank_frac: float, kind: str, seed: int) -> None:
    shape = tuple(sizes)
    # Ranks up to the second largest mode size, where a simultaneous diagonalisation applies.
    top = sorted(shape)[-2]
    rank = 1 + min(int(rank_frac * top), top - 1)
    t = planted(shape, rank, kind, seed)
    res = cp_from_dense(t)
    label = f"{kind} rank {rank} shape {shape} seed {seed}"
    check_result(res, t, label)
    assert res.lower_bound <= rank, f"{label}: lower bound {res.lower_bound} > planted rank"
    assert res.rank <= rank, f"{label}: rank {res.rank} > planted ({res.method})"
