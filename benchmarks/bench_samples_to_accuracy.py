"""Benchmark (b): samples needed to reach relative error 0.1 on R(s), ALS against tabular.

A generated reward tensor R (n = 4 agents, |U| = 8 actions, rank k = 2; D = k (n|U| - n + 1)
degrees of freedom) is observed through Bernoulli rewards at uniformly random joint actions.
For N on a geometric grid (factor sqrt(2)) and several seeds, the relative Frobenius error of
ridge-CV CP-ALS (``fit_cp_als_cv``) and of the tabular estimate (empirical mean per observed
joint action, zero elsewhere) is measured; "samples needed" is the smallest N of the grid at
which the median error over seeds is at most the target. Reported with N / D and
N / |U|^n.

    python benchmarks/bench_samples_to_accuracy.py           # full: 5 seeds
    python benchmarks/bench_samples_to_accuracy.py --quick   # 2 seeds, ALS only up to 4000 D
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from tesseract_mb import fit_tabular, generate_mmdp, model_errors, sample_transitions
from tesseract_mb.cp import relative_error
from tesseract_mb.estimators.als import fit_cp_als_cv
from tesseract_mb.estimators.model import degrees_of_freedom
from tesseract_mb.estimators.observations import group_observations
from tesseract_mb.policies import uniform_policy


def errors_at(n_samples: int, seed: int, args: argparse.Namespace, methods: list[str]) -> dict:
    mmdp = generate_mmdp(args.agents, args.actions, 1, reward_rank=args.rank, rng=seed)
    data = sample_transitions(
        mmdp, uniform_policy(1, args.agents, args.actions), n_samples, burn_in=0, rng=seed + 1000
    )
    out = {}
    if "tabular" in methods:
        out["tabular"] = model_errors(mmdp, fit_tabular(data)).reward_relative
    if "als" in methods:
        obs = group_observations(data)[0]
        cv = fit_cp_als_cv(
            obs.coords, obs.reward_mean, obs.shape, args.rank, counts=obs.counts, rng=seed + 2000
        )
        out["als"] = relative_error(cv.cp, mmdp.reward(0))
    return out


def samples_needed(method: str, grid: list[int], seeds: int, args: argparse.Namespace):
    curve = []
    for n_samples in grid:
        errs = [errors_at(n_samples, s, args, [method])[method] for s in range(seeds)]
        med = float(np.median(errs))
        curve.append((n_samples, med))
        if med <= args.target:
            return n_samples, curve
    return None, curve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--actions", type=int, default=8)
    ap.add_argument("--rank", type=int, default=2)
    ap.add_argument("--target", type=float, default=0.1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    seeds = 2 if args.quick else args.seeds
    d = degrees_of_freedom(args.rank, args.agents, args.actions)
    joint = args.actions**args.agents
    top = 4000 * d if args.quick else 20000 * d
    grid = sorted({int(round(d * 2 ** (i / 2))) for i in range(0, 40) if d * 2 ** (i / 2) <= top})
    results = {}
    for method in ["als"] if args.quick else ["als", "tabular"]:
        needed, curve = samples_needed(method, grid, seeds, args)
        results[method] = {"needed": needed, "curve": curve}
    summary = {
        "agents": args.agents,
        "actions": args.actions,
        "rank": args.rank,
        "degrees_of_freedom": d,
        "joint_actions": joint,
        "target": args.target,
        "seeds": seeds,
        "results": results,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(
        f"n={args.agents}, |U|={args.actions}, k={args.rank}: D = {d}, |U|^n = {joint}, "
        f"target relative error {args.target}, median over {seeds} seeds"
    )
    for method, res in results.items():
        needed = res["needed"]
        if needed is None:
            print(
                f"{method:>8}: not reached up to N = {res['curve'][-1][0]} "
                f"(error {res['curve'][-1][1]:.3f})"
            )
        else:
            print(
                f"{method:>8}: N = {needed} samples = {needed / d:.1f} D = "
                f"{needed / joint:.2f} |U|^n"
            )
        print(
            "          curve (N, median error): "
            + ", ".join(f"({n}, {e:.3f})" for n, e in res["curve"])
        )
    if not args.quick and all(r["needed"] for r in results.values()):
        ratio = results["tabular"]["needed"] / results["als"]["needed"]
        print(f"tabular needs {ratio:.1f}x the samples of ALS")


if __name__ == "__main__":
    main()
