"""``sample-vs-error``: relative Frobenius errors of R-hat and P-hat against the number of
samples for tabular, RTPM, ALS and ALS + median-of-means, with the parametric floor."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..cp import CPTensor, inner_rank1
from ..estimators.judge import fit_and_judge
from ..estimators.model import degrees_of_freedom
from ..mmdp import MMDP, generate_mmdp
from ..policies import uniform_policy
from ..sampling import sample_transitions
from ..sparse import frobenius_norm
from ..sweep import run_seed
from ._plotting import finish_axes
from ._spec import _Spec

#: The registered estimators (`tesseract_mb.estimators.registry`) the sample-vs-error sweep
#: compares: the dense convex reference is left out (it cannot reach the sweep's sizes).
SAMPLE_METHODS: tuple[str, ...] = ("tabular", "rtpm", "als", "als-mom")


def _model(config: dict[str, Any]) -> MMDP:
    """The MMDP of one instance: fixed by the configuration's model fields and model_seed."""
    return generate_mmdp(
        int(config["agents"]),
        int(config["actions"]),
        int(config["states"]),
        reward_rank=int(config["rank"]),
        transition_rank=int(config["rank"]),
        gamma=float(config.get("gamma", 0.9)),
        rng=int(config["model_seed"]),
    )


def _bernoulli_variance(r: CPTensor) -> float:
    """mean over joint actions of R (1 - R) = mean(R) - mean(R^2), in CP form."""
    shape = [f.shape[0] for f in r.factors]
    total = float(np.prod(shape, dtype=float))
    mean = inner_rank1(r, [np.ones(s) for s in shape]) / total
    return mean - frobenius_norm(r) ** 2 / total


def sample_vs_error_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """Errors of one estimator at one sample count on one instance (a sweep run).

    The MMDP depends on ``model_seed`` only and the samples on (model_seed, samples), so
    every method sees the same instance and the same data at the same N; ``seed`` drives the
    fit. Also records the parametric floor sqrt(sum_s sigma_s^2 D |U|^n / N_s) / ||R||_F,
    sigma_s^2 = mean R(s)(1 - R(s)) (Bernoulli rewards) and N_s the samples in state s: the
    error of a least-squares fit of D parameters (issue 3's sqrt(sigma^2 D / N) / rms(R)).
    """
    m = _model(config)
    n, u, ns, k = m.n_agents, m.n_actions, m.n_states, int(config["rank"])
    n_samples = int(config["samples"])
    data_seq = np.random.SeedSequence(int(config["model_seed"]), spawn_key=(n_samples,))
    data = sample_transitions(
        m, uniform_policy(ns, n, u), n_samples, rng=np.random.default_rng(data_seq)
    )
    err = fit_and_judge(
        str(config["method"]),
        data,
        m,
        reward_rank=k,
        transition_rank=k,
        rng=np.random.default_rng(seed),
    ).errors
    d = degrees_of_freedom(k, n, u)
    counts = np.maximum(data.state_counts(), 1)
    var = np.array([_bernoulli_variance(m.reward(s)) for s in range(ns)])
    r_norm = math.sqrt(sum(frobenius_norm(m.reward(s)) ** 2 for s in range(ns)))
    # Each entry's error variance is sigma^2 D / N_s under a uniform design, so the squared
    # Frobenius error over the |U|^n entries is sigma^2 D |U|^n / N_s.
    joint = float(u) ** n
    floor = math.sqrt(float(np.sum(var * d * joint / counts))) / r_norm
    return {
        "reward_relative": err.reward_relative,
        "transition_relative": err.transition_relative,
        "reward_floor": floor,
        "degrees_of_freedom": d,
    }


def _sample_vs_error_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    n, u, ns, k = (3, 4, 2, 2) if quick else (4, 6, 2, 2)
    d = degrees_of_freedom(k, n, u) * ns
    multiples = (5, 20, 80, 320) if quick else (5, 10, 20, 40, 80, 160, 320, 640, 1280, 2560)
    out = []
    for inst in range(seeds):
        model_seed = run_seed(root, {"experiment": "sample-vs-error", "n": n, "u": u}, inst)
        for mult in multiples:
            for method in SAMPLE_METHODS:
                out.append(
                    {
                        "method": method,
                        "samples": int(mult * d),
                        "agents": n,
                        "actions": u,
                        "states": ns,
                        "rank": k,
                        "instance": inst,
                        "model_seed": model_seed,
                    }
                )
    return out


def _plot_sample_vs_error(rows: list[dict[str, str]], ax_pair: Any) -> None:
    ax_r, ax_p = ax_pair
    for method in SAMPLE_METHODS:
        sel = [r for r in rows if r["method"] == method]
        if not sel:
            continue
        for ax, key in ((ax_r, "reward_relative"), (ax_p, "transition_relative")):
            xs, med, lo, hi = _bands(sel, "samples", key)
            (line,) = ax.plot(xs, med, marker="o", label=method)
            ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
    xs, med, _, _ = _bands(rows, "samples", "reward_floor")
    ax_r.plot(xs, med, "k--", label="floor sqrt(sum_s sigma_s^2 D |U|^n / N_s) / ||R||_F")
    first = rows[0]
    title = (
        f"n = {first['agents']}, |U| = {first['actions']}, |S| = {first['states']}, "
        f"k = {first['rank']}"
    )
    for ax, what in ((ax_r, "R-hat"), (ax_p, "P-hat")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("samples N")
        ax.set_ylabel(f"relative Frobenius error of {what}")
        ax.set_title(f"{what}: {title}")
        finish_axes(ax)


def _bands(
    rows: Sequence[dict[str, str]], xkey: str, ykey: str
) -> tuple[list[float], list[float], list[float], list[float]]:
    """Median and the min-max band of ``ykey`` over the rows sharing each ``xkey``."""
    groups: dict[float, list[float]] = {}
    for r in rows:
        groups.setdefault(float(r[xkey]), []).append(float(r[ykey]))
    xs = sorted(groups)
    med = [float(np.median(groups[x])) for x in xs]
    lo = [float(np.min(groups[x])) for x in xs]
    hi = [float(np.max(groups[x])) for x in xs]
    return xs, med, lo, hi


SPEC = _Spec(
    _sample_vs_error_configs, sample_vs_error_run, _plot_sample_vs_error, seeds=5, quick_seeds=2
)
