"""The ``import`` command: dense arrays from another toolkit as an MMDP file."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..dense import LAYOUTS
from ..mmdp import import_dense, save_mmdp
from ._options import _add_common
from ._shared import _check_output, _describe, _emit
from ._types import _action_counts, _float_in


def add_parser(sub: Any) -> None:
    """The ``import`` command's options, added to the subcommands ``sub``."""
    p = sub.add_parser(
        "import",
        help="import a dense model from another toolkit as an MMDP file",
        description="Read dense reward and transition arrays (.npy) - R[s, u_1..u_n] with "
        "P[s, u_1..u_n, s'], or mdptoolbox's P[a, s, s'] with R[s, a] and a flat joint "
        "action - convert every R(s) and P(s) to CP form exactly (the smallest rank it can "
        "certify, checked to 1e-12), and save the MMDP for 'plan', 'sample' and 'run'.",
    )
    p.add_argument("--rewards", type=Path, required=True, help="reward array (.npy)")
    p.add_argument("--transitions", type=Path, required=True, help="transition array (.npy)")
    p.add_argument(
        "--actions",
        type=_action_counts,
        default=None,
        metavar="U[,U...]",
        help="the agents' action counts, e.g. 10,10,10 (needed for the mdptoolbox layout)",
    )
    p.add_argument(
        "--layout",
        choices=LAYOUTS,
        default="auto",
        help="array layout: tensor (R[s,u..], P[s,u..,s']) or mdptoolbox (P[a,s,s'], R[s,a]) "
        "(auto: from the shapes)",
    )
    p.add_argument(
        "--gamma",
        type=_float_in(0.0, 1.0, high_open=True),
        default=0.9,
        help="discount in [0, 1) (0.9)",
    )
    p.add_argument(
        "--rescale-rewards",
        action="store_true",
        help="map rewards outside [0, 1] affinely onto [0, 1] (keeps the optimal policy)",
    )
    p.add_argument(
        "--output", "-o", type=Path, default=Path("mmdp.npz"), help="MMDP file (mmdp.npz)"
    )
    _add_common(p)
    p.set_defaults(func=_cmd_import)


def _load_array(path: Path, what: str) -> np.ndarray:
    if path.suffix != ".npy":
        raise ValueError(f"--{what} must be a .npy file (numpy.save). Got {str(path)!r}.")
    if not path.is_file():
        raise ValueError(f"The --{what} file {str(path)!r} does not exist.")
    try:
        # Memory-mapped: the size guard of import_dense reads the shape before any copy.
        return np.load(path, allow_pickle=False, mmap_mode="r")
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"--{what} {str(path)!r} is not a readable .npy array: {exc}") from exc


def _cmd_import(args: argparse.Namespace) -> int:
    _check_output(args.output, inputs=[args.rewards, args.transitions], suffixes=[".npz"])
    rewards = _load_array(args.rewards, "rewards")
    transitions = _load_array(args.transitions, "transitions")
    start = time.perf_counter()
    imp = import_dense(
        rewards,
        transitions,
        args.gamma,
        action_counts=args.actions,
        layout=args.layout,
        rescale_rewards=args.rescale_rewards,
    )
    seconds = time.perf_counter() - start
    conv = imp.conversion
    path = save_mmdp(imp.mmdp, args.output)
    k1, k2 = conv.reward_ranks, conv.transition_ranks
    if conv.certified_minimal:
        cert = "each certified minimal"
    else:
        cert = (
            f"lower bounds {conv.reward_lower_bounds.tolist()} / "
            f"{conv.transition_lower_bounds.tolist()}"
        )
    lines = [
        f"read {args.layout if args.layout != 'auto' else conv.layout} layout: rewards "
        f"{rewards.shape}, transitions {transitions.shape}",
        f"exact CP form in {seconds:.2f} s: R(s) ranks {k1.tolist()}, P(s) ranks {k2.tolist()} "
        f"({cert}); largest entry error {conv.max_error:.2g}",
    ]
    if conv.reward_scale != (0.0, 1.0):
        low, high = conv.reward_scale
        lines.append(f"rewards rescaled: r' = (r - {low:.6g}) / ({high:.6g} - {low:.6g})")
    lines.append(f"wrote {path}: {_describe(imp.mmdp)}")
    payload = {
        "command": "import",
        "seed": args.seed,
        "config": {
            "rewards": str(args.rewards),
            "transitions": str(args.transitions),
            "actions": None if args.actions is None else list(args.actions),
            "layout": args.layout,
            "gamma": args.gamma,
            "rescale_rewards": args.rescale_rewards,
        },
        "import": conv.summary(),
        "model": imp.mmdp.config(),
        "output": str(path),
        "seconds": seconds,
    }
    _emit(args, payload, "\n".join(lines))
    return 0
