"""The `MMDP` model: per-state CP rewards and transitions, stacked and validated.

The `MMDP` class (per-state views, batched evaluation and sampling, validation, `from_cp`,
`from_dense`), `import_dense` that `MMDP.from_dense` calls, and the structure names; the
generators (`_mmdp_generators`) and the files (`mmdp`) build on it, `tesseract_mb.mmdp`
re-exports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import (
    NONE,
    PROB_TOL,
    Checked,
    Flag,
    Int,
    Options,
    Real,
    as_real,
    check_float,
    check_int,
    check_param,
    validate_params,
)
from .cp import CPTensor, as_cp, cp_shape
from .dense import DenseConversion, convert_dense
from .protocols import check_batch

Structure = Literal["mixture", "independent", "shared"]
#: The per-state transition structures (the theory checks iterate over these).
STRUCTURES: tuple[str, ...] = ("mixture", "independent")
#: Every structure `generate_mmdp` builds: the per-state ones and ``"shared"`` (one CP tensor
#: over (s, u, s') whose slices are the P(s)).
GENERATOR_STRUCTURES: tuple[str, ...] = (*STRUCTURES, "shared")


#: Every ``structure`` an MMDP file may carry: the generators', tensor games', imported
#: dense models' and hand-built (`MMDP.from_cp`) ones.
SAVED_STRUCTURES: tuple[str, ...] = (*GENERATOR_STRUCTURES, "game", "imported", "custom")


#: Joint-action spaces up to this size are checked exhaustively; larger ones on random entries.
EXHAUSTIVE_CHECK_LIMIT = 2**17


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
        >>> from tesseract_mb import generate_mmdp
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
