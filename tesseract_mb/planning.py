"""The tensorised Bellman planner: T^pi in CP form, exact evaluation, Pi_k, iteration, greedy steps.

Every quantity over joint actions stays a CP tensor (DESIGN.md, "Planner"):

- ``T^pi Q(s) = R(s) + gamma sum_{s'} V(s') P(s, s')`` with ``V(s') = <Q(s'), (x)_i pi_i(.|s')>``
  is the concatenation of R(s) with P(s) contracted over s' by V, so its rank is at most
  k1 + rank(P(s)) <= k1 + k2 |S| whatever Q was (Theorem 1): `bellman_operator`.
- Exact policy evaluation solves the |S| x |S| system ``(I - gamma P^pi) V = R^pi`` and
  returns Q^pi(s) in that CP form: `evaluate_policy`, O(|S|^2 n k |U| + |S|^3).
- ``Pi_k``: the rank-k approximation of a CP tensor by ALS on the CP input, the MTTKRP
  computed through Gram matrices ``A_i^T B_i`` (O(n |U| k K) per mode, never |U|^n):
  `project_rank`. tensorly's ``parafac`` needs the dense tensor: that is the gap.
- ``Q_{t+1} = Pi_k T^pi Q_t`` with a fixed count or a tolerance on the change, returning the
  trajectory of changes and of errors to Q^pi: `bellman_iteration` (Figure 3).
- The greedy joint action of a CP tensor, exactly (small joint spaces) or by alternating
  per-agent best responses with restarts: `greedy_actions`; deterministic, epsilon-greedy
  and softmax policies from it: `improve_policy`; and `policy_iteration`.

Models satisfy the `tesseract_mb.protocols.Model` protocol: per-state ``rewards``
(order-n CP tensors) and ``transitions`` (order-(n+1) CP tensors, next state last) and a
discount: an `MMDP` or any estimator's model (its gamma is used unless one is given).
Agents may have different action counts; policies are then padded arrays (|S|, n, max |U_i|)
(`tesseract_mb.policies.check_policy`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _parallel
from ._validation import (
    MAX_EXHAUSTIVE,
    MAX_ITER,
    MAX_RESTARTS,
    NONE,
    SEED,
    Checked,
    Flag,
    Int,
    Options,
    Real,
    as_generator,
    as_real,
    check_float,
    shown,
    validate_params,
)
from .cp import (
    CPTensor,
    as_cp,
    concatenate,
    constant_cp,
    cp_rank,
    cp_shape,
    distance,
    max_entry,
    norm,
)
from .exceptions import ConvergenceWarning, InvalidParameterError
from .policies import check_policy, deterministic_policy, mix_policies, uniform_policy
from .protocols import CPModelMixin, Model

#: Largest rank of Pi_k: Q^pi(s) has rank at most k1 + k2 |S| (Theorem 1), and a projection
#: onto more components than that is the identity; far above, the request is a mistake.
MAX_PLAN_RANK = 10**6
#: Largest ``n_iter`` of `bellman_iteration`: an iteration of even a two-state model costs about
#: 2 ms (a backup and a Pi_k projection per state), so 10^4 take tens of seconds, and Q_t
#: converges as gamma^t (10^4 iterations reach 4.5e-5 at gamma = 0.999).
MAX_BELLMAN_ITER = 10**4
#: Largest total of projection sweeps, ``n_iter * max_iter_projection``.
MAX_PROJECTION_SWEEPS = 10**7

__all__ = [
    "IMPROVEMENTS",
    "IterationResult",
    "PlanningModel",
    "PolicyEvaluation",
    "PolicyIterationResult",
    "ProjectionResult",
    "as_planning_model",
    "bellman_iteration",
    "bellman_operator",
    "evaluate_policy",
    "greedy_actions",
    "improve_policy",
    "policy_iteration",
    "policy_matrices",
    "project_rank",
    "q_distance",
    "state_values",
]

IMPROVEMENTS: tuple[str, ...] = ("greedy", "epsilon-greedy", "softmax")
#: Largest number of input components `project_rank` accepts (its Gram matrices are K x K).
PROJECT_MAX_COMPONENTS = 4096


# ---------------------------------------------------------------------- the model
@dataclass(frozen=True, eq=False)
class PlanningModel(CPModelMixin):
    """R(s), P(s) for every state as CP tensors, and the discount (a validated `Model`)."""

    rewards: tuple[CPTensor, ...]
    transitions: tuple[CPTensor, ...]
    gamma: float

    @property
    def n_agents(self) -> int:
        return len(self.action_shape)


def as_planning_model(model: Model, gamma: float | None = None) -> PlanningModel:
    """Validate ``model`` (any `Model`: an MMDP, an estimate) and fix the discount.

    Raises
    ------
    TypeError
        If ``model`` has no per-state ``rewards`` and ``transitions``.
    ValueError
        On shapes that do not match, or gamma outside [0, 1) (or missing: a model fitted
        without a discount needs ``gamma``).
    """
    if isinstance(model, PlanningModel) and gamma is None:
        return model
    what = (
        "The 'model' parameter must have per-state 'rewards' and 'transitions' CP tensors "
        f"(an MMDP or an estimator's model). Got {type(model).__name__}"
    )
    try:
        raw_rewards, raw_transitions = model.rewards, model.transitions
    except AttributeError as exc:
        raise TypeError(what + ".") from exc
    try:
        rewards = tuple(as_cp(r, name="model.rewards") for r in raw_rewards)
        transitions = tuple(as_cp(p, name="model.transitions") for p in raw_transitions)
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(f"{what}: {exc}") from None
    if gamma is None:
        gamma = getattr(model, "gamma", None)
        if gamma is None:
            raise ValueError(
                "The 'gamma' parameter is needed: the model does not carry a discount "
                "(fit it with a gamma, or pass gamma=... / --gamma)."
            )
    gamma = check_float(gamma, "gamma", low=0.0, high=1.0, high_open=True)
    ns = len(rewards)
    if ns == 0 or len(transitions) != ns:
        raise ValueError(
            f"The model needs one reward and one transition tensor per state. Got {ns} rewards "
            f"and {len(transitions)} transitions."
        )
    shape = cp_shape(rewards[0])
    for s in range(ns):
        if cp_shape(rewards[s]) != shape:
            raise ValueError(f"R({s}) has shape {cp_shape(rewards[s])}; R(0) has {shape}.")
        if cp_shape(transitions[s]) != (*shape, ns):
            raise ValueError(
                f"P({s}) has shape {cp_shape(transitions[s])}; expected {(*shape, ns)} "
                "(the joint actions, then the next state)."
            )
    return PlanningModel(rewards, transitions, float(gamma))


def _check_model_policy(
    model: Model, policy: ArrayLike, gamma: float | None
) -> tuple[PlanningModel, NDArray[np.float64]]:
    pm = as_planning_model(model, gamma)
    pi = check_policy(policy, n_states=pm.n_states, action_counts=pm.action_shape)
    return pm, pi


def _check_q(q: Sequence[CPTensor], pm: PlanningModel, name: str = "q") -> tuple[CPTensor, ...]:
    if isinstance(q, (CPTensor, str, bytes)) or not isinstance(q, Sequence):
        raise InvalidParameterError(
            f"The {name!r} parameter must be a sequence of CP tensors, one per state "
            f"({pm.n_states}). Got {type(q).__name__} instead."
        )
    if len(q) != pm.n_states:
        raise ValueError(
            f"The {name!r} parameter must hold one CP tensor per state ({pm.n_states}). "
            f"Got {len(q)} instead."
        )
    out = tuple(as_cp(x, name=name) for x in q)
    for s, x in enumerate(out):
        if cp_shape(x) != pm.action_shape:
            raise ValueError(f"'{name}[{s}]' has shape {cp_shape(x)}; expected {pm.action_shape}.")
    return out


def _q_states(q: Sequence[CPTensor], func: str) -> tuple[CPTensor, ...]:
    """Q as one CP tensor per state, checked (no model to compare the count with)."""
    if isinstance(q, (CPTensor, str, bytes)) or not isinstance(q, Sequence) or len(q) == 0:
        raise InvalidParameterError(
            f"The 'q' parameter of {func} must be a non-empty sequence of CP tensors (one per "
            f"state). Got {shown(q)} instead."
        )
    return tuple(as_cp(x, name=f"q[{s}]") for s, x in enumerate(q))


# ---------------------------------------------------------------------- Bellman operator
def _rank1_coefficients(cp: CPTensor, vectors: NDArray[np.float64]) -> NDArray[np.float64]:
    """w_r prod_i <a_{r,i}, v_i> over the first len(vectors) modes: (K,)."""
    coef = cp.weights.copy()
    for f, v in zip(cp.factors, vectors, strict=False):
        coef = coef * (v[: f.shape[0]] @ f)  # a padded policy row: an agent with fewer actions
    return coef


def state_values(q: Sequence[CPTensor], policy: ArrayLike) -> NDArray[np.float64]:
    """V(s) = <Q(s), (x)_i pi_i(.|s)> for every state, O(|S| n k |U|)."""
    shape = cp_shape(as_cp(q[0], name="q")) if len(q) else ()
    for s, x in enumerate(q):
        if cp_shape(as_cp(x, name="q")) != shape:
            raise ValueError(f"q[{s}] has shape {cp_shape(as_cp(x))}; q[0] has {shape}.")
    pi = check_policy(
        policy, n_states=len(q), n_agents=len(shape) or None, action_counts=shape or None
    )
    return np.array(
        [float(_rank1_coefficients(as_cp(x, name="q"), pi[s]).sum()) for s, x in enumerate(q)]
    )


def policy_matrices(
    model: Model, policy: ArrayLike, *, gamma: float | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """R^pi(s) = <R(s), (x)_i pi_i(.|s)> (|S|,) and P^pi(s, s') (|S|, |S|), in CP form."""
    pm, pi = _check_model_policy(model, policy, gamma)
    r_pi = np.array([_rank1_coefficients(r, pi[s]).sum() for s, r in enumerate(pm.rewards)])
    p_pi = np.array(
        [p.factors[-1] @ _rank1_coefficients(p, pi[s]) for s, p in enumerate(pm.transitions)]
    )
    return r_pi, p_pi


def _backup(pm: PlanningModel, v: NDArray[np.float64]) -> list[CPTensor]:
    """R(s) + gamma sum_{s'} v(s') P(s, s') for every s: rank K1(s) + K2(s)."""
    out = []
    for r, p in zip(pm.rewards, pm.transitions, strict=True):
        w = pm.gamma * p.weights * (v @ p.factors[-1])
        out.append(concatenate(r, CPTensor((w, [f.copy() for f in p.factors[:-1]]))))
    return out


@validate_params(
    model=Checked("a Model (an MMDP, a fitted model, a PlanningModel)"),
    q=Checked("a sequence of CP tensors, one per state"),
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions"),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
)
def bellman_operator(
    model: Model, q: Sequence[CPTensor], policy: ArrayLike, *, gamma: float | None = None
) -> list[CPTensor]:
    """T^pi Q(s) = R(s) + gamma sum_{s'} V(s') P(s, s') for every state, in CP form.

    The result has rank(R(s)) + rank(P(s)) components whatever the rank of Q (Theorem 1),
    and costs O(|S| (n k |U| + |S| k)): Q enters only through the |S| values V(s').

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> pi = uniform_policy(2, 3, 4)
    >>> tq = bellman_operator(m, m.rewards, pi)
    >>> [int(x.weights.shape[0]) for x in tq]  # k1 + k2 components per state
    [4, 4]
    """
    pm, pi = _check_model_policy(model, policy, gamma)
    q = _check_q(q, pm)
    return _backup(pm, state_values(q, pi))


@dataclass(frozen=True, eq=False)
class PolicyEvaluation:
    """Q^pi(s) in CP form with the quantities of the linear system.

    Attributes
    ----------
    q : tuple of CPTensor
        Q^pi(s) = R(s) + gamma sum_{s'} V^pi(s') P(s, s'), rank k1 + rank(P(s)).
    v : float array (|S|,)
        V^pi = (I - gamma P^pi)^{-1} R^pi.
    r_pi, p_pi : float arrays (|S|,), (|S|, |S|)
    """

    q: tuple[CPTensor, ...]
    v: NDArray[np.float64]
    r_pi: NDArray[np.float64]
    p_pi: NDArray[np.float64]


@validate_params(
    model=Checked("a Model (an MMDP, a fitted model, a PlanningModel)"),
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions"),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
)
def evaluate_policy(
    model: Model, policy: ArrayLike, *, gamma: float | None = None
) -> PolicyEvaluation:
    """Exact policy evaluation in CP form through the |S| x |S| linear system (LAPACK).

    Costs O(|S|^2 n k |U| + |S|^3), never |U|^n: with V^pi solved from
    ``(I - gamma P^pi) V = R^pi``, Q^pi(s) is one Bellman backup of V^pi.

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, uniform_policy
    >>> m = generate_mmdp(10, 10, 3, rng=0)  # 10^10 joint actions
    >>> ev = evaluate_policy(m, uniform_policy(3, 10, 10))
    >>> ev.v.shape, [int(x.weights.shape[0]) for x in ev.q]
    ((3,), [4, 4, 4])
    """
    pm, pi = _check_model_policy(model, policy, gamma)
    r_pi, p_pi = policy_matrices(pm, pi)
    v = np.asarray(np.linalg.solve(np.eye(pm.n_states) - pm.gamma * p_pi, r_pi), dtype=float)
    return PolicyEvaluation(tuple(_backup(pm, v)), v, r_pi, p_pi)


def q_distance(
    a: Sequence[CPTensor],
    b: Sequence[CPTensor],
    weights: ArrayLike | None = None,
    *,
    name: str = "weights",
) -> float:
    """sqrt(sum_s rho(s) ||A(s) - B(s)||_F^2): a state-weighted Frobenius distance.

    The paper's ||X||_{pi,F} (Section 3.2) is E_{s ~ rho} ||X(s)||_F; this is its
    root-mean-square variant, the norm in which the contraction statements below hold.

    ``weights`` default to ones (the plain Frobenius norm over all (s, u)).
    """
    if len(a) != len(b):
        raise ValueError(f"Q tensors over different state counts: {len(a)} and {len(b)}.")
    rho = _state_weights(weights, len(a), name)
    return math.sqrt(sum(float(w) * distance(x, y) ** 2 for w, x, y in zip(rho, a, b, strict=True)))


def _state_weights(weights: ArrayLike | None, n_states: int, name: str) -> NDArray[np.float64]:
    rho = np.ones(n_states) if weights is None else as_real(weights, name)
    if (
        rho.shape != (n_states,)
        or not np.all(np.isfinite(rho))
        or rho.min() < 0
        or not rho.sum() > 0
    ):
        raise ValueError(
            f"The {name!r} parameter must be {n_states} non-negative numbers, not all zero."
        )
    return rho


# ---------------------------------------------------------------------- Pi_k
@dataclass(frozen=True, eq=False)
class ProjectionResult:
    """Result of `project_rank`.

    Attributes
    ----------
    cp : CPTensor
        The rank-k approximation (the input itself if its rank is at most k).
    error : float
        ||cp - input||_F.
    relative_error : float
        error / ||input||_F.
    n_iter : int
    converged : bool
    """

    cp: CPTensor
    error: float
    relative_error: float
    n_iter: int
    converged: bool


def _merge_parallel(t: CPTensor, tol: float = 1e-13) -> CPTensor:
    """The same tensor with parallel components (equal up to scale) merged into one.

    Components r, q are parallel when the cosine prod_i <a_ri, a_qi> / (|a_ri| |a_qi|) of
    their rank-1 terms is +-1 (to ``tol``); e.g. Bellman backups of a CP Q repeat the action
    factors of P(s) state after state. O(K^2 n |U|). Zero components are dropped.
    """
    norms = np.prod([np.linalg.norm(f, axis=0) for f in t.factors], axis=0)
    w = t.weights * norms
    live = np.flatnonzero(np.abs(w) > 0)
    if live.size == 0:
        return CPTensor((np.zeros(1), [f[:, :1].copy() for f in t.factors]))
    unit = [f[:, live] / np.linalg.norm(f[:, live], axis=0) for f in t.factors]
    cos = np.prod([u.T @ u for u in unit], axis=0)
    taken = np.zeros(live.size, dtype=bool)
    keep, weights = [], []
    for r in range(live.size):
        if taken[r]:
            continue
        group = (~taken) & (np.abs(np.abs(cos[r]) - 1.0) <= tol)
        taken |= group
        keep.append(r)
        weights.append(float(np.sum(w[live][group] * np.sign(cos[r][group]))))
    return CPTensor((np.array(weights), [u[:, keep].copy() for u in unit]))


def _projection_init(
    t: CPTensor, rank: int, rng: np.random.Generator, random: bool
) -> list[NDArray[np.float64]]:
    k_in = cp_rank(t)
    if random:
        return [rng.standard_normal((f.shape[0], rank)) for f in t.factors]
    # The `rank` heaviest components (weight times factor norms), the rest random and small.
    size = np.abs(t.weights) * np.prod([np.linalg.norm(f, axis=0) for f in t.factors], axis=0)
    top = np.argsort(size)[::-1][: min(rank, k_in)]
    factors = [f[:, top].copy() for f in t.factors]
    factors[0] = factors[0] * t.weights[top][None, :]
    if rank > top.size:
        factors = [
            np.hstack([f, 1e-3 * rng.standard_normal((f.shape[0], rank - top.size))])
            for f in factors
        ]
    return factors


def _project_als(
    t: CPTensor, factors: list[NDArray[np.float64]], max_iter: int, tol: float
) -> tuple[list[NDArray[np.float64]], int, bool]:
    """ALS for min ||X - T||_F over rank-k X: A_j = T_j diag(w) H_j (G_j)^+, Gram-matrix MTTKRP.

    H_j = prod_{i != j} (T_i^T X_i) (K x k) and G_j = prod_{i != j} (X_i^T X_i) (k x k): a
    mode update costs O(n |U| k K + k^3).
    """
    n = len(factors)
    cross = [tf.T @ xf for tf, xf in zip(t.factors, factors, strict=True)]  # (K, k)
    gram = [xf.T @ xf for xf in factors]
    t_sq = float(
        (np.outer(t.weights, t.weights) * np.prod([f.T @ f for f in t.factors], axis=0)).sum()
    )
    prev = math.inf
    for it in range(1, max_iter + 1):
        for j in range(n):
            h = np.prod([cross[i] for i in range(n) if i != j], axis=0)
            g = np.prod([gram[i] for i in range(n) if i != j], axis=0)
            rhs = t.factors[j] @ (t.weights[:, None] * h)  # (|U_j|, k)
            # lstsq: G is singular when components vanish or duplicate.
            factors[j] = np.linalg.lstsq(g, rhs.T, rcond=None)[0].T
            cross[j] = t.factors[j].T @ factors[j]
            gram[j] = factors[j].T @ factors[j]
        # ||X - T||^2 = ||X||^2 - 2 <X, T> + ||T||^2, all through the Gram matrices.
        x_sq = float(np.prod(gram, axis=0).sum())
        xt = float((t.weights[:, None] * np.prod(cross, axis=0)).sum())
        err_sq = max(x_sq - 2 * xt + t_sq, 0.0)
        if abs(prev - err_sq) <= tol * max(t_sq, 1e-300):
            return factors, it, True
        prev = err_sq
    return factors, max_iter, False


def _check_projectable(components: int, what: str, func: str) -> None:
    """Pi_k compares every pair of its input's K components: refuse K above the limit."""
    if components > PROJECT_MAX_COMPONENTS:
        raise ValueError(
            f"{what} of {func} has {components} components; Pi_k compares every pair of them "
            f"(K x K Gram matrices), which is refused above {PROJECT_MAX_COMPONENTS}. The exact "
            "CP form of a tabular model has one component per observed joint action: evaluate "
            "its policies exactly (no rank), or plan on a CP model."
        )


@validate_params(
    cp=Checked("a CP tensor"),
    rank=Int(1, MAX_PLAN_RANK),
    init=Checked("a CP tensor of rank components, or None"),
    n_restarts=Int(1, MAX_RESTARTS),
    max_iter=Int(1, MAX_ITER),
    tol=Real(0.0, low_open=True),
    rng=SEED,
)
def project_rank(
    cp: CPTensor,
    rank: int,
    *,
    init: CPTensor | None = None,
    n_restarts: int = 1,
    max_iter: int = 500,
    tol: float = 1e-14,
    rng: int | np.random.Generator | None = None,
) -> ProjectionResult:
    """Pi_k: a rank-``rank`` approximation of a CP tensor by ALS on its factors, never densified.

    A tensor with at most ``rank`` components is returned as it is (its own best rank-k
    approximation), and so is one whose parallel components, once merged, are at most
    ``rank``. Otherwise the first fit starts from ``init`` (a warm start of ``rank``
    components, e.g. the previous Bellman iterate) or from the ``rank`` heaviest input
    components; further restarts start at random; the smallest error wins.

    Parameters
    ----------
    cp : CPTensor
    rank : int >= 1
    init : CPTensor, optional
    n_restarts : int >= 1, default 1
    max_iter : int >= 1, default 500
    tol : float > 0, default 1e-14
        Stop when the squared error changes by less than ``tol * ||cp||^2`` in a sweep.
    rng : int, Generator or None

    Returns
    -------
    ProjectionResult

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, concatenate
    >>> t = random_cp((5, 5, 5), 2, rng=np.random.default_rng(0))
    >>> res = project_rank(concatenate(t, t), 2)  # 4 components, rank 2 really
    >>> res.cp.weights.shape[0], bool(res.relative_error < 1e-7)
    (2, True)
    """
    f = "project_rank"
    t = as_cp(cp)
    if cp_rank(t) <= rank:
        return ProjectionResult(t, 0.0, 0.0, 0, True)
    _check_projectable(cp_rank(t), "The 'cp' parameter", f)
    original = t
    t_norm = norm(original)
    merged = _merge_parallel(t)
    if cp_rank(merged) <= rank:
        err = distance(merged, original)
        return ProjectionResult(merged, err, err / t_norm if t_norm > 0 else 0.0, 0, True)
    t = merged
    gen = as_generator(rng)
    best: ProjectionResult | None = None
    for r, stream in enumerate(gen.spawn(n_restarts)):
        if r == 0 and init is not None:
            w = as_cp(init, name="init")
            if cp_shape(w) != cp_shape(t) or cp_rank(w) != rank:
                raise ValueError(
                    f"The 'init' of {f} must have shape {cp_shape(t)} and {rank} components. "
                    f"Got {cp_shape(w)} with {cp_rank(w)}."
                )
            factors = [x.copy() for x in w.factors]
            factors[0] = factors[0] * w.weights[None, :]
        else:
            factors = _projection_init(t, rank, stream, random=r > 0)
        factors, it, conv = _project_als(t, factors, max_iter, tol)
        x = CPTensor((np.ones(rank), factors))
        err = distance(x, original)  # against the input, not the merged tensor
        res = ProjectionResult(x, err, err / t_norm if t_norm > 0 else 0.0, it, conv)
        if best is None or res.error < best.error:
            best = res
    assert best is not None
    return best


# ---------------------------------------------------------------------- iteration
@dataclass(frozen=True, eq=False)
class IterationResult:
    """Result of `bellman_iteration`.

    Attributes
    ----------
    q : tuple of CPTensor
        The last iterate Q_T.
    changes : float array (T,)
        ||Q_{t+1} - Q_t|| (state-weighted Frobenius norm) after every iteration.
    errors : float array (T + 1,)
        ||Q_t - Q^pi|| for t = 0..T, Q^pi from `evaluate_policy` (empty with
        ``track_errors=False``).
    projection_errors : float array (T,)
        Largest relative error of Pi_k over the states at every iteration (0 when the
        backup already had rank <= k).
    converged : bool
        Whether the ``tol`` rule stopped it (always False with ``tol=None``).
    """

    q: tuple[CPTensor, ...]
    changes: NDArray[np.float64]
    errors: NDArray[np.float64]
    projection_errors: NDArray[np.float64]
    converged: bool

    @property
    def n_iter(self) -> int:
        return int(self.changes.shape[0])


def _zero_q(pm: PlanningModel) -> list[CPTensor]:
    return [constant_cp(0.0, pm.action_shape)] * pm.n_states


@validate_params(
    model=Checked("a Model (an MMDP, a fitted model, a PlanningModel)"),
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions"),
    rank=Int(1, MAX_PLAN_RANK),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
    n_iter=Int(1, MAX_BELLMAN_ITER),
    tol=(Real(0.0), NONE),
    q0=(Checked("a sequence of CP tensors, one per state"), NONE),
    state_weights=Checked("|S| non-negative weights, not all zero, or None"),
    max_iter_projection=Int(1, MAX_ITER),
    track_errors=Flag(),
    rng=SEED,
)
def bellman_iteration(
    model: Model,
    policy: ArrayLike,
    rank: int,
    *,
    gamma: float | None = None,
    n_iter: int = 100,
    tol: float | None = None,
    q0: Sequence[CPTensor] | None = None,
    state_weights: ArrayLike | None = None,
    max_iter_projection: int = 200,
    track_errors: bool = True,
    rng: int | np.random.Generator | None = None,
) -> IterationResult:
    """Q_{t+1} = Pi_k T^pi Q_t (the paper's Figure 3), from Q_0 = ``q0`` (default zero).

    Runs ``n_iter`` iterations, or stops earlier once ||Q_{t+1} - Q_t|| <= ``tol``. Each
    projection is warm-started from the previous iterate. With ``rank`` >= k1 + rank(P(s))
    for every s (Theorem 1: k1 + k2 |S| always suffices) no projection is needed and the
    iteration is exact: T^pi is a gamma-contraction in the sup norm over (s, u), and for the
    uniform pi in `q_distance` with rho the stationary distribution of P^pi, so
    ``errors[t] <= C gamma^t errors[0]`` in any norm, with C = 1 in those two (Corollary 1.1;
    in the plain Frobenius norm C can exceed 1, by about 1 % in the tests). With a smaller
    rank the iteration can stall at a residual error, which ``errors`` reports.

    Parameters
    ----------
    state_weights : array (|S|,), optional
        State weights rho of `q_distance` (the root-mean-square variant of the paper's
        ||.||_{pi,F}) for ``changes``, ``errors`` and ``tol`` (default ones). Pi_k acts
        state by state, so the weights change the norm, not the iterates.
    track_errors : bool, default True
        Compute Q^pi exactly (`evaluate_policy`) and record ||Q_t - Q^pi||; switch it
        off inside Algorithm 1, where the exact evaluation is what the iteration replaces.
    """
    f = "bellman_iteration"
    if n_iter * max_iter_projection > MAX_PROJECTION_SWEEPS:
        raise ValueError(
            f"{f}: 'n_iter' ({n_iter}) times 'max_iter_projection' ({max_iter_projection}) "
            f"allows {n_iter * max_iter_projection:.3g} projection sweeps; at most "
            f"{MAX_PROJECTION_SWEEPS:.0e}."
        )
    pm, pi = _check_model_policy(model, policy, gamma)
    gen = as_generator(rng)
    backup_size = max(
        cp_rank(r) + cp_rank(p) for r, p in zip(pm.rewards, pm.transitions, strict=True)
    )
    if backup_size > rank:  # Pi_k (and the errors' Gram matrices): refuse before any of it
        _check_projectable(backup_size, "The backups T^pi Q(s) of the 'model' parameter", f)
    q = list(_check_q(q0, pm, "q0")) if q0 is not None else _zero_q(pm)
    state_weights = _state_weights(state_weights, pm.n_states, "state_weights")
    q_pi = evaluate_policy(pm, pi).q if track_errors else None
    errors = [q_distance(q, q_pi, state_weights)] if q_pi is not None else []
    changes: list[float] = []
    proj_errors: list[float] = []
    converged = False
    for _ in range(n_iter):
        backup = _backup(pm, state_values(q, pi))
        new, worst = [], 0.0
        for s, t in enumerate(backup):
            warm = q[s] if cp_rank(q[s]) == rank else None
            res = project_rank(t, rank, init=warm, max_iter=max_iter_projection, rng=gen)
            new.append(res.cp)
            worst = max(worst, res.relative_error)
        changes.append(q_distance(new, q, state_weights))
        q = new
        if q_pi is not None:
            errors.append(q_distance(q, q_pi, state_weights))
        proj_errors.append(worst)
        if tol is not None and changes[-1] <= tol:
            converged = True
            break
    return IterationResult(
        tuple(q), np.array(changes), np.array(errors), np.array(proj_errors), converged
    )


# ---------------------------------------------------------------------- improvement
def _best_responses(
    cp: CPTensor, start: NDArray[np.intp], max_rounds: int
) -> tuple[NDArray[np.intp], float]:
    """Coordinate ascent over agents from ``start``: each agent takes its best action given
    the others, until no agent changes (a local maximum); O(n k |U|) per agent update."""
    u = start.copy()
    n = len(cp.factors)
    rows = np.array([cp.factors[i][u[i]] for i in range(n)])  # (n, k)
    for _ in range(max_rounds):
        changed = False
        for i in range(n):
            others = cp.weights * np.prod(np.delete(rows, i, axis=0), axis=0)
            scores = cp.factors[i] @ others
            a = int(np.argmax(scores))
            if scores[a] > scores[u[i]] + 1e-15 * max(abs(scores[a]), 1.0):
                u[i] = a
                rows[i] = cp.factors[i][a]
                changed = True
        if not changed:
            break
    value = float((cp.weights * np.prod(rows, axis=0)).sum())
    return u, value


@validate_params(
    q=Checked("a non-empty sequence of CP tensors, one per state"),
    exact_max_entries=Int(1, MAX_EXHAUSTIVE),
    n_restarts=Int(1, MAX_RESTARTS),
    max_rounds=Int(1, MAX_ITER),
    rng=SEED,
)
def greedy_actions(
    q: Sequence[CPTensor],
    *,
    exact_max_entries: int = 10**6,
    n_restarts: int = 16,
    max_rounds: int = 100,
    rng: int | np.random.Generator | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """argmax_u Q(s)(u) for every state: the joint actions (|S|, n) and their values (|S|,).

    Exact (an exhaustive search in chunks, `max_entry`) when the
    joint space has at most ``exact_max_entries`` entries; otherwise alternating per-agent
    best responses from the heaviest component's per-agent argmax and ``n_restarts - 1``
    random joint actions, the best local maximum kept (not guaranteed global).
    """
    f = "greedy_actions"
    q = _q_states(q, f)
    gen = as_generator(rng)
    acts, vals = [], []
    for cp in q:
        shape = cp_shape(cp)
        if math.prod(shape) <= exact_max_entries:
            value, index = max_entry(cp, max_entries=exact_max_entries)
            acts.append(np.array(index, dtype=np.intp))
            vals.append(value)
            continue
        # Start 0: per agent, the argmax of the heaviest component (exact for rank 1 with
        # nonnegative factors); the other starts are random joint actions.
        size = np.abs(cp.weights) * np.prod([np.abs(a).max(axis=0) for a in cp.factors], axis=0)
        heavy = int(np.argmax(size))
        sign = 1.0 if cp.weights[heavy] >= 0 else -1.0
        first = [
            int(np.argmax((sign if i == 0 else 1.0) * a[:, heavy]))
            for i, a in enumerate(cp.factors)
        ]
        starts = [np.array(first, dtype=np.intp)]
        starts += [gen.integers(0, np.array(shape)).astype(np.intp) for _ in range(n_restarts - 1)]
        best_u, best_v = None, -math.inf
        for st in starts:
            u, v = _best_responses(cp, st, max_rounds)
            if v > best_v:
                best_u, best_v = u, v
        assert best_u is not None
        acts.append(best_u)
        vals.append(best_v)
    return np.array(acts, dtype=np.intp), np.array(vals)


@validate_params(
    q=Checked("a non-empty sequence of CP tensors, one per state"),
    kind=Options(IMPROVEMENTS),
    epsilon=Real(0.0, 1.0),
    temperature=Real(0.0, low_open=True),
    exact_max_entries=Int(1, MAX_EXHAUSTIVE),
    n_restarts=Int(1, MAX_RESTARTS),
    actions=Checked("greedy joint actions, an int array (|S|, n), or None"),
    rng=SEED,
)
def improve_policy(
    q: Sequence[CPTensor],
    *,
    kind: str = "greedy",
    epsilon: float = 0.1,
    temperature: float = 1.0,
    exact_max_entries: int = 10**6,
    n_restarts: int = 16,
    actions: ArrayLike | None = None,
    rng: int | np.random.Generator | None = None,
) -> NDArray[np.float64]:
    """A factorised policy (|S|, n, |U|) from Q: greedy, epsilon-greedy or softmax.

    ``actions`` (|S|, n), if given, are the greedy joint actions to build on (e.g. from a
    `greedy_actions` call already made); otherwise they are searched for.

    - ``"greedy"``: every agent plays its part of the greedy joint action (deterministic).
    - ``"epsilon-greedy"``: each agent plays it with probability 1 - epsilon and a uniform
      action otherwise, so every action keeps probability at least epsilon / |U|.
    - ``"softmax"``: agent i plays a with probability proportional to
      exp(Q(s)(a, u*_{-i}) / temperature), the other agents at the greedy joint action u*
      (the factorised analogue of a Boltzmann policy).
    """
    f = "improve_policy"
    q = _q_states(q, f)
    shape = cp_shape(q[0])
    if actions is None:
        acts, _ = greedy_actions(
            q, exact_max_entries=exact_max_entries, n_restarts=n_restarts, rng=rng
        )
    else:
        acts = np.asarray(actions)
        if (
            acts.shape != (len(q), len(shape))
            or not np.issubdtype(acts.dtype, np.integer)
            or acts.min() < 0
            or np.any(acts >= np.array(shape))
        ):
            raise ValueError(
                f"The 'actions' parameter of {f} must be {len(q)} joint actions of shape "
                f"{shape} (int array ({len(q)}, {len(shape)}))."
            )
    greedy = deterministic_policy(acts, shape)
    if kind == "greedy":
        return greedy
    if kind == "epsilon-greedy":
        ns, n = acts.shape
        return mix_policies(greedy, uniform_policy(ns, n, shape), epsilon)
    out = np.zeros_like(greedy)
    for s, x in enumerate(q):
        cp = as_cp(x, name="q")
        rows = np.array([cp.factors[i][acts[s, i]] for i in range(len(shape))])
        for i in range(len(shape)):
            scores = cp.factors[i] @ (cp.weights * np.prod(np.delete(rows, i, axis=0), axis=0))
            z = (scores - scores.max()) / temperature
            e = np.exp(z)
            out[s, i, : e.shape[0]] = e / e.sum()
    return out


@dataclass(frozen=True, eq=False)
class PolicyIterationResult:
    """Result of `policy_iteration`.

    Attributes
    ----------
    policy : float array (|S|, n, |U|)
        The final deterministic factorised policy.
    actions : int array (|S|, n)
        Its joint action per state.
    evaluation : PolicyEvaluation
        Q, V of the final policy.
    values : list of float arrays
        V^pi of every policy visited.
    converged : bool
        The greedy step returned the same joint actions (or no value improved).
    """

    policy: NDArray[np.float64]
    actions: NDArray[np.intp]
    evaluation: PolicyEvaluation
    values: list[NDArray[np.float64]]
    converged: bool

    @property
    def n_iter(self) -> int:
        return len(self.values)


@validate_params(
    model=Checked("a Model (an MMDP, a fitted model, a PlanningModel)"),
    gamma=(Real(0.0, 1.0, high_open=True), NONE),
    policy=(Checked("an (|S|, n, |U|) array of per-agent distributions"), NONE),
    max_iter=Int(1, MAX_ITER),
    exact_max_entries=Int(1, MAX_EXHAUSTIVE),
    n_restarts=Int(1, MAX_RESTARTS),
    rng=SEED,
)
def policy_iteration(
    model: Model,
    *,
    gamma: float | None = None,
    policy: ArrayLike | None = None,
    max_iter: int = 100,
    exact_max_entries: int = 10**6,
    n_restarts: int = 16,
    rng: int | np.random.Generator | None = None,
) -> PolicyIterationResult:
    """Policy iteration in CP form: exact evaluation, greedy joint action, until stable.

    Deterministic joint policies are factorised, so the iteration stays in the policy class.
    It starts from ``policy`` (default uniform). With the exact greedy step (joint spaces up
    to ``exact_max_entries``) it ends at an optimal policy; with best responses the greedy
    step is a local search, and the loop also stops when no state's value improves.

    Warns
    -----
    ConvergenceWarning
        If ``max_iter`` is reached.
    """
    pm = as_planning_model(model, gamma)
    shape = pm.action_shape
    ns, n = pm.n_states, len(shape)
    gen = as_generator(rng)
    pi = (
        uniform_policy(ns, n, shape)
        if policy is None
        else check_policy(policy, n_states=ns, action_counts=shape)
    )
    ev = evaluate_policy(pm, pi)
    values = [ev.v]
    acts = np.full((ns, n), -1, dtype=np.intp)
    for _ in range(max_iter):
        new_acts, _ = greedy_actions(
            ev.q, exact_max_entries=exact_max_entries, n_restarts=n_restarts, rng=gen
        )
        new_pi = deterministic_policy(new_acts, shape)
        new_ev = evaluate_policy(pm, new_pi)
        stable = np.array_equal(new_acts, acts)
        no_gain = np.all(new_ev.v <= ev.v + 1e-12 * max(1.0, float(np.abs(ev.v).max())))
        if stable or (no_gain and acts.min() >= 0):
            if not stable and no_gain:
                new_acts, new_pi, new_ev = acts, pi, ev  # keep the policy that was not beaten
            return PolicyIterationResult(new_pi, new_acts, new_ev, values, True)
        acts, pi, ev = new_acts, new_pi, new_ev
        values.append(ev.v)
    _parallel.warn(
        f"policy_iteration stopped at max_iter={max_iter} with the policy still changing.",
        ConvergenceWarning,
    )
    return PolicyIterationResult(pi, acts, ev, values, False)
