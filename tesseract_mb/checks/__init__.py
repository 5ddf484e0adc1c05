"""Runners that try each of the paper's results on many seeded random instances.

One runner per result (``theorem1``, ``corollary1``, ``lemma1``, ``theorem3``, ``theorem2``),
all through `run_check`. A runner sweeps a grid of configurations (agents, actions,
states, transition structure and, where estimates are involved, the estimator); every
instance is rebuilt from its integer seed and its configuration alone, so the seed a violation
reports reproduces it (``--seed S --instances 1`` with the same sizes). The result is a
`CheckReport`: per configuration, the instances, the violations, and the tightness
measured / bound (median and max; at most 1 when the result holds).

The bound each runner tests is a parameter (``bound``), so a deliberately wrong bound can be
fed in to show that the runner catches it (tests/test_checks.py does).

``tesseract-mb check`` and the scripts in ``theory_checks/`` run this code. The package has
one module per job: `.grids` (each check's claim and its full and quick grids, as data),
`.configs` (a grid into configurations, checked against the limits before any work),
`.instances` (one seeded instance of each result, measured against its bound), `.runners`
(`run_check`, `measure_instance`) and `.reports` (`CheckRow`, `CheckReport`).
"""

from __future__ import annotations

from .grids import ABS_TOL as ABS_TOL
from .grids import CHECK_NAMES, ESTIMATORS
from .grids import CLAIMS as CLAIMS
from .grids import GRIDS as GRIDS
from .grids import MAX_CHECK_INSTANCES as MAX_CHECK_INSTANCES
from .grids import MAX_CHECK_ITER as MAX_CHECK_ITER
from .grids import MAX_CHECK_SIZES as MAX_CHECK_SIZES
from .grids import MAX_INSTANCES as MAX_INSTANCES
from .grids import REL_TOL as REL_TOL
from .grids import THEOREM2_SWEEPS as THEOREM2_SWEEPS
from .grids import AxisSweep as AxisSweep
from .grids import SizeGrid as SizeGrid
from .grids import SweepGrid as SweepGrid
from .reports import CheckReport, CheckRow
from .runners import measure_instance, run_check

__all__ = [
    "CHECK_NAMES",
    "ESTIMATORS",
    "CheckReport",
    "CheckRow",
    "measure_instance",
    "run_check",
]
