"""Tests of ``tesseract_mb.planning``: T^pi in CP form, exact evaluation, Pi_k, iteration, greedy.

Every CP-form quantity is checked against a dense reference built on small MMDPs: R as an
array (|S|, |U|^n) and P as (|S|, |U|^n, |S|) from ``tesseract_mb.cp.to_dense``, the joint
policy as the outer product of the agents' distributions, V^pi = solve(I - gamma P^pi, R^pi)
and Q^pi = R + gamma P V^pi. Optima come from brute force over every deterministic joint
policy, from dense value iteration and (optionally) from mdptoolbox-hiive.

Tolerances, stated once and quoted in the failure messages:

- ``EXACT_TOL = 1e-10`` (max abs): CP evaluation against the dense linear solve. Values are at
  most 1 / (1 - 0.95) = 20 and the systems have at most 4 states, so both sides are exact to
  ~1e-14; a wrong term (a missing gamma, a transposed P^pi) is O(0.01) or more.
- ``OPT_TOL = 1e-8`` (max abs): policy iteration against the optimal values.
- ``GRAM_FLOOR = 1e-7`` (relative to ||Q^pi||): the package measures distances through Gram
  matrices, sqrt(||A||^2 + ||B||^2 - 2 <A, B>), whose absolute accuracy is about
  sqrt(K eps) ||A|| ~ 1e-8 ||A|| near zero. Errors below this floor are round-off, so bounds
  on the iteration errors carry it as an additive slack and ratio checks skip such terms.
- ``CONTRACTION_C = 1 + 1e-9``: the constant in errors[t] <= C gamma^t errors[0].

Where an error must be measured more accurately than ``GRAM_FLOOR`` (Pi_k on exactly low-rank
inputs), the tests densify the small tensors and use ``numpy.linalg.norm``.

Measured numbers quoted in docstrings come from ``python -m pytest tests/test_planning.py -s``.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import pytest
import tensorly
from hypothesis import given, settings
from hypothesis import strategies as st
from tensorly.decomposition import parafac

import tesseract_mb._planning_greedy as greedy_mod
import tesseract_mb.cp as cp_mod
import tesseract_mb.planning as planning_mod
from tesseract_mb import (
    deterministic_policy,
    generate_mmdp,
    random_policy,
    stationary_distribution,
    uniform_policy,
)
from tesseract_mb.cp import (
    CPTensor,
    concatenate,
    cp_rank,
    evaluate,
    norm,
    random_cp,
    scale,
    to_dense,
)
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.planning import (
    IMPROVEMENTS,
    bellman_iteration,
    bellman_operator,
    evaluate_policy,
    greedy_actions,
    improve_policy,
    policy_iteration,
    project_rank,
    q_distance,
    state_values,
)

EXACT_TOL = 1e-10
OPT_TOL = 1e-8
GRAM_FLOOR = 1e-7
CONTRACTION_C = 1.0 + 1e-9
STRUCTURES = ("mixture", "independent")


# ---------------------------------------------------------------------- dense references
def dense_model(m) -> tuple[np.ndarray, np.ndarray]:
    """R (|S|, |U|^n) and P (|S|, |U|^n, |S|), joint actions in C order of the dense tensor."""
    ns = m.n_states
    r = np.stack([to_dense(m.reward(s)).reshape(-1) for s in range(ns)])
    p = np.stack([to_dense(m.transition(s)).reshape(-1, ns) for s in range(ns)])
    return r, p


def joint_policy(pi: np.ndarray) -> np.ndarray:
    """pi(u | s) = prod_i pi_i(u_i | s) over joint actions: (|S|, |U|^n), same C order."""
    return np.stack([functools.reduce(np.multiply.outer, list(p)).reshape(-1) for p in pi])


def dense_evaluation(
    r: np.ndarray, p: np.ndarray, pi_joint: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """V^pi, Q^pi (|S|, |U|^n), R^pi, P^pi by the flattened linear system."""
    r_pi = (pi_joint * r).sum(axis=1)
    p_pi = np.einsum("su,sut->st", pi_joint, p)
    v = np.linalg.solve(np.eye(r.shape[0]) - gamma * p_pi, r_pi)
    return v, r + gamma * p @ v, r_pi, p_pi


def dense_q(q) -> np.ndarray:
    return np.stack([to_dense(x).reshape(-1) for x in q])


def brute_force_optimum(r: np.ndarray, p: np.ndarray, gamma: float) -> np.ndarray:
    """max over every deterministic joint policy of V^pi, state by state: (|S|,).

    Deterministic joint policies are exactly the deterministic factorised ones, and an
    optimal one exists among them; the test also checks that one policy attains every
    state's maximum (it dominates), as the theory says.
    """
    ns, na = r.shape
    pols = np.array(list(itertools.product(range(na), repeat=ns)))  # (N, |S|)
    states = np.arange(ns)
    p_pol = p[states[None, :], pols]  # (N, |S|, |S|)
    r_pol = r[states[None, :], pols]  # (N, |S|)
    v = np.linalg.solve(np.eye(ns)[None] - gamma * p_pol, r_pol[..., None])[..., 0]
    best = v.max(axis=0)
    dominating = np.abs(v - best).max(axis=1).min()
    assert dominating <= 1e-12, f"no deterministic policy attains all maxima ({dominating:.3g})"
    return best


def dense_value_iteration(r: np.ndarray, p: np.ndarray, gamma: float) -> np.ndarray:
    """V* by value iteration to a change below 1e-15 (at most 20000 sweeps)."""
    v = np.zeros(r.shape[0])
    for _ in range(20000):
        new = (r + gamma * p @ v).max(axis=1)
        if np.abs(new - v).max() <= 1e-15:
            return new
        v = new
    return v


def relative_dense_error(x: CPTensor, ref: CPTensor) -> float:
    a, b = to_dense(x), to_dense(ref)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def forbid_dense(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every dense code path raise, so a passing test proves none was taken."""

    def refuse(*args, **kwargs):
        raise AssertionError("densified a CP tensor")

    monkeypatch.setattr(tensorly, "cp_to_tensor", refuse)
    monkeypatch.setattr(cp_mod, "check_dense_size", refuse)
    monkeypatch.setattr(cp_mod, "to_dense", refuse)
    monkeypatch.setattr(greedy_mod, "max_entry", refuse)  # the exact greedy search


def small_mmdp(n, nu, ns, *, k1=2, k2=2, gamma=0.9, structure="mixture", seed=0, min_prob=1e-3):
    return generate_mmdp(
        n,
        nu,
        ns,
        reward_rank=k1,
        transition_rank=k2,
        gamma=gamma,
        structure=structure,
        min_prob=min_prob,
        rng=seed,
    )


def components(m, s: int) -> int:
    """rank(R(s)) + rank(P(s)): the component count of T^pi Q(s) (Theorem 1)."""
    return cp_rank(m.reward(s)) + cp_rank(m.transition(s))


# ---------------------------------------------------------------------- 1. evaluation
@st.composite
def planning_problems(draw):
    n = draw(st.integers(1, 3))
    nu = draw(st.integers(2, 4))
    ns = draw(st.integers(1, 4))
    k1 = draw(st.integers(1, 3))
    k2 = draw(st.integers(1, 3))
    structure = draw(st.sampled_from(STRUCTURES))
    gamma = draw(st.floats(0.0, 0.95))
    seed = draw(st.integers(0, 2**32 - 1))
    policy_kind = draw(st.sampled_from(["random_policy", "dirichlet", "deterministic"]))
    override = draw(st.booleans())
    rng = np.random.default_rng(seed)
    # With `override` the model carries another discount and `gamma=` must win.
    m = small_mmdp(
        n, nu, ns, k1=k1, k2=k2, gamma=0.5 if override else gamma, structure=structure, seed=seed
    )
    if policy_kind == "random_policy":
        pi = random_policy(ns, n, nu, rng=rng)
    elif policy_kind == "dirichlet":
        conc = draw(st.floats(0.1, 5.0))
        pi = rng.dirichlet(np.full(nu, conc), size=(ns, n))
    else:
        pi = deterministic_policy(rng.integers(0, nu, size=(ns, n)), nu)
    return m, pi, gamma, override


@settings(max_examples=200, deadline=None)
@given(planning_problems())
def test_evaluate_policy_matches_dense_linear_solve(problem):
    m, pi, gamma, override = problem
    ev = evaluate_policy(m, pi, gamma=gamma) if override else evaluate_policy(m, pi)
    r, p = dense_model(m)
    v, q, r_pi, p_pi = dense_evaluation(r, p, joint_policy(pi), gamma)
    label = f"n={m.n_agents} |U|={m.n_actions} |S|={m.n_states} {m.structure} gamma={gamma}"
    for name, got, want in [
        ("R^pi", ev.r_pi, r_pi),
        ("P^pi", ev.p_pi, p_pi),
        ("V^pi", ev.v, v),
        ("Q^pi", dense_q(ev.q), q),
    ]:
        err = np.abs(got - want).max()
        assert err <= EXACT_TOL, f"{label}: {name} off the dense solve by {err:.3g} > {EXACT_TOL}"
    counts = [cp_rank(x) for x in ev.q]
    want_counts = [components(m, s) for s in range(m.n_states)]
    assert counts == want_counts, f"{label}: Q^pi component counts {counts} != {want_counts}"


# ---------------------------------------------------------------------- 2. Bellman operator
@settings(max_examples=60, deadline=None)
@given(planning_problems(), st.lists(st.integers(1, 6), min_size=4, max_size=4))
def test_bellman_operator_matches_dense(problem, q_ranks):
    m, pi, gamma, override = problem
    rng = np.random.default_rng(q_ranks)
    q = [random_cp(m.action_shape, q_ranks[s], rng=rng) for s in range(m.n_states)]
    tq = bellman_operator(m, q, pi, gamma=gamma) if override else bellman_operator(m, q, pi)
    r, p = dense_model(m)
    v = (joint_policy(pi) * dense_q(q)).sum(axis=1)
    want = r + gamma * p @ v
    err = np.abs(dense_q(tq) - want).max()
    assert err <= EXACT_TOL, f"T^pi Q off the dense backup by {err:.3g} > {EXACT_TOL}"
    counts = [cp_rank(x) for x in tq]
    want_counts = [components(m, s) for s in range(m.n_states)]
    assert counts == want_counts, (
        f"T^pi Q has {counts} components for Q ranks {q_ranks[: m.n_states]}; "
        f"Theorem 1 says rank(R(s)) + rank(P(s)) = {want_counts}"
    )


def test_state_values_is_the_policy_inner_product():
    m = small_mmdp(2, 3, 3, seed=4)
    rng = np.random.default_rng(4)
    q = [random_cp(m.action_shape, 3, rng=rng) for _ in range(3)]
    pi = random_policy(3, 2, 3, rng=rng)
    want = (joint_policy(pi) * dense_q(q)).sum(axis=1)
    np.testing.assert_allclose(state_values(q, pi), want, rtol=0, atol=EXACT_TOL)


# ---------------------------------------------------------------------- 3. policy iteration
PI_CASES = [
    # (n, |U|, |S|, structure, gamma, seed, hard): "hard" models have k1 = k2 = 3 and
    # min_prob = 0, and policy iteration needs at least two improvements on them (checked),
    # so stopping after the first greedy step cannot pass. On the "independent" (cyclic-edge)
    # structure the first greedy step is usually already optimal: measured, 7 of 40 seeds of
    # (2, 2, 4) and 10 of 40 of (2, 4, 3) need a second improvement; the seeds are such ones.
    (1, 3, 3, "mixture", 0.9, 0, False),
    (2, 2, 3, "independent", 0.9, 1, False),
    (2, 3, 2, "mixture", 0.5, 2, False),
    (3, 2, 3, "independent", 0.8, 3, False),
    (3, 2, 4, "mixture", 0.95, 4, False),
    (2, 3, 3, "mixture", 0.0, 5, False),
    (2, 4, 2, "independent", 0.7, 6, False),
    (3, 3, 2, "mixture", 0.9, 7, False),
    (2, 2, 4, "independent", 0.95, 15, True),
    (2, 3, 3, "mixture", 0.95, 5, True),
    (3, 2, 4, "mixture", 0.95, 0, True),
    (1, 4, 4, "independent", 0.95, 1, True),
    (2, 4, 3, "independent", 0.95, 18, True),
]
PI_NAMES = ("n", "nu", "ns", "structure", "gamma", "seed", "hard")


def pi_model(n, nu, ns, structure, gamma, seed, hard):
    if hard:
        return small_mmdp(
            n, nu, ns, k1=3, k2=3, gamma=gamma, structure=structure, seed=seed, min_prob=0.0
        )
    return small_mmdp(n, nu, ns, gamma=gamma, structure=structure, seed=seed)


@pytest.mark.parametrize(PI_NAMES, PI_CASES)
def test_policy_iteration_reaches_the_optimum(n, nu, ns, structure, gamma, seed, hard):
    m = pi_model(n, nu, ns, structure, gamma, seed, hard)
    res = policy_iteration(m, rng=seed)
    r, p = dense_model(m)
    v_star = brute_force_optimum(r, p, gamma)
    v_vi = dense_value_iteration(r, p, gamma)
    assert np.abs(v_vi - v_star).max() <= OPT_TOL, "the two dense references disagree"
    label = f"n={n} |U|={nu} |S|={ns} {structure} gamma={gamma}"
    err = np.abs(res.evaluation.v - v_star).max()
    assert err <= OPT_TOL, f"{label}: policy iteration V off V* by {err:.3g} > {OPT_TOL}"
    assert res.converged, f"{label}: not converged after {res.n_iter} policies"
    if hard:
        assert res.n_iter >= 3, f"{label}: precondition: only {res.n_iter} policies visited"
    np.testing.assert_array_equal(res.policy, deterministic_policy(res.actions, nu))
    # The final policy is greedy for its own Q: Q(s, u(s)) = max_u Q(s, u).
    q = dense_q(res.evaluation.q)
    lin = np.ravel_multi_index(tuple(res.actions.T), (nu,) * n)
    gap = np.abs(q[np.arange(ns), lin] - q.max(axis=1)).max()
    assert gap <= OPT_TOL, f"{label}: final policy is not greedy for its Q (gap {gap:.3g})"
    # Policy improvement: V of the visited policies never decreases.
    vals = np.array(res.values)
    drops = (vals[:-1] - vals[1:]).max() if len(vals) > 1 else 0.0
    assert drops <= 1e-12, f"{label}: V decreased by {drops:.3g} between policies"


@pytest.mark.parametrize(PI_NAMES, [c for c in PI_CASES if c[4] > 0])
def test_policy_iteration_matches_mdptoolbox(n, nu, ns, structure, gamma, seed, hard):
    """Against hiive.mdptoolbox's PolicyIteration on the flattened MMDP (A = |U|^n actions).

    mdptoolbox needs gamma in (0, 1] and rows stochastic to 10 eps, so P is renormalised (a
    change of ~1e-16).
    """
    mdptoolbox = pytest.importorskip("hiive.mdptoolbox.mdp")
    m = pi_model(n, nu, ns, structure, gamma, seed, hard)
    r, p = dense_model(m)
    p = p / p.sum(axis=2, keepdims=True)
    ref = mdptoolbox.PolicyIteration(
        np.ascontiguousarray(p.transpose(1, 0, 2)), r, gamma, max_iter=1000
    )
    ref.run()
    v_ref = np.asarray(ref.V, dtype=float).reshape(-1)
    res = policy_iteration(m, rng=seed)
    err = np.abs(res.evaluation.v - v_ref).max()
    assert err <= OPT_TOL, f"policy_iteration V off mdptoolbox's by {err:.3g} > {OPT_TOL}"


def test_policy_iteration_gamma_override_and_start_policy():
    m = small_mmdp(2, 3, 3, gamma=0.9, seed=11)
    r, p = dense_model(m)
    start = deterministic_policy(np.zeros((3, 2), dtype=np.intp), 3)
    res = policy_iteration(m, gamma=0.6, policy=start, rng=0)
    err = np.abs(res.evaluation.v - brute_force_optimum(r, p, 0.6)).max()
    assert err <= OPT_TOL, f"gamma=0.6 override: V off V* by {err:.3g}"
    v0 = dense_evaluation(r, p, joint_policy(start), 0.6)[0]
    np.testing.assert_allclose(res.values[0], v0, rtol=0, atol=EXACT_TOL)


def test_policy_iteration_warns_at_max_iter():
    m = small_mmdp(2, 3, 3, seed=12)
    with pytest.warns(ConvergenceWarning, match="max_iter=1"):
        res = policy_iteration(m, max_iter=1, rng=0)
    assert not res.converged


# ---------------------------------------------------------------------- 4. Pi_k
@pytest.mark.parametrize("shape", [(5, 5, 5), (4, 4, 4, 4), (3, 6, 2)])
@pytest.mark.parametrize(("k_in", "k"), [(1, 1), (1, 3), (2, 2), (3, 3), (2, 4)])
def test_project_rank_returns_low_rank_input(shape, k_in, k):
    t = random_cp(shape, k_in, rng=np.random.default_rng([k_in, k, len(shape)]))
    res = project_rank(t, k, rng=0)
    err = relative_dense_error(res.cp, t)
    assert err <= 1e-10, f"{k_in} components projected to rank {k}: relative error {err:.3g}"
    assert res.relative_error <= 1e-10
    assert cp_rank(res.cp) <= k


def _exactly_low_rank(kind: str, t: CPTensor, c: CPTensor) -> CPTensor:
    """t (rank k) written with more than k components, exactly."""
    if kind == "duplicate":
        return concatenate(t, t)
    if kind == "split":
        return concatenate(scale(t, 0.3), scale(t, 0.7))
    if kind == "permuted-duplicate":
        perm = np.arange(cp_rank(t))[::-1]
        return concatenate(t, CPTensor((t.weights[perm], [f[:, perm] for f in t.factors])))
    if kind == "plus-minus":
        return concatenate(t, c, scale(c, -1.0))
    if kind == "zero-weight":
        return concatenate(t, scale(c, 0.0))
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind", ["duplicate", "split", "permuted-duplicate", "plus-minus", "zero-weight"]
)
@pytest.mark.parametrize("shape", [(5, 5, 5), (4, 4, 4, 4), (3, 6, 2)])
@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("seed", range(3))
def test_project_rank_recovers_exactly_low_rank_input(kind, shape, k, seed):
    rng = np.random.default_rng([seed, k, len(shape)])
    t = random_cp(shape, k, rng=rng)
    c = random_cp(shape, 1, rng=rng)
    x = _exactly_low_rank(kind, t, c)
    assert cp_rank(x) > k
    res = project_rank(x, k, rng=seed)
    err = relative_dense_error(res.cp, x)
    assert err <= 1e-8, (
        f"{kind} of a rank-{k} {shape} tensor ({cp_rank(x)} components): Pi_{k} relative "
        f"error {err:.3g} > 1e-8"
    )
    assert cp_rank(res.cp) <= k


PARAFAC_CASES = [((5, 5, 5), 4, 2), ((5, 5, 5), 5, 2), ((5, 5, 5), 6, 3), ((4, 4, 4, 4), 5, 2)]
PARAFAC_CASES += [((4, 4, 4, 4), 6, 3), ((4, 4, 4, 4), 4, 3)]


def parafac_best(dense: np.ndarray, k: int) -> float:
    """Smallest ||T - X|| over tensorly parafac runs: init='svd' and four random inits."""
    errs = []
    for init, state in [("svd", None), *[("random", s) for s in range(4)]]:
        fit = parafac(
            tensorly.tensor(dense), k, init=init, random_state=state, n_iter_max=2000, tol=1e-12
        )
        errs.append(float(np.linalg.norm(tensorly.cp_to_tensor(fit) - dense)))
    return min(errs)


def _parafac_ratio(shape, k_in, k, seed) -> float:
    t = random_cp(shape, k_in, rng=np.random.default_rng([seed, k_in, k, len(shape)]))
    dense = to_dense(t)
    res = project_rank(t, k, n_restarts=5, max_iter=2000, rng=seed)
    err = float(np.linalg.norm(to_dense(res.cp) - dense))
    reported = res.error
    assert abs(reported - err) <= 1e-7 * np.linalg.norm(dense), (
        f"reported error {reported:.12g} != dense error {err:.12g}"
    )
    return err / parafac_best(dense, k)


@pytest.mark.parametrize(("shape", "k_in", "k"), PARAFAC_CASES)
@pytest.mark.parametrize("seed", range(2))
def test_project_rank_matches_tensorly_parafac(shape, k_in, k, seed):
    ratio = _parafac_ratio(shape, k_in, k, seed)
    assert ratio <= 1.01, (
        f"{k_in} components of {shape} to rank {k}: Pi_k error {ratio:.5f} x the best of 5 "
        "tensorly parafac runs (> 1.01)"
    )


@pytest.mark.slow
def test_project_rank_matches_tensorly_parafac_sweep():
    """20 seeds per case; measured: 120 of 120 within 1 %, the worst 1.003."""
    ratios = np.array([_parafac_ratio(*case, seed) for case in PARAFAC_CASES for seed in range(20)])
    print(
        f"Pi_k / parafac error ratio: within 1 % {np.mean(ratios <= 1.01):.3f}, "
        f"worst {ratios.max():.4f}"
    )
    assert np.mean(ratios <= 1.01) >= 0.95
    assert ratios.max() <= 1.05


@pytest.mark.parametrize("seed", range(3))
def test_project_rank_warm_start(seed):
    rng = np.random.default_rng(seed)
    t = random_cp((5, 5, 5), 5, rng=rng)
    k = 2
    rough = project_rank(t, k, max_iter=3, rng=seed)
    e_rough = relative_dense_error(rough.cp, t)
    warm = project_rank(t, k, init=rough.cp, rng=seed)
    e_warm = relative_dense_error(warm.cp, t)
    # ALS never increases the error, so a warm start cannot end above where it started.
    assert e_warm <= e_rough * (1 + 1e-9), f"warm start worsened {e_rough:.6g} -> {e_warm:.6g}"
    # The init is really used: ALS sweeps compose (two sweeps from x = one sweep from the
    # result of one sweep from x), a converged fit stays put, and a far init ends elsewhere.
    x = random_cp((5, 5, 5), k, rng=rng)
    two = project_rank(t, k, init=x, max_iter=2, rng=seed)
    one = project_rank(t, k, init=x, max_iter=1, rng=seed)
    again = project_rank(t, k, init=one.cp, max_iter=1, rng=seed)
    err = relative_dense_error(again.cp, two.cp)
    assert err <= 1e-12, f"sweeps do not compose from init ({err:.3g})"
    cold1 = relative_dense_error(project_rank(t, k, max_iter=1, rng=seed).cp, t)
    far1 = relative_dense_error(one.cp, t)
    assert abs(far1 - cold1) > 1e-3, "one sweep from a random init equals the default: ignored?"
    e_warm1 = relative_dense_error(project_rank(t, k, init=warm.cp, max_iter=1).cp, t)
    assert e_warm1 <= e_warm * (1 + 1e-9), f"one sweep from a fit worsened it to {e_warm1:.6g}"


def test_project_rank_bad_init():
    rng = np.random.default_rng(0)
    t = random_cp((5, 5, 5), 5, rng=rng)
    with pytest.raises(ValueError, match="'init'"):
        project_rank(t, 2, init=random_cp((5, 5, 5), 3, rng=rng))
    with pytest.raises(ValueError, match="'init'"):
        project_rank(t, 2, init=random_cp((5, 5, 4), 2, rng=rng))


# ---------------------------------------------------------------------- 5. Bellman iteration
@pytest.mark.parametrize("structure", STRUCTURES)
@pytest.mark.parametrize("gamma", [0.5, 0.9])
@pytest.mark.parametrize("start", ["zero", "random"])
@pytest.mark.parametrize("seed", range(3))
def test_bellman_iteration_contracts_at_full_rank(structure, gamma, start, seed):
    """errors[t] <= C gamma^t errors[0] with rank >= every rank(R(s)) + rank(P(s)).

    T^pi is a gamma-contraction in the norm weighted by rho(s) pi(u | s) with rho the
    stationary distribution of P^pi (Jensen, then rho P^pi = rho); for the uniform policy
    that is ``q_distance`` with ``state_weights = rho``, up to a constant. In the plain
    Frobenius norm, or for other policies, the bound does not hold in general: the mixture
    model generate_mmdp(3, 3, 3, gamma=0.8, rng=17) with the uniform policy and Q_0 = 0 has
    errors[1] = 1.006 gamma errors[0]. GRAM_FLOOR absorbs the Gram-distance round-off.
    """
    m = small_mmdp(3, 3, 3, gamma=gamma, structure=structure, seed=seed)
    pi = uniform_policy(3, 3, 3)
    ev = evaluate_policy(m, pi)
    rank = max(cp_rank(x) for x in ev.q)
    assert rank == max(components(m, s) for s in range(3))
    rho = stationary_distribution(ev.p_pi)
    rng = np.random.default_rng(seed)
    q0 = None if start == "zero" else [random_cp((3, 3, 3), 2, rng=rng) for _ in range(3)]
    res = bellman_iteration(m, pi, rank, n_iter=60, q0=q0, state_weights=rho, rng=seed)
    e = res.errors
    scale_q = q_distance(ev.q, [scale(x, 0.0) for x in ev.q], rho)
    t = np.arange(e.size)
    excess = e - (CONTRACTION_C * gamma**t * e[0] + GRAM_FLOOR * scale_q)
    assert excess.max() <= 0, (
        f"errors[{int(np.argmax(excess))}] exceeds C gamma^t errors[0] by {excess.max():.3g}"
    )
    np.testing.assert_array_equal(res.projection_errors, np.zeros(60))
    assert e[0] > 0.1 * scale_q, "precondition: the start is far from Q^pi"


@pytest.mark.parametrize("structure", STRUCTURES)
@pytest.mark.parametrize("policy", ["uniform", "random"])
@pytest.mark.parametrize("gamma", [0.5, 0.8, 0.95])
def test_bellman_iteration_error_ratio_tends_to_gamma(structure, policy, gamma):
    """errors[t+1] / errors[t] -> gamma: for t >= 10 the error is along the Perron vector of
    P^pi. Measured deviation below 3e-4 for every case here; the bound used is 0.01."""
    seed = int(gamma * 100)
    m = small_mmdp(3, 3, 3, gamma=gamma, structure=structure, seed=seed)
    pi = uniform_policy(3, 3, 3) if policy == "uniform" else random_policy(3, 3, 3, rng=seed)
    ev = evaluate_policy(m, pi)
    rank = max(cp_rank(x) for x in ev.q)
    rng = np.random.default_rng(seed)
    q0 = [random_cp((3, 3, 3), 2, rng=rng) for _ in range(3)]
    res = bellman_iteration(m, pi, rank, n_iter=120, q0=q0)
    e = res.errors
    q_norm = math.sqrt(sum(norm(x) ** 2 for x in ev.q))
    t = np.arange(10, e.size - 1)
    t = t[e[t + 1] > 1e-5 * q_norm]  # not at round-off
    assert t.size >= 5, f"only {t.size} iterations above round-off"
    ratios = e[t + 1] / e[t]
    dev = np.abs(ratios - gamma).max()
    assert dev <= 0.01, f"error ratios {ratios.min():.4f}..{ratios.max():.4f}, gamma {gamma}"


@pytest.mark.parametrize("structure", STRUCTURES)
def test_bellman_iteration_small_rank_reports_residual(structure):
    m = small_mmdp(3, 3, 3, gamma=0.8, structure=structure, seed=21)
    pi = random_policy(3, 3, 3, rng=21)
    ev = evaluate_policy(m, pi)
    res = bellman_iteration(m, pi, 1, n_iter=30, rng=0)
    assert res.n_iter == 30
    assert res.errors.shape == (31,)
    assert res.changes.shape == (30,)
    assert res.projection_errors.shape == (30,)
    assert np.all(np.isfinite(res.errors))
    assert res.errors[-1] > 0, "a rank-1 iterate cannot equal Q^pi here"
    assert np.all(res.projection_errors > 0), "every backup has rank > 1 and must be projected"
    assert all(cp_rank(x) == 1 for x in res.q)
    final = q_distance(res.q, ev.q)
    assert res.errors[-1] == pytest.approx(final, rel=1e-12), "errors[-1] is not ||Q_T - Q^pi||"
    assert not res.converged


def test_bellman_iteration_warm_starts_every_projection(monkeypatch):
    """Documented: each projection starts from the previous iterate (spied on project_rank)."""
    m = small_mmdp(3, 3, 3, gamma=0.8, seed=24)
    pi = random_policy(3, 3, 3, rng=24)
    calls = []
    real = planning_mod.project_rank

    def spy(t, rank, **kwargs):
        res = real(t, rank, **kwargs)
        calls.append((kwargs.get("init"), res.cp))
        return res

    monkeypatch.setattr(planning_mod, "project_rank", spy)
    res = bellman_iteration(m, pi, 2, n_iter=4, rng=0)
    assert len(calls) == 4 * 3, f"{len(calls)} projections for 4 iterations x 3 states"
    assert all(init is None for init, _ in calls[:3]), "Q_0 = 0 has rank 1: no warm start"
    for j in range(3, len(calls)):
        init, _ = calls[j]
        assert init is calls[j - 3][1], f"projection {j} not warm-started from Q_t(s)"
    assert all(a is b for a, (_, b) in zip(res.q, calls[-3:], strict=True))


def test_bellman_iteration_tol_stops_early():
    m = small_mmdp(2, 3, 3, gamma=0.8, seed=22)
    pi = random_policy(3, 2, 3, rng=22)
    tol = 1e-6
    res = bellman_iteration(m, pi, 2, n_iter=500, tol=tol, rng=0)
    assert res.converged
    assert res.n_iter < 500
    assert res.changes[-1] <= tol
    assert np.all(res.changes[:-1] > tol), "did not stop at the first change below tol"
    assert res.errors.shape == (res.n_iter + 1,)
    full = bellman_iteration(m, pi, 2, n_iter=40, rng=0)
    assert not full.converged
    assert full.n_iter == 40


def test_bellman_iteration_state_weights():
    """Weights change the norm, not the iterates: c * ones scales every error by sqrt(c),
    any rho gives q_distance with rho, and tol acts on the weighted changes."""
    m = small_mmdp(2, 3, 3, gamma=0.8, seed=23)
    pi = random_policy(3, 2, 3, rng=23)
    ev = evaluate_policy(m, pi)
    plain = bellman_iteration(m, pi, 2, n_iter=25, rng=5)
    four = bellman_iteration(m, pi, 2, n_iter=25, state_weights=4 * np.ones(3), rng=5)
    rho = np.array([0.7, 0.0, 2.5])
    weighted = bellman_iteration(m, pi, 2, n_iter=25, state_weights=rho, rng=5)
    for res in (four, weighted):
        for a, b in zip(res.q, plain.q, strict=True):
            np.testing.assert_array_equal(a.weights, b.weights)
            for fa, fb in zip(a.factors, b.factors, strict=True):
                np.testing.assert_array_equal(fa, fb)
    np.testing.assert_allclose(four.errors, 2 * plain.errors, rtol=1e-12)
    np.testing.assert_allclose(four.changes, 2 * plain.changes, rtol=1e-12)
    assert weighted.errors[-1] == pytest.approx(q_distance(weighted.q, ev.q, rho), rel=1e-12)
    per_state = [q_distance([x], [y]) for x, y in zip(weighted.q, ev.q, strict=True)]
    want = math.sqrt(sum(w * d**2 for w, d in zip(rho, per_state, strict=True)))
    assert weighted.errors[-1] == pytest.approx(want, rel=1e-9)
    # tol acts on the weighted changes: with 4 * ones they are doubled, so it stops at the
    # first t with 2 * changes[t] <= tol of the unweighted run.
    tol = 1e-5
    long = bellman_iteration(m, pi, 2, n_iter=500, rng=5)
    t_plain = bellman_iteration(m, pi, 2, n_iter=500, tol=tol, rng=5)
    t_four = bellman_iteration(m, pi, 2, n_iter=500, tol=tol, state_weights=4 * np.ones(3), rng=5)
    assert t_plain.n_iter == int(np.argmax(long.changes <= tol)) + 1
    assert t_four.n_iter == int(np.argmax(2 * long.changes <= tol)) + 1
    assert t_four.n_iter > t_plain.n_iter, "precondition: the doubled norm should stop later"


# ---------------------------------------------------------------------- 6. greedy actions
@pytest.mark.parametrize(("shape", "k"), [((4, 4, 4), 3), ((3, 3, 3, 3), 2), ((2, 5), 4)])
@pytest.mark.parametrize("seed", range(3))
def test_greedy_exact_equals_dense_argmax(shape, k, seed):
    rng = np.random.default_rng(seed)
    q = [random_cp(shape, k, rng=rng) for _ in range(3)]
    acts, vals = greedy_actions(q, rng=seed)
    assert acts.shape == (3, len(shape))
    for s, x in enumerate(q):
        d = to_dense(x)
        want = np.unravel_index(int(np.argmax(d)), shape)
        assert tuple(acts[s]) == want, f"state {s}: {tuple(acts[s])} != dense argmax {want}"
        assert vals[s] == pytest.approx(d.max(), rel=1e-12)


@pytest.mark.parametrize("shape", [(4, 4, 4), (3, 3, 3, 3), (6, 2, 5)])
@pytest.mark.parametrize("seed", range(5))
def test_greedy_best_response_exact_on_rank1_nonnegative(shape, seed):
    rng = np.random.default_rng(seed)
    q = [random_cp(shape, 1, rng=rng, nonnegative=True) for _ in range(2)]
    q.append(CPTensor((np.array([3.0]), q[0].factors)))  # a weight other than one
    acts, vals = greedy_actions(q, exact_max_entries=1, n_restarts=1, rng=seed)
    for s, x in enumerate(q):
        d = to_dense(x)
        assert vals[s] == pytest.approx(d.max(), rel=1e-12), f"state {s}: missed the maximum"
        assert evaluate(x, acts[s][None])[0] == pytest.approx(vals[s], rel=1e-12)


def test_greedy_best_response_rate_on_rank3_nonnegative():
    """Best responses (16 restarts) find the dense maximum of random nonnegative rank-3
    tensors (4, 4, 4, 4) in most cases; measured 30 of 30."""
    hits = 0
    for seed in range(30):
        rng = np.random.default_rng(seed)
        q = [random_cp((4, 4, 4, 4), 3, rng=rng, nonnegative=True)]
        acts, vals = greedy_actions(q, exact_max_entries=1, rng=seed)
        d = to_dense(q[0])
        assert vals[0] <= d.max() + 1e-12, "a value above the maximum"
        assert evaluate(q[0], acts)[0] == pytest.approx(vals[0], rel=1e-12)
        hits += bool(vals[0] >= d.max() * (1 - 1e-12))
    print(f"best-response greedy found the maximum in {hits}/30")
    assert hits >= 27, f"best responses found the maximum in only {hits}/30 (< 90 %)"


def test_greedy_best_response_at_scale_without_densifying(monkeypatch):
    n, nu, k = 10, 10, 4
    rng = np.random.default_rng(3)
    q = [random_cp((nu,) * n, k, rng=rng) for _ in range(2)]
    forbid_dense(monkeypatch)
    acts, vals = greedy_actions(q, n_restarts=8, rng=3)
    assert acts.shape == (2, n)
    for s, x in enumerate(q):
        got = evaluate(x, acts[s][None])[0]
        assert got == pytest.approx(vals[s], rel=1e-12, abs=1e-14), f"state {s}: value mismatch"
        # A local maximum: no single agent can improve by deviating.
        for i in range(n):
            alt = np.repeat(acts[s][None], nu, axis=0)
            alt[:, i] = np.arange(nu)
            best = evaluate(x, alt).max()
            assert best <= vals[s] + 1e-12 * max(1.0, abs(vals[s])), (
                f"state {s}: agent {i} improves {vals[s]:.6g} -> {best:.6g}"
            )


# ---------------------------------------------------------------------- 7. improvement
def _q_small(seed: int, shape=(4, 4, 4), k: int = 3, ns: int = 3):
    rng = np.random.default_rng(seed)
    return [random_cp(shape, k, rng=rng) for _ in range(ns)]


@pytest.mark.parametrize("seed", range(3))
def test_improve_policy_greedy(seed):
    q = _q_small(seed)
    pi = improve_policy(q, kind="greedy", rng=seed)
    acts, _ = greedy_actions(q, rng=seed)
    np.testing.assert_array_equal(pi, deterministic_policy(acts, 4))
    assert set(np.unique(pi)) <= {0.0, 1.0}


@pytest.mark.parametrize("epsilon", [0.0, 0.1, 0.5, 1.0])
def test_improve_policy_epsilon_greedy(epsilon):
    q = _q_small(1)
    pi = improve_policy(q, kind="epsilon-greedy", epsilon=epsilon, rng=1)
    np.testing.assert_allclose(pi.sum(axis=2), 1.0, rtol=0, atol=1e-12)
    assert pi.min() >= epsilon / 4 - 1e-15, f"min prob {pi.min():.3g} < epsilon/|U|"
    acts, _ = greedy_actions(q, rng=1)
    greedy_probs = np.take_along_axis(pi, acts[..., None], axis=2)[..., 0]
    np.testing.assert_allclose(greedy_probs, 1 - epsilon + epsilon / 4, rtol=0, atol=1e-12)


def test_improve_policy_softmax():
    q = _q_small(2)
    acts, _ = greedy_actions(q, rng=2)
    greedy = deterministic_policy(acts, 4)
    cold = improve_policy(q, kind="softmax", temperature=1e-9, rng=2)
    np.testing.assert_allclose(cold, greedy, rtol=0, atol=1e-12)
    hot = improve_policy(q, kind="softmax", temperature=1e9, rng=2)
    np.testing.assert_allclose(hot, 0.25, rtol=0, atol=1e-8)
    # At temperature 0.7 the dense formula: p_i(a) ~ exp(Q(a, u*_{-i}) / T).
    mid = improve_policy(q, kind="softmax", temperature=0.7, rng=2)
    for s, x in enumerate(q):
        d = to_dense(x)
        for i in range(3):
            idx = list(acts[s])
            idx[i] = slice(None)
            z = np.exp((d[tuple(idx)] - d[tuple(idx)].max()) / 0.7)
            np.testing.assert_allclose(mid[s, i], z / z.sum(), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"kind": "boltzmann"}, ValueError, "'kind'"),
        ({"kind": "epsilon-greedy", "epsilon": 1.5}, ValueError, "'epsilon'"),
        ({"kind": "epsilon-greedy", "epsilon": -0.1}, ValueError, "'epsilon'"),
        ({"kind": "softmax", "temperature": 0.0}, ValueError, "'temperature'"),
        ({"kind": "softmax", "temperature": -1.0}, ValueError, "'temperature'"),
        ({"kind": "softmax", "temperature": "hot"}, TypeError, "'temperature'"),
    ],
)
def test_improve_policy_bad_parameters(kwargs, error, match):
    with pytest.raises(error, match=match):
        improve_policy(_q_small(0), **kwargs)


def test_improvements_are_the_documented_options():
    assert IMPROVEMENTS == ("greedy", "epsilon-greedy", "softmax")


# ---------------------------------------------------------------------- 8. bad input
@pytest.fixture
def model_and_policy():
    m = small_mmdp(2, 3, 3, seed=30)
    return m, random_policy(3, 2, 3, rng=30)


def _bad_policy_sum():
    pi = uniform_policy(3, 2, 3)
    pi[1, 0, 0] += 0.01
    return pi


BAD_POLICIES = [
    (uniform_policy(3, 2, 4), "'policy'"),  # wrong |U|
    (uniform_policy(2, 2, 3), "'policy'"),  # wrong |S|
    (uniform_policy(3, 3, 3), "'policy'"),  # wrong n
    (np.full((3, 2), 1 / 3), "'policy'"),  # wrong ndim
    (_bad_policy_sum(), "'policy'"),
    (-uniform_policy(3, 2, 3), "'policy'"),
]


@pytest.mark.parametrize(("policy", "match"), BAD_POLICIES)
@pytest.mark.parametrize("func", ["evaluate", "operator", "iteration"])
def test_bad_policy_raises(model_and_policy, policy, match, func):
    m, _ = model_and_policy
    calls = {
        "evaluate": lambda: evaluate_policy(m, policy),
        "operator": lambda: bellman_operator(m, m.rewards, policy),
        "iteration": lambda: bellman_iteration(m, policy, 2, n_iter=2),
    }
    with pytest.raises(ValueError, match=match):
        calls[func]()


@pytest.mark.parametrize("gamma", [1.0, 1.5, -0.1, math.nan, math.inf])
def test_bad_gamma_raises(model_and_policy, gamma):
    m, pi = model_and_policy
    for call in (
        lambda: bellman_iteration(m, pi, 2, gamma=gamma),
        lambda: evaluate_policy(m, pi, gamma=gamma),
        lambda: bellman_operator(m, m.rewards, pi, gamma=gamma),
        lambda: policy_iteration(m, gamma=gamma),
    ):
        with pytest.raises(ValueError, match="'gamma'"):
            call()


@pytest.mark.parametrize(
    ("rank", "error"), [(0, ValueError), (-2, ValueError), (1.5, TypeError), ("2", TypeError)]
)
def test_bad_rank_raises(model_and_policy, rank, error):
    m, pi = model_and_policy
    with pytest.raises(error, match="'rank'"):
        bellman_iteration(m, pi, rank)
    with pytest.raises(error, match="'rank'"):
        project_rank(m.reward(0), rank)


def test_bad_q_raises(model_and_policy):
    m, pi = model_and_policy
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="'q'"):
        bellman_operator(m, m.rewards[:2], pi)  # one state short
    with pytest.raises(ValueError, match="'q'"):
        bellman_operator(m, m.reward(0), pi)  # a single CP tensor, not one per state
    wrong = [random_cp((3, 4), 2, rng=rng) for _ in range(3)]
    with pytest.raises(ValueError, match=r"q\[0\]"):
        bellman_operator(m, wrong, pi)
    with pytest.raises(ValueError, match="'q0'"):
        bellman_iteration(m, pi, 2, q0=m.rewards[:1])
    with pytest.raises(ValueError, match=r"q0\[0\]"):
        bellman_iteration(m, pi, 2, q0=wrong)
    with pytest.raises(TypeError, match="'q'"):
        bellman_operator(m, [1.0, 2.0, 3.0], pi)


def test_bad_model_and_other_parameters(model_and_policy):
    m, pi = model_and_policy
    with pytest.raises(TypeError, match="'model'"):
        evaluate_policy(object(), pi)
    with pytest.raises(ValueError, match="'n_iter'"):
        bellman_iteration(m, pi, 2, n_iter=0)
    with pytest.raises(ValueError, match="'tol'"):
        bellman_iteration(m, pi, 2, tol=-1.0)
    with pytest.raises(ValueError, match="'state_weights'"):
        bellman_iteration(m, pi, 2, state_weights=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="'state_weights'"):
        bellman_iteration(m, pi, 2, state_weights=[1.0, 1.0])
    with pytest.raises(ValueError, match="'max_iter'"):
        policy_iteration(m, max_iter=0)
    with pytest.raises(ValueError, match="'exact_max_entries'"):
        greedy_actions(m.rewards, exact_max_entries=0)
    with pytest.raises(ValueError, match="'n_restarts'"):
        greedy_actions(m.rewards, n_restarts=0)
    with pytest.raises(ValueError, match="'n_restarts'"):
        project_rank(m.reward(0), 1, n_restarts=0)
    with pytest.raises(ValueError, match="'tol'"):
        project_rank(m.reward(0), 1, tol=0.0)
    with pytest.raises(TypeError, match="'rng'"):
        bellman_iteration(m, pi, 2, rng="seed")


@pytest.mark.parametrize("n_agents", [2, 4])
def test_state_values_rejects_policy_of_other_agent_count(n_agents):
    rng = np.random.default_rng(0)
    q = [random_cp((3, 3, 3), 2, rng=rng) for _ in range(2)]
    with pytest.raises(ValueError, match="'policy'"):
        state_values(q, uniform_policy(2, n_agents, 3))


# ---------------------------------------------------------------------- 9. never densify
def test_planning_never_densifies_at_scale(monkeypatch):
    """n = 10 agents, |U| = 10 (10^10 joint actions), |S| = 3, with densification forbidden."""
    m = generate_mmdp(10, 10, 3, reward_rank=2, transition_rank=2, gamma=0.8, rng=40)
    pi = random_policy(3, 10, 10, rng=40)
    forbid_dense(monkeypatch)
    ev = evaluate_policy(m, pi)
    assert ev.v.shape == (3,)
    assert np.all(np.isfinite(ev.v))
    # V^pi(s) = R^pi(s) + gamma P^pi V^pi: a dense-free consistency check.
    np.testing.assert_allclose(ev.v, ev.r_pi + 0.8 * ev.p_pi @ ev.v, rtol=0, atol=1e-12)
    res = bellman_iteration(m, pi, 2, n_iter=3, rng=40)
    assert res.n_iter == 3
    assert np.all(res.projection_errors > 0), "rank 2 < k1 + k2: Pi_k must have projected"
    assert all(cp_rank(x) == 2 for x in res.q)
    pol = policy_iteration(m, n_restarts=4, rng=40)
    assert pol.converged
    vals = np.array(pol.values)
    assert np.all(np.diff(vals, axis=0) >= -1e-12), "V decreased along policy iteration"


# ---------------------------------------------------------------------- 10. determinism
def _same_cp(a: CPTensor, b: CPTensor) -> bool:
    return np.array_equal(a.weights, b.weights) and all(
        np.array_equal(fa, fb) for fa, fb in zip(a.factors, b.factors, strict=True)
    )


def test_seed_determinism():
    rng = np.random.default_rng(50)
    t = random_cp((5, 5, 5), 5, rng=rng)
    a = project_rank(t, 2, n_restarts=4, rng=7)
    b = project_rank(t, 2, n_restarts=4, rng=7)
    c = project_rank(t, 2, n_restarts=4, rng=np.random.default_rng(7))
    assert _same_cp(a.cp, b.cp)
    assert _same_cp(a.cp, c.cp), "an int seed and default_rng(seed) must agree"
    assert a.error == b.error

    m = small_mmdp(3, 3, 3, seed=51)
    pi = random_policy(3, 3, 3, rng=51)
    r1 = bellman_iteration(m, pi, 1, n_iter=8, rng=9)
    r2 = bellman_iteration(m, pi, 1, n_iter=8, rng=9)
    np.testing.assert_array_equal(r1.errors, r2.errors)
    np.testing.assert_array_equal(r1.changes, r2.changes)
    assert all(_same_cp(x, y) for x, y in zip(r1.q, r2.q, strict=True))

    q = [random_cp((6, 6, 6, 6), 3, rng=rng) for _ in range(3)]
    g1 = greedy_actions(q, exact_max_entries=1, n_restarts=5, rng=11)
    g2 = greedy_actions(q, exact_max_entries=1, n_restarts=5, rng=11)
    np.testing.assert_array_equal(g1[0], g2[0])
    np.testing.assert_array_equal(g1[1], g2[1])


@pytest.mark.parametrize("structure", ["mixture", "independent"])
@pytest.mark.parametrize("seed", range(3))
def test_iteration_contracts_in_the_sup_norm(structure, seed):
    """T^pi is a gamma-contraction in max_{s,u} |.|: C = 1 there, for any policy."""
    m = generate_mmdp(2, 3, 3, gamma=0.8, structure=structure, rng=seed)
    pi = random_policy(3, 2, 3, delta=0.05, rng=seed)
    ev = evaluate_policy(m, pi)
    rank = max(int(x.weights.shape[0]) for x in ev.q)
    q_pi = np.stack([cp_mod.to_dense(x) for x in ev.q])
    q = [np.zeros_like(q_pi)]
    q_cp = None
    for _ in range(15):
        it = bellman_iteration(m, pi, rank, n_iter=1, q0=q_cp, rng=seed)
        q_cp = it.q
        q.append(np.stack([cp_mod.to_dense(x) for x in q_cp]))
    sup = np.array([np.abs(x - q_pi).max() for x in q])
    floor = 1e-12 * np.abs(q_pi).max()
    assert np.all(sup[1:] <= 0.8 * sup[:-1] * (1 + 1e-9) + floor), sup


def test_improve_policy_builds_on_given_actions():
    rng = np.random.default_rng(3)
    q = [random_cp((4, 4, 4), 3, rng=rng, nonnegative=True) for _ in range(2)]
    acts = np.array([[0, 1, 2], [3, 3, 0]])
    soft = improve_policy(q, kind="softmax", temperature=1e-9, actions=acts)
    greedy = improve_policy(q, kind="greedy", actions=acts)
    np.testing.assert_array_equal(greedy.argmax(axis=2), acts)
    # Each agent's softmax is its best response with the others at the given actions.
    for s in range(2):
        dense = to_dense(q[s])
        for i in range(3):
            idx = list(acts[s])
            idx[i] = slice(None)
            assert soft[s, i].argmax() == int(np.argmax(dense[tuple(idx)]))
    with pytest.raises(ValueError, match="'actions'"):
        improve_policy(q, kind="softmax", actions=np.array([[0, 1, 9], [0, 0, 0]]))
    with pytest.raises(ValueError, match="'actions'"):
        improve_policy(q, actions=np.zeros((2, 2), dtype=int))


def test_state_values_rejects_q_of_mixed_shapes():
    rng = np.random.default_rng(0)
    q = [random_cp((3, 3), 2, rng=rng), random_cp((3, 3, 3), 2, rng=rng)]
    with pytest.raises(ValueError, match=r"q\[1\]"):
        state_values(q, uniform_policy(2, 2, 3))


def test_projection_error_is_measured_against_the_input():
    """Nearly parallel components are not merged away silently: the reported error is the
    distance to the input itself."""
    rng = np.random.default_rng(1)
    a = [rng.standard_normal(5) for _ in range(3)]
    a2 = [a[0] + 1e-5 * rng.standard_normal(5), a[1], a[2]]
    b = [rng.standard_normal(5) for _ in range(3)]
    c = [rng.standard_normal(5) for _ in range(3)]
    facs = [np.stack([a[i], a2[i], b[i], c[i]], axis=1) for i in range(3)]
    t = CPTensor((np.array([1.0, -1.0, 1.0, 1e-3]), facs))
    res = project_rank(t, 2, n_restarts=3, rng=0)
    true = float(np.linalg.norm(to_dense(res.cp) - to_dense(t)))
    assert res.error == pytest.approx(true, abs=1e-7)  # Gram-based distance: ~1e-8 x norm
    assert res.error > 0


def test_iteration_without_error_tracking():
    m = small_mmdp(2, 3, 2)
    pi = uniform_policy(2, 2, 3)
    it = bellman_iteration(m, pi, 2, n_iter=3, track_errors=False, rng=0)
    assert it.errors.shape == (0,)
    ref = bellman_iteration(m, pi, 2, n_iter=3, rng=0)
    for x, y in zip(it.q, ref.q, strict=True):
        np.testing.assert_array_equal(x.weights, y.weights)


# ---------------------------------------------------- CP weights matter (issue 15 item 6)
def _weighted_q(seed: int) -> CPTensor:
    """A rank-3 Q with signed, far-from-unit weights whose argmax moves if they are dropped."""
    rng = np.random.default_rng(seed)
    while True:
        factors = [rng.standard_normal((4, 3)) for _ in range(3)]
        q = CPTensor((np.array([0.2, -3.0, 1.7]), factors))
        dense = to_dense(q)
        unit = to_dense(CPTensor((np.ones(3), factors)))
        if np.argmax(dense) != np.argmax(unit):
            return q


@pytest.mark.parametrize("seed", range(3))
def test_best_responses_and_softmax_use_the_cp_weights(seed: int) -> None:
    q = _weighted_q(seed)
    dense = to_dense(q)
    # exact_max_entries=1 forces the per-agent best responses; 64 starts on 64 entries.
    acts, vals = greedy_actions([q], exact_max_entries=1, n_restarts=64, rng=seed)
    assert vals[0] == pytest.approx(dense.max(), abs=1e-12)
    assert dense[tuple(acts[0])] == pytest.approx(dense.max(), abs=1e-12)
    # Softmax improvement: agent i's probabilities follow exp(Q(a, u*_-i) / T), weights in.
    pol = improve_policy([q], kind="softmax", temperature=0.5, actions=acts)
    for i in range(3):
        index = list(acts[0])
        index[i] = slice(None)
        z = dense[tuple(index)] / 0.5
        want = np.exp(z - z.max())
        np.testing.assert_allclose(pol[0, i], want / want.sum(), atol=1e-12)


def test_policy_iteration_improves_every_block_of_a_reducible_mmdp() -> None:
    """Two closed blocks: A (state 0) already optimal under the start policy, B a chain of
    states 1..L where only 'right' (joint action (1, 1)) moves toward the rewarding end, so
    greedy steps fix one B state per iteration. A stopping rule that ends when ANY state
    (instead of every state) gains nothing stops while B is still wrong."""
    from tesseract_mb.mmdp import MMDP

    chain, gamma = 5, 0.9
    ns = 1 + chain
    r = np.zeros((ns, 2, 2))
    p = np.zeros((ns, 2, 2, ns))
    r[0, 0, 0] = 1.0  # block A: action (0, 0) pays, the state never changes
    p[0, :, :, 0] = 1.0
    for j in range(chain):
        s = 1 + j
        nxt = min(s + 1, ns - 1)
        p[s, :, :, s] = 1.0  # anything but 'right' stays
        p[s, 1, 1, s] = 0.0
        p[s, 1, 1, nxt] = 1.0
    r[ns - 1, 1, 1] = 1.0  # the chain's end pays for 'right'
    m = MMDP.from_dense(r, p, gamma)
    start = np.zeros((ns, 2, 2))
    start[:, :, 0] = 1.0  # everyone plays action 0: optimal in A, wrong all along B
    res = policy_iteration(m, gamma=gamma, policy=start)
    assert res.converged
    np.testing.assert_array_equal(res.actions[0], [0, 0])
    np.testing.assert_array_equal(res.actions[1:], np.ones((chain, 2)))
    assert res.n_iter >= 3, "the test needs several improvement steps in B"


def test_greedy_actions_refuses_an_empty_q() -> None:
    with pytest.raises(ValueError, match="'q' parameter of greedy_actions"):
        greedy_actions([])


def test_state_weights_that_are_all_zero_are_refused() -> None:
    m = generate_mmdp(2, 3, 2, rng=0)
    with pytest.raises(ValueError, match="'state_weights' parameter must be 2 non-negative"):
        bellman_iteration(m, uniform_policy(2, 2, 3), rank=2, state_weights=[0, 0])
