"""``tensor-games``: Appendix C.3 (Figure 11): the reward of the greedy joint action against
environment steps for Algorithm 1 at several approximation ranks, the model-free baselines
and a tabular model-based baseline, on games of several ranks and agent counts."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import check_choice
from ..algorithm import run_tesseract
from ..baselines import BASELINES, run_baseline
from ..mmdp import MMDP, tensor_game
from ..sweep import run_seed
from ._spec import _Spec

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


SPEC = _Spec(
    _tensor_games_configs,
    tensor_games_run,
    _plot_tensor_games,
    seeds=5,
    quick_seeds=2,
    layout=(2, 2),
    figsize=(11, 8.4),
    panels=_tensor_game_panels,
)
