"""Option groups that several commands take, each declared once; estimator options read back."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

from ..estimators.model import MAX_JOBS
from ..estimators.registry import ESTIMATORS, get_estimator
from ..mmdp import GENERATOR_STRUCTURES
from ..sampling import REWARD_NOISES
from ._types import _action_counts, _float_in, _int_at_least, _int_in, _option_type, _rank_or_auto


def _add_estimator_options(g: Any) -> None:
    """Every registered estimator's own options, each flag once (shared options included),
    and ``--jobs``."""
    threaded = [e.name for e in ESTIMATORS.values() if e.threads]
    g.add_argument(
        "--jobs",
        type=_int_in(1, MAX_JOBS),
        default=None,
        help=f"[{', '.join(threaded)}] threads fitting the states side by side; the model is "
        "the same for every value (default: the cores available to the process)",
    )
    seen: set[str] = set()
    for est in ESTIMATORS.values():
        for opt in est.options:
            if opt.flag in seen:
                continue
            seen.add(opt.flag)
            users = [e.name for e in ESTIMATORS.values() if opt in e.options]
            g.add_argument(
                opt.flag,
                dest=f"opt_{opt.name}",
                type=_option_type(opt),
                choices=opt.choices or None,
                default=None,
                help=f"[{', '.join(users)}] {opt.help}",
            )


def _method_options(args: argparse.Namespace, methods: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The estimator options given on the command line, per method; a flag that none of
    ``methods`` takes is an error."""
    given = {
        opt.name: (opt.flag, getattr(args, f"opt_{opt.name}"))
        for est in ESTIMATORS.values()
        for opt in est.options
        if getattr(args, f"opt_{opt.name}", None) is not None
    }
    out: dict[str, dict[str, Any]] = {m: {} for m in methods}
    used: set[str] = set()
    for m in methods:
        for opt in get_estimator(m).options:
            if opt.name in given:
                out[m][opt.name] = given[opt.name][1]
                used.add(opt.name)
    unused = sorted(flag for name, (flag, _) in given.items() if name not in used)
    if unused:
        raise ValueError(f"{', '.join(unused)}: not used by the methods {', '.join(methods)}.")
    return out


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--seed", type=_int_at_least(0), default=0, help="seed of every random stream (default: 0)"
    )
    p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bars on stderr")


def _add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (generated)")
    g.add_argument("--agents", type=_int_at_least(1), default=3, help="n, number of agents (3)")
    g.add_argument("--actions", type=_int_at_least(1), default=8, help="|U|, actions per agent (8)")
    g.add_argument("--states", type=_int_at_least(1), default=3, help="|S|, number of states (3)")
    g.add_argument(
        "--reward-rank",
        type=_int_at_least(1),
        default=2,
        help="k1, CP rank of every R(s) (2); the game rank for --structure game",
    )
    g.add_argument(
        "--transition-rank",
        type=_int_at_least(1),
        default=2,
        help="k2, CP rank of every slice P(s, s') (2)",
    )
    g.add_argument(
        "--structure",
        choices=(*GENERATOR_STRUCTURES, "game"),
        default="mixture",
        help="transition structure (shared: every P(s) a slice of one CP tensor over "
        "(s, u, s') with k2 components), or the stateless tensor game (mixture)",
    )
    g.add_argument(
        "--gamma",
        type=_float_in(0.0, 1.0, high_open=True),
        default=None,
        help="discount in [0, 1) (0.9; with --model, overrides the file's discount where "
        "the command plans; a tensor game has 0)",
    )


def _add_fit_ranks(g: Any) -> None:
    """The estimator ranks shared by ``estimate`` and ``run``."""
    g.add_argument(
        "--fit-reward-rank",
        type=_rank_or_auto,
        default=None,
        help="CP rank of R-hat(s) (default: the model's declared k1), or auto (als, with "
        "--fit-transition-rank auto): each state's ranks chosen on held-out entries, up to "
        "--fit-max-rank",
    )
    g.add_argument(
        "--fit-transition-rank",
        type=_rank_or_auto,
        default=None,
        help="CP components of P-hat(s), intercept included (default: those of the model), or auto",
    )


def _add_data_options(p: argparse.ArgumentParser) -> None:
    """How a CSV / Parquet log is read (``fit`` and ``estimate --data``)."""
    g = p.add_argument_group("logged data (CSV / Parquet)")
    g.add_argument(
        "--columns",
        default=None,
        metavar="MAP",
        help="column names of your file, as canonical=yours pairs, e.g. "
        "'state=obs,next_state=obs2,reward=r,action_0=a,action_1=b' (default: state, "
        "action_0..action_{n-1}, reward, next_state, optional episode, behaviour_prob)",
    )
    g.add_argument(
        "--n-states",
        type=_int_at_least(1),
        default=None,
        help="|S| of the logged data (default: the largest state seen, plus one)",
    )
    g.add_argument(
        "--n-actions",
        type=_action_counts,
        default=None,
        metavar="U[,U...]",
        help="actions of every agent, or one count per agent (default: from the data)",
    )


def _add_sample_options(p: argparse.ArgumentParser, *, default_samples: int) -> None:
    g = p.add_argument_group("sampling")
    g.add_argument(
        "--samples",
        type=_int_at_least(1),
        default=default_samples,
        help=f"number of recorded transitions N ({default_samples})",
    )
    g.add_argument(
        "--chains", type=_int_at_least(1), default=None, help="parallel chains (min(N, 1000))"
    )
    g.add_argument(
        "--burn-in",
        type=_int_at_least(0),
        default=100,
        help="unrecorded steps per chain before recording (100)",
    )
    g.add_argument(
        "--policy",
        choices=("uniform", "random"),
        default="uniform",
        help="behaviour policy (uniform)",
    )
    g.add_argument(
        "--delta",
        type=_float_in(0.0, 1.0),
        default=None,
        help="per-action probability floor of --policy random (default 1/(2|U|))",
    )
    g.add_argument(
        "--reward-noise",
        choices=REWARD_NOISES,
        default="bernoulli",
        help="observation noise of rewards (bernoulli)",
    )
    g.add_argument(
        "--noise-scale",
        type=_float_in(0.0, math.inf),
        default=0.1,
        help="standard deviation of gaussian reward noise (0.1)",
    )
