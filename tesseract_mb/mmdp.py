"""Finite multi-agent MDPs with low-CP-rank rewards and transitions, generators and files.

An `MMDP` holds, for every state s, the reward tensor R(s) (order n, over joint actions)
and the transition tensor P(s) (order n+1, the next state as the last mode) as CP tensors
(Assumptions 1-2 of the paper). The factors of all states are stacked into arrays
``(|S|, |U|, K)`` so that the sampler evaluates R(s_t, u_t) and P(s_t)(u_t, .) for many chains
in one vectorised step; `MMDP.reward` and `MMDP.transition` give the per-state
``CPTensor`` views.

Generators (DESIGN.md, "Generator"): `generate_mmdp` with the ``"mixture"``
transition structure (P(s) itself has rank k2) or the ``"independent"`` one (cyclic edges:
every slice P(s, s') has rank <= k2 but its own gates, so P(s) has 1 + floor(|S| (k2 - 1) / 2)
components for |S| >= 2 and Q^pi(s) can exceed rank k1 + k2), or the ``"shared"`` one
(every state's P(s) is a slice of one rank-k2 CP tensor over (s, u_1..u_n, s'): the states
share their action and next-state factors), and `tensor_game` (Appendix C.3).
"""

# size: not split (issue 16). Moved verbatim, MMDP needs import_dense (MMDP.from_dense calls
# it) and generate_mmdp (MMDP.step's example calls it) in its own module, over 750 lines, as
# both call MMDP (a module of theirs imported there would be a cycle). One import line added
# to that example would allow the split into model, generators and files.

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._io import atomic_write, open_npz
from ._validation import (
    MAX_RANK,
    NONE,
    PATH,
    PROB_TOL,
    SEED,
    Checked,
    Flag,
    Instance,
    Int,
    Options,
    Real,
    as_generator,
    as_real,
    check_float,
    check_int,
    check_param,
    validate_params,
)
from .cp import DEFAULT_MAX_DENSE, CPTensor, as_cp, cp_shape, max_entry
from .dense import DenseConversion, convert_dense
from .exceptions import DenseSizeError
from .protocols import check_batch

__all__ = [
    "MMDP",
    "DenseImport",
    "GENERATOR_STRUCTURES",
    "STRUCTURES",
    "generate_mmdp",
    "import_dense",
    "load_mmdp",
    "save_mmdp",
    "tensor_game",
]

Structure = Literal["mixture", "independent", "shared"]
#: The per-state transition structures (the theory checks iterate over these).
STRUCTURES: tuple[str, ...] = ("mixture", "independent")
#: Every structure `generate_mmdp` builds: the per-state ones and ``"shared"`` (one CP tensor
#: over (s, u, s') whose slices are the P(s)).
GENERATOR_STRUCTURES: tuple[str, ...] = (*STRUCTURES, "shared")
#: Factor entries `generate_mmdp` may create (8 bytes each: 0.75 GiB), checked before any.
MAX_GENERATED_ENTRIES = 10**8
#: Every ``structure`` an MMDP file may carry: the generators', tensor games', imported
#: dense models' and hand-built (`MMDP.from_cp`) ones.
SAVED_STRUCTURES: tuple[str, ...] = (*GENERATOR_STRUCTURES, "game", "imported", "custom")

#: Format tag and version written into every MMDP file.
MMDP_FORMAT = "tesseract-mb/mmdp"
MMDP_FORMAT_VERSION = 1
#: The version written when agents have different action counts (factors stored per agent).
MMDP_RAGGED_FORMAT_VERSION = 2

#: Joint-action spaces up to this size are checked exhaustively; larger ones on random entries.
EXHAUSTIVE_CHECK_LIMIT = 2**17
#: Largest number of agents the generators build: every agent is one factor array per tensor,
#: and 10^4 is far beyond any experiment (the paper's have 5 and 6).
MAX_AGENTS = 10**4
RANDOM_CHECK_ENTRIES = 4096


def draw_categorical(cum: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.int64]:
    """Inverse-CDF draws from cumulative probabilities ``cum`` (last axis) and uniforms ``u``."""
    idx = (u[..., None] >= cum).sum(axis=-1)
    return np.minimum(idx, cum.shape[-1] - 1).astype(np.int64)


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def _stacked_rows(
    weights: NDArray[np.float64],
    factors: Sequence[NDArray[np.float64]],
    states: NDArray[np.intp],
    actions: NDArray[np.intp],
) -> NDArray[np.float64]:
    """``w[s_j, r] prod_i F_i[s_j, u_{j,i}, r]`` for every sample j: shape (N, K), O(N n K)."""
    out = weights[states].copy()
    for i, f in enumerate(factors):
        out *= f[states, actions[:, i]]
    return out


@dataclass(frozen=True, eq=False)
class MMDP:
    """A finite MMDP whose R(s) and P(s) are CP tensors; immutable and validated.

    Parameters
    ----------
    reward_weights : array, shape (|S|, K1)
    reward_factors : tuple of n arrays, shape (|S|, |U|, K1)
        `R(s) = sum_r reward_weights[s, r] (x)_i reward_factors[i][s, :, r]`.
    transition_weights : array, shape (|S|, K2)
    transition_factors : tuple of n arrays, shape (|S|, |U|, K2)
    next_state_factors : array, shape (|S|, |S|, K2)
        `P(s) = sum_r transition_weights[s, r] (x)_i transition_factors[i][s, :, r]
        (x) next_state_factors[s, :, r]`; its slice at s' is the paper's P(s, s').
    gamma : float in [0, 1)
    reward_rank : int >= 1
        Declared k1 (Assumption 1): a bound on the CP rank of every R(s).
    transition_rank : int >= 1
        Declared k2 (Assumption 2): a bound on the CP rank of every slice P(s, s').
    structure : str
        How it was built: "mixture", "independent", "shared", "game" or "custom".

    Notes
    -----
    The constructor checks shapes, finiteness, gamma, the ranks, that every P(s)(u, .) is a
    distribution and that rewards lie in [0, 1] (exhaustively for small joint spaces, on
    random joint actions plus a Gram-matrix test of the normalisation otherwise).
    """

    reward_weights: NDArray[np.float64]
    reward_factors: tuple[NDArray[np.float64], ...]
    transition_weights: NDArray[np.float64]
    transition_factors: tuple[NDArray[np.float64], ...]
    next_state_factors: NDArray[np.float64]
    gamma: float
    reward_rank: int
    transition_rank: int
    structure: str = "custom"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "reward_weights", _frozen(self._arr(self.reward_weights, "reward_weights", 2)))
        set_(
            self,
            "transition_weights",
            _frozen(self._arr(self.transition_weights, "transition_weights", 2)),
        )
        set_(
            self,
            "next_state_factors",
            _frozen(self._arr(self.next_state_factors, "next_state_factors", 3)),
        )
        for name in ("reward_factors", "transition_factors"):
            facs = getattr(self, name)
            if isinstance(facs, np.ndarray) or not isinstance(facs, Sequence) or len(facs) == 0:
                raise TypeError(
                    f"The {name!r} parameter of MMDP must be a non-empty tuple of arrays."
                )
            set_(
                self,
                name,
                tuple(_frozen(self._arr(f, f"{name}[{i}]", 3)) for i, f in enumerate(facs)),
            )
        set_(
            self,
            "gamma",
            check_float(self.gamma, "gamma", low=0.0, high=1.0, high_open=True, func="MMDP"),
        )
        set_(self, "reward_rank", check_int(self.reward_rank, "reward_rank", low=1, func="MMDP"))
        set_(
            self,
            "transition_rank",
            check_int(self.transition_rank, "transition_rank", low=1, func="MMDP"),
        )
        check_param(self.structure, "structure", Options(SAVED_STRUCTURES), "MMDP")
        self._check_shapes()
        self._check_values()

    @staticmethod
    def _arr(value: Any, name: str, ndim: int) -> NDArray[np.float64]:
        arr = as_real(value, name, "MMDP")
        if arr.ndim != ndim:
            raise ValueError(
                f"The {name!r} parameter of MMDP must be a {ndim}-d array. Got shape {arr.shape}."
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"The {name!r} parameter of MMDP contains NaN or infinity.")
        return arr

    # ------------------------------------------------------------------ shapes and sizes
    def _check_shapes(self) -> None:
        n_states, k1 = self.reward_weights.shape
        if n_states < 1 or k1 < 1:
            raise ValueError(
                f"reward_weights must have shape (|S| >= 1, K1 >= 1). Got {(n_states, k1)}."
            )
        n = len(self.reward_factors)
        if len(self.transition_factors) != n:
            raise ValueError(
                f"reward_factors has {n} agents but transition_factors has "
                f"{len(self.transition_factors)}; both need one factor per agent."
            )
        for i, f in enumerate(self.reward_factors):
            if f.shape[1] < 1:
                raise ValueError(f"Every agent needs at least one action; agent {i} has none.")
            if f.shape != (n_states, f.shape[1], k1):
                raise ValueError(
                    f"reward_factors[{i}] must have shape {(n_states, f.shape[1], k1)} "
                    f"(|S|, |U_{i}|, K1). Got {f.shape}."
                )
        ns2, k2 = self.transition_weights.shape
        if ns2 != n_states or k2 < 1:
            raise ValueError(
                f"transition_weights must have shape ({n_states}, K2 >= 1). Got {(ns2, k2)}."
            )
        for i, f in enumerate(self.transition_factors):
            u_i = self.reward_factors[i].shape[1]
            if f.shape != (n_states, u_i, k2):
                raise ValueError(
                    f"transition_factors[{i}] must have shape {(n_states, u_i, k2)} "
                    f"(|S|, |U_{i}|, K2), like reward_factors[{i}]. Got {f.shape}."
                )
        if self.next_state_factors.shape != (n_states, n_states, k2):
            raise ValueError(
                f"next_state_factors must have shape {(n_states, n_states, k2)} "
                f"(|S|, |S'|, K2). Got {self.next_state_factors.shape}."
            )
        used = np.count_nonzero(self.reward_weights, axis=1).max()
        if used > self.reward_rank:
            raise ValueError(
                f"The 'reward_rank' parameter of MMDP ({self.reward_rank}) must be at least the "
                f"number of reward components in use ({used}); the declared rank has to bound "
                "the rank of every R(s)."
            )
        slice_rank = self.slice_component_counts().max()
        if slice_rank > self.transition_rank:
            raise ValueError(
                f"The 'transition_rank' parameter of MMDP ({self.transition_rank}) must be at "
                f"least the number of components of the largest slice P(s, s') ({slice_rank})."
            )

    @property
    def n_states(self) -> int:
        """|S|."""
        return int(self.reward_weights.shape[0])

    @property
    def n_agents(self) -> int:
        """n."""
        return len(self.reward_factors)

    @property
    def n_actions(self) -> int:
        """|U|: every agent's action count, or the largest if they differ.

        It is the length of the action axis of policy arrays (|S|, n, |U|); an agent with
        fewer actions has zero probability on the padding.
        """
        return max(self.action_shape)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """Shape of the joint action space, (|U_1|, ..., |U_n|) ((|U|,) * n for most MMDPs)."""
        return tuple(int(f.shape[1]) for f in self.reward_factors)

    @property
    def n_joint_actions(self) -> int:
        """prod_i |U_i| (|U|^n), as a Python int (never allocated)."""
        return math.prod(self.action_shape)

    def slice_component_counts(self) -> NDArray[np.intp]:
        """For every (s, s'), how many components of P(s) touch the slice P(s, s'): (|S|, |S|).

        Each count bounds the CP rank of that slice.
        """
        active = (self.next_state_factors != 0) & (self.transition_weights[:, None, :] != 0)
        return np.count_nonzero(active, axis=2)

    # ------------------------------------------------------------------ per-state views
    def _state(self, s: int) -> int:
        return check_int(s, "s", low=0, high=self.n_states - 1)

    def reward(self, s: int) -> CPTensor:
        """R(s) as an order-n ``CPTensor`` (a copy)."""
        s = self._state(s)
        return CPTensor((self.reward_weights[s].copy(), [f[s].copy() for f in self.reward_factors]))

    def transition(self, s: int) -> CPTensor:
        """P(s) as an order-(n+1) ``CPTensor`` with the next state as the last mode (a copy)."""
        s = self._state(s)
        factors = [f[s].copy() for f in self.transition_factors] + [
            self.next_state_factors[s].copy()
        ]
        return CPTensor((self.transition_weights[s].copy(), factors))

    def transition_slice(self, s: int, s_next: int) -> CPTensor:
        """The paper's P(s, s'): order-n ``CPTensor`` of P(s)(u, s') over joint actions u."""
        s = self._state(s)
        s_next = check_int(s_next, "s_next", low=0, high=self.n_states - 1)
        w = self.transition_weights[s] * self.next_state_factors[s, s_next]
        return CPTensor((w, [f[s].copy() for f in self.transition_factors]))

    @property
    def rewards(self) -> list[CPTensor]:
        """[R(s) for s in S]."""
        return [self.reward(s) for s in range(self.n_states)]

    @property
    def transitions(self) -> list[CPTensor]:
        """[P(s) for s in S]."""
        return [self.transition(s) for s in range(self.n_states)]

    # ------------------------------------------------------------------ batched evaluation
    def _check_batch(
        self, states: ArrayLike, actions: ArrayLike
    ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        return check_batch(states, actions, self.n_states, self.action_shape)

    def reward_at(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """Mean rewards R(s_j)(u_j) for a batch: shape (N,), O(N n K1)."""
        st, ac = self._check_batch(states, actions)
        return self._reward_at(st, ac)

    def _reward_at(self, st: NDArray[np.intp], ac: NDArray[np.intp]) -> NDArray[np.float64]:
        return _stacked_rows(self.reward_weights, self.reward_factors, st, ac).sum(axis=1)

    def next_state_probs(self, states: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """Next-state distributions P(s_j)(u_j, .): shape (N, |S|), O(N K2 (n + |S|))."""
        st, ac = self._check_batch(states, actions)
        return self._next_state_probs(st, ac)

    # ------------------------------------------------------------------ acting in it
    def sample_next_states(
        self, states: ArrayLike, actions: ArrayLike, rng: np.random.Generator
    ) -> NDArray[np.int64]:
        """Draw s'_j ~ P(s_j)(u_j, .) for a batch, one uniform of ``rng`` per sample."""
        st, ac = self._check_batch(states, actions)
        probs = self._next_state_probs(st, ac)
        return draw_categorical(np.cumsum(probs, axis=1), rng.random((st.shape[0],)))

    def observe_rewards(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        rng: np.random.Generator,
        *,
        noise: str = "bernoulli",
        scale: float = 0.1,
    ) -> NDArray[np.float64]:
        """Observed rewards of a batch: Bernoulli(R(s, u)), R + scale N(0, 1), or R ("none").

        Draws one uniform (Bernoulli) or one normal (Gaussian) of ``rng`` per sample, none
        for ``"none"``.
        """
        mean = self.reward_at(states, actions)
        if noise == "bernoulli":
            return (rng.random(mean.shape[0]) < mean).astype(float)
        if noise == "gaussian":
            return mean + scale * rng.standard_normal(mean.shape[0])
        if noise == "none":
            return mean
        raise ValueError(
            "The 'noise' parameter of MMDP.observe_rewards must be one of 'bernoulli', "
            f"'gaussian', 'none'. Got {noise!r} instead."
        )

    def step(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        *,
        rng: np.random.Generator,
        reward_noise: str = "bernoulli",
        noise_scale: float = 0.1,
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """One batched step: (observed rewards (N,), next states (N,)).

        The next states are drawn first, then the reward noise (`sample_next_states`,
        `observe_rewards`); an MMDP never terminates. `tesseract_mb.environment`
        wraps this into the `Environment` protocol.

        Examples
        --------
        >>> m = generate_mmdp(2, 3, 2, rng=0)
        >>> r, s = m.step([0, 1], [[0, 1], [2, 2]], rng=np.random.default_rng(0))
        >>> r.shape, s.shape
        ((2,), (2,))
        """
        nxt = self.sample_next_states(states, actions, rng)
        return self.observe_rewards(
            states, actions, rng, noise=reward_noise, scale=noise_scale
        ), nxt

    def _next_state_probs(self, st: NDArray[np.intp], ac: NDArray[np.intp]) -> NDArray[np.float64]:
        rows = _stacked_rows(self.transition_weights, self.transition_factors, st, ac)
        return np.einsum("nk,nsk->ns", rows, self.next_state_factors[st], optimize=True)

    # ------------------------------------------------------------------ validation
    def _check_values(self) -> None:
        rng = np.random.default_rng(0)  # fixed: validation must be deterministic
        n, ns = self.n_agents, self.n_states
        # by logs: the exact |U|^n of a million agents is a big-int product that takes minutes
        log_joint = float(np.sum(np.log(self.action_shape)))
        exhaustive = log_joint <= math.log(EXHAUSTIVE_CHECK_LIMIT) and (
            self.n_joint_actions <= EXHAUSTIVE_CHECK_LIMIT
        )
        if exhaustive:
            joint = np.stack(
                np.unravel_index(np.arange(self.n_joint_actions), self.action_shape), axis=1
            )
        else:
            joint = rng.integers(0, np.array(self.action_shape), size=(RANDOM_CHECK_ENTRIES, n))
        for s in range(ns):
            st = np.full(joint.shape[0], s, dtype=np.intp)
            r = self._reward_at(st, joint)
            if r.min() < -PROB_TOL or r.max() > 1 + PROB_TOL:
                bad = joint[np.argmax((r < -PROB_TOL) | (r > 1 + PROB_TOL))]
                raise ValueError(
                    "Rewards must lie in [0, 1] (parameters 'reward_weights', 'reward_factors'): "
                    f"R(s={s}) at joint action {tuple(bad.tolist())} "
                    f"is {r[np.argmax((r < -PROB_TOL) | (r > 1 + PROB_TOL))]:.6g}."
                )
            p = self._next_state_probs(st, joint)
            if p.min() < -PROB_TOL:
                j, sn = np.unravel_index(np.argmin(p), p.shape)
                raise ValueError(
                    "Transition probabilities must be non-negative (parameters "
                    "'transition_weights', 'transition_factors', 'next_state_factors'): "
                    f"P(s={s})(u={tuple(joint[j].tolist())}, s'={sn}) = {p[j, sn]:.6g}."
                )
            dev = np.abs(p.sum(axis=1) - 1.0)
            if dev.max() > PROB_TOL:
                worst = int(np.argmax(dev))
                raise ValueError(
                    "Transition probabilities must sum to one over s' (parameters "
                    "'transition_weights', 'transition_factors', 'next_state_factors'): "
                    f"for s={s}, "
                    f"u={tuple(joint[worst].tolist())} they sum to {p[worst].sum():.15g}."
                )
            if not exhaustive:
                self._check_normalisation_gram(s)

    def _check_normalisation_gram(self, s: int) -> None:
        """Test that sum_{s'} P(s)(u, s') = 1 for every u at once, through Gram matrices."""
        # mean over u of (row sum - 1)^2 = <S, S> / |U^n| - 2 <S, 1> / |U^n| + 1, each mean a
        # product over agents of per-agent means (no |U|^n, which overflows a float by n ~ 300)
        w = self.transition_weights[s] * self.next_state_factors[s].sum(axis=0)
        g = np.outer(w, w)
        c = w.copy()
        for f, u in zip(self.transition_factors, self.action_shape, strict=True):
            g *= (f[s].T @ f[s]) / u
            c *= f[s].sum(axis=0) / u
        mean_sq_dev = max(float(g.sum()) - 2.0 * float(c.sum()) + 1.0, 0.0)
        if mean_sq_dev > 1e-10:
            raise ValueError(
                "Transition probabilities must sum to one over s' (parameters "
                "'transition_weights', 'transition_factors', 'next_state_factors'): "
                f"for s={s} the mean squared "
                f"deviation over all joint actions is {mean_sq_dev:.3g}."
            )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_cp(
        cls,
        rewards: Sequence[Any],
        transitions: Sequence[Any],
        gamma: float,
        *,
        reward_rank: int | None = None,
        transition_rank: int | None = None,
        structure: str = "custom",
    ) -> MMDP:
        """Build an MMDP from per-state CP tensors, padding ranks with zero-weight components.

        ``rewards[s]`` is an order-n CP tensor over joint actions; ``transitions[s]`` an
        order-(n+1) CP tensor whose last mode is the next state. The declared ranks default
        to the largest number of components in use.
        """
        if len(rewards) == 0 or len(rewards) != len(transitions):
            raise ValueError(
                "The 'rewards' and 'transitions' parameters of MMDP.from_cp need one CP tensor "
                f"per state. Got {len(rewards)} and {len(transitions)}."
            )
        n_states = len(rewards)
        rs = [as_cp(r, name=f"rewards[{s}]") for s, r in enumerate(rewards)]
        ps = [as_cp(p, name=f"transitions[{s}]") for s, p in enumerate(transitions)]
        shape = cp_shape(rs[0])
        for s, r in enumerate(rs):
            if cp_shape(r) != shape:
                raise ValueError(
                    f"rewards[{s}] has shape {cp_shape(r)}; every R(s) must have the shape "
                    f"(|U_1|, ..., |U_n|) = {shape} of rewards[0]."
                )
        for s, p in enumerate(ps):
            if cp_shape(p) != (*shape, n_states):
                raise ValueError(
                    f"transitions[{s}] has shape {cp_shape(p)}; every P(s) must have shape "
                    f"{(*shape, n_states)} (joint actions, then the next state)."
                )
        k1 = max(r.weights.shape[0] for r in rs)
        k2 = max(p.weights.shape[0] for p in ps)

        def pad(m: NDArray[np.float64], k: int) -> NDArray[np.float64]:
            return np.pad(m, [(0, 0)] * (m.ndim - 1) + [(0, k - m.shape[-1])])

        mmdp_kwargs: dict[str, Any] = {
            "reward_weights": np.stack([pad(r.weights, k1) for r in rs]),
            "reward_factors": tuple(
                np.stack([pad(r.factors[i], k1) for r in rs]) for i in range(len(shape))
            ),
            "transition_weights": np.stack([pad(p.weights, k2) for p in ps]),
            "transition_factors": tuple(
                np.stack([pad(p.factors[i], k2) for p in ps]) for i in range(len(shape))
            ),
            "next_state_factors": np.stack([pad(p.factors[-1], k2) for p in ps]),
        }
        active = (mmdp_kwargs["next_state_factors"] != 0) & (
            mmdp_kwargs["transition_weights"][:, None, :] != 0
        )
        slice_rank = int(active.sum(axis=2).max())
        return cls(
            **mmdp_kwargs,
            gamma=gamma,
            reward_rank=reward_rank
            if reward_rank is not None
            else int(max(np.count_nonzero(r.weights) for r in rs) or 1),
            transition_rank=transition_rank if transition_rank is not None else max(slice_rank, 1),
            structure=structure,
        )

    @classmethod
    def from_dense(
        cls,
        rewards: ArrayLike,
        transitions: ArrayLike,
        gamma: float,
        *,
        action_counts: Sequence[int] | None = None,
        layout: str = "auto",
        rescale_rewards: bool = False,
        max_entries: int | None = 10**7,
    ) -> MMDP:
        """An MMDP from dense R[s, u_1..u_n] and P[s, u_1..u_n, s'], converted to CP exactly.

        Also reads the mdptoolbox layout (P[a, s, s'], R[s, a], a flat joint action with
        the agents' ``action_counts``). See `import_dense`, which also reports the ranks
        found and their certified lower bounds.

        Examples
        --------
        >>> import numpy as np
        >>> m = MMDP.from_dense(np.full((1, 2, 2), 0.5), np.ones((1, 2, 2, 1)), 0.0)
        >>> m.action_shape, m.structure
        ((2, 2), 'imported')
        """
        return import_dense(
            rewards,
            transitions,
            gamma,
            action_counts=action_counts,
            layout=layout,
            rescale_rewards=rescale_rewards,
            max_entries=max_entries,
        ).mmdp

    def config(self) -> dict[str, Any]:
        """Sizes and declared ranks, for reports and JSON output."""
        return {
            "n_agents": self.n_agents,
            "n_actions": self.n_actions,
            "action_counts": list(self.action_shape),
            "n_states": self.n_states,
            "reward_rank": self.reward_rank,
            "transition_rank": self.transition_rank,
            "transition_components": int(self.transition_weights.shape[1]),
            "gamma": self.gamma,
            "structure": self.structure,
        }


# ---------------------------------------------------------------------- generators
def _gate_factors(
    rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
) -> NDArray[np.float64]:
    """Nonnegative per-agent factors with maximum 1 and values in [1 - 1/sqrt(n), 1].

    The range shrinks with n so that a product over n agents stays of order one (its mean is
    about exp(-sqrt(n)/2)) instead of vanishing like 2^-n for uniform [0, 1] factors.
    """
    low = 1.0 - 1.0 / math.sqrt(max(n_agents, 1))
    a = low + (1.0 - low) * rng.random(shape)
    return a / a.max(axis=-2, keepdims=True)


def _edge_gate_counts(n_states: int, k2: int) -> NDArray[np.intp]:
    """Gates m_j per cyclic edge j, as many as 1 + m_t + m_{t-1} <= k2 allows for every t.

    Even edges get ceil((k2 - 1) / 2), odd edges floor((k2 - 1) / 2); with an odd |S| the last
    edge (even, and adjacent to edge 0) gets the floor too. This maximises sum_j m_j: the
    cyclic constraint m_t + m_{t-1} <= k2 - 1 summed over t bounds it by |S| (k2 - 1) / 2,
    and these counts reach floor(|S| (k2 - 1) / 2). |S| = 1 has no edges.
    """
    if n_states == 1:
        return np.zeros(0, dtype=np.intp)
    hi, lo = -(-(k2 - 1) // 2), (k2 - 1) // 2
    counts = np.where(np.arange(n_states) % 2 == 0, hi, lo).astype(np.intp)
    if n_states % 2 == 1:
        counts[-1] = lo
    return counts


def _edge_slice_rank(counts: NDArray[np.intp]) -> int:
    """Components touching the busiest slice t: the constant, edge t and edge t-1 (cyclic)."""
    if counts.size == 0:
        return 1
    return int((1 + counts + np.roll(counts, 1)).max())


def _cyclic_edge_transitions(
    rng: np.random.Generator,
    q0: NDArray[np.float64],
    counts: NDArray[np.intp],
    n_agents: int,
    n_actions: int,
    min_prob: float,
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """Stacked CP arrays of P(s)(u, .) = q0(s) + sum_j sum_{r < m_j} c_{j,r} g_{j,r}(u) d_j.

    d_j = e_j - e_{(j+1) mod |S|} sums to zero, so every row sums to one exactly. Slice j+1
    loses at most sum_r c_{j,r} (gates lie in [0, 1]), which is a random fraction in [0.5, 1)
    of q0(j+1) - min_prob: every probability stays at least min_prob, and the gates are of
    the same order as that budget.
    """
    ns = q0.shape[0]
    edge_of = np.repeat(np.arange(counts.size), counts)  # the edge of every gate
    n_gates = edge_of.size
    cols = np.arange(n_gates)
    directions = np.zeros((ns, n_gates))
    directions[edge_of, cols] = 1.0
    directions[(edge_of + 1) % ns, cols] = -1.0
    gates = _gate_factors(rng, (n_agents, ns, n_actions, n_gates), n_agents)
    budget = q0[:, (np.arange(counts.size) + 1) % ns] - min_prob  # (S, edges)
    budget *= 0.5 + 0.5 * rng.random(budget.shape)
    c = np.empty((ns, n_gates))
    for j, m_j in enumerate(counts):
        if m_j:
            c[:, edge_of == j] = budget[:, j, None] * rng.dirichlet(np.ones(m_j), size=ns)
    weights = np.concatenate([np.ones((ns, 1)), c], axis=1)
    factors = tuple(
        np.concatenate([np.ones((ns, n_actions, 1)), gates[i]], axis=2) for i in range(n_agents)
    )
    next_state = np.concatenate(
        [q0[:, :, None], np.broadcast_to(directions, (ns, ns, n_gates))], axis=2
    )
    return weights, factors, next_state


def _shared_transitions(
    rng: np.random.Generator,
    q: NDArray[np.float64],
    n_agents: int,
    n_states: int,
    n_actions: int,
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """Stacked CP arrays of P(s)(u, .) = q_0 + sum_{r >= 1} w_r b_r(s) g_r(u) (q_r - q_0).

    ``q`` (k2, |S'|) holds the next-state distributions q_0..q_{k2-1}, shared by every state,
    as are the gates g_r(u) = prod_i a_{r,i}(u_i) in [0, 1] (maximum 1, `_gate_factors`) and
    the weights w_r (a Dirichlet draw: they sum to one); only the state factors b_r(s) in
    [0, 1] (maximum 1 over the states) differ between states. The gates' total
    sum_r w_r b_r(s) g_r(u) is at most one, so every fibre is a convex combination of the
    q_r, and the action and state effects span their whole range. Stacked over s these are
    the slices of one order-(n+2) CP tensor over (s, u_1..u_n, s') of rank k2: the state
    mode's factor is (1, b_1(s), ..., b_{k2-1}(s)).
    """
    k2 = q.shape[0]
    gates = _gate_factors(rng, (n_agents, n_actions, k2), n_agents)
    gates[:, :, 0] = 1.0  # component 0 is the constant q_0
    mix = np.concatenate([[1.0], rng.dirichlet(np.ones(k2 - 1))]) if k2 > 1 else np.ones(1)
    state_factor = rng.random((n_states, k2))
    state_factor /= state_factor.max(axis=0, keepdims=True)
    state_factor[:, 0] = 1.0
    weights = mix[None, :] * state_factor
    nxt = (q - q[:1]).T  # (S', k2): zero-sum directions q_r - q_0 ...
    nxt[:, 0] = q[0]  # ... and the intercept q_0
    factors = tuple(
        np.array(np.broadcast_to(gates[i], (n_states, n_actions, k2))) for i in range(n_agents)
    )
    return weights, factors, np.array(np.broadcast_to(nxt, (n_states, n_states, k2)))


@validate_params(
    n_agents=Int(1, MAX_AGENTS),
    n_actions=Int(1),
    n_states=Int(1),
    reward_rank=Int(1, MAX_RANK),
    transition_rank=Int(1, MAX_RANK),
    gamma=Real(0.0, 1.0, high_open=True),
    structure=Options(GENERATOR_STRUCTURES),
    min_prob=Real(0.0, 1.0, high_open=True),  # and below 1 / n_states, checked in the body
    rng=SEED,
)
def generate_mmdp(
    n_agents: int,
    n_actions: int,
    n_states: int,
    *,
    reward_rank: int = 2,
    transition_rank: int = 2,
    gamma: float = 0.9,
    structure: str = "mixture",
    min_prob: float = 1e-3,
    rng: int | np.random.Generator | None = None,
) -> MMDP:
    """Generate a random MMDP with known CP ranks (DESIGN.md, "Generator").

    Parameters
    ----------
    n_agents, n_actions, n_states : int >= 1
        n, |U| and |S|.
    reward_rank : int >= 1, default 2
        k1: R(s) = sum_{r <= k1} w_r (x)_i a_{r,i} with nonnegative factors of maximum 1 and
        weights summing to one, so every reward lies in [0, 1] without densifying.
    transition_rank : int >= 1, default 2
        k2, the rank bound of every slice P(s, s') (Assumption 2). The MMDP declares the
        largest slice rank the construction produces, which is k2 except for the
        ``"independent"`` structure with |S| = 1 (then 1).
    gamma : float in [0, 1), default 0.9
    structure : {"mixture", "independent", "shared"}, default "mixture"
        ``"mixture"``: P(s)(u, .) = q_0 + sum_{r=1}^{k2-1} g_r(u) (q_r - q_0) with rank-1 gates
        g_r(u) = w_r prod_i a_{r,i}(u_i) >= 0 and sum_r g_r(u) <= 1: an order-(n+1) CP
        tensor of rank k2 (k2 intrinsic factors of the joint action move the state).
        ``"independent"`` (cyclic edges): P(s)(u, .) = q_0 + sum_j sum_{r < m_j} c_{j,r}
        g_{j,r}(u) d_j with a full-support q_0, zero-sum directions
        d_j = e_j - e_{(j+1) mod |S|} for the |S| edges j of a cycle over the next states,
        rank-1 gates g_{j,r}(u) = prod_i a_{j,r,i}(u_i) in [0, 1] and weights c_{j,r} >= 0
        summing over r to a random fraction in [0.5, 1) of q_0(j+1) - min_prob. Slice t is
        touched by the constant, edge t and edge t-1, so it has at most 1 + m_t + m_{t-1}
        components; m_j alternates ceil((k2-1)/2), floor((k2-1)/2) around the cycle (floor
        on the last edge when |S| is odd) so that every slice stays within k2. Neighbouring
        slices share one edge's gates, but no gate touches more than two slices, and P(s) as
        an order-(n+1) tensor has 1 + sum_j m_j components
        (1 + |S| for k2 = 3), so the rank of Q^pi(s) can reach k1 + 1 + sum_j m_j, above
        k1 + k2 for |S| >= 3 and k2 >= 3, or |S| >= 4 and k2 = 2 (Theorem 1's |S| factor;
        the gates are nearly parallel, so the extra singular values are small). The declared
        transition_rank is the largest slice count produced: k2 for |S| >= 2, and 1 for
        |S| = 1 (no edges: P(s) is the constant q_0).
        ``"shared"``: the states share their factors, P(s)(u, .) = q_0 + sum_{r=1}^{k2-1}
        w_r b_r(s) g_r(u) (q_r - q_0) with the distributions q_r, gates
        g_r(u) = prod_i a_{r,i}(u_i) in [0, 1] and weights w_r (summing to one) common to
        all states, and state factors b_r(s) in [0, 1]. Stacked over s, the P(s)
        are the slices of ONE order-(n+2) CP tensor over (s, u_1..u_n, s') of rank k2 (state
        factor (1, b_1(s), ..., b_{k2-1}(s))), so the mode-s unfolding of the stacked
        transitions has rank <= k2 while |S| per-state fits see |S| separate problems. Every
        P(s) is stored as that slice, an exact CP tensor with k2 components, and every fibre
        is a convex combination of the q_r: a distribution, with each P(s) of rank <= k2 and
        each slice P(s, s') of rank <= k2 (Assumption 2 with the requested k2).
    min_prob : float in [0, 1/|S|), default 1e-3
        Every next-state probability is at least this (Assumption 3: the chain is ergodic).
    rng : int, Generator or None
        Seed; the same seed gives the same MMDP.

    Returns
    -------
    MMDP

    Examples
    --------
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> m.n_agents, m.n_actions, m.n_states, m.reward_rank, m.transition_rank
    (3, 4, 2, 2, 2)
    >>> e = generate_mmdp(4, 3, 4, transition_rank=3, structure="independent", rng=0)
    >>> e.transition_rank, e.transition_weights.shape[1]  # one gate per edge: 1 + |S|
    (3, 5)
    >>> sh = generate_mmdp(3, 4, 5, transition_rank=3, structure="shared", rng=0)
    >>> bool(np.all(sh.next_state_factors == sh.next_state_factors[0]))  # shared by all states
    True
    """
    f = "generate_mmdp"
    n, u, ns, k1, k2 = n_agents, n_actions, n_states, reward_rank, transition_rank
    if min_prob * ns >= 1:
        raise ValueError(
            f"{f}: 'n_states' times 'min_prob' must be below 1 (every next-state probability "
            f"is at least min_prob); got n_states={ns} and min_prob={min_prob:g}. Use fewer "
            f"states or a smaller min_prob (below {1.0 / ns:.3g})."
        )
    entries = ns * n * u * (k1 + k2) + ns * k2 * ns  # factor entries of R and P, all states
    if entries > MAX_GENERATED_ENTRIES:
        raise ValueError(
            f"{f}: n_agents={n}, n_actions={u}, n_states={ns}, reward_rank={k1} and "
            f"transition_rank={k2} make {entries:.3g} factor entries ({entries * 8 / 2**30:.3g} "
            f"GiB); at most {MAX_GENERATED_ENTRIES:.0e} are generated."
        )
    gen = as_generator(rng)
    r_stream, p_stream = gen.spawn(2)

    reward_weights = r_stream.dirichlet(np.ones(k1), size=ns)
    reward_factors = tuple(_gate_factors(r_stream, (ns, u, k1), n) for _ in range(n))

    def distributions(size: tuple[int, ...]) -> NDArray[np.float64]:
        q = p_stream.dirichlet(np.ones(ns), size=size)
        return min_prob + (1.0 - ns * min_prob) * q

    if structure == "mixture":
        t_weights, t_factors, next_state = _mixture_transitions(
            p_stream, distributions((ns, k2)), n, ns, u, k2
        )
    elif structure == "shared":
        t_weights, t_factors, next_state = _shared_transitions(
            p_stream, distributions((k2,)), n, ns, u
        )
    else:
        counts = _edge_gate_counts(ns, k2)
        t_weights, t_factors, next_state = _cyclic_edge_transitions(
            p_stream, distributions((ns,)), counts, n, u, min_prob
        )
        k2 = _edge_slice_rank(counts)  # declared honestly: at most the requested k2
    return MMDP(
        reward_weights=reward_weights,
        reward_factors=reward_factors,
        transition_weights=t_weights,
        transition_factors=t_factors,
        next_state_factors=next_state,
        gamma=gamma,
        reward_rank=k1,
        transition_rank=k2,
        structure=structure,
    )


def _mixture_transitions(
    rng: np.random.Generator, q: NDArray[np.float64], n: int, ns: int, u: int, k2: int
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """The "mixture" structure: P(s)(u, .) = q_0 + sum_{r >= 1} w_r g_r(u) (q_r - q_0), from
    the component distributions ``q`` (S, k2, S'); weights, gate factors, next-state factors."""
    gates = _gate_factors(rng, (n, ns, u, k2), n)
    gates[:, :, :, 0] = 1.0  # component 0 is the constant q_0
    # Weights of the gates r >= 1 sum to less than one, so sum_r g_r(u) < 1 for every u.
    mix = rng.dirichlet(np.ones(k2), size=ns)
    t_weights = mix.copy()
    t_weights[:, 0] = 1.0
    nxt = q - q[:, :1, :]
    nxt[:, 0, :] = q[:, 0, :]
    next_state = np.transpose(nxt, (0, 2, 1))  # (S, S', k2)
    return t_weights, tuple(gates[i] for i in range(n)), next_state


@validate_params(
    n_agents=Int(1, MAX_AGENTS),
    n_actions=Int(1),
    rank=Int(1, MAX_RANK),
    rng=SEED,
    max_entries=(Int(1), NONE),
)
def tensor_game(
    n_agents: int,
    n_actions: int,
    rank: int,
    *,
    rng: int | np.random.Generator | None = None,
    max_entries: int | None = 10**8,
) -> MMDP:
    """The stateless tensor game of Appendix C.3: |S| = 1, gamma = 0.

    The reward is T = sum_{r <= rank} (x)_i u_{i,r} with u_{i,r} drawn from |N(0, 1)|^|U|,
    normalised so that its maximum entry is exactly 1. Finding that maximum needs an
    exhaustive search, so the joint action space is limited to ``max_entries`` entries.

    Examples
    --------
    >>> g = tensor_game(3, 4, 2, rng=0)
    >>> g.n_states, g.gamma
    (1, 0.0)
    """
    f = "tensor_game"
    n, u, k = n_agents, n_actions, rank
    # Sizes before any allocation: the exhaustive search's entries (exactly in max_entry,
    # once the factors are known to be small), and the factors.
    limit = DEFAULT_MAX_DENSE if max_entries is None else max_entries
    if u > 1 and n * math.log2(u) > math.log2(limit) + 1:
        raise DenseSizeError(
            f"{f}: n_actions={u} and n_agents={n} make {u}^{n} joint actions; finding the "
            f"maximum searches them all, at most max_entries={limit:.3g}."
        )
    if n * u * k > MAX_GENERATED_ENTRIES:
        raise ValueError(
            f"{f}: n_agents={n}, n_actions={u} and rank={k} make {n * u * k:.3g} factor "
            f"entries; at most {MAX_GENERATED_ENTRIES:.0e} are generated."
        )
    gen = as_generator(rng)
    factors = [np.abs(gen.standard_normal((u, k))) for _ in range(n)]
    best, _ = max_entry(CPTensor((np.ones(k), factors)), max_entries=max_entries)
    weights = np.full(k, 1.0 / best)
    return MMDP(
        reward_weights=weights[None, :],
        reward_factors=tuple(fct[None] for fct in factors),
        transition_weights=np.ones((1, 1)),
        transition_factors=tuple(np.ones((1, u, 1)) for _ in range(n)),
        next_state_factors=np.ones((1, 1, 1)),
        gamma=0.0,
        reward_rank=k,
        transition_rank=1,
        structure="game",
    )


# ---------------------------------------------------------------------- dense import
@dataclass(frozen=True, eq=False)
class DenseImport:
    """Result of `import_dense`: the MMDP and the conversion it was built from.

    Attributes
    ----------
    mmdp : MMDP
        The imported model (structure "imported"), exact to 1e-12 of the largest entry.
    conversion : DenseConversion
        The layout read, the ranks found with their certified lower bounds, the largest
        entry error and the reward map (`tesseract_mb.dense.convert_dense`).
    """

    mmdp: MMDP
    conversion: DenseConversion


@validate_params(
    rewards=Checked("a dense reward array, R[s, u_1, .., u_n] or mdptoolbox's R[s, a]"),
    transitions=Checked("a dense transition array, P[s, u_1, .., u_n, s'] or P[a, s, s']"),
    gamma=Real(0.0, 1.0, high_open=True),
    action_counts=Checked("the agents' action counts (ints >= 1) or None"),
    layout=Checked("a layout of tesseract_mb.dense (e.g. 'auto')"),
    rescale_rewards=Flag(),
    max_entries=(Int(1), NONE),
)
def import_dense(
    rewards: ArrayLike,
    transitions: ArrayLike,
    gamma: float,
    *,
    action_counts: Sequence[int] | None = None,
    layout: str = "auto",
    rescale_rewards: bool = False,
    max_entries: int | None = 10**7,
) -> DenseImport:
    """Import a dense model as an exact CP `MMDP` (`tesseract_mb.dense.convert_dense`).

    Parameters are those of `convert_dense`, and ``gamma`` in [0, 1).

    Examples
    --------
    >>> import numpy as np
    >>> p = np.full((2, 3, 3, 2), 0.5)                      # |S| = 2, two agents, 3 actions
    >>> r = np.broadcast_to(np.linspace(0, 1, 3), (2, 3, 3))  # depends on agent 1 only
    >>> imp = import_dense(r, p, 0.9)
    >>> imp.mmdp.action_shape, imp.conversion.reward_ranks.tolist()
    ((3, 3), [1, 1])
    """
    f = "import_dense"
    conv = convert_dense(
        rewards,
        transitions,
        action_counts=action_counts,
        layout=layout,
        rescale_rewards=rescale_rewards,
        max_entries=max_entries,
        func=f,
    )
    mmdp = MMDP.from_cp(conv.rewards, conv.transitions, gamma, structure="imported")
    return DenseImport(mmdp, conv)


# ---------------------------------------------------------------------- files
_MMDP_ARRAYS = ("reward_weights", "transition_weights", "next_state_factors")


@validate_params(mmdp=Instance(MMDP, "an MMDP"), path=PATH)
def save_mmdp(mmdp: MMDP, path: str | Path) -> Path:
    """Save to a single ``.npz`` file (written to a temporary file, then renamed)."""
    arrays: dict[str, Any] = {
        "format": np.array(MMDP_FORMAT),
        "format_version": np.array(MMDP_FORMAT_VERSION),
        "gamma": np.array(mmdp.gamma),
        "reward_rank": np.array(mmdp.reward_rank),
        "transition_rank": np.array(mmdp.transition_rank),
        "structure": np.array(mmdp.structure),
    }
    if len(set(mmdp.action_shape)) == 1:
        arrays["reward_factors"] = np.stack(mmdp.reward_factors)
        arrays["transition_factors"] = np.stack(mmdp.transition_factors)
    else:  # agents with different action counts: one array per agent (format version 2)
        arrays["format_version"] = np.array(MMDP_RAGGED_FORMAT_VERSION)
        for i in range(mmdp.n_agents):
            arrays[f"reward_factors_{i}"] = mmdp.reward_factors[i]
            arrays[f"transition_factors_{i}"] = mmdp.transition_factors[i]
    for name in _MMDP_ARRAYS:
        arrays[name] = getattr(mmdp, name)
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


@validate_params(path=PATH)
def load_mmdp(path: str | Path) -> MMDP:
    """Load and fully validate an MMDP saved by `save_mmdp` (no pickles are read)."""
    data = open_npz(path, MMDP_FORMAT, (MMDP_FORMAT_VERSION, MMDP_RAGGED_FORMAT_VERSION), "MMDP")
    needed = [*_MMDP_ARRAYS, "gamma", "reward_rank", "transition_rank", "structure"]
    stacked = int(data["format_version"]) == MMDP_FORMAT_VERSION
    agents = sum(1 for k in data if k.startswith("reward_factors_"))
    if stacked:
        needed += ["reward_factors", "transition_factors"]
    else:
        kinds = ("reward", "transition")
        needed += [f"{kind}_factors_{i}" for kind in kinds for i in range(max(agents, 1))]
    missing = [k for k in needed if k not in data]
    if missing:
        raise ValueError(f"MMDP file {str(path)!r} is missing the fields {missing}.")
    if stacked:
        reward_factors = tuple(data["reward_factors"])
        transition_factors = tuple(data["transition_factors"])
    else:
        reward_factors = tuple(data[f"reward_factors_{i}"] for i in range(agents))
        transition_factors = tuple(data[f"transition_factors_{i}"] for i in range(agents))
    for key in ("gamma", "reward_rank", "transition_rank", "structure"):
        if data[key].shape != ():
            raise ValueError(
                f"MMDP file {str(path)!r} is invalid: the field {key!r} must be a scalar. "
                f"Got shape {data[key].shape}."
            )
    if data["structure"].dtype.kind != "U" or str(data["structure"]) not in SAVED_STRUCTURES:
        raise ValueError(
            f"MMDP file {str(path)!r} is invalid: the field 'structure' must be one of "
            f"{', '.join(SAVED_STRUCTURES)}; got {data['structure']!r}."
        )
    arrays = {
        "reward_weights": data["reward_weights"],
        "transition_weights": data["transition_weights"],
        "next_state_factors": data["next_state_factors"],
    }
    arrays.update({f"reward_factors[{i}]": f for i, f in enumerate(reward_factors)})
    arrays.update({f"transition_factors[{i}]": f for i, f in enumerate(transition_factors)})
    for key, arr in arrays.items():
        if arr.dtype.kind != "f" or arr.dtype.itemsize < 4:
            raise ValueError(
                f"MMDP file {str(path)!r} is invalid: the field {key!r} must hold real floats "
                f"(float32 or float64); got dtype {arr.dtype}."
            )
    try:
        # .item() hands MMDP the stored Python scalar, so its type checks apply (a rank of
        # 2.5 or a string gamma is rejected instead of being truncated or coerced by int()).
        return MMDP(
            reward_weights=data["reward_weights"],
            reward_factors=reward_factors,
            transition_weights=data["transition_weights"],
            transition_factors=transition_factors,
            next_state_factors=data["next_state_factors"],
            gamma=data["gamma"].item(),
            reward_rank=data["reward_rank"].item(),
            transition_rank=data["transition_rank"].item(),
            structure=data["structure"].item(),
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"MMDP file {str(path)!r} is invalid: {exc}") from exc
