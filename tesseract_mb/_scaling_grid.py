"""The sample-size grid of one Theorem 2 measurement and the budgets checked before any work.

The geometric grid and its defaults per estimator (`samples_grid`, `default_start`,
`default_max_samples`), the parameter constraints and the size, memory, fit and draw limits
that `tesseract_mb.scaling` (which re-exports the public names) checks before it samples.
"""

from __future__ import annotations

import math

from ._validation import MAX_RANK, Int, Options, Real, approx, gib, validate_params
from .estimators.model import degrees_of_freedom
from .estimators.registry import estimator_names, get_estimator
from .sampling import MAX_ACTIONS

__all__ = [
    "DATASET_FIELDS",
    "MAX_DRAWS",
    "MAX_FITS",
    "MAX_GRID_POINTS",
    "MAX_SCALING_AGENTS",
    "MAX_SCALING_BYTES",
    "MAX_SEEDS",
    "MAX_SWEEP_VALUES",
    "default_max_samples",
    "default_start",
    "samples_grid",
]

# Caps of the default grid: ALS and RTPM are measured in units of the floor D, the tabular
# estimate in units of |U|^n. Measured at n = 2-4, |U| = 3-6, k = 2, target 0.1 (median of 3
# or 8 seeds): ALS needs 20-130 D, RTPM 180-1500 D and tabular 80-130 |U|^n (164 |U|^n at
# n = 4, |U| = 8), so the caps leave at least a factor of 2.5 of headroom without letting a
# hopeless run sample forever.
_CAP_PER_D = 4000
_CAP_PER_JOINT = 1000

# Bounds checked before any work (a measurement samples and fits at every grid point for
# every seed, so sizes and counts far above any useful value would exhaust memory or time):
#: Random instances of one measurement (each is fitted at every grid point).
MAX_SEEDS = 100
#: Largest n of a measurement (instances hold one factor per agent).
MAX_SCALING_AGENTS = 1000
#: Points of one grid (`samples_grid`).
MAX_GRID_POINTS = 10_000
#: Fits of one measurement: seeds times grid points.
MAX_FITS = 100_000
#: Transitions one measurement may draw if the target is never reached (seeds times the sum
#: of the grid): at about 10^6 transitions a second, 15 minutes of sampling alone.
MAX_DRAWS = 10**9
#: Memory of one measurement: its instances' factor entries and its largest dataset
#: (`DATASET_FIELDS` numbers per transition besides the n actions), 8 bytes each.
MAX_SCALING_BYTES = 2**30
#: Numbers per transition of a dataset besides its actions (state, reward, next state,
#: behaviour probability, policy index, chain).
DATASET_FIELDS = 6
#: Values of one sweep.
MAX_SWEEP_VALUES = 100


def _measurable() -> tuple[str, ...]:
    """Registered estimators whose scaling can be measured (no dense unfolding)."""
    return estimator_names(dense=False)


_METHOD = Options(_measurable())
_AGENTS = Int(2, MAX_SCALING_AGENTS)
_ACTIONS = Int(2, MAX_ACTIONS)
_RANK = Int(1, MAX_RANK)
_SEEDS = Int(1, MAX_SEEDS)
_TARGET = Real(0.0, low_open=True)
_GROWTH = Real(1.0, low_open=True)


@validate_params(method=_METHOD, n_agents=_AGENTS, n_actions=_ACTIONS, rank=_RANK)
def default_start(method: str, n_agents: int, n_actions: int, rank: int) -> int:
    """First N of the default grid: D for ``"als"`` and ``"rtpm"``, max(1, |U|^n // 4) for
    ``"tabular"``.

    Examples
    --------
    >>> default_start("als", 3, 4, 2), default_start("tabular", 3, 4, 2)
    (20, 16)
    """
    n, u, k = n_agents, n_actions, rank
    if get_estimator(method).sample_scale == "joint":
        return max(1, int(u**n) // 4)
    return degrees_of_freedom(k, n, u)


@validate_params(method=_METHOD, n_agents=_AGENTS, n_actions=_ACTIONS, rank=_RANK)
def default_max_samples(method: str, n_agents: int, n_actions: int, rank: int) -> int:
    """Largest N of the default grid: 4000 D for ``"als"`` and ``"rtpm"``, 1000 |U|^n for
    ``"tabular"``.

    At n = 2-4, |U| = 3-6, k = 2 and target 0.1, ALS needs 20-130 D, RTPM 180-1500 D and
    the tabular estimate 80-170 |U|^n samples (medians of 3-8 seeds), so the caps leave at
    least a factor of 2.5 of headroom. A smaller ``target`` or a larger rank may need other caps.

    Examples
    --------
    >>> default_max_samples("als", 3, 4, 2), default_max_samples("tabular", 3, 4, 2)
    (80000, 64000)
    """
    n, u, k = n_agents, n_actions, rank
    if get_estimator(method).sample_scale == "joint":
        return _CAP_PER_JOINT * int(u**n)
    return _CAP_PER_D * degrees_of_freedom(k, n, u)


def _grid_points(start: int, max_samples: int, growth: float) -> int:
    """An upper bound on the points of `samples_grid` (from the sizes, before building it).

    Point i is at least round(start growth^i), so i <= log((max_samples + 1/2) / start) /
    log(growth); and the points are distinct integers in [start, max_samples].
    """
    logs = math.log(max_samples) - math.log(start) + math.log1p(0.5 / max_samples)
    return min(max_samples - start + 1, math.floor(logs / math.log(growth)) + 1)


def _check_grid(
    start: int, max_samples: int, growth: float, func: str, start_from: str = ""
) -> int:
    """The grid's point count, refused above `MAX_GRID_POINTS` (``max_samples >= start``);
    ``start_from`` says where a default start came from."""
    if max_samples < start:
        raise ValueError(
            f"The 'max_samples' parameter of {func} must be an int in [{start}, inf) (at least "
            f"start{start_from}). Got {max_samples!r} instead."
        )
    points = _grid_points(start, max_samples, growth)
    if points > MAX_GRID_POINTS:
        raise ValueError(
            f"{func}: start={start}, max_samples={max_samples} and growth={growth!r} make a "
            f"grid of up to {approx(points)} sample sizes; at most {MAX_GRID_POINTS} are "
            "built (a larger growth or a narrower range)."
        )
    return points


@validate_params(start=Int(1), max_samples=Int(1), growth=_GROWTH)  # max_samples >= start
def samples_grid(start: int, max_samples: int, growth: float = 2**0.5) -> tuple[int, ...]:
    """The geometric grid ``round(start * growth^i)`` up to ``max_samples``, strictly increasing.

    Where rounding would repeat a value (small ``start``, small ``growth``), the next integer
    is used instead.

    Examples
    --------
    >>> samples_grid(20, 200)
    (20, 28, 40, 57, 80, 113, 160)
    >>> samples_grid(1, 5, 1.2)
    (1, 2, 3, 4, 5)
    """
    _check_grid(start, max_samples, growth, "samples_grid")
    return _grid(start, max_samples, growth)


def _grid(start: int, max_samples: int, growth: float) -> tuple[int, ...]:
    """`samples_grid` of checked parameters."""
    grid = [start]
    i = 1
    while True:
        nxt = max(grid[-1] + 1, round(start * growth**i))
        if nxt > max_samples:
            return tuple(grid)
        grid.append(nxt)
        i += 1


#: Transition rank of the instances (`generate_mmdp`'s default) and their states.
_INSTANCE_TRANSITION_RANK = 2


def _instance_entries(n: int, u: int, k: int) -> int:
    """Factor entries of one instance (as `generate_mmdp` counts them, one state)."""
    k2 = _INSTANCE_TRANSITION_RANK
    return n * u * (k + k2) + k2


def _check_memory(
    n: int, u: int, k: int, seeds: int | None, max_samples: int | None, func: str
) -> None:
    """Refuse a measurement whose instances (``seeds`` of them, None: one) and largest dataset
    (None: none) exceed `MAX_SCALING_BYTES`, estimated from the sizes before any allocation."""
    instances = 8 * (seeds or 1) * _instance_entries(n, u, k)
    data = 0 if max_samples is None else 8 * max_samples * (n + DATASET_FIELDS)
    if instances + data > MAX_SCALING_BYTES:
        which = "an instance" if seeds is None else f"seeds={seeds} instances"
        what = f"{which} of n_agents={n}, n_actions={u} and rank={k}"
        if max_samples is not None:
            what += (
                f" ({gib(instances)} GiB) and datasets of up to "
                f"max_samples={approx(max_samples)} transitions ({gib(data)} GiB)"
            )
        advice = "smaller sizes" if seeds is None else "fewer seeds, smaller sizes"
        if max_samples is not None:
            advice += " or a smaller max_samples"
        raise ValueError(
            f"{func}: {what} would need {gib(instances + data)} GiB; at most "
            f"{MAX_SCALING_BYTES / 2**30:g} GiB are allocated. Use {advice}."
        )


def _plan(
    method: str,
    n: int,
    u: int,
    k: int,
    seeds: int,
    start: int | None,
    max_samples: int | None,
    growth: float,
    func: str,
) -> tuple[int, ...]:
    """The grid of one measurement, every size checked before any allocation: the instances,
    the method's largest rank, the largest dataset, the grid, the fits and the draws."""
    _check_memory(n, u, k, seeds, None, func)  # bounds the instances (and the rank) first
    _check_method_size(method, n, u, k, func)
    start_from = ""
    if start is None:
        start = default_start(method, n, u, k)
        start_from = f", whose default is {method}'s for n_agents={n}, n_actions={u} and rank={k}"
    if max_samples is None:
        max_samples = max(start, default_max_samples(method, n, u, k))
    _check_memory(n, u, k, seeds, max_samples, func)
    points = _check_grid(start, max_samples, growth, func, start_from)
    if seeds * points > MAX_FITS:
        raise ValueError(
            f"{func}: seeds={seeds} and a grid of up to {points} sample sizes (start={start}, "
            f"max_samples={max_samples}, growth={growth!r}) make up to {seeds * points} fits; "
            f"at most {MAX_FITS} are run. Use fewer seeds, a larger growth or a narrower range."
        )
    grid = _grid(start, max_samples, growth)
    draws = seeds * sum(grid)
    if draws > MAX_DRAWS:
        raise ValueError(
            f"{func}: seeds={seeds} and the grid {start}..{grid[-1]} (max_samples={max_samples}, "
            f"growth={growth!r}) draw up to {approx(draws)} transitions if the target is never "
            f"reached; at most {MAX_DRAWS:.0e} are drawn. Use fewer seeds or a smaller max_samples."
        )
    return grid


def _check_method_size(method: str, n: int, u: int, k: int, func: str) -> None:
    # No |U|^n tensor has a CP rank above |U|^(n-1) (one component per fibre along a mode),
    # so a larger rank is no rank-k instance (and only costs time).
    if (n - 1) * math.log2(u) < math.log2(MAX_RANK) + 1 and k > u ** (n - 1):
        raise ValueError(
            f"The 'rank' parameter of {func} must be an int in [1, {u ** (n - 1)}] at "
            f"n_agents={n} and n_actions={u}: no {u}^{n} tensor has a larger CP rank. "
            f"Got {k!r} instead."
        )
    limit = get_estimator(method).max_rank
    top = None if limit is None else limit((u,) * n)
    if top is not None and k > top:
        raise ValueError(
            f"The 'rank' parameter of {func} must be an int in [1, {top}] for "
            f"method={method!r} at n_actions={u}. Got {k!r} instead."
        )
