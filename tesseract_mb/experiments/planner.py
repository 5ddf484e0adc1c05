"""``planner``: ||Q_t - Q^pi|| against t for several ranks k, below and above k1 + k2 |S|."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..mmdp import generate_mmdp
from ..planning import bellman_iteration
from ..policies import random_policy
from ..sweep import run_seed
from ..theory import theorem1_bound
from ._plotting import finish_axes
from ._spec import _Spec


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
        finish_axes(a)
    ax.set_ylabel("||Q_t - Q^pi|| (Frobenius)")
    ax_rel.set_ylabel("||Q_t - Q^pi|| / ||Q_0 - Q^pi||")


SPEC = _Spec(_planner_configs, planner_run, _plot_planner, seeds=5, quick_seeds=2)
