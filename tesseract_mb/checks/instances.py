"""One seeded instance of each result, measured against its bound.

Every instance is rebuilt from its integer seed and its configuration alone
(`_instance_rng`), so the seed a violation reports reproduces it. Each measurement returns
an `Outcome`: the measured quantity, the bound it is compared with, and check-specific
figures; `tesseract_mb.checks.runners` collects them into rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import _parallel
from ..cp import CPTensor, to_dense
from ..estimators.model import degrees_of_freedom
from ..estimators.registry import fit_model
from ..exceptions import ConvergenceWarning, InsufficientDataWarning, NonPositiveRowSumError
from ..mmdp import MMDP, generate_mmdp
from ..planning import bellman_iteration
from ..policies import deterministic_policy, random_policy
from ..protocols import Model
from ..sampling import sample_transitions
from ..theory import (
    EvaluationError,
    TransitionTV,
    component_count,
    dense_q_values,
    evaluation_error,
    model_eps,
    rank_certificate,
    theorem3_bound,
    transition_tv,
)
from .grids import ABS_TOL, REL_TOL

__all__ = ["Outcome", "corollary1", "lemma1", "theorem1", "theorem3"]


@dataclass(frozen=True)
class Outcome:
    """One instance's measurement, the bound it is compared with, and extra figures."""

    measured: float
    bound: float
    extra: dict[str, float] = field(default_factory=dict)
    vacuous: bool = False  # the result's premise fails: neither a pass nor a violation

    @property
    def violated(self) -> bool:
        # Written so that a NaN measurement or bound counts as a violation.
        if self.vacuous:
            return False
        return not (self.measured <= self.bound * (1.0 + REL_TOL) + ABS_TOL)

    @property
    def tightness(self) -> float:
        if self.vacuous:
            return math.nan
        if self.bound > 0:
            return self.measured / self.bound
        return 0.0 if self.measured <= ABS_TOL else math.inf


def _instance_rng(seed: int, config: dict[str, Any]) -> np.random.Generator:
    """A generator fixed by the instance seed and the configuration's values alone."""
    key = [int(seed)] + [
        int(v)
        if isinstance(v, int | np.integer)
        else sum(ord(c) * 31**i for i, c in enumerate(str(v))) % 2**31
        for v in config.values()
    ]
    return np.random.default_rng(np.random.SeedSequence(key))


def _random_mmdp(config: dict[str, Any], rng: np.random.Generator, *, k_max: int = 3) -> MMDP:
    return generate_mmdp(
        config["agents"],
        config["actions"],
        config["states"],
        reward_rank=int(rng.integers(1, k_max + 1)),
        transition_rank=int(rng.integers(2, k_max + 1)),
        gamma=float(rng.uniform(0.0, 0.99)),
        structure=config["structure"],
        rng=rng,
    )


def _random_target_policy(m: MMDP, rng: np.random.Generator) -> np.ndarray:
    """A random factorised policy, deterministic one time in three."""
    if rng.random() < 1 / 3:
        acts = rng.integers(0, m.n_actions, size=(m.n_states, m.n_agents))
        return deterministic_policy(acts, m.n_actions)
    return random_policy(m.n_states, m.n_agents, m.n_actions, rng=rng)


def theorem1(config: dict[str, Any], seed: int, bound: Callable[[MMDP], float]) -> Outcome:
    rng = _instance_rng(seed, config)
    m = _random_mmdp(config, rng)
    cert = rank_certificate(m, _random_target_policy(m, rng))
    lower = float(cert.lower_bounds.max())
    extra = {
        "certificate_error": cert.certificate_error,
        "sharp_tightness": float(np.max(cert.lower_bounds / cert.sharp)),
        "certificate_over_bound": float(np.max(cert.components) / cert.bound),
    }
    out = Outcome(lower, float(bound(m)), extra)
    # The certificate must equal Q^pi and stay within the sharper bound: a failure of either is
    # a violation too (reported through an infinite measurement).
    if cert.certificate_error > 1e-10 or np.any(cert.components > cert.sharp):
        return Outcome(math.inf, out.bound, extra)
    return out


def _random_q0(m: MMDP, rank: int, rng: np.random.Generator) -> list[CPTensor]:
    scale = 1.0 / (1.0 - m.gamma)
    return [
        CPTensor(
            (
                scale * rng.uniform(-1, 1, rank),
                [rng.uniform(0, 1, (m.n_actions, rank)) for _ in range(m.n_agents)],
            )
        )
        for _ in range(m.n_states)
    ]


def corollary1(
    config: dict[str, Any], seed: int, bound: Callable[[MMDP], float], n_iter: int
) -> Outcome:
    rng = _instance_rng(seed, config)
    m = _random_mmdp(config, rng)
    m = generate_mmdp(  # gamma away from 0 so that the decay is visible over n_iter steps
        m.n_agents,
        m.n_actions,
        m.n_states,
        reward_rank=m.reward_rank,
        transition_rank=m.transition_rank,
        gamma=float(rng.uniform(0.5, 0.95)),
        structure=m.structure,
        rng=rng,
    )
    pi = _random_target_policy(m, rng)
    rank = int(bound(m))
    q_pi = dense_q_values(m, pi)
    q = _random_q0(m, rank, rng)
    errors = [_sup(q, q_pi)]
    for _ in range(n_iter):
        q = list(bellman_iteration(m, pi, rank, n_iter=1, q0=q, track_errors=False, rng=rng).q)
        errors.append(_sup(q, q_pi))
    err = np.array(errors)
    allowed = err[0] * m.gamma ** np.arange(err.size)
    # t = 0 holds trivially (ratio one); the claim is about t >= 1.
    worst = 1 + int(np.argmax(err[1:] / np.maximum(allowed[1:], 1e-300)))
    return Outcome(
        float(err[worst]),
        float(allowed[worst]),
        {"final_error": float(err[-1]), "initial_error": float(err[0])},
    )


def _sup(q: Sequence[CPTensor], dense: np.ndarray) -> float:
    return float(max(np.abs(to_dense(x) - dense[s]).max() for s, x in enumerate(q)))


def _estimate(config: dict[str, Any], seed: int) -> tuple[MMDP, Model, np.random.Generator]:
    """The instance's MMDP, data and estimate, and a generator for its target policy.

    The MMDP, the samples and the target policy depend on the configuration without the
    estimator, so ALS, RTPM and tabular are compared on the same instances; only the fit's
    randomness depends on the estimator.
    """
    rng = _instance_rng(seed, {k: v for k, v in config.items() if k != "estimator"})
    fit_rng = _instance_rng(seed, config)
    m = _random_mmdp(config, rng)
    k_p = max(component_count(m.transition(s)) for s in range(m.n_states))
    d = degrees_of_freedom(max(m.reward_rank, k_p), m.n_agents, m.n_actions) * m.n_states
    n_samples = int(d * math.exp(rng.uniform(math.log(5), math.log(200))))
    behaviour = random_policy(m.n_states, m.n_agents, m.n_actions, delta=0.1, rng=rng)
    data = sample_transitions(m, behaviour, n_samples, burn_in=20, rng=rng)
    method = config["estimator"]
    per_method: dict[str, dict[str, Any]] = {
        "tabular": {"reward_fill": "mean", "transition_fill": "marginal"},
        # RTPM's slices as fitted: rows that do not sum to one, Lemma 1's f != 1.
        "rtpm": {"slice_rank": m.transition_rank, "rows": "as-fitted"},
    }
    options = per_method.get(method, {})
    # Scarce states fall back as documented and a fit may stop at its iteration budget: the
    # estimate is measured anyway, so the package's warnings of either are dropped (nothing
    # else warns on these instances; numpy's RuntimeWarnings, were there any, would show).
    with _parallel.suppress(InsufficientDataWarning, ConvergenceWarning):
        try:
            est = fit_model(
                method,
                data,
                reward_rank=m.reward_rank,
                transition_rank=k_p,
                rng=fit_rng,
                **options,
            )
        except ValueError as exc:  # e.g. too few samples for the method at this size
            raise ValueError(
                f"The estimator {method!r} (of the 'estimators' checked) cannot fit this "
                f"check's instance ({m.n_agents} agents, {m.n_actions} actions, "
                f"{m.n_states} states, {n_samples} samples): {exc}"
            ) from exc
    return m, est, rng


def _vacuous(m: MMDP, est: Model, name: str) -> Outcome:
    """An estimate with a row summing to <= 0: outside Lemma 1 only if eps |S| >= 1."""
    eps = model_eps(m, est)[1]
    keys = (
        ("eps", "f_min", "f_max", "policy_tightness")
        if name == "lemma1"
        else ("eps", "gamma", "entrywise_eps", "entrywise_tightness")
    )
    extra = dict.fromkeys(keys, math.nan)
    extra["eps"] = eps
    if eps * m.n_states >= 1:
        # Premise eps |S| < 1 fails: the result says nothing (no tightness, no violation).
        return Outcome(math.nan, math.nan, extra, vacuous=True)
    # Lemma 1's f interval is itself violated: the row sum is not within eps |S| of one.
    return Outcome(math.inf, 0.0, extra)


def lemma1(
    config: dict[str, Any], seed: int, bound: Callable[[TransitionTV], np.ndarray]
) -> Outcome:
    m, est, rng = _estimate(config, seed)
    try:
        tv = transition_tv(m, est, policy=_random_target_policy(m, rng))
    except NonPositiveRowSumError:
        return _vacuous(m, est, "lemma1")
    b = np.asarray(bound(tv), dtype=float)
    ratio = tv.tv / np.maximum(b, 1e-300)
    j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    lo, hi = tv.f_interval
    f_ok = bool(np.all(tv.f >= lo * (1 - REL_TOL)) and np.all(tv.f <= hi * (1 + REL_TOL)))
    assert tv.policy_tv is not None  # a policy was given
    assert tv.policy_bound is not None
    pol = float(np.max(tv.policy_tv / np.maximum(tv.policy_bound, 1e-300)))
    extra = {
        "eps": tv.eps,
        "f_min": float(tv.f.min()),
        "f_max": float(tv.f.max()),
        "policy_tightness": pol,
    }
    if not f_ok or pol > 1 + REL_TOL:
        return Outcome(math.inf, float(b[j]), extra)
    return Outcome(float(tv.tv[j]), float(b[j]), extra)


def theorem3(
    config: dict[str, Any], seed: int, bound: Callable[[EvaluationError], float]
) -> Outcome:
    m, est, rng = _estimate(config, seed)
    try:
        ev = evaluation_error(m, est, _random_target_policy(m, rng))
    except NonPositiveRowSumError:
        return _vacuous(m, est, "theorem3")
    entrywise = max(ev.reward_sup_error, ev.transition_sup_error)
    # The proof only uses entry-wise errors, so the bound also holds with eps_inf: a much
    # sharper (still valid) bound whose tightness is reported beside the paper's.
    sharp = max(theorem3_bound(f, entrywise, m.n_states, ev.gamma) for f in (ev.f_min, ev.f_max))
    extra = {
        "eps": ev.eps,
        "gamma": ev.gamma,
        "entrywise_eps": entrywise,
        "entrywise_tightness": ev.sup_error / sharp if sharp > 0 else math.nan,
        "signed": float(ev.signed),
    }
    return Outcome(ev.sup_error, float(bound(ev)), extra)
