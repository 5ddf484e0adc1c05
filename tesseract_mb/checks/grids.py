"""What each check claims and the grids it runs on, as data.

`GRIDS` holds, per check, its full grid and its quick one (``tesseract-mb check --quick``,
the CI version): for the four grid checks the sizes swept and the instances per
configuration (`SizeGrid`), for Theorem 2 the scaling sweeps and the seeds per point
(`SweepGrid`). Nothing here runs: `tesseract_mb.checks.configs` turns a grid into the
configurations a runner measures, after checking that they fit the limits below.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..scaling import MAX_SEEDS
from ..theory import DEFAULT_MAX_THEORY_ENTRIES

__all__ = [
    "CHECK_NAMES",
    "CLAIMS",
    "ESTIMATORS",
    "ESTIMATOR_CHECKS",
    "GRIDS",
    "GRID_CHECKS",
    "THEOREM2_SWEEPS",
    "AxisSweep",
    "SizeGrid",
    "SweepGrid",
]

CHECK_NAMES: tuple[str, ...] = ("theorem1", "corollary1", "lemma1", "theorem3", "theorem2")
#: Estimators whose outputs Lemma 1 and Theorem 3 are checked on by default (any registered
#: estimator can be asked for, `tesseract_mb.estimators.registry`).
ESTIMATORS: tuple[str, ...] = ("als", "rtpm", "tabular")
#: The checks whose configurations also sweep the estimator (the others fit nothing).
ESTIMATOR_CHECKS: tuple[str, ...] = ("lemma1", "theorem3")

#: Relative slack for rounding when comparing a measurement with its bound.
REL_TOL = 1e-9
ABS_TOL = 1e-12

#: Instances per configuration (theorem2: seeds per point), as `scaling.MAX_SEEDS`: five
#: times the full default; instance j has seed ``seed + j``, so a later ``seed`` runs more.
MAX_INSTANCES = MAX_SEEDS
#: Instances one `run_check` runs at most (configurations times instances per
#: configuration), checked before the first is built: each is a model, maybe a fit, and
#: dense references (about 10 ms at the smallest sizes).
MAX_CHECK_INSTANCES = 10**4
#: Bellman iterations of corollary1 per instance: corollary1 draws gamma <= 0.95, whose
#: gamma^500 < 1e-11, so past t = 500 the comparison is within rounding (`ABS_TOL`).
MAX_CHECK_ITER = 500
#: Largest agents, actions and states of a checked configuration (each one alone; the dense
#: references bound their product |S| |U|^n |S| by `DEFAULT_MAX_THEORY_ENTRIES`).
MAX_CHECK_SIZES = {"agents": 64, "actions": DEFAULT_MAX_THEORY_ENTRIES, "states": 1000}

CLAIMS = {
    "theorem1": "rank(Q^pi(s)) <= k1 + k2 |S| (lower bound: largest unfolding rank)",
    "corollary1": "||Q_t - Q^pi||_inf <= gamma^t ||Q_0 - Q^pi||_inf at rank k1 + k2 |S|",
    "lemma1": "TV(f P-hat(.|s,u), P(.|s,u)) <= (|1-f| + f |S| eps) / 2 at every (s, u)",
    "theorem3": (
        "sup |Q^pi_{P,R} - Q^pi_{P-hat,R-hat}| <= (|1-f| + f|S|eps) g / (2 (1-g)^2) + eps / (1-g)"
    ),
    "theorem2": (
        "samples to reach relative Frobenius error eps / ||R||_F grow at most like |U|^(n/2) "
        "(fitted exponents)"
    ),
}


@dataclass(frozen=True)
class SizeGrid:
    """A grid check's sizes: every agents x actions x states, times every transition
    structure (and estimator, for `ESTIMATOR_CHECKS`), ``instances`` seeds each."""

    agents: tuple[int, ...]
    actions: tuple[int, ...]
    states: tuple[int, ...]
    instances: int
    #: Bellman iterations per instance (corollary1 only).
    n_iter: int | None = None


@dataclass(frozen=True)
class AxisSweep:
    """One scaling sweep of Theorem 2: ``axis`` ("actions" or "agents") over ``values``,
    the other size held at ``fixed``."""

    axis: str
    values: tuple[int, ...]
    fixed: int


@dataclass(frozen=True)
class SweepGrid:
    """Theorem 2's grid: its scaling sweeps and the seeds per point."""

    sweeps: tuple[AxisSweep, ...]
    seeds: int


#: Per check, its "full" grid and its "quick" one.
GRIDS: dict[str, dict[str, SizeGrid | SweepGrid]] = {
    "theorem1": {
        # n = 6, |U| = 3 has a 27 x 27 square unfolding, large enough to show the full rank.
        "full": SizeGrid(agents=(2, 3, 4, 6), actions=(2, 3), states=(2, 3, 4), instances=20),
        "quick": SizeGrid(agents=(2, 4), actions=(3,), states=(3, 4), instances=5),
    },
    "corollary1": {
        "full": SizeGrid(agents=(2, 3), actions=(2, 3), states=(2, 3), instances=10, n_iter=20),
        "quick": SizeGrid(agents=(2, 3), actions=(3,), states=(3,), instances=3, n_iter=10),
    },
    "lemma1": {
        "full": SizeGrid(agents=(1, 2, 3), actions=(2, 3), states=(2, 3, 4), instances=5),
        "quick": SizeGrid(agents=(1, 2, 3), actions=(3,), states=(3,), instances=2),
    },
    "theorem3": {
        "full": SizeGrid(agents=(1, 2, 3), actions=(2, 3), states=(2, 3, 4), instances=5),
        "quick": SizeGrid(agents=(1, 2, 3), actions=(3,), states=(3,), instances=2),
    },
    "theorem2": {
        # With 3 seeds the ALS exponent over |U| = 3..6 is noise (D grows only 2.3x there); a
        # wider |U| range and 5 seeds give a stable one (measured 1.19 over |U| = 4..12 at
        # n = 3).
        "full": SweepGrid(
            (AxisSweep("actions", (4, 6, 8, 12), 3), AxisSweep("agents", (2, 3, 4, 5), 4)),
            seeds=5,
        ),
        "quick": SweepGrid(
            (AxisSweep("actions", (3, 4, 6), 3), AxisSweep("agents", (2, 3, 4), 4)), seeds=2
        ),
    },
}

#: Theorem 2's grids (the same mapping as ``GRIDS["theorem2"]``).
THEOREM2_SWEEPS = GRIDS["theorem2"]
#: The checks that sweep sizes (`SizeGrid`), in `CHECK_NAMES` order.
GRID_CHECKS: tuple[str, ...] = tuple(
    name for name in CHECK_NAMES if isinstance(GRIDS[name]["full"], SizeGrid)
)
