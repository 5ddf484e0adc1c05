"""The ``estimate`` command: every method's fit, judged on the true model or held out."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..estimators.judge import fit_and_judge
from ..estimators.registry import get_estimator
from ..mmdp import MMDP, load_mmdp
from ..sampling import Dataset
from ._options import (
    _add_common,
    _add_data_options,
    _add_estimator_options,
    _add_fit_ranks,
    _add_model_options,
    _add_sample_options,
    _method_options,
)
from ._shared import (
    DEFAULT_FIT_RANK,
    _check_auto_ranks,
    _describe,
    _describe_data,
    _emit,
    _fit_stream,
    _grid,
    _heldout,
    _heldout_table,
    _jobs,
    _make_model,
    _model_config,
    _progress,
    _read_data,
    _runnable,
    _sample,
    _sample_config,
    _streams,
)
from ._types import METHODS, _float_in, _methods


def add_parser(sub: Any) -> None:
    """The ``estimate`` command's options, added to the subcommands ``sub``."""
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


def _estimate_data(args: argparse.Namespace, mmdp: MMDP, rng: np.random.Generator) -> Dataset:
    """--data (sized like the model, else an error), or transitions sampled from the model."""
    if args.data is None:
        return _sample(args, mmdp, rng)
    data = _read_data(args, mmdp)
    if (data.n_states, data.action_shape) != (mmdp.n_states, mmdp.action_shape):
        raise ValueError(
            f"--data {args.data} has |S| = {data.n_states} and joint actions "
            f"{data.action_shape} but --model has {mmdp.n_states} and {mmdp.action_shape}."
        )
    return data


def _true_model_defaults(options: dict[str, dict[str, Any]], mmdp: MMDP) -> None:
    """The options whose default comes from the true model, set where not given."""
    for method, opts in options.items():
        for opt in get_estimator(method).options:
            if opt.default_from is not None:
                opts.setdefault(opt.name, getattr(mmdp, opt.default_from))


def _estimate_rows(
    args: argparse.Namespace,
    mmdp: MMDP,
    data: Dataset,
    methods: Sequence[str],
    options: dict[str, dict[str, Any]],
) -> list[dict[str, Any]]:
    """Each method fitted to ``data`` and judged on the true model: a row of errors each."""
    rows = []
    k1 = args.fit_reward_rank or mmdp.reward_rank
    k2 = args.fit_transition_rank or int(mmdp.transition_weights.shape[1])
    bar = tqdm(methods, desc="estimating", unit="method", disable=not _progress(args), leave=False)
    for method in bar:
        bar.set_postfix_str(method)
        judged = fit_and_judge(
            method,
            data,
            mmdp,
            reward_rank=k1,
            transition_rank=k2,
            n_jobs=_jobs(args),
            rng=_fit_stream(args.seed, method),
            **options[method],
        )
        estimate = judged.model
        diag = estimate.diagnostics.summary() if hasattr(estimate, "diagnostics") else None
        rows.append(
            {
                "method": method,
                "samples": data.n_samples,
                **judged.errors.summary(),
                "seconds": judged.seconds,
                "diagnostics": diag,
            }
        )
    return rows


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
    data = _estimate_data(args, mmdp, sample_rng)
    _true_model_defaults(options, mmdp)
    methods, skipped = _runnable(args.method, data, options)
    if not methods:
        raise ValueError(
            "every method was skipped: " + "; ".join(" ".join(x.split()) for x in skipped)
        )
    rows = _estimate_rows(args, mmdp, data, methods, options)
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
