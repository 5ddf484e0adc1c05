"""Benchmark (b): samples needed to reach relative error 0.1 on R(s), ALS against tabular.

A generated reward tensor R (n = 4 agents, |U| = 8 actions, rank k = 2; D = k (n|U| - n + 1)
degrees of freedom) is observed through Bernoulli rewards at uniformly random joint actions.
For N on a geometric grid (factor sqrt(2)) and several seeds, the relative Frobenius error of
ridge-CV CP-ALS (``fit_cp_als_cv``) and of the tabular estimate (empirical mean per observed
joint action, zero elsewhere) is measured; "samples needed" is the smallest N of the grid at
which the median error over seeds is at most the target. Reported with N / D and
N / |U|^n. The measurement is :func:`tesseract_mb.scaling.samples_to_accuracy` on the grid
D * 2^(i/2) up to 20000 D (4000 D with --quick) for both methods; instances and samples derive
from ``--seed`` through ``numpy.random.SeedSequence``.

    python benchmarks/bench_samples_to_accuracy.py           # full: 5 seeds
    python benchmarks/bench_samples_to_accuracy.py --quick   # 2 seeds, ALS only up to 4000 D
"""

from __future__ import annotations

import argparse
import json

from tesseract_mb.estimators.model import degrees_of_freedom
from tesseract_mb.scaling import SamplesNeeded, samples_to_accuracy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--actions", type=int, default=8)
    ap.add_argument("--rank", type=int, default=2)
    ap.add_argument("--target", type=float, default=0.1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seed", type=int, default=0, help="SeedSequence entropy (default 0)")
    args = ap.parse_args()
    seeds = 2 if args.quick else args.seeds
    d = degrees_of_freedom(args.rank, args.agents, args.actions)
    joint = args.actions**args.agents
    top = 4000 * d if args.quick else 20000 * d
    runs: dict[str, SamplesNeeded] = {
        method: samples_to_accuracy(
            method,
            args.agents,
            args.actions,
            rank=args.rank,
            target=args.target,
            seeds=seeds,
            start=d,
            max_samples=top,
            growth=2**0.5,
            rng=args.seed,
        )
        for method in (["als"] if args.quick else ["als", "tabular"])
    }
    results = {
        m: {"needed": r.needed, "curve": [list(p) for p in r.curve]} for m, r in runs.items()
    }
    summary = {
        "agents": args.agents,
        "actions": args.actions,
        "rank": args.rank,
        "degrees_of_freedom": d,
        "joint_actions": joint,
        "target": args.target,
        "seeds": seeds,
        "seed": args.seed,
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
