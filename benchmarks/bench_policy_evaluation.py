"""Benchmark (issue 4, item 9): exact policy evaluation in CP form against dense, in one process.

``tesseract_mb.planning.evaluate_policy`` solves the |S| x |S| system (I - gamma P^pi) V = R^pi
from rank-1 contractions of the CP factors and returns Q^pi(s) as CP tensors, O(|S|^2 n k |U|
+ |S|^3). The baseline is a vectorised numpy evaluation of the flattened MMDP: R (|S|, |U|^n)
and P (|S|, |U|^n, |S|) built dense from the same CP factors (``tesseract_mb.cp.to_dense``,
i.e. tensorly's ``cp_to_tensor``), then the joint policy per state as a Kronecker product of
the per-agent policies, R^pi and P^pi by batched matrix products over the joint actions,
V = solve(I - gamma P^pi, R^pi) and Q = R + gamma P V. Build and solve are timed separately.

Problems: ``generate_mmdp(n, 8, 5, rng=seed)`` for n = 3..7 (n = 7: 2.1M joint actions, P is
420 MB) with a random factorised policy ``random_policy(5, n, 8, delta=0.05)``; a size whose
dense arrays would exceed ``--max-dense-gb`` is skipped with a note. At every n where dense
runs, the largest |Q_dense - Q_CP| over all (s, u) (the CP Q densified) and |V_dense - V_CP|
must be below 1e-10 (the script exits with status 1 otherwise). Then n = 10, |U| = 10 (10^10
joint actions): the CP time alone, with a Bellman-residual check at 10^4 random (s, u) against
the model's own batched rewards and next-state distributions.

Reported: median times over repeats (CP: 31 calls after a warm-up; dense: 5 builds and solves
up to n = 6, 3 at n = 7), the ratios dense total / CP and dense solve / CP, the log-log slope
of CP time in n and the growth factor of the dense time per extra agent (a log-linear fit over
the largest three n, where the |U|^n work dominates fixed overheads, and the last step).
Time it single-threaded: the machines are shared and the dense build is memory-bound.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_policy_evaluation.py          # n = 3..7
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_policy_evaluation.py --quick  # n = 3..5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

from tesseract_mb import generate_mmdp, random_policy
from tesseract_mb.cp import evaluate, to_dense
from tesseract_mb.planning import evaluate_policy
from tesseract_mb.policies import expected_rewards, state_transition_matrix

TOLERANCE = 1e-10


def problem(n: int, u: int, ns: int, seed: int):
    mmdp = generate_mmdp(n, u, ns, rng=seed)
    policy = random_policy(ns, n, u, delta=0.05, rng=seed + 1000)
    return mmdp, policy


def dense_bytes(n: int, u: int, ns: int) -> int:
    """Peak bytes of the dense baseline: P, then R, the joint policy, Q and P times V, plus one
    P(s) slice and its tensorly temporaries while building."""
    joint = u**n
    return 8 * (ns * joint * ns + 4 * ns * joint + 2 * joint * ns)


def time_cp(mmdp, policy, repeats: int):
    evaluate_policy(mmdp, policy)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        ev = evaluate_policy(mmdp, policy)
        times.append(time.perf_counter() - start)
    return ev, float(np.median(times))


def dense_build(mmdp):
    joint = mmdp.n_joint_actions
    ns = mmdp.n_states
    r = np.stack([to_dense(x, max_entries=joint).reshape(joint) for x in mmdp.rewards])
    p = np.stack([to_dense(x, max_entries=joint * ns).reshape(joint, ns) for x in mmdp.transitions])
    return r, p  # (S, J), (S, J, S')


def dense_solve(r, p, policy, gamma: float):
    ns, n, _ = policy.shape
    # pi(u|s) = prod_i pi_i(u_i|s) in C order (agent 0 most significant), as the reshape above.
    joint_pi = policy[:, 0, :]
    for i in range(1, n):
        joint_pi = (joint_pi[:, :, None] * policy[:, i, None, :]).reshape(ns, -1)
    r_pi = np.einsum("sj,sj->s", joint_pi, r)
    p_pi = np.matmul(joint_pi[:, None, :], p)[:, 0, :]  # batched GEMV over the joint actions
    v = np.linalg.solve(np.eye(ns) - gamma * p_pi, r_pi)
    q = r + gamma * (p.reshape(-1, ns) @ v).reshape(ns, -1)
    return q, v


def time_dense(mmdp, policy, repeats: int):
    builds, solves, totals = [], [], []
    q = v = None
    for _ in range(repeats):
        q = v = None  # free the previous repeat's arrays before building again
        start = time.perf_counter()
        r, p = dense_build(mmdp)
        mid = time.perf_counter()
        q, v = dense_solve(r, p, policy, mmdp.gamma)
        end = time.perf_counter()
        del r, p
        builds.append(mid - start)
        solves.append(end - mid)
        totals.append(end - start)
    return q, v, float(np.median(builds)), float(np.median(solves)), float(np.median(totals))


def max_diff(ev, q_dense, v_dense) -> tuple[float, float]:
    joint = q_dense.shape[1]
    dq = max(
        float(np.abs(to_dense(x, max_entries=joint).reshape(joint) - q_dense[s]).max())
        for s, x in enumerate(ev.q)
    )
    return dq, float(np.abs(ev.v - v_dense).max())


def bellman_residual(mmdp, policy, ev, n_checks: int, seed: int) -> tuple[float, float]:
    """max |Q(s)(u) - R(s)(u) - gamma P(s)(u, .) V| at random (s, u), and
    max |V - R^pi - gamma P^pi V|, with the model's own (non-planning) evaluation code."""
    rng = np.random.default_rng(seed)
    st = rng.integers(0, mmdp.n_states, n_checks)
    ac = rng.integers(0, mmdp.n_actions, (n_checks, mmdp.n_agents))
    q_cp = np.empty(n_checks)
    for s in range(mmdp.n_states):
        sel = st == s
        q_cp[sel] = evaluate(ev.q[s], ac[sel])
    target = mmdp.reward_at(st, ac) + mmdp.gamma * mmdp.next_state_probs(st, ac) @ ev.v
    v_target = (
        expected_rewards(mmdp, policy) + mmdp.gamma * state_transition_matrix(mmdp, policy) @ ev.v
    )
    return float(np.abs(q_cp - target).max()), float(np.abs(ev.v - v_target).max())


def dense_repeats(n: int, quick: bool) -> int:
    if quick:
        return 3
    return 5 if n <= 6 else 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="n = 3..5 only, fewer repeats")
    ap.add_argument("--min-agents", type=int, default=3)
    ap.add_argument("--max-agents", type=int, default=7)
    ap.add_argument("--actions", type=int, default=8)
    ap.add_argument("--states", type=int, default=5)
    ap.add_argument("--big-agents", type=int, default=10, help="CP-only size (0: skip)")
    ap.add_argument("--big-actions", type=int, default=10)
    ap.add_argument("--cp-repeats", type=int, default=31)
    ap.add_argument("--max-dense-gb", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    max_agents = min(args.max_agents, 5) if args.quick else args.max_agents
    cp_repeats = min(args.cp_repeats, 11) if args.quick else args.cp_repeats
    u, ns = args.actions, args.states
    rows, failures = [], []
    for n in range(args.min_agents, max_agents + 1):
        mmdp, policy = problem(n, u, ns, args.seed + n)
        ev, t_cp = time_cp(mmdp, policy, cp_repeats)
        row = {
            "agents": n,
            "actions": u,
            "states": ns,
            "joint_actions": u**n,
            "cp_seconds": t_cp,
            "dense_bytes": dense_bytes(n, u, ns),
        }
        if row["dense_bytes"] > args.max_dense_gb * 2**30:
            row["dense"] = f"skipped: {row['dense_bytes'] / 2**30:.1f} GB > {args.max_dense_gb} GB"
            rows.append(row)
            continue
        reps = dense_repeats(n, args.quick)
        q_dense, v_dense, t_build, t_solve, t_total = time_dense(mmdp, policy, reps)
        dq, dv = max_diff(ev, q_dense, v_dense)
        del q_dense
        row.update(
            {
                "dense_repeats": reps,
                "dense_build_seconds": t_build,
                "dense_solve_seconds": t_solve,
                "dense_total_seconds": t_total,
                "ratio_total": t_total / t_cp,
                "ratio_solve": t_solve / t_cp,
                "max_abs_diff_q": dq,
                "max_abs_diff_v": dv,
            }
        )
        if not (dq < TOLERANCE and dv < TOLERANCE):
            failures.append(f"n={n}: max |dQ| = {dq:.2e}, |dV| = {dv:.2e} >= {TOLERANCE:g}")
        rows.append(row)

    big = None
    if args.big_agents > 0:
        n, ub = args.big_agents, args.big_actions
        mmdp, policy = problem(n, ub, ns, args.seed + n)
        ev, t_cp = time_cp(mmdp, policy, cp_repeats)
        rq, rv = bellman_residual(mmdp, policy, ev, 10**4, args.seed)
        big = {
            "agents": n,
            "actions": ub,
            "states": ns,
            "joint_actions": ub**n,
            "cp_seconds": t_cp,
            "bellman_residual_q": rq,
            "bellman_residual_v": rv,
        }
        if not (rq < TOLERANCE and rv < TOLERANCE):
            failures.append(f"n={n}: Bellman residual {rq:.2e} / {rv:.2e} >= {TOLERANCE:g}")

    ns_all = np.array([r["agents"] for r in rows], dtype=float)
    t_cp_all = np.array([r["cp_seconds"] for r in rows])
    dense_rows = [r for r in rows if "dense_total_seconds" in r]
    growth = {
        "cp_loglog_slope": float(np.polyfit(np.log(ns_all), np.log(t_cp_all), 1)[0])
        if len(rows) >= 2
        else None,
        "cp_time_ratio_last_first": float(t_cp_all[-1] / t_cp_all[0]),
    }
    if len(dense_rows) >= 2:
        # Fit over the largest three sizes: at small n fixed overheads hide the |U|^n work.
        top = dense_rows[-3:]
        dn = np.array([r["agents"] for r in top], dtype=float)
        growth["dense_fit_agents"] = [int(x) for x in dn]
        for key in ("dense_total_seconds", "dense_build_seconds", "dense_solve_seconds"):
            t = np.array([r[key] for r in top])
            name = key.removesuffix("_seconds")
            growth[f"{name}_factor_per_agent_fit"] = float(np.exp(np.polyfit(dn, np.log(t), 1)[0]))
            growth[f"{name}_factor_per_agent_last"] = float(t[-1] / t[-2])
    summary = {
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "quick": args.quick,
        "cp_repeats": cp_repeats,
        "tolerance": TOLERANCE,
        "rows": rows,
        "cp_only": big,
        "growth": growth,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "failures": failures,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"|U| = {u}, |S| = {ns}, generate_mmdp(n, {u}, {ns}), random_policy(delta=0.05); "
            f"CP: median of {cp_repeats}, dense: median of "
            f"{'/'.join(str(r['dense_repeats']) for r in dense_rows)}; "
            f"OPENBLAS_NUM_THREADS={summary['openblas_num_threads']}"
        )
        print(
            f"{'n':>2} {'joint':>9} {'dense MB':>9} {'CP s':>9} {'build s':>9} {'solve s':>9} "
            f"{'total/CP':>9} {'solve/CP':>9} {'max|dQ|':>9} {'max|dV|':>9}"
        )
        for r in rows:
            head = (
                f"{r['agents']:>2} {r['joint_actions']:>9} {r['dense_bytes'] / 2**20:>9.0f} "
                f"{r['cp_seconds']:>9.2e}"
            )
            if "dense" in r:
                print(f"{head}  dense {r['dense']}")
                continue
            print(
                f"{head} {r['dense_build_seconds']:>9.3f} {r['dense_solve_seconds']:>9.4f} "
                f"{r['ratio_total']:>9.3g} {r['ratio_solve']:>9.3g} "
                f"{r['max_abs_diff_q']:>9.1e} {r['max_abs_diff_v']:>9.1e}"
            )
        if big is not None:
            print(
                f"n = {big['agents']}, |U| = {big['actions']} ({big['joint_actions']:.0e} joint "
                f"actions, dense impossible): CP {big['cp_seconds']:.2e} s; Bellman residual "
                f"at 10^4 random (s, u) {big['bellman_residual_q']:.1e}, of V "
                f"{big['bellman_residual_v']:.1e}"
            )
        g = growth
        print(
            f"CP time: log-log slope in n {g['cp_loglog_slope']:.2f}, "
            f"t(n={rows[-1]['agents']}) / t(n={rows[0]['agents']}) = "
            f"{g['cp_time_ratio_last_first']:.2f}"
        )
        if "dense_total_factor_per_agent_fit" in g:
            print(
                f"dense time per extra agent (fit over n = {g['dense_fit_agents']} / last "
                "step): "
                f"total {g['dense_total_factor_per_agent_fit']:.1f} / "
                f"{g['dense_total_factor_per_agent_last']:.1f}, "
                f"build {g['dense_build_factor_per_agent_fit']:.1f} / "
                f"{g['dense_build_factor_per_agent_last']:.1f}, "
                f"solve {g['dense_solve_factor_per_agent_fit']:.1f} / "
                f"{g['dense_solve_factor_per_agent_last']:.1f} (|U| = {u})"
            )
        print(f"peak RSS {summary['peak_rss_mb']:.0f} MB")
        for f in failures:
            print(f"FAILED: {f}")
    if failures:
        sys.exit(1)


if __name__ == "__main__":
    main()
