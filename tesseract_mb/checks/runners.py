"""`run_check` and `measure_instance`: a check's grid of seeded instances into a report.

A grid check (`GRID_CHECKS`) runs every configuration of its grid (`tesseract_mb.checks.
configs`) ``instances`` times, instance j with seed ``seed + j``, measures each
(`tesseract_mb.checks.instances`) and gathers them into one `CheckRow` per configuration.
Theorem 2 runs its scaling sweeps instead (`tesseract_mb.scaling.scaling_sweep`) and reports
one row per sweep with the fitted exponents.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .._validation import (
    NONE,
    Checked,
    Flag,
    Int,
    Options,
    Real,
    check_choice,
    check_int,
    validate_params,
)
from ..estimators.registry import estimator_names
from ..mmdp import STRUCTURES
from ..policies import uniform_policy
from ..scaling import SCALING_METHODS, ScalingSweep, scaling_instance, scaling_sweep
from ..sparse import frobenius_norm
from ..theory import theorem1_bound, theorem2_terms
from . import instances as _instances
from .configs import CONFIG_KEYS, check_dense, configurations
from .grids import (
    CHECK_NAMES,
    CLAIMS,
    ESTIMATOR_CHECKS,
    GRID_CHECKS,
    GRIDS,
    MAX_CHECK_ITER,
    MAX_CHECK_SIZES,
    MAX_INSTANCES,
    SizeGrid,
    SweepGrid,
)
from .instances import Outcome
from .reports import CheckReport, CheckRow

__all__ = ["measure_instance", "run_check"]


def _instance(
    name: str, bound: Callable[[Any], Any], n_iter: int | None
) -> Callable[[dict[str, Any], int], Outcome]:
    """The instance of grid check ``name``: ``(config, seed) -> Outcome`` against ``bound``."""
    if name == "corollary1":
        assert n_iter is not None  # corollary1's grids give one
        return lambda c, s: _instances.corollary1(c, s, bound, n_iter)
    measure = {
        "theorem1": _instances.theorem1,
        "lemma1": _instances.lemma1,
        "theorem3": _instances.theorem3,
    }[name]
    return lambda c, s: measure(c, s, bound)


@validate_params(
    name=Options(GRID_CHECKS),
    config=Checked(
        "a mapping with agents, actions, states (ints >= 1), structure (and estimator for "
        "lemma1 and theorem3)"
    ),
    seed=Int(0),
)
def measure_instance(name: str, config: dict[str, Any], seed: int) -> dict[str, Any]:
    """One instance of a check with the paper's bound: measured, bound, tightness and extras.

    ``config`` holds agents, actions, states, structure (and estimator for lemma1 / theorem3);
    the instance is the one `run_check` builds for that configuration and seed.
    """
    f = "measure_instance"
    keys = CONFIG_KEYS + (("estimator",) if name in ESTIMATOR_CHECKS else ())
    if not isinstance(config, Mapping) or any(k not in config for k in keys):
        raise TypeError(
            f"The 'config' parameter of {f} must be a mapping with the keys {list(keys)} for "
            f"the {name} check. Got {config!r} instead."
        )
    config = dict(config)
    for key in CONFIG_KEYS[:3]:
        config[key] = check_int(
            config[key], f"config[{key}]", low=1, high=MAX_CHECK_SIZES[key], func=f
        )
    check_choice(config["structure"], "config[structure]", STRUCTURES, func=f)
    if "estimator" in keys:
        check_choice(config["estimator"], "config[estimator]", estimator_names(), func=f)
    check_dense(config["agents"], config["actions"], config["states"], name, f)
    grid = GRIDS[name]["full"]
    assert isinstance(grid, SizeGrid)
    out = _instance(name, _default_bound(name), grid.n_iter)(config, seed)
    return {
        "measured": out.measured,
        "bound": out.bound,
        "tightness": out.tightness,
        "violated": out.violated,
        "vacuous": out.vacuous,
        **out.extra,
    }


def _default_bound(name: str) -> Callable[[Any], Any]:
    if name in ("theorem1", "corollary1"):
        return lambda m: theorem1_bound(m.reward_rank, m.transition_rank, m.n_states)
    if name == "lemma1":
        return lambda tv: tv.bound
    if name == "theorem3":
        return lambda ev: ev.bound
    # theorem2: the largest exponent the paper allows on each axis
    return lambda sweep: sweep.reference["paper"]


_SIZES = Checked("a non-empty sequence of ints >= 1, or None (the check's grid)")


@validate_params(
    name=Options(CHECK_NAMES),
    quick=Flag(),
    instances=(Int(1, MAX_INSTANCES), NONE),  # and those of the whole grid, in the body
    seed=Int(0),
    agents=_SIZES,
    actions=_SIZES,
    states=_SIZES,
    estimators=Checked("a sequence of registered estimator names, or None"),
    bound=Checked("a callable, or None (the paper's bound)"),
    n_iter=(Int(1, MAX_CHECK_ITER), NONE),
    exponent_tol=Real(0.0),
    progress=Checked("a callable(done, total), or None"),
)
def run_check(
    name: str,
    *,
    quick: bool = False,
    instances: int | None = None,
    seed: int = 0,
    agents: Sequence[int] | None = None,
    actions: Sequence[int] | None = None,
    states: Sequence[int] | None = None,
    estimators: Sequence[str] | None = None,
    bound: Callable[[Any], Any] | None = None,
    n_iter: int | None = None,
    exponent_tol: float = 0.25,
    progress: Callable[[int, int], None] | None = None,
) -> CheckReport:
    """Run one check over its grid of configurations and seeded instances.

    Parameters
    ----------
    name : {"theorem1", "corollary1", "lemma1", "theorem3", "theorem2"}
    quick : bool, default False
        Smaller grids and fewer instances (the CI version).
    instances : int in [1, 100], optional
        Instances per configuration; instance j has seed ``seed + j`` (so a later ``seed``
        runs more). At most `MAX_CHECK_INSTANCES` over the whole grid.
    seed : int >= 0, default 0
    agents, actions, states : sequences of int, optional
        The sizes swept (default: the check's grid). Every configuration's dense references
        (|S| |U|^n |S| entries) must fit `DEFAULT_MAX_THEORY_ENTRIES`; checked before any
        instance runs.
    estimators : sequence of {"als", "rtpm", "tabular"}, optional
        Estimators whose outputs Lemma 1 and Theorem 3 are checked on (default all).
    bound : callable, optional
        The bound to test, replacing the paper's (to show that a wrong bound is caught):
        theorem1 ``f(mmdp) -> rank``; corollary1 ``f(mmdp) -> rank`` at which geometric
        convergence is claimed; lemma1 ``f(TransitionTV) -> array (|S|, *U)``; theorem3
        ``f(EvaluationError) -> float``; theorem2 ``f(ScalingSweep) -> largest allowed ALS
        exponent`` (default the paper's).
    n_iter : int in [1, 500], optional
        Bellman iterations of corollary1 (default 20, quick 10).
    exponent_tol : float, default 0.25
        Theorem 2: slack on the fitted exponent before it counts as a violation.
    progress : callable(done, total), optional

    Returns
    -------
    CheckReport
    """
    f = "run_check"
    for key, value in (("bound", bound), ("progress", progress)):
        if value is not None and not callable(value):
            raise TypeError(
                f"The {key!r} parameter of {f} must be a callable, or None. Got {value!r} instead."
            )
    the_bound = bound if bound is not None else _default_bound(name)
    if name == "theorem2":
        return _run_theorem2(quick, seed, the_bound, exponent_tol, instances, progress)
    grid = GRIDS[name]["quick" if quick else "full"]
    assert isinstance(grid, SizeGrid)
    count = instances if instances is not None else grid.instances
    configs = configurations(name, grid, agents, actions, states, estimators, count, f)
    run = _instance(name, the_bound, n_iter if n_iter is not None else grid.n_iter)
    rows = []
    total, done = len(configs) * count, 0
    for cfg in configs:
        seeds = tuple(range(seed, seed + count))
        outs = []
        for s in seeds:
            outs.append(run(cfg, s))
            done += 1
            if progress is not None:
                progress(done, total)
        rows.append(_row(name, cfg, seeds, outs))
    return CheckReport(name, CLAIMS[name], tuple(rows), seed, notes=_notes(name, rows, total))


def _row(name: str, cfg: dict[str, Any], seeds: tuple[int, ...], outs: list[Outcome]) -> CheckRow:
    """One configuration's row: its outcomes, and the maximum of every extra figure (the
    count of vacuous instances and of signed estimates where there are any)."""
    extra: dict[str, Any] = {}
    keys = list(dict.fromkeys(k for o in outs for k in o.extra))
    if name in ESTIMATOR_CHECKS:
        extra["vacuous"] = sum(o.vacuous for o in outs)
    for key in keys:
        vals = np.array([o.extra.get(key, math.nan) for o in outs], dtype=float)
        if key == "signed":
            extra[key] = int(np.nansum(vals))
        else:
            extra[f"{key}_max"] = float(np.nanmax(vals)) if np.any(~np.isnan(vals)) else math.nan
    return CheckRow(
        config=cfg,
        seeds=seeds,
        tightness=tuple(o.tightness for o in outs),
        violating_seeds=tuple(s for s, o in zip(seeds, outs, strict=True) if o.violated),
        extra=extra,
    )


def _notes(name: str, rows: list[CheckRow], total: int) -> tuple[str, ...]:
    """The report's notes: Theorem 3's signed estimates, and vacuous instances."""
    notes: tuple[str, ...] = ()
    if name == "theorem3":
        signed = sum(r.extra.get("signed", 0) for r in rows)
        notes = (
            f"{signed} of {total} estimates had P-hat with negative entries: the proof of "
            "Theorem 3 assumes P' = f P-hat is a distribution and does not cover them "
            "(counted like the others; docs/theory.md).",
        )
    if name in ESTIMATOR_CHECKS:
        vacuous = sum(r.extra.get("vacuous", 0) for r in rows)
        if vacuous:
            notes += (
                f"{vacuous} instance(s) had a row of P-hat summing to <= 0 with eps |S| >= 1, "
                "where the result says nothing (no tightness, not a violation).",
            )
    return notes


def _paper_n0(sw: ScalingSweep, value: int) -> float:
    """Theorem 2's N0 with C1 = C2 = 1, delta = 0.1, eps = target * ||R||_F, on seed 0's MMDP.

    N0 is what the proof's constants give (t_mix + max{2 M N1, 2 N2 / Delta, N3}); printed
    beside the measured samples to show how far the proof's polynomial is from practice.
    """
    n, u = (sw.fixed, value) if sw.axis == "actions" else (value, sw.fixed)
    m = scaling_instance(n, u, rank=sw.rank, seed=0, rng=sw.entropy)
    eps = sw.target * frobenius_norm(m.reward(0))
    pi = uniform_policy(1, n, u)
    return theorem2_terms(m, pi, eps, 0.1).n0


def _run_theorem2(
    quick: bool,
    seed: int,
    bound: Callable[[ScalingSweep], float],
    tol: float,
    seeds: int | None,
    progress: Callable[[int, int], None] | None,
) -> CheckReport:
    grid = GRIDS["theorem2"]["quick" if quick else "full"]
    assert isinstance(grid, SweepGrid)
    n_seeds = seeds if seeds is not None else grid.seeds
    total = sum(len(spec.values) for spec in grid.sweeps) * len(SCALING_METHODS)
    done = [0]

    def tick(_: object) -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    sweeps, rows = [], []
    for spec in grid.sweeps:
        axis, values, fixed = spec.axis, spec.values, spec.fixed
        sw = scaling_sweep(axis, values, fixed=fixed, seeds=n_seeds, rng=seed, progress=tick)
        sweeps.append(sw)
        als = sw.exponents.get("als")
        allowed = float(bound(sw)) + tol
        # A size where ALS never reached the target within its budget is a violation too:
        # leaving it out of the fit would bias the exponent down.
        censored = any(p.needed is None for p in sw.points.get("als", ()))
        measured = math.inf if als is None or censored else als.exponent
        cfg = {"axis": axis, "fixed": fixed, "values": ",".join(map(str, values))}
        sweep_extra: dict[str, Any] = {
            f"{m}_exponent": (math.nan if e is None else e.exponent)
            for m, e in sw.exponents.items()
        }
        sweep_extra.update({f"ref_{k}": v for k, v in sw.reference.items()})
        sweep_extra["paper_n0"] = [_paper_n0(sw, v) for v in values]
        rows.append(
            CheckRow(
                config=cfg,
                seeds=tuple(range(seed, seed + n_seeds)),
                tightness=(measured / allowed if allowed > 0 else math.inf,),
                violating_seeds=(seed,) if measured > allowed else (),
                extra=sweep_extra,
            )
        )
    notes = (
        "paper N0 = t_mix + max{2 M N1, 2 N2 / Delta, N3} of Theorem 2's proof with "
        "C1 = C2 = 1, delta = 0.1, eps = target ||R||_F (the computable terms, seed 0's model).",
        "tightness = fitted ALS exponent / (the paper's exponent + tolerance "
        f"{tol:g}); a violation means ALS needed samples growing faster than |U|^(n/2), or "
        "did not reach the target at some size within its budget (4000 D).",
    )
    return CheckReport("theorem2", CLAIMS["theorem2"], tuple(rows), seed, tuple(sweeps), notes)
