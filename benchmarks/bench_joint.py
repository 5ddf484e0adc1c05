"""Benchmark (issue 13 items 6-7): structure shared across states, and P-hat a distribution.

An MMDP whose transitions are ONE rank-5 CP tensor over (s, u_1, u_2, u_3, s')
(``generate_mmdp(structure="shared")``, |S| = 20, n = 3, |U| = 10), sampled by an
epsilon-greedy agent (a fixed random greedy joint action per state, epsilon = 0.3 per agent)
for 2 x 10^4 steps. Every estimate of P is compared with the truth over ALL |S| x |U|^n x
|S| = 4 x 10^5 entries (dense: fine in a benchmark) and over the (s, u) never observed:

- ``uniform``: 1 / |S| everywhere;
- ``per-state ALS``: `estimate_model` (one CP fit per state), as fitted;
- ``per-state + shrink``: the same tensors through `shrink_to_distribution`;
- ``joint raw``: `fit_joint_model(project=False)` (signed entries, rows sum to one);
- ``joint raw, clipped``: that fit clipped at zero and renormalised, densely (not CP);
- ``joint``: `fit_joint_model` (certified distributions);
- ``auto``: `choose_structure` (both fitted on 80 % of the transitions, compared on the
  rest, the winner refitted on all); its seconds include the selection, and ``refit s``
  is the winner's refit alone.

Reported: medians over seeds of the all-entry MSE, the MSE at never-observed (s, u), the
smallest entry and the seconds, and how often ``auto`` chose the joint transitions.

    python benchmarks/bench_joint.py            # full: 5 seeds
    python benchmarks/bench_joint.py --quick    # one seed, 10 states, 10^4 samples
    python benchmarks/bench_joint.py --structure mixture   # no structure shared
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from tesseract_mb.cp import to_dense
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.joint import (
    choose_structure,
    fit_joint_model,
    shrink_to_distribution,
)
from tesseract_mb.estimators.model import InsufficientDataWarning, estimate_model
from tesseract_mb.mmdp import GENERATOR_STRUCTURES, generate_mmdp
from tesseract_mb.policies import deterministic_policy, mix_policies, uniform_policy
from tesseract_mb.sampling import sample_transitions
from tesseract_mb.theory import dense_model

ROWS = (
    "uniform",
    "per-state ALS",
    "per-state + shrink",
    "joint raw",
    "joint raw, clipped",
    "joint",
    "auto",
)


def instance(seed: int, args: argparse.Namespace) -> tuple[Any, Any]:
    """The MMDP (``--structure``, "shared" by default) and its epsilon-greedy samples."""
    ns, n, u = args.states, args.agents, args.actions
    m = generate_mmdp(
        n,
        u,
        ns,
        reward_rank=args.reward_rank,
        transition_rank=args.rank,
        structure=args.structure,
        rng=seed,
    )
    greedy = np.random.default_rng([seed, 1]).integers(0, u, size=(ns, n))
    pi = mix_policies(deterministic_policy(greedy, u), uniform_policy(ns, n, u), args.epsilon)
    return m, sample_transitions(m, pi, args.samples, rng=np.random.default_rng([seed, 2]))


def timed(fit: Callable[[], Any]) -> tuple[Any, float]:
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        out = fit()
    return out, time.perf_counter() - start


def dense_p(transitions: Any) -> np.ndarray:
    return np.stack([to_dense(p) for p in transitions])


def run(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    m, data = instance(seed, args)
    truth = dense_model(m)[1]
    never = np.ones(truth.shape[:-1], dtype=bool)
    never[(data.states, *data.actions.T)] = False
    k1, k2, jk1 = args.reward_rank, args.rank, args.joint_reward_rank
    per, t_per = timed(lambda: estimate_model(data, reward_rank=k1, transition_rank=k2, rng=seed))
    shrunk, t_shrink = timed(lambda: [shrink_to_distribution(p)[0] for p in per.transitions])
    raw, t_raw = timed(
        lambda: fit_joint_model(data, reward_rank=jk1, transition_rank=k2, project=False, rng=seed)
    )
    joint, t_joint = timed(
        lambda: fit_joint_model(data, reward_rank=jk1, transition_rank=k2, rng=seed)
    )
    auto, t_auto = timed(
        lambda: choose_structure(
            data, reward_rank=k1, transition_rank=k2, joint_reward_rank=jk1, rng=seed
        )
    )
    raw_p = dense_p(raw.transitions)
    clipped = np.maximum(raw_p, 0.0)
    clipped /= clipped.sum(axis=-1, keepdims=True)
    estimates = {
        "uniform": (np.full(truth.shape, 1.0 / truth.shape[-1]), 0.0),
        "per-state ALS": (dense_p(per.transitions), t_per),
        "per-state + shrink": (dense_p(shrunk), t_per + t_shrink),
        "joint raw": (raw_p, t_raw),
        "joint raw, clipped": (clipped, t_raw),
        "joint": (dense_p(joint.transitions), t_joint),
        "auto": (dense_p(auto.model.transitions), t_auto),
    }
    out: dict[str, Any] = {
        "seed": seed,
        "never_observed_fraction": float(never.mean()),
        "auto_transitions": auto.transition_structure,
        "auto_rewards": auto.reward_structure,
        "auto_loglik_joint_minus_per_state": auto.transitions.joint_minus_per_state,
        "auto_loglik_se": auto.transitions.standard_error,
        "auto_refit_seconds": auto.refit_seconds,
        "joint_min_shrink_factor": float(joint.diagnostics.shrink_min.min()),
        "joint_raw_certified_min": float(raw.diagnostics.certified_min.min()),
    }
    for name, (p, seconds) in estimates.items():
        err = (p - truth) ** 2
        out[name] = {
            "mse": float(err.mean()),
            "mse_never_observed": float(err[never].mean()),
            "min_entry": float(p.min()),
            "max_row_sum_error": float(np.abs(p.sum(axis=-1) - 1.0).max()),
            "seconds": seconds,
        }
    return out


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    def med(name: str, key: str) -> float:
        return float(np.median([r[name][key] for r in runs]))

    rows = {
        name: {
            key: med(name, key)
            for key in ("mse", "mse_never_observed", "min_entry", "max_row_sum_error", "seconds")
        }
        for name in ROWS
    }
    for name in ROWS:  # the worst seed for the sign, not the median
        rows[name]["min_entry_worst"] = float(min(r[name]["min_entry"] for r in runs))
    return {
        "rows": rows,
        "auto_joint_transitions": sum(r["auto_transitions"] == "joint" for r in runs),
        "auto_joint_rewards": sum(r["auto_rewards"] == "joint" for r in runs),
        "auto_median_refit_seconds": float(np.median([r["auto_refit_seconds"] for r in runs])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one seed, 10 states, 10^4 samples")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--states", type=int, default=20)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--actions", type=int, default=10)
    ap.add_argument("--rank", type=int, default=5, help="the MMDP's and every fit's k2 (5)")
    ap.add_argument("--reward-rank", type=int, default=2, help="per-state reward rank (2)")
    ap.add_argument("--joint-reward-rank", type=int, default=5, help="joint reward rank (5)")
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--epsilon", type=float, default=0.3)
    ap.add_argument(
        "--structure",
        choices=GENERATOR_STRUCTURES,
        default="shared",
        help="the MMDP's transition structure; 'mixture' checks what auto does without "
        "shared structure (shared)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.states, args.samples = 1, 10, 10_000
    runs = [run(seed, args) for seed in range(args.seeds)]
    summary = {"config": vars(args), **summarise(runs), "runs": runs}
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(
        f"{args.structure} structure, |S| = {args.states}, n = {args.agents}, |U| = "
        f"{args.actions}, rank {args.rank}, {args.samples} epsilon-greedy samples "
        f"(epsilon {args.epsilon}), {args.seeds} seed(s); medians (min entry: the worst seed)"
    )
    never = np.median([r["never_observed_fraction"] for r in runs])
    print(f"never-observed (s, u): {never:.1%} of all")
    header = f"{'estimate':<20} {'MSE':>10} {'MSE never-obs':>14} {'min entry':>10} {'seconds':>8}"
    print(header)
    print("-" * len(header))
    for name in ROWS:
        row = summary["rows"][name]
        print(
            f"{name:<20} {row['mse']:>10.3g} {row['mse_never_observed']:>14.3g} "
            f"{row['min_entry_worst']:>10.3g} {row['seconds']:>8.2f}"
        )
    print(
        f"auto chose joint transitions in {summary['auto_joint_transitions']} / {args.seeds} "
        f"seeds and joint rewards in {summary['auto_joint_rewards']} / {args.seeds}; the "
        f"winner's refit took {summary['auto_median_refit_seconds']:.2f} s (median)"
    )


if __name__ == "__main__":
    main()
