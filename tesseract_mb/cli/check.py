"""The ``check`` command: the paper's theorems checked on seeded random instances."""

from __future__ import annotations

import argparse
import math
from typing import Any

from tqdm.auto import tqdm

from ..checks import CHECK_NAMES, CheckReport, run_check
from ._options import _add_common
from ._shared import _emit, _fmt, _grid, _progress
from ._types import METHODS, _float_in, _int_at_least


def add_parser(sub: Any) -> None:
    """The ``check`` command's options, added to the subcommands ``sub``."""
    p = sub.add_parser(
        "check",
        help="check the paper's theorems on many seeded random instances",
        description="Run the theory checks: Theorem 1 (rank bound), Corollary 1.1 "
        "(geometric convergence), Lemma 1 (TV bound), Theorem 3 (evaluation error bound) on "
        "many seeded random instances, and Theorem 2's sample scaling (fitted exponents). "
        "Prints instances, violations and tightness (measured / bound); exits 1 on any "
        "violation, naming the seed that reproduces it.",
    )
    p.add_argument(
        "name",
        nargs="?",
        choices=(*CHECK_NAMES, "all"),
        default="all",
        help="which result to check (all)",
    )
    p.add_argument("--quick", action="store_true", help="small grids, few instances (CI)")
    p.add_argument(
        "--instances",
        type=_int_at_least(1),
        default=None,
        help="instances per configuration, seeds SEED..SEED+N-1 (theorem2: seeds per point)",
    )
    for flag, what in (("agents", "n"), ("actions", "|U|"), ("states", "|S|")):
        p.add_argument(
            f"--{flag}",
            type=_int_at_least(1),
            nargs="+",
            default=None,
            metavar="N",
            help=f"values of {what} to sweep (default: the check's grid; not theorem2)",
        )
    p.add_argument(
        "--estimators",
        choices=METHODS,
        nargs="+",
        default=None,
        help="estimators whose outputs lemma1 and theorem3 are checked on (all)",
    )
    p.add_argument(
        "--iterations",
        type=_int_at_least(1),
        default=None,
        help="Bellman iterations of corollary1 (20; 10 with --quick)",
    )
    p.add_argument(
        "--exponent-tol",
        type=_float_in(0.0, math.inf),
        default=None,
        help="theorem2: slack on the fitted ALS exponent before it is a violation (0.25)",
    )
    _add_common(p)
    p.set_defaults(func=_cmd_check)


#: The extra figure shown beside the tightness of each check: (key of CheckRow.extra, label).
_CHECK_EXTRA = {
    "theorem1": ("sharp_tightness_max", "sharp max"),
    "corollary1": ("final_error_max", "final err"),
    "lemma1": ("eps_max", "eps max"),
    "theorem3": ("entrywise_tightness_max", "eps_inf tight"),
}


def _check_text(rep: CheckReport) -> str:
    lines = [f"{rep.name}: {rep.claim}"]
    if rep.name == "theorem2":
        for sw in rep.sweeps:
            label = "|U|" if sw.axis == "actions" else "n"
            fixed = f"n = {sw.fixed}" if sw.axis == "actions" else f"|U| = {sw.fixed}"
            lines.append(
                f"samples to reach relative error {_rep_target(sw)} against {label} ({fixed})"
            )
            head = (label, "D", "|U|^n", *(f"{m} N" for m in sw.points), "paper N0")
            first = next(iter(sw.points.values()))
            row = next(r for r in rep.rows if r.config["axis"] == sw.axis)
            rows = [
                (str(v), str(first[j].degrees_of_freedom), str(first[j].joint_actions))
                + tuple(_fmt(sw.points[m][j].needed) for m in sw.points)
                + (_fmt(row.extra["paper_n0"][j]),)
                for j, v in enumerate(sw.values)
            ]
            lines.append(_grid(head, rows))
            what = "a in N ~ |U|^a" if sw.axis == "actions" else "c in N ~ |U|^(c n)"
            fitted = ", ".join(
                f"{m} {_fmt(None if e is None else e.exponent)}" for m, e in sw.exponents.items()
            )
            refs = ", ".join(f"{k} {_fmt(v)}" for k, v in sw.reference.items())
            lines.append(f"fitted exponent {what}: {fitted}; reference: {refs}")
    else:
        key, label = _CHECK_EXTRA[rep.name]
        vac = rep.name in ("lemma1", "theorem3")  # results with a premise that can fail
        head = ("configuration", "instances", "violations", *("vacuous",) * vac)
        head += ("tight med", "tight max", label, "seed")
        rows = []
        for r in rep.rows:
            med, mx = r.tightness_stats()
            cfg = " ".join(f"{k}={v}" for k, v in r.config.items())
            seed = str(r.violating_seeds[0]) if r.violating_seeds else "-"
            cells: tuple[str, ...] = (cfg, str(r.instances), str(r.violations))
            cells += (str(r.extra.get("vacuous", 0)),) * vac
            rows.append((*cells, _fmt(med), _fmt(mx), _fmt(r.extra.get(key)), seed))
        lines.append(_grid(head, rows))
    lines.extend(rep.notes)
    lines.append(f"{rep.name}: {rep.instances} instances, {rep.violations} violations")
    violation = rep.first_violation()
    if violation is not None:
        bad_cfg, bad_seed = violation
        lines.append(f"VIOLATION at seed {bad_seed}, configuration {bad_cfg}")
    return "\n".join(lines)


def _rep_target(sw: Any) -> str:
    pts = next(iter(sw.points.values()))
    return _fmt(pts[0].target) if pts else "n/a"


def _cmd_check(args: argparse.Namespace) -> int:
    names = CHECK_NAMES if args.name == "all" else (args.name,)
    unused = [
        flag
        for flag, value, uses in (
            ("--agents", args.agents, set(CHECK_NAMES) - {"theorem2"}),
            ("--actions", args.actions, set(CHECK_NAMES) - {"theorem2"}),
            ("--states", args.states, set(CHECK_NAMES) - {"theorem2"}),
            ("--estimators", args.estimators, {"lemma1", "theorem3"}),
            ("--iterations", args.iterations, {"corollary1"}),
            ("--exponent-tol", args.exponent_tol, {"theorem2"}),
        )
        if value is not None and not uses & set(names)
    ]
    if unused:
        raise ValueError(f"{', '.join(unused)}: not used by 'check {args.name}'.")
    reports = []
    for name in names:
        bar = tqdm(desc=name, unit="instance", disable=not _progress(args), leave=False)

        def tick(done: int, total: int, bar: Any = bar) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        try:
            reports.append(
                run_check(
                    name,
                    quick=args.quick,
                    instances=args.instances,
                    seed=args.seed,
                    agents=args.agents,
                    actions=args.actions,
                    states=args.states,
                    estimators=args.estimators,
                    n_iter=args.iterations,
                    exponent_tol=0.25 if args.exponent_tol is None else args.exponent_tol,
                    progress=tick,
                )
            )
        finally:
            bar.close()
    payload = {
        "command": "check",
        "seed": args.seed,
        "config": {"name": args.name, "quick": args.quick, "instances": args.instances},
        "checks": [r.summary() for r in reports],
        "passed": all(r.passed for r in reports),
    }
    _emit(args, payload, "\n\n".join(_check_text(r) for r in reports))
    return 0 if payload["passed"] else 1
