"""The ``tesseract-mb`` command line: generate, sample, estimate, fit, plan, import, run, check,
experiment.

stdout carries only the result (a table, or JSON with ``--json`` recording the seed, the full
config and the package version); progress bars go to stderr and stay quiet when stderr is not
a terminal or with ``--quiet``. Bad input gives a one-line error and exit status 2, never a
traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from tqdm.auto import tqdm

from . import __version__
from ._io import atomic_write, check_replaceable
from ._parallel import available_cores
from .algorithm import EpisodeRecord, run_tesseract
from .checks import CHECK_NAMES, CheckReport, run_check
from .dense import LAYOUTS
from .estimators import model_errors
from .estimators.als import ConvergenceWarning
from .estimators.files import load_model, save_model
from .estimators.heldout import HeldoutReport, heldout_report
from .estimators.model import MAX_JOBS, InsufficientDataWarning
from .estimators.registry import (
    ESTIMATORS,
    Option,
    chooses_ranks,
    estimator_names,
    fit_model,
    get_estimator,
)
from .experiments import EXPERIMENTS, run_experiment
from .logs import read_transitions, transition_format, write_transitions
from .mmdp import (
    GENERATOR_STRUCTURES,
    MMDP,
    generate_mmdp,
    import_dense,
    load_mmdp,
    save_mmdp,
    tensor_game,
)
from .planning import bellman_iteration, evaluate_policy, policy_iteration
from .policies import random_policy, uniform_policy
from .protocols import Model
from .sampling import REWARD_NOISES, Dataset, sample_transitions
from .sweep import SweepRunError

__all__ = ["main"]

PROG = "tesseract-mb"
#: Format tag of the greedy-policy files that ``plan --policy-output`` writes.
POLICY_FORMAT = "tesseract-mb/policy"
#: Every registered estimator (`tesseract_mb.estimators.registry`), in registry order.
METHODS: tuple[str, ...] = estimator_names()
#: What ``fit`` and ``estimate --data`` without a model fit when no ranks are given.
DEFAULT_FIT_RANK = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as a single line (no usage dump, no traceback)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


#: The largest integer any option takes: numpy's int64 holds it, and no size, count or
#: seed of this toolkit comes near it (larger values overflowed deep inside, unnamed).
MAX_INT_OPTION = 2**62


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}")
        if value > MAX_INT_OPTION:
            raise argparse.ArgumentTypeError(
                f"must be an int in [{low}, 2^62], got {text!r} (far beyond any size this "
                "toolkit can use)"
            )
        return value

    return parse


def _rank_or_auto(text: str) -> int | str:
    """A CP rank (int >= 1) or "auto" (chosen from data)."""
    if text == "auto":
        return text
    try:
        return _int_at_least(1)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be an int >= 1 or 'auto', got {text!r}") from None


def _float_in(low: float, high: float, *, high_open: bool = False) -> Callable[[str], float]:
    right = ")" if high_open else "]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be a number in [{low}, {high}{right}, got {text!r}"
            ) from None
        bad = not math.isfinite(value) or value < low or value > high
        if bad or (high_open and value >= high):
            raise argparse.ArgumentTypeError(
                f"must be a number in [{low}, {high}{right}, got {text!r}"
            )
        return value

    return parse


def _action_counts(text: str) -> tuple[int, ...]:
    """``10`` or ``10,10,5``: one action count for every agent, or one per agent."""
    parts = [t.strip() for t in text.split(",")]
    try:
        counts = tuple(int(t) for t in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be an int >= 1 or comma-separated ints >= 1 (one per agent), got {text!r}"
        ) from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(
            f"must be an int >= 1 or comma-separated ints >= 1 (one per agent), got {text!r}"
        )
    return counts


def _option_type(opt: Option) -> Callable[[str], Any]:
    if opt.kind == "int":
        return _int_at_least(int(opt.low if opt.low is not None else 0))
    if opt.kind == "float":
        low = -math.inf if opt.low is None else opt.low
        high = math.inf if opt.high is None else opt.high
        return _float_in(low, high, high_open=opt.high_open)
    return str


def _int_in(low: int, high: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = _int_at_least(low)(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be an int in [{low}, {high}], got {text!r}")
        return value

    return parse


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


def _methods(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"must name at least one of {', '.join(METHODS)}")
    for name in names:
        if name not in METHODS:
            raise argparse.ArgumentTypeError(
                f"unknown method {name!r}; choose from {', '.join(METHODS)} (comma-separated)"
            )
    return names


# ---------------------------------------------------------------------- option groups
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


def _build_parser() -> _Parser:
    parser = _Parser(
        prog=PROG,
        description="Model-based multi-agent RL with low-rank tensors (model-based Tesseract).",
        epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the Python traceback of an error instead of its one-line message",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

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

    p = sub.add_parser(
        "estimate",
        help="estimate R and P from samples and report errors",
        description="Estimate R-hat and P-hat with every method and print their "
        "Frobenius errors against the true model. With no --model, an MMDP is "
        "generated from the model options; with no --data, samples are drawn. With --data "
        "and no --model there is no truth to compare with: every method is judged on "
        "held-out transitions instead, next to the tabular baseline (as 'fit' does).",
    )
    p.add_argument("--model", "-m", type=Path, default=None, help="MMDP file (else generated)")
    p.add_argument(
        "--data",
        "-d",
        type=Path,
        default=None,
        help="transitions: a dataset from 'sample' (.npz) or a CSV / Parquet log (else sampled)",
    )
    _add_data_options(p)
    _add_model_options(p)
    _add_sample_options(p, default_samples=20_000)
    g = p.add_argument_group("estimation")
    _add_fit_ranks(g)
    g.add_argument(
        "--holdout",
        type=_float_in(0.0, 0.5),
        default=0.1,
        help="with --data and no --model: fraction of transitions held out (0.1)",
    )
    _add_estimator_options(p.add_argument_group("estimator options"))
    p.add_argument(
        "--method",
        type=_methods,
        default=list(METHODS),
        help=f"comma-separated methods to run, from: {', '.join(METHODS)} (all)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_estimate)

    p = sub.add_parser(
        "fit",
        help="fit R-hat and P-hat to logged transitions, report held-out metrics, save the model",
        description="Fit a model to transitions logged from your own system (CSV, Parquet or "
        "a dataset .npz), with no ground truth: a random --holdout fraction is set aside, the "
        "method and the tabular baseline are fitted on the rest and scored on it (reward "
        "RMSE, next-state log-likelihood, next-state TV error), then the method is refitted "
        "on all transitions and saved to --output for 'plan'.",
    )
    p.add_argument(
        "--data", "-d", type=Path, required=True, help="transitions: .csv, .parquet or .npz"
    )
    p.add_argument(
        "--output", "-o", type=Path, required=True, help="where to write the fitted model (.npz)"
    )
    _add_data_options(p)
    g = p.add_argument_group("fit")
    g.add_argument(
        "--method",
        choices=METHODS,
        default="als",
        help="estimator (als); see 'tesseract-mb estimate --help' for all",
    )
    g.add_argument(
        "--reward-rank",
        type=_rank_or_auto,
        default=None,
        help=f"CP rank of R-hat(s), or auto (als, with --transition-rank auto): each "
        f"state's ranks chosen on held-out entries, up to --fit-max-rank (default: auto for als "
        f"when "
        f"neither rank is given, otherwise {DEFAULT_FIT_RANK})",
    )
    g.add_argument(
        "--transition-rank",
        type=_rank_or_auto,
        default=None,
        help="CP components of P-hat(s), intercept included, or auto (default: as --reward-rank)",
    )
    g.add_argument(
        "--holdout",
        type=_float_in(0.0, 0.5),
        default=0.1,
        help="fraction of transitions held out for the report (0.1)",
    )
    g.add_argument(
        "--gamma",
        type=_float_in(0.0, 1.0, high_open=True),
        default=None,
        help="discount to store with the model, for 'plan' (default: none; plan asks for it)",
    )
    _add_estimator_options(p.add_argument_group("estimator options"))
    _add_common(p)
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser(
        "plan",
        help="evaluate a policy and find the optimal one on a saved, fitted or generated model",
        description="Plan in CP form on a model: an MMDP file (from 'generate' or 'import'), "
        "a fitted model file (from 'fit'), or a generated MMDP. Exact evaluation of a "
        "factorised policy, optionally the rank-k iteration Q <- Pi_k T^pi Q with its error "
        "to Q^pi at every step, and policy iteration to the greedy joint actions, which "
        "--policy-output writes to a file.",
    )
    p.add_argument(
        "--model",
        "-m",
        type=Path,
        default=None,
        help="MMDP file or fitted model file (else generated from the model options)",
    )
    _add_model_options(p)
    g = p.add_argument_group("planning")
    g.add_argument(
        "--policy",
        choices=("uniform", "random"),
        default="uniform",
        help="the factorised policy to evaluate (uniform)",
    )
    g.add_argument(
        "--rank",
        type=_int_at_least(1),
        default=None,
        help="also run Q <- Pi_k T^pi Q at this rank k and report ||Q_t - Q^pi||",
    )
    g.add_argument(
        "--iterations",
        type=_int_at_least(1),
        default=50,
        help="Bellman iterations for --rank (50)",
    )
    g.add_argument(
        "--no-improve",
        action="store_true",
        help="skip policy iteration (the optimal policy)",
    )
    g.add_argument(
        "--policy-output",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the greedy policy of policy iteration: .npz (policy array, joint "
        "actions, values) or .csv (state, action_0.., value)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_plan)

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

    p = sub.add_parser(
        "run",
        help="run Algorithm 1 (model-based Tesseract) on an MMDP, a tensor game or your env",
        description="Algorithm 1: rollouts with the behaviour policy, CP estimation of "
        "R-hat and P-hat from all samples, internal Bellman iterations, greedy improvement; "
        "prints one row per episodic iteration. On an MMDP or tensor game the rows are judged "
        "on the true model; on your own environment (--env, PettingZoo or Gymnasium) they "
        "show what can be seen: the previous model's errors on the new rollouts, the value "
        "the fitted model predicts and the observed mean episode return.",
    )
    p.add_argument("--model", "-m", type=Path, default=None, help="MMDP file (else generated)")
    p.add_argument(
        "--env",
        default=None,
        metavar="MODULE:FACTORY",
        help="your environment: a function returning a PettingZoo (Parallel or AEC) or "
        "Gymnasium env with discrete spaces, e.g. pettingzoo.classic.rps_v2:parallel_env",
    )
    p.add_argument(
        "--env-kwargs", default=None, metavar="JSON", help="keyword arguments of --env, as JSON"
    )
    p.add_argument(
        "--state-fn",
        default=None,
        metavar="MODULE:FUNCTION",
        help="state_fn(observations, env) -> int numbering the states (needs --n-states); "
        "default: the env's Discrete state, or its Discrete observations",
    )
    p.add_argument(
        "--n-states", type=_int_at_least(1), default=None, help="|S| of --state-fn's states"
    )
    p.add_argument(
        "--team-reward",
        choices=("sum", "mean", "shared"),
        default="sum",
        help="PettingZoo: the team reward from the agents' rewards (sum)",
    )
    p.add_argument(
        "--save-model",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the final fitted model (.npz)",
    )
    p.add_argument(
        "--save-policy",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the final greedy policy (.npz or .csv; actions numbered 0..|U_i|-1 and "
        "states 0..|S|-1 as Algorithm 1 sees them)",
    )
    p.add_argument(
        "--game",
        choices=("tensor",),
        default=None,
        help="play the stateless tensor game of Appendix C.3 (same as --structure game; "
        "--states, --transition-rank and --gamma do not apply)",
    )
    _add_model_options(p)
    g = p.add_argument_group("algorithm 1")
    g.add_argument("--episodes", type=_int_at_least(1), default=10, help="episodic iterations (10)")
    g.add_argument(
        "--episode-length", type=_int_at_least(1), default=10, help="steps per episode L (10)"
    )
    g.add_argument(
        "--chains",
        type=_int_at_least(1),
        default=100,
        help="episodes rolled out in parallel per iteration (100)",
    )
    _add_fit_ranks(g)
    g.add_argument(
        "--q-rank",
        type=_int_at_least(1),
        default=None,
        help="k of the internal iterations Q <- Pi_k T^pi Q (default: exact evaluation)",
    )
    g.add_argument(
        "--internal-iterations",
        type=_int_at_least(1),
        default=20,
        help="Bellman iterations per episodic iteration with --q-rank (20)",
    )
    g.add_argument(
        "--delta",
        type=_float_in(0.0, 1.0),
        default=None,
        help="probability floor of every action in the behaviour policy (1/(2|U|))",
    )
    g.add_argument(
        "--method",
        choices=METHODS,
        default="als",
        help="estimator of R-hat and P-hat (als)",
    )
    g.add_argument(
        "--reset",
        action="store_true",
        help="restart every iteration's episodes (default: continue where they stopped)",
    )
    g.add_argument(
        "--warm-start",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="start every iteration's fit from the previous one as well as afresh, the "
        "better on held-out entries kept (default); --no-warm-start fits from scratch (on "
        "the rank-8 tensor game exact fits were then lost again, see docs/planning.md)",
    )
    g.add_argument(
        "--behaviour",
        choices=("epsilon-greedy", "softmax"),
        default="epsilon-greedy",
        help="behaviour policy before the --delta floor: greedy, or the factorised softmax "
        "of Q (epsilon-greedy)",
    )
    g.add_argument(
        "--temperature",
        type=_float_in(1e-12, math.inf),
        default=0.1,
        help="temperature of --behaviour softmax (0.1)",
    )
    g.add_argument(
        "--reward-noise",
        choices=REWARD_NOISES,
        default=None,
        help="observation noise of rewards (none for a tensor game, else bernoulli)",
    )
    _add_estimator_options(p.add_argument_group("estimator options"))
    _add_common(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "check",
        help="check the paper's theorems on many seeded random instances",
        description="Run the theory checks: Theorem 1 (rank bound), Corollary 1.1 "
        "(geometric convergence), Lemma 1 (TV bound), Theorem 3 (evaluation error bound) on "
        "many seeded random instances, and Theorem 2's sample scaling (fitted exponents). "
        "Prints instances, violations and tightness (measured / bound); exits 1 on any "
        "violation, naming the seed that reproduces it.",
    )
    p.add_argument(
        "name",
        nargs="?",
        choices=(*CHECK_NAMES, "all"),
        default="all",
        help="which result to check (all)",
    )
    p.add_argument("--quick", action="store_true", help="small grids, few instances (CI)")
    p.add_argument(
        "--instances",
        type=_int_at_least(1),
        default=None,
        help="instances per configuration, seeds SEED..SEED+N-1 (theorem2: seeds per point)",
    )
    for flag, what in (("agents", "n"), ("actions", "|U|"), ("states", "|S|")):
        p.add_argument(
            f"--{flag}",
            type=_int_at_least(1),
            nargs="+",
            default=None,
            metavar="N",
            help=f"values of {what} to sweep (default: the check's grid; not theorem2)",
        )
    p.add_argument(
        "--estimators",
        choices=METHODS,
        nargs="+",
        default=None,
        help="estimators whose outputs lemma1 and theorem3 are checked on (all)",
    )
    p.add_argument(
        "--iterations",
        type=_int_at_least(1),
        default=None,
        help="Bellman iterations of corollary1 (20; 10 with --quick)",
    )
    p.add_argument(
        "--exponent-tol",
        type=_float_in(0.0, math.inf),
        default=None,
        help="theorem2: slack on the fitted ALS exponent before it is a violation (0.25)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_check)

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
    return parser


# ---------------------------------------------------------------------- commands
def _streams(seed: int, k: int) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(k)]


def _model_config(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "agents": args.agents,
        "actions": args.actions,
        "states": args.states,
        "reward_rank": args.reward_rank,
        "transition_rank": args.transition_rank,
        "structure": args.structure,
        "gamma": 0.0 if args.structure == "game" else (0.9 if args.gamma is None else args.gamma),
    }


def _make_model(args: argparse.Namespace, rng: np.random.Generator) -> MMDP:
    if args.structure == "game":
        if args.gamma not in (None, 0.0):
            raise ValueError("--gamma does not apply to a tensor game: it is stateless, gamma 0.")
        return tensor_game(args.agents, args.actions, args.reward_rank, rng=rng)
    return generate_mmdp(
        args.agents,
        args.actions,
        args.states,
        reward_rank=args.reward_rank,
        transition_rank=args.transition_rank,
        gamma=0.9 if args.gamma is None else args.gamma,
        structure=args.structure,
        rng=rng,
    )


def _behaviour(args: argparse.Namespace, mmdp: MMDP, rng: np.random.Generator) -> np.ndarray:
    ns, n, u = mmdp.n_states, mmdp.n_agents, mmdp.n_actions
    if args.policy == "uniform":
        return uniform_policy(ns, n, mmdp.action_shape)
    delta = 0.5 / u if args.delta is None else args.delta
    return random_policy(ns, n, mmdp.action_shape, delta=delta, rng=rng)


def _sample(args: argparse.Namespace, mmdp: MMDP, rng: np.random.Generator) -> Dataset:
    pol_rng, sample_rng = rng.spawn(2)
    return sample_transitions(
        mmdp,
        _behaviour(args, mmdp, pol_rng),
        args.samples,
        n_chains=args.chains,
        burn_in=args.burn_in,
        reward_noise=args.reward_noise,
        noise_scale=args.noise_scale,
        rng=sample_rng,
        progress=_progress(args),
    )


def _sample_config(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "samples": args.samples,
        "chains": args.chains,
        "burn_in": args.burn_in,
        "policy": args.policy,
        "delta": args.delta,
        "reward_noise": args.reward_noise,
        "noise_scale": args.noise_scale,
    }


def _jobs(args: argparse.Namespace) -> int:
    """``--jobs``, by default the cores available (at most `MAX_JOBS`)."""
    return args.jobs if args.jobs is not None else min(available_cores(), MAX_JOBS)


def _progress(args: argparse.Namespace) -> bool:
    return not args.quiet and not args.json and sys.stderr.isatty()


def _finite(x: Any) -> Any:
    """NaN and infinities become null: strict JSON has no such numbers."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def _emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    if args.json:
        doc = _finite({"tesseract_mb_version": __version__, **payload})
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(text)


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


def _describe(model: Model) -> str:
    """One line about a model: its sizes, ranks and discount."""
    shape = tuple(model.action_shape)
    equal = len(set(shape)) == 1
    acts = f"{shape[0]} actions" if equal else f"{list(shape)} actions"
    joint = f"{math.prod(shape):.3g} joint actions"
    head = f"{len(shape)} agents x {acts} ({joint}), {model.n_states} states"
    if isinstance(model, MMDP):
        c = model.config()
        return (
            f"{head}, k1={c['reward_rank']}, k2={c['transition_rank']}, "
            f"structure={c['structure']}, gamma={c['gamma']}"
        )
    k1, k2 = getattr(model, "reward_rank", None), getattr(model, "transition_rank", None)
    ranks = f", ranks {k1}/{k2}" if k1 is not None else ""
    method = getattr(model, "method", type(model).__name__)
    return f"fitted {method} model: {head}{ranks}, gamma={model.gamma}"


def _fit_stream(seed: int, method: str) -> np.random.Generator:
    """The stream of ``method``'s fit: the same for ``estimate`` and ``fit``, whichever other
    methods run beside it (one child per registered estimator)."""
    fit_seq = np.random.SeedSequence(seed).spawn(3)[2]
    return np.random.default_rng(fit_seq.spawn(len(METHODS))[METHODS.index(method)])


def _report_stream(seed: int) -> np.random.Generator:
    """The stream of held-out reports (the split and the fits on the training part)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])


def _read_data(args: argparse.Namespace, model: Model | None = None) -> Dataset:
    """--data through the readers, sized by --n-states / --n-actions, else by the model."""
    n_states, n_actions = args.n_states, args.n_actions
    if model is not None and transition_format(args.data) != "npz":
        n_states = model.n_states if n_states is None else n_states
        n_actions = tuple(model.action_shape) if n_actions is None else n_actions
    if n_actions is not None and len(n_actions) == 1:
        n_actions = n_actions[0]
    return read_transitions(args.data, columns=args.columns, n_states=n_states, n_actions=n_actions)


def _check_output(
    path: Path, *, inputs: Sequence[Path | None] = (), suffixes: Sequence[str] = ()
) -> None:
    """Fail before the work if the output cannot be written as asked (nothing is created):
    a missing directory, anything but a new or regular file (a directory, a symlink, a FIFO,
    a device), one of the command's inputs, or a wrong suffix."""
    check_replaceable(path)
    for src in inputs:
        if src is not None and path.resolve() == Path(src).resolve():
            raise ValueError(f"The output {str(path)!r} is also an input; name another file.")
    if suffixes and not str(path).lower().endswith(tuple(suffixes)):
        raise ValueError(
            f"The output {str(path)!r} must end in {' or '.join(suffixes)}; it is written in "
            "that format."
        )


@contextlib.contextmanager
def _quiet_fits() -> Iterator[None]:
    """Fits with their per-state fallback and convergence warnings silenced: fallback
    states are listed in the JSON diagnostics; the table is not the place."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        yield


def _runnable(
    methods: Sequence[str], data: Dataset, options: dict[str, dict[str, Any]]
) -> tuple[list[str], list[str]]:
    """The methods that can run on ``data``, and a line for each one skipped."""
    keep, skipped = [], []
    for m in methods:
        reason = get_estimator(m).skip_reason(data, options.get(m))
        if reason is None:
            keep.append(m)
        else:
            skipped.append(reason)
    return keep, skipped


def _cmd_estimate(args: argparse.Namespace) -> int:
    options = _method_options(args, args.method)
    _check_auto_ranks(
        args.fit_reward_rank,
        args.fit_transition_rank,
        list(args.method),
        "--fit-reward-rank",
        "--fit-transition-rank",
    )
    if args.data is not None and args.model is None:
        return _estimate_heldout(args, _read_data(args), options)
    model_rng, sample_rng = _streams(args.seed, 2)
    mmdp = load_mmdp(args.model) if args.model is not None else _make_model(args, model_rng)
    if args.data is not None:
        data = _read_data(args, mmdp)
        if (data.n_states, data.action_shape) != (mmdp.n_states, mmdp.action_shape):
            raise ValueError(
                f"--data {args.data} has |S| = {data.n_states} and joint actions "
                f"{data.action_shape} but --model has {mmdp.n_states} and {mmdp.action_shape}."
            )
    else:
        data = _sample(args, mmdp, sample_rng)

    rows = []
    k1 = args.fit_reward_rank or mmdp.reward_rank
    k2 = args.fit_transition_rank or int(mmdp.transition_weights.shape[1])
    for method, opts in options.items():  # options whose default comes from the true model
        for opt in get_estimator(method).options:
            if opt.default_from is not None:
                opts.setdefault(opt.name, getattr(mmdp, opt.default_from))
    methods, skipped = _runnable(args.method, data, options)
    if not methods:
        raise ValueError(
            "every method was skipped: " + "; ".join(" ".join(x.split()) for x in skipped)
        )
    bar = tqdm(methods, desc="estimating", unit="method", disable=not _progress(args), leave=False)
    for method in bar:
        bar.set_postfix_str(method)
        start = time.perf_counter()
        with _quiet_fits():
            estimate = fit_model(
                method,
                data,
                reward_rank=k1,
                transition_rank=k2,
                n_jobs=_jobs(args),
                rng=_fit_stream(args.seed, method),
                **options[method],
            )
        errors = model_errors(mmdp, estimate)
        diag = estimate.diagnostics.summary() if hasattr(estimate, "diagnostics") else None
        rows.append(
            {
                "method": method,
                "samples": data.n_samples,
                **errors.summary(),
                "seconds": time.perf_counter() - start,
                "diagnostics": diag,
            }
        )
    payload = {
        "command": "estimate",
        "seed": args.seed,
        "config": {
            "model": _model_config(args) if args.model is None else str(args.model),
            "data": _sample_config(args) if args.data is None else str(args.data),
            "methods": args.method,
            "options": options,
        },
        "model": mmdp.config(),
        "state_counts": data.state_counts().tolist(),
        "results": rows,
        "skipped": skipped,
    }
    _emit(args, payload, "\n".join([_describe(mmdp), _table(rows), *skipped]))
    return 0


def _describe_data(data: Dataset, path: Path) -> str:
    shape = data.action_shape
    acts = f"{shape[0]} actions" if len(set(shape)) == 1 else f"{list(shape)} actions"
    episodes = int(data.chain.max()) + 1
    return (
        f"{path}: {data.n_samples} transitions, {data.n_states} states, {data.n_agents} agents "
        f"x {acts}, {episodes} episode{'s' * (episodes != 1)}"
    )


def _heldout_table(rep: HeldoutReport) -> str:
    head = ("method", "reward RMSE", "next-state loglik", "next-state TV", "clipped", "seconds")
    rows = [
        (
            m.method,
            f"{m.reward_rmse:.4g}",
            f"{m.next_state_loglik:.4g}",
            f"{m.next_state_tv:.4g}",
            f"{m.clipped_fraction:.3g}",
            f"{m.fit_seconds:.2f}",
        )
        for m in rep.metrics
    ]
    return _grid(head, rows)


def _heldout(
    args: argparse.Namespace,
    data: Dataset,
    methods: Sequence[str],
    options: dict[str, dict[str, Any]],
    k1: int,
    k2: int,
) -> tuple[HeldoutReport, list[str]]:
    """The held-out report of ``methods`` (those that can run) and the skipped lines."""
    runnable, skipped = _runnable(methods, data, options)
    rep = heldout_report(
        data,
        runnable,
        holdout=args.holdout,
        reward_rank=k1,
        transition_rank=k2,
        options=options,
        n_jobs=_jobs(args),
        rng=_report_stream(args.seed),
    )
    return rep, skipped


def _estimate_heldout(
    args: argparse.Namespace, data: Dataset, options: dict[str, dict[str, Any]]
) -> int:
    """``estimate --data`` without a model: every method judged on held-out transitions."""
    k1 = args.fit_reward_rank or DEFAULT_FIT_RANK
    k2 = args.fit_transition_rank or DEFAULT_FIT_RANK
    rep, skipped = _heldout(args, data, args.method, options, k1, k2)
    lines = [
        _describe_data(data, args.data),
        f"no --model, so no true errors: each method is fitted on {rep.n_train} transitions "
        f"and judged on the other {rep.n_test} (--holdout {args.holdout:g}); ranks {k1}/{k2}",
        _heldout_table(rep),
        *(rep.comparison(m.method) for m in rep.metrics[:-1]),
        *skipped,
    ]
    payload = {
        "command": "estimate",
        "seed": args.seed,
        "config": {
            "data": str(args.data),
            "methods": args.method,
            "holdout": args.holdout,
            "reward_rank": k1,
            "transition_rank": k2,
            "options": options,
        },
        "heldout": rep.summary(),
        "skipped": skipped,
    }
    _emit(args, payload, "\n".join(lines))
    return 0


def _check_auto_ranks(
    k1: int | str | None, k2: int | str | None, methods: list[str], flag1: str, flag2: str
) -> None:
    """Ranks 'auto' go together and only with estimators that choose them (als)."""
    if "auto" not in (k1, k2):
        return
    ranked = [m for m in methods if get_estimator(m).uses_ranks]
    if k1 != k2 or any(m != "als" for m in ranked):
        raise ValueError(
            f"{flag1} auto and {flag2} auto go together, with the als method (the others "
            f"take ints); got {k1}/{k2} with --method {','.join(methods)}."
        )


def _default_ranks(
    method: str, k1: int | str | None, k2: int | str | None, options: dict[str, Any]
) -> tuple[int | str, int | str]:
    """``fit``'s ranks where not given: chosen from data (auto) when neither is given and the
    method can (`chooses_ranks`); a rank left out follows the other if that is auto, else
    `DEFAULT_FIT_RANK`."""
    if k1 is None and k2 is None:
        auto = chooses_ranks(method, options)
        return ("auto", "auto") if auto else (DEFAULT_FIT_RANK, DEFAULT_FIT_RANK)
    if k1 is None:
        k1 = "auto" if k2 == "auto" else DEFAULT_FIT_RANK
    if k2 is None:
        k2 = "auto" if k1 == "auto" else DEFAULT_FIT_RANK
    return k1, k2


def _cmd_fit(args: argparse.Namespace) -> int:
    _check_output(args.output, inputs=[args.data], suffixes=[".npz"])
    method = args.method
    options = _method_options(args, [method])
    data = _read_data(args)
    est = get_estimator(method)
    _, skipped = _runnable([method], data, options)
    if skipped:
        raise ValueError(skipped[0].replace(" skipped:", " cannot run:"))
    k1, k2 = _default_ranks(method, args.reward_rank, args.transition_rank, options[method])
    _check_auto_ranks(k1, k2, [method], "--reward-rank", "--transition-rank")
    rep, _ = _heldout(args, data, [method], options, k1, k2)
    start = time.perf_counter()
    with _quiet_fits():
        model = fit_model(
            method,
            data,
            reward_rank=k1,
            transition_rank=k2,
            gamma=args.gamma,
            n_jobs=_jobs(args),
            rng=_fit_stream(args.seed, method),
            **options[method],
        )
    seconds = time.perf_counter() - start
    meta = {
        "command": "fit",
        "data": str(args.data),
        "options": options[method],
        "heldout": rep.summary(),
    }
    path = save_model(model, args.output, n_samples=data.n_samples, seed=args.seed, metadata=meta)
    ranks = f"ranks {k1}/{k2}" if est.uses_ranks else "no ranks"
    if k1 == "auto":
        chosen = model.diagnostics  # type: ignore[attr-defined]
        ranks = (
            f"ranks chosen per state: R-hat {chosen.reward_ranks.tolist()}, P-hat "
            f"{chosen.transition_ranks.tolist()} components"
        )
    plan = f"{PROG} plan --model {path}" + ("" if args.gamma is not None else " --gamma 0.9")
    lines = [
        _describe_data(data, args.data),
        f"held out {rep.n_test} transitions (--holdout {args.holdout:g}), fitted on {rep.n_train}:",
        _heldout_table(rep),
        rep.comparison(method),
        f"wrote {path}: {method} ({ranks}) refitted on all {data.n_samples} transitions in "
        f"{seconds:.2f} s; plan on it with: {plan}",
    ]
    payload = {
        "command": "fit",
        "seed": args.seed,
        "config": {
            "data": str(args.data),
            "method": method,
            "reward_rank": k1,
            "transition_rank": k2,
            "holdout": args.holdout,
            "gamma": args.gamma,
            "options": options[method],
        },
        "data": {
            "n_samples": data.n_samples,
            "n_states": data.n_states,
            "action_counts": list(data.action_shape),
            "has_behaviour_prob": data.has_behaviour_prob,
        },
        "heldout": rep.summary(),
        "output": str(path),
        "seconds": seconds,
    }
    _emit(args, payload, "\n".join(line for line in lines if line))
    return 0


def _table(rows: Sequence[dict[str, Any]]) -> str:
    head = ("method", "samples", "||R^-R||_F", "rel", "||P^-P||_F", "rel", "seconds")
    body = [
        (
            r["method"],
            f"{r['samples']:d}",
            f"{r['reward_error']:.4g}",
            f"{r['reward_relative']:.4g}",
            f"{r['transition_error']:.4g}",
            f"{r['transition_relative']:.4g}",
            f"{r['seconds']:.2f}",
        )
        for r in rows
    ]
    return _grid(head, body)


def _model_for(args: argparse.Namespace, rng: np.random.Generator) -> MMDP:
    """The MMDP of run: from --model (its discount overridden by an explicit --gamma)
    or generated from the model options (--game tensor: the tensor game)."""
    if getattr(args, "game", None) == "tensor":
        if args.model is not None:
            raise ValueError(
                "--game tensor generates the game; it cannot be combined with --model."
            )
        args.structure = "game"
    if args.model is None:
        return _make_model(args, rng)
    model = load_model(args.model)
    if not isinstance(model, MMDP):
        raise ValueError(
            f"--model {args.model} is a fitted {getattr(model, 'method', '')} model; "
            f"'{args.command}' needs an MMDP to act in (from 'generate' or 'import')."
        )
    if args.gamma is not None and args.gamma != model.gamma:
        model = dataclasses.replace(model, gamma=args.gamma)
    return model


def _plan_model(args: argparse.Namespace, rng: np.random.Generator) -> tuple[Model, float]:
    """The model of plan and its discount: an MMDP or fitted model file, or generated."""
    if args.model is None:
        model: Model = _make_model(args, rng)
    else:
        model = load_model(args.model)
    gamma = args.gamma if args.gamma is not None else model.gamma
    if gamma is None:
        raise ValueError(
            f"--model {args.model} was fitted without a discount: give --gamma (or fit with "
            "--gamma to store one)."
        )
    if gamma != model.gamma:  # every model class is a frozen dataclass with a gamma field
        model = dataclasses.replace(model, gamma=float(gamma))  # type: ignore[type-var]
    return model, float(gamma)


def _write_policy(
    path: Path,
    policy: np.ndarray,
    actions: np.ndarray,
    values: np.ndarray,
    shape: tuple[int, ...],
) -> Path:
    """The greedy policy as .npz (versioned, no pickle) or .csv (one row per state)."""
    if path.suffix == ".csv":
        header = ",".join(["state", *(f"action_{i}" for i in range(actions.shape[1])), "value"])
        body = "\n".join(
            ",".join([str(s), *(str(int(a)) for a in actions[s]), repr(float(values[s]))])
            for s in range(actions.shape[0])
        )
        text = f"{header}\n{body}\n".encode()
        return atomic_write(path, lambda fh: fh.write(text))
    if path.suffix != ".npz":
        raise ValueError(f"--policy-output must end in .npz or .csv. Got {str(path)!r}.")
    arrays: dict[str, Any] = {
        "format": np.array(POLICY_FORMAT),
        "format_version": np.array(1),
        "policy": policy,
        "actions": actions.astype(np.int64),
        "values": values,
        "action_counts": np.asarray(shape, dtype=np.int64),
    }
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def _cmd_plan(args: argparse.Namespace) -> int:
    model_rng, policy_rng, plan_rng = _streams(args.seed, 3)
    if args.policy_output is not None:
        _check_output(args.policy_output, inputs=[args.model], suffixes=[".npz", ".csv"])
        if args.no_improve:
            raise ValueError("--policy-output writes the greedy policy; drop --no-improve.")
    model, gamma = _plan_model(args, model_rng)
    ns, shape = model.n_states, tuple(model.action_shape)
    n, nu = len(shape), max(shape)
    if args.policy == "uniform":
        pi = uniform_policy(ns, n, shape)
    else:
        pi = random_policy(ns, n, shape, delta=0.5 / nu, rng=policy_rng)
    start = time.perf_counter()
    ev = evaluate_policy(model, pi, gamma=gamma)
    payload: dict[str, Any] = {
        "command": "plan",
        "seed": args.seed,
        "config": {
            "model": _model_config(args) if args.model is None else str(args.model),
            "policy": args.policy,
            "rank": args.rank,
            "iterations": args.iterations,
            "gamma": gamma,
        },
        "model": model.config() if isinstance(model, MMDP) else _fitted_config(model),
        "evaluation": {
            "values": ev.v.tolist(),
            "q_components": [int(q.weights.shape[0]) for q in ev.q],
            "seconds": time.perf_counter() - start,
        },
    }
    lines = [
        _describe(model),
        f"V^pi ({args.policy} policy, exact, Q^pi(s) of rank <= "
        f"{max(int(q.weights.shape[0]) for q in ev.q)}): " + _vec(ev.v),
    ]
    if args.rank is not None:
        it = bellman_iteration(
            model, pi, args.rank, gamma=gamma, n_iter=args.iterations, rng=plan_rng
        )
        payload["iteration"] = {
            "rank": args.rank,
            "errors": it.errors.tolist(),
            "changes": it.changes.tolist(),
            "projection_errors": it.projection_errors.tolist(),
        }
        lines.append(
            f"Q <- Pi_{args.rank} T^pi Q, {it.n_iter} iterations: ||Q_t - Q^pi|| from "
            f"{it.errors[0]:.4g} to {it.errors[-1]:.4g} (largest relative Pi_k error "
            f"{it.projection_errors.max():.3g})"
        )
    if not args.no_improve:
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            pi_res = policy_iteration(model, gamma=gamma, rng=plan_rng)
        exact = math.prod(shape) <= 10**6
        payload["policy_iteration"] = {
            "values": pi_res.evaluation.v.tolist(),
            "actions": pi_res.actions.tolist(),
            "iterations": pi_res.n_iter,
            "converged": pi_res.converged,
            "exact_greedy": exact,
            "seconds": time.perf_counter() - start,
        }
        how = "exact greedy steps" if exact else "best-response greedy steps (local optimum)"
        lines.append(
            f"policy iteration ({pi_res.n_iter} steps, {how}): V = " + _vec(pi_res.evaluation.v)
        )
        for s in range(ns):
            lines.append(f"  state {s}: joint action {pi_res.actions[s].tolist()}")
        if args.policy_output is not None:
            out = _write_policy(
                args.policy_output, pi_res.policy, pi_res.actions, pi_res.evaluation.v, shape
            )
            payload["policy_output"] = str(out)
            lines.append(f"wrote the greedy policy to {out}")
    _emit(args, payload, "\n".join(lines))
    return 0


def _fitted_config(model: Model) -> dict[str, Any]:
    return {
        "method": getattr(model, "method", type(model).__name__),
        "n_agents": len(model.action_shape),
        "action_counts": list(model.action_shape),
        "n_states": model.n_states,
        "reward_rank": getattr(model, "reward_rank", None),
        "transition_rank": getattr(model, "transition_rank", None),
        "gamma": model.gamma,
    }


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


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


def _load_callable(spec: str, what: str) -> Callable[..., Any]:
    """``module:name`` -> the callable it names (the user's own code, imported)."""
    module, sep, name = spec.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"--{what} must be MODULE:NAME (e.g. mypkg.envs:make_env). Got {spec!r}.")
    sys.path.insert(0, os.getcwd())  # a module next to the user, as `python -m` would find it
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"--{what} {spec!r}: cannot import {module!r}: {exc}") from exc
    finally:
        sys.path.pop(0)
    obj: Any = mod
    for part in name.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"--{what} {spec!r}: {module!r} has no {name!r}.")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"--{what} {spec!r} is not callable.")
    return obj


def _user_environment(args: argparse.Namespace) -> Any:
    """--env MODULE:FACTORY (with --env-kwargs) as a batched Environment, kind detected."""
    from . import envs  # PettingZoo and Gymnasium are imported only for --env

    factory = _load_callable(args.env, "env")
    try:
        kwargs = json.loads(args.env_kwargs) if args.env_kwargs else {}
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-kwargs is not JSON: {exc}") from exc
    if not isinstance(kwargs, dict):
        raise ValueError(f"--env-kwargs must be a JSON object. Got {args.env_kwargs!r}.")
    state_fn = None if args.state_fn is None else _load_callable(args.state_fn, "state-fn")
    make = functools.partial(factory, **kwargs)
    try:
        probe = make()
    except Exception as exc:  # the user's code: its failure, named, in one line
        given = f" with --env-kwargs {args.env_kwargs}" if kwargs else ""
        raise ValueError(f"--env {args.env}{given} raised {type(exc).__name__}: {exc}") from exc
    kind = envs.environment_kind(probe)
    if kind == "pettingzoo":
        return envs.from_pettingzoo(
            make, state_fn=state_fn, n_states=args.n_states, reward=args.team_reward
        )
    if kind == "gymnasium":
        return envs.from_gymnasium(make, state_fn=state_fn, n_states=args.n_states)
    raise ValueError(
        f"--env {args.env} made a {type(probe).__name__}: neither a PettingZoo env (ParallelEnv "
        "or AECEnv) nor a Gymnasium env."
    )


def _run_rows(res: Any, judged: bool) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """The history table: the judge's columns, or what can be seen without one."""
    head: tuple[str, ...]
    rows: list[tuple[str, ...]]
    if judged:
        head = ("episode", "samples", "R rel", "P rel", "value", "regret", "greedy R", "seconds")
        rows = [
            (
                str(h.episode),
                str(h.samples),
                f"{h.reward_error:.4g}",
                f"{h.transition_error:.4g}",
                f"{h.value:.6g}",
                "n/a" if math.isnan(h.regret) else f"{h.regret:.4g}",
                f"{h.greedy_reward:.6g}",
                f"{h.seconds:.2f}",
            )
            for h in res.history
        ]
        return head, rows
    head = (
        "episode",
        "samples",
        "unseen RMSE",
        "unseen loglik",
        "predicted V",
        "return",
        "seconds",
    )
    rows = [
        (
            str(h.episode),
            str(h.samples),
            _fmt(h.heldout_reward_rmse),
            _fmt(h.heldout_next_state_loglik),
            f"{h.predicted_value:.6g}",
            f"{h.episode_return:.4g}",
            f"{h.seconds:.2f}",
        )
        for h in res.history
    ]
    return head, rows


def _cmd_run(args: argparse.Namespace) -> int:
    _check_auto_ranks(
        args.fit_reward_rank,
        args.fit_transition_rank,
        [args.method],
        "--fit-reward-rank",
        "--fit-transition-rank",
    )
    method_options = _method_options(args, [args.method])[args.method]
    model_rng, run_rng = _streams(args.seed, 2)
    for path, suffixes in ((args.save_model, [".npz"]), (args.save_policy, [".npz", ".csv"])):
        if path is not None:
            _check_output(path, inputs=[args.model], suffixes=suffixes)
    env_only = [
        f
        for f, v in (
            ("--env-kwargs", args.env_kwargs),
            ("--state-fn", args.state_fn),
            ("--n-states", args.n_states),
        )
        if v is not None
    ]
    if args.env is None and env_only:
        raise ValueError(f"{', '.join(env_only)}: only with --env.")
    if (args.n_states is None) != (args.state_fn is None):
        raise ValueError("--state-fn and --n-states go together (the states it numbers).")
    if args.env is not None:
        if args.model is not None or args.game is not None:
            raise ValueError("--env runs your environment; it excludes --model and --game.")
        target: Any = _user_environment(args)
        gamma = 0.9 if args.gamma is None else args.gamma
        noise = None  # the environment reports its own rewards
        described = (
            f"{type(target).__name__}: {target.n_agents} agents x {list(target.action_shape)} "
            f"actions, {target.n_states} states, gamma={gamma}"
        )
        model_cfg: Any = {"env": args.env, "env_kwargs": args.env_kwargs}
        judged = False
    else:
        target = _model_for(args, model_rng)
        gamma = target.gamma
        noise = args.reward_noise or ("none" if target.structure == "game" else "bernoulli")
        described = _describe(target)
        model_cfg = _model_config(args) if args.model is None else str(args.model)
        judged = True
    bar = tqdm(
        total=args.episodes,
        desc="algorithm 1",
        unit="episode",
        disable=not _progress(args),
        leave=False,
    )

    def tick(rec: EpisodeRecord) -> None:
        bar.update(1)
        shown = rec.value if judged else rec.predicted_value
        bar.set_postfix_str(f"samples={rec.samples} value={shown:.4g}")

    try:
        res = run_tesseract(
            target,
            gamma=gamma,
            n_episodes=args.episodes,
            episode_length=args.episode_length,
            n_chains=args.chains,
            reset=args.reset,
            reward_rank=args.fit_reward_rank,
            transition_rank=args.fit_transition_rank,
            q_rank=args.q_rank,
            internal_iterations=args.internal_iterations,
            delta=args.delta,
            method=args.method,
            method_options=method_options,
            warm_start=args.warm_start,
            behaviour=args.behaviour,
            temperature=args.temperature,
            reward_noise=noise or "bernoulli",
            n_jobs=_jobs(args),
            rng=run_rng,
            callback=tick,
        )
    finally:
        bar.close()
    payload: dict[str, Any] = {
        "command": "run",
        "seed": args.seed,
        "config": {
            "model": model_cfg,
            "episodes": args.episodes,
            "episode_length": args.episode_length,
            "chains": args.chains,
            "reset": args.reset,
            "fit_reward_rank": args.fit_reward_rank,
            "fit_transition_rank": args.fit_transition_rank,
            "q_rank": args.q_rank,
            "internal_iterations": args.internal_iterations,
            "delta": args.delta,
            "method": args.method,
            "method_options": method_options,
            "warm_start": args.warm_start,
            "behaviour": args.behaviour,
            "temperature": args.temperature,
            "reward_noise": noise,
            "gamma": gamma,
        },
        "model": target.config() if isinstance(target, MMDP) else None,
        "history": res.history_columns(),
        "final_actions": res.actions.tolist(),
        "optimal_values": None if res.optimal_value is None else res.optimal_value.tolist(),
    }
    head, rows = _run_rows(res, judged)
    lines = [described, _grid(head, rows)]
    if args.save_model is not None:
        out = save_model(
            res.model,
            args.save_model,
            n_samples=res.dataset.n_samples,
            seed=args.seed,
            metadata={"command": "run", "config": payload["config"]},
        )
        payload["saved_model"] = str(out)
        lines.append(f"wrote the final fitted model to {out}")
    if args.save_policy is not None:
        predicted = evaluate_policy(res.model, res.policy, gamma=gamma).v
        out = _write_policy(
            args.save_policy, res.policy, res.actions, predicted, tuple(res.model.action_shape)
        )
        payload["saved_policy"] = str(out)
        lines.append(f"wrote the greedy policy to {out} (values: the fitted model's)")
    _emit(args, payload, "\n".join(lines))
    return 0


def _fmt(x: Any) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float):
        return "inf" if math.isinf(x) else f"{x:.3g}"
    return str(x)


#: The extra figure shown beside the tightness of each check: (key of CheckRow.extra, label).
_CHECK_EXTRA = {
    "theorem1": ("sharp_tightness_max", "sharp max"),
    "corollary1": ("final_error_max", "final err"),
    "lemma1": ("eps_max", "eps max"),
    "theorem3": ("entrywise_tightness_max", "eps_inf tight"),
}


def _check_text(rep: CheckReport) -> str:
    lines = [f"{rep.name}: {rep.claim}"]
    if rep.name == "theorem2":
        for sw in rep.sweeps:
            label = "|U|" if sw.axis == "actions" else "n"
            fixed = f"n = {sw.fixed}" if sw.axis == "actions" else f"|U| = {sw.fixed}"
            lines.append(
                f"samples to reach relative error {_rep_target(sw)} against {label} ({fixed})"
            )
            head = (label, "D", "|U|^n", *(f"{m} N" for m in sw.points), "paper N0")
            first = next(iter(sw.points.values()))
            row = next(r for r in rep.rows if r.config["axis"] == sw.axis)
            rows = [
                (str(v), str(first[j].degrees_of_freedom), str(first[j].joint_actions))
                + tuple(_fmt(sw.points[m][j].needed) for m in sw.points)
                + (_fmt(row.extra["paper_n0"][j]),)
                for j, v in enumerate(sw.values)
            ]
            lines.append(_grid(head, rows))
            what = "a in N ~ |U|^a" if sw.axis == "actions" else "c in N ~ |U|^(c n)"
            fitted = ", ".join(
                f"{m} {_fmt(None if e is None else e.exponent)}" for m, e in sw.exponents.items()
            )
            refs = ", ".join(f"{k} {_fmt(v)}" for k, v in sw.reference.items())
            lines.append(f"fitted exponent {what}: {fitted}; reference: {refs}")
    else:
        key, label = _CHECK_EXTRA[rep.name]
        vac = rep.name in ("lemma1", "theorem3")  # results with a premise that can fail
        head = ("configuration", "instances", "violations", *("vacuous",) * vac)
        head += ("tight med", "tight max", label, "seed")
        rows = []
        for r in rep.rows:
            med, mx = r.tightness_stats()
            cfg = " ".join(f"{k}={v}" for k, v in r.config.items())
            seed = str(r.violating_seeds[0]) if r.violating_seeds else "-"
            cells: tuple[str, ...] = (cfg, str(r.instances), str(r.violations))
            cells += (str(r.extra.get("vacuous", 0)),) * vac
            rows.append((*cells, _fmt(med), _fmt(mx), _fmt(r.extra.get(key)), seed))
        lines.append(_grid(head, rows))
    lines.extend(rep.notes)
    lines.append(f"{rep.name}: {rep.instances} instances, {rep.violations} violations")
    violation = rep.first_violation()
    if violation is not None:
        bad_cfg, bad_seed = violation
        lines.append(f"VIOLATION at seed {bad_seed}, configuration {bad_cfg}")
    return "\n".join(lines)


def _rep_target(sw: Any) -> str:
    pts = next(iter(sw.points.values()))
    return _fmt(pts[0].target) if pts else "n/a"


def _cmd_check(args: argparse.Namespace) -> int:
    names = CHECK_NAMES if args.name == "all" else (args.name,)
    unused = [
        flag
        for flag, value, uses in (
            ("--agents", args.agents, set(CHECK_NAMES) - {"theorem2"}),
            ("--actions", args.actions, set(CHECK_NAMES) - {"theorem2"}),
            ("--states", args.states, set(CHECK_NAMES) - {"theorem2"}),
            ("--estimators", args.estimators, {"lemma1", "theorem3"}),
            ("--iterations", args.iterations, {"corollary1"}),
            ("--exponent-tol", args.exponent_tol, {"theorem2"}),
        )
        if value is not None and not uses & set(names)
    ]
    if unused:
        raise ValueError(f"{', '.join(unused)}: not used by 'check {args.name}'.")
    reports = []
    for name in names:
        bar = tqdm(desc=name, unit="instance", disable=not _progress(args), leave=False)

        def tick(done: int, total: int, bar: Any = bar) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        try:
            reports.append(
                run_check(
                    name,
                    quick=args.quick,
                    instances=args.instances,
                    seed=args.seed,
                    agents=args.agents,
                    actions=args.actions,
                    states=args.states,
                    estimators=args.estimators,
                    n_iter=args.iterations,
                    exponent_tol=0.25 if args.exponent_tol is None else args.exponent_tol,
                    progress=tick,
                )
            )
        finally:
            bar.close()
    payload = {
        "command": "check",
        "seed": args.seed,
        "config": {"name": args.name, "quick": args.quick, "instances": args.instances},
        "checks": [r.summary() for r in reports],
        "passed": all(r.passed for r in reports),
    }
    _emit(args, payload, "\n\n".join(_check_text(r) for r in reports))
    return 0 if payload["passed"] else 1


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


def _grid(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(head)]

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    line = fmt(head)
    return "\n".join([line, "-" * len(line), *(fmt(r) for r in rows)])


#: Exit statuses of `main` (also in ``--help`` and docs/cli.md).
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_MEMORY, EXIT_OVERFLOW, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130
EXIT_CODES_HELP = """exit status:
  0    success
  1    a run failed (a sweep's run, a theory check's violation)
  2    bad input: the one-line message names the parameter and what is allowed
  3    out of memory: the input asks for arrays larger than this machine holds
  4    numeric overflow: a number too large for the computation
  130  interrupted (Ctrl-C)
--debug (before the command) shows the traceback instead of the one-line message."""


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tesseract-mb`` console script; returns the exit status.

    Errors print one line (``tesseract-mb COMMAND: error: ...``) and return the statuses
    of `EXIT_CODES_HELP`; with ``--debug`` they propagate with their traceback.
    """
    parser = _build_parser()
    tokens = sys.argv[1:] if argv is None else list(argv)
    for tok in tokens:
        # argparse drops a value "--" given as --option=-- and keeps the default silently
        if isinstance(tok, str) and tok.startswith("--") and tok.endswith("=--"):
            parser.error(f"argument {tok[:-3]}: expected a value, got '--'")
    args = parser.parse_args(argv)
    if args.debug:
        return int(args.func(args))
    try:
        return int(args.func(args))
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except SweepRunError as exc:  # a run of a sweep failed: say which, without a traceback
        print(f"{PROG} {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_FAILED
    except (ValueError, TypeError, OSError) as exc:
        print(f"{PROG} {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as exc:  # a size no guard caught: one line, not a traceback
        print(
            f"{PROG} {args.command}: error: out of memory ({' '.join(str(exc).split())}); "
            "the input asks for arrays larger than this machine holds.",
            file=sys.stderr,
        )
        return EXIT_MEMORY
    except OverflowError as exc:  # e.g. an int too large for a C integer
        print(
            f"{PROG} {args.command}: error: numeric overflow ({' '.join(str(exc).split())}); "
            "a number given is too large for the computation.",
            file=sys.stderr,
        )
        return EXIT_OVERFLOW
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
