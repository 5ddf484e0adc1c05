"""The ``experiment`` command: an experiment sweep and its figure."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from ..experiments import EXPERIMENTS, run_experiment
from ._options import _add_common
from ._shared import _emit, _progress
from ._types import _int_at_least


def add_parser(sub: Any) -> None:
    """The ``experiment`` command's options, added to the subcommands ``sub``."""
    p = sub.add_parser(
        "experiment",
        help="run an experiment sweep and draw its figure (CSV + PNG + SVG)",
        description="Run one experiment: a grid of configurations x seeds on Dask (a local "
        "cluster by default), rows appended to NAME.csv as runs finish (an interrupted sweep "
        "resumes without redoing finished runs), then the figure as NAME.png and NAME.svg. "
        "The same --seed gives the same files, bit for bit.",
    )
    p.add_argument("name", choices=EXPERIMENTS, help="which experiment")
    p.add_argument(
        "--quick", action="store_true", help="small grid, few seeds (CI); files NAME-quick.*"
    )
    p.add_argument(
        "--output-dir",
        "-o",
        type=Path,
        default=Path("experiments/results"),
        help="where NAME.csv, NAME.png and NAME.svg go (experiments/results); created if its "
        "parent exists",
    )
    p.add_argument(
        "--parents",
        action="store_true",
        help="also create the output directory's missing parents (default: an error naming "
        "the first one missing)",
    )
    p.add_argument(
        "--seeds",
        type=_int_at_least(1),
        default=None,
        help="instances per configuration (at most 100)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="address of an existing Dask scheduler (default: start a local cluster)",
    )
    p.add_argument(
        "--workers", type=_int_at_least(1), default=2, help="workers of the local cluster (2)"
    )
    p.add_argument("--in-process", action="store_true", help="run in this process, without Dask")
    _add_common(p)
    p.set_defaults(func=_cmd_experiment)


def _cmd_experiment(args: argparse.Namespace) -> int:
    if args.scheduler is not None and args.in_process:
        raise ValueError("--scheduler and --in-process exclude each other.")
    t0 = time.perf_counter()
    res = run_experiment(
        args.name,
        output_dir=args.output_dir,
        quick=args.quick,
        seeds=args.seeds,
        root_seed=args.seed,
        scheduler=args.scheduler,
        workers=args.workers,
        in_process=args.in_process,
        progress=_progress(args),
        parents=args.parents,
    )
    seconds = time.perf_counter() - t0
    payload = {
        "command": "experiment",
        "seed": args.seed,
        "config": {"name": args.name, "quick": args.quick, "seeds": args.seeds},
        "csv": str(res.csv),
        "figures": [str(p) for p in res.figures],
        "rows": len(res.sweep.rows),
        "ran": res.sweep.ran,
        "skipped": res.sweep.skipped,
        "seconds": seconds,
    }
    text = "\n".join(
        [
            f"{args.name}: {len(res.sweep.rows)} rows ({res.sweep.ran} run, "
            f"{res.sweep.skipped} already done) in {seconds:.1f} s",
            f"  data:   {res.csv}",
            *(f"  figure: {p}" for p in res.figures),
        ]
    )
    _emit(args, payload, text)
    return 0
