"""The ``run`` command: Algorithm 1 on an MMDP, a tensor game or the user's environment."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..algorithm import EpisodeRecord, run_tesseract
from ..estimators.files import load_model, save_model
from ..mmdp import MMDP
from ..planning import evaluate_policy
from ..sampling import REWARD_NOISES
from ._options import (
    _add_common,
    _add_estimator_options,
    _add_fit_ranks,
    _add_model_options,
    _method_options,
)
from ._shared import (
    _check_auto_ranks,
    _check_output,
    _describe,
    _emit,
    _fmt,
    _grid,
    _jobs,
    _make_model,
    _model_config,
    _progress,
    _streams,
    _write_policy,
)
from ._types import METHODS, _float_in, _int_at_least


def add_parser(sub: Any) -> None:
    """The ``run`` command's options, added to the subcommands ``sub``."""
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
    _add_env_options(p)
    _add_run_outputs(p)
    p.add_argument(
        "--game",
        choices=("tensor",),
        default=None,
        help="play the stateless tensor game of Appendix C.3 (same as --structure game; "
        "--states, --transition-rank and --gamma do not apply)",
    )
    _add_model_options(p)
    g = p.add_argument_group("algorithm 1")
    _add_iteration_options(g)
    _add_behaviour_options(g)
    _add_estimator_options(p.add_argument_group("estimator options"))
    _add_common(p)
    p.set_defaults(func=_cmd_run)


def _add_env_options(p: argparse.ArgumentParser) -> None:
    """``--env``, your environment, and how its states and team reward are read."""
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


def _add_run_outputs(p: argparse.ArgumentParser) -> None:
    """Where the final fitted model and greedy policy are written."""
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


def _add_iteration_options(g: Any) -> None:
    """The episodic iterations: episodes, fit ranks, internal iterations, action floor."""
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


def _add_behaviour_options(g: Any) -> None:
    """The estimator, resets, warm starts, the behaviour policy and the reward noise."""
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
    from .. import envs  # PettingZoo and Gymnasium are imported only for --env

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


@dataclasses.dataclass(frozen=True)
class _Target:
    """What ``run`` acts in (an MMDP or your environment) and how its rows are shown."""

    env: Any
    gamma: float
    noise: str | None  # the reward noise; None: the environment reports its own rewards
    described: str
    config: Any  # the "model" entry of the JSON config: the model options, a file or --env
    judged: bool  # rows judged on the true model (an MMDP), else what can be seen


def _check_run_args(args: argparse.Namespace) -> None:
    """Fail before the work: unwritable outputs, options of --env without it."""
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


def _run_target(args: argparse.Namespace, rng: np.random.Generator) -> _Target:
    """Your environment (--env), or the MMDP of `_model_for`."""
    if args.env is not None:
        if args.model is not None or args.game is not None:
            raise ValueError("--env runs your environment; it excludes --model and --game.")
        env: Any = _user_environment(args)
        gamma = 0.9 if args.gamma is None else args.gamma
        described = (
            f"{type(env).__name__}: {env.n_agents} agents x {list(env.action_shape)} "
            f"actions, {env.n_states} states, gamma={gamma}"
        )
        model_cfg: Any = {"env": args.env, "env_kwargs": args.env_kwargs}
        return _Target(env, gamma, None, described, model_cfg, judged=False)
    mmdp = _model_for(args, rng)
    noise = args.reward_noise or ("none" if mmdp.structure == "game" else "bernoulli")
    model_cfg = _model_config(args) if args.model is None else str(args.model)
    return _Target(mmdp, mmdp.gamma, noise, _describe(mmdp), model_cfg, judged=True)


def _run_algorithm(
    args: argparse.Namespace,
    target: _Target,
    method_options: dict[str, Any],
    rng: np.random.Generator,
) -> Any:
    """Algorithm 1 on the target, with a progress bar of its episodic iterations."""
    bar = tqdm(
        total=args.episodes,
        desc="algorithm 1",
        unit="episode",
        disable=not _progress(args),
        leave=False,
    )

    def tick(rec: EpisodeRecord) -> None:
        bar.update(1)
        shown = rec.value if target.judged else rec.predicted_value
        bar.set_postfix_str(f"samples={rec.samples} value={shown:.4g}")

    try:
        return run_tesseract(
            target.env,
            gamma=target.gamma,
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
            reward_noise=target.noise or "bernoulli",
            n_jobs=_jobs(args),
            rng=rng,
            callback=tick,
        )
    finally:
        bar.close()


def _run_config(
    args: argparse.Namespace, target: _Target, method_options: dict[str, Any]
) -> dict[str, Any]:
    """The "config" entry of run's JSON (also the saved model's metadata)."""
    return {
        "model": target.config,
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
        "reward_noise": target.noise,
        "gamma": target.gamma,
    }


def _save_run(
    args: argparse.Namespace, res: Any, gamma: float, payload: dict[str, Any], lines: list[str]
) -> None:
    """--save-model and --save-policy: each file written, named in the payload and the text."""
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
    _check_run_args(args)
    target = _run_target(args, model_rng)
    res = _run_algorithm(args, target, method_options, run_rng)
    payload: dict[str, Any] = {
        "command": "run",
        "seed": args.seed,
        "config": _run_config(args, target, method_options),
        "model": target.env.config() if isinstance(target.env, MMDP) else None,
        "history": res.history_columns(),
        "final_actions": res.actions.tolist(),
        "optimal_values": None if res.optimal_value is None else res.optimal_value.tolist(),
    }
    head, rows = _run_rows(res, target.judged)
    lines = [target.described, _grid(head, rows)]
    _save_run(args, res, target.gamma, payload, lines)
    _emit(args, payload, "\n".join(lines))
    return 0
