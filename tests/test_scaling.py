"""Theorem 2's sample scaling, measured (``scaling``).

Exact recovery of planted exponents by :func:`fit_exponent` (with censoring), the reference
exponents of a sweep in both axis conventions, the grid and seeding contracts of
:func:`samples_to_accuracy`, and one small measurement (n = 3, |U| = 4, k = 2): ALS reaches a
relative error of 0.1 with fewer samples than the tabular estimate, which needs of the order
of 100 |U|^n (measured, rng=0, 3 seeds, doubling grid: ALS 2560 = 128 D, tabular 8192 =
128 |U|^n).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import tesseract_mb.scaling as scaling
from tesseract_mb import MMDP, generate_mmdp
from tesseract_mb.estimators.model import degrees_of_freedom
from tesseract_mb.scaling import (
    ExponentFit,
    SamplesNeeded,
    default_max_samples,
    default_start,
    fit_exponent,
    samples_grid,
    samples_to_accuracy,
    scaling_sweep,
)


# ---------------------------------------------------------------------- fit_exponent
@pytest.mark.parametrize(("a", "c"), [(0.5, 3.0), (1.5, 7.0), (3.0, 0.25)])
def test_fit_exponent_recovers_planted_power_law(a: float, c: float) -> None:
    x = np.array([3.0, 4.0, 5.0, 6.0])
    fit = fit_exponent(x, list(c * x**a))
    assert fit.exponent == pytest.approx(a, abs=1e-10), f"slope {fit.exponent} != planted {a}"
    assert fit.intercept == pytest.approx(math.log(c), abs=1e-10)
    assert (fit.n_points, fit.censored) == (4, 0)


def test_fit_exponent_linear_axis_gives_exponent_per_agent() -> None:
    # N = 5 |U|^(c n) at |U| = 4, n = 2..5: with x = n log|U|, the slope is c itself.
    u, c = 4, 0.5
    n = np.arange(2, 6)
    fit = fit_exponent(n * math.log(u), list(5.0 * float(u) ** (c * n)), log_x=False)
    assert fit.exponent == pytest.approx(c, abs=1e-10)
    assert fit.intercept == pytest.approx(math.log(5.0), abs=1e-10)
    # The same numbers read as a power of x would not give c: the convention matters.
    assert abs(fit_exponent(n * math.log(u), list(5.0 * float(u) ** (c * n))).exponent - c) > 0.1


def test_fit_exponent_integer_needed_is_exact() -> None:
    fit = fit_exponent([2, 4, 8], [12, 48, 192])
    assert isinstance(fit, ExponentFit)
    assert fit.exponent == pytest.approx(2.0, abs=1e-12)
    assert fit.intercept == pytest.approx(math.log(3), abs=1e-12)


def test_fit_exponent_leaves_censored_points_out() -> None:
    x = [2, 3, 4, 5, 6]
    full = [3 * v**2 for v in x]
    censored = [full[0], None, full[2], full[3], None]
    fit = fit_exponent(x, censored)
    assert (fit.n_points, fit.censored) == (3, 2)
    assert fit.exponent == pytest.approx(2.0, abs=1e-10)


@pytest.mark.parametrize("needed", [[None, None, None], [10, None, None], [10]])
def test_fit_exponent_needs_two_uncensored_points(needed: list[int | None]) -> None:
    with pytest.raises(ValueError, match="'needed'"):
        fit_exponent([2, 3, 4][: len(needed)], needed)


def test_fit_exponent_bad_input() -> None:
    with pytest.raises(ValueError, match="same length"):
        fit_exponent([2, 3, 4], [1, 2])
    with pytest.raises(ValueError, match="'x'"):
        fit_exponent([0, 3, 4], [1, 2, 3])
    with pytest.raises(ValueError, match="'needed'"):
        fit_exponent([2, 3, 4], [1, 0, 3])
    with pytest.raises(ValueError, match="'needed'"):
        fit_exponent([3, 3, 4], [1, 2, None])  # two points, but at the same x


# ---------------------------------------------------------------------- grid and defaults
def test_samples_grid_is_geometric_and_strictly_increasing() -> None:
    grid = samples_grid(20, 20000)
    assert grid[0] == 20
    assert grid[-1] <= 20000 < round(20 * 2 ** (len(grid) / 2))
    assert all(b > a for a, b in zip(grid, grid[1:], strict=False))
    ratios = np.array(grid[1:]) / np.array(grid[:-1])
    np.testing.assert_allclose(ratios, 2**0.5, rtol=0.05)
    assert samples_grid(1, 6, 1.1) == (1, 2, 3, 4, 5, 6)  # rounding would repeat values


def test_defaults_follow_the_floor_and_the_joint_actions() -> None:
    n, u, k = 3, 5, 2
    d = degrees_of_freedom(k, n, u)
    assert default_start("als", n, u, k) == default_start("rtpm", n, u, k) == d == 26
    assert default_start("tabular", n, u, k) == 125 // 4
    assert default_start("tabular", 2, 2, 1) == 1
    assert default_max_samples("als", n, u, k) == 4000 * d
    assert default_max_samples("tabular", n, u, k) == 1000 * 125


# ---------------------------------------------------------------------- samples_to_accuracy
def test_same_rng_same_result_and_other_rng_other_instances() -> None:
    def run(rng: int) -> SamplesNeeded:
        return samples_to_accuracy(
            "als", 3, 3, seeds=2, start=20, max_samples=160, growth=2.0, rng=rng
        )

    a, b, c = run(5), run(5), run(6)
    assert a == b
    assert a.entropy == 5
    assert [e for _, e in a.curve] != [e for _, e in c.curve]
    # A Generator draws the entropy, which is recorded and reproduces the result.
    g = samples_to_accuracy("tabular", 2, 3, seeds=2, rng=np.random.default_rng(1))
    assert samples_to_accuracy("tabular", 2, 3, seeds=2, rng=g.entropy) == g


def test_seeds_index_different_instances(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[tuple[int, tuple[float, ...]]] = []

    def recording(*args: Any, **kwargs: Any) -> MMDP:
        m = generate_mmdp(*args, **kwargs)
        made.append((len(made), tuple(np.asarray(m.reward(0).factors[0]).ravel())))
        return m

    monkeypatch.setattr(scaling, "generate_mmdp", recording)
    kw: dict[str, Any] = {"seeds": 3, "start": 27, "max_samples": 27}
    samples_to_accuracy("tabular", 3, 3, rng=0, **kw)
    samples_to_accuracy("tabular", 3, 3, rng=0, **kw)
    samples_to_accuracy("tabular", 3, 3, rng=1, **kw)
    first, again, other = (made[i : i + 3] for i in (0, 3, 6))
    assert len({f for _, f in first}) == 3, "the seeds share an MMDP instance"
    assert [f for _, f in first] == [f for _, f in again]
    assert not {f for _, f in first} & {f for _, f in other}, "rng does not change the instances"


def test_draw_at_n_does_not_depend_on_the_grid() -> None:
    # (N, seed) streams are keyed by N itself, not by the position in the grid.
    a = samples_to_accuracy("tabular", 3, 3, seeds=2, start=16, max_samples=64, growth=2.0)
    b = samples_to_accuracy("tabular", 3, 3, seeds=2, start=32, max_samples=64, growth=2.0)
    assert dict(a.curve)[32] == dict(b.curve)[32]
    assert dict(a.curve)[64] == dict(b.curve)[64]


def test_censored_result_reports_the_whole_grid() -> None:
    res = samples_to_accuracy("tabular", 3, 4, seeds=2, start=8, max_samples=200, growth=2.0)
    assert res.needed is None
    assert not res.reached
    assert [n for n, _ in res.curve] == list(samples_grid(8, 200, 2.0)) == [8, 16, 32, 64, 128]
    assert all(e > res.target for _, e in res.curve)
    assert (res.joint_actions, res.degrees_of_freedom) == (64, 20)


def test_rtpm_fallback_on_too_few_samples_is_finite() -> None:
    # N = 1, 2: the pairwise moments have rank 1 < k; the constant fit is measured instead.
    res = samples_to_accuracy("rtpm", 3, 3, seeds=2, start=1, max_samples=200, growth=4.0)
    errors = [e for _, e in res.curve]
    assert all(np.isfinite(errors)), errors
    assert errors[-1] < errors[0], "the RTPM error should fall from N = 1 to N = 64"


@pytest.fixture(scope="module")
def small_pair() -> dict[str, SamplesNeeded]:
    """ALS and tabular at n = 3, |U| = 4, k = 2 on the doubling grid (about 2 s)."""
    return {
        m: samples_to_accuracy(m, 3, 4, rank=2, target=0.1, seeds=3, growth=2.0, rng=0)
        for m in ("als", "tabular")
    }


def test_als_needs_fewer_samples_than_tabular(small_pair: dict[str, SamplesNeeded]) -> None:
    als, tab = small_pair["als"], small_pair["tabular"]
    assert als.needed is not None, als.curve
    assert tab.needed is not None, tab.curve
    assert 2 * als.needed <= tab.needed, f"ALS {als.needed} vs tabular {tab.needed}"
    assert als.needed >= als.degrees_of_freedom, "below the degrees-of-freedom floor"


def test_tabular_needs_order_joint_actions(small_pair: dict[str, SamplesNeeded]) -> None:
    tab = small_pair["tabular"]
    assert tab.needed is not None
    ratio = tab.needed / tab.joint_actions
    # Bernoulli noise at relative error 0.1 costs about 100 samples per joint action.
    assert 8 <= ratio <= 512, f"tabular needed {tab.needed} = {ratio:.1f} |U|^n"


def test_needed_is_the_first_grid_point_at_target(small_pair: dict[str, SamplesNeeded]) -> None:
    for res in small_pair.values():
        *before, (last_n, last_e) = res.curve
        assert res.needed == last_n
        assert last_e <= res.target
        assert all(e > res.target for _, e in before)


# ---------------------------------------------------------------------- scaling_sweep
def test_reference_exponents_actions_axis() -> None:
    sw = scaling_sweep("actions", (2, 3), fixed=2, methods=("tabular",), target=0.3, seeds=1)
    d = [degrees_of_freedom(2, 2, u) for u in (2, 3)]
    assert sw.reference["paper"] == 1.0
    assert sw.reference["tabular"] == 2.0
    assert sw.reference["floor"] == pytest.approx(math.log(d[1] / d[0]) / math.log(1.5))
    needed = [p.needed for p in sw.points["tabular"]]
    assert sw.exponents["tabular"] == fit_exponent([2, 3], needed)


def test_reference_exponents_agents_axis() -> None:
    lines: list[str] = []
    sw = scaling_sweep(
        "agents", [3, 2], fixed=3, methods=("tabular",), target=0.3, seeds=1, progress=lines.append
    )
    assert sw.values == (2, 3)
    assert len(lines) == 2
    assert all(line.startswith("tabular n=") for line in lines)
    d = [degrees_of_freedom(2, n, 3) for n in (2, 3)]
    assert sw.reference["paper"] == 0.5
    assert sw.reference["tabular"] == 1.0
    assert sw.reference["floor"] == pytest.approx(math.log(d[1] / d[0]) / math.log(3))
    needed = [p.needed for p in sw.points["tabular"]]
    x = [n * math.log(3) for n in (2, 3)]
    assert sw.exponents["tabular"] == fit_exponent(x, needed, log_x=False)


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"method": "parafac"}, "method"),
        ({"target": 0.0}, "target"),
        ({"target": -0.1}, "target"),
        ({"rank": 0}, "rank"),
        ({"method": "rtpm", "rank": 5}, "rank"),
        ({"n_agents": 1}, "n_agents"),
        ({"n_actions": 1}, "n_actions"),
        ({"seeds": 0}, "seeds"),
        ({"start": 0}, "start"),
        ({"start": 50, "max_samples": 10}, "max_samples"),
        ({"growth": 1.0}, "growth"),
    ],
)
def test_samples_to_accuracy_bad_input(kwargs: dict[str, object], name: str) -> None:
    args = {"method": "als", "n_agents": 3, "n_actions": 4, **kwargs}
    method, n, u = args.pop("method"), args.pop("n_agents"), args.pop("n_actions")
    with pytest.raises(ValueError, match=f"'{name}' parameter of samples_to_accuracy"):
        samples_to_accuracy(method, n, u, **args)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"axis": "states"}, "axis"),
        ({"methods": ("als", "svd")}, "methods"),
        ({"methods": ()}, "methods"),
        ({"values": (3,)}, "values"),
        ({"values": (1, 3)}, "values"),
        ({"fixed": 1}, "fixed"),
        ({"rank": 0}, "rank"),
        ({"rank": 4}, "rank"),  # rtpm needs rank <= |U| = 3 at the first value
        ({"target": 0.0}, "target"),
        ({"seeds": 0}, "seeds"),
    ],
)
def test_scaling_sweep_bad_input(kwargs: dict[str, object], name: str) -> None:
    args: dict[str, object] = {"axis": "actions", "values": (3, 4), "fixed": 3, **kwargs}
    with pytest.raises(ValueError, match=f"'{name}' parameter of scaling_sweep"):
        scaling_sweep(**args)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- budgets
@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"seeds": 101}, r"'seeds' parameter of samples_to_accuracy .*\[1, 100\]"),
        ({"n_agents": 1001}, r"'n_agents' parameter of samples_to_accuracy .*\[2, 1000\]"),
        ({"n_agents": 2, "n_actions": 2, "rank": 3}, r"\[1, 2\] at n_agents=2 .* no 2\^2 tensor"),
        ({"max_samples": 2**62}, r"would need .* GiB; at most 1 GiB are allocated"),
        (
            {"start": 1, "max_samples": 10**7, "growth": 1.0000001},
            r"grid of up to 1e\+07 sample sizes; at most 10000",
        ),
        (
            {"seeds": 100, "start": 1, "max_samples": 10**4, "growth": 1.001},
            r"make up to \d+ fits; at most 100000",
        ),
        (
            {"seeds": 100, "start": 10**6, "max_samples": 10**7, "growth": 1.1},
            r"draw up to .* transitions if the target is never reached; at most 1e\+09",
        ),
    ],
)
def test_samples_to_accuracy_refuses_what_would_exhaust_memory_or_time(
    monkeypatch: pytest.MonkeyPatch, kwargs: dict[str, Any], pattern: str
) -> None:
    def never(*args: Any, **kw: Any) -> MMDP:
        raise AssertionError("an instance was built before the budgets were checked")

    monkeypatch.setattr(scaling, "generate_mmdp", never)
    args: dict[str, Any] = {"method": "als", "n_agents": 3, "n_actions": 4, **kwargs}
    with pytest.raises(ValueError, match=pattern):
        samples_to_accuracy(**args)


def test_defaults_of_the_largest_sizes_are_big_ints_not_hangs() -> None:
    assert default_start("tabular", 1000, 10**6, 1) == 10**6000 // 4
    assert default_max_samples("als", 1000, 10**6, 1) == 4000 * degrees_of_freedom(1, 1000, 10**6)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"values": tuple(range(2, 200))}, r"2 to 100 distinct ints >= 2. Got 198 distinct"),
        ({"axis": "agents", "values": (2, 2000), "fixed": 2}, r"'values' .*\[2, 1000\]"),
        ({"axis": "agents", "values": (2, 30), "fixed": 2}, r"scaling_sweep: .* GiB"),
        ({"progress": 3}, r"'progress' parameter of scaling_sweep must be a callable"),
    ],
)
def test_scaling_sweep_checks_every_measurement_before_any_work(
    monkeypatch: pytest.MonkeyPatch, kwargs: dict[str, Any], pattern: str
) -> None:
    def never(*args: Any, **kw: Any) -> MMDP:
        raise AssertionError("an instance was built before the sweep was checked")

    monkeypatch.setattr(scaling, "generate_mmdp", never)
    args: dict[str, Any] = {"axis": "actions", "values": (3, 4), "fixed": 3, **kwargs}
    with pytest.raises((ValueError, TypeError), match=pattern):
        scaling_sweep(**args)


def test_samples_grid_refuses_a_grid_too_long() -> None:
    with pytest.raises(ValueError, match=r"samples_grid: .* at most 10000 are built"):
        samples_grid(1, 2**62, 1.0000000001)
    with pytest.raises(ValueError, match=r"'max_samples' parameter of samples_grid"):
        samples_grid(10, 5)
    assert len(samples_grid(1, 10**4, 1.001)) <= scaling.MAX_GRID_POINTS
