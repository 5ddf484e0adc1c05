"""The ``generate`` command: a random MMDP (or tensor game) saved to .npz."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..mmdp import save_mmdp
from ._options import _add_common, _add_model_options
from ._shared import _describe, _emit, _make_model, _model_config, _streams


def add_parser(sub: Any) -> None:
    """The ``generate`` command's options, added to the subcommands ``sub``."""
    p = sub.add_parser(
        "generate",
        help="generate an MMDP and save it to .npz",
        description="Generate a random MMDP with low-rank rewards and transitions "
        "(or a tensor game) and save it to an .npz file.",
    )
    _add_model_options(p)
    p.add_argument(
        "--output",
        "-o",
        type=Path,
        default=Path("mmdp.npz"),
        help="where to write the MMDP (mmdp.npz)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_generate)


def _cmd_generate(args: argparse.Namespace) -> int:
    (rng,) = _streams(args.seed, 1)
    mmdp = _make_model(args, rng)
    path = save_mmdp(mmdp, args.output)
    payload = {
        "command": "generate",
        "seed": args.seed,
        "config": _model_config(args),
        "model": mmdp.config(),
        "output": str(path),
    }
    _emit(args, payload, f"wrote {path}: {_describe(mmdp)}")
    return 0
