"""Benchmark (issue 17): ``fit`` of Parquet logs in memory, streamed in chunks, and on Dask.

A generated n = 6, |U| = 10, |S| = 5 MMDP (``generate_mmdp(6, 10, 5, rng=0)``: rank-2
rewards, two-component mixture transitions), sampled under the uniform policy and written
to one Parquet file per N (row groups of ``--row-group`` rows, the toolkit's own columns,
`write_transitions`). Each mode runs the command itself in a fresh interpreter,

    tesseract-mb fit --data logN.parquet -o model.npz --method M --reward-rank 2
        --transition-rank 2 --json --quiet  (+ the mode's options)

- ``in-memory``: ``--chunk-rows N``, the whole log converted and grouped as one chunk (the
  path a log read whole takes: one chunk is the in-memory case);
- ``streaming``: ``--chunk-rows C`` (``--stream-rows``, default 200000);
- ``dask``: ``--workers 2``, a local cluster of 2 worker threads in the command's process,
  runs of consecutive row groups, two per worker.

Reported per (N, mode): wall seconds of the command; seconds and rows per second of reading
the log (``grouping_seconds`` of the command's JSON: opening the files, the pass over the
state and action columns that infers |S| and |U_i|, which the benchmark does not give, and
the pass that reads, splits and groups the log, and handing freed memory back; for Dask
also starting the cluster); seconds
of the fits (the held-out fit, the merge of the parts and the refit on all rows); the peak
resident set of the process tree (RSS summed over it, sampled every 50 ms); the distinct
(state, joint action) pairs; and the largest relative difference ||a - b|| / ||b|| over the
arrays of the saved model against the first mode's (the in-memory one by default;
bit-identical models give 0, a NaN where the other has a number gives inf). The log-log
slope of the pass seconds against N and the peak memory ratio from the smallest to the
largest N are printed with the targets.

    python benchmarks/bench_fit_scale.py                  # N = 1e6, 1e7, 2e7 (about 35 min)
    python benchmarks/bench_fit_scale.py --quick          # N = 1e5, 2e5 (CI)
    python benchmarks/bench_fit_scale.py --method tabular # the pass without the ALS fits

Memory: a streamed fit holds one chunk plus the grouped sums, whose size is the number of
distinct (s, u) pairs seen (at most |S| * |U|^n = 5 x 10^6 here), not N.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

FULL_N = (1_000_000, 10_000_000, 20_000_000)
QUICK_N = (100_000, 200_000)
MODES = ("in-memory", "streaming", "dask")
TARGET_MEMORY_RATIO = 1.2
TARGET_MEMORY_BYTES = 2**30
TARGET_SLOPE = 1.1
TARGET_STREAM_RATIO = 1.5
PIECE = 1_000_000  # rows sampled and written at a time


def write_log(path: Path, n_rows: int, row_group: int, seed: int) -> None:
    """N transitions of the benchmark MMDP in row groups of ``row_group`` rows, written a
    piece at a time (never the whole log in memory); the episode ids continue across pieces."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    import tesseract_mb as tm

    mmdp = tm.generate_mmdp(6, 10, 5, rng=0)
    policy = tm.uniform_policy(5, 6, 10)
    streams = np.random.default_rng(seed).spawn(-(-n_rows // PIECE))
    tmp = path.with_suffix(".part")
    writer = None
    episodes = 0
    with contextlib.ExitStack() as stack:
        scratch = stack.enter_context(tempfile.TemporaryDirectory())
        for i, stream in enumerate(streams):
            rows = min(PIECE, n_rows - i * PIECE)
            piece = tm.sample_transitions(mmdp, policy, rows, rng=stream)
            f = tm.write_transitions(piece, Path(scratch) / "piece.parquet")
            table = pq.read_table(f)
            ep = table.column("episode").to_numpy() + episodes
            episodes = int(ep.max()) + 1
            table = table.set_column(
                table.schema.get_field_index("episode"), "episode", pa.array(ep)
            )
            if writer is None:
                writer = stack.enter_context(pq.ParquetWriter(tmp, table.schema))
            writer.write_table(table, row_group_size=row_group)
    tmp.replace(path)


class PeakRSS:
    """The peak over time of the RSS summed over a process and its descendants."""

    def __init__(self, pid: int, every: float = 0.05) -> None:
        self.root = psutil.Process(pid)
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(every,), daemon=True)
        self._thread.start()

    def _run(self, every: float) -> None:
        while not self._stop.is_set():
            try:
                procs = [self.root, *self.root.children(recursive=True)]
            except psutil.Error:
                return
            total = 0
            for p in procs:
                with contextlib.suppress(psutil.Error):  # a process that just ended
                    total += p.memory_info().rss
            self.peak = max(self.peak, total)
            self._stop.wait(every)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return self.peak


def run_fit(log: Path, out: Path, mode: str, n_rows: int, args: argparse.Namespace) -> dict:
    """One ``fit`` of ``log`` in ``mode``: the command's JSON plus wall seconds and peak RSS."""
    extra = {
        "in-memory": ["--chunk-rows", str(n_rows)],
        "streaming": ["--chunk-rows", str(args.stream_rows)],
        "dask": ["--workers", "2"],
    }[mode]
    ranks = [] if args.method == "tabular" else ["--reward-rank", "2", "--transition-rank", "2"]
    cmd = [
        sys.executable, "-m", "tesseract_mb.cli", "fit", "--data", str(log), "-o", str(out),
        "--method", args.method, *ranks, "--json", "--quiet", "--seed", str(args.seed), *extra,
    ]  # fmt: skip
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    meter = PeakRSS(proc.pid)
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - start
    peak = meter.stop()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{stderr}")
    rep = json.loads(stdout)
    fits = sum(m["fit_seconds"] for m in rep["heldout"]["metrics"]) + rep["seconds"]
    return {
        "n": n_rows,
        "mode": mode,
        "wall_seconds": wall,
        "pass_seconds": rep["data"]["grouping_seconds"],
        "rows_per_second": rep["data"]["rows_per_second"],
        "fit_seconds": fits,
        "peak_rss": peak,
        "chunks": rep["data"]["chunks"],
        "distinct_pairs": rep["data"]["distinct_pairs"],
        "model": str(out),
    }


def model_difference(a: str, b: str) -> float:
    """The largest ||x - y|| / ||y|| over the numeric arrays of two saved models."""
    with np.load(a, allow_pickle=False) as fa, np.load(b, allow_pickle=False) as fb:
        if set(fa.files) != set(fb.files):
            return float("inf")
        worst = 0.0
        for key in fa.files:
            x, y = fa[key], fb[key]
            if x.dtype.kind not in "biuf":
                continue
            if x.shape != y.shape:
                return float("inf")
            x, y = x.astype(float), y.astype(float)
            if not np.array_equal(np.isnan(x), np.isnan(y)):
                return float("inf")
            same = (x == y) | (np.isnan(x) & np.isnan(y))  # equal infinities and NaNs: 0
            scale = float(np.linalg.norm(np.where(np.isfinite(y), y, 0.0)))
            with np.errstate(invalid="ignore"):  # inf - inf, masked by ``same``
                diff = float(np.linalg.norm(np.where(same, 0.0, x - y)))
            worst = max(worst, diff / scale if scale > 0 else diff)
        return worst


def slope(ns: list[int], seconds: list[float]) -> float:
    return float(np.polyfit(np.log(ns), np.log(seconds), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 1e5, 2e5 (row groups of 2e4)")
    ap.add_argument("--sizes", type=int, nargs="+", help="N values (default: 1e6 1e7 2e7)")
    ap.add_argument("--method", default="als", help="fit's --method (default als, ranks 2/2)")
    ap.add_argument("--row-group", type=int, help="Parquet row group (default 1e6; quick 2e4)")
    ap.add_argument("--stream-rows", type=int, help="streaming --chunk-rows (2e5; quick 2e4)")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--dir", type=Path, help="keep the logs here (reused when present)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sizes = args.sizes or (QUICK_N if args.quick else FULL_N)
    args.row_group = args.row_group or (20_000 if args.quick else 1_000_000)
    if PIECE % args.row_group:
        ap.error(f"--row-group must divide {PIECE} (the rows sampled and written at a time)")
    args.stream_rows = args.stream_rows or (20_000 if args.quick else 200_000)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory() as scratch:
        where = args.dir or Path(scratch)
        where.mkdir(parents=True, exist_ok=True)
        rows: list[dict[str, Any]] = []
        for n in sizes:
            log = where / f"log{n}_rg{args.row_group}_seed{args.seed}.parquet"
            if not log.exists():
                start = time.perf_counter()
                write_log(log, n, args.row_group, args.seed)
                print(f"wrote {log} ({time.perf_counter() - start:.0f} s)", file=sys.stderr)
            first = None
            for mode in args.modes:
                out = Path(scratch) / f"model_{n}_{mode}.npz"
                row = run_fit(log, out, mode, n, args)
                first = first or row["model"]
                row["relative_difference"] = model_difference(row["model"], first)
                rows.append(row)
                print(
                    f"N={n} {mode}: {row['wall_seconds']:.1f} s, peak "
                    f"{row['peak_rss'] / 2**20:.0f} MiB",
                    file=sys.stderr,
                )
        report(rows, args, sizes)


def report(rows: list[dict[str, Any]], args: argparse.Namespace, sizes: Any) -> None:
    summary: dict[str, Any] = {"rows": rows, "method": args.method, "seed": args.seed}
    stream = [r for r in rows if r["mode"] == "streaming"]
    if len(stream) >= 2:
        summary["pass_slope"] = slope([r["n"] for r in stream], [r["pass_seconds"] for r in stream])
        summary["memory_ratio"] = stream[-1]["peak_rss"] / stream[0]["peak_rss"]
    by = {(r["n"], r["mode"]): r for r in rows}
    small, big = sizes[0], sizes[-1]
    if (small, "in-memory") in by and (small, "streaming") in by:
        summary["stream_over_memory"] = (
            by[small, "streaming"]["wall_seconds"] / by[small, "in-memory"]["wall_seconds"]
        )
    if (big, "dask") in by and (big, "streaming") in by:
        summary["dask_over_stream"] = (
            by[big, "dask"]["wall_seconds"] / by[big, "streaming"]["wall_seconds"]
        )
    if args.json:
        print(json.dumps(summary, indent=2))
        return
    ranks = " --reward-rank 2 --transition-rank 2" * (args.method != "tabular")
    print(
        f"fit --method {args.method}{ranks}"
        f" of n = 6, |U| = 10, |S| = 5 logs (uniform behaviour, seed {args.seed}); row groups of "
        f"{args.row_group}; streaming --chunk-rows {args.stream_rows}; dask --workers 2"
    )
    print(
        f"{'N':>9} {'mode':<10} {'wall s':>8} {'pass s':>7} {'rows/s':>9} {'fits s':>7} "
        f"{'peak MiB':>9} {'chunks':>6} {'(s,u) pairs':>11} {'rel. diff':>9}"
    )
    for r in rows:
        print(
            f"{r['n']:>9} {r['mode']:<10} {r['wall_seconds']:>8.1f} {r['pass_seconds']:>7.2f} "
            f"{r['rows_per_second']:>9.3g} {r['fit_seconds']:>7.1f} "
            f"{r['peak_rss'] / 2**20:>9.0f} {r['chunks']:>6} {r['distinct_pairs']:>11} "
            f"{r['relative_difference']:>9.1e}"
        )
    if "pass_slope" in summary:
        print(
            f"streaming: log-log slope of the pass seconds against N {summary['pass_slope']:.2f} "
            f"(target <= {TARGET_SLOPE:g}); peak memory {sizes[-1]:g} / {sizes[0]:g} rows: "
            f"{summary['memory_ratio']:.2f}x (target <= {TARGET_MEMORY_RATIO:g}x, "
            f"< {TARGET_MEMORY_BYTES / 2**20:.0f} MiB)"
        )
    if "stream_over_memory" in summary:
        print(
            f"streaming / in-memory wall time at N = {small}: "
            f"{summary['stream_over_memory']:.2f}x (target <= {TARGET_STREAM_RATIO:g}x)"
        )
    if "dask_over_stream" in summary:
        print(
            f"dask (2 workers) / streaming wall time at N = {big}: "
            f"{summary['dask_over_stream']:.2f}x (target <= 1)"
        )
    worst = max(r["relative_difference"] for r in rows)
    print(f"largest relative difference of a saved model from the {args.modes[0]} one: {worst:.1e}")


if __name__ == "__main__":
    main()
