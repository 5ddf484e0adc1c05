"""Square Deal: nuclear-norm completion of the most square unfolding (a convex reference).

Mu, Huang, Wright & Goldfarb (2014) recover a low-CP-rank order-n tensor from few entries by
minimising the nuclear norm of its *square unfolding*

    X_[j] = reshape(X, prod_{i<j} I_i, prod_{i>=j} I_i)      (0-based modes, C order),

with the split j chosen to make the matrix as square as possible; its rank is at most the CP
rank, and O(k |U|^ceil(n/2)) measurements suffice instead of the |U|^n of a tabular method
(ALGORITHMS.md, section 6). Two programs are solved:

- noise-free (``lam=None``): ``min ||X_[j]||_*`` subject to ``X[u_j] = y_j`` on the observed
  entries;
- noisy (``lam > 0``): ``min 1/2 sum_j c_j (X[u_j] - y_j)^2 + lam ||X_[j]||_*``, with c_j the
  visit counts and y_j the mean observation at joint action u_j.

``solver="cvxpy"`` hands the program to cvxpy (``cp.normNuc``, an SDP) and is allowed for
unfoldings of at most `CVXPY_MAX_ENTRIES` entries; ``solver="soft-impute"`` runs
Soft-Impute (Mazumder, Hastie & Tibshirani 2010), singular value thresholding along a
warm-started path of lam values. `fit_square_deal_cv` picks lam on held-out entries.

This is a REFERENCE method: the unfolding is a dense (rows x cols) matrix with |U|^n entries,
so every fit goes through `tesseract_mb.cp.check_dense_size` (DESIGN.md, "Never
densify"). The C-order reshape makes the flat index of an entry in the tensor and in its
unfolding the same, ``row * cols + col = ravel_multi_index(u, shape)``.

cvxpy has the nuclear norm but not the unfolding, the lam path or the CP comparison;
tensorly's unfoldings are mode-i unfoldings (one mode against the rest), which are far from
square for n >= 3: that is the gap this module fills.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_generator, check_float
from ..cp import CPTensor, check_dense_size, concatenate
from ..protocols import by_state, check_batch
from ..sampling import Dataset
from ..sparse import tensor_slice

# re-exported: the completion (unfoldings, results, solvers' settings, fits) lives in the
# private modules below; every name keeps importing from here.
from ._convex_fits import (
    AUTO_CVXPY_MAX_ENTRIES,
    CVXPY_MAX_ENTRIES,
    LAM_GRID,
    SOLVERS,
    fit_square_deal,
    fit_square_deal_cv,
    lam_max,
)
from ._convex_fits import NOISE_FREE_LAM_RATIO as NOISE_FREE_LAM_RATIO
from ._convex_results import RANK_RTOL, ConvexCVFit, ConvexFit, _numerical_rank
from ._convex_solvers import DENSE_SVD_MAX_DIM as DENSE_SVD_MAX_DIM
from ._convex_solvers import SCS_EPS as SCS_EPS
from ._convex_solvers import SCS_MAX_ITERS as SCS_MAX_ITERS
from ._convex_unfolding import (
    DEFAULT_MAX_ENTRIES,
    cp_unfolding,
    square_unfolding_split,
    unfolding_coords,
    unfolding_index,
    unfolding_shape,
)
from .observations import group_observations

__all__ = [
    "AUTO_CVXPY_MAX_ENTRIES",
    "CVXPY_MAX_ENTRIES",
    "DEFAULT_MAX_ENTRIES",
    "LAM_GRID",
    "RANK_RTOL",
    "SOLVERS",
    "ConvexCVFit",
    "ConvexFit",
    "cp_unfolding",
    "fit_square_deal",
    "fit_square_deal_cv",
    "lam_max",
    "square_unfolding_split",
    "unfolding_coords",
    "unfolding_index",
    "unfolding_shape",
]


@dataclass(frozen=True)
class SlicedEstimate:
    """An order-(n+1) estimate P-hat(s) given by one fit per slice P-hat(s, s')."""

    slices: tuple[ConvexFit, ...]

    def slice(self, index: int) -> ConvexFit:
        """The fit of slice ``index``."""
        return self.slices[int(index)]

    def distance_cp(self, cp: CPTensor) -> float:
        """``||P-hat - P||_F`` for an order-(n+1) CP tensor P: the slices' distances combined."""
        sq = sum(fit.distance_cp(tensor_slice(cp, i)) ** 2 for i, fit in enumerate(self.slices))
        return float(np.sqrt(sq))

    def to_cp(self) -> CPTensor:
        """The order-(n+1) estimate in CP form: every slice's exact CP with e_{s'} appended."""
        parts = []
        d = len(self.slices)
        for sn, fit in enumerate(self.slices):
            cp = fit.to_cp()
            e = np.zeros((d, cp.weights.shape[0]))
            e[sn] = 1.0
            parts.append(CPTensor((cp.weights, [*cp.factors, e])))
        return concatenate(*parts)


@dataclass(frozen=True, eq=False)
class SquareDealModel:
    """Square Deal estimates of R-hat(s) and of every slice P-hat(s, s'), for every state.

    A `tesseract_mb.protocols.Model`: ``rewards`` and ``transitions`` convert the dense
    estimates to CP form exactly (`tesseract_mb.cp.from_dense`, verified to 1e-12 of the
    largest entry); ``native_rewards`` / ``native_transitions`` are the fits themselves.
    """

    reward_fits: tuple[ConvexFit, ...]
    transition_fits: tuple[SlicedEstimate, ...]
    method: str = "square-deal"
    gamma: float | None = None

    @property
    def n_states(self) -> int:
        """|S|."""
        return len(self.reward_fits)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """(|U_1|, ..., |U_n|)."""
        return tuple(self.reward_fits[0].shape)

    @property
    def native_rewards(self) -> tuple[ConvexFit, ...]:
        """The dense fits (exact distances use them)."""
        return self.reward_fits

    @property
    def native_transitions(self) -> tuple[SlicedEstimate, ...]:
        """The dense fits of every slice (exact distances use them)."""
        return self.transition_fits

    @cached_property
    def rewards(self) -> tuple[CPTensor, ...]:
        """R-hat(s) in exact CP form."""
        return tuple(fit.to_cp() for fit in self.reward_fits)

    @cached_property
    def transitions(self) -> tuple[CPTensor, ...]:
        """P-hat(s) in exact CP form (next state last)."""
        return tuple(fit.to_cp() for fit in self.transition_fits)

    def reward_at(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """R-hat(s_j)(u_j) for a batch, read off the dense fits: (N,)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)
        return by_state(st, ac, self.n_states, lambda s, a: self.reward_fits[s].evaluate(a))

    def next_state_probs(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """P-hat(s_j)(u_j, .) for a batch, read off the dense slice fits: (N, |S|)."""
        st, ac = check_batch(states, actions, self.n_states, self.action_shape)

        def rows(s: int, a: NDArray[np.intp]) -> NDArray[np.float64]:
            return np.stack([fit.evaluate(a) for fit in self.transition_fits[s].slices], axis=1)

        return by_state(st, ac, self.n_states, rows, self.n_states)


def _fit_state(
    o: Any, values: NDArray[np.float64], rng: np.random.Generator, max_entries: int | None
) -> ConvexFit:
    # Soft-Impute: cvxpy's interior/conic solvers are exact but far slower for a model-sized
    # batch of fits (one per state and per next state).
    return fit_square_deal_cv(
        o.coords,
        values,
        o.shape,
        counts=o.counts,
        solver="soft-impute",
        max_entries=max_entries,
        rng=rng,
    ).fit


def _as_distribution(fits: Sequence[ConvexFit], default: NDArray[np.float64]) -> list[ConvexFit]:
    """The slices of one P-hat(s) clipped at zero, every row renormalised over s'.

    Dense, as Square Deal is: the slices' unfoldings are stacked, clipped and divided by
    their row sums (a row that clips to zero everywhere takes ``default``, the state's
    next-state frequencies); singular values and ranks are recomputed for the new matrices.
    """
    p = np.clip(np.stack([f.matrix for f in fits], axis=-1), 0.0, None)
    sums = p.sum(axis=-1, keepdims=True)
    p = np.where(sums > 0, p / np.where(sums > 0, sums, 1.0), default)
    out = []
    for sn, f in enumerate(fits):
        m = np.ascontiguousarray(p[..., sn])
        m.setflags(write=False)
        sv = np.linalg.svd(m, compute_uv=False)
        out.append(replace(f, matrix=m, singular_values=sv, rank=_numerical_rank(sv, f.rank_rtol)))
    return out


def estimate_square_deal(
    dataset: Dataset,
    *,
    max_entries: int | None = DEFAULT_MAX_ENTRIES,
    gamma: float | None = None,
    project: bool = True,
    rng: int | np.random.Generator | None = None,
) -> SquareDealModel:
    """Square Deal (lam by held-out entries) for R(s) and every P(s, s') of every state.

    A reference for small problems: each fit holds a dense square unfolding, refused above
    ``max_entries`` entries (`DenseSizeError`). Every state needs
    at least two distinct observed joint actions. With ``project`` (default) every P-hat(s)
    is made a distribution: the slices, fitted one next state at a time, are clipped at
    zero and every row renormalised (`_as_distribution`; dense, like the fits).
    """
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"The 'dataset' parameter must be a Dataset. Got {type(dataset).__name__} instead."
        )
    if gamma is not None:
        gamma = check_float(
            gamma, "gamma", low=0.0, high=1.0, high_open=True, func="estimate_square_deal"
        )
    obs = group_observations(dataset)
    check_dense_size(unfolding_shape(obs.shape), max_entries, what="square unfolding")
    streams = as_generator(rng).spawn(obs.n_states)
    rewards, transitions = [], []
    for s in range(obs.n_states):
        o = obs[s]
        if o.n_distinct < 2:
            raise ValueError(
                f"State {s} has {o.n_distinct} distinct observed joint actions; Square Deal "
                "needs at least two per state."
            )
        r_stream, *p_streams = streams[s].spawn(obs.n_states + 1)

        rewards.append(_fit_state(o, o.reward_mean, r_stream, max_entries))
        freq = o.next_freq
        slices = [
            _fit_state(o, freq[:, sn], p_streams[sn], max_entries) for sn in range(obs.n_states)
        ]
        if project:
            slices = _as_distribution(slices, o.smoothed_next)
        transitions.append(SlicedEstimate(tuple(slices)))
    return SquareDealModel(tuple(rewards), tuple(transitions), gamma=gamma)
