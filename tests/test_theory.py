"""Tests of ``tesseract_mb.theory``: the paper's Section 4 bounds and the measurements they bound.

Property tests (hypothesis) over random MMDPs: n in 1..4 agents, |U| in 2..3, |S| in 1..4
with |S| |U|^n |S| small, reward and transition ranks 1..3, both generator structures,
gamma in [0, 0.99), Dirichlet and deterministic policies:

1. Theorem 1: unfolding ranks of the dense Q^pi <= CP certificate components <= sharp bound
   k1 + rank(P(s)) <= k1 + k2 |S|, and the certificate equals an independent dense Q^pi.
2. Corollary 1.1: at rank k1 + k2 |S|, ||Q_t - Q^pi||_inf <= gamma^t ||Q_0 - Q^pi||_inf.
3. Lemma 1 and Theorem 3 on estimates of the real estimators (ALS, RTPM, tabular) from real
   samples, and 4. on synthetic perturbations whose rows do not sum to one (f != 1).
5. theorem3_bound is monotone in eps, gamma, |S| and |1 - f|.

Every instance is drawn from integers and floats that hypothesis controls (sizes, ranks,
gamma, one integer seed for every numpy Generator), so a failure shrinks to a small instance,
which the test prints with ``hypothesis.note``. Each property test runs
``max(200, profile's max_examples)`` examples; for a longer search use the "slow" profile
registered in ``tests/conftest.py`` (2000 examples)::

    OPENBLAS_NUM_THREADS=1 python -m pytest tests/test_theory.py --hypothesis-profile=slow

Reference tests check each bound against hand-computed values and each measurement against
an independent dense computation (einsum outer products and a flattened |S||U|^n linear
solve, not ``theory.dense_model``).

Tolerances, stated once:

- ``CERT_TOL = 1e-10`` (max abs): CP certificate and dense Q^pi; values are at most
  1 / (1 - 0.99) = 100 and both sides are exact to ~1e-13.
- ``REL, ABS = 1e-9, 1e-12``: slack of every "measured <= bound" check (round-off only; a
  bound that is wrong by a term is off by far more).
- ``gram_tol(m) = 1e-7 sqrt(|U|^n)`` (abs): ``model_eps`` measures Frobenius distances through
  Gram matrices, sqrt(|A|^2 + |B|^2 - 2 <A, B>), whose absolute accuracy is about
  sqrt(machine eps) max(|A|, |B|) ~ 1.5e-8 max(|A|, |B|) when A ~ B (1.7e-7 measured for an
  exact estimate with |A| = 9), and every R(s), P(s, s') has |A| <= sqrt(|U|^n). Checks of
  the package's bounds, which are computed from that eps, allow for eps being off by
  gram_tol (the bound evaluated at eps + gram_tol); the same inequalities are also checked
  with the dense eps and round-off slack only.
- ``MIN_ROW_SUM = 1e-6``: rows of P-hat summing to less are treated as non-positive (below).

Theorem 3 needs P-hat >= 0. Its proof treats P' = f P-hat as a distribution; for a signed
estimate it can fail by any factor, see :func:`test_theorem3_fails_for_a_signed_estimate`.
Both CP estimators return signed estimates on scarce data (RTPM's slices are unconstrained;
ALS fibres sum to one but are not kept nonnegative): about 7-15 % of the examples here. The
property tests check Theorem 3 whenever P-hat >= 0 and, for signed estimates, a bound that
holds for any P' whose rows sum to one (:func:`signed_evaluation_bound`). Lemma 1 holds for
signed estimates too and is checked on every example with positive row sums.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import event, given, note, settings
from hypothesis import strategies as st

from tesseract_mb import (
    MMDP,
    CPModel,
    TabularModel,
    deterministic_policy,
    estimate_model,
    fit_tabular,
    generate_mmdp,
    random_policy,
    sample_transitions,
    state_transition_matrix,
    stationary_distribution,
    uniform_policy,
)
from tesseract_mb.cp import CPTensor, random_cp, to_dense
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.model import InsufficientDataWarning
from tesseract_mb.mmdp import STRUCTURES
from tesseract_mb.planning import PlanningModel, bellman_iteration
from tesseract_mb.theory import (
    NonPositiveRowSumError,
    coherence,
    corollary1_bound,
    dense_model,
    dense_q_values,
    evaluation_error,
    lemma1_bound,
    lemma1_f_interval,
    mixing_time,
    model_eps,
    rank_certificate,
    sharp_rank_bound,
    theorem1_bound,
    theorem2_policy_floor,
    theorem2_terms,
    theorem3_bound,
    transition_tv,
    unfolding_ranks,
)

CERT_TOL = 1e-10
REL = 1e-9
ABS = 1e-12
GRAM_REL = 1e-7
#: Largest |S| |U|^n |S| of the property tests (n = 4, |U| = 3 leaves |S| <= 2).
MAX_ENTRIES = 324
#: The estimator tests sample and fit (ALS takes ~0.1 s a model), so they stay smaller:
#: n = 4 leaves |S| <= 3 with |U| = 2 and |S| = 1 with |U| = 3.
MAX_ENTRIES_ESTIMATION = 144
#: Row sums of P-hat below this are treated as non-positive: f = 1 / sum is then dominated
#: by rounding (the package and the dense reference sum in different orders), and Lemma 1 is
#: vacuous there (the sum is below 1 - eps |S|, so eps |S| > 1 - MIN_ROW_SUM).
MIN_ROW_SUM = 1e-6


def gram_tol(m: MMDP) -> float:
    """Absolute accuracy of a Gram-matrix Frobenius distance between R(s) or P(s, s') tensors."""
    return GRAM_REL * math.sqrt(m.n_joint_actions)


# CI runs a fixed set of examples (derandomized, so a green run stays green); the "slow"
# profile searches at random with ten times as many.
_SEARCH = settings().max_examples > 200
PROPERTY = settings(
    max_examples=max(200, settings().max_examples), deadline=None, derandomize=not _SEARCH
)


# ====================================================================== dense references
def dense_cp(weights: np.ndarray, factors: list[np.ndarray]) -> np.ndarray:
    """sum_r w_r (x)_i factors[i][:, r] by one einsum (independent of tensorly and cp.py)."""
    letters = "abcdefghij"[: len(factors)]
    spec = ",".join(f"{c}z" for c in letters)
    return np.einsum(f"z,{spec}->{letters}", np.asarray(weights), *factors)


def dense_truth(m: MMDP) -> tuple[np.ndarray, np.ndarray]:
    """R (|S|, *U) and P (|S|, *U, |S|) straight from the MMDP's stacked factor arrays."""
    r = np.stack(
        [dense_cp(m.reward_weights[s], [f[s] for f in m.reward_factors]) for s in range(m.n_states)]
    )
    p = np.stack(
        [
            dense_cp(
                m.transition_weights[s],
                [*(f[s] for f in m.transition_factors), m.next_state_factors[s]],
            )
            for s in range(m.n_states)
        ]
    )
    return r, p


def dense_sparse(t: Any) -> np.ndarray:
    """A SparseTensor by hand: the fill everywhere, then the stored values at the coords.

    ``values`` is (nnz, d) and ``fill`` (d,), with d = 1 without a trailing mode.
    """
    out = np.broadcast_to(t.fill, (*t.shape, t.fill.shape[0])).copy()
    if t.coords.shape[0]:
        out[tuple(t.coords.T)] = t.values
    return out if t.trailing else out[..., 0]


def dense_estimate(est: Any) -> tuple[np.ndarray, np.ndarray]:
    """R-hat and P-hat of a CPModel, PlanningModel or TabularModel, densified by hand."""
    if isinstance(est, TabularModel):
        return (
            np.stack([dense_sparse(t) for t in est.reward_tables]),
            np.stack([dense_sparse(t) for t in est.transition_tables]),
        )
    return (
        np.stack([dense_cp(t.weights, list(t.factors)) for t in est.rewards]),
        np.stack([dense_cp(t.weights, list(t.factors)) for t in est.transitions]),
    )


def joint_policy(pi: np.ndarray) -> np.ndarray:
    """pi(u | s) for every joint action u in C order: (|S|, |U|^n), by explicit products."""
    ns, n, u = pi.shape
    out = np.ones((ns, u**n))
    for j, acts in enumerate(itertools.product(range(u), repeat=n)):
        for i, a in enumerate(acts):
            out[:, j] *= pi[:, i, a]
    return out


def flat_q(r: np.ndarray, p: np.ndarray, pi: np.ndarray, gamma: float) -> np.ndarray:
    """Q^pi from the |S||U|^n system Q = R + gamma P Pi Q, reshaped to (|S|, *U).

    P is (|S| |U|^n) x |S|; Pi maps Q to V: Pi[s', (s', u')] = pi(u' | s').
    """
    ns = r.shape[0]
    joint = joint_policy(pi)
    nj = joint.shape[1]
    p_flat = p.reshape(ns * nj, ns)
    big_pi = np.zeros((ns, ns * nj))
    for s in range(ns):
        big_pi[s, s * nj : (s + 1) * nj] = joint[s]
    a = np.eye(ns * nj) - gamma * p_flat @ big_pi
    return np.linalg.solve(a, r.reshape(-1)).reshape(r.shape)


def dense_eps(r: np.ndarray, p: np.ndarray, r_hat: np.ndarray, p_hat: np.ndarray) -> tuple:
    """(max_s ||R-hat(s) - R(s)||_F, max_{s,s'} ||P-hat(s, s') - P(s, s')||_F), densely."""
    ns = r.shape[0]
    eps_r = max(np.linalg.norm((r_hat[s] - r[s]).ravel()) for s in range(ns))
    eps_p = max(
        np.linalg.norm((p_hat[s][..., t] - p[s][..., t]).ravel())
        for s in range(ns)
        for t in range(ns)
    )
    return float(eps_r), float(eps_p)


def signed_evaluation_bound(
    r: np.ndarray, p: np.ndarray, r_hat: np.ndarray, p_norm: np.ndarray, pi: np.ndarray, gamma
) -> tuple[float, np.ndarray]:
    """sup |Q^pi_{P,R} - Q^pi_{P',R-hat}| <= (max|R-hat - R| + gamma TV_max span(V')) / (1-gamma).

    Holds for any P' whose rows sum to one, signed or not: Q - Q' solves
    (I - gamma P Pi)(Q - Q') = (R - R-hat) + gamma (P - P') V' with V' = Pi Q', the rows of
    P - P' sum to zero (so |(P - P') V'| <= TV span(V')), and ||(I - gamma P Pi)^-1||_inf =
    1 / (1 - gamma) because P is stochastic. Returns the bound and Q' (|S|, *U).
    """
    ns = r.shape[0]
    q_hat = flat_q(r_hat, p_norm, pi, gamma)
    v_hat = (joint_policy(pi) * q_hat.reshape(ns, -1)).sum(axis=1)
    tv_max = 0.5 * np.abs(p_norm - p).sum(axis=-1).max()
    span = float(v_hat.max() - v_hat.min())
    bound = (np.abs(r_hat - r).max() + gamma * tv_max * span) / (1.0 - gamma)
    return float(bound), q_hat


def assert_le(lhs: Any, rhs: Any, what: str, *, rel: float = REL, abs_tol: float = ABS) -> None:
    """Every lhs <= rhs (1 + rel) + abs_tol, naming the worst entry."""
    lhs, rhs = np.broadcast_arrays(np.asarray(lhs, dtype=float), np.asarray(rhs, dtype=float))
    excess = lhs - (rhs * (1.0 + rel) + abs_tol)
    if np.any(excess > 0):
        i = np.unravel_index(int(np.argmax(excess)), excess.shape) if excess.ndim else ()
        raise AssertionError(
            f"{what}: {lhs[i]:.12g} > {rhs[i]:.12g} at {tuple(int(x) for x in i)} "
            f"(slack rel {rel:g}, abs {abs_tol:g})"
        )


# ====================================================================== strategies
@dataclass(frozen=True)
class Instance:
    """One random MMDP and target policy, built from hypothesis-drawn integers and floats."""

    n: int
    u: int
    ns: int
    k1: int
    k2: int
    structure: str
    gamma: float
    policy_kind: str
    concentration: float
    seed: int

    def mmdp(self) -> MMDP:
        return generate_mmdp(
            self.n,
            self.u,
            self.ns,
            reward_rank=self.k1,
            transition_rank=self.k2,
            gamma=self.gamma,
            structure=self.structure,
            rng=self.seed,
        )

    def rng(self, stream: int) -> np.random.Generator:
        """An independent Generator per use, all from the one drawn seed."""
        return np.random.default_rng([self.seed, stream])

    def policy(self) -> np.ndarray:
        rng = self.rng(1)
        if self.policy_kind == "deterministic":
            return deterministic_policy(rng.integers(0, self.u, size=(self.ns, self.n)), self.u)
        return random_policy(self.ns, self.n, self.u, concentration=self.concentration, rng=rng)


@st.composite
def instances(draw: Any, max_entries: int = MAX_ENTRIES) -> Instance:
    n = draw(st.integers(1, 4))
    u = draw(st.integers(2, 3))
    ns_max = min(4, math.isqrt(max_entries // u**n))
    inst = Instance(
        n=n,
        u=u,
        ns=draw(st.integers(1, ns_max)),
        k1=draw(st.integers(1, 3)),
        k2=draw(st.integers(1, 3)),
        structure=draw(st.sampled_from(STRUCTURES)),
        gamma=draw(st.floats(0.0, 0.99, exclude_max=True)),
        policy_kind=draw(st.sampled_from(["dirichlet", "deterministic"])),
        concentration=draw(st.sampled_from([0.3, 1.0, 5.0])),
        seed=draw(st.integers(0, 2**32 - 1)),
    )
    note(f"instance: {inst}")
    return inst


def quiet(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Call an estimator with the warnings that scarce data is expected to raise silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        return fn(*args, **kwargs)


# ====================================================================== 1. Theorem 1
@PROPERTY
@given(inst=instances())
def test_theorem1_rank_certificate_and_lower_bounds(inst: Instance) -> None:
    m, pi = inst.mmdp(), inst.policy()
    cert = rank_certificate(m, pi)
    bound = theorem1_bound(m.reward_rank, m.transition_rank, m.n_states)
    sharp = sharp_rank_bound(m)
    assert cert.bound == bound
    np.testing.assert_array_equal(cert.sharp, sharp)
    # The sharp bound from the model's own CP form, counted here: R(s) and P(s) components
    # whose weight times factor norms is non-zero.
    for s in range(m.n_states):
        want = sum(
            int(
                np.count_nonzero(
                    t.weights * np.prod([np.linalg.norm(f, axis=0) for f in t.factors], axis=0)
                )
            )
            for t in (m.reward(s), m.transition(s))
        )
        assert sharp[s] == want, f"sharp bound of state {s}: {sharp[s]} != {want}"

    r, p = dense_truth(m)
    q_ref = flat_q(r, p, pi, m.gamma)
    q_cert = np.stack([to_dense(q) for q in cert.q])
    err = float(np.abs(q_cert - q_ref).max())
    assert err <= CERT_TOL, f"certificate off the independent dense Q^pi by {err:.3g}"
    assert cert.certificate_error <= CERT_TOL, f"certificate_error {cert.certificate_error:.3g}"

    np.testing.assert_array_less(cert.square_ranks - 1, cert.lower_bounds)  # square <= max
    for name, lhs, rhs in [
        ("unfolding rank <= certificate components", cert.lower_bounds, cert.components),
        ("certificate components <= sharp bound", cert.components, sharp),
        ("sharp bound <= k1 + k2 |S|", sharp, np.full_like(sharp, bound)),
    ]:
        assert np.all(lhs <= rhs), f"{name}: {lhs.tolist()} vs {rhs.tolist()}"
    # The square unfolding of the independent dense Q^pi, ranked by numpy.
    if m.n_agents >= 2:
        half = m.n_actions ** (m.n_agents // 2)
        for s in range(m.n_states):
            mat = q_ref[s].reshape(half, -1)
            sv = np.linalg.svd(mat, compute_uv=False)
            rank = int(np.count_nonzero(sv > 1e-9 * sv[0])) if sv[0] > 0 else 0
            assert rank <= cert.components[s] <= bound, (
                f"state {s}: square-unfolding rank {rank}, components {cert.components[s]}, "
                f"bound {bound}"
            )
    event(f"tightness lower/bound = {int(cert.lower_bounds.max())}/{bound}")


# ====================================================================== 2. Corollary 1.1
@PROPERTY
@given(
    inst=instances(),
    q_rank=st.integers(1, 3),
    scale=st.floats(0.1, 10.0),
    n_steps=st.integers(1, 8),
)
def test_corollary1_geometric_convergence_at_theorem1_rank(
    inst: Instance, q_rank: int, scale: float, n_steps: int
) -> None:
    m, pi = inst.mmdp(), inst.policy()
    rank = theorem1_bound(m.reward_rank, m.transition_rank, m.n_states)
    q_pi = dense_q_values(m, pi)
    rng = inst.rng(2)
    q = [
        CPTensor((scale * w, f))
        for w, f in (random_cp(m.action_shape, q_rank, rng=rng) for _ in range(m.n_states))
    ]
    e0 = float(np.abs(np.stack([to_dense(x) for x in q]) - q_pi).max())
    for t in range(1, n_steps + 1):
        res = bellman_iteration(m, pi, rank, n_iter=1, q0=q, track_errors=False, rng=inst.rng(3))
        q = list(res.q)
        err = float(np.abs(np.stack([to_dense(x) for x in q]) - q_pi).max())
        limit = m.gamma**t * e0
        assert err <= limit * (1 + 1e-9) + 1e-12, (
            f"t={t}: ||Q_t - Q^pi||_inf = {err:.6g} > gamma^t e0 = {limit:.6g} "
            f"(gamma={m.gamma}, e0={e0:.6g}, rank={rank})"
        )
        assert math.isclose(float(corollary1_bound(e0, m.gamma, t)), limit, rel_tol=1e-12)


# ====================================================================== 3. estimators
ESTIMATORS = ("als", "rtpm", "tabular")


@dataclass(frozen=True)
class Estimated:
    truth: MMDP
    estimate: Any
    policy: np.ndarray


def _estimate(inst: Instance, estimator: str, n_samples: int) -> Estimated:
    m = inst.mmdp()
    behaviour = random_policy(m.n_states, m.n_agents, m.n_actions, delta=0.1, rng=inst.rng(4))
    data = sample_transitions(m, behaviour, n_samples, burn_in=20, rng=inst.rng(5))
    if estimator == "tabular":
        est = fit_tabular(data, reward_fill="mean", transition_fill="marginal")
    else:
        est = quiet(
            estimate_model,
            data,
            reward_rank=inst.k1,
            transition_rank=inst.k2,
            method=estimator,
            rng=inst.rng(6),
        )
    return Estimated(m, est, inst.policy())


def check_lemma1(m: MMDP, est: Any, pi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Lemma 1 against transition_tv and against dense references; None if f is undefined.

    Returns the dense f (|S|, *U) and (eps_R, eps_P) on success.
    """
    r, p = dense_truth(m)
    r_hat, p_hat = dense_estimate(est)
    eps_r, eps_p = dense_eps(r, p, r_hat, p_hat)
    got_r, got_p = model_eps(m, est)
    # Gram-matrix distances lose absolute accuracy in proportion to the squared norms, and
    # RTPM estimates can have entries far above one.
    scale = max(1.0, float(np.abs(p_hat).max()), float(np.abs(r_hat).max()))
    tol = gram_tol(m) * scale**2
    assert abs(got_r - eps_r) <= tol, f"model_eps: eps_R {got_r!r} != dense {eps_r!r}"
    assert abs(got_p - eps_p) <= tol, f"model_eps: eps_P {got_p!r} != dense {eps_p!r}"
    ns = m.n_states
    sums = p_hat.sum(axis=-1)
    if np.any(sums <= MIN_ROW_SUM):
        # Every entry of P-hat is within eps of the truth, so a row sum <= s0 needs
        # eps |S| >= 1 - s0: Lemma 1's f interval has (almost) no upper end.
        event("P-hat has a row sum <= MIN_ROW_SUM: f undefined or dominated by rounding")
        assert eps_p * ns >= 1 - MIN_ROW_SUM - REL, (
            f"row sum {sums.min():.3g} with eps |S| = {eps_p * ns}"
        )
        if np.any(sums <= 0):
            assert lemma1_f_interval(got_p + tol, ns)[1] == math.inf
            if np.all((sums > 1e-12) | (sums < -1e-12)):  # the sign is not a rounding error
                with pytest.raises(NonPositiveRowSumError, match="positive row sum"):
                    transition_tv(m, est, policy=pi)
        return None
    f = 1.0 / sums
    tv_ref = 0.5 * np.abs(f[..., None] * p_hat - p).sum(axis=-1)
    tv = transition_tv(m, est, policy=pi)
    np.testing.assert_allclose(tv.f, f, rtol=1e-9, err_msg="transition_tv.f")
    np.testing.assert_allclose(tv.tv, tv_ref, rtol=1e-9, atol=1e-12, err_msg="transition_tv.tv")
    # transition_tv takes eps from the dense arrays (exact), not from model_eps's Gram matrices.
    assert math.isclose(tv.eps, eps_p, rel_tol=1e-12, abs_tol=1e-15)
    assert tv.f_interval == lemma1_f_interval(tv.eps, ns)
    np.testing.assert_array_equal(tv.bound, lemma1_bound(tv.f, tv.eps, ns))
    # Lemma 1 with the dense eps: only round-off slack.
    assert_le(tv_ref, lemma1_bound(f, eps_p, ns), "Lemma 1: TV <= (|1 - f| + f |S| eps) / 2")
    lo, hi = lemma1_f_interval(eps_p, ns)
    assert_le(lo, f, "Lemma 1: f >= 1 / (1 + eps |S|)")
    assert_le(f, hi, "Lemma 1: f <= 1 / (1 - eps |S|)")
    # The package's own bound and interval, whose eps is accurate to gram_tol.
    assert_le(tv.tv, tv.bound, "transition_tv: tv <= bound", abs_tol=f.max() * ns * tol)
    lo, hi = lemma1_f_interval(got_p + tol, ns)
    assert_le(lo, tv.f, "transition_tv: f above its interval's lower end")
    assert_le(tv.f, hi, "transition_tv: f below its interval's upper end")
    assert tv.policy_tv is not None
    assert tv.policy_bound is not None
    np.testing.assert_array_equal(tv.policy_bound, tv.bound.reshape(ns, -1).max(axis=1))
    assert_le(tv.policy_tv, tv.policy_bound, "Lemma 1 for P^pi(. | s)", abs_tol=f.max() * ns * tol)
    event("f != 1" if np.abs(f - 1).max() > 1e-12 else "f == 1")
    return f, np.array([eps_r, eps_p])


def check_theorem3(m: MMDP, est: Any, pi: np.ndarray, f: np.ndarray, eps: np.ndarray) -> None:
    """Theorem 3 when P-hat >= 0; otherwise the bound that holds for signed P'."""
    r, p = dense_truth(m)
    r_hat, p_hat = dense_estimate(est)
    gamma, ns = m.gamma, m.n_states
    ev = evaluation_error(m, est, pi)
    p_norm = p_hat * f[..., None]
    q_true = flat_q(r, p, pi, gamma)
    signed_bound, q_hat = signed_evaluation_bound(r, p, r_hat, p_norm, pi, gamma)
    scale = max(1.0, float(np.abs(q_hat).max()))
    sup = float(np.abs(q_true - q_hat).max())
    assert abs(ev.sup_error - sup) <= 1e-9 * scale, (
        f"evaluation_error.sup_error {ev.sup_error!r} != dense {sup!r}"
    )
    assert math.isclose(ev.f_min, f.min(), rel_tol=1e-9)
    assert math.isclose(ev.f_max, f.max(), rel_tol=1e-9)
    assert ev.eps == max(ev.eps_reward, ev.eps_transition)
    assert math.isclose(ev.second_term, ev.eps / (1 - gamma), rel_tol=1e-12)
    assert math.isclose(ev.first_term + ev.second_term, ev.bound, rel_tol=1e-12)
    worst = [float(f.min()), float(f.max())]
    # The bound at the worst f (it is convex in f, so an end of the range) and the package's eps.
    want = max(float(theorem3_bound(x, ev.eps, ns, gamma)) for x in (ev.f_min, ev.f_max))
    assert math.isclose(ev.bound, want, rel_tol=1e-12), f"bound {ev.bound!r} != {want!r}"
    if p_hat.min() >= 0:
        event("P-hat >= 0: Theorem 3 applies")
        dense_bound = max(float(theorem3_bound(x, float(eps.max()), ns, gamma)) for x in worst)
        assert_le(sup, dense_bound, "Theorem 3 (dense eps): sup |Q - Q-hat| <= bound")
        # The package's bound, its eps within gram_tol: evaluated at eps + gram_tol.
        loose = max(float(theorem3_bound(x, ev.eps + gram_tol(m), ns, gamma)) for x in worst)
        assert ev.bound <= loose
        assert_le(ev.sup_error, loose, "evaluation_error: sup_error <= bound (eps + gram_tol)")
        event(f"Theorem 3 tightness {min(int(10 * ev.tightness), 9) / 10:.1f}")
    else:
        event("P-hat signed: Theorem 3 does not apply")
        assert_le(sup, signed_bound, "signed-estimate evaluation bound", rel=1e-7)


@pytest.mark.parametrize("estimator", ESTIMATORS)
@PROPERTY
@given(
    inst=instances(max_entries=MAX_ENTRIES_ESTIMATION),
    n_samples=st.integers(200, 1500),
)
def test_lemma1_and_theorem3_on_sampled_estimates(
    estimator: str, inst: Instance, n_samples: int
) -> None:
    note(f"estimator={estimator}, n_samples={n_samples}")
    e = _estimate(inst, estimator, n_samples)
    res = check_lemma1(e.truth, e.estimate, e.policy)
    if res is not None:
        check_theorem3(e.truth, e.estimate, e.policy, *res)


# ====================================================================== 4. synthetic P-hat
@st.composite
def perturbed(draw: Any) -> tuple[MMDP, PlanningModel, np.ndarray, str]:
    """P-hat(s) = (1 + a_s) P(s) + E(s), R-hat(s) = R(s) + E_R(s): rows need not sum to one.

    ``nonneg`` noise keeps P-hat >= 0 (|a_s| <= 0.5, E >= 0), where Theorem 3 applies;
    ``signed`` noise can make entries, and even row sums, negative (Lemma 1 only).
    """
    inst = draw(instances())
    kind = draw(st.sampled_from(["nonneg", "signed"]))
    log_noise = draw(st.floats(-4.0, -0.3))
    log_reward_noise = draw(st.floats(-5.0, -0.5))
    spread = draw(st.floats(0.0, 0.5))
    noise_rank = draw(st.integers(1, 3))
    note(
        f"kind={kind}, noise=1e{log_noise:.3f}, reward noise=1e{log_reward_noise:.3f}, "
        f"row scale spread={spread}, noise rank={noise_rank}"
    )
    m = inst.mmdp()
    rng = inst.rng(7)
    shape = (*m.action_shape, m.n_states)
    rewards, transitions = [], []
    for s in range(m.n_states):
        e = random_cp(shape, noise_rank, rng=rng, nonnegative=kind == "nonneg")
        e = CPTensor((e.weights * 10.0**log_noise / noise_rank, e.factors))
        p = m.transition(s)
        a = 1.0 + spread * (2.0 * rng.random() - 1.0)
        transitions.append(
            CPTensor(
                (
                    np.concatenate([a * p.weights, e.weights]),
                    [np.hstack([x, y]) for x, y in zip(p.factors, e.factors, strict=True)],
                )
            )
        )
        er = random_cp(m.action_shape, noise_rank, rng=rng)
        r = m.reward(s)
        rewards.append(
            CPTensor(
                (
                    np.concatenate([r.weights, er.weights * 10.0**log_reward_noise]),
                    [np.hstack([x, y]) for x, y in zip(r.factors, er.factors, strict=True)],
                )
            )
        )
    est = PlanningModel(tuple(rewards), tuple(transitions), m.gamma)
    return m, est, inst.policy(), kind


@PROPERTY
@given(case=perturbed())
def test_lemma1_and_theorem3_on_perturbations_with_f_not_one(case: tuple) -> None:
    m, est, pi, kind = case
    res = check_lemma1(m, est, pi)
    if kind == "nonneg":
        assert res is not None, "a nonnegative perturbation has positive row sums"
    if res is not None:
        f, eps = res
        if kind == "nonneg":
            assert dense_estimate(est)[1].min() >= 0
        check_theorem3(m, est, pi, f, eps)


# ====================================================================== 5. monotonicity
@PROPERTY
@given(
    f=st.floats(0.05, 20.0),
    eps=st.tuples(st.floats(0.0, 2.0), st.floats(0.0, 2.0)).map(sorted),
    gamma=st.tuples(st.floats(0.0, 0.99), st.floats(0.0, 0.99)).map(sorted),
    ns=st.tuples(st.integers(1, 50), st.integers(1, 50)).map(sorted),
    df=st.floats(0.0, 5.0),
)
def test_theorem3_bound_is_monotone(f: float, eps: list, gamma: list, ns: list, df: float) -> None:
    lo = theorem3_bound(f, eps[0], ns[0], gamma[0])
    assert lo <= theorem3_bound(f, eps[1], ns[0], gamma[0]), "not monotone in eps"
    assert lo <= theorem3_bound(f, eps[0], ns[1], gamma[0]), "not monotone in |S|"
    assert lo <= theorem3_bound(f, eps[0], ns[0], gamma[1]), "not monotone in gamma"
    assert lo <= theorem3_bound(f, eps[1], ns[1], gamma[1]), "not monotone jointly"
    assert theorem3_bound(f, eps[0], ns[0], gamma[0], first_term=False) <= lo
    # In f: increasing above one; below one, |1 - f| + f |S| eps = 1 - f (1 - |S| eps) grows
    # as f falls when |S| eps <= 1.
    if f >= 1:
        assert lo <= theorem3_bound(f + df, eps[0], ns[0], gamma[0]), "not monotone in f >= 1"
    elif ns[0] * eps[0] <= 1:
        g = f * math.exp(-df)  # further below one
        assert lo <= theorem3_bound(g, eps[0], ns[0], gamma[0]) * (1 + 1e-12), (
            "not monotone in 1 - f"
        )
    # Theorem 3's first term is Lemma 1's bound times gamma / (1 - gamma)^2.
    want = lemma1_bound(f, eps[0], ns[0]) * gamma[0] / (1 - gamma[0]) ** 2 + eps[0] / (1 - gamma[0])
    assert math.isclose(lo, want, rel_tol=1e-12, abs_tol=1e-300)


# ====================================================================== reference: bounds
@pytest.mark.parametrize(
    ("k1", "k2", "ns", "want"), [(1, 1, 1, 2), (2, 3, 4, 14), (3, 1, 5, 8), (1, 3, 2, 7)]
)
def test_theorem1_bound_arithmetic(k1: int, k2: int, ns: int, want: int) -> None:
    assert theorem1_bound(k1, k2, ns) == want


def test_lemma1_f_interval_hand_values() -> None:
    lo, hi = lemma1_f_interval(0.1, 2)
    assert math.isclose(lo, 1 / 1.2)
    assert math.isclose(hi, 1 / 0.8)
    assert lemma1_f_interval(0.0, 3) == (1.0, 1.0)
    assert lemma1_f_interval(0.25, 4) == (0.5, math.inf)  # eps |S| = 1 exactly
    lo, hi = lemma1_f_interval(0.5, 3)  # eps |S| > 1
    assert math.isclose(lo, 1 / 2.5)
    assert hi == math.inf


def test_lemma1_bound_hand_values() -> None:
    # (|1 - f| + f |S| eps) / 2 with |S| = 2, eps = 0.1.
    assert math.isclose(lemma1_bound(1.25, 0.1, 2), (0.25 + 0.25) / 2)
    assert math.isclose(lemma1_bound(1.0, 0.1, 2), 0.1)
    assert lemma1_bound(1.0, 0.0, 7) == 0.0
    got = lemma1_bound([[0.8, 1.0], [1.25, 2.0]], 0.1, 2)
    assert isinstance(got, np.ndarray)
    assert got.shape == (2, 2)
    np.testing.assert_allclose(got, [[0.18, 0.1], [0.25, 0.7]], rtol=1e-12)
    assert isinstance(lemma1_bound(np.float64(1.0), 0.1, 2), float)


def test_theorem3_bound_hand_values() -> None:
    # f = 1.25, eps = 0.1, |S| = 2, gamma = 0.5: (0.25 + 0.25) 0.5 / (2 0.25) + 0.1 / 0.5.
    assert math.isclose(theorem3_bound(1.25, 0.1, 2, 0.5), 0.5 + 0.2)
    assert math.isclose(theorem3_bound(1.25, 0.1, 2, 0.5, first_term=False), 0.2)
    assert math.isclose(theorem3_bound(1.0, 0.1, 2, 0.0), 0.1)  # gamma = 0: reward term only
    # gamma = 0.9, f = 0.8, eps = 0.05, |S| = 3: (0.2 + 0.12) 0.9 / (2 0.01) + 0.5.
    assert math.isclose(theorem3_bound(0.8, 0.05, 3, 0.9), 0.32 * 45 + 0.5)
    got = theorem3_bound(np.array([1.0, 1.25]), 0.1, 2, 0.5)
    np.testing.assert_allclose(got, [0.2 + 0.2, 0.7], rtol=1e-12)
    np.testing.assert_allclose(
        theorem3_bound(np.array([1.0, 1.25]), 0.1, 2, 0.5, first_term=False), [0.2, 0.2]
    )


def test_corollary1_bound_values() -> None:
    np.testing.assert_allclose(corollary1_bound(2.0, 0.5, [0, 1, 3]), [2.0, 1.0, 0.25])
    assert corollary1_bound(3.0, 0.0, 0) == 3.0  # gamma^0 = 1 even for gamma = 0


# ====================================================================== reference: ranks
def test_unfolding_ranks_of_a_planted_rank_r_tensor() -> None:
    rng = np.random.default_rng(0)
    dims = (3, 4, 2, 5)
    for r in (1, 2, 3, 4):
        factors = [rng.standard_normal((d, r)) for d in dims]
        t = sum(
            np.einsum("a,b,c,d->abcd", *(f[:, j] for f in factors)) for j in range(r)
        )  # explicit outer products
        ranks = unfolding_ranks(t)
        # One key per bipartition, row modes containing mode 0: 2^(4-1) - 1 proper splits.
        assert len(ranks) == 7
        assert all(k[0] == 0 for k in ranks)
        assert ranks[(0, 1)] == min(r, 12, 10), f"square unfolding of a rank-{r} tensor"
        assert ranks[(0,)] == min(r, dims[0])
        for mode in (1, 2, 3):
            rows = tuple(i for i in range(4) if i != mode)
            assert ranks[rows] == min(r, dims[mode]), f"mode-{mode} unfolding, rank {r}"
    assert unfolding_ranks(np.zeros((2, 3))) == {(0,): 0}
    with pytest.raises(ValueError, match="order 2"):
        unfolding_ranks(np.ones(3))


def test_coherence_of_one_hot_and_constant_factors() -> None:
    u, k = 4, 3
    one_hot = CPTensor((np.array([2.0, 1.0, 0.5]), [np.eye(u)[:, :k] for _ in range(3)]))
    c = coherence(one_hot)
    assert math.isclose(c.mu, math.sqrt(u))
    assert c.rank == 3
    assert math.isclose(c.w_max, 2.0)
    assert math.isclose(c.w_min, 0.5)
    const = CPTensor((np.ones(2), [np.full((u, 2), 3.0) for _ in range(3)]))
    c = coherence(const)
    assert math.isclose(c.mu, 1.0)
    # Unit factors: each column has norm 3 sqrt(u) = 6, so the weights become 6^3.
    assert math.isclose(c.w_max, 216.0)
    assert math.isclose(c.w_min, 216.0)
    zero = CPTensor((np.zeros(2), [np.ones((u, 2))] * 2))
    assert coherence(zero).rank == 0


def test_sharp_bound_ignores_a_zero_component() -> None:
    """A P(s) component with a non-zero weight but a zero next-state column is the zero
    tensor: counting it made the sharp bound exceed k1 + k2 |S| (fixed in theory.py)."""
    one = np.ones((2, 1))
    rewards = [CPTensor((np.array([0.5]), [one, one]))]
    transitions = [
        CPTensor((np.array([1.0, 0.7]), [np.ones((2, 2)), np.ones((2, 2)), np.array([[1.0, 0.0]])]))
    ]
    m = MMDP.from_cp(rewards, transitions, 0.5)
    cert = rank_certificate(m, uniform_policy(1, 2, 2))
    assert cert.bound == 2
    assert cert.sharp.tolist() == [2]
    assert cert.components.tolist() == [2]
    assert cert.lower_bounds.tolist() == [1]


# ====================================================================== reference: Theorem 2
def test_mixing_time_of_a_two_state_chain() -> None:
    # P = [[1 - a, a], [b, 1 - b]]: rho = (b, a) / (a + b), and from state s the TV to rho
    # is |1 - a - b|^t max(a, b) / (a + b) at worst: 0.6^t 0.75 here.
    a, b = 0.3, 0.1
    p = np.array([[1 - a, a], [b, 1 - b]])
    assert mixing_time(p, 0.1) == 4  # 0.6^3 0.75 = 0.162 > 0.1 >= 0.6^4 0.75 = 0.0972
    assert mixing_time(p, 0.163) == 3
    assert mixing_time(p, 0.76) == 0  # t = 0: TV = max(a, b) / (a + b) = 0.75
    assert mixing_time(p, 1.0) == 0
    assert mixing_time(p, 0.7) == 1
    with pytest.raises(ValueError, match="did not mix"):
        mixing_time(np.array([[0.0, 1.0], [1.0, 0.0]]), 0.1, max_steps=50)


def test_theorem2_terms_against_the_formulas() -> None:
    m = generate_mmdp(2, 3, 2, reward_rank=2, transition_rank=2, rng=0)
    pi = uniform_policy(2, 2, 3)
    eps, delta = 0.01, 0.1
    t = theorem2_terms(m, pi, eps, delta)
    ns, n, u, k = 2, 2, 3, 2
    rho = stationary_distribution(state_transition_matrix(m, pi))
    np.testing.assert_allclose(t.rho, rho, rtol=1e-12)
    r, _ = dense_truth(m)
    norms = np.array([np.linalg.norm(r[s].ravel()) for s in range(ns)])
    assert isinstance(t.t_mix, int)
    assert t.t_mix >= 0
    assert t.t_mix == mixing_time(state_transition_matrix(m, pi), rho.min() / 4)
    n1 = max(math.log(12 * math.sqrt(k) * norms[s] / eps) / rho[s] for s in range(ns))
    assert math.isclose(t.n1, n1, rel_tol=1e-9)
    assert 0 < t.n1 < math.inf
    n3 = 8 * math.log(6 * ns / delta) / rho.min() ** 2
    assert math.isclose(t.n3, n3, rel_tol=1e-12)
    assert 0 < t.n3 < math.inf
    p_eps = 1 - u**-5 * math.log2(12 * math.sqrt(k) * np.prod(norms) / eps)
    assert math.isclose(t.p_eps, p_eps, rel_tol=1e-9)
    eta = (p_eps - 0.5) / 2
    assert math.isclose(t.m_folds, math.log(3 * ns / delta) / (2 * eta**2), rel_tol=1e-9)
    assert t.policy_floor == theorem2_policy_floor(m.rewards, eps, rank=k) > 0
    terms = (2 * t.m_folds * t.n1, 2 * t.n2 / t.policy_floor, t.n3)
    assert t.n0 == t.t_mix + max(terms)
    assert all(t.n0 >= t.t_mix + x for x in terms)
    assert t.n0 >= t.t_mix
    assert set(t.summary()) >= {"n0", "n1", "n2", "n3", "t_mix", "policy_floor"}

    # Scaling: n2 is linear in C2 and goes as eps^-2 (eps' is proportional to eps); Delta is
    # linear in C1; n3 doubles with ln(6 |S| / delta), i.e. at delta' = delta^2 / (6 |S|).
    assert math.isclose(theorem2_terms(m, pi, eps, delta, c2=3.0).n2, 3 * t.n2, rel_tol=1e-12)
    assert math.isclose(theorem2_terms(m, pi, eps / 2, delta).n2, 4 * t.n2, rel_tol=1e-12)
    t_c1 = theorem2_terms(m, pi, eps, delta, c1=2.0)
    assert math.isclose(t_c1.policy_floor, 2 * t.policy_floor, rel_tol=1e-12)
    assert math.isclose(t_c1.n2, t.n2, rel_tol=1e-12)
    t_d = theorem2_terms(m, pi, eps, delta**2 / (6 * ns))
    assert math.isclose(t_d.n3, 2 * t.n3, rel_tol=1e-12)
    # Delta of Eq. (4) at rank k: C1 mu^6 k^5 w_max^4 log|U|^4 log(3 k |R|_F / eps) /
    # (|U|^(n/2) w_min^4), maximised over the states.
    want = 0.0
    for s in range(ns):
        c = coherence(m.reward(s))
        want = max(
            want,
            c.mu**6
            * k**5
            * c.w_max**4
            * math.log(u) ** 4
            * math.log(3 * k * norms[s] / eps)
            / (u ** (n / 2) * c.w_min**4),
        )
    assert math.isclose(t.policy_floor, want, rel_tol=1e-9)


# ====================================================================== reference: measures
DENSE_CASES = [
    (1, 2, 1, "mixture", 0.0, 0),
    (2, 3, 3, "mixture", 0.9, 1),
    (3, 2, 4, "independent", 0.5, 2),
    (4, 2, 2, "independent", 0.98, 3),
    (2, 2, 4, "independent", 0.7, 4),
]


@pytest.mark.parametrize(("n", "u", "ns", "structure", "gamma", "seed"), DENSE_CASES)
def test_dense_q_values_matches_a_flattened_linear_solve(
    n: int, u: int, ns: int, structure: str, gamma: float, seed: int
) -> None:
    m = generate_mmdp(
        n, u, ns, reward_rank=2, transition_rank=3, gamma=gamma, structure=structure, rng=seed
    )
    rng = np.random.default_rng(seed)
    r, p = dense_truth(m)
    for pi in (
        random_policy(ns, n, u, rng=rng),
        deterministic_policy(rng.integers(0, u, size=(ns, n)), u),
    ):
        want = flat_q(r, p, pi, gamma)
        np.testing.assert_allclose(dense_q_values(m, pi), want, rtol=0, atol=1e-10)
        other = 0.3  # an explicit gamma wins over the model's
        np.testing.assert_allclose(
            dense_q_values(m, pi, gamma=other), flat_q(r, p, pi, other), rtol=0, atol=1e-10
        )
    got_r, got_p = dense_model(m)
    np.testing.assert_allclose(got_r, r, atol=1e-14)
    np.testing.assert_allclose(got_p, p, atol=1e-14)


def test_dense_q_values_normalise_divides_every_row_by_its_sum() -> None:
    m = generate_mmdp(2, 2, 3, rng=5)
    rng = np.random.default_rng(5)
    scaled = [
        CPTensor((p.weights * rng.uniform(0.5, 1.5), p.factors))
        for p in (m.transition(s) for s in range(3))
    ]
    est = PlanningModel(tuple(m.rewards), tuple(scaled), 0.8)
    pi = random_policy(3, 2, 2, rng=rng)
    r, p_hat = dense_estimate(est)
    p_norm = p_hat / p_hat.sum(axis=-1, keepdims=True)
    np.testing.assert_allclose(
        dense_q_values(est, pi, normalise=True), flat_q(r, p_norm, pi, 0.8), atol=1e-10
    )
    np.testing.assert_allclose(dense_q_values(est, pi), flat_q(r, p_hat, pi, 0.8), atol=1e-10)
    # With rows renormalised, the estimate is the truth with another discount.
    np.testing.assert_allclose(
        dense_q_values(est, pi, normalise=True), dense_q_values(m, pi, gamma=0.8), atol=1e-10
    )


@pytest.fixture(scope="module")
def sampled() -> dict[str, Any]:
    m = generate_mmdp(2, 3, 3, reward_rank=2, transition_rank=2, structure="independent", rng=11)
    data = sample_transitions(m, random_policy(3, 2, 3, delta=0.1, rng=12), 600, rng=13)
    return {
        "truth": m,
        "als": quiet(estimate_model, data, reward_rank=2, transition_rank=2, rng=14),
        "rtpm": quiet(
            estimate_model, data, reward_rank=2, transition_rank=2, method="rtpm", rng=14
        ),
        "tabular": fit_tabular(data, reward_fill="mean", transition_fill="marginal"),
    }


@pytest.mark.parametrize("name", ESTIMATORS)
def test_model_eps_equals_dense_frobenius_errors(sampled: dict[str, Any], name: str) -> None:
    m, est = sampled["truth"], sampled[name]
    assert isinstance(est, TabularModel if name == "tabular" else CPModel)
    r, p = dense_truth(m)
    r_hat, p_hat = dense_estimate(est)
    want_r = max(np.sqrt(((r_hat[s] - r[s]) ** 2).sum()) for s in range(3))
    want_p = max(
        np.sqrt(((p_hat[s, ..., t] - p[s, ..., t]) ** 2).sum()) for s in range(3) for t in range(3)
    )
    got_r, got_p = model_eps(m, est)
    assert abs(got_r - want_r) <= gram_tol(m), f"{name}: eps_R {got_r} != {want_r}"
    assert abs(got_p - want_p) <= gram_tol(m), f"{name}: eps_P {got_p} != {want_p}"
    assert model_eps(m, m) == pytest.approx((0.0, 0.0), abs=gram_tol(m))


def test_transition_tv_on_a_hand_model() -> None:
    """1 agent, 2 actions, 2 states, true rows (0.5, 0.5); P-hat adds 0.1 to P(s)(u=0, s'=0).

    Then f(0, u=0) = 1 / 1.1, P' = (0.6, 0.5) / 1.1, TV = |0.6 / 1.1 - 0.5| = 0.05 / 1.1,
    eps = 0.1 (slice (0, 0) is off by 0.1 at u = 0 only) and the bound is
    (|1 - f| + 2 f eps) / 2; every other row is exact, with bound |S| eps / 2 = 0.1.
    """
    half = np.full((2, 1), 1.0)
    truth = MMDP.from_cp(
        [CPTensor((np.array([0.5]), [half]))] * 2,
        [CPTensor((np.ones(1), [half, np.full((2, 1), 0.5)]))] * 2,
        0.5,
    )
    bump = CPTensor((np.array([0.1]), [np.array([[1.0], [0.0]]), np.array([[1.0], [0.0]])]))
    p_hat = CPTensor(
        (
            np.array([1.0, 0.1]),
            [np.hstack([half, bump.factors[0]]), np.array([[0.5, 1.0], [0.5, 0.0]])],
        )
    )
    est = PlanningModel(tuple(truth.rewards), (p_hat, truth.transition(1)), 0.5)
    tv = transition_tv(truth, est, policy=uniform_policy(2, 1, 2))
    f = 1 / 1.1
    np.testing.assert_allclose(tv.f, [[f, 1.0], [1.0, 1.0]], rtol=1e-12)
    np.testing.assert_allclose(tv.tv, [[0.05 / 1.1, 0.0], [0.0, 0.0]], atol=1e-15)
    assert math.isclose(tv.eps, 0.1, rel_tol=1e-7)
    assert math.isclose(tv.bound[0, 0], ((1 - f) + 2 * f * 0.1) / 2, rel_tol=1e-7)
    assert math.isclose(tv.bound[1, 1], 0.1, rel_tol=1e-7)
    # Under the uniform policy state 0 mixes a perturbed and an exact row: TV halves.
    np.testing.assert_allclose(tv.policy_tv, [0.025 / 1.1, 0.0], atol=1e-15)
    assert math.isclose(tv.policy_bound[0], tv.bound[0, 0])


def _two_state_chain(p_hat_rows: np.ndarray, gamma: float) -> tuple[MMDP, PlanningModel]:
    """One agent with one action, two states, R = (1, 0); truth and estimate differ in P."""
    one = np.ones((1, 1))
    rewards = [CPTensor((np.array([1.0]), [one])), CPTensor((np.array([0.0]), [one]))]
    truth_rows = np.array([[0.9, 0.1], [0.1, 0.9]])

    def chain(rows: np.ndarray) -> list[CPTensor]:
        return [CPTensor((np.ones(1), [one, rows[s][:, None]])) for s in range(2)]

    truth = MMDP.from_cp(rewards, chain(truth_rows), gamma)
    return truth, PlanningModel(tuple(rewards), tuple(chain(p_hat_rows)), gamma)


def test_theorem3_first_term_is_needed() -> None:
    """Only the transitions are wrong: dropping the first term gives a bound that fails."""
    truth, est = _two_state_chain(np.array([[0.8, 0.2], [0.1, 0.9]]), 0.9)
    pi = np.ones((2, 1, 1))
    ev = evaluation_error(truth, est, pi)
    assert math.isclose(ev.eps, 0.1, rel_tol=1e-7)
    assert ev.eps_reward == 0.0
    wrong = theorem3_bound(1.0, ev.eps, 2, 0.9, first_term=False)
    assert math.isclose(wrong, 1.0, rel_tol=1e-7)
    assert ev.sup_error > wrong, "the reward term alone should not bound a transition error"
    assert ev.sup_error <= ev.bound
    r, p = dense_truth(truth)
    r_hat, p_hat = dense_estimate(est)
    sup = np.abs(flat_q(r, p, pi, 0.9) - flat_q(r_hat, p_hat, pi, 0.9)).max()
    assert math.isclose(ev.sup_error, sup, rel_tol=1e-10)


def test_theorem3_fails_for_a_signed_estimate() -> None:
    """Theorem 3's proof needs P' = f P-hat to be a distribution.

    True P = I (two absorbing states), R = (1, 0); P-hat = [[1 + a, -a], [-a, 1 + a]] has
    rows summing to one (f = 1) and entries within eps = a of the truth, and Lemma 1 holds.
    But gamma P-hat has the eigenvalue gamma (1 + 2a), so near gamma = 1 / (1 + 2a) the
    estimated values blow up while the bound stays at about a gamma / (1 - gamma)^2.
    """
    a = 0.05
    gamma = 1 / (1 + 2 * a) - 1e-4
    one = np.ones((1, 1))
    rewards = [CPTensor((np.array([1.0]), [one])), CPTensor((np.array([0.0]), [one]))]
    truth = MMDP.from_cp(
        rewards, [CPTensor((np.ones(1), [one, np.eye(2)[:, [s]]])) for s in range(2)], gamma
    )
    signed = np.array([[1 + a, -a], [-a, 1 + a]])
    est = PlanningModel(
        tuple(rewards),
        tuple(CPTensor((np.ones(1), [one, signed[s][:, None]])) for s in range(2)),
        gamma,
    )
    pi = np.ones((2, 1, 1))
    tv = transition_tv(truth, est, policy=pi)
    np.testing.assert_allclose(tv.f, 1.0)
    assert math.isclose(tv.eps, a, rel_tol=1e-7)
    assert a * 2 < 1
    assert_le(tv.tv, tv.bound, "Lemma 1 holds for signed estimates", rel=1e-6)
    ev = evaluation_error(truth, est, pi)
    assert ev.sup_error > 100 * ev.bound, (ev.sup_error, ev.bound)
    # The bound for signed P' (rows summing to one) does hold.
    r, p = dense_truth(truth)
    r_hat, p_hat = dense_estimate(est)
    bound, _ = signed_evaluation_bound(r, p, r_hat, p_hat, pi, gamma)
    assert ev.sup_error <= bound * (1 + 1e-6)


# ====================================================================== reference: bad input
@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: theorem1_bound(0, 1, 1), ValueError, "'reward_rank'"),
        (lambda: theorem1_bound(1, 1.5, 1), TypeError, "'transition_rank'"),
        (lambda: theorem1_bound(1, 1, 0), ValueError, "'n_states'"),
        (lambda: lemma1_f_interval(-0.1, 2), ValueError, "'eps'"),
        (lambda: lemma1_bound(1.0, -1e-3, 2), ValueError, "'eps'"),
        (lambda: lemma1_bound(1.0, 0.1, 0), ValueError, "'n_states'"),
        (lambda: lemma1_bound(0.0, 0.1, 2), ValueError, "'f'"),
        (lambda: lemma1_bound(-1.0, 0.1, 2), ValueError, "'f'"),
        (lambda: lemma1_bound([1.0, 0.0], 0.1, 2), ValueError, "'f'"),
        (lambda: lemma1_bound(math.nan, 0.1, 2), ValueError, "'f'"),
        (lambda: theorem3_bound(1.0, -0.1, 2, 0.5), ValueError, "'eps'"),
        (lambda: theorem3_bound(1.0, 0.1, 2, 1.0), ValueError, "'gamma'"),
        (lambda: theorem3_bound(1.0, 0.1, 2, -0.1), ValueError, "'gamma'"),
        (lambda: theorem3_bound(0.0, 0.1, 2, 0.5), ValueError, "'f'"),
        (lambda: corollary1_bound(1.0, 1.0, 3), ValueError, "'gamma'"),
        (lambda: corollary1_bound(-1.0, 0.5, 3), ValueError, "'initial_error'"),
        (lambda: mixing_time(np.eye(2), 0.0), ValueError, "'x'"),
        (lambda: theorem2_policy_floor([], 0.1), ValueError, "'rewards'"),
        (
            lambda: theorem2_policy_floor(
                [random_cp((2, 2), 1, rng=np.random.default_rng(0))], 0.0
            ),
            ValueError,
            "'eps'",
        ),
        (lambda: dense_model("model"), TypeError, "'model'"),
        (lambda: dense_model(np.ones((2, 2))), TypeError, "'model'"),
        (lambda: unfolding_ranks(np.ones((2, 2)), rtol=0.0), ValueError, "'rtol'"),
    ],
)
def test_bad_bound_inputs(call: Any, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        call()


@pytest.fixture(scope="module")
def small() -> dict[str, Any]:
    m = generate_mmdp(2, 2, 2, rng=0)
    return {"m": m, "pi": uniform_policy(2, 2, 2)}


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda m, pi: theorem2_terms(m, pi, 0.0, 0.1), ValueError, "'eps'"),
        (lambda m, pi: theorem2_terms(m, pi, -0.1, 0.1), ValueError, "'eps'"),
        (lambda m, pi: theorem2_terms(m, pi, 0.1, 0.0), ValueError, "'delta'"),
        (lambda m, pi: theorem2_terms(m, pi, 0.1, 1.0), ValueError, "'delta'"),
        (lambda m, pi: theorem2_terms(m, pi, 0.1, 1.5), ValueError, "'delta'"),
        (lambda m, pi: theorem2_terms(m, pi, 0.1, 0.1, c1=0.0), ValueError, "'c1'"),
        (lambda m, pi: theorem2_terms(m, pi, 0.1, 0.1, c2=-1.0), ValueError, "'c2'"),
        (lambda m, pi: theorem2_terms(m, pi, 0.1, 0.1, rank=0), ValueError, "'rank'"),
        (lambda m, pi: theorem2_terms(m.rewards, pi, 0.1, 0.1), TypeError, "'mmdp'"),
        (lambda m, pi: rank_certificate(m.rewards, pi), TypeError, "'mmdp'"),
        (lambda m, pi: model_eps(m.rewards, m), TypeError, "'truth'"),
        (lambda m, pi: model_eps(m, "estimate"), TypeError, "'estimate' parameter of model_eps"),
        (lambda m, pi: evaluation_error("truth", m, pi), TypeError, "'truth'"),
        (lambda m, pi: evaluation_error(m, m, pi, gamma=1.0), ValueError, "'gamma'"),
        (lambda m, pi: dense_q_values(m, pi, gamma=1.0), ValueError, "'gamma'"),
        (lambda m, pi: transition_tv(m, 3.0), TypeError, "'estimate' parameter of transition_tv"),
        (lambda m, pi: model_eps(m, generate_mmdp(2, 3, 2, rng=0)), ValueError, "states of shape"),
        (lambda m, pi: rank_certificate(m, pi[:1]), ValueError, "'policy'"),
    ],
)
def test_bad_model_inputs(small: dict[str, Any], call: Any, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        call(small["m"], small["pi"])


def test_dense_q_values_of_a_tabular_model_needs_gamma(sampled: dict[str, Any]) -> None:
    pi = uniform_policy(3, 2, 3)
    with pytest.raises(ValueError, match="'gamma'"):
        dense_q_values(sampled["tabular"], pi)
    assert dense_q_values(sampled["tabular"], pi, gamma=0.5).shape == (3, 3, 3)


def test_transition_tv_refuses_a_row_that_does_not_sum_to_a_positive_number() -> None:
    m = generate_mmdp(1, 2, 2, rng=0)
    zero = [CPTensor((np.zeros(1), [np.ones((2, 1)), np.ones((2, 1))]))] * 2
    est = PlanningModel(tuple(m.rewards), tuple(zero), m.gamma)
    with pytest.raises(NonPositiveRowSumError, match=r"P-hat\(0\)\(u=\(0,\), \.\) sums to 0"):
        transition_tv(m, est)
    with pytest.raises(NonPositiveRowSumError, match="positive row sum"):
        evaluation_error(m, est, uniform_policy(2, 1, 2))
    with pytest.raises(NonPositiveRowSumError):
        dense_q_values(est, uniform_policy(2, 1, 2), normalise=True)
    assert issubclass(NonPositiveRowSumError, ValueError)


# ====================================================================== declared bounds
def test_time_bounds_are_declared(small: dict[str, Any]) -> None:
    m, pi = small["m"], small["pi"]
    with pytest.raises(ValueError, match=r"'max_order' parameter of unfolding_ranks.*\[2, 16\]"):
        unfolding_ranks(np.ones((2, 2)), max_order=40)
    with pytest.raises(ValueError, match=r"'rank' parameter of theorem2_terms.*\[1, 1000\]"):
        theorem2_terms(m, pi, 0.1, 0.1, rank=2**62)
    with pytest.raises(ValueError, match=r"'max_steps' parameter of mixing_time.*1000000\]"):
        mixing_time(np.eye(2), 0.1, max_steps=10**7)
    with pytest.raises(TypeError, match="'first_term' parameter of theorem3_bound must be a bool"):
        theorem3_bound(1.0, 0.1, 2, 0.5, first_term=1)
    with pytest.raises(ValueError, match=r"'f' parameter of lemma1_bound.*Got 0.0 at index \(1,\)"):
        lemma1_bound(np.array([1.0, 0.0]), 0.1, 2)


def test_theorem2_terms_of_extreme_eps_and_delta_are_infinite_not_an_error(
    small: dict[str, Any],
) -> None:
    """Powers of a tiny eps' or delta underflow to a zero divisor; the terms grow to inf."""
    terms = theorem2_terms(small["m"], small["pi"], 1e-300, 5e-324)
    assert terms.n0 == math.inf
    assert terms.t_mix >= 0


def test_rank_certificate_refuses_too_many_unfoldings_before_any_work() -> None:
    m = generate_mmdp(17, 1, 1, rng=0)  # one joint action: the dense side is tiny
    with pytest.raises(ValueError, match=r"rank_certificate: .* 2\^16 - 1 unfoldings"):
        rank_certificate(m, uniform_policy(1, 17, 1))
