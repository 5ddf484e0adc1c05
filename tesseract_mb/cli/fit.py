"""The ``fit`` command: a model fitted to logged transitions, reported on and saved."""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path
from typing import Any

from .._memory import trimming
from ..estimators.als import paged_fits
from ..estimators.files import save_model
from ..estimators.heldout import score_heldout
from ..estimators.registry import Estimator, chooses_ranks, fit_model, get_estimator
from ..protocols import Model
from ._fit_data import FitData, load_fit_data
from ._options import _add_common, _add_data_options, _add_estimator_options, _method_options
from ._shared import (
    DEFAULT_FIT_RANK,
    PROG,
    _check_auto_ranks,
    _check_output,
    _emit,
    _fit_stream,
    _heldout_table,
    _jobs,
    _quiet_fits,
    _report_stream,
    _runnable,
)
from ._types import METHODS, _float_in, _int_at_least, _rank_or_auto

DESCRIPTION = (
    "Fit a model to transitions logged from your own system (CSV, Parquet or a dataset "
    ".npz), with no ground truth: about a --holdout fraction of the rows is set aside (each "
    "row by a hash of its place in the log and --seed, so the split is the same however the "
    "log is read), the method and the tabular baseline are fitted on the rest and scored on "
    "it (reward RMSE, next-state log-likelihood, next-state TV error), then the method is "
    "refitted on all transitions and saved to --output for 'plan'."
)


def add_parser(sub: Any) -> None:
    """The ``fit`` command's options, added to the subcommands ``sub``."""
    p = sub.add_parser(
        "fit",
        help="fit R-hat and P-hat to logged transitions, report held-out metrics, save the model",
        description=DESCRIPTION,
    )
    p.add_argument(
        "--data",
        "-d",
        type=Path,
        required=True,
        help="transitions: .csv, .parquet or .npz; Parquet may be a quoted glob of files read "
        "as one log ('logs/*.parquet')",
    )
    p.add_argument(
        "--output", "-o", type=Path, required=True, help="where to write the fitted model (.npz)"
    )
    _add_data_options(p)
    _add_scale_options(p)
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


def _add_scale_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "large logs (Parquet, methods fitting from grouped sums: tabular, rtpm, als)",
        "A Parquet log is read a chunk at a time and grouped per (state, joint action); the "
        "fit then runs on the grouped sums. See docs/large-datasets.md.",
    )
    g.add_argument(
        "--chunk-rows",
        type=_int_at_least(1),
        default=None,
        help="rows read and grouped at a time (default: what fits in 1 GiB, "
        "about 1.5 million rows for 6 agents); the model is the same for every value",
    )
    g.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="group the row groups on this Dask cluster (e.g. tcp://10.0.0.5:8786); its "
        "workers must see the files at the same paths",
    )
    g.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=None,
        help="group the row groups on a local Dask cluster of this many workers (threads of "
        "this process: no copies between them)",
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


def _ranks_text(est: Estimator, k1: int | str, k2: int | str, model: Model) -> str:
    """The ranks of the saved model: given, chosen per state (auto), or none."""
    ranks = f"ranks {k1}/{k2}" if est.uses_ranks else "no ranks"
    if k1 == "auto":
        chosen = model.diagnostics  # type: ignore[attr-defined]
        ranks = (
            f"ranks chosen per state: R-hat {chosen.reward_ranks.tolist()}, P-hat "
            f"{chosen.transition_ranks.tolist()} components"
        )
    return ranks


def _fit_config(
    args: argparse.Namespace, k1: int | str, k2: int | str, options: dict[str, Any]
) -> dict[str, Any]:
    """The "config" entry of fit's JSON."""
    return {
        "data": str(args.data),
        "method": args.method,
        "reward_rank": k1,
        "transition_rank": k2,
        "holdout": args.holdout,
        "gamma": args.gamma,
        "options": options,
    }


def _refit(
    args: argparse.Namespace,
    method: str,
    data: FitData,
    k1: int | str,
    k2: int | str,
    options: dict[str, Any],
) -> tuple[Model, float]:
    """The method refitted on all of the log, and its seconds."""
    start = time.perf_counter()
    with _quiet_fits():
        model = fit_model(
            method,
            data.take_whole(),
            reward_rank=k1,
            transition_rank=k2,
            gamma=args.gamma,
            n_jobs=_jobs(args),
            rng=_fit_stream(args.seed, method),
            **options,
        )
    return model, time.perf_counter() - start


def _paged(data: FitData) -> contextlib.AbstractContextManager[Any]:
    """A streamed log's large ALS problems keep their arrays in its temporary directory,
    beside its stored groupings (`paged_fits`), so a fit's memory does not grow with them."""
    if data.store is None:
        return contextlib.nullcontext()
    return paged_fits(data.store.name)


def _cmd_fit(args: argparse.Namespace) -> int:
    _check_output(args.output, inputs=[args.data], suffixes=[".npz"])
    method = args.method
    options = _method_options(args, [method])
    est = get_estimator(method)
    k1, k2 = _default_ranks(method, args.reward_rank, args.transition_rank, options[method])
    _check_auto_ranks(k1, k2, [method], "--reward-rank", "--transition-rank")
    # closing: a streamed log's stored groupings are removed, whatever happens
    # trimming: the pass's and the fits' freed memory handed back as they go (glibc)
    with (
        trimming(),
        contextlib.closing(load_fit_data(args, method, options[method])) as data,
        _paged(data),
    ):
        _, skipped = _runnable([method], data.train, options)
        if skipped:
            raise ValueError(skipped[0].replace(" skipped:", " cannot run:"))
        rep = score_heldout(
            data.train,
            data.test,
            [method],
            holdout=args.holdout,
            reward_rank=k1,
            transition_rank=k2,
            options=options,
            n_jobs=_jobs(args),
            rng=_report_stream(args.seed),
        )
        model, seconds = _refit(args, method, data, k1, k2, options[method])
        meta = {
            "command": "fit",
            "data": str(args.data),
            "options": options[method],
            "heldout": rep.summary(),
        }
        path = save_model(
            model, args.output, n_samples=data.n_samples, seed=args.seed, metadata=meta
        )
        ranks = _ranks_text(est, k1, k2, model)
        plan = f"{PROG} plan --model {path}" + ("" if args.gamma is not None else " --gamma 0.9")
        lines = [
            data.describe,
            f"held out {rep.n_test} transitions (--holdout {args.holdout:g}), fitted on "
            f"{rep.n_train}:",
            _heldout_table(rep),
            rep.comparison(method),
            f"wrote {path}: {method} ({ranks}) refitted on all {data.n_samples} transitions in "
            f"{seconds:.2f} s; plan on it with: {plan}",
        ]
        payload = {
            "command": "fit",
            "seed": args.seed,
            "config": _fit_config(args, k1, k2, options[method]),
            "data": data.summary,
            "heldout": rep.summary(),
            "output": str(path),
            "seconds": seconds,
        }
    _emit(args, payload, "\n".join(line for line in lines if line))
    return 0
