"""Benchmark (a): our sparse CP-ALS against tensorly's masked ``parafac``, in one process.

Same data (a planted rank-4 tensor of shape (10,)*5 observed at 2 % of its entries), same
rank, same initial CP tensor and the same stopping rule for both: stop when one iteration
changes the fitted values at the observed entries by less than ``tol`` relative to their
norm (tensorly through its ``callback``, with its own tolerance switched off). tensorly's
masked parafac works on the dense zero-filled tensor and mask (|U|^n entries) and imputes the
unobserved entries every iteration (EM); ours touches the observed entries only.

Reported: median wall time of each over repeats, the ratio, and the final relative error
against the planted tensor (dense: 10^5 entries is fine for a benchmark).

    python benchmarks/bench_als_vs_parafac.py            # full: 5 seeds
    python benchmarks/bench_als_vs_parafac.py --quick    # one seed, smaller iteration cap
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
import tensorly as tl
from tensorly.decomposition import parafac

from tesseract_mb.cp import evaluate, make_cp, random_cp, relative_error, to_dense
from tesseract_mb.estimators.als import ConvergenceWarning, fit_cp_als


def planted(seed: int, n: int, u: int, rank: int, fraction: float):
    rng = np.random.default_rng(seed)
    truth = random_cp((u,) * n, rank, rng=rng, nonnegative=True)
    size = u**n
    m = int(round(fraction * size))
    flat = rng.choice(size, size=m, replace=False)
    coords = np.stack(np.unravel_index(flat, (u,) * n), axis=1)
    values = evaluate(truth, coords)
    init = random_cp((u,) * n, rank, rng=rng, nonnegative=True)
    return truth, coords, values, init


def run_ours(coords, values, shape, rank, init, tol, max_iter):
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = fit_cp_als(
            coords, values, shape, rank, ridge=0.0, init=init, tol=tol, max_iter=max_iter
        )
    return fit.cp, time.perf_counter() - start, fit.n_iter


def run_tensorly(coords, values, shape, rank, init, tol, max_iter):
    tensor = np.zeros(shape)
    tensor[tuple(coords.T)] = values
    mask = np.zeros(shape)
    mask[tuple(coords.T)] = 1.0
    state = {"prev": None, "iters": 0}

    def same_rule(cp, _rec_error):
        state["iters"] += 1
        pred = evaluate(make_cp(cp.weights, cp.factors), coords)
        prev, state["prev"] = state["prev"], pred
        if prev is None:
            return False
        return float(np.sum((pred - prev) ** 2)) <= tol * tol * float(np.sum(pred**2))

    start = time.perf_counter()
    cp = parafac(
        tl.tensor(tensor),
        rank,
        n_iter_max=max_iter,
        init=tl.cp_tensor.CPTensor((init.weights.copy(), [f.copy() for f in init.factors])),
        mask=tl.tensor(mask),
        tol=0,
        return_errors=True,
        callback=same_rule,
    )[0]
    return cp, time.perf_counter() - start, state["iters"] - 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one seed, at most 300 iterations")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--agents", type=int, default=5)
    ap.add_argument("--actions", type=int, default=10)
    ap.add_argument("--rank", type=int, default=4)
    ap.add_argument("--fraction", type=float, default=0.02)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--max-iter", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    seeds = 1 if args.quick else args.seeds
    max_iter = min(args.max_iter, 300) if args.quick else args.max_iter
    shape = (args.actions,) * args.agents
    rows = []
    for seed in range(seeds):
        truth, coords, values, init = planted(
            seed, args.agents, args.actions, args.rank, args.fraction
        )
        ours, t_ours, it_ours = run_ours(coords, values, shape, args.rank, init, args.tol, max_iter)
        theirs, t_tl, it_tl = run_tensorly(
            coords, values, shape, args.rank, init, args.tol, max_iter
        )
        dense_truth = to_dense(truth)
        rows.append(
            {
                "seed": seed,
                "observed": int(coords.shape[0]),
                "ours_seconds": t_ours,
                "ours_iters": it_ours,
                "ours_error": relative_error(ours, truth),
                "tensorly_seconds": t_tl,
                "tensorly_iters": it_tl,
                "tensorly_error": float(
                    np.linalg.norm(np.asarray(tl.cp_to_tensor(theirs)) - dense_truth)
                    / np.linalg.norm(dense_truth)
                ),
            }
        )
    t_ours = float(np.median([r["ours_seconds"] for r in rows]))
    t_tl = float(np.median([r["tensorly_seconds"] for r in rows]))
    summary = {
        "shape": shape,
        "rank": args.rank,
        "fraction": args.fraction,
        "tol": args.tol,
        "max_iter": max_iter,
        "median_ours_seconds": t_ours,
        "median_tensorly_seconds": t_tl,
        "speedup": t_tl / t_ours,
        "per_iteration_speedup": float(
            np.median(
                [
                    (r["tensorly_seconds"] / max(r["tensorly_iters"], 1))
                    / (r["ours_seconds"] / max(r["ours_iters"], 1))
                    for r in rows
                ]
            )
        ),
        "median_ours_error": float(np.median([r["ours_error"] for r in rows])),
        "median_tensorly_error": float(np.median([r["tensorly_error"] for r in rows])),
        "runs": rows,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(
        f"shape {shape}, rank {args.rank}, {args.fraction:.0%} observed, tol {args.tol:g}, "
        f"max_iter {max_iter}"
    )
    print(
        f"{'seed':>4} {'ours s':>8} {'iters':>6} {'ours err':>10} {'tensorly s':>11} "
        f"{'iters':>6} {'tensorly err':>13}"
    )
    for r in rows:
        print(
            f"{r['seed']:>4} {r['ours_seconds']:>8.3f} {r['ours_iters']:>6} "
            f"{r['ours_error']:>10.2e} {r['tensorly_seconds']:>11.3f} {r['tensorly_iters']:>6} "
            f"{r['tensorly_error']:>13.2e}"
        )
    print(
        f"median time to the stopping rule: ours {t_ours:.3f} s, tensorly {t_tl:.3f} s, "
        f"speed-up {t_tl / t_ours:.1f}x (per iteration {summary['per_iteration_speedup']:.1f}x)"
    )
    print(
        "(a tensorly run that reached max_iter has not met the stopping rule: its time is a "
        "lower bound)"
    )
    print(
        f"median relative error: ours {summary['median_ours_error']:.2e}, "
        f"tensorly {summary['median_tensorly_error']:.2e}"
    )


if __name__ == "__main__":
    main()
