"""Benchmark (issue 14 item 4): when rank 2 is enough for the rank-8 tensor games.

The stateless tensor games of Appendix C.3 (`tensor_game(5, 10, 8)`: n = 5 agents,
|U| = 10 actions, a rank-8 nonnegative CP reward with maximum exactly 1, 10^5 joint actions)
are solved by Algorithm 1 even when it fits R with rank 2. This benchmark asks why, one
instance (seed) at a time, on the dense reward tensor (10^5 entries: fine in a benchmark):

- ``gap``: the true optimum and the gap between the best and second-best entries of R;
- ``rank-2 LS``: the best uniform-weight rank-2 approximation of R (tensorly's
  ``parafac`` on the dense tensor, one SVD and several random initialisations, the lowest
  relative Frobenius error kept), whether its own argmax is the true optimum and the true
  reward of that joint action;
- ``Algorithm 1``: `run_tesseract` with ``reward_rank=2`` (deterministic rewards, 500
  one-step chains per iteration, 20 iterations = 10^4 steps): the final greedy reward and
  the first step count at which the greedy reward is 1. Its samples are epsilon-greedy,
  so they concentrate near the current greedy action and the count-weighted fit is accurate
  where it matters, which is how it can beat the uniform-weight approximation.

Then (``--sweep-seeds``, seeds 0-4 by default) the smallest fit rank in {1, 2, 3, 4, 6, 8}
and ``auto`` (``transition_rank="auto"``, ``max_rank`` 10) at which Algorithm 1 (same
settings) reaches the optimum in at least 4 of 5 seeds (``--sweep-need``).

    python benchmarks/bench_rank2.py                 # full: 20 instances, sweep on 5
    python benchmarks/bench_rank2.py --quick         # 3 instances, 5 x 10^3 steps, no sweep
    python benchmarks/bench_rank2.py --sweep-seeds 0 # the table only
    python benchmarks/bench_rank2.py --json
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from typing import Any

import numpy as np
import tensorly as tl
from tensorly.decomposition import parafac

from tesseract_mb import tensor_game
from tesseract_mb.algorithm import run_tesseract
from tesseract_mb.cp import to_dense

OPT_TOL = 1e-9
SWEEP_RANKS: tuple[int | str, ...] = (1, 2, 3, 4, 6, 8, "auto")


def best_rank2(
    dense: np.ndarray, *, rank: int, inits: int, n_iter_max: int, seed: int
) -> tuple[np.ndarray, float]:
    """The lowest-error rank-``rank`` parafac of ``dense``: an SVD and ``inits`` random inits."""
    norm = float(np.linalg.norm(dense))
    best: tuple[np.ndarray, float] | None = None
    starts: list[tuple[str, int | None]] = [("svd", None)]
    starts += [("random", 1000 * seed + i) for i in range(inits)]
    for init, state in starts:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cp = parafac(
                tl.tensor(dense),
                rank,
                init=init,
                random_state=state,
                n_iter_max=n_iter_max,
                tol=1e-12,
                linesearch=True,
            )
        approx = np.asarray(tl.cp_to_tensor(cp), dtype=float)
        err = float(np.linalg.norm(approx - dense)) / norm
        if best is None or err < best[1]:
            best = (approx, err)
    assert best is not None
    return best


def first_optimal_step(history: Any) -> int | None:
    for rec in history:
        if rec.greedy_reward >= 1.0 - OPT_TOL:
            return int(rec.samples)
    return None


def algorithm1(game: Any, seed: int, args: argparse.Namespace, **ranks: Any) -> dict[str, Any]:
    start = time.perf_counter()
    res = run_tesseract(
        game,
        n_episodes=args.episodes,
        episode_length=1,
        n_chains=args.chains,
        reward_noise="none",
        rng=seed,
        **ranks,
    )
    last = res.history[-1]
    return {
        "final_greedy_reward": float(last.greedy_reward),
        "optimal": bool(last.greedy_reward >= 1.0 - OPT_TOL),
        "first_optimal_step": first_optimal_step(res.history),
        "final_greedy_action": [int(i) for i in res.actions[0]],
        "final_reward_error": float(last.reward_error),
        "steps": int(last.samples),
        "seconds": time.perf_counter() - start,
    }


def run(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    game = tensor_game(args.agents, args.actions, args.rank, rng=seed)
    dense = to_dense(game.reward(0))
    flat = np.sort(dense, axis=None)
    opt = np.unravel_index(int(np.argmax(dense)), dense.shape)
    start = time.perf_counter()
    approx, err = best_rank2(
        dense, rank=args.fit_rank, inits=args.inits, n_iter_max=args.n_iter_max, seed=seed
    )
    fit_seconds = time.perf_counter() - start
    greedy = np.unravel_index(int(np.argmax(approx)), dense.shape)
    true_at_greedy = float(dense[greedy])
    alg = algorithm1(game, seed, args, reward_rank=args.fit_rank)
    return {
        "seed": seed,
        "optimum": [int(i) for i in opt],
        "best": float(flat[-1]),
        "gap": float(flat[-1] - flat[-2]),
        "rank2_relative_error": err,
        "rank2_greedy": [int(i) for i in greedy],
        "rank2_greedy_optimal": bool(true_at_greedy >= float(flat[-1]) - OPT_TOL),
        "rank2_greedy_reward": true_at_greedy,
        # how many joint actions are strictly better than the rank-2 greedy one
        "rank2_greedy_position": int(np.sum(dense > true_at_greedy + OPT_TOL)),
        "rank2_fit_seconds": fit_seconds,
        "algorithm1": alg,
        # Algorithm 1 ended at the uniform-weight approximation's argmax
        "algorithm1_at_rank2_greedy": alg["final_greedy_action"] == [int(i) for i in greedy],
    }


def fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    def medians(ok: list[bool]) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for name, want in (("optimal", True), ("not_optimal", False)):
            gaps = [r["gap"] for r, o in zip(runs, ok, strict=True) if o == want]
            out[name] = float(np.median(gaps)) if gaps else None
        return out

    ls_ok = [r["rank2_greedy_optimal"] for r in runs]
    alg_ok = [r["algorithm1"]["optimal"] for r in runs]
    return {
        "instances": len(runs),
        "rank2_approximation_optimal": sum(ls_ok),
        "algorithm1_optimal": sum(alg_ok),
        "algorithm1_ever_optimal": sum(
            r["algorithm1"]["first_optimal_step"] is not None for r in runs
        ),
        "both_optimal": sum(a and b for a, b in zip(ls_ok, alg_ok, strict=True)),
        "algorithm1_at_rank2_greedy": sum(r["algorithm1_at_rank2_greedy"] for r in runs),
        "median_gap_rank2": medians(ls_ok),
        "median_gap_algorithm1": medians(alg_ok),
    }


def sweep(args: argparse.Namespace) -> dict[str, Any]:
    """Algorithm 1 at every fit rank of ``--sweep-ranks`` on seeds 0..sweep_seeds-1."""
    out: dict[str, Any] = {}
    for rank in args.sweep_ranks:
        if rank == "auto":
            ranks: dict[str, Any] = {
                "reward_rank": "auto",
                "transition_rank": "auto",
                "method_options": {"max_rank": args.auto_max_rank},
            }
        else:
            ranks = {"reward_rank": int(rank)}
        runs = []
        for seed in range(args.sweep_seeds):
            game = tensor_game(args.agents, args.actions, args.rank, rng=seed)
            runs.append({"seed": seed, **algorithm1(game, seed, args, **ranks)})
        out[str(rank)] = {"solved": sum(r["optimal"] for r in runs), "runs": runs}
        if not args.json:
            solved = out[str(rank)]["solved"]
            secs = sum(r["seconds"] for r in runs)
            rewards = " ".join(f"{r['final_greedy_reward']:.4f}" for r in runs)
            print(f"  rank {rank!s:>4}: {solved}/{len(runs)} optimal  [{rewards}]  {secs:.0f} s")
    numeric = [r for r in args.sweep_ranks if r != "auto"]
    smallest = next((r for r in numeric if out[str(r)]["solved"] >= args.sweep_need), None)
    out["smallest_rank"] = smallest
    return out


def parse_rank(text: str) -> int | str:
    return text if text == "auto" else int(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 instances, 5 x 10^3 steps, no sweep")
    ap.add_argument("--seeds", type=int, default=20, help="instances: seeds 0..N-1 (20)")
    ap.add_argument("--agents", type=int, default=5)
    ap.add_argument("--actions", type=int, default=10)
    ap.add_argument("--rank", type=int, default=8, help="the game's reward rank (8)")
    ap.add_argument("--fit-rank", type=int, default=2, help="approximation / fit rank (2)")
    ap.add_argument("--inits", type=int, default=10, help="random parafac inits (10)")
    ap.add_argument("--n-iter-max", type=int, default=5000)
    ap.add_argument("--episodes", type=int, default=20, help="iterations of Algorithm 1 (20)")
    ap.add_argument("--chains", type=int, default=500, help="one-step chains per iteration")
    ap.add_argument("--sweep-seeds", type=int, default=5, help="seeds of the rank sweep (5)")
    ap.add_argument(
        "--sweep-ranks",
        type=lambda s: [parse_rank(t) for t in s.split(",")],
        default=list(SWEEP_RANKS),
        help="comma-separated fit ranks, 'auto' allowed (1,2,3,4,6,8,auto)",
    )
    ap.add_argument("--sweep-need", type=int, default=4, help="seeds at the optimum (4)")
    ap.add_argument("--auto-max-rank", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.episodes, args.inits, args.sweep_seeds = 3, 10, 3, 0
    start = time.perf_counter()
    if not args.json:
        print(
            f"tensor_game({args.agents}, {args.actions}, {args.rank}), {args.seeds} instance(s); "
            f"rank-{args.fit_rank} parafac (SVD + {args.inits} random inits); Algorithm 1 at "
            f"reward_rank {args.fit_rank}, {args.episodes} x {args.chains} one-step chains"
        )
        print(
            f"{'seed':>4} {'gap 1-2':>9} {'LS err':>7} {'LS opt':>6} {'LS reward':>9} "
            f"{'LS pos':>6} {'Alg1 final':>10} {'Alg1 1st opt':>12} {'=LS':>4} {'Alg1 s':>6}"
        )
    runs = []
    for seed in range(args.seeds):
        r = run(seed, args)
        runs.append(r)
        if not args.json:
            a = r["algorithm1"]
            first = "-" if a["first_optimal_step"] is None else str(a["first_optimal_step"])
            print(
                f"{seed:>4} {r['gap']:>9.2e} {r['rank2_relative_error']:>7.4f} "
                f"{'yes' if r['rank2_greedy_optimal'] else 'no':>6} "
                f"{r['rank2_greedy_reward']:>9.4f} {r['rank2_greedy_position']:>6} "
                f"{a['final_greedy_reward']:>10.4f} {first:>12} "
                f"{'yes' if r['algorithm1_at_rank2_greedy'] else 'no':>4} {a['seconds']:>6.1f}",
                flush=True,
            )
    summary = summarise(runs)
    if not args.json:
        n = len(runs)
        print(
            f"rank-{args.fit_rank} approximation's argmax optimal: "
            f"{summary['rank2_approximation_optimal']}/{n}; Algorithm 1 optimal at the end: "
            f"{summary['algorithm1_optimal']}/{n} (ever: {summary['algorithm1_ever_optimal']}"
            f"/{n}); both: {summary['both_optimal']}/{n}; Algorithm 1 ended at the "
            f"approximation's argmax: {summary['algorithm1_at_rank2_greedy']}/{n}"
        )
        for key, what in (("rank2", "the approximation"), ("algorithm1", "Algorithm 1")):
            gaps = summary[f"median_gap_{key}"]
            print(
                f"median gap best-second where {what} is optimal: "
                f"{fmt(gaps['optimal'])}, where not: {fmt(gaps['not_optimal'])}"
            )
    sweep_out = None
    if args.sweep_seeds > 0:
        if not args.json:
            print(
                f"rank sweep, seeds 0-{args.sweep_seeds - 1}, {args.episodes} x {args.chains} "
                f"steps, optimal in >= {args.sweep_need} seeds needed:"
            )
        sweep_out = sweep(args)
        if not args.json:
            print(f"smallest fit rank at the optimum: {sweep_out['smallest_rank']}")
    if args.json:
        out = {"config": vars(args), "summary": summary, "runs": runs, "sweep": sweep_out}
        print(json.dumps(out, indent=2))
    else:
        print(f"wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
