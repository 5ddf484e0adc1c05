"""Dense reference arithmetic behind `tesseract_mb.theory`'s sup-norm measurements.

R (|S|, *U), P (|S|, *U, |S|) and Q^pi as dense arrays, for small problems, and the measured
side of the paper's Section 4 computed from them: Lemma 1's TV (`transition_errors`,
`policy_mixture_tv`), Theorem 3's evaluation error (`dense_evaluation`) and the dense side of
Theorem 1's rank certificate (`certificate_sides`, `unfolding_ranks`), with the records the
measurements return (`RankCertificate`, `TransitionTV`, `EvaluationError`). A maximum over
every joint action cannot avoid visiting every joint action, so every array is built behind
the package's dense size guard (``max_entries``), as DESIGN.md ("Never densify") prescribes.

This module evaluates no bound: `tesseract_mb.theory` computes the bounds, fills them into
the records, and re-exports the public names of this module; import them from there.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import (
    NONE,
    Checked,
    Flag,
    Implements,
    Int,
    Real,
    check_float,
    validate_params,
)
from .cp import CPTensor, check_dense_size, cp_shape, to_dense
from .estimators.errors import _native
from .exceptions import NonPositiveRowSumError
from .mmdp import MMDP
from .planning import as_planning_model
from .policies import check_policy
from .protocols import Model
from .sparse import SparseTensor

__all__ = [
    "DEFAULT_MAX_THEORY_ENTRIES",
    "DEFAULT_RANK_RTOL",
    "MAX_UNFOLDING_ORDER",
    "EvaluationError",
    "RankCertificate",
    "TransitionTV",
    "dense_model",
    "dense_q_values",
    "unfolding_ranks",
]

#: Largest dense model (|S| |U|^n |S| entries) the sup-norm references build unless told.
DEFAULT_MAX_THEORY_ENTRIES = 10**6

#: Relative singular-value tolerance of the unfolding ranks: sigma > rtol * sigma_max.
DEFAULT_RANK_RTOL = 1e-11
#: Largest order `unfolding_ranks` accepts: an order-d tensor has 2^(d-1) - 1 unfoldings,
#: one SVD each (2^15 of them at order 16, even when every mode has size one).
MAX_UNFOLDING_ORDER = 16

# Parameter declarations shared with `tesseract_mb.theory`.
GAMMA_PARAM = Real(0.0, 1.0, high_open=True)
POSITIVE_PARAM = Real(0.0, low_open=True)
MAX_ENTRIES_PARAM = (Int(1), NONE)
MODEL_PARAM = Implements(
    Model,
    "a Model (an MMDP or an estimator's model, with per-state CP 'rewards' and 'transitions')",
)


# ====================================================================== the model's tensors
def model_tensors(model: Model) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """The model's tensors: sparse tables where it has them (exact), else its CP tensors.

    Every caller declares its model parameter a `Model` (checked before the body runs).
    """
    rewards, transitions = _native(model)
    if all(isinstance(t, SparseTensor) for t in (*rewards, *transitions)):
        return tuple(rewards), tuple(transitions)
    pm = as_planning_model(model, gamma=0.0)
    return pm.rewards, pm.transitions


def _tensor_shape(t: Any) -> tuple[int, ...]:
    return tuple(t.shape) if isinstance(t, SparseTensor) else cp_shape(t)


def check_pair(truth: MMDP, estimate: Model) -> None:
    """The estimate's sizes against the truth's (both declared by the caller: MMDP, Model)."""
    rewards, _ = model_tensors(estimate)
    if len(rewards) != truth.n_states or _tensor_shape(rewards[0]) != truth.action_shape:
        raise ValueError(
            f"The estimate has {len(rewards)} states of shape {_tensor_shape(rewards[0])}; the "
            f"truth has {truth.n_states} of shape {truth.action_shape}."
        )


def _to_dense(t: Any) -> NDArray[np.float64]:
    """Dense array of a sparse or CP tensor; the caller has already applied the size guard."""
    if isinstance(t, SparseTensor):
        return t.to_dense(max_entries=None)
    return to_dense(t, max_entries=math.prod(cp_shape(t)))


@validate_params(model=MODEL_PARAM, max_entries=MAX_ENTRIES_PARAM)
def dense_model(
    model: Model, *, max_entries: int | None = DEFAULT_MAX_THEORY_ENTRIES
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """R (|S|, *U) and P (|S|, *U, |S|) as dense arrays: a reference for small problems.

    ``model`` is any `Model` (an MMDP, an estimate; a tabular estimate's sparse tables are
    densified directly, with their fill values). Refused above ``max_entries`` entries of P.
    """
    return _dense_model(model, max_entries)


def _dense_model(
    model: Model, max_entries: int | None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`dense_model` of a checked model (the measurements call it without re-checking)."""
    rewards, transitions = model_tensors(model)
    shape = _tensor_shape(rewards[0])
    ns = len(rewards)
    check_dense_size((ns, *shape, ns), max_entries, what="model (theory reference)")
    r = np.stack([_to_dense(t) for t in rewards])
    p = np.stack([_to_dense(t) for t in transitions])
    return r, p


# ====================================================================== dense arithmetic
def _joint_policy(
    pi: NDArray[np.float64], shape: tuple[int, ...] | None = None
) -> NDArray[np.float64]:
    """pi(u | s) = prod_i pi_i(u_i | s) as a dense (|S|, *U) array (small problems only).

    ``shape`` (|U_1|, ..., |U_n|) drops the padding of agents with fewer actions.
    """
    ns, n, u = pi.shape
    shape = shape or (u,) * n
    out = pi[:, 0, : shape[0]]
    for i in range(1, n):
        out = out[..., None] * pi[:, i, : shape[i]].reshape((ns,) + (1,) * i + (-1,))
    return out


def _dense_values(
    r: NDArray[np.float64], p: NDArray[np.float64], joint: NDArray[np.float64], gamma: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Q (|S|, *U) and V (|S|,) of dense R, P (rows need not be distributions) and pi."""
    ns = r.shape[0]
    jf = joint.reshape(ns, -1)
    r_pi = np.einsum("su,su->s", jf, r.reshape(ns, -1))
    p_pi = np.einsum("su,sut->st", jf, p.reshape(ns, jf.shape[1], ns))
    v = np.linalg.solve(np.eye(ns) - gamma * p_pi, r_pi)
    q = r + gamma * (p @ v)
    return q, v


def _row_f(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lemma 1's f = 1 / sum_{s'} P-hat(s' | s, u) at every (s, u); refuses non-positive sums."""
    sums = p.sum(axis=-1)
    bad = np.argwhere(~(sums > 0))
    if bad.size:
        s, *u = (int(x) for x in bad[0])
        raise NonPositiveRowSumError(
            f"P-hat({s})(u={tuple(u)}, .) sums to {sums[tuple(bad[0])]:.3g}: Lemma 1's "
            "f = 1 / sum needs a positive row sum."
        )
    return 1.0 / sums


def _dense_eps(
    r_hat: NDArray[np.float64],
    p_hat: NDArray[np.float64],
    r: NDArray[np.float64],
    p: NDArray[np.float64],
) -> tuple[float, float]:
    """`model_eps` from dense arrays: exact to rounding, even for tiny errors."""
    ns = r.shape[0]
    eps_r = float(np.sqrt(((r_hat - r) ** 2).reshape(ns, -1).sum(axis=1)).max())
    dp = np.moveaxis(p_hat - p, -1, 1).reshape(ns, ns, -1)  # (s, s', joint actions)
    eps_p = float(np.sqrt((dp**2).sum(axis=2)).max())
    return eps_r, eps_p


@validate_params(
    model=MODEL_PARAM,
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions for the model"),
    gamma=(GAMMA_PARAM, NONE),
    normalise=Flag(),
    max_entries=MAX_ENTRIES_PARAM,
)
def dense_q_values(
    model: Model,
    policy: ArrayLike,
    *,
    gamma: float | None = None,
    normalise: bool = False,
    max_entries: int | None = DEFAULT_MAX_THEORY_ENTRIES,
) -> NDArray[np.float64]:
    """Q^pi (|S|, *U) by dense arrays, independent of the CP planner: a test reference.

    V^pi solves (I - gamma P^pi) V = R^pi with P^pi(s, s') = sum_u pi(u|s) P(s)(u, s'), then
    Q^pi = R + gamma P V. ``normalise=True`` first divides every row P(s)(u, .) by its sum
    (Lemma 1's P' = f P-hat, for estimates whose rows do not sum to one).
    """
    return _dense_q_values(model, policy, gamma, normalise, max_entries)


def _dense_q_values(
    model: Model,
    policy: ArrayLike,
    gamma: float | None,
    normalise: bool,
    max_entries: int | None,
) -> NDArray[np.float64]:
    """`dense_q_values` of checked parameters (`certificate_sides` calls it directly)."""
    f = "dense_q_values"
    if gamma is None:
        gamma = getattr(model, "gamma", None)
        if gamma is None:
            raise ValueError(
                f"The 'gamma' parameter of {f} is needed: the model does not carry a discount."
            )
        gamma = check_float(gamma, "gamma", low=0.0, high=1.0, high_open=True, func=f)
    r, p = _dense_model(model, max_entries)
    ns, shape = r.shape[0], r.shape[1:]
    pi = check_policy(policy, n_states=ns, action_counts=shape)
    if normalise:
        p = p * _row_f(p)[..., None]
    return _dense_values(r, p, _joint_policy(pi, shape), gamma)[0]


# ====================================================================== Theorem 1, dense side
@validate_params(
    tensor=Checked("a dense array of order 2..max_order"),
    rtol=POSITIVE_PARAM,
    max_order=Int(2, MAX_UNFOLDING_ORDER),
)
def unfolding_ranks(
    tensor: ArrayLike, *, rtol: float = DEFAULT_RANK_RTOL, max_order: int = 10
) -> dict[tuple[int, ...], int]:
    """Matrix rank of every unfolding of a dense tensor: {row modes: rank}.

    Every bipartition of the modes is one matricisation (row modes containing mode 0, so each
    split appears once); the CP rank is at least each of these ranks, the most square split
    usually giving the largest. A singular value counts when it exceeds ``rtol`` times the
    largest one of that unfolding.
    """
    f = "unfolding_ranks"
    try:
        t = np.asarray(tensor, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(
            f"The 'tensor' parameter of {f} must be a dense array of floats. "
            f"Got {type(tensor).__name__} instead."
        ) from None
    if t.ndim < 2 or t.ndim > max_order:
        raise ValueError(
            f"The 'tensor' parameter of {f} must be of order 2..{max_order} (max_order); "
            f"got order {t.ndim} (shape {t.shape})."
        )
    if not np.all(np.isfinite(t)):
        raise ValueError(f"The 'tensor' parameter of {f} contains NaN or infinity.")
    out: dict[tuple[int, ...], int] = {}
    others = range(1, t.ndim)
    for size in range(0, t.ndim - 1):
        for extra in itertools.combinations(others, size):
            rows = (0, *extra)
            cols = tuple(m for m in range(t.ndim) if m not in rows)
            mat = np.transpose(t, rows + cols).reshape(math.prod(t.shape[m] for m in rows), -1)
            sv = np.linalg.svd(mat, compute_uv=False)
            out[rows] = int(np.count_nonzero(sv > rtol * sv[0])) if sv[0] > 0 else 0
    return out


@dataclass(frozen=True, eq=False)
class RankCertificate:
    """Both sides of Theorem 1 for one (model, policy).

    Attributes
    ----------
    q : tuple of CPTensor
        Q^pi(s) in its explicit CP form (R(s) then P(s) contracted over s' by V^pi).
    components : int array (|S|,)
        Components of each certificate: an upper bound on rank(Q^pi(s)).
    certificate_error : float
        max |Q_cert - Q_dense| over (s, u) against an independent dense Q^pi.
    lower_bounds : int array (|S|,)
        Largest unfolding rank of each dense Q^pi(s): a lower bound on its CP rank.
    square_ranks : int array (|S|,)
        Rank of the most square unfolding (the first floor(n/2) modes as rows).
    bound : int
        k1 + k2 |S| with the model's declared ranks.
    sharp : int array (|S|,)
        k1(s) + rank(P(s)) (`sharp_rank_bound`).
    """

    q: tuple[CPTensor, ...]
    components: NDArray[np.int64]
    certificate_error: float
    lower_bounds: NDArray[np.int64]
    square_ranks: NDArray[np.int64]
    bound: int
    sharp: NDArray[np.int64]


def certificate_sides(
    mmdp: MMDP,
    policy: ArrayLike,
    certificate: tuple[CPTensor, ...],
    rtol: float,
    max_entries: int | None,
) -> tuple[float, NDArray[np.int64], NDArray[np.int64]]:
    """The dense side of `theory.rank_certificate` for the CP form ``certificate`` of Q^pi.

    Returns max |Q_cert - Q_dense| over (s, u) against the dense Q^pi, and per state the
    largest unfolding rank of the dense Q^pi(s) and that of its most square unfolding.
    """
    n = mmdp.n_agents
    dense = _dense_q_values(mmdp, policy, None, False, max_entries)
    cert = np.stack([_to_dense(q) for q in certificate])
    lows, squares = [], []
    for s in range(mmdp.n_states):
        if n >= 2:
            ranks = unfolding_ranks(dense[s], rtol=rtol, max_order=max(n, 2))
            lows.append(max(ranks.values()))
            squares.append(ranks[tuple(range(n // 2))])
        else:
            rank1 = int(np.abs(dense[s]).max() > 0)
            lows.append(rank1)
            squares.append(rank1)
    return (
        float(np.abs(cert - dense).max()),
        np.array(lows, dtype=np.int64),
        np.array(squares, dtype=np.int64),
    )


# ====================================================================== Lemma 1, Theorem 3
@dataclass(frozen=True, eq=False)
class TransitionTV:
    """Lemma 1 at every (s, u): the measured TV, f, and the bound.

    Attributes
    ----------
    tv : float array (|S|, *U)
        TV(P'(.|s, u), P(.|s, u)) with P' = f P-hat.
    f : float array (|S|, *U)
        1 / sum_{s'} P-hat(s' | s, u).
    eps : float
        max_{s,s'} ||P-hat(s, s') - P(s, s')||_F.
    bound : float array (|S|, *U)
        (|1 - f| + f |S| eps) / 2.
    f_interval : (float, float)
        Lemma 1's range for f given eps.
    policy_tv, policy_bound : float arrays (|S|,), or None without a policy
        TV(P^pi(.|s), P'^pi(.|s)) and the bound at the worst f of the state.
    """

    tv: NDArray[np.float64]
    f: NDArray[np.float64]
    eps: float
    bound: NDArray[np.float64]
    f_interval: tuple[float, float]
    policy_tv: NDArray[np.float64] | None
    policy_bound: NDArray[np.float64] | None


def transition_errors(
    truth: MMDP, estimate: Model, max_entries: int | None
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, NDArray[np.float64]]:
    """The measured side of Lemma 1: (tv, f, eps, P' - P) at every (s, u), P' = f P-hat.

    eps is max_{s,s'} ||P-hat(s, s') - P(s, s')||_F from the dense arrays (exact to
    rounding; `model_eps`'s Gram-matrix distances lose absolute accuracy near zero).
    """
    check_pair(truth, estimate)
    r_hat, p_hat = _dense_model(estimate, max_entries)
    r, p = _dense_model(truth, max_entries)
    _, eps = _dense_eps(r_hat, p_hat, r, p)
    f = _row_f(p_hat)
    diff = p_hat * f[..., None] - p
    tv = 0.5 * np.abs(diff).sum(axis=-1)
    return tv, f, eps, diff


def policy_mixture_tv(
    truth: MMDP, diff: NDArray[np.float64], policy: ArrayLike
) -> NDArray[np.float64]:
    """TV(P^pi(.|s), P'^pi(.|s)) at every state, from ``diff`` = P' - P (`transition_errors`)."""
    ns = truth.n_states
    pi = check_policy(policy, n_states=ns, action_counts=truth.action_shape)
    jf = _joint_policy(pi, truth.action_shape).reshape(ns, -1)
    flat = (ns, jf.shape[1], ns)
    mixed = np.einsum("su,sut->st", jf, diff.reshape(flat))
    return 0.5 * np.abs(mixed).sum(axis=-1)


@dataclass(frozen=True)
class EvaluationError:
    """Theorem 3 for one (truth, estimate, policy).

    Attributes
    ----------
    sup_error : float
        max over (s, u) of |Q^pi_{P,R} - Q^pi_{P',R-hat}|, P' = f P-hat.
    argmax : tuple of int
        (s, u_1, ..., u_n) where it is attained.
    eps, eps_reward, eps_transition : float
        eps = max(eps_reward, eps_transition) (`model_eps`).
    f_min, f_max : float
        Range of f over (s, u).
    bound : float
        Theorem 3 at the worst f (the bound is convex in f, so an end of the range).
    first_term, second_term : float
        The transition part (at the worst f) and eps / (1 - gamma).
    gamma : float
    reward_sup_error, transition_sup_error : float
        Entry-wise errors max |R-hat - R| and max |P-hat - P| over (s, u, s'). The proof only
        uses entry-wise errors, so Theorem 3 also holds with eps replaced by their maximum.
    min_probability : float
        Smallest entry of P' = f P-hat. Below zero the estimate is signed, outside the proof's
        premise that P' is a distribution (see `theorem3_bound`).
    """

    sup_error: float
    argmax: tuple[int, ...]
    eps: float
    eps_reward: float
    eps_transition: float
    f_min: float
    f_max: float
    bound: float
    first_term: float
    second_term: float
    gamma: float
    reward_sup_error: float
    transition_sup_error: float
    min_probability: float

    @property
    def signed(self) -> bool:
        """Whether P' has a negative entry (Theorem 3's proof then does not apply)."""
        return self.min_probability < 0

    @property
    def tightness(self) -> float:
        """sup_error / bound (at most 1 when Theorem 3 holds)."""
        return self.sup_error / self.bound if self.bound > 0 else math.inf


@dataclass(frozen=True)
class DenseEvaluation:
    """The measured side of Theorem 3 (the fields of `theory.EvaluationError` it shares)."""

    sup_error: float
    argmax: tuple[int, ...]
    eps_reward: float
    eps_transition: float
    f_min: float
    f_max: float
    reward_sup_error: float
    transition_sup_error: float
    min_probability: float


def dense_evaluation(
    truth: MMDP, estimate: Model, policy: ArrayLike, gamma: float, max_entries: int | None
) -> DenseEvaluation:
    """max over (s, u) of |Q^pi_{P,R} - Q^pi_{P',R-hat}| (P' = f P-hat), and what it needs.

    Q^pi_{P',R-hat} is evaluated on the estimate with every row normalised (Lemma 1's
    P' = f P-hat, as Theorem 3's proof does), both with discount ``gamma``.
    """
    check_pair(truth, estimate)
    r_true, p_true = _dense_model(truth, max_entries)
    r_hat, p_hat = _dense_model(estimate, max_entries)
    eps_r, eps_p = _dense_eps(r_hat, p_hat, r_true, p_true)
    pi = check_policy(policy, n_states=truth.n_states, action_counts=truth.action_shape)
    joint = _joint_policy(pi, truth.action_shape)
    q_true = _dense_values(r_true, p_true, joint, gamma)[0]
    f = _row_f(p_hat)
    p_norm = p_hat * f[..., None]
    q_hat = _dense_values(r_hat, p_norm, joint, gamma)[0]
    diff = np.abs(q_true - q_hat)
    where = tuple(int(x) for x in np.unravel_index(int(np.argmax(diff)), diff.shape))
    return DenseEvaluation(
        sup_error=float(diff[where]),
        argmax=where,
        eps_reward=eps_r,
        eps_transition=eps_p,
        f_min=float(f.min()),
        f_max=float(f.max()),
        reward_sup_error=float(np.abs(r_hat - r_true).max()),
        transition_sup_error=float(np.abs(p_hat - p_true).max()),
        min_probability=float(p_norm.min()),
    )
