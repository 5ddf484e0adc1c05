"""The ``tesseract-mb`` command line: generate, sample, estimate, plan, run, check, experiment.

stdout carries only the result (a table, or JSON with ``--json`` recording the seed, the full
config and the package version); progress bars go to stderr and stay quiet when stderr is not
a terminal or with ``--quiet``. Bad input gives a one-line error and exit status 2, never a
traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from tqdm.auto import tqdm

from . import __version__
from .algorithm import EpisodeRecord, run_tesseract
from .checks import CHECK_NAMES, ESTIMATORS, CheckReport, run_check
from .estimators import fit_tabular, model_errors
from .estimators.als import ConvergenceWarning
from .estimators.convex import estimate_square_deal, unfolding_shape
from .estimators.model import InsufficientDataWarning, estimate_model
from .experiments import EXPERIMENTS, run_experiment
from .mmdp import MMDP, STRUCTURES, generate_mmdp, load_mmdp, save_mmdp, tensor_game
from .planning import bellman_iteration, evaluate_policy, policy_iteration
from .policies import random_policy, uniform_policy
from .sampling import REWARD_NOISES, Dataset, load_dataset, sample_transitions, save_dataset
from .sweep import SweepRunError

__all__ = ["main"]

PROG = "tesseract-mb"
METHODS: tuple[str, ...] = ("tabular", "rtpm", "als", "als-mom", "square-deal")
#: Largest square unfolding for which ``estimate`` runs the convex reference by default.
SQUARE_DEAL_MAX_ENTRIES = 20_000


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as a single line (no usage dump, no traceback)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}")
        return value

    return parse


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
        choices=(*STRUCTURES, "game"),
        default="mixture",
        help="transition structure, or the stateless tensor game (mixture)",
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
        type=_int_at_least(1),
        default=None,
        help="CP rank of R-hat(s) (default: the model's declared k1)",
    )
    g.add_argument(
        "--fit-transition-rank",
        type=_int_at_least(1),
        default=None,
        help="CP components of P-hat(s), intercept included (default: those of the model)",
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
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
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
        "behaviour policy and save them to an .npz dataset.",
    )
    p.add_argument("--model", "-m", type=Path, required=True, help="MMDP file from 'generate'")
    _add_sample_options(p, default_samples=10_000)
    p.add_argument(
        "--output",
        "-o",
        type=Path,
        default=Path("dataset.npz"),
        help="where to write the dataset (dataset.npz)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_sample)

    p = sub.add_parser(
        "estimate",
        help="estimate R and P from samples and report errors",
        description="Estimate R-hat and P-hat with every method and print their "
        "Frobenius errors against the true model. With no --model, an MMDP is "
        "generated from the model options; with no --data, samples are drawn.",
    )
    p.add_argument("--model", "-m", type=Path, default=None, help="MMDP file (else generated)")
    p.add_argument(
        "--data",
        "-d",
        type=Path,
        default=None,
        help="dataset file from 'sample' (else sampled; needs --model)",
    )
    _add_model_options(p)
    _add_sample_options(p, default_samples=20_000)
    g = p.add_argument_group("estimation")
    _add_fit_ranks(g)
    g.add_argument(
        "--fit-slice-rank",
        type=_int_at_least(1),
        default=None,
        help="rank of every slice P-hat(s, s') for rtpm (default: the model's declared k2)",
    )
    g.add_argument(
        "--fold-mode",
        choices=("contiguous", "chains", "random"),
        default="contiguous",
        help="how als-mom splits the samples into folds: blocks of the recording order "
        "(robust to a burst of bad data), groups of whole chains (robust to bad chains), or "
        "at random (contiguous)",
    )
    g.add_argument(
        "--square-deal-max-entries",
        type=_int_at_least(1),
        default=SQUARE_DEAL_MAX_ENTRIES,
        help="run the convex reference only if its dense square unfolding has at most this "
        f"many entries ({SQUARE_DEAL_MAX_ENTRIES})",
    )
    g.add_argument(
        "--folds",
        type=_int_at_least(3),
        default=5,
        help="median-of-means folds M of als-mom (5)",
    )
    p.add_argument(
        "--method",
        type=_methods,
        default=list(METHODS),
        help=f"comma-separated methods to run, from: {', '.join(METHODS)} (all)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_estimate)

    p = sub.add_parser(
        "plan",
        help="evaluate a policy and find the optimal one on a saved or generated MMDP",
        description="Plan in CP form on the true MMDP: exact evaluation of a factorised "
        "policy, optionally the rank-k iteration Q <- Pi_k T^pi Q with its error to Q^pi at "
        "every step, and policy iteration to the optimal greedy joint actions.",
    )
    p.add_argument("--model", "-m", type=Path, default=None, help="MMDP file (else generated)")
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
    _add_common(p)
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser(
        "run",
        help="run Algorithm 1 (model-based Tesseract) on an MMDP or a tensor game",
        description="Algorithm 1: rollouts with the behaviour policy, CP estimation of "
        "R-hat and P-hat from all samples, internal Bellman iterations, greedy improvement; "
        "prints one row per episodic iteration, judged on the true model.",
    )
    p.add_argument("--model", "-m", type=Path, default=None, help="MMDP file (else generated)")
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
        choices=("als", "als-mom", "rtpm"),
        default="als",
        help="estimator of R-hat and P-hat (als)",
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
        choices=ESTIMATORS,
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
        help="where NAME.csv, NAME.png and NAME.svg go (experiments/results)",
    )
    p.add_argument(
        "--seeds", type=_int_at_least(1), default=None, help="instances per configuration"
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
        return uniform_policy(ns, n, u)
    delta = 0.5 / u if args.delta is None else args.delta
    return random_policy(ns, n, u, delta=delta, rng=rng)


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
    mmdp = load_mmdp(args.model)
    (rng,) = _streams(args.seed, 1)
    data = _sample(args, mmdp, rng)
    path = save_dataset(data, args.output)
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


def _describe(mmdp: MMDP) -> str:
    c = mmdp.config()
    return (
        f"{c['n_agents']} agents x {c['n_actions']} actions ({mmdp.n_joint_actions:.3g} joint "
        f"actions), {c['n_states']} states, k1={c['reward_rank']}, k2={c['transition_rank']}, "
        f"structure={c['structure']}, gamma={c['gamma']}"
    )


def _cmd_estimate(args: argparse.Namespace) -> int:
    if args.data is not None and args.model is None:
        raise ValueError("--data needs --model: errors are measured against the true MMDP.")
    model_rng, sample_rng = _streams(args.seed, 2)
    mmdp = load_mmdp(args.model) if args.model is not None else _make_model(args, model_rng)
    if args.data is not None:
        data = load_dataset(args.data)
        if (data.n_states, data.n_agents, data.n_actions) != (
            mmdp.n_states,
            mmdp.n_agents,
            mmdp.n_actions,
        ):
            raise ValueError(
                f"--data {args.data} has |S|, n, |U| = {data.n_states}, {data.n_agents}, "
                f"{data.n_actions} but --model has {mmdp.n_states}, {mmdp.n_agents}, "
                f"{mmdp.n_actions}."
            )
    else:
        data = _sample(args, mmdp, sample_rng)

    rows = []
    k1 = args.fit_reward_rank or mmdp.reward_rank
    k2 = args.fit_transition_rank or int(mmdp.transition_weights.shape[1])
    fit_rng = np.random.default_rng(np.random.SeedSequence(args.seed).spawn(3)[2])
    bar = tqdm(
        args.method, desc="estimating", unit="method", disable=not _progress(args), leave=False
    )
    skipped = []
    for method in bar:
        bar.set_postfix_str(method)
        if method == "square-deal":
            rows_, cols_ = unfolding_shape(mmdp.action_shape)
            if rows_ * cols_ > args.square_deal_max_entries:
                skipped.append(
                    f"square-deal skipped: its square unfolding is {rows_} x {cols_} "
                    f"(> --square-deal-max-entries {args.square_deal_max_entries})"
                )
                continue
        start = time.perf_counter()
        estimate = _fit(method, data, mmdp, k1, k2, args, fit_rng)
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
        },
        "model": mmdp.config(),
        "state_counts": data.state_counts().tolist(),
        "results": rows,
        "skipped": skipped,
    }
    _emit(args, payload, "\n".join([_describe(mmdp), _table(rows), *skipped]))
    return 0


def _fit(
    method: str,
    data: Dataset,
    mmdp: MMDP,
    k1: int,
    k2: int,
    args: argparse.Namespace,
    rng: np.random.Generator,
) -> Any:
    if method == "tabular":
        return fit_tabular(data)
    if method == "square-deal":
        return estimate_square_deal(data, max_entries=args.square_deal_max_entries, rng=rng)
    with warnings.catch_warnings():
        # Fallback states are listed in the JSON diagnostics; the table is not the place.
        warnings.simplefilter("ignore", InsufficientDataWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        return estimate_model(
            data,
            reward_rank=k1,
            transition_rank=k2,
            method=method,
            n_folds=args.folds,
            fold_mode=args.fold_mode,
            slice_rank=args.fit_slice_rank or mmdp.transition_rank,
            rng=rng,
        )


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
    """The MMDP of plan / run: from --model (its discount overridden by an explicit --gamma)
    or generated from the model options (--game tensor: the tensor game)."""
    if getattr(args, "game", None) == "tensor":
        if args.model is not None:
            raise ValueError(
                "--game tensor generates the game; it cannot be combined with --model."
            )
        args.structure = "game"
    if args.model is None:
        return _make_model(args, rng)
    mmdp = load_mmdp(args.model)
    if args.gamma is not None and args.gamma != mmdp.gamma:
        mmdp = dataclasses.replace(mmdp, gamma=args.gamma)
    return mmdp


def _cmd_plan(args: argparse.Namespace) -> int:
    model_rng, policy_rng, plan_rng = _streams(args.seed, 3)
    mmdp = _model_for(args, model_rng)
    ns, n, nu = mmdp.n_states, mmdp.n_agents, mmdp.n_actions
    if args.policy == "uniform":
        pi = uniform_policy(ns, n, nu)
    else:
        pi = random_policy(ns, n, nu, delta=0.5 / nu, rng=policy_rng)
    start = time.perf_counter()
    ev = evaluate_policy(mmdp, pi)
    payload: dict[str, Any] = {
        "command": "plan",
        "seed": args.seed,
        "config": {
            "model": _model_config(args) if args.model is None else str(args.model),
            "policy": args.policy,
            "rank": args.rank,
            "iterations": args.iterations,
        },
        "model": mmdp.config(),
        "evaluation": {
            "values": ev.v.tolist(),
            "q_components": [int(q.weights.shape[0]) for q in ev.q],
            "seconds": time.perf_counter() - start,
        },
    }
    lines = [
        _describe(mmdp),
        f"V^pi ({args.policy} policy, exact, Q^pi(s) of rank <= "
        f"{max(int(q.weights.shape[0]) for q in ev.q)}): " + _vec(ev.v),
    ]
    if args.rank is not None:
        it = bellman_iteration(mmdp, pi, args.rank, n_iter=args.iterations, rng=plan_rng)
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
            pi_res = policy_iteration(mmdp, rng=plan_rng)
        exact = mmdp.n_joint_actions <= 10**6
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
    _emit(args, payload, "\n".join(lines))
    return 0


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


def _cmd_run(args: argparse.Namespace) -> int:
    model_rng, run_rng = _streams(args.seed, 2)
    mmdp = _model_for(args, model_rng)
    noise = args.reward_noise or ("none" if mmdp.structure == "game" else "bernoulli")
    bar = tqdm(
        total=args.episodes,
        desc="algorithm 1",
        unit="episode",
        disable=not _progress(args),
        leave=False,
    )

    def tick(rec: EpisodeRecord) -> None:
        bar.update(1)
        bar.set_postfix_str(f"samples={rec.samples} value={rec.value:.4g}")

    try:
        res = run_tesseract(
            mmdp,
            n_episodes=args.episodes,
            episode_length=args.episode_length,
            n_chains=args.chains,
            reward_rank=args.fit_reward_rank,
            transition_rank=args.fit_transition_rank,
            q_rank=args.q_rank,
            internal_iterations=args.internal_iterations,
            delta=args.delta,
            method=args.method,
            behaviour=args.behaviour,
            temperature=args.temperature,
            reward_noise=noise,
            rng=run_rng,
            callback=tick,
        )
    finally:
        bar.close()
    payload = {
        "command": "run",
        "seed": args.seed,
        "config": {
            "model": _model_config(args) if args.model is None else str(args.model),
            "episodes": args.episodes,
            "episode_length": args.episode_length,
            "chains": args.chains,
            "fit_reward_rank": args.fit_reward_rank,
            "fit_transition_rank": args.fit_transition_rank,
            "q_rank": args.q_rank,
            "internal_iterations": args.internal_iterations,
            "delta": args.delta,
            "method": args.method,
            "behaviour": args.behaviour,
            "temperature": args.temperature,
            "reward_noise": noise,
        },
        "model": mmdp.config(),
        "history": res.history_columns(),
        "final_actions": res.actions.tolist(),
        "optimal_values": None if res.optimal_value is None else res.optimal_value.tolist(),
    }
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
    text = "\n".join([_describe(mmdp), _grid(head, rows)])
    _emit(args, payload, text)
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
            cells = (cfg, str(r.instances), str(r.violations))
            cells += (str(r.extra.get("vacuous", 0)),) * vac
            rows.append((*cells, _fmt(med), _fmt(mx), _fmt(r.extra.get(key)), seed))
        lines.append(_grid(head, rows))
    lines.extend(rep.notes)
    lines.append(f"{rep.name}: {rep.instances} instances, {rep.violations} violations")
    first = rep.first_violation()
    if first is not None:
        cfg, seed = first
        lines.append(f"VIOLATION at seed {seed}, configuration {cfg}")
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
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    line = fmt(head)
    return "\n".join([line, "-" * len(line), *(fmt(r) for r in rows)])


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tesseract-mb`` console script; returns the exit status."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except SweepRunError as exc:  # a run of a sweep failed: say which, without a traceback
        print(f"{PROG} {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except (ValueError, TypeError, OSError) as exc:
        print(f"{PROG} {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
