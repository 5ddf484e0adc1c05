"""The joint fit of `tesseract_mb.estimators.joint`: one CP tensor with the state as a mode.

`fit_joint_model` fits R-hat and P-hat once each over (s, u) and (s, u, s'), slices them
per state, makes every P-hat(s) a certified distribution and reports `JointDiagnostics`.
Used by ``joint``'s structure choice (`choose_structure`), which re-exports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from .._validation import as_generator, check_float, check_int
from ..cp import CPTensor, constant_cp, evaluate_fibers
from ..exceptions import InsufficientDataWarning
from ..sampling import Dataset
from .als import fit_cp_als_cv
from .distributions import Projection, fibre_lower_bounds, shrink_to_distribution
from .model import CPModel, ModelDiagnostics, degrees_of_freedom, row_sum_deviation
from .observations import group_observations

__all__ = [
    "PROBE_ACTIONS",
    "JointDiagnostics",
    "fit_joint_model",
]

#: Random joint actions (besides the observed ones) at which the diagnostics evaluate P-hat.
PROBE_ACTIONS = 1024


# ---------------------------------------------------------------------- the joint fit
@dataclass(frozen=True)
class JointDiagnostics(ModelDiagnostics):
    """`ModelDiagnostics` of a model fitted with structure shared across states.

    Attributes (besides those of `ModelDiagnostics`)
    ----------
    reward_structure, transition_structure : {"per-state", "joint"}
        How each part was fitted (`choose_structure` may pick them separately).
    raw_lower_bound : float array (|S|,)
        Certified lower bound of the entries P-hat(s)(u, s') as fitted, before the
        projection (`shrink_to_distribution`).
    certified_min : float array (|S|,)
        Certified lower bound of every entry of the returned P-hat(s) (>= 0 unless fitted
        with ``project=False``).
    shrink_agent : int array (|S|,)
        The agent whose actions carry the shrink factors (-1: none needed, or the lift).
    shrink_min : float array (|S|,)
        The smallest shrink factor m(a) (1: the fit was left as it was).
    bound_exact : bool array (|S|,)
        Whether the bounds are exact minima (every agent enumerated).
    """

    reward_structure: str
    transition_structure: str
    raw_lower_bound: NDArray[np.float64]
    certified_min: NDArray[np.float64]
    shrink_agent: NDArray[np.int64]
    shrink_min: NDArray[np.float64]
    bound_exact: NDArray[np.bool_]

    def summary(self) -> dict[str, Any]:
        """JSON-ready scalars, with the structures, the smallest shrink factor and the
        certified smallest entry."""
        out = super().summary()
        out.update(
            reward_structure=self.reward_structure,
            transition_structure=self.transition_structure,
            min_shrink_factor=float(np.min(self.shrink_min, initial=1.0)),
            certified_min=float(np.min(self.certified_min, initial=np.inf)),
        )
        return out


@dataclass(frozen=True, eq=False)
class _JointData:
    """The distinct observed (s, u) of a dataset with their counts, means and frequencies."""

    coords: NDArray[np.int64]  # (m, 1 + n): state, then the joint action
    counts: NDArray[np.int64]
    reward_mean: NDArray[np.float64]
    next_freq: NDArray[np.float64]
    shape: tuple[int, ...]  # (|S|, |U_1|, ..., |U_n|)
    state_counts: NDArray[np.int64]
    distinct_counts: NDArray[np.int64]
    per_state_coords: tuple[NDArray[np.int64], ...]


def _joint_data(dataset: Dataset) -> _JointData:
    obs = group_observations(dataset)
    ns = obs.n_states
    parts = [o for o in obs.states if o.n_distinct]
    coords = np.concatenate(
        [np.concatenate([np.full((o.n_distinct, 1), o.state), o.coords], axis=1) for o in parts]
    )
    return _JointData(
        coords=coords.astype(np.int64),
        counts=np.concatenate([o.counts for o in parts]),
        reward_mean=np.concatenate([o.reward_mean for o in parts]),
        next_freq=np.concatenate([o.next_freq for o in parts]),
        shape=(ns, *obs.shape),
        state_counts=obs.state_counts,
        distinct_counts=np.array([o.n_distinct for o in obs.states], dtype=np.int64),
        per_state_coords=tuple(o.coords for o in obs.states),
    )


def _identifiable(rank: int, distinct: int, shape: tuple[int, ...]) -> int:
    """The largest rank <= ``rank`` whose degrees of freedom the distinct entries cover."""
    k = rank
    while k >= 1 and degrees_of_freedom(k, len(shape), shape) > distinct:
        k -= 1
    return k


def _slice(cp: CPTensor, s: int) -> CPTensor:
    """The state-s slice of a CP tensor whose mode 0 is the state: exact, same components."""
    return CPTensor((cp.weights * cp.factors[0][s], [f.copy() for f in cp.factors[1:]]))


def _fit_joint_tensor(
    data: _JointData,
    values: NDArray[np.float64],
    rank: int,
    simplex_rows: bool,
    holdout: float,
    rng: np.random.Generator,
) -> tuple[CPTensor, float]:
    cv = fit_cp_als_cv(
        data.coords,
        values,
        data.shape,
        rank,
        counts=data.counts,
        simplex_rows=simplex_rows,
        holdout=holdout,
        rng=rng,
    )
    return cv.cp, cv.ridge


def _check_common(
    f: str,
    dataset: Any,
    reward_rank: Any,
    transition_rank: Any,
    holdout: Any,
    gamma: Any,
) -> tuple[int, int, float, float | None]:
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"The 'dataset' parameter of {f} must be a Dataset. "
            f"Got {type(dataset).__name__} instead."
        )
    k1 = check_int(reward_rank, "reward_rank", low=1, func=f)
    k2 = check_int(transition_rank, "transition_rank", low=1, func=f)
    holdout = check_float(holdout, "holdout", low=0.0, high=0.5, low_open=True, func=f)
    if gamma is not None:
        gamma = check_float(gamma, "gamma", low=0.0, high=1.0, high_open=True, func=f)
    if dataset.n_samples == 0:
        raise ValueError(f"The 'dataset' parameter of {f} holds no samples.")
    return k1, k2, holdout, gamma


def fit_joint_model(
    dataset: Dataset,
    *,
    reward_rank: int,
    transition_rank: int,
    holdout: float = 0.2,
    rng: int | np.random.Generator | None = None,
    gamma: float | None = None,
    project: bool = True,
) -> CPModel:
    """R-hat and P-hat as one CP fit each with the state as a mode, sliced per state.

    Parameters
    ----------
    dataset : Dataset
    reward_rank : int >= 1
        Rank of the joint R-hat over (s, u_1..u_n); every R-hat(s) has at most this rank.
    transition_rank : int >= 1
        Components of the joint P-hat over (s, u_1..u_n, s'), the intercept q_0 included
        (as in `estimate_model`; the ``"shared"`` generator's k2); every P-hat(s) has at
        most this many (one if the ridge validation chose the constant).
    holdout : float in (0, 0.5], default 0.2
        Fraction of the distinct observed (s, u) held out to choose each ridge.
    rng : int, Generator or None
    gamma : float in [0, 1), optional
        A discount to store with the model.
    project : bool, default True
        Make every P-hat(s) a certified distribution (`shrink_to_distribution`); False
        keeps the fit as it is (rows sum to one, entries may be negative; the diagnostics
        still certify how negative).

    Returns
    -------
    CPModel
        ``method="als-joint"``; every P-hat(s)(u, .) is a distribution for every u (rows sum
        to one, entries certified nonnegative: see the module docstring); the diagnostics
        are a `JointDiagnostics`.

    Warns
    -----
    InsufficientDataWarning
        For states never visited (R-hat(s) the dataset's mean reward, P-hat(s) its next-state
        frequencies, as in `estimate_model`), and when the distinct observed (s, u) are fewer
        than the degrees of freedom of a requested rank (fitted at the largest rank they
        identify).

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> m = generate_mmdp(3, 4, 4, transition_rank=3, structure="shared", rng=0)
    >>> data = sample_transitions(m, uniform_policy(4, 3, 4), 3000, rng=1)
    >>> est = fit_joint_model(data, reward_rank=4, transition_rank=3, rng=2)
    >>> est.method, len(est.transitions), bool(est.diagnostics.certified_min.min() >= 0)
    ('als-joint', 4, True)
    """
    f = "fit_joint_model"
    k1, k2, holdout, gamma = _check_common(f, dataset, reward_rank, transition_rank, holdout, gamma)
    if not isinstance(project, bool):
        raise TypeError(f"The 'project' parameter of {f} must be a bool. Got {project!r} instead.")
    gen = as_generator(rng)
    r_stream, p_stream = gen.spawn(2)
    data = _joint_data(dataset)
    fit_k1, fit_k2 = _joint_ranks(data, k1, k2)
    mean_r = float(dataset.rewards.mean())
    global_next = np.bincount(dataset.next_states, minlength=data.shape[0]) / dataset.n_samples
    fallback = (mean_r, global_next)
    (reward, r_ridge), (trans, p_ridge) = _joint_fits(
        data, (fit_k1, fit_k2), fallback, holdout, (r_stream, p_stream)
    )
    unvisited = tuple(int(s) for s in np.flatnonzero(data.state_counts == 0))
    if unvisited:
        _parallel.warn(
            f"States {list(unvisited)} were never visited: their R-hat(s) is the dataset's mean "
            "reward and their P-hat(s) its overall next-state frequencies.",
            InsufficientDataWarning,
        )
    rewards, transitions, projections = _state_parts(
        reward, trans, data.shape, unvisited, fallback, project
    )
    diagnostics = _joint_diagnostics(
        data,
        transitions,
        unvisited,
        (fit_k1, fit_k2 + 1, r_ridge, p_ridge),
        projections,
        gen,
    )
    return CPModel(
        rewards=tuple(rewards),
        transitions=tuple(transitions),
        method="als-joint",
        reward_rank=k1,
        transition_rank=k2,
        diagnostics=diagnostics,
        gamma=gamma,
    )


def _joint_ranks(data: _JointData, k1: int, k2: int) -> tuple[int, int]:
    """The ranks the distinct observed (s, u) identify: R-hat's, and P-hat's free components.

    Warns (InsufficientDataWarning) when they are below the requested ones.
    """
    ns = data.shape[0]
    m = int(data.coords.shape[0])
    fit_k1 = _identifiable(k1, m, data.shape)
    want_k2 = k2 - 1 if ns > 1 else 0  # one state: every row is the distribution (1,)
    fit_k2 = _identifiable(want_k2, m, data.shape) if want_k2 else 0
    if fit_k1 < k1 or fit_k2 < want_k2:
        _parallel.warn(
            f"The data have {m} distinct (state, joint action) pairs, fewer than the degrees "
            f"of freedom of the requested joint ranks: fitting R-hat at rank {max(fit_k1, 0)} "
            f"and P-hat with {max(fit_k2, 0) + 1} components (rank 0 means the constant).",
            InsufficientDataWarning,
        )
    return fit_k1, fit_k2


def _joint_fits(
    data: _JointData,
    ranks: tuple[int, int],
    fallback: tuple[float, NDArray[np.float64]],
    holdout: float,
    streams: tuple[np.random.Generator, np.random.Generator],
) -> tuple[tuple[CPTensor, float], tuple[CPTensor, float]]:
    """The joint R-hat and P-hat with their ridges; at rank 0 the fallback's constant (ridge inf).

    ``ranks`` are R-hat's rank and P-hat's free components; the fallback is (mean reward,
    overall next-state frequencies).
    """
    (fit_k1, fit_k2), (mean_r, global_next) = ranks, fallback
    if fit_k1 >= 1:
        reward = _fit_joint_tensor(data, data.reward_mean, fit_k1, False, holdout, streams[0])
    else:
        reward = constant_cp(mean_r, data.shape), math.inf
    if fit_k2 >= 1:
        trans = _fit_joint_tensor(data, data.next_freq, fit_k2, True, holdout, streams[1])
    else:
        trans = constant_cp(1.0, data.shape, last=global_next), math.inf
    return reward, trans


def _state_parts(
    reward: CPTensor,
    trans: CPTensor,
    joint_shape: tuple[int, ...],
    unvisited: tuple[int, ...],
    fallback: tuple[float, NDArray[np.float64]],
    project: bool,
) -> tuple[list[CPTensor], list[CPTensor], list[Projection]]:
    """Every state's R-hat, P-hat and projection: slices of the joint fits, or the fallback.

    ``joint_shape`` is (|S|, |U_1|, ..., |U_n|); the fallback (at unvisited states) is (mean
    reward, overall next-state frequencies).
    """
    ns, shape = joint_shape[0], joint_shape[1:]
    mean_r, global_next = fallback
    rewards, transitions, projections = [], [], []
    for s in range(ns):
        if s in unvisited:
            rewards.append(constant_cp(mean_r, shape))
            transitions.append(constant_cp(1.0, shape, last=global_next))
            low = float(global_next.min())
            projections.append(Projection("none", -1, np.zeros(0), low, low, True))
            continue
        rewards.append(_slice(reward, s))
        raw = _slice(trans, s)
        if project:
            raw, proj = shrink_to_distribution(raw)
        else:
            b = fibre_lower_bounds(raw)
            low = float(b.lower.min())
            proj = Projection("none", -1, np.zeros(0), low, low, b.exact)
        transitions.append(raw)
        projections.append(proj)
    return rewards, transitions, projections


def _probe_fibres(
    p: CPTensor, observed: NDArray[np.int64], probe: NDArray[np.int64]
) -> NDArray[np.float64]:
    pts = np.concatenate([observed, probe]) if observed.shape[0] else probe
    return evaluate_fibers(p, pts, mode=-1)


def _joint_diagnostics(
    data: _JointData,
    transitions: Sequence[CPTensor],
    unvisited: tuple[int, ...],
    fitted: tuple[int, int, float, float],
    projections: Sequence[Projection],
    rng: np.random.Generator,
) -> JointDiagnostics:
    """The `estimate_model` diagnostics (min entry and Lemma 1's f on the observed joint
    actions and `PROBE_ACTIONS` random ones), plus the projections' certificates."""
    ns, shape = data.shape[0], data.shape[1:]
    k1, k2, r_ridge, p_ridge = fitted
    probe = rng.integers(0, np.array(shape), size=(PROBE_ACTIONS, len(shape)))
    row_rms, min_p, f_rng = np.empty(ns), np.empty(ns), np.empty((ns, 2))
    for s, p in enumerate(transitions):
        row_rms[s] = row_sum_deviation(p)
        fib = _probe_fibres(p, data.per_state_coords[s], probe)
        min_p[s] = float(fib.min())
        inv = 1.0 / fib.sum(axis=1)
        f_rng[s] = (float(inv.min()), float(inv.max()))
    fitted_states = np.array([s not in unvisited for s in range(ns)])
    return JointDiagnostics(
        state_counts=data.state_counts,
        distinct_counts=data.distinct_counts,
        unvisited=unvisited,
        fallback_states=unvisited,
        reward_ranks=np.where(fitted_states, k1, 0).astype(np.int64),
        transition_ranks=np.where(fitted_states, k2, 1).astype(np.int64),
        reward_ridges=np.where(fitted_states, r_ridge, np.nan),
        transition_ridges=np.where(fitted_states, p_ridge, np.nan),
        row_sum_rms=row_rms,
        min_probability=min_p,
        f_range=f_rng,
        reward_structure="joint",
        transition_structure="joint",
        raw_lower_bound=np.array([pr.raw_lower for pr in projections]),
        certified_min=np.array([pr.certified_min for pr in projections]),
        shrink_agent=np.array([pr.agent for pr in projections], dtype=np.int64),
        shrink_min=np.array([pr.factors.min(initial=1.0) for pr in projections]),
        bound_exact=np.array([pr.exact for pr in projections], dtype=bool),
    )
