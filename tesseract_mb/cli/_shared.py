"""Helpers of several commands: streams, models, samples, output checks, tables, output."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__, _parallel
from .._io import atomic_write, check_replaceable
from .._parallel import available_cores
from ..estimators.heldout import HeldoutReport, heldout_report
from ..estimators.model import MAX_JOBS
from ..estimators.registry import get_estimator
from ..exceptions import ConvergenceWarning, InsufficientDataWarning
from ..logs import read_transitions, transition_format
from ..mmdp import MMDP, generate_mmdp, tensor_game
from ..policies import random_policy, uniform_policy
from ..protocols import Model
from ..sampling import Dataset, sample_transitions
from ._types import METHODS

PROG = "tesseract-mb"
#: Format tag of the greedy-policy files that ``plan --policy-output`` writes.
POLICY_FORMAT = "tesseract-mb/policy"
#: What ``fit`` and ``estimate --data`` without a model fit when no ranks are given.
DEFAULT_FIT_RANK = 2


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
    with _parallel.suppress(InsufficientDataWarning, ConvergenceWarning):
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


def _fmt(x: Any) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float):
        return "inf" if math.isinf(x) else f"{x:.3g}"
    return str(x)


def _grid(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(head)]

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    line = fmt(head)
    return "\n".join([line, "-" * len(line), *(fmt(r) for r in rows)])
