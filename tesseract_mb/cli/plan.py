"""The ``plan`` command: evaluation, rank-k iteration and policy iteration on a model."""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import _parallel
from ..estimators.files import load_model
from ..exceptions import ConvergenceWarning
from ..mmdp import MMDP
from ..planning import bellman_iteration, evaluate_policy, policy_iteration
from ..policies import random_policy, uniform_policy
from ..protocols import Model
from ._options import _add_common, _add_model_options
from ._shared import (
    _check_output,
    _describe,
    _emit,
    _make_model,
    _model_config,
    _streams,
    _write_policy,
)
from ._types import _int_at_least


def add_parser(sub: Any) -> None:
    """The ``plan`` command's options, added to the subcommands ``sub``."""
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


def _plan_policy(args: argparse.Namespace, model: Model, rng: np.random.Generator) -> np.ndarray:
    """The factorised policy --policy names: uniform, or random with an action floor."""
    ns, shape = model.n_states, tuple(model.action_shape)
    n, nu = len(shape), max(shape)
    if args.policy == "uniform":
        return uniform_policy(ns, n, shape)
    return random_policy(ns, n, shape, delta=0.5 / nu, rng=rng)


def _plan_iteration(
    args: argparse.Namespace, model: Model, pi: np.ndarray, gamma: float, rng: np.random.Generator
) -> tuple[dict[str, Any], str]:
    """Q <- Pi_k T^pi Q at rank --rank: its JSON entry and its line."""
    it = bellman_iteration(model, pi, args.rank, gamma=gamma, n_iter=args.iterations, rng=rng)
    entry = {
        "rank": args.rank,
        "errors": it.errors.tolist(),
        "changes": it.changes.tolist(),
        "projection_errors": it.projection_errors.tolist(),
    }
    line = (
        f"Q <- Pi_{args.rank} T^pi Q, {it.n_iter} iterations: ||Q_t - Q^pi|| from "
        f"{it.errors[0]:.4g} to {it.errors[-1]:.4g} (largest relative Pi_k error "
        f"{it.projection_errors.max():.3g})"
    )
    return entry, line


def _plan_improve(
    model: Model, gamma: float, rng: np.random.Generator
) -> tuple[Any, dict[str, Any], list[str]]:
    """Policy iteration: its result, its JSON entry and its lines (the actions of each state)."""
    start = time.perf_counter()
    with _parallel.suppress(ConvergenceWarning):  # reported in the JSON ("converged")
        pi_res = policy_iteration(model, gamma=gamma, rng=rng)
    exact = math.prod(tuple(model.action_shape)) <= 10**6
    entry = {
        "values": pi_res.evaluation.v.tolist(),
        "actions": pi_res.actions.tolist(),
        "iterations": pi_res.n_iter,
        "converged": pi_res.converged,
        "exact_greedy": exact,
        "seconds": time.perf_counter() - start,
    }
    how = "exact greedy steps" if exact else "best-response greedy steps (local optimum)"
    lines = [f"policy iteration ({pi_res.n_iter} steps, {how}): V = " + _vec(pi_res.evaluation.v)]
    for s in range(model.n_states):
        lines.append(f"  state {s}: joint action {pi_res.actions[s].tolist()}")
    return pi_res, entry, lines


def _cmd_plan(args: argparse.Namespace) -> int:
    model_rng, policy_rng, plan_rng = _streams(args.seed, 3)
    if args.policy_output is not None:
        _check_output(args.policy_output, inputs=[args.model], suffixes=[".npz", ".csv"])
        if args.no_improve:
            raise ValueError("--policy-output writes the greedy policy; drop --no-improve.")
    model, gamma = _plan_model(args, model_rng)
    pi = _plan_policy(args, model, policy_rng)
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
        entry, line = _plan_iteration(args, model, pi, gamma, plan_rng)
        payload["iteration"] = entry
        lines.append(line)
    if not args.no_improve:
        pi_res, entry, improved = _plan_improve(model, gamma, plan_rng)
        payload["policy_iteration"] = entry
        lines.extend(improved)
        if args.policy_output is not None:
            shape = tuple(model.action_shape)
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


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
