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

# re-exported: the greedy steps and Pi_k (with its limits) moved to private modules
from ._planning_greedy import IMPROVEMENTS, greedy_actions, improve_policy
from ._planning_projection import MAX_PLAN_RANK, ProjectionResult, _check_projectable, project_rank
from ._planning_projection import PROJECT_MAX_COMPONENTS as PROJECT_MAX_COMPONENTS
from ._validation import (
    MAX_EXHAUSTIVE,
    MAX_ITER,
    MAX_RESTARTS,
    NONE,
    SEED,
    Checked,
    Flag,
    Int,
    Real,
    as_generator,
    as_real,
    check_float,
    validate_params,
)
from .cp import CPTensor, as_cp, concatenate, constant_cp, cp_rank, cp_shape, distance
from .exceptions import ConvergenceWarning, InvalidParameterError
from .policies import check_policy, deterministic_policy, uniform_policy
from .protocols import CPModelMixin, Model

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
