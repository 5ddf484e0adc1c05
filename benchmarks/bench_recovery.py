"""Benchmark: planted noise-free CP completion, ALS next to Levenberg-Marquardt, in one process.

A rank-k tensor of shape (|U|,)*n with nonnegative (uniform) or Gaussian (signed) factors is
observed, without noise, at N = 2, 4 or 8 D entries drawn uniformly (D = k (n |U| - n + 1),
its degrees of freedom; repeats removed). Each solver fits rank k from its default start with
3 restarts; a fit has *recovered* the tensor when its relative Frobenius error over the
whole tensor (computed in CP form, never densified) is below 1e-4. Reported per cell: the
recovered fraction over the seeds and the median seconds per fit, for each solver.

    python benchmarks/bench_recovery.py            # full: n in {4,5,6}, k in {2,3}, 10 seeds
    python benchmarks/bench_recovery.py --quick    # n = 4, k = 2, 2 seeds (CI)
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from tesseract_mb.cp import evaluate, random_cp, relative_error
from tesseract_mb.estimators.als import ConvergenceWarning, fit_cp_als
from tesseract_mb.estimators.lm import SuspectFitWarning, fit_cp_lm

RECOVERED = 1e-4


def planted(seed: int, n: int, u: int, k: int, ratio: float, factors: str) -> tuple[Any, ...]:
    rng = np.random.default_rng([seed, n, k, int(ratio * 10), factors == "gaussian"])
    truth = random_cp((u,) * n, k, rng=rng, nonnegative=factors == "nonneg")
    dof = k * (n * u - n + 1)
    coords = np.unique(rng.integers(0, u, size=(int(ratio * dof), n)), axis=0)
    return truth, coords, evaluate(truth, coords)


def als(coords: Any, values: Any, shape: tuple[int, ...], k: int, seed: int) -> Any:
    return fit_cp_als(coords, values, shape, k, n_restarts=3, ridge=0.0, rng=seed).cp


def lm(coords: Any, values: Any, shape: tuple[int, ...], k: int, seed: int) -> Any:
    return fit_cp_lm(coords, values, shape, k, n_restarts=3, rng=seed).cp


SOLVERS: dict[str, Callable[..., Any]] = {"als": als, "lm": lm}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="n = 4, k = 2, 2 seeds")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--actions", type=int, default=10)
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 5, 6])
    ap.add_argument("--ranks", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--ratios", type=float, nargs="+", default=[2.0, 4.0, 8.0])
    ap.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=list(SOLVERS))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.agents, args.ranks, args.ratios = 2, [4], [2], [8.0]
    rows = []
    cells = itertools.product(["nonneg", "gaussian"], args.agents, args.ranks, args.ratios)
    for factors, n, k, ratio in cells:
        shape = (args.actions,) * n
        row: dict[str, Any] = {"factors": factors, "n": n, "k": k, "ratio": ratio}
        for name in args.solvers:
            errors, seconds = [], []
            for seed in range(args.seeds):
                truth, coords, values = planted(seed, n, args.actions, k, ratio, factors)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ConvergenceWarning)
                    warnings.simplefilter("ignore", SuspectFitWarning)
                    start = time.perf_counter()
                    cp = SOLVERS[name](coords, values, shape, k, seed)
                    seconds.append(time.perf_counter() - start)
                errors.append(relative_error(cp, truth))
            row[name] = {
                "recovered": float(np.mean(np.asarray(errors) < RECOVERED)),
                "median_error": float(np.median(errors)),
                "median_seconds": float(np.median(seconds)),
            }
        row["observed"] = int(coords.shape[0])
        rows.append(row)
        if not args.json:
            cells_text = "  ".join(
                f"{name} {row[name]['recovered'] * args.seeds:>2.0f}/{args.seeds} "
                f"{row[name]['median_seconds']:>6.3f} s (err {row[name]['median_error']:.1e})"
                for name in args.solvers
            )
            print(f"{factors:>8} n={n} k={k} N={ratio:g}D ({row['observed']:>5})  {cells_text}")
    if args.json:
        print(json.dumps({"seeds": args.seeds, "actions": args.actions, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
