"""Runners that try each of the paper's results on many seeded random instances.

One runner per result (``theorem1``, ``corollary1``, ``lemma1``, ``theorem3``, ``theorem2``),
all through `run_check`. A runner sweeps a grid of configurations (agents, actions,
states, transition structure and, where estimates are involved, the estimator); every
instance is rebuilt from its integer seed and its configuration alone, so the seed a violation
reports reproduces it (``--seed S --instances 1`` with the same sizes). The result is a
`CheckReport`: per configuration, the instances, the violations, and the tightness
measured / bound (median and max; at most 1 when the result holds).

The bound each runner tests is a parameter (``bound``), so a deliberately wrong bound can be
fed in to show that the runner catches it (tests/test_checks.py does).

``tesseract-mb check`` and the scripts in ``theory_checks/`` run this code.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._validation import (
    NONE,
    Checked,
    Flag,
    Int,
    Options,
    Real,
    approx,
    check_choice,
    check_int,
    validate_params,
)
from .cp import CPTensor, to_dense
from .estimators.model import degrees_of_freedom
from .estimators.registry import estimator_names, fit_model
from .exceptions import NonPositiveRowSumError
from .mmdp import MMDP, STRUCTURES, generate_mmdp
from .planning import bellman_iteration
from .policies import deterministic_policy, random_policy, uniform_policy
from .sampling import sample_transitions
from .scaling import MAX_SEEDS, SCALING_METHODS, ScalingSweep, scaling_instance, scaling_sweep
from .sparse import frobenius_norm
from .theory import (
    DEFAULT_MAX_THEORY_ENTRIES,
    MAX_UNFOLDING_ORDER,
    EvaluationError,
    TransitionTV,
    component_count,
    dense_q_values,
    evaluation_error,
    model_eps,
    rank_certificate,
    theorem1_bound,
    theorem2_terms,
    theorem3_bound,
    transition_tv,
)

__all__ = [
    "CHECK_NAMES",
    "ESTIMATORS",
    "CheckReport",
    "CheckRow",
    "measure_instance",
    "run_check",
]

CHECK_NAMES: tuple[str, ...] = ("theorem1", "corollary1", "lemma1", "theorem3", "theorem2")
#: Estimators whose outputs Lemma 1 and Theorem 3 are checked on by default (any registered
#: estimator can be asked for, `tesseract_mb.estimators.registry`).
ESTIMATORS: tuple[str, ...] = ("als", "rtpm", "tabular")

#: Relative slack for rounding when comparing a measurement with its bound.
REL_TOL = 1e-9
ABS_TOL = 1e-12

#: Instances per configuration (theorem2: seeds per point), as `scaling.MAX_SEEDS`: five
#: times the full default; instance j has seed ``seed + j``, so a later ``seed`` runs more.
MAX_INSTANCES = MAX_SEEDS
#: Instances one `run_check` runs at most (configurations times instances per
#: configuration), checked before the first is built: each is a model, maybe a fit, and
#: dense references (about 10 ms at the smallest sizes).
MAX_CHECK_INSTANCES = 10**4
#: Bellman iterations of corollary1 per instance: corollary1 draws gamma <= 0.95, whose
#: gamma^500 < 1e-11, so past t = 500 the comparison is within rounding (`ABS_TOL`).
MAX_CHECK_ITER = 500
#: Largest agents, actions and states of a checked configuration (each one alone; the dense
#: references bound their product |S| |U|^n |S| by `DEFAULT_MAX_THEORY_ENTRIES`).
MAX_CHECK_SIZES = {"agents": 64, "actions": DEFAULT_MAX_THEORY_ENTRIES, "states": 1000}

CLAIMS = {
    "theorem1": "rank(Q^pi(s)) <= k1 + k2 |S| (lower bound: largest unfolding rank)",
    "corollary1": "||Q_t - Q^pi||_inf <= gamma^t ||Q_0 - Q^pi||_inf at rank k1 + k2 |S|",
    "lemma1": "TV(f P-hat(.|s,u), P(.|s,u)) <= (|1-f| + f |S| eps) / 2 at every (s, u)",
    "theorem3": (
        "sup |Q^pi_{P,R} - Q^pi_{P-hat,R-hat}| <= (|1-f| + f|S|eps) g / (2 (1-g)^2) + eps / (1-g)"
    ),
    "theorem2": (
        "samples to reach relative Frobenius error eps / ||R||_F grow at most like |U|^(n/2) "
        "(fitted exponents)"
    ),
}


# ---------------------------------------------------------------------- reports
@dataclass(frozen=True)
class CheckRow:
    """One configuration of a check.

    Attributes
    ----------
    config : dict
        The configuration (sizes, structure, estimator).
    seeds : tuple of int
        The instance seeds tried.
    tightness : tuple of float
        measured / bound for every instance (at most 1 when the result holds).
    violating_seeds : tuple of int
        Seeds of the instances where the measurement exceeded the bound.
    extra : dict
        Check-specific figures (for example the sharper bound's tightness).
    """

    config: dict[str, Any]
    seeds: tuple[int, ...]
    tightness: tuple[float, ...]
    violating_seeds: tuple[int, ...]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def instances(self) -> int:
        return len(self.seeds)

    @property
    def violations(self) -> int:
        return len(self.violating_seeds)

    def tightness_stats(self) -> tuple[float, float]:
        t = np.asarray(self.tightness, dtype=float)
        t = t[~np.isnan(t)]  # vacuous instances; an infinite tightness (a violation) stays
        if t.size == 0:
            return math.nan, math.nan
        return float(np.median(t)), float(t.max())

    def summary(self) -> dict[str, Any]:
        med, mx = self.tightness_stats()
        return {
            **self.config,
            "instances": self.instances,
            "violations": self.violations,
            "tightness_median": med,
            "tightness_max": mx,
            "violating_seeds": list(self.violating_seeds),
            **self.extra,
        }


@dataclass(frozen=True)
class CheckReport:
    """The result of one check: its claim, one row per configuration, and extra tables."""

    name: str
    claim: str
    rows: tuple[CheckRow, ...]
    seed: int
    sweeps: tuple[ScalingSweep, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def instances(self) -> int:
        return sum(r.instances for r in self.rows)

    @property
    def violations(self) -> int:
        return sum(r.violations for r in self.rows)

    @property
    def passed(self) -> bool:
        return self.violations == 0

    def first_violation(self) -> tuple[dict[str, Any], int] | None:
        for r in self.rows:
            if r.violating_seeds:
                return r.config, r.violating_seeds[0]
        return None

    def summary(self) -> dict[str, Any]:
        return {
            "check": self.name,
            "claim": self.claim,
            "seed": self.seed,
            "instances": self.instances,
            "violations": self.violations,
            "passed": self.passed,
            "rows": [r.summary() for r in self.rows],
            "sweeps": [_sweep_summary(s) for s in self.sweeps],
            "notes": list(self.notes),
        }


def _sweep_summary(sw: ScalingSweep) -> dict[str, Any]:
    return {
        "axis": sw.axis,
        "fixed": sw.fixed,
        "values": list(sw.values),
        "needed": {m: [p.needed for p in pts] for m, pts in sw.points.items()},
        "degrees_of_freedom": [p.degrees_of_freedom for p in next(iter(sw.points.values()))],
        "exponents": {m: (None if e is None else e.exponent) for m, e in sw.exponents.items()},
        "reference": dict(sw.reference),
    }


# ---------------------------------------------------------------------- instances
@dataclass(frozen=True)
class _Outcome:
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


def _theorem1(config: dict[str, Any], seed: int, bound: Callable[[MMDP], float]) -> _Outcome:
    rng = _instance_rng(seed, config)
    m = _random_mmdp(config, rng)
    cert = rank_certificate(m, _random_target_policy(m, rng))
    lower = float(cert.lower_bounds.max())
    extra = {
        "certificate_error": cert.certificate_error,
        "sharp_tightness": float(np.max(cert.lower_bounds / cert.sharp)),
        "certificate_over_bound": float(np.max(cert.components) / cert.bound),
    }
    out = _Outcome(lower, float(bound(m)), extra)
    # The certificate must equal Q^pi and stay within the sharper bound: a failure of either is
    # a violation too (reported through an infinite measurement).
    if cert.certificate_error > 1e-10 or np.any(cert.components > cert.sharp):
        return _Outcome(math.inf, out.bound, extra)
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


def _corollary1(
    config: dict[str, Any], seed: int, bound: Callable[[MMDP], float], n_iter: int
) -> _Outcome:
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
    return _Outcome(
        float(err[worst]),
        float(allowed[worst]),
        {"final_error": float(err[-1]), "initial_error": float(err[0])},
    )


def _sup(q: Sequence[CPTensor], dense: np.ndarray) -> float:
    return float(max(np.abs(to_dense(x) - dense[s]).max() for s, x in enumerate(q)))


def _estimate(config: dict[str, Any], seed: int) -> tuple[MMDP, Any, np.random.Generator]:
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
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scarce states fall back as documented; measured anyway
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


def _vacuous(m: MMDP, est: Any, name: str) -> _Outcome:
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
        return _Outcome(math.nan, math.nan, extra, vacuous=True)
    # Lemma 1's f interval is itself violated: the row sum is not within eps |S| of one.
    return _Outcome(math.inf, 0.0, extra)


def _lemma1(
    config: dict[str, Any], seed: int, bound: Callable[[TransitionTV], np.ndarray]
) -> _Outcome:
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
        return _Outcome(math.inf, float(b[j]), extra)
    return _Outcome(float(tv.tv[j]), float(b[j]), extra)


def _theorem3(
    config: dict[str, Any], seed: int, bound: Callable[[EvaluationError], float]
) -> _Outcome:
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
    return _Outcome(ev.sup_error, float(bound(ev)), extra)


# ---------------------------------------------------------------------- grids
_GRIDS: dict[str, dict[str, Any]] = {
    # name: default sizes, quick sizes, default instances, quick instances
    "theorem1": {
        # n = 6, |U| = 3 has a 27 x 27 square unfolding, large enough to show the full rank.
        "agents": (2, 3, 4, 6),
        "actions": (2, 3),
        "states": (2, 3, 4),
        "quick": {"agents": (2, 4), "actions": (3,), "states": (3, 4)},
        "instances": 20,
        "quick_instances": 5,
    },
    "corollary1": {
        "agents": (2, 3),
        "actions": (2, 3),
        "states": (2, 3),
        "quick": {"agents": (2, 3), "actions": (3,), "states": (3,)},
        "instances": 10,
        "quick_instances": 3,
    },
    "lemma1": {
        "agents": (1, 2, 3),
        "actions": (2, 3),
        "states": (2, 3, 4),
        "quick": {"agents": (1, 2, 3), "actions": (3,), "states": (3,)},
        "instances": 5,
        "quick_instances": 2,
    },
    "theorem3": {
        "agents": (1, 2, 3),
        "actions": (2, 3),
        "states": (2, 3, 4),
        "quick": {"agents": (1, 2, 3), "actions": (3,), "states": (3,)},
        "instances": 5,
        "quick_instances": 2,
    },
}

#: Theorem 2 sweeps: (axis, values, fixed) and seeds per point, full and quick.
THEOREM2_SWEEPS = {
    # With 3 seeds the ALS exponent over |U| = 3..6 is noise (D grows only 2.3x there); a wider
    # |U| range and 5 seeds give a stable one (measured 1.19 over |U| = 4..12 at n = 3).
    "full": ((("actions", (4, 6, 8, 12), 3), ("agents", (2, 3, 4, 5), 4)), 5),
    "quick": ((("actions", (3, 4, 6), 3), ("agents", (2, 3, 4), 4)), 2),
}


def _sizes_of(key: str, given: Any, default: tuple[int, ...], func: str) -> tuple[int, ...]:
    """One swept size (agents, actions or states): the given ints >= 1, or the grid's."""
    if given is None:
        return default
    allowed = "a non-empty sequence of ints >= 1, or None"
    if isinstance(given, str | bytes) or not isinstance(given, Sequence | np.ndarray):
        raise TypeError(
            f"The {key!r} parameter of {func} must be {allowed}. Got {given!r} instead."
        )
    if len(given) > MAX_CHECK_INSTANCES:  # before converting each of them
        raise ValueError(
            f"The {key!r} parameter of {func} must be {allowed}, at most "
            f"{MAX_CHECK_INSTANCES} of them. Got {len(given)} values instead."
        )
    if len(given) == 0:
        raise ValueError(f"The {key!r} parameter of {func} must be {allowed}. Got an empty one.")
    return tuple(check_int(v, key, low=1, high=MAX_CHECK_SIZES[key], func=func) for v in given)


def _check_dense(n: int, u: int, ns: int, name: str, func: str) -> None:
    """Every grid check compares with dense references of |S| |U|^n |S| entries (refused above
    `DEFAULT_MAX_THEORY_ENTRIES`), and theorem1 with the 2^(n-1) - 1 unfoldings of each
    Q^pi(s): a configuration above either is refused before any work."""
    log10 = n * math.log10(u) + 2.0 * math.log10(ns)  # no big int for a huge n
    if log10 > 30 or ns * ns * u**n > DEFAULT_MAX_THEORY_ENTRIES:
        shown = approx(ns * ns * u**n) if log10 <= 30 else f"about 1e{math.floor(log10)}"
        raise ValueError(
            f"{func}: the {name} check at agents={n}, actions={u} and states={ns} compares "
            f"with a dense model of |S| |U|^n |S| = {shown} entries; at most "
            f"{DEFAULT_MAX_THEORY_ENTRIES:.0e} are built (fewer agents, actions or states)."
        )
    if name == "theorem1" and n > MAX_UNFOLDING_ORDER:
        raise ValueError(
            f"{func}: the theorem1 check at agents={n} measures the 2^{n - 1} - 1 unfoldings of "
            f"every order-{n} Q^pi(s); at most order {MAX_UNFOLDING_ORDER} (fewer agents)."
        )


def _configs(
    name: str,
    quick: bool,
    agents: Sequence[int] | None,
    actions: Sequence[int] | None,
    states: Sequence[int] | None,
    estimators: Sequence[str] | None,
    count: int,
    func: str,
) -> list[dict[str, Any]]:
    """The check's configurations; sizes, the dense references and the number of instances
    (``count`` per configuration) checked before any configuration is built."""
    grid = _GRIDS[name]
    base = grid["quick"] if quick else grid
    sizes = {
        key: _sizes_of(key, given, base[key], func)
        for key, given in (("agents", agents), ("actions", actions), ("states", states))
    }
    methods: tuple[str | None, ...] = (None,)
    if estimators is not None and (
        isinstance(estimators, str | bytes) or not isinstance(estimators, Sequence)
    ):
        raise TypeError(
            f"The 'estimators' parameter of {func} must be a sequence of registered "
            f"estimator names, or None. Got {estimators!r} instead."
        )
    if estimators is not None and len(estimators) == 0:
        raise ValueError(
            f"The 'estimators' parameter of {func} must name at least one estimator, or be "
            "None (all of them)."
        )
    names = estimator_names()
    chosen = tuple(
        dict.fromkeys(
            check_choice(e, "estimators", names, func=func) for e in estimators or ESTIMATORS
        )
    )
    if name in ("lemma1", "theorem3"):
        methods = chosen
    total = (
        len(sizes["agents"])
        * len(sizes["actions"])
        * len(sizes["states"])
        * len(STRUCTURES)
        * len(methods)
        * count
    )
    if total > MAX_CHECK_INSTANCES:
        raise ValueError(
            f"{func}: {len(sizes['agents'])} agents x {len(sizes['actions'])} actions x "
            f"{len(sizes['states'])} states sizes x {len(STRUCTURES)} structures"
            + (f" x {len(methods)} estimators" if name in ("lemma1", "theorem3") else "")
            + f" x instances={count} make {total} instances; at most {MAX_CHECK_INSTANCES} are "
            "run (fewer sizes or instances)."
        )
    for n in sizes["agents"]:
        for u in sizes["actions"]:
            for ns in sizes["states"]:
                _check_dense(n, u, ns, name, func)
    out = []
    for n in sizes["agents"]:
        for u in sizes["actions"]:
            for ns in sizes["states"]:
                for st in STRUCTURES:
                    cfg = {"agents": n, "actions": u, "states": ns, "structure": st}
                    if name in ("lemma1", "theorem3"):
                        out.extend({**cfg, "estimator": method} for method in methods)
                    else:
                        out.append(cfg)
    return out


_CONFIG_KEYS = ("agents", "actions", "states", "structure")


@validate_params(
    name=Options(tuple(_GRIDS)),
    config=Checked(
        "a mapping with agents, actions, states (ints >= 1), structure (and estimator for "
        "lemma1 and theorem3)"
    ),
    seed=Int(0),
)
def measure_instance(name: str, config: dict[str, Any], seed: int) -> dict[str, Any]:
    """One instance of a check with the paper's bound: measured, bound, tightness and extras.

    ``config`` holds agents, actions, states, structure (and estimator for lemma1 / theorem3);
    the instance is the one `run_check` builds for that configuration and seed.
    """
    f = "measure_instance"
    keys = _CONFIG_KEYS + (("estimator",) if name in ("lemma1", "theorem3") else ())
    if not isinstance(config, Mapping) or any(k not in config for k in keys):
        raise TypeError(
            f"The 'config' parameter of {f} must be a mapping with the keys {list(keys)} for "
            f"the {name} check. Got {config!r} instead."
        )
    config = dict(config)
    for key in _CONFIG_KEYS[:3]:
        config[key] = check_int(
            config[key], f"config[{key}]", low=1, high=MAX_CHECK_SIZES[key], func=f
        )
    check_choice(config["structure"], "config[structure]", STRUCTURES, func=f)
    if "estimator" in keys:
        check_choice(config["estimator"], "config[estimator]", estimator_names(), func=f)
    _check_dense(config["agents"], config["actions"], config["states"], name, f)
    bound = _default_bound(name)
    if name == "theorem1":
        out = _theorem1(config, seed, bound)
    elif name == "corollary1":
        out = _corollary1(config, seed, bound, 20)
    elif name == "lemma1":
        out = _lemma1(config, seed, bound)
    else:
        out = _theorem3(config, seed, bound)
    return {
        "measured": out.measured,
        "bound": out.bound,
        "tightness": out.tightness,
        "violated": out.violated,
        "vacuous": out.vacuous,
        **out.extra,
    }


def _default_bound(name: str) -> Callable[[Any], Any]:
    if name in ("theorem1", "corollary1"):
        return lambda m: theorem1_bound(m.reward_rank, m.transition_rank, m.n_states)
    if name == "lemma1":
        return lambda tv: tv.bound
    if name == "theorem3":
        return lambda ev: ev.bound
    # theorem2: the largest exponent the paper allows on each axis
    return lambda sweep: sweep.reference["paper"]


_SIZES = Checked("a non-empty sequence of ints >= 1, or None (the check's grid)")


@validate_params(
    name=Options(CHECK_NAMES),
    quick=Flag(),
    instances=(Int(1, MAX_INSTANCES), NONE),  # and those of the whole grid, in the body
    seed=Int(0),
    agents=_SIZES,
    actions=_SIZES,
    states=_SIZES,
    estimators=Checked("a sequence of registered estimator names, or None"),
    bound=Checked("a callable, or None (the paper's bound)"),
    n_iter=(Int(1, MAX_CHECK_ITER), NONE),
    exponent_tol=Real(0.0),
    progress=Checked("a callable(done, total), or None"),
)
def run_check(
    name: str,
    *,
    quick: bool = False,
    instances: int | None = None,
    seed: int = 0,
    agents: Sequence[int] | None = None,
    actions: Sequence[int] | None = None,
    states: Sequence[int] | None = None,
    estimators: Sequence[str] | None = None,
    bound: Callable[[Any], Any] | None = None,
    n_iter: int | None = None,
    exponent_tol: float = 0.25,
    progress: Callable[[int, int], None] | None = None,
) -> CheckReport:
    """Run one check over its grid of configurations and seeded instances.

    Parameters
    ----------
    name : {"theorem1", "corollary1", "lemma1", "theorem3", "theorem2"}
    quick : bool, default False
        Smaller grids and fewer instances (the CI version).
    instances : int in [1, 100], optional
        Instances per configuration; instance j has seed ``seed + j`` (so a later ``seed``
        runs more). At most `MAX_CHECK_INSTANCES` over the whole grid.
    seed : int >= 0, default 0
    agents, actions, states : sequences of int, optional
        The sizes swept (default: the check's grid). Every configuration's dense references
        (|S| |U|^n |S| entries) must fit `DEFAULT_MAX_THEORY_ENTRIES`; checked before any
        instance runs.
    estimators : sequence of {"als", "rtpm", "tabular"}, optional
        Estimators whose outputs Lemma 1 and Theorem 3 are checked on (default all).
    bound : callable, optional
        The bound to test, replacing the paper's (to show that a wrong bound is caught):
        theorem1 ``f(mmdp) -> rank``; corollary1 ``f(mmdp) -> rank`` at which geometric
        convergence is claimed; lemma1 ``f(TransitionTV) -> array (|S|, *U)``; theorem3
        ``f(EvaluationError) -> float``; theorem2 ``f(ScalingSweep) -> largest allowed ALS
        exponent`` (default the paper's).
    n_iter : int in [1, 500], optional
        Bellman iterations of corollary1 (default 20, quick 10).
    exponent_tol : float, default 0.25
        Theorem 2: slack on the fitted exponent before it counts as a violation.
    progress : callable(done, total), optional

    Returns
    -------
    CheckReport
    """
    f = "run_check"
    for key, value in (("bound", bound), ("progress", progress)):
        if value is not None and not callable(value):
            raise TypeError(
                f"The {key!r} parameter of {f} must be a callable, or None. Got {value!r} instead."
            )
    the_bound = bound if bound is not None else _default_bound(name)
    if name == "theorem2":
        return _run_theorem2(quick, seed, the_bound, exponent_tol, instances, progress)
    grid = _GRIDS[name]
    count = (
        instances if instances is not None else grid["quick_instances" if quick else "instances"]
    )
    configs = _configs(name, quick, agents, actions, states, estimators, count, f)
    iters = n_iter if n_iter is not None else (10 if quick else 20)
    run: Callable[[dict[str, Any], int], _Outcome]
    if name == "theorem1":
        run = lambda c, s: _theorem1(c, s, the_bound)  # noqa: E731
    elif name == "corollary1":
        run = lambda c, s: _corollary1(c, s, the_bound, iters)  # noqa: E731
    elif name == "lemma1":
        run = lambda c, s: _lemma1(c, s, the_bound)  # noqa: E731
    else:
        run = lambda c, s: _theorem3(c, s, the_bound)  # noqa: E731
    rows = []
    total, done = len(configs) * count, 0
    for cfg in configs:
        seeds = tuple(range(seed, seed + count))
        outs = []
        for s in seeds:
            outs.append(run(cfg, s))
            done += 1
            if progress is not None:
                progress(done, total)
        extra: dict[str, Any] = {}
        keys = list(dict.fromkeys(k for o in outs for k in o.extra))
        if name in ("lemma1", "theorem3"):
            extra["vacuous"] = sum(o.vacuous for o in outs)
        for key in keys:
            vals = np.array([o.extra.get(key, math.nan) for o in outs], dtype=float)
            if key == "signed":
                extra[key] = int(np.nansum(vals))
            else:
                extra[f"{key}_max"] = (
                    float(np.nanmax(vals)) if np.any(~np.isnan(vals)) else math.nan
                )
        rows.append(
            CheckRow(
                config=cfg,
                seeds=seeds,
                tightness=tuple(o.tightness for o in outs),
                violating_seeds=tuple(s for s, o in zip(seeds, outs, strict=True) if o.violated),
                extra=extra,
            )
        )
    notes: tuple[str, ...] = ()
    if name == "theorem3":
        signed = sum(r.extra.get("signed", 0) for r in rows)
        notes = (
            f"{signed} of {total} estimates had P-hat with negative entries: the proof of "
            "Theorem 3 assumes P' = f P-hat is a distribution and does not cover them "
            "(counted like the others; docs/theory.md).",
        )
    if name in ("lemma1", "theorem3"):
        vacuous = sum(r.extra.get("vacuous", 0) for r in rows)
        if vacuous:
            notes += (
                f"{vacuous} instance(s) had a row of P-hat summing to <= 0 with eps |S| >= 1, "
                "where the result says nothing (no tightness, not a violation).",
            )
    return CheckReport(name, CLAIMS[name], tuple(rows), seed, notes=notes)


def _paper_n0(sw: ScalingSweep, value: int) -> float:
    """Theorem 2's N0 with C1 = C2 = 1, delta = 0.1, eps = target * ||R||_F, on seed 0's MMDP.

    N0 is what the proof's constants give (t_mix + max{2 M N1, 2 N2 / Delta, N3}); printed
    beside the measured samples to show how far the proof's polynomial is from practice.
    """
    n, u = (sw.fixed, value) if sw.axis == "actions" else (value, sw.fixed)
    m = scaling_instance(n, u, rank=sw.rank, seed=0, rng=sw.entropy)
    eps = sw.target * frobenius_norm(m.reward(0))
    pi = uniform_policy(1, n, u)
    return theorem2_terms(m, pi, eps, 0.1).n0


def _run_theorem2(
    quick: bool,
    seed: int,
    bound: Callable[[ScalingSweep], float],
    tol: float,
    seeds: int | None,
    progress: Callable[[int, int], None] | None,
) -> CheckReport:
    sweeps_spec, default_seeds = THEOREM2_SWEEPS["quick" if quick else "full"]
    n_seeds = seeds if seeds is not None else default_seeds
    total = sum(len(v) for _, v, _ in sweeps_spec) * len(SCALING_METHODS)
    done = [0]

    def tick(_: object) -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    sweeps, rows = [], []
    for axis, values, fixed in sweeps_spec:
        sw = scaling_sweep(axis, values, fixed=fixed, seeds=n_seeds, rng=seed, progress=tick)
        sweeps.append(sw)
        als = sw.exponents.get("als")
        allowed = float(bound(sw)) + tol
        # A size where ALS never reached the target within its budget is a violation too:
        # leaving it out of the fit would bias the exponent down.
        censored = any(p.needed is None for p in sw.points.get("als", ()))
        measured = math.inf if als is None or censored else als.exponent
        cfg = {"axis": axis, "fixed": fixed, "values": ",".join(map(str, values))}
        sweep_extra: dict[str, Any] = {
            f"{m}_exponent": (math.nan if e is None else e.exponent)
            for m, e in sw.exponents.items()
        }
        sweep_extra.update({f"ref_{k}": v for k, v in sw.reference.items()})
        sweep_extra["paper_n0"] = [_paper_n0(sw, v) for v in values]
        rows.append(
            CheckRow(
                config=cfg,
                seeds=tuple(range(seed, seed + n_seeds)),
                tightness=(measured / allowed if allowed > 0 else math.inf,),
                violating_seeds=(seed,) if measured > allowed else (),
                extra=sweep_extra,
            )
        )
    notes = (
        "paper N0 = t_mix + max{2 M N1, 2 N2 / Delta, N3} of Theorem 2's proof with "
        "C1 = C2 = 1, delta = 0.1, eps = target ||R||_F (the computable terms, seed 0's model).",
        "tightness = fitted ALS exponent / (the paper's exponent + tolerance "
        f"{tol:g}); a violation means ALS needed samples growing faster than |U|^(n/2), or "
        "did not reach the target at some size within its budget (4000 D).",
    )
    return CheckReport("theorem2", CLAIMS["theorem2"], tuple(rows), seed, tuple(sweeps), notes)
