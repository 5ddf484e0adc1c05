"""The ``sample`` command: transitions from a saved MMDP, saved as a dataset or a log."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..logs import transition_format, write_transitions
from ..mmdp import load_mmdp
from ._options import _add_common, _add_sample_options
from ._shared import _check_output, _emit, _sample, _sample_config, _streams


def add_parser(sub: Any) -> None:
    """The ``sample`` command's options, added to the subcommands ``sub``."""
    p = sub.add_parser(
        "sample",
        help="sample transitions from a saved MMDP",
        description="Sample transitions from a saved MMDP under a factorised "
        "behaviour policy and save them: an .npz dataset, or a CSV / Parquet log (by the "
        "suffix of --output) with the columns 'fit' reads.",
    )
    p.add_argument("--model", "-m", type=Path, required=True, help="MMDP file from 'generate'")
    _add_sample_options(p, default_samples=10_000)
    p.add_argument(
        "--output",
        "-o",
        type=Path,
        default=Path("dataset.npz"),
        help="where to write the dataset: .npz, .csv or .parquet (dataset.npz)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_sample)


def _cmd_sample(args: argparse.Namespace) -> int:
    transition_format(args.output)  # a known suffix, before any work
    _check_output(args.output, inputs=[args.model])
    mmdp = load_mmdp(args.model)
    (rng,) = _streams(args.seed, 1)
    data = _sample(args, mmdp, rng)
    path = write_transitions(data, args.output)
    payload = {
        "command": "sample",
        "seed": args.seed,
        "model_file": str(args.model),
        "model": mmdp.config(),
        "config": _sample_config(args),
        "output": str(path),
        "state_counts": data.state_counts().tolist(),
    }
    _emit(args, payload, f"wrote {path}: {data.n_samples} transitions from {args.model}")
    return 0
