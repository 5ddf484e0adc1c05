"""Benchmark (issue 17): CP-ALS of a large problem paged to files against the same fit in memory.

``fit_cp_als_cv`` of the R-hat-like and P-hat-like problems of ``bench_als_pieces.py``
(m distinct joint actions of an n = 6, |U| = 10 space), once inside ``paged_fits`` (the
arrays of every piece past the first `RESIDENT_PIECES` on files, their pages handed back
after each pass, as ``fit`` runs its fits) and once in memory. Each fit runs in a fresh
interpreter whose resident set is sampled every 5 ms: reported is what the fit adds to it
(peak minus the resident set before the fit, which holds the problem's input arrays),
the seconds (median of ``--repeats`` runs), and whether the fitted tensors are equal to
the last bit.

    python benchmarks/bench_paged_fits.py              # m = 9e5, 3 repeats
    python benchmarks/bench_paged_fits.py --quick      # m = 3e4, pieces of 4096 (CI)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from tesseract_mb.estimators._als_problem import PIECE_ROWS

HERE = Path(__file__).resolve().parent


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def child(m: int, target: str, paged: bool, piece_rows: int, out: str) -> None:
    """One fit in this process: its added peak resident set, seconds and fitted tensor."""
    sys.path.insert(0, str(HERE))
    from bench_als_pieces import fit, make_problem

    import tesseract_mb.estimators._als_problem as problem
    from tesseract_mb.estimators.als import paged_fits

    problem.PIECE_ROWS = piece_rows
    pb = make_problem(m, seed=0)
    peak, done = [0.0], threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], _rss_mib())
            time.sleep(0.005)

    before = _rss_mib()
    meter = threading.Thread(target=sample, daemon=True)
    meter.start()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        if paged:
            with paged_fits(scratch):
                cv = fit(pb, target)
        else:
            cv = fit(pb, target)
    seconds = time.perf_counter() - start
    done.set()
    meter.join()
    arrays = {f"f{i}": f for i, f in enumerate(cv.cp.factors)}
    np.savez(out, weights=cv.cp.weights, **arrays)
    print(json.dumps({"added_mib": max(peak[0], _rss_mib()) - before, "seconds": seconds}))


def run(m: int, target: str, paged: bool, piece_rows: int, scratch: Path) -> dict[str, Any]:
    out = scratch / f"{target}-{int(paged)}.npz"
    cmd = [sys.executable, __file__, "--child", str(m), target, str(int(paged)),
           str(piece_rows), str(out)]  # fmt: skip
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1"))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    row = json.loads(res.stdout.strip().splitlines()[-1])
    with np.load(out) as z:
        row["tensor"] = [z[k] for k in sorted(z.files)]
    return row


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        m, target, paged, rows, out = sys.argv[2:7]
        child(int(m), target, paged == "1", int(rows), out)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="m = 3e4, pieces of 4096")
    ap.add_argument("--entries", type=float, default=9e5, help="distinct joint actions m")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--piece-rows", type=int, help="PIECE_ROWS (default the library's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    m = 30_000 if args.quick else int(args.entries)
    rows = args.piece_rows or (4096 if args.quick else PIECE_ROWS)
    repeats = 1 if args.quick else args.repeats
    report: dict[str, Any] = {"entries": m, "piece_rows": rows, "pieces": -(-m // rows)}
    with tempfile.TemporaryDirectory() as scratch:
        for target in ("reward", "next"):
            runs = {p: [run(m, target, p, rows, Path(scratch)) for _ in range(repeats)]
                    for p in (True, False)}  # fmt: skip
            paged, held = runs[True], runs[False]
            same = all(
                np.array_equal(a, b)
                for r in paged
                for a, b in zip(r["tensor"], held[0]["tensor"], strict=True)
            )
            mib = [statistics.median(r["added_mib"] for r in runs[p]) for p in (True, False)]
            sec = [statistics.median(r["seconds"] for r in runs[p]) for p in (True, False)]
            report[target] = {
                "added_mib": mib,
                "memory_ratio": mib[0] / mib[1],
                "seconds": sec,
                "time_ratio": sec[0] / sec[1],
                "bit_identical": same,
            }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"m = {m} entries, n = 6, |U| = 10, pieces of {rows} rows ({report['pieces']}); "
          f"paged (paged_fits) against in memory, median of {repeats}")  # fmt: skip
    for target, label in (("reward", "R-hat (rank 2)"), ("next", "P-hat (|S| = 5)")):
        r = report[target]
        print(
            f"{label:16s} fit adds {r['added_mib'][0]:.0f} / {r['added_mib'][1]:.0f} MiB "
            f"({r['memory_ratio']:.2f}x); seconds {r['seconds'][0]:.2f} / {r['seconds'][1]:.2f} "
            f"({r['time_ratio']:.2f}x); same tensor to the last bit: {r['bit_identical']}"
        )
    if not all(report[t]["bit_identical"] for t in ("reward", "next")):
        raise SystemExit("paged and in-memory fits differ")


if __name__ == "__main__":
    main()
