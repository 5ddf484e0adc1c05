"""Benchmark (issue 13): ALS estimation time against the tabular baseline and against N.

The n = 10 job is ``tesseract-mb estimate --agents 10 --actions 10 --states 3 --samples
200000`` (10^10 joint actions; rank-2 rewards, two-component mixture transitions, uniform
behaviour, Bernoulli rewards, seed 0). It runs in this process through the command itself
(``--json``), so data, random streams, errors and seconds are exactly the command's; a
method's seconds are its fit plus the error evaluation against the true model, as the
command's table reports them. The tabular estimate of the same run is the baseline. The
command fits the states on ``--jobs`` threads, by default the cores available (2 on the
machines of these measurements); the job is also run with ``--jobs 1`` (the same fits).

Reported: median seconds of tabular and ALS over the repeats, their ratio, both methods'
relative reward and transition errors, ALS seconds against N (2.5e4 to 1e6, the job
otherwise unchanged) with the fitted log-log slope (seconds ~ N^slope), and the wall time of
the whole command (every method, a fresh interpreter) at the job's N.

    python benchmarks/bench_estimate_scale.py            # full: 3 repeats, N up to 1e6
    python benchmarks/bench_estimate_scale.py --quick    # the job at N = 5e4; N = 2.5e4, 5e4
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
import time
from typing import Any

import numpy as np

from tesseract_mb._parallel import available_cores
from tesseract_mb.cli import main as cli_main

FULL_N = (25_000, 50_000, 100_000, 200_000, 500_000, 1_000_000)
QUICK_N = (25_000, 50_000)
TARGET_RATIO = 10.0
TARGET_SLOPE = 1.1
TARGET_COMMAND_SECONDS = 10.0


def job_args(samples: int, seed: int) -> list[str]:
    return [
        "estimate",
        "--agents",
        "10",
        "--actions",
        "10",
        "--states",
        "3",
        "--samples",
        str(samples),
        "--seed",
        str(seed),
        "--quiet",
    ]


def estimate(
    samples: int, seed: int, methods: str = "tabular,als", jobs: int | None = None
) -> dict[str, dict[str, Any]]:
    """One in-process run of the job (``--jobs``: the command's default, the cores, if
    None); its JSON rows by method."""
    out = io.StringIO()
    threads = [] if jobs is None else ["--jobs", str(jobs)]
    with contextlib.redirect_stdout(out):
        status = cli_main([*job_args(samples, seed), "--method", methods, "--json", *threads])
    if status != 0:
        raise RuntimeError(f"tesseract-mb estimate exited with status {status}")
    return {row["method"]: row for row in json.loads(out.getvalue())["results"]}


def repeated(samples: int, seed: int, repeats: int, jobs: int | None = None) -> dict[str, Any]:
    """Median seconds of tabular and ALS over ``repeats`` runs; errors (the same every run)."""
    runs = [estimate(samples, seed, jobs=jobs) for _ in range(repeats)]
    row: dict[str, Any] = {"samples": samples}
    for method in ("tabular", "als"):
        row[f"{method}_seconds"] = float(np.median([r[method]["seconds"] for r in runs]))
        row[f"{method}_all_seconds"] = [r[method]["seconds"] for r in runs]
        row[f"{method}_reward_relative"] = runs[0][method]["reward_relative"]
        row[f"{method}_transition_relative"] = runs[0][method]["transition_relative"]
    row["ratio"] = row["als_seconds"] / row["tabular_seconds"]
    return row


def whole_command(samples: int, seed: int) -> float:
    """Wall time of the whole command (every method) in a fresh interpreter."""
    code = "import sys; from tesseract_mb.cli import main; sys.exit(main(sys.argv[1:]))"
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", code, *job_args(samples, seed)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return time.perf_counter() - start


def slope(rows: list[dict[str, Any]]) -> float:
    n = np.log([r["samples"] for r in rows])
    t = np.log([r["als_seconds"] for r in rows])
    return float(np.polyfit(n, t, 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the job at N = 5e4, N in {2.5e4, 5e4}")
    ap.add_argument("--repeats", type=int, default=3, help="runs per N (median; quick: 1)")
    ap.add_argument("--samples", type=int, default=200_000, help="N of the job (quick: 5e4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-command", action="store_true", help="skip the whole-command run")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    repeats = 1 if args.quick else args.repeats
    job_n = 50_000 if args.quick else args.samples
    grid = QUICK_N if args.quick else FULL_N

    job = repeated(job_n, args.seed, repeats)
    single = repeated(job_n, args.seed, repeats, jobs=1)
    scale = [job if n == job_n else repeated(n, args.seed, repeats) for n in grid]
    summary: dict[str, Any] = {
        "job": job,
        "job_one_thread": single,
        "cores": available_cores(),
        "scale": scale,
        "slope": slope(scale),
        "command_seconds": None if args.no_command else whole_command(job_n, args.seed),
        "repeats": repeats,
        "seed": args.seed,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    print(
        f"n = 10 job: 10 agents x 10 actions, 3 states, N = {job_n}, seed {args.seed}; "
        f"median of {repeats} run(s); seconds = fit + error evaluation, as the command reports; "
        f"--jobs {summary['cores']} (the default: the cores available)"
    )
    print(f"{'method':<8} {'seconds':>8} {'reward rel':>11} {'transition rel':>15}")
    for method in ("tabular", "als"):
        print(
            f"{method:<8} {job[f'{method}_seconds']:>8.2f} "
            f"{job[f'{method}_reward_relative']:>11.4f} "
            f"{job[f'{method}_transition_relative']:>15.4f}"
        )
    print(f"ALS / tabular: {job['ratio']:.1f}x (target <= {TARGET_RATIO:g}x)")
    print(
        f"with --jobs 1: ALS {single['als_seconds']:.2f} s, tabular "
        f"{single['tabular_seconds']:.2f} s, {single['ratio']:.1f}x (the same fits: errors "
        f"{single['als_reward_relative']:.4f} / {single['als_transition_relative']:.4f})"
    )
    if summary["command_seconds"] is not None:
        print(
            f"whole command (every method, fresh interpreter): "
            f"{summary['command_seconds']:.1f} s (target < {TARGET_COMMAND_SECONDS:g} s)"
        )
    print()
    print(
        f"ALS seconds against N (the job otherwise unchanged, --jobs {summary['cores']}), "
        f"median of {repeats} run(s)"
    )
    print(
        f"{'N':>9} {'ALS s':>8} {'tabular s':>10} {'ratio':>6} {'ALS reward':>11} "
        f"{'ALS transition':>15}"
    )
    for r in scale:
        print(
            f"{r['samples']:>9} {r['als_seconds']:>8.2f} {r['tabular_seconds']:>10.2f} "
            f"{r['ratio']:>6.1f} {r['als_reward_relative']:>11.4f} "
            f"{r['als_transition_relative']:>15.4f}"
        )
    print(
        f"log-log slope of ALS seconds against N: {summary['slope']:.2f} "
        f"(target <= {TARGET_SLOPE:g})"
    )


if __name__ == "__main__":
    main()
