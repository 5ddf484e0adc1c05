"""The reports of the checks: one `CheckRow` per configuration, one `CheckReport` per check.

A row holds the instances' seeds, their tightness (measured / bound, at most 1 when the
result holds), the violating seeds and check-specific figures; `CheckReport.summary` is
what ``tesseract-mb check --json`` prints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..scaling import ScalingSweep

__all__ = ["CheckReport", "CheckRow"]


@dataclass(frozen=True)
class CheckRow:
    """One configuration of a check.

    Attributes
    ----------
    config : dict
        The configuration (sizes, structure, estimator).
    seeds : tuple of int
        The instance seeds tried.
    tightness : tuple of float
        measured / bound for every instance (at most 1 when the result holds).
    violating_seeds : tuple of int
        Seeds of the instances where the measurement exceeded the bound.
    extra : dict
        Check-specific figures (for example the sharper bound's tightness).
    """

    config: dict[str, Any]
    seeds: tuple[int, ...]
    tightness: tuple[float, ...]
    violating_seeds: tuple[int, ...]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def instances(self) -> int:
        return len(self.seeds)

    @property
    def violations(self) -> int:
        return len(self.violating_seeds)

    def tightness_stats(self) -> tuple[float, float]:
        t = np.asarray(self.tightness, dtype=float)
        t = t[~np.isnan(t)]  # vacuous instances; an infinite tightness (a violation) stays
        if t.size == 0:
            return math.nan, math.nan
        return float(np.median(t)), float(t.max())

    def summary(self) -> dict[str, Any]:
        med, mx = self.tightness_stats()
        return {
            **self.config,
            "instances": self.instances,
            "violations": self.violations,
            "tightness_median": med,
            "tightness_max": mx,
            "violating_seeds": list(self.violating_seeds),
            **self.extra,
        }


@dataclass(frozen=True)
class CheckReport:
    """The result of one check: its claim, one row per configuration, and extra tables."""

    name: str
    claim: str
    rows: tuple[CheckRow, ...]
    seed: int
    sweeps: tuple[ScalingSweep, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def instances(self) -> int:
        return sum(r.instances for r in self.rows)

    @property
    def violations(self) -> int:
        return sum(r.violations for r in self.rows)

    @property
    def passed(self) -> bool:
        return self.violations == 0

    def first_violation(self) -> tuple[dict[str, Any], int] | None:
        for r in self.rows:
            if r.violating_seeds:
                return r.config, r.violating_seeds[0]
        return None

    def summary(self) -> dict[str, Any]:
        return {
            "check": self.name,
            "claim": self.claim,
            "seed": self.seed,
            "instances": self.instances,
            "violations": self.violations,
            "passed": self.passed,
            "rows": [r.summary() for r in self.rows],
            "sweeps": [_sweep_summary(s) for s in self.sweeps],
            "notes": list(self.notes),
        }


def _sweep_summary(sw: ScalingSweep) -> dict[str, Any]:
    return {
        "axis": sw.axis,
        "fixed": sw.fixed,
        "values": list(sw.values),
        "needed": {m: [p.needed for p in pts] for m, pts in sw.points.items()},
        "degrees_of_freedom": [p.degrees_of_freedom for p in next(iter(sw.points.values()))],
        "exponents": {m: (None if e is None else e.exponent) for m, e in sw.exponents.items()},
        "reference": dict(sw.reference),
    }
