"""The paper's Section 4 as code: each bound as a function, and the quantity it limits, measured.

Bounds (the equation each implements is cited in its docstring):

- `theorem1_bound` and `sharp_rank_bound`: rank(Q^pi(s)) <= k1 + k2 |S|, and the
  sharper k1 + rank(P(s)) that the CP form of T^pi gives (DESIGN.md, "Planner").
- `corollary1_bound`: ||Q_t - Q^pi|| <= gamma^t ||Q_0 - Q^pi|| at sufficient rank.
- `lemma1_f_interval`, `lemma1_bound`: the total variation bound of Lemma 1.
- `theorem3_bound`: the policy-evaluation error bound of Theorem 3.
- `theorem2_policy_floor` (Eq. 4's Delta) and `theorem2_terms` (the N0 of
  Appendix A.1: t_mix + max{2 M N1, 2 N2 / Delta, N3}), with the unknown problem-dependent
  constants as explicit arguments.

Measurements:

- `rank_certificate`: Q^pi(s) in its explicit CP form (an upper bound on its rank),
  checked against a dense Q^pi, and lower bounds on its rank from the matrix ranks of its
  unfoldings (`unfolding_ranks`).
- `model_eps`: the largest Frobenius error over R-hat(s) and P-hat(s, s'), the eps of
  Lemma 1 and Theorem 3, in CP / sparse form without densifying.
- `transition_tv`: Lemma 1's f and total variation distance at every (s, u).
- `evaluation_error`: sup over (s, u) of |Q^pi_{P,R} - Q^pi_{P-hat,R-hat}|.

Sup-norm quantities (a maximum over every joint action) cannot avoid visiting every joint
action, so `transition_tv`, `evaluation_error` and the dense side of
`rank_certificate` are references for small problems behind the package's dense size
guard (``max_entries``), as DESIGN.md ("Never densify") prescribes for dense code.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import (
    MAX_ITER,
    MAX_RANK,
    NONE,
    Checked,
    Flag,
    Implements,
    Instance,
    Int,
    Real,
    as_real,
    check_float,
    validate_params,
)
from .cp import CPTensor, as_cp, check_dense_size, cp_shape, to_dense
from .estimators.errors import _native
from .exceptions import NonPositiveRowSumError
from .mmdp import MMDP
from .planning import as_planning_model, evaluate_policy
from .policies import check_policy, state_transition_matrix, stationary_distribution
from .protocols import Model
from .sparse import SparseTensor, frobenius_distance, frobenius_norm, tensor_slice

__all__ = [
    "Coherence",
    "EvaluationError",
    "NonPositiveRowSumError",
    "RankCertificate",
    "Theorem2Terms",
    "TransitionTV",
    "coherence",
    "component_count",
    "corollary1_bound",
    "dense_model",
    "dense_q_values",
    "evaluation_error",
    "lemma1_bound",
    "lemma1_f_interval",
    "mixing_time",
    "model_eps",
    "rank_certificate",
    "sharp_rank_bound",
    "theorem1_bound",
    "theorem2_policy_floor",
    "theorem2_terms",
    "theorem3_bound",
    "transition_tv",
    "unfolding_ranks",
]

#: Largest dense model (|S| |U|^n |S| entries) the sup-norm references build unless told.
DEFAULT_MAX_THEORY_ENTRIES = 10**6

#: Relative singular-value tolerance of the unfolding ranks: sigma > rtol * sigma_max.
DEFAULT_RANK_RTOL = 1e-11
#: Largest order `unfolding_ranks` accepts: an order-d tensor has 2^(d-1) - 1 unfoldings,
#: one SVD each (2^15 of them at order 16, even when every mode has size one).
MAX_UNFOLDING_ORDER = 16

_GAMMA = Real(0.0, 1.0, high_open=True)
_MODEL = Implements(
    Model,
    "a Model (an MMDP or an estimator's model, with per-state CP 'rewards' and 'transitions')",
)
_MMDP = Instance(MMDP, "an MMDP")
_POLICY = Checked("an (|S|, n, |U|) array of per-agent distributions for the MMDP")
_CP = Checked("a CP tensor (weights, factors)")
_F = Checked("a positive finite float or an array of them (f = 1 / row sum of P-hat)")
_MAX_ENTRIES = (Int(1), NONE)


# ====================================================================== bounds
@validate_params(reward_rank=Int(1), transition_rank=Int(1), n_states=Int(1))
def theorem1_bound(reward_rank: int, transition_rank: int, n_states: int) -> int:
    """Theorem 1: rank(Q^pi(s)) <= k1 + k2 |S| for every state and every policy.

    k1 bounds the CP rank of every R(s) (Assumption 1), k2 that of every slice P(s, s')
    (Assumption 2); the proof unrolls T^pi Q(s) = R(s) + gamma sum_{s'} V(s') P(s, s') and
    uses the sub-additivity of the CP rank.
    """
    return reward_rank + transition_rank * n_states


@validate_params(cp=_CP)
def component_count(cp: CPTensor) -> int:
    """Non-zero components (weight times factor-column norms): an upper bound on the CP rank.

    A component with a non-zero weight but a zero factor column (e.g. a next-state column
    of P(s) that touches no slice P(s, s')) is the zero tensor and is not counted; counting
    it could make `sharp_rank_bound` exceed k1 + k2 |S|.
    """
    return _component_count(cp)


def _component_count(cp: CPTensor) -> int:
    """`component_count` without the parameter declaration (called once per state)."""
    cp = as_cp(cp)
    norms = np.prod([np.linalg.norm(f, axis=0) for f in cp.factors], axis=0)
    return int(np.count_nonzero(cp.weights * norms))


@validate_params(model=_MODEL)
def sharp_rank_bound(model: Model) -> NDArray[np.int64]:
    """k1(s) + rank(P(s)) for every state: the sharper form of Theorem 1 (DESIGN.md).

    T^pi Q(s) concatenates R(s) with P(s) contracted over s' by V, so its CP rank is at most
    the number of components of R(s) plus that of the order-(n+1) tensor P(s), whatever Q
    and pi are; this never exceeds k1 + k2 |S| (each slice of P(s) has rank <= k2).
    Component counts (non-zero weights) stand in for the ranks, so the bound is what the
    model's own CP form certifies.
    """
    return _sharp_rank_bound(model)


def _sharp_rank_bound(model: Model) -> NDArray[np.int64]:
    """`sharp_rank_bound` of a checked model (`rank_certificate` calls it directly)."""
    pm = as_planning_model(model, gamma=0.0)
    return np.array(
        [
            _component_count(r) + _component_count(p)
            for r, p in zip(pm.rewards, pm.transitions, strict=True)
        ],
        dtype=np.int64,
    )


@validate_params(
    initial_error=Real(0.0),
    gamma=_GAMMA,
    t=Checked("an iteration count or an array of them"),
)
def corollary1_bound(initial_error: float, gamma: float, t: int | ArrayLike) -> Any:
    """Corollary 1.1: for k >= k1 + k2 |S|, ||Q_t - Q^pi||_inf <= gamma^t ||Q_0 - Q^pi||_inf.

    At sufficient rank Pi_k leaves T^pi Q unchanged (Theorem 1), and T^pi is a
    gamma-contraction in the sup norm over (s, u), so the iteration converges geometrically.
    """
    return initial_error * np.power(gamma, np.asarray(t, dtype=float))


@validate_params(eps=Real(0.0), n_states=Int(1))
def lemma1_f_interval(eps: float, n_states: int) -> tuple[float, float]:
    """Lemma 1's range of f = 1 / sum_{s'} P-hat(s' | s, u): [1 / (1 + eps |S|), 1 / (1 - eps |S|)].

    Each of the |S| entries of P-hat(. | s, u) is within eps of the true one (an entry is
    bounded by the Frobenius error of its slice), so the row sum is within eps |S| of one. The
    upper end is infinite when eps |S| >= 1.
    """
    ns = n_states
    return 1.0 / (1.0 + eps * ns), (1.0 / (1.0 - eps * ns) if eps * ns < 1 else math.inf)


def _f_array(f: float | ArrayLike, *, func: str) -> NDArray[np.float64]:
    allowed = "a positive finite float or an array of them (f = 1 / row sum of P-hat)"
    arr = as_real(f, "f", func)  # strings, complex, ragged and huge ints refused
    bad = ~(np.isfinite(arr) & (arr > 0))
    if np.any(bad):
        where = np.unravel_index(int(np.argmax(bad)), arr.shape) if arr.ndim else ()
        got = repr(float(arr[where]))
        if where:
            got += f" at index {tuple(int(i) for i in where)}"
        raise ValueError(f"The 'f' parameter of {func} must be {allowed}. Got {got} instead.")
    return arr


@validate_params(f=_F, eps=Real(0.0), n_states=Int(1))
def lemma1_bound(f: float | ArrayLike, eps: float, n_states: int) -> Any:
    """Lemma 1: TV(P'(.|s, u), P(.|s, u)) <= (|1 - f| + f |S| eps) / 2, with P' = f P-hat.

    ``f`` may be an array (one value per (s, u)); the bound is returned with its shape. For a
    policy pi, TV(P^pi(.|s), P'^pi(.|s)) obeys the same bound with the worst f of the state.
    """
    fa = _f_array(f, func="lemma1_bound")
    out = 0.5 * (np.abs(1.0 - fa) + fa * n_states * eps)
    return float(out) if out.ndim == 0 else out


@validate_params(f=_F, eps=Real(0.0), n_states=Int(1), gamma=_GAMMA, first_term=Flag())
def theorem3_bound(
    f: float | ArrayLike, eps: float, n_states: int, gamma: float, *, first_term: bool = True
) -> Any:
    """Theorem 3: |Q^pi_{P,R} - Q^pi_{P-hat,R-hat}| <= (|1-f| + f|S|eps) gamma / (2 (1-gamma)^2)
    + eps / (1 - gamma), for every (s, u) and every policy.

    The first term is the transition error propagated through the horizon (Lemma 1 at every
    step), the second the reward error. ``first_term=False`` drops the first term: a
    deliberately wrong bound, for showing that the checks catch violations.

    The proof treats P' = f P-hat as a distribution, so the bound needs P-hat >= 0. The ALS
    and RTPM estimates can have negative entries; then gamma P' can have a spectral radius
    above one and the error is not bounded (tests/test_theory.py has a two-state example
    with eps = 0.05 whose error is 750 times the bound).
    """
    fa = _f_array(f, func="theorem3_bound")
    trans = (np.abs(1.0 - fa) + fa * n_states * eps) * gamma / (2.0 * (1.0 - gamma) ** 2)
    out = (trans if first_term else 0.0 * trans) + eps / (1.0 - gamma)
    return float(out) if np.ndim(out) == 0 else out


# ---------------------------------------------------------------------- Theorem 2
@dataclass(frozen=True)
class Coherence:
    """Coherence parameters of a CP tensor (Section 4, before Theorem 1).

    Attributes
    ----------
    mu : float
        sqrt(|U|) max_{i, r, j} |v_{r,i}(j)| over unit-norm factors v (1 for perfectly spread
        factors, sqrt(|U|) for a factor concentrated on one entry).
    w_max, w_min : float
        Largest and smallest component weight once the factors have unit norm.
    rank : int
        Components with a non-zero weight.
    """

    mu: float
    w_max: float
    w_min: float
    rank: int


@validate_params(cp=_CP)
def coherence(cp: CPTensor) -> Coherence:
    """mu, w_max and w_min of a CP tensor, factors normalised to unit columns.

    The paper writes mu_s = sqrt(n) max_{i,r,j} |v_{r,i,s}(j)|, after Jain & Oh (2014), whose
    n is the dimension of each mode; here n is the number of agents, so the dimension
    sqrt(|U|) is used (the normalisation under which mu is 1 for evenly spread factors).
    """
    return _coherence(cp)


def _coherence(cp: CPTensor) -> Coherence:
    """`coherence` without the parameter declaration (called once per slice)."""
    cp = as_cp(cp)
    norms = np.stack([np.linalg.norm(fac, axis=0) for fac in cp.factors])  # (order, K)
    w = np.abs(cp.weights) * np.prod(norms, axis=0)
    keep = w > 0
    if not np.any(keep):
        return Coherence(mu=0.0, w_max=0.0, w_min=0.0, rank=0)
    mu = 0.0
    for fac, nrm in zip(cp.factors, norms, strict=True):
        unit = fac[:, keep] / nrm[keep]
        mu = max(mu, math.sqrt(fac.shape[0]) * float(np.abs(unit).max()))
    return Coherence(
        mu=mu, w_max=float(w[keep].max()), w_min=float(w[keep].min()), rank=int(keep.sum())
    )


_POSITIVE = Real(0.0, low_open=True)


@validate_params(
    rewards=Checked("a non-empty sequence of CP tensors, one R(s) per state"),
    eps=_POSITIVE,
    c1=_POSITIVE,
    rank=(Int(1, MAX_RANK), NONE),
)
def theorem2_policy_floor(
    rewards: Sequence[CPTensor], eps: float, *, c1: float = 1.0, rank: int | None = None
) -> float:
    """Eq. (4): Delta = max_s C1 mu_s^6 k^5 (w_s^max)^4 log(|U|)^4 log(3 k ||R(s)||_F / eps)
    / (|U|^(n/2) (w_s^min)^4).

    Theorem 2 asks every joint action's behaviour probability pi(u|s) to be at least Delta.
    ``c1`` is the problem-dependent constant C1 the paper leaves unspecified; ``rank`` is the
    approximation rank k (default: the largest component count of the R(s)). A value above
    the uniform policy's |U|^-n means no policy meets the condition at that C1.
    """
    f = "theorem2_policy_floor"
    allowed = "a non-empty sequence of CP tensors, one R(s) per state"
    if isinstance(rewards, CPTensor) or not isinstance(rewards, Sequence):
        raise TypeError(
            f"The 'rewards' parameter of {f} must be {allowed}. "
            f"Got {type(rewards).__name__} instead."
        )
    rs = [as_cp(r, name="rewards") for r in rewards]
    if not rs:
        raise ValueError(f"The 'rewards' parameter of {f} must be {allowed}. Got [] instead.")
    shape = cp_shape(rs[0])
    n, u = len(shape), max(shape)
    k = max(_component_count(r) for r in rs) if rank is None else rank
    best = 0.0
    for r in rs:
        c = _coherence(r)
        if c.rank == 0:
            continue
        scale = 3.0 * k * frobenius_norm(r)
        # a difference of logs: the ratio itself overflows for a subnormal eps
        log_term = math.log(scale) - math.log(eps)
        if log_term <= 0.0:
            raise ValueError(
                f"The 'eps' parameter ({eps:g}) must be below 3 k ||R(s)||_F = {scale:.4g} "
                "for Eq. (4): its log(3 k ||R(s)||_F / eps) is not positive otherwise."
            )
        val = (
            c1
            * c.mu**6
            * k**5
            * c.w_max**4
            * math.log(u) ** 4
            * log_term
            / (u ** (n / 2) * c.w_min**4)
        )
        best = max(best, val)
    return best


@validate_params(
    transition_matrix=Checked("a square row-stochastic matrix"),
    x=Real(0.0, low_open=True),
    max_steps=Int(0, MAX_ITER),
)
def mixing_time(transition_matrix: ArrayLike, x: float, *, max_steps: int = 10**6) -> int:
    """t_mix(x): the first t with max_s TV(rho_t from s, rho) <= x (Appendix A.1).

    ``transition_matrix`` is the |S| x |S| chain P^pi of a fixed policy; rho its stationary
    distribution. Powers are taken by repeated multiplication (|S|^3 per step).
    """
    rho = stationary_distribution(transition_matrix)
    p = np.asarray(transition_matrix, dtype=float)
    dist = np.eye(p.shape[0])
    for t in range(max_steps + 1):
        if 0.5 * np.abs(dist - rho).sum(axis=1).max() <= x:
            return t
        dist = dist @ p
    raise ValueError(f"The chain did not mix to TV {x:g} within max_steps={max_steps}.")


@dataclass(frozen=True)
class Theorem2Terms:
    """The sample-count terms of Theorem 2's proof (Appendix A.1), as far as computable.

    Attributes
    ----------
    policy_floor : float
        Delta of Eq. (4) (see `theorem2_policy_floor`).
    rho : float array (|S|,)
        Stationary distribution of the behaviour policy.
    t_mix : int
        Burn-in t_mix(rho' / 4), rho' = min_s rho(s).
    n1 : float
        max_s log(12 sqrt(k) ||R(s)||_F / eps) / rho(s): samples per reward estimate.
    p_eps : float
        1 - |U|^-5 log2(12 sqrt(k) prod_s ||R(s)||_F / eps): success probability of one
        Jain & Oh estimate (clipped to [0, 1]).
    m_folds : float
        Median-of-means folds M >= ln(3|S|/delta) / (2 eta^2), eta = (p_eps - 1/2) / 2 (inf
        when p_eps <= 1/2, the case the paper defers to Kearns et al.).
    n2 : float
        max_{s,s'} N2(s, s') / rho(s), N2(s, s') = C2 k^10 |S|^2 ln^2(3|S|/delta)
        / (delta^2 eps'^2) with eps' = eps / (7 n^2 k mu_{s,s'}^2 (w^max_{s,s'})^2).
    n3 : float
        8 ln(6|S|/delta) / rho'^2: samples for the empirical state distribution.
    n0 : float
        t_mix + max{2 M N1, 2 N2 / Delta, N3}; inf when M is, or when Delta is 0 (a tiny
        ``c1`` underflows it) or a term overflows a float (extreme ``eps``, ``delta``, ``c2``).
    """

    policy_floor: float
    rho: NDArray[np.float64]
    t_mix: int
    n1: float
    p_eps: float
    m_folds: float
    n2: float
    n3: float
    n0: float

    def summary(self) -> dict[str, Any]:
        return {
            "policy_floor": self.policy_floor,
            "t_mix": self.t_mix,
            "n1": self.n1,
            "p_eps": self.p_eps,
            "m_folds": self.m_folds,
            "n2": self.n2,
            "n3": self.n3,
            "n0": self.n0,
        }


@validate_params(
    mmdp=_MMDP,
    policy=_POLICY,
    eps=_POSITIVE,
    delta=Real(0.0, 1.0, low_open=True, high_open=True),
    c1=_POSITIVE,
    c2=_POSITIVE,
    rank=(Int(1, MAX_RANK), NONE),
)
def theorem2_terms(
    mmdp: MMDP,
    policy: ArrayLike,
    eps: float,
    delta: float,
    *,
    c1: float = 1.0,
    c2: float = 1.0,
    rank: int | None = None,
) -> Theorem2Terms:
    """N0 = t_mix(rho'/4) + max{2 M N1, 2 N2 / Delta, N3} of Theorem 2 (Appendix A.1).

    Parameters
    ----------
    mmdp : MMDP
    policy : array (|S|, n, |U|)
        The behaviour policy (its chain gives rho and t_mix).
    eps : float > 0
        Target Frobenius accuracy of every R-hat(s) and P-hat(s, s').
    delta : float in (0, 1)
        Failure probability.
    c1, c2 : float > 0, default 1
        The problem-dependent constants the paper leaves unspecified: C1 of Eq. (4) and the
        constant hidden in N2(s, s') = O(k^10 |S|^2 ln^2(3|S|/delta) / (delta^2 eps'^2)).
    rank : int >= 1, optional
        Approximation rank k >= k1, k2 (default max(k1, k2) as declared by the MMDP).
    """
    f = "theorem2_terms"
    pi = check_policy(
        policy, n_states=mmdp.n_states, n_agents=mmdp.n_agents, n_actions=mmdp.n_actions
    )
    k = max(mmdp.reward_rank, mmdp.transition_rank) if rank is None else rank
    ns, n, u = mmdp.n_states, mmdp.n_agents, mmdp.n_actions
    p_pi = state_transition_matrix(mmdp, pi)
    rho = stationary_distribution(p_pi)
    rho_min = float(rho.min())
    if not rho_min > 0:
        raise ValueError(
            f"{f}: the chain of the 'policy' parameter leaves state {int(np.argmin(rho))} with "
            "stationary probability 0; Theorem 2 needs every state visited (Assumption 3)."
        )
    t_mix = mixing_time(p_pi, rho_min / 4.0)
    r_norms = np.array([frobenius_norm(mmdp.reward(s)) for s in range(ns)])
    log_eps = math.log(eps)  # logs of ratios as differences: r / eps overflows for tiny eps
    n1 = float(
        max((math.log(12.0 * math.sqrt(k) * r_norms[s]) - log_eps) / rho[s] for s in range(ns))
    )
    n1 = max(n1, 0.0)
    log_prod = float(np.sum(np.log2(r_norms))) + math.log2(12.0 * math.sqrt(k)) - math.log2(eps)
    p_eps = float(np.clip(1.0 - u**-5.0 * log_prod, 0.0, 1.0))
    eta = 0.5 * (p_eps - 0.5)
    # Products and quotients, never a power of a tiny float (which would underflow to a zero
    # divisor): the terms grow to inf for extreme eps or delta instead of failing.
    m_folds = math.log(3.0 * ns / delta) / (2.0 * eta) / eta if eta > 0 else math.inf
    n2 = 0.0
    base = c2 * float(k) ** 10 * ns**2 * math.log(3.0 * ns / delta) ** 2 / delta / delta
    for s in range(ns):
        for sn in range(ns):
            c = _coherence(mmdp.transition_slice(s, sn))
            if c.rank == 0:
                continue
            inv_eps_p = 7.0 * n**2 * k * c.mu**2 * c.w_max**2 / eps  # 1 / eps'
            n2 = max(n2, float(base * inv_eps_p * inv_eps_p / rho[s]))
    n3 = 8.0 * math.log(6.0 * ns / delta) / rho_min / rho_min
    floor = theorem2_policy_floor(mmdp.rewards, eps, c1=c1, rank=k)
    n0 = t_mix + max(2.0 * m_folds * n1, 2.0 * n2 / floor if floor > 0 else math.inf, n3)
    return Theorem2Terms(floor, rho, t_mix, n1, p_eps, m_folds, n2, n3, float(n0))


# ====================================================================== measurements
@validate_params(model=_MODEL, max_entries=_MAX_ENTRIES)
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
    rewards, transitions = _model_tensors(model)
    shape = _tensor_shape(rewards[0])
    ns = len(rewards)
    check_dense_size((ns, *shape, ns), max_entries, what="model (theory reference)")
    r = np.stack([_to_dense(t) for t in rewards])
    p = np.stack([_to_dense(t) for t in transitions])
    return r, p


def _model_tensors(model: Model) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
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


def _to_dense(t: Any) -> NDArray[np.float64]:
    """Dense array of a sparse or CP tensor; the caller has already applied the size guard."""
    if isinstance(t, SparseTensor):
        return t.to_dense(max_entries=None)
    return to_dense(t, max_entries=math.prod(cp_shape(t)))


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


@validate_params(
    model=_MODEL,
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions for the model"),
    gamma=(_GAMMA, NONE),
    normalise=Flag(),
    max_entries=_MAX_ENTRIES,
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
    """`dense_q_values` of checked parameters (`rank_certificate` calls it directly)."""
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


# ---------------------------------------------------------------------- Theorem 1
@validate_params(
    tensor=Checked("a dense array of order 2..max_order"),
    rtol=_POSITIVE,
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


@validate_params(mmdp=_MMDP, policy=_POLICY, rtol=_POSITIVE, max_entries=_MAX_ENTRIES)
def rank_certificate(
    mmdp: MMDP,
    policy: ArrayLike,
    *,
    rtol: float = DEFAULT_RANK_RTOL,
    max_entries: int | None = DEFAULT_MAX_THEORY_ENTRIES,
) -> RankCertificate:
    """Certify rank(Q^pi(s)) from above (explicit CP form) and below (unfolding ranks).

    The upper side never densifies (`evaluate_policy`); checking
    it against the dense Q^pi and the lower bounds need the dense Q^pi, refused above
    ``max_entries`` entries.
    """
    n = mmdp.n_agents
    if n > MAX_UNFOLDING_ORDER:  # before any work: 2^(n-1) - 1 SVDs per state
        raise ValueError(
            f"rank_certificate: an MMDP of {n} agents has order-{n} Q^pi(s), whose 2^{n - 1} - 1 "
            f"unfoldings are measured; at most order {MAX_UNFOLDING_ORDER}."
        )
    ev = evaluate_policy(mmdp, policy)
    dense = _dense_q_values(mmdp, policy, None, False, max_entries)
    cert = np.stack([_to_dense(q) for q in ev.q])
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
    return RankCertificate(
        q=ev.q,
        components=np.array([_component_count(q) for q in ev.q], dtype=np.int64),
        certificate_error=float(np.abs(cert - dense).max()),
        lower_bounds=np.array(lows, dtype=np.int64),
        square_ranks=np.array(squares, dtype=np.int64),
        bound=theorem1_bound(mmdp.reward_rank, mmdp.transition_rank, mmdp.n_states),
        sharp=_sharp_rank_bound(mmdp),
    )


# ---------------------------------------------------------------------- Lemma 1, Theorem 3
def _check_pair(truth: MMDP, estimate: Model) -> None:
    """The estimate's sizes against the truth's (both declared by the caller: MMDP, Model)."""
    rewards, _ = _model_tensors(estimate)
    if len(rewards) != truth.n_states or _tensor_shape(rewards[0]) != truth.action_shape:
        raise ValueError(
            f"The estimate has {len(rewards)} states of shape {_tensor_shape(rewards[0])}; the "
            f"truth has {truth.n_states} of shape {truth.action_shape}."
        )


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


_TRUTH = Instance(MMDP, "an MMDP (the true model)")


@validate_params(truth=_TRUTH, estimate=_MODEL)
def model_eps(truth: MMDP, estimate: Model) -> tuple[float, float]:
    """(max_s ||R-hat(s) - R(s)||_F, max_{s,s'} ||P-hat(s, s') - P(s, s')||_F).

    The larger of the two is the eps of Theorem 3; the second alone is Lemma 1's. Computed
    in CP / sparse form (Gram matrices), never densified; the Gram-matrix distances are
    accurate to about 1e-8 of the tensors' norms, so errors below that read as zero.
    """
    _check_pair(truth, estimate)
    rewards, transitions = _model_tensors(estimate)
    eps_r = max(frobenius_distance(rewards[s], truth.reward(s)) for s in range(truth.n_states))
    eps_p = 0.0
    for s in range(truth.n_states):
        for sn in range(truth.n_states):
            d = frobenius_distance(tensor_slice(transitions[s], sn), truth.transition_slice(s, sn))
            eps_p = max(eps_p, d)
    return float(eps_r), float(eps_p)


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


@validate_params(
    truth=_TRUTH,
    estimate=_MODEL,
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions for the truth, or None"),
    max_entries=_MAX_ENTRIES,
)
def transition_tv(
    truth: MMDP,
    estimate: Model,
    *,
    policy: ArrayLike | None = None,
    max_entries: int | None = DEFAULT_MAX_THEORY_ENTRIES,
) -> TransitionTV:
    """Measure Lemma 1: TV between the normalised estimate and the truth at every (s, u).

    eps is computed from the dense arrays (exact to rounding; `model_eps`'s Gram-matrix
    distances lose absolute accuracy near zero).
    """
    _check_pair(truth, estimate)
    r_hat, p_hat = _dense_model(estimate, max_entries)
    r, p = _dense_model(truth, max_entries)
    _, eps = _dense_eps(r_hat, p_hat, r, p)
    f = _row_f(p_hat)
    p_norm = p_hat * f[..., None]
    tv = 0.5 * np.abs(p_norm - p).sum(axis=-1)
    ns = truth.n_states
    bound = np.asarray(lemma1_bound(f, eps, ns))
    policy_tv = policy_bound = None
    if policy is not None:
        pi = check_policy(policy, n_states=ns, action_counts=truth.action_shape)
        jf = _joint_policy(pi, truth.action_shape).reshape(ns, -1)
        flat = (ns, jf.shape[1], ns)
        mixed = np.einsum("su,sut->st", jf, (p_norm - p).reshape(flat))
        policy_tv = 0.5 * np.abs(mixed).sum(axis=-1)
        policy_bound = np.max(bound.reshape(ns, -1), axis=1)
    return TransitionTV(tv, f, eps, bound, lemma1_f_interval(eps, ns), policy_tv, policy_bound)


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


@validate_params(
    truth=_TRUTH,
    estimate=_MODEL,
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions for the truth"),
    gamma=(_GAMMA, NONE),
    max_entries=_MAX_ENTRIES,
)
def evaluation_error(
    truth: MMDP,
    estimate: Model,
    policy: ArrayLike,
    *,
    gamma: float | None = None,
    max_entries: int | None = DEFAULT_MAX_THEORY_ENTRIES,
) -> EvaluationError:
    """Measure Theorem 3: the sup over (s, u) of the model-based policy-evaluation error.

    Q^pi_{P',R-hat} is evaluated on the estimate with every row normalised (Lemma 1's
    P' = f P-hat, as the proof does), with ``gamma`` (default the truth's). The bound
    assumes P-hat >= 0 (see `theorem3_bound`).
    """
    gamma = truth.gamma if gamma is None else gamma
    _check_pair(truth, estimate)
    r_true, p_true = _dense_model(truth, max_entries)
    r_hat, p_hat = _dense_model(estimate, max_entries)
    eps_r, eps_p = _dense_eps(r_hat, p_hat, r_true, p_true)
    eps = max(eps_r, eps_p)
    pi = check_policy(policy, n_states=truth.n_states, action_counts=truth.action_shape)
    joint = _joint_policy(pi, truth.action_shape)
    q_true = _dense_values(r_true, p_true, joint, gamma)[0]
    f = _row_f(p_hat)
    p_norm = p_hat * f[..., None]
    q_hat = _dense_values(r_hat, p_norm, joint, gamma)[0]
    diff = np.abs(q_true - q_hat)
    where = tuple(int(x) for x in np.unravel_index(int(np.argmax(diff)), diff.shape))
    ns = truth.n_states
    f_min, f_max = float(f.min()), float(f.max())
    worst_f = max((f_min, f_max), key=lambda x: theorem3_bound(x, eps, ns, gamma))
    bound = float(theorem3_bound(worst_f, eps, ns, gamma))
    second = eps / (1.0 - gamma)
    return EvaluationError(
        sup_error=float(diff[where]),
        argmax=where,
        eps=eps,
        eps_reward=eps_r,
        eps_transition=eps_p,
        f_min=f_min,
        f_max=f_max,
        bound=bound,
        first_term=bound - second,
        second_term=second,
        gamma=gamma,
        reward_sup_error=float(np.abs(r_hat - r_true).max()),
        transition_sup_error=float(np.abs(p_hat - p_true).max()),
        min_probability=float(p_norm.min()),
    )
