"""Experiments: seeded sweeps whose rows go to a CSV file and whose figures go beside it.

Each experiment is a grid of configurations x seeds run by `tesseract_mb.sweep.run_sweep`
(in parallel on Dask, resumable), a top-level run function (so Dask workers can import it),
and a plot of the CSV rows saved as PNG and SVG. ``tesseract-mb experiment NAME`` and the
scripts in ``experiments/`` run this code; the same seed gives the same CSV and the same
figures, bit for bit.

- ``sample-vs-error``: relative Frobenius errors of R-hat and P-hat against the number of
  samples for tabular, RTPM, ALS and ALS + median-of-means, with the parametric floor.
- ``scaling``: samples to reach relative error 0.1 against |U| (fixed n) and n (fixed |U|)
  for ALS, RTPM and tabular, with fitted exponents and the curves |U|^(n/2), |U|^n and D.
- ``tensor-games``: Appendix C.3 (Figure 11): the reward of the greedy joint action against
  environment steps for Algorithm 1 at several approximation ranks and a tabular model-based
  baseline, on games of several ranks and agent counts.
- ``theorem3``: the measured sup policy-evaluation error against Theorem 3's bound.
- ``planner``: ||Q_t - Q^pi|| against t for several ranks k, below and above k1 + k2 |S|.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._validation import check_choice, check_int
from .algorithm import run_tesseract
from .baselines import BASELINES, run_baseline
from .checks import measure_instance
from .cp import CPTensor, inner_rank1
from .estimators.errors import model_errors
from .estimators.model import degrees_of_freedom
from .estimators.registry import fit_model
from .exceptions import ConvergenceWarning, InsufficientDataWarning
from .mmdp import MMDP, generate_mmdp, tensor_game
from .planning import bellman_iteration
from .policies import random_policy, uniform_policy
from .protocols import Model
from .sampling import sample_transitions
from .scaling import MAX_SEEDS, fit_exponent, samples_to_accuracy
from .sparse import frobenius_norm
from .sweep import SweepResult, run_seed, run_sweep
from .theory import theorem1_bound

__all__ = ["EXPERIMENTS", "ExperimentResult", "run_experiment"]

EXPERIMENTS: tuple[str, ...] = ("sample-vs-error", "scaling", "tensor-games", "theorem3", "planner")
#: The registered estimators (`tesseract_mb.estimators.registry`) the sample-vs-error sweep
#: compares: the dense convex reference is left out (it cannot reach the sweep's sizes).
SAMPLE_METHODS: tuple[str, ...] = ("tabular", "rtpm", "als", "als-mom")


# ---------------------------------------------------------------------- shared pieces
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


def _quiet_fit(method: str, data: Any, rank: int, rng: np.random.Generator) -> Model:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        warnings.simplefilter("ignore", ConvergenceWarning)
        return fit_model(method, data, reward_rank=rank, transition_rank=rank, rng=rng)


def _bernoulli_variance(r: CPTensor) -> float:
    """mean over joint actions of R (1 - R) = mean(R) - mean(R^2), in CP form."""
    shape = [f.shape[0] for f in r.factors]
    total = float(np.prod(shape, dtype=float))
    mean = inner_rank1(r, [np.ones(s) for s in shape]) / total
    return mean - frobenius_norm(r) ** 2 / total


# ---------------------------------------------------------------------- sample-vs-error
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
    est = _quiet_fit(str(config["method"]), data, k, np.random.default_rng(seed))
    err = model_errors(m, est)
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
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)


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


# ---------------------------------------------------------------------- scaling
def scaling_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """Samples one method needs at one size: the median error over ``seeds`` instances.

    Exactly the measurement of ``tesseract-mb check theorem2`` (the same instances for the
    same ``root``), so the figure and the check report the same numbers.
    """
    res = samples_to_accuracy(
        str(config["method"]),
        int(config["agents"]),
        int(config["actions"]),
        rank=int(config["rank"]),
        target=float(config["target"]),
        seeds=int(config["seeds"]),
        rng=int(config["root"]),
    )
    del seed  # fixed by root and the size (every method sees the same instances)
    return {
        "needed": -1 if res.needed is None else res.needed,
        "degrees_of_freedom": res.degrees_of_freedom,
        "joint_actions": res.joint_actions,
        "curve": ";".join(f"{n}:{e!r}" for n, e in res.curve),
    }


def _scaling_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    sweeps = (
        (("actions", (3, 4, 6), 3), ("agents", (2, 3, 4), 4))
        if quick
        else (("actions", (4, 6, 8, 12), 3), ("agents", (2, 3, 4, 5), 4))
    )
    out = []
    for axis, values, fixed in sweeps:
        for v in values:
            n, u = (fixed, v) if axis == "actions" else (v, fixed)
            for method in ("als", "rtpm", "tabular"):
                out.append(
                    {
                        "axis": axis,
                        "method": method,
                        "agents": n,
                        "actions": u,
                        "rank": 2,
                        "target": 0.1,
                        "seeds": seeds,
                        "root": root,
                    }
                )
    return out


def _plot_scaling(rows: list[dict[str, str]], ax_pair: Any) -> None:
    for ax, axis in zip(ax_pair, ("actions", "agents"), strict=True):
        sel = [r for r in rows if r["axis"] == axis]
        if not sel:
            continue
        xkey = "actions" if axis == "actions" else "agents"
        fixed = int(sel[0]["agents" if axis == "actions" else "actions"])
        for method in ("als", "rtpm", "tabular"):
            ms = sorted(
                (r for r in sel if r["method"] == method and int(r["needed"]) > 0),
                key=lambda r: int(r[xkey]),
            )
            if not ms:
                continue
            xs = [float(r[xkey]) for r in ms]
            ys = [float(r["needed"]) for r in ms]
            label = method
            if len(xs) >= 2:
                if axis == "actions":
                    label += f" (a = {fit_exponent(xs, ys).exponent:.2f})"
                else:
                    t = [x * math.log(fixed) for x in xs]
                    label += f" (c = {fit_exponent(t, ys, log_x=False).exponent:.2f})"
            ax.plot(xs, ys, marker="o", label=label)
        xs = sorted({float(r[xkey]) for r in sel})
        d = [float(next(r["degrees_of_freedom"] for r in sel if float(r[xkey]) == x)) for x in xs]
        joint = [float(next(r["joint_actions"] for r in sel if float(r[xkey]) == x)) for x in xs]
        first = [r for r in sel if r["method"] == "als" and float(r[xkey]) == xs[0]]
        anchor = float(first[0]["needed"]) if first and int(first[0]["needed"]) > 0 else 1.0
        ax.plot(xs, [anchor * v / d[0] for v in d], "k:", label="D (scaled)")
        ax.plot(
            xs, [anchor * math.sqrt(v / joint[0]) for v in joint], "k--", label="|U|^(n/2) (scaled)"
        )
        ax.plot(xs, [anchor * v / joint[0] for v in joint], "k-.", label="|U|^n (scaled)")
        ax.set_yscale("log")
        if axis == "actions":
            ax.set_xscale("log")
            ax.set_xlabel(f"|U| (n = {fixed})")
        else:
            ax.set_xlabel(f"n (|U| = {fixed})")
        ax.set_ylabel("samples until the median error over instances is <= 0.1")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)


# ---------------------------------------------------------------------- tensor games
#: The methods of the tensor-games experiment, in legend order (one colour each).
GAME_METHODS: tuple[str, ...] = ("tesseract", "tac", "vdn", "qmix", "iac", "tabular")
_METHOD_LABELS = {
    "tesseract": "Tesseract (model-based)",
    "tac": "TAC",
    "vdn": "VDN",
    "qmix": "QMIX",
    "iac": "IAC",
    "tabular": "tabular (best seen)",
}


def tensor_games_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """One learning curve on one tensor game, for any method of `GAME_METHODS`.

    Every method gets ``iterations * chains`` one-step episodes (deterministic rewards, the
    game's own scale) and is scored after every ``chains`` of them by the true reward of its
    greedy joint action (1 is the optimum): Algorithm 1 at fit rank ``approx_rank`` (an
    iteration of ``chains`` parallel episodes each), TAC with a rank-``approx_rank`` critic,
    VDN, QMIX and IAC (`tesseract_mb.baselines`, a training step per environment step), and
    the tabular best-seen baseline.
    """
    game = tensor_game(
        int(config["agents"]),
        int(config["actions"]),
        int(config["game_rank"]),
        rng=int(config["model_seed"]),
    )
    iterations, chains = int(config["iterations"]), int(config["chains"])
    method = config["method"]
    check_choice(method, "method", GAME_METHODS, func="tensor_games_run")
    if method == "tabular":
        curve = _tabular_game_curve(game, iterations, chains, np.random.default_rng(seed))
    elif method in BASELINES:
        options = {"critic_rank": int(config["approx_rank"])} if method == "tac" else {}
        res = run_baseline(
            method, game, steps=iterations * chains, rng=seed, eval_every=chains, **options
        )
        curve = [float(x) for x in res.rewards]
    else:
        res = run_tesseract(
            game,
            n_episodes=iterations,
            episode_length=1,
            n_chains=chains,
            reward_rank=int(config["approx_rank"]),
            reward_noise="none",
            rng=seed,
        )
        curve = [h.greedy_reward for h in res.history]
    steps = [chains * (i + 1) for i in range(iterations)]
    return {"steps": ";".join(map(str, steps)), "reward": ";".join(repr(float(x)) for x in curve)}


def _tabular_game_curve(
    game: MMDP, iterations: int, chains: int, rng: np.random.Generator
) -> list[float]:
    """The model-based baseline that ignores tensor structure, on a stateless game.

    Its model is the table of empirical mean rewards of the joint actions seen so far; its
    greedy joint action is the best of them, and it explores like Algorithm 1's default
    behaviour: each agent plays the greedy action mixed with the uniform one, so every
    action keeps probability >= 1 / (2 |U|).
    """
    n, u = game.n_agents, game.n_actions
    shape = (u,) * n
    seen_keys = np.zeros(0, dtype=np.int64)
    seen_vals = np.zeros(0)
    greedy = rng.integers(0, u, size=n)
    curve = []
    state = np.zeros(1, dtype=np.int64)
    for it in range(iterations):
        # The first rollouts are uniform, as Algorithm 1's (no model yet).
        explore = rng.random((chains, n)) < (1.0 if it == 0 else 0.5)
        acts = np.where(explore, rng.integers(0, u, size=(chains, n)), greedy[None, :])
        rewards = game.reward_at(np.zeros(chains, dtype=np.int64), acts)
        # Deterministic rewards: any observation of a joint action is its table entry.
        all_keys = np.concatenate([seen_keys, np.ravel_multi_index(tuple(acts.T), shape)])
        all_vals = np.concatenate([seen_vals, rewards])
        seen_keys, first = np.unique(all_keys, return_index=True)
        seen_vals = all_vals[first]
        best = int(seen_keys[int(np.argmax(seen_vals))])
        greedy = np.array(np.unravel_index(best, shape))
        curve.append(float(game.reward_at(state, greedy[None, :])[0]))
    return curve


@dataclass(frozen=True)
class _Panel:
    """One panel of Figure 11: the games (n, game rank) and the (method, rank) lines."""

    title: str
    games: tuple[tuple[int, int], ...]
    lines: tuple[tuple[str, int], ...]


def _game_panels(quick: bool) -> dict[str, _Panel]:
    """Figure 11's panels: (a) n = 5 and (b) n = 6 on the rank-8 game, every method at rank 2
    (Tesseract also at 8); (c) approximation ranks 2..32 on the n = 5 rank-8 game; (d) game
    ranks 8..128 at approximation rank 2. ``quick``: the same panels on small games."""
    n_a, n_b, g = (3, 4, 4) if quick else (5, 6, 8)
    ranks = (2, 4) if quick else (2, 8, 32)
    games_d = (4, 8) if quick else (8, 32, 128)
    # Every method at rank 2 (0: the method has no rank), and Tesseract at the game's rank.
    every = (
        ("tesseract", 2),
        ("tesseract", g),
        *((m, 2 if m == "tac" else 0) for m in GAME_METHODS[1:]),
    )
    return {
        "a": _Panel(f"(a) n = {n_a}, game rank {g}", ((n_a, g),), every),
        "b": _Panel(f"(b) n = {n_b}, game rank {g}", ((n_b, g),), every),
        "c": _Panel(
            f"(c) n = {n_a}, game rank {g}: approximation ranks",
            ((n_a, g),),
            tuple((m, r) for m in ("tesseract", "tac") for r in ranks),
        ),
        "d": _Panel(
            f"(d) n = {n_a}, approximation rank 2: game ranks",
            tuple((n_a, r) for r in games_d),
            (("tesseract", 2), ("tac", 2)),
        ),
    }


def _tensor_games_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    actions, iterations, chains = (6, 6, 50) if quick else (10, 20, 500)
    wanted: dict[tuple[int, int], set[tuple[str, int]]] = {}
    for panel in _game_panels(quick).values():
        for game in panel.games:
            wanted.setdefault(game, set()).update(panel.lines)
    out = []
    for (n, game_rank), lines in sorted(wanted.items()):
        for inst in range(seeds):
            model_seed = run_seed(
                root, {"experiment": "tensor-games", "n": n, "r": game_rank}, inst
            )
            for method, approx in sorted(lines, key=lambda x: (GAME_METHODS.index(x[0]), x[1])):
                out.append(
                    {
                        "method": method,
                        "approx_rank": approx,
                        "agents": n,
                        "actions": actions,
                        "game_rank": game_rank,
                        "iterations": iterations,
                        "chains": chains,
                        "instance": inst,
                        "model_seed": model_seed,
                    }
                )
    return out


def _plot_game_panel(rows: list[dict[str, str]], panel: _Panel, ax: Any) -> None:
    """Median and interquartile band over seeds of every line of one panel."""
    import matplotlib.pyplot as plt

    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", ":", "-."]
    several_games = len(panel.games) > 1
    ranks_of = {m: sorted({r for mm, r in panel.lines if mm == m}) for m, _ in panel.lines}
    for gi, (n, game_rank) in enumerate(panel.games):
        for method, approx in panel.lines:
            runs = [
                r
                for r in rows
                if (int(r["agents"]), int(r["game_rank"])) == (n, game_rank)
                and r["method"] == method
                and int(r["approx_rank"]) == approx
            ]
            if not runs:
                continue
            steps = np.array([int(x) for x in runs[0]["steps"].split(";")])
            curves = np.array([[float(x) for x in r["reward"].split(";")] for r in runs])
            lo, mid, hi = np.percentile(curves, [25, 50, 75], axis=0)
            label = _METHOD_LABELS[method]
            if len(ranks_of[method]) > 1:  # the panel compares this method's ranks
                label += f" rank {approx}"
            if several_games:
                label += f", game rank {game_rank}"
            # Line style tells games apart in a panel of several, else the method's ranks.
            shade = gi if several_games else ranks_of[method].index(approx)
            style = styles[shade % len(styles)]
            colour = colours[GAME_METHODS.index(method) % len(colours)]
            ax.plot(steps, mid, label=label, color=colour, linestyle=style)
            ax.fill_between(steps, lo, hi, color=colour, alpha=0.12, linewidth=0)
    ax.axhline(1.0, color="k", linewidth=0.8, alpha=0.6)
    ax.text(ax.get_xlim()[0], 1.01, " optimum", fontsize=7, va="bottom")
    ax.set_title(panel.title, fontsize=9)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("reward of the greedy joint action")
    ax.set_ylim(0, 1.08)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, loc="lower right")


def _plot_tensor_games(rows: list[dict[str, str]], axes: Any) -> None:
    quick = int(rows[0]["actions"]) != 10 if rows else True
    panels = _game_panels(quick)
    for ax, key in zip(np.ravel(axes), "abcd", strict=True):
        _plot_game_panel(rows, panels[key], ax)


def _tensor_game_panels(rows: list[dict[str, str]]) -> dict[str, Callable[[Any], None]]:
    quick = int(rows[0]["actions"]) != 10 if rows else True
    panels = _game_panels(quick)
    return {k: (lambda ax, p=p: _plot_game_panel(rows, p, ax)) for k, p in panels.items()}


# ---------------------------------------------------------------------- theorem3
def theorem3_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """Theorem 3 on one instance of the theorem3 check (measured sup error and bound)."""
    cfg = {k: config[k] for k in ("agents", "actions", "states", "structure", "estimator")}
    out = measure_instance("theorem3", cfg, int(config["instance_seed"]))
    del seed
    keep = (
        "measured",
        "bound",
        "tightness",
        "violated",
        "vacuous",
        "entrywise_tightness",
        "signed",
    )
    return {k: out.get(k, math.nan) for k in keep}


def _theorem3_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    # Instance j is the theorem3 check's instance with seed root + j.
    agents = (1, 2, 3)
    out = []
    for n in agents:
        for u in (3,) if quick else (2, 3):
            for ns in (3,) if quick else (2, 3, 4):
                for structure in ("mixture", "independent"):
                    for estimator in ("als", "rtpm", "tabular"):
                        for inst in range(seeds):
                            out.append(
                                {
                                    "agents": n,
                                    "actions": u,
                                    "states": ns,
                                    "structure": structure,
                                    "estimator": estimator,
                                    "instance_seed": root + inst,
                                }
                            )
    return out


def _plot_theorem3(rows: list[dict[str, str]], ax_pair: Any) -> None:
    ax, ax_t = ax_pair
    lo, hi = math.inf, 0.0
    for est in ("als", "rtpm", "tabular"):
        sel = [r for r in rows if r["estimator"] == est and not _truthy(r["vacuous"])]
        b = [float(r["bound"]) for r in sel]
        y = [float(r["measured"]) for r in sel]
        ax.scatter(b, y, s=12, alpha=0.7, label=est)
        # An automatic range: a violation (tightness > 1) must show, not fall off the axis.
        ax_t.hist([float(r["tightness"]) for r in sel], bins=30, alpha=0.5, label=est)
        if b:
            lo, hi = min(lo, *b, *y), max(hi, *b, *y)
    if hi > 0:
        ax.plot([lo, hi], [lo, hi], "k--", label="y = x (the bound)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Theorem 3 bound")
    ax.set_ylabel("measured sup |Q - Q-hat|")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax_t.set_xlabel("tightness = measured / bound")
    ax_t.set_ylabel("instances")
    ax_t.legend(fontsize=8)


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("true", "1", "1.0")


# ---------------------------------------------------------------------- planner
def planner_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """||Q_t - Q^pi|| for t = 0..T of Q <- Pi_k T^pi Q at one rank on one instance."""
    m = generate_mmdp(
        int(config["agents"]),
        int(config["actions"]),
        int(config["states"]),
        reward_rank=int(config["reward_rank"]),
        transition_rank=int(config["transition_rank"]),
        structure=str(config["structure"]),
        gamma=float(config["gamma"]),
        rng=int(config["model_seed"]),
    )
    rng = np.random.default_rng(int(config["model_seed"]) + 1)
    pi = random_policy(m.n_states, m.n_agents, m.n_actions, rng=rng)
    res = bellman_iteration(m, pi, int(config["rank"]), n_iter=int(config["iterations"]), rng=seed)
    return {
        "bound": theorem1_bound(m.reward_rank, m.transition_rank, m.n_states),
        "errors": ";".join(repr(float(e)) for e in res.errors),
    }


def _planner_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    n, u, ns, k1, k2 = (3, 3, 3, 2, 3)
    bound = k1 + k2 * ns
    ranks = (1, 2, 4, bound) if quick else (1, 2, 3, 4, 6, 8, bound)
    out = []
    for inst in range(seeds):
        model_seed = run_seed(root, {"experiment": "planner"}, inst)
        for rank in ranks:
            out.append(
                {
                    "rank": rank,
                    "agents": n,
                    "actions": u,
                    "states": ns,
                    "reward_rank": k1,
                    "transition_rank": k2,
                    "structure": "independent",
                    # gamma 0.7: the transient dies within the sweep, so the residual of
                    # the ranks below k1 + k2 |S| shows.
                    "gamma": 0.7,
                    "iterations": 20 if quick else 40,
                    "instance": inst,
                    "model_seed": model_seed,
                }
            )
    return out


def _plot_planner(rows: list[dict[str, str]], ax_pair: Any) -> None:
    ax, ax_rel = ax_pair
    for rank in sorted({int(r["rank"]) for r in rows}):
        sel = [r for r in rows if int(r["rank"]) == rank]
        errs = np.array([[float(x) for x in r["errors"].split(";")] for r in sel])
        t = np.arange(errs.shape[1])
        med = np.median(errs, axis=0)
        label = f"k = {rank}" + (" (= k1 + k2 |S|)" if rank == int(sel[0]["bound"]) else "")
        (line,) = ax.plot(t, med, label=label)
        ax.fill_between(t, errs.min(axis=0), errs.max(axis=0), color=line.get_color(), alpha=0.2)
        rel = errs / errs[:, :1]
        ax_rel.plot(t, np.median(rel, axis=0), color=line.get_color(), label=label)
    gamma = float(rows[0]["gamma"])
    t = np.arange(len(rows[0]["errors"].split(";")))
    ax_rel.plot(t, gamma**t, "k--", label="gamma^t")
    for a in (ax, ax_rel):
        a.set_yscale("log")
        a.set_xlabel("iteration t")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    ax.set_ylabel("||Q_t - Q^pi|| (Frobenius)")
    ax_rel.set_ylabel("||Q_t - Q^pi|| / ||Q_0 - Q^pi||")


# ---------------------------------------------------------------------- registry
@dataclass(frozen=True)
class _Spec:
    configs: Callable[[bool, int, int], list[dict[str, Any]]]
    run: Callable[[dict[str, Any], int], dict[str, Any]]
    plot: Callable[[list[dict[str, str]], Any], None]
    seeds: int
    quick_seeds: int
    layout: tuple[int, int] = (1, 2)
    figsize: tuple[float, float] = (11, 4.2)
    # Extra figures, one per key (NAME-KEY.png / .svg), each drawn on its own axes.
    panels: Callable[[list[dict[str, str]]], dict[str, Callable[[Any], None]]] | None = None


_SPECS: dict[str, _Spec] = {
    "sample-vs-error": _Spec(
        _sample_vs_error_configs, sample_vs_error_run, _plot_sample_vs_error, 5, 2
    ),
    "scaling": _Spec(_scaling_configs, scaling_run, _plot_scaling, 5, 2),
    "tensor-games": _Spec(
        _tensor_games_configs,
        tensor_games_run,
        _plot_tensor_games,
        5,
        2,
        layout=(2, 2),
        figsize=(11, 8.4),
        panels=_tensor_game_panels,
    ),
    "theorem3": _Spec(_theorem3_configs, theorem3_run, _plot_theorem3, 5, 1),
    "planner": _Spec(_planner_configs, planner_run, _plot_planner, 5, 2),
}


@dataclass(frozen=True)
class ExperimentResult:
    """Where an experiment wrote its rows and figures."""

    name: str
    csv: Path
    figures: tuple[Path, ...]
    sweep: SweepResult


def run_experiment(
    name: str,
    *,
    output_dir: str | Path,
    quick: bool = False,
    seeds: int | None = None,
    root_seed: int = 0,
    scheduler: str | None = None,
    workers: int = 2,
    in_process: bool = False,
    progress: bool = True,
    parents: bool = False,
) -> ExperimentResult:
    """Run (or resume) one experiment's sweep and draw its figure.

    Writes ``NAME.csv`` (one row per run; an interrupted run resumes where it stopped),
    ``NAME.png`` and ``NAME.svg`` into ``output_dir`` (``NAME-quick.*`` with ``quick``).
    ``output_dir`` is created if its parent exists; missing parents are created only with
    ``parents`` (otherwise the error names the first one missing).
    """
    name = check_choice(name, "name", EXPERIMENTS, func="run_experiment")
    spec = _SPECS[name]
    n_seeds = check_int(
        seeds if seeds is not None else (spec.quick_seeds if quick else spec.seeds),
        "seeds",
        low=1,
        high=MAX_SEEDS,  # as a scaling measurement's: 100 instances pin a median down
        func="run_experiment",
    )
    root_seed = check_int(root_seed, "root_seed", low=0, func="run_experiment")
    out = Path(output_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"The output directory {str(out)!r} exists and is not a directory.")
    if not out.is_dir():
        missing = next((p for p in reversed(out.parents) if not p.is_dir()), None)
        if missing is not None and not parents:
            raise ValueError(
                f"The directory {str(missing)!r} (a parent of the output directory "
                f"{str(out)!r}) does not exist; create it, or pass parents=True (CLI: "
                "--parents) to create the missing ones."
            )
        out.mkdir(parents=True, exist_ok=True)
    stem = f"{name}-quick" if quick else name
    # Instances are explicit in the configurations (so that every method sees the same
    # ones); the sweep runs each configuration once.
    configs = spec.configs(quick, n_seeds, root_seed)
    result = run_sweep(
        spec.run,
        configs,
        seeds=1,
        output=out / f"{stem}.csv",
        root_seed=root_seed,
        scheduler=scheduler,
        workers=workers,
        in_process=in_process,
        progress=progress,
        foreign="error",  # the figure is drawn from exactly this sweep's rows
    )
    figures = _draw(spec, result.rows, out / stem)
    return ExperimentResult(name, result.path, figures, result)


def _draw(spec: _Spec, rows: list[dict[str, str]], stem: Path) -> tuple[Path, ...]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig: Any, path_stem: Path) -> list[Path]:
        paths = []
        for ext, meta in (("png", {"Software": None}), ("svg", {"Date": None})):
            path = path_stem.with_name(f"{path_stem.name}.{ext}")
            tmp = path.with_name(path.name + ".tmp")
            fig.savefig(tmp, format=ext, metadata=meta)
            tmp.replace(path)
            paths.append(path)
        return paths

    paths: list[Path] = []
    with matplotlib.rc_context({"svg.hashsalt": "tesseract-mb", "figure.dpi": 100}):
        fig, axes = plt.subplots(*spec.layout, figsize=spec.figsize, constrained_layout=True)
        try:
            spec.plot(rows, axes)
            paths += save(fig, stem)
        finally:
            plt.close(fig)
        for key, draw in (spec.panels(rows) if spec.panels is not None else {}).items():
            fig, ax = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
            try:
                draw(ax)
                paths += save(fig, stem.with_name(f"{stem.name}-{key}"))
            finally:
                plt.close(fig)
    return tuple(paths)
