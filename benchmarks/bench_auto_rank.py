"""Benchmark (issue 13 item 3): ranks chosen from data against a fixed rank 2.

``fit``'s default (and Algorithm 1's on environments without a judge) is ranks ``"auto"``:
each state's reward rank over 1..6 and transition components over 1..7 chosen on held-out
entries with the paired one-standard-error rule (`tesseract_mb.estimators.ranks`). This
compares it with the old default, ranks 2/2, on generated MMDPs whose truth judges both
(relative Frobenius errors of R-hat and P-hat over every entry, `model_errors`):

- ``own-data.md``: docs/own-data.md's truth and logs, made by its commands (``tesseract-mb
  generate --agents 5 --actions 10 --states 3 --seed 0`` and ``sample --samples 20000 --seed
  S``, S = 1, 2, ...; S = 1 is the page's log): true ranks 2/2 (the rank the fixed default
  guesses right), Bernoulli rewards, where the signal is weak next to the noise;
- ``bernoulli``: the same sizes and noise, another truth (``generate_mmdp(..., rng=0)``) and
  uniform-policy samples;
- ``rank 4, noise s``: n = 4, |U| = 8, |S| = 2, true ranks 4/3 (the fixed default too
  small), rewards R + s N(0, 1), 2 x 10^4 samples.

Each log is drawn with its own seed (``--seeds``); the fits use the stream of ``fit --seed
0``. Reported per case:
medians (and the largest) of both errors, the value under the truth of the greedy policy
planned on the fit as a share of the optimum (mean over states, then over logs; and the
smallest), the median seconds, and the ranks chosen.

    python benchmarks/bench_auto_rank.py            # full: 8 logs per case
    python benchmarks/bench_auto_rank.py --quick    # 1 log per case, small
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from tesseract_mb import (
    estimate_model,
    evaluate_policy,
    generate_mmdp,
    load_dataset,
    load_mmdp,
    model_errors,
    policy_iteration,
    sample_transitions,
    uniform_policy,
)
from tesseract_mb.cli import _fit_stream
from tesseract_mb.cli import main as cli_main
from tesseract_mb.estimators.als import ConvergenceWarning

CASES: dict[str, dict[str, Any]] = {
    "own-data.md": dict(shape=(5, 10, 3), ranks=(2, 2), noise="bernoulli", scale=0.0, cli=True),
    "bernoulli": dict(shape=(5, 10, 3), ranks=(2, 2), noise="bernoulli", scale=0.0),
    "rank 4, noise 0.01": dict(shape=(4, 8, 2), ranks=(4, 3), noise="gaussian", scale=0.01),
    "rank 4, noise 0.1": dict(shape=(4, 8, 2), ranks=(4, 3), noise="gaussian", scale=0.1),
}


def _cli_logs(shape: tuple[int, int, int], seeds: range, n_samples: int) -> tuple[Any, list[Any]]:
    """docs/own-data.md's truth and logs, made by its own commands (``--seed`` per log)."""
    n, u, s = shape
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        truth_file, log_file = Path(tmp, "truth.npz"), Path(tmp, "logs.npz")
        run = ["generate", "--agents", str(n), "--actions", str(u), "--states", str(s)]
        cli_main([*run, "--seed", "0", "-o", str(truth_file), "--quiet"])
        logs = []
        for seed in seeds:
            sample = ["sample", "-m", str(truth_file), "--samples", str(n_samples)]
            cli_main([*sample, "-o", str(log_file), "--seed", str(seed), "--quiet"])
            logs.append(load_dataset(log_file))
        return load_mmdp(truth_file), logs


def run_case(case: dict[str, Any], seeds: range, n_samples: int) -> dict[str, Any]:
    n, u, s = case["shape"]
    if case.get("cli"):
        truth, logs = _cli_logs(case["shape"], seeds, n_samples)
    else:
        truth = generate_mmdp(
            n, u, s, reward_rank=case["ranks"][0], transition_rank=case["ranks"][1], rng=0
        )
        policy = uniform_policy(s, n, u)
        logs = [
            sample_transitions(
                truth,
                policy,
                n_samples,
                reward_noise=case["noise"],
                noise_scale=case["scale"] or 0.1,
                rng=seed,
            )
            for seed in seeds
        ]
    optimum = policy_iteration(truth).evaluation.v
    rows: dict[str, list[tuple[float, float, float, float]]] = {"2": [], "auto": []}
    chosen: list[list[int]] = []
    for data in logs:
        for rank in (2, "auto"):
            start = time.perf_counter()
            # a fresh copy of the stream `tesseract-mb fit --seed 0` fits with, so the
            # own-data.md case's first log reproduces that page's fit
            fit = estimate_model(
                data,
                method="als",
                reward_rank=rank,
                transition_rank=rank,
                rng=_fit_stream(0, "als"),
            )
            seconds = time.perf_counter() - start
            err = model_errors(truth, fit)
            # the greedy policy planned on the fit, valued under the truth
            value = evaluate_policy(truth, policy_iteration(fit, gamma=truth.gamma).policy).v
            share = float(np.mean(value / optimum))
            rows[str(rank)].append((err.reward_relative, err.transition_relative, seconds, share))
            if rank == "auto":
                d = fit.diagnostics  # type: ignore[attr-defined]
                chosen.append(d.reward_ranks.tolist() + d.transition_ranks.tolist())
    out: dict[str, Any] = {"chosen (R ranks then P components, per log)": chosen}
    for rank, vals in rows.items():
        a = np.array(vals)
        out[rank] = {
            "R median": float(np.median(a[:, 0])),
            "R max": float(a[:, 0].max()),
            "P median": float(np.median(a[:, 1])),
            "P max": float(a[:, 1].max()),
            "seconds": float(np.median(a[:, 2])),
            "value": float(np.mean(a[:, 3])),
            "value min": float(a[:, 3].min()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one log per case, 4000 samples")
    p.add_argument("--seeds", type=int, default=8, help="logs per case (8)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = p.parse_args(argv)
    seeds = range(1, 2) if args.quick else range(1, args.seeds + 1)
    n_samples = 4000 if args.quick else 20_000
    warnings.simplefilter("ignore", ConvergenceWarning)
    results = {name: run_case(case, seeds, n_samples) for name, case in CASES.items()}
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"{len(seeds)} logs per case, {n_samples} samples each")
    print(
        "| case | ranks | R-hat rel. error, median (max) | P-hat rel. error, median (max) "
        "| plan's value / optimum, mean (min) | s per fit |"
    )
    print("|---|---|---|---|---|---|")
    for name, res in results.items():
        for rank in ("2", "auto"):
            r = res[rank]
            print(
                f"| {name} | {rank} | {r['R median']:.4f} ({r['R max']:.4f}) | "
                f"{r['P median']:.4f} ({r['P max']:.4f}) | {r['value']:.3f} ({r['value min']:.3f}) "
                f"| {r['seconds']:.2f} |"
            )
    for name, res in results.items():
        print(f"{name}: auto chose {res['chosen (R ranks then P components, per log)']}")
    # Sanity, so the quick run in CI can fail: every error finite, auto's ranks in range.
    for res in results.values():
        for rank in ("2", "auto"):
            assert all(np.isfinite(v) for v in res[rank].values())
        assert all(
            1 <= k <= 7 for ks in res["chosen (R ranks then P components, per log)"] for k in ks
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
