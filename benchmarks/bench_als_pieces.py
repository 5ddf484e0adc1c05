"""Benchmark (issue 17): CP-ALS on pieces against the same problem swept uncut.

``fit_cp_als_cv`` of R-hat-like (scalar, rank 2) and P-hat-like (|S| = 5 simplex rows, one
free component) values on m distinct joint actions of an n = 6, |U| = 10 action space, as
``fit`` fits one state of ``bench_fit_scale.py``: once cut into pieces of ``PIECE_ROWS``
observations (the default) and once as one piece (``PIECE_ROWS`` above m), in the same
process. Reports the median seconds, the ``tracemalloc`` peak per entry, and the largest
relative difference of the fitted values at the observed entries.

    python benchmarks/bench_als_pieces.py              # m = 9e5, 3 repeats
    python benchmarks/bench_als_pieces.py --quick      # m = 2e4, pieces of 4096 (CI)
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import tracemalloc
import warnings
from typing import Any

import numpy as np

import tesseract_mb.estimators._als_problem as problem
from tesseract_mb.cp import evaluate, evaluate_fibers
from tesseract_mb.estimators.als import fit_cp_als_cv

SHAPE = (10,) * 6


def make_problem(m: int, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    codes = np.sort(rng.choice(10**6, size=m, replace=False))
    coords = np.stack(np.unravel_index(codes, SHAPE), axis=1).astype(np.int64)
    counts = rng.integers(1, 4, size=m).astype(float)
    factors = [rng.uniform(0.2, 1.0, (10, 2)) for _ in SHAPE]
    reward = np.prod([f[coords[:, i]] for i, f in enumerate(factors)], axis=0).sum(axis=1)
    reward = reward / reward.std() + 0.3 * rng.standard_normal(m)
    base = rng.dirichlet(np.ones(5), size=10)[coords[:, 0]]
    nxt = 0.7 * base + 0.3 * rng.dirichlet(np.ones(5), size=m)
    return {"coords": coords, "counts": counts, "reward": reward, "next": nxt}


def fit(pb: dict[str, Any], target: str) -> Any:
    simplex = target == "next"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_cp_als_cv(
            pb["coords"], pb[target], SHAPE, 1 if simplex else 2, counts=pb["counts"],
            simplex_rows=simplex, rng=0,
        )  # fmt: skip


def fitted(cv: Any, pb: dict[str, Any], target: str) -> np.ndarray:
    if target == "next":
        return evaluate_fibers(cv.cp, pb["coords"], mode=-1)
    return evaluate(cv.cp, pb["coords"])


def run(pb: dict[str, Any], piece_rows: int, repeats: int) -> dict[str, Any]:
    problem.PIECE_ROWS = piece_rows
    m = pb["coords"].shape[0]
    out: dict[str, Any] = {"piece_rows": piece_rows, "pieces": -(-m // piece_rows)}
    for target in ("reward", "next"):
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            cv = fit(pb, target)
            seconds.append(time.perf_counter() - start)
        tracemalloc.start()
        fit(pb, target)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        out[target] = {
            "seconds": statistics.median(seconds),
            "peak_bytes_per_entry": peak / m,
            "ridge": cv.ridge,
            "values": fitted(cv, pb, target),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="m = 2e4, pieces of 4096")
    ap.add_argument("--entries", type=float, default=9e5, help="distinct joint actions m")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    m = 20_000 if args.quick else int(args.entries)
    rows = 4096 if args.quick else problem.PIECE_ROWS
    repeats = 1 if args.quick else args.repeats
    pb = make_problem(m, seed=0)
    cut = run(pb, rows, repeats)
    whole = run(pb, m + 1, repeats)
    report: dict[str, Any] = {"entries": m, "piece_rows": rows, "pieces": cut["pieces"]}
    for target in ("reward", "next"):
        a, b = cut[target], whole[target]
        diff = np.abs(a["values"] - b["values"]).max() / np.abs(b["values"]).max()
        report[target] = {
            "seconds": [a["seconds"], b["seconds"]],
            "time_ratio": a["seconds"] / b["seconds"],
            "peak_bytes_per_entry": [a["peak_bytes_per_entry"], b["peak_bytes_per_entry"]],
            "memory_ratio": a["peak_bytes_per_entry"] / b["peak_bytes_per_entry"],
            "same_ridge": a["ridge"] == b["ridge"],
            "relative_difference": float(diff),
        }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"m = {m} entries, n = 6, |U| = 10; pieces of {rows} rows ({cut['pieces']}) "
          "against one piece, median of", repeats)  # fmt: skip
    for target, label in (("reward", "R-hat (rank 2)"), ("next", "P-hat (|S| = 5)")):
        r = report[target]
        print(
            f"{label:16s} seconds {r['seconds'][0]:.2f} / {r['seconds'][1]:.2f} "
            f"({r['time_ratio']:.2f}x); peak bytes per entry {r['peak_bytes_per_entry'][0]:.0f}"
            f" / {r['peak_bytes_per_entry'][1]:.0f} ({r['memory_ratio']:.2f}x); same ridge: "
            f"{r['same_ridge']}; relative difference {r['relative_difference']:.1e}"
        )


if __name__ == "__main__":
    main()
