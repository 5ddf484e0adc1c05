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
guard (``max_entries``), as DESIGN.md ("Never densify") prescribes for dense code. Their
dense arithmetic and the records they return live in the private module
``tesseract_mb._dense_reference``; this module fills in the bounds, and re-exports the dense
references (`dense_model`, `dense_q_values`, `unfolding_ranks`), the records
(`RankCertificate`, `TransitionTV`, `EvaluationError`) and the size constants.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._dense_reference import (
    DEFAULT_MAX_THEORY_ENTRIES,
    DEFAULT_RANK_RTOL,
    MAX_UNFOLDING_ORDER,
    EvaluationError,
    RankCertificate,
    TransitionTV,
    certificate_sides,
    check_pair,
    dense_evaluation,
    dense_model,
    dense_q_values,
    model_tensors,
    policy_mixture_tv,
    transition_errors,
    unfolding_ranks,
)
from ._dense_reference import GAMMA_PARAM as _GAMMA
from ._dense_reference import MAX_ENTRIES_PARAM as _MAX_ENTRIES
from ._dense_reference import MODEL_PARAM as _MODEL
from ._dense_reference import POSITIVE_PARAM as _POSITIVE
from ._validation import (
    MAX_ITER,
    MAX_RANK,
    NONE,
    Checked,
    Flag,
    Instance,
    Int,
    Real,
    as_real,
    validate_params,
)
from .cp import CPTensor, as_cp, cp_shape
from .exceptions import NonPositiveRowSumError
from .mmdp import MMDP
from .planning import as_planning_model, evaluate_policy
from .policies import check_policy, state_transition_matrix, stationary_distribution
from .protocols import Model
from .sparse import frobenius_distance, frobenius_norm, tensor_slice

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

_MMDP = Instance(MMDP, "an MMDP")
_POLICY = Checked("an (|S|, n, |U|) array of per-agent distributions for the MMDP")
_CP = Checked("a CP tensor (weights, factors)")
_F = Checked("a positive finite float or an array of them (f = 1 / row sum of P-hat)")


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
# ---------------------------------------------------------------------- Theorem 1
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
    error, lows, squares = certificate_sides(mmdp, policy, ev.q, rtol, max_entries)
    return RankCertificate(
        q=ev.q,
        components=np.array([_component_count(q) for q in ev.q], dtype=np.int64),
        certificate_error=error,
        lower_bounds=lows,
        square_ranks=squares,
        bound=theorem1_bound(mmdp.reward_rank, mmdp.transition_rank, mmdp.n_states),
        sharp=_sharp_rank_bound(mmdp),
    )


# ---------------------------------------------------------------------- Lemma 1, Theorem 3
_TRUTH = Instance(MMDP, "an MMDP (the true model)")


@validate_params(truth=_TRUTH, estimate=_MODEL)
def model_eps(truth: MMDP, estimate: Model) -> tuple[float, float]:
    """(max_s ||R-hat(s) - R(s)||_F, max_{s,s'} ||P-hat(s, s') - P(s, s')||_F).

    The larger of the two is the eps of Theorem 3; the second alone is Lemma 1's. Computed
    in CP / sparse form (Gram matrices), never densified; the Gram-matrix distances are
    accurate to about 1e-8 of the tensors' norms, so errors below that read as zero.
    """
    check_pair(truth, estimate)
    rewards, transitions = model_tensors(estimate)
    eps_r = max(frobenius_distance(rewards[s], truth.reward(s)) for s in range(truth.n_states))
    eps_p = 0.0
    for s in range(truth.n_states):
        for sn in range(truth.n_states):
            d = frobenius_distance(tensor_slice(transitions[s], sn), truth.transition_slice(s, sn))
            eps_p = max(eps_p, d)
    return float(eps_r), float(eps_p)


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
    tv, f, eps, diff = transition_errors(truth, estimate, max_entries)
    ns = truth.n_states
    bound = np.asarray(lemma1_bound(f, eps, ns))
    policy_tv = policy_bound = None
    if policy is not None:
        policy_tv = policy_mixture_tv(truth, diff, policy)
        policy_bound = np.max(bound.reshape(ns, -1), axis=1)
    return TransitionTV(tv, f, eps, bound, lemma1_f_interval(eps, ns), policy_tv, policy_bound)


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
    m = dense_evaluation(truth, estimate, policy, gamma, max_entries)
    eps = max(m.eps_reward, m.eps_transition)
    ns = truth.n_states
    worst_f = max((m.f_min, m.f_max), key=lambda x: theorem3_bound(x, eps, ns, gamma))
    bound = float(theorem3_bound(worst_f, eps, ns, gamma))
    second = eps / (1.0 - gamma)
    return EvaluationError(
        sup_error=m.sup_error,
        argmax=m.argmax,
        eps=eps,
        eps_reward=m.eps_reward,
        eps_transition=m.eps_transition,
        f_min=m.f_min,
        f_max=m.f_max,
        bound=bound,
        first_term=bound - second,
        second_term=second,
        gamma=gamma,
        reward_sup_error=m.reward_sup_error,
        transition_sup_error=m.transition_sup_error,
        min_probability=m.min_probability,
    )
