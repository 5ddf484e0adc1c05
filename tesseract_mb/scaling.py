"""Theorem 2's sample scaling, measured: samples needed to reach a Frobenius accuracy.

Theorem 2 (Mahajan et al. 2021, Sec. 4 and App. A.1) says that the samples needed to estimate
the reward tensor R(s) (order n over the |U|^n joint actions, CP rank k) to Frobenius accuracy
eps grow as O(|U|^(n/2)); an estimate that ignores the tensor structure (tabular) needs
O(|U|^n); no estimator can do with fewer than the D = k (n |U| - n + 1) degrees of freedom of a
rank-k CP tensor (`degrees_of_freedom`).

`samples_to_accuracy` measures, for one size (n, |U|, k) and one estimator, the smallest N
of a geometric grid at which the median relative error ||R-hat(0) - R(0)||_F / ||R(0)||_F over
several random instances is at most a target. `scaling_sweep` repeats this over |U| at
fixed n or over n at fixed |U| and `fit_exponent` fits the growth exponent by least
squares in log-log coordinates, to be compared with the paper's, the tabular one and the
floor's (DESIGN.md, "Theory checks").

The instance is a one-state MMDP from `generate_mmdp` observed through
Bernoulli rewards at joint actions drawn from the uniform behaviour policy. The estimators:

- ``"als"``: ridge-CV CP-ALS on the observed mean rewards
  (`fit_cp_als_cv`), which never forms |U|^n;
- ``"rtpm"``: whitened RTPM (`whitened_rtpm`) on the
  importance-weighted reward moment (`moment_entries`),
  as ``estimate_model(method="rtpm")`` fits R-hat(s); when the pairwise moments do not have
  rank k (too few samples) the estimate is the constant tensor at the mean observed reward,
  the same fallback as `estimate_model`;
- ``"tabular"``: the empirical mean per observed joint action, zero elsewhere
  (`fit_tabular`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from . import _parallel

# re-exported: the grid, its defaults and the budgets (the MAX_* limits) moved to _scaling_grid
from ._scaling_grid import (
    _ACTIONS,
    _AGENTS,
    _GROWTH,
    _METHOD,
    _RANK,
    _SEEDS,
    _TARGET,
    MAX_SCALING_AGENTS,
    MAX_SWEEP_VALUES,
    _check_memory,
    _measurable,
    _plan,
    default_max_samples,
    default_start,
    samples_grid,
)
from ._scaling_grid import DATASET_FIELDS as DATASET_FIELDS
from ._scaling_grid import MAX_DRAWS as MAX_DRAWS
from ._scaling_grid import MAX_FITS as MAX_FITS
from ._scaling_grid import MAX_GRID_POINTS as MAX_GRID_POINTS
from ._scaling_grid import MAX_SCALING_BYTES as MAX_SCALING_BYTES
from ._scaling_grid import MAX_SEEDS as MAX_SEEDS
from ._validation import (
    NONE,
    SEED,
    Checked,
    Flag,
    Int,
    Options,
    check_choice,
    check_float,
    check_int,
    validate_params,
)
from .cp import relative_error
from .estimators.errors import model_errors
from .estimators.model import degrees_of_freedom
from .estimators.observations import group_observations
from .estimators.registry import fit_model, get_estimator
from .exceptions import ConvergenceWarning
from .mmdp import MMDP, generate_mmdp
from .policies import uniform_policy
from .sampling import MAX_ACTIONS, sample_transitions

__all__ = [
    "scaling_instance",
    "SCALING_AXES",
    "SCALING_METHODS",
    "ExponentFit",
    "SamplesNeeded",
    "ScalingSweep",
    "default_max_samples",
    "default_start",
    "fit_exponent",
    "samples_grid",
    "samples_to_accuracy",
    "scaling_sweep",
]

#: Estimators whose sample scaling is measured by default; any registered estimator that
#: does not need a dense unfolding can be (`tesseract_mb.estimators.registry`).
SCALING_METHODS: tuple[str, ...] = ("als", "rtpm", "tabular")
#: What a sweep varies: |U| at fixed n, or n at fixed |U|.
SCALING_AXES: tuple[str, ...] = ("actions", "agents")


# ---------------------------------------------------------------------- results
@dataclass(frozen=True)
class SamplesNeeded:
    """Samples one estimator needed to reach a relative Frobenius error on R(0).

    Attributes
    ----------
    method : str
        One of `SCALING_METHODS`.
    n_agents, n_actions, rank : int
        n, |U| and the CP rank k of the true R(0) (also the rank fitted).
    target : float
        The relative error to reach.
    needed : int or None
        The smallest N of the grid whose median relative error over the seeds is at most
        ``target``; None if no N up to ``max_samples`` reached it.
    curve : tuple of (int, float)
        (N, median relative error) for every N tried, in increasing N.
    degrees_of_freedom : int
        D = k (n |U| - n + 1), the floor.
    joint_actions : int
        |U|^n (an exact Python int).
    entropy : int
        The ``SeedSequence`` entropy every draw was derived from (the ``rng`` used).
    """

    method: str
    n_agents: int
    n_actions: int
    rank: int
    target: float
    needed: int | None
    curve: tuple[tuple[int, float], ...]
    degrees_of_freedom: int
    joint_actions: int
    entropy: int = 0

    @property
    def reached(self) -> bool:
        """Whether ``target`` was reached within the grid."""
        return self.needed is not None


@dataclass(frozen=True)
class ExponentFit:
    """Least-squares line ``log(needed) = exponent * t + intercept`` (natural logarithms).

    ``t = log(x)`` (``log_x=True``: N ~ e^intercept x^exponent) or ``t = x``
    (``log_x=False``); see `fit_exponent`.

    Attributes
    ----------
    exponent : float
        The slope.
    intercept : float
        The value of log(needed) at t = 0.
    n_points : int
        Points used (those with a ``needed``).
    censored : int
        Points left out because their ``needed`` is None (the target was not reached).
    """

    exponent: float
    intercept: float
    n_points: int
    censored: int


@dataclass(frozen=True)
class ScalingSweep:
    """`samples_to_accuracy` over |U| (fixed n) or over n (fixed |U|), with exponents.

    Exponents follow one convention per axis, so that every number in ``exponents`` and
    ``reference`` of one sweep is comparable:

    - ``axis="actions"`` (n fixed): a in N ~ |U|^a; the paper's a = n/2, tabular a = n;
    - ``axis="agents"`` (|U| fixed): c in N ~ |U|^(c n); the paper's c = 1/2, tabular c = 1.

    Attributes
    ----------
    axis : {"actions", "agents"}
    fixed : int
        The fixed n (``axis="actions"``) or the fixed |U| (``axis="agents"``).
    values : tuple of int
        The |U| or n values swept, increasing.
    points : dict of str to tuple of SamplesNeeded
        One result per value, by method.
    exponents : dict of str to ExponentFit or None
        Fitted exponent by method; None with fewer than 2 values that reached the target.
    reference : dict of str to float
        Exponents on the same axis of the reference curves: ``"paper"`` (|U|^(n/2)),
        ``"tabular"`` (|U|^n) and ``"floor"`` (the fitted exponent of D over ``values``).
    rank, target, seeds, entropy
        The settings of the sweep (``entropy``: the seed every run was derived from).
    """

    axis: str
    fixed: int
    values: tuple[int, ...]
    points: dict[str, tuple[SamplesNeeded, ...]]
    exponents: dict[str, ExponentFit | None]
    reference: dict[str, float]
    rank: int = 2
    target: float = 0.1
    seeds: int = 3
    entropy: int = 0


# ---------------------------------------------------------------------- grid and seeds


def _entropy(rng: int | np.random.Generator | None) -> int:
    """The integer ``SeedSequence`` entropy of ``rng`` (declared `SEED` by every caller)."""
    if isinstance(rng, np.random.Generator):
        return int(rng.integers(0, 2**63))
    if rng is None:
        return int(np.random.SeedSequence().entropy)  # type: ignore[arg-type]
    return int(rng)


# Spawn keys of the independent streams: one MMDP instance per (size, seed), one dataset and
# one fit per (size, seed, N). They do not depend on the method or on the grid, so every method
# sees the same instances and data at the same N, and a grid point's draw does not depend on
# the points before it.
_INSTANCE_KEY = 0
_DRAW_KEY = 1


@validate_params(n_agents=_AGENTS, n_actions=_ACTIONS, rank=_RANK, seed=Int(0), rng=SEED)
def scaling_instance(
    n_agents: int, n_actions: int, *, rank: int = 2, seed: int = 0, rng: int = 0
) -> MMDP:
    """The one-state MMDP that seed ``seed`` of a sweep with ``rng`` measures at (n, |U|, k)."""
    _check_memory(n_agents, n_actions, rank, None, None, "scaling_instance")
    return _instance(_entropy(rng), n_agents, n_actions, rank, seed)


def _instance(entropy: int, n: int, u: int, k: int, seed: int) -> MMDP:
    seq = np.random.SeedSequence(entropy, spawn_key=(_INSTANCE_KEY, n, u, k, seed))
    return generate_mmdp(n, u, 1, reward_rank=k, rng=np.random.default_rng(seq))


def _draw_streams(
    entropy: int, n: int, u: int, k: int, seed: int, n_samples: int
) -> tuple[np.random.Generator, np.random.Generator]:
    seq = np.random.SeedSequence(entropy, spawn_key=(_DRAW_KEY, n, u, k, seed, n_samples))
    sample_seq, fit_seq = seq.spawn(2)
    return np.random.default_rng(sample_seq), np.random.default_rng(fit_seq)


# ---------------------------------------------------------------------- one measurement
def _relative_error(
    method: str,
    mmdp: MMDP,
    rank: int,
    n_samples: int,
    streams: tuple[np.random.Generator, np.random.Generator],
) -> float:
    """Relative Frobenius error of one estimate of R(0) from ``n_samples`` fresh samples.

    Estimators with a reward-tensor fit (``Estimator.fit_reward``) fit R(0) alone; the
    others fit the whole model and are judged on its R-hat.
    """
    sample_rng, fit_rng = streams
    pi = uniform_policy(1, mmdp.n_agents, mmdp.n_actions)
    data = sample_transitions(mmdp, pi, n_samples, burn_in=0, rng=sample_rng)
    est = get_estimator(method)
    # What is measured is the accuracy of the fit returned; an ALS refit that stops at
    # max_iter is still that estimator's answer at this N.
    with _parallel.suppress(ConvergenceWarning):
        if est.fit_reward is None:
            model = fit_model(method, data, reward_rank=rank, transition_rank=1, rng=fit_rng)
            return float(model_errors(mmdp, model).reward_relative)
        cp = est.fit_reward(group_observations(data)[0], rank, fit_rng)
    return relative_error(cp, mmdp.reward(0))


@validate_params(
    method=_METHOD,
    n_agents=_AGENTS,
    n_actions=_ACTIONS,
    rank=_RANK,  # and at most the method's largest rank at n_actions, checked in the body
    target=_TARGET,
    seeds=_SEEDS,
    start=(Int(1), NONE),
    max_samples=(Int(1), NONE),  # and at least start, checked in the body
    growth=_GROWTH,
    rng=SEED,
)
def samples_to_accuracy(
    method: str,
    n_agents: int,
    n_actions: int,
    *,
    rank: int = 2,
    target: float = 0.1,
    seeds: int = 3,
    start: int | None = None,
    max_samples: int | None = None,
    growth: float = 2**0.5,
    rng: int | np.random.Generator | None = 0,
) -> SamplesNeeded:
    """Samples ``method`` needs to estimate R(0) to relative Frobenius error ``target``.

    For N = ``start``, ``start * growth``, ... (rounded, strictly increasing, at most
    ``max_samples``; `samples_grid`) and for each of ``seeds`` random instances, draw N
    samples (uniform behaviour policy, Bernoulli rewards, no burn-in) from a one-state MMDP
    with a rank-``rank`` reward tensor, fit R-hat(0) and record ||R-hat(0) - R(0)||_F /
    ||R(0)||_F. Stop at the first N whose median over the seeds is at most ``target``.

    Parameters
    ----------
    method : {"als", "rtpm", "tabular"}
        The estimator (see the module docstring).
    n_agents : int in [2, 1000]
        n, the order of R(0).
    n_actions : int in [2, 10^6]
        |U|.
    rank : int in [1, 1000], default 2
        k, the CP rank of the true R(0) and of the fit: at most |U|^(n-1) (no larger rank
        exists) and at most ``n_actions`` for ``"rtpm"``.
    target : float in (0, inf), default 0.1
        Relative Frobenius error to reach.
    seeds : int in [1, 100], default 3
        Random instances (MMDP and samples) per N; the median error over them is compared
        with ``target``. Seed j is the same MMDP instance at every N and for every method.
    start : int >= 1, optional
        First N of the grid; default `default_start` (D, or max(1, |U|^n // 4) for
        ``"tabular"``).
    max_samples : int >= start, optional
        Largest N tried; default `default_max_samples` (4000 D, or 1000 |U|^n for
        ``"tabular"``).
    growth : float in (1, inf), default sqrt(2)
        Ratio of successive grid points.
    rng : int >= 0, Generator or None, default 0
        Entropy of a ``numpy.random.SeedSequence``; the MMDP of seed j and the data and fit
        at (j, N) come from streams spawned from it with keys that name the size, j and N
        (not the method, not the grid), so the same call gives the same result. A Generator
        or None draws the entropy, recorded in ``SamplesNeeded.entropy``.

    Returns
    -------
    SamplesNeeded

    Raises
    ------
    TypeError
        If a parameter has the wrong type.
    ValueError
        If ``method`` is unknown or a parameter is out of range; the message names it. Also,
        before anything is allocated, if the measurement would exceed its budgets: the
        instances and the largest dataset `MAX_SCALING_BYTES` (1 GiB), the grid
        `MAX_GRID_POINTS` sample sizes, seeds x grid points `MAX_FITS` fits, and the draws
        if the target is never reached (seeds x the grid's sum) `MAX_DRAWS` transitions.

    References
    ----------
    Mahajan et al. (2021), Theorem 2 and App. A.1 (N0 = O(|U|^(n/2))); DESIGN.md,
    "Theory checks".

    Examples
    --------
    >>> res = samples_to_accuracy("tabular", 2, 3, target=0.3, seeds=2, rng=0)
    >>> res.joint_actions, res.degrees_of_freedom, res.needed == res.curve[-1][0]
    (9, 10, True)
    """
    f = "samples_to_accuracy"
    n, u, k = n_agents, n_actions, rank
    grid = _plan(method, n, u, k, seeds, start, max_samples, growth, f)
    entropy = _entropy(rng)

    instances = [_instance(entropy, n, u, k, j) for j in range(seeds)]
    curve: list[tuple[int, float]] = []
    needed = None
    for n_samples in grid:
        errs = [
            _relative_error(
                method, mmdp, k, n_samples, _draw_streams(entropy, n, u, k, j, n_samples)
            )
            for j, mmdp in enumerate(instances)
        ]
        med = float(np.median(errs))
        curve.append((n_samples, med))
        if med <= target:
            needed = n_samples
            break
    return SamplesNeeded(
        method=method,
        n_agents=n,
        n_actions=u,
        rank=k,
        target=target,
        needed=needed,
        curve=tuple(curve),
        degrees_of_freedom=degrees_of_freedom(k, n, u),
        joint_actions=int(u**n),
        entropy=entropy,
    )


# ---------------------------------------------------------------------- exponents
@validate_params(
    x=Checked("a 1-d array of finite floats (positive with log_x)"),
    needed=Checked("a sequence of positive numbers or None, one per x"),
    log_x=Flag(),
)
def fit_exponent(
    x: ArrayLike, needed: Sequence[float | None], *, log_x: bool = True
) -> ExponentFit:
    """Least-squares growth exponent of ``needed`` against ``x``, censored points left out.

    Fits ``log(needed) = exponent * t + intercept`` (natural logarithms) over the points whose
    ``needed`` is not None, with

    - ``log_x=True``: t = log(x), so ``needed ~ e^intercept * x^exponent``. For x = |U| at
      fixed n this is a in N ~ |U|^a (the paper: n/2, tabular: n).
    - ``log_x=False``: t = x as given. Pass x = n log|U| for a sweep over n at fixed |U|: the
      exponent is then c in N ~ |U|^(c n), comparable with the paper's 1/2 and tabular's 1.

    Parameters
    ----------
    x : array of float (m,)
        Positive when ``log_x``.
    needed : sequence of positive int (or float) or None (m,)
        Samples needed at each x; None marks a point where the target was not reached (it is
        counted in ``censored`` and excluded: its true value is only known to exceed the
        grid's maximum).
    log_x : bool, default True

    Returns
    -------
    ExponentFit

    Raises
    ------
    ValueError
        If ``x`` and ``needed`` differ in length, ``x`` is not finite (or not positive with
        ``log_x``), a ``needed`` is not positive, or fewer than 2 uncensored points
        with distinct x remain.

    Examples
    --------
    >>> fit = fit_exponent([2, 4, 8, 16], [3, 12, 48, None])
    >>> round(fit.exponent, 12), round(fit.intercept, 12) == round(math.log(0.75), 12)
    (2.0, True)
    >>> fit.n_points, fit.censored
    (3, 1)
    """
    f = "fit_exponent"
    try:
        xs = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"The 'x' parameter of {f} must be an array of floats.") from exc
    needed = list(needed)
    if xs.ndim != 1 or xs.shape[0] != len(needed):
        raise ValueError(
            f"The 'x' and 'needed' parameters of {f} must be 1-d of the same length. Got "
            f"shape {xs.shape} and length {len(needed)} instead."
        )
    if not np.all(np.isfinite(xs)) or (log_x and np.any(xs <= 0)):
        allowed = "positive and finite (log_x=True)" if log_x else "finite"
        raise ValueError(f"The 'x' parameter of {f} must be {allowed}. Got {xs.tolist()}.")
    keep = np.array([v is not None for v in needed], dtype=bool)
    ys = [check_float(v, "needed", low=0.0, low_open=True, func=f) for v in needed if v is not None]
    t = np.log(xs[keep]) if log_x else xs[keep]
    if t.shape[0] < 2 or np.ptp(t) == 0:
        raise ValueError(
            f"The 'needed' parameter of {f} must have at least 2 uncensored (not None) points "
            f"at distinct x. Got {t.shape[0]} of {len(needed)} uncensored."
        )
    slope, intercept = np.polyfit(t, np.log(np.asarray(ys, dtype=float)), 1)
    return ExponentFit(
        exponent=float(slope),
        intercept=float(intercept),
        n_points=int(t.shape[0]),
        censored=int((~keep).sum()),
    )


def _axis_x(axis: str, values: Sequence[int], fixed: int) -> tuple[list[float], bool]:
    """The x and ``log_x`` of `fit_exponent` that give the axis's convention."""
    if axis == "actions":
        return [float(v) for v in values], True
    return [v * math.log(fixed) for v in values], False


def _sizes(axis: str, value: int, fixed: int) -> tuple[int, int]:
    """(n, |U|) of one point of the sweep."""
    return (fixed, value) if axis == "actions" else (value, fixed)


def _describe(res: SamplesNeeded) -> str:
    head = f"{res.method} n={res.n_agents} |U|={res.n_actions} k={res.rank}: "
    if res.needed is None:
        n_last, e_last = res.curve[-1]
        return head + f"target {res.target} not reached up to N={n_last} (error {e_last:.3f})"
    return head + (
        f"N={res.needed} = {res.needed / res.degrees_of_freedom:.1f} D = "
        f"{res.needed / res.joint_actions:.3g} |U|^n"
    )


def _check_sweep_args(
    methods: Any, axis: str, fixed: int, values: Any, progress: Any
) -> tuple[tuple[str, ...], int, tuple[int, ...]]:
    """The methods (distinct, in order), the fixed size and the swept values (sorted,
    distinct) of `scaling_sweep`, checked together."""
    f = "scaling_sweep"
    if isinstance(methods, str) or not isinstance(methods, Sequence) or not methods:
        raise ValueError(
            f"The 'methods' parameter of {f} must be a non-empty sequence of "
            f"{_measurable()}. Got {methods!r} instead."
        )
    meths = tuple(dict.fromkeys(check_choice(m, "methods", _measurable(), func=f) for m in methods))
    # |U| (axis "actions") or n (axis "agents") is what the values give; the other is fixed.
    value_high, fixed_high = (MAX_ACTIONS, MAX_SCALING_AGENTS)
    if axis == "agents":
        value_high, fixed_high = fixed_high, value_high
    fixed = check_int(fixed, "fixed", low=2, high=fixed_high, func=f)
    if isinstance(values, str) or not isinstance(values, Sequence):
        raise TypeError(
            f"The 'values' parameter of {f} must be a sequence of ints. Got {values!r} instead."
        )
    if len(values) > 10 * MAX_SWEEP_VALUES:  # before converting each of them
        raise ValueError(
            f"The 'values' parameter of {f} must hold at most {MAX_SWEEP_VALUES} distinct "
            f"ints. Got {len(values)} values instead."
        )
    vals = tuple(sorted({check_int(v, "values", low=2, high=value_high, func=f) for v in values}))
    if not 2 <= len(vals) <= MAX_SWEEP_VALUES:
        got = repr(values) if len(vals) < 2 else f"{len(vals)} distinct values"
        raise ValueError(
            f"The 'values' parameter of {f} must hold 2 to {MAX_SWEEP_VALUES} distinct ints "
            f">= 2. Got {got} instead."
        )
    if progress is not None and not callable(progress):
        raise TypeError(
            f"The 'progress' parameter of {f} must be a callable(str) or None. "
            f"Got {progress!r} instead."
        )
    return meths, fixed, vals


@validate_params(
    axis=Options(SCALING_AXES),
    values=Checked(f"a sequence of 2 to {MAX_SWEEP_VALUES} distinct ints >= 2"),
    fixed=Int(2),  # and at most the axis's largest size, checked in the body
    methods=Checked(f"a non-empty sequence of {_measurable()}"),
    rank=_RANK,
    target=_TARGET,
    seeds=_SEEDS,
    growth=_GROWTH,
    rng=SEED,
    progress=Checked("a callable(str) or None"),
)
def scaling_sweep(
    axis: str,
    values: Sequence[int],
    *,
    fixed: int,
    methods: Sequence[str] = SCALING_METHODS,
    rank: int = 2,
    target: float = 0.1,
    seeds: int = 3,
    growth: float = 2**0.5,
    rng: int | np.random.Generator | None = 0,
    progress: Callable[[str], Any] | None = None,
) -> ScalingSweep:
    """Samples needed by each method over |U| (fixed n) or n (fixed |U|), and the exponents.

    Runs `samples_to_accuracy` with its default grid for every method and value, then
    fits each method's exponent with `fit_exponent` in the axis's convention
    (`ScalingSweep`): a in N ~ |U|^a for ``axis="actions"``, c in N ~ |U|^(c n) for
    ``axis="agents"``.

    Parameters
    ----------
    axis : {"actions", "agents"}
        Vary |U| at n = ``fixed``, or n at |U| = ``fixed``.
    values : sequence of int
        2 to 100 distinct values >= 2 (sorted before use): n at most 1000, |U| at most 10^6.
    fixed : int >= 2
        The fixed n (at most 1000) or |U| (at most 10^6).
    methods : sequence of str, default SCALING_METHODS
        A non-empty subset of `SCALING_METHODS`.
    rank, target, seeds, growth : see `samples_to_accuracy`.
    rng : int >= 0, Generator or None, default 0
        One entropy for every run (each run's streams name its size, so the sizes get
        independent instances while the methods share them).
    progress : callable(str), optional
        Called with one line per finished `SamplesNeeded` (for example ``print`` to
        stderr); None prints nothing.

    Returns
    -------
    ScalingSweep

    Raises
    ------
    TypeError
        If a parameter has the wrong type.
    ValueError
        If ``axis`` or a method is unknown, a parameter is out of range or a measurement of
        the sweep exceeds the budgets of `samples_to_accuracy` (all checked before any work
        is done); the message names it.

    Examples
    --------
    >>> sw = scaling_sweep("actions", (2, 3), fixed=2, methods=("tabular",), target=0.3,
    ...                    seeds=1)
    >>> sw.reference["paper"], sw.reference["tabular"], [p.joint_actions for p in
    ...                                                   sw.points["tabular"]]
    (1.0, 2.0, [4, 9])
    """
    f = "scaling_sweep"
    meths, fixed, vals = _check_sweep_args(methods, axis, fixed, values, progress)
    # Every measurement's sizes, before any of them runs.
    for m in meths:
        for v in vals:
            _plan(m, *_sizes(axis, v, fixed), rank, seeds, None, None, growth, f)
    entropy = _entropy(rng)

    points: dict[str, tuple[SamplesNeeded, ...]] = {}
    for m in meths:
        row: list[SamplesNeeded] = []
        for v in vals:
            n, u = _sizes(axis, v, fixed)
            res = samples_to_accuracy(
                m, n, u, rank=rank, target=target, seeds=seeds, growth=growth, rng=entropy
            )
            if progress is not None:
                progress(_describe(res))
            row.append(res)
        points[m] = tuple(row)

    x, log_x = _axis_x(axis, vals, fixed)
    exponents: dict[str, ExponentFit | None] = {}
    for m, results in points.items():
        needed = [p.needed for p in results]
        ok = sum(nd is not None for nd in needed) >= 2
        exponents[m] = fit_exponent(x, needed, log_x=log_x) if ok else None
    floor = [degrees_of_freedom(rank, *_sizes(axis, v, fixed)) for v in vals]
    reference = {
        "paper": fixed / 2 if axis == "actions" else 0.5,
        "tabular": float(fixed) if axis == "actions" else 1.0,
        "floor": fit_exponent(x, floor, log_x=log_x).exponent,
    }
    return ScalingSweep(
        axis=axis,
        fixed=fixed,
        values=vals,
        points=points,
        exponents=exponents,
        reference=reference,
        rank=rank,
        target=target,
        seeds=seeds,
        entropy=entropy,
    )
