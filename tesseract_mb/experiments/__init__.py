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

The package has a module per experiment (its run function, its grid and its figure, and
``SPEC``, the `_Spec` that ties them together), `_plotting` for the figure code they share
and `_spec` for the `_Spec` record; this module registers them and runs them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .._validation import check_choice, check_int
from ..scaling import MAX_SEEDS
from ..sweep import SweepResult, run_sweep
from . import _plotting, planner, sample_vs_error, scaling, tensor_games, theorem3
from ._spec import _Spec

# The rest of the public names, importable from here as before the package (run functions keep
# their module's path: Dask workers import them from there).
from .planner import planner_run as planner_run
from .sample_vs_error import SAMPLE_METHODS as SAMPLE_METHODS
from .sample_vs_error import sample_vs_error_run as sample_vs_error_run
from .scaling import scaling_run as scaling_run
from .tensor_games import GAME_METHODS as GAME_METHODS
from .tensor_games import tensor_games_run as tensor_games_run
from .theorem3 import theorem3_run as theorem3_run

__all__ = ["EXPERIMENTS", "ExperimentResult", "run_experiment"]

EXPERIMENTS: tuple[str, ...] = ("sample-vs-error", "scaling", "tensor-games", "theorem3", "planner")

_SPECS: dict[str, _Spec] = {
    "sample-vs-error": sample_vs_error.SPEC,
    "scaling": scaling.SPEC,
    "tensor-games": tensor_games.SPEC,
    "theorem3": theorem3.SPEC,
    "planner": planner.SPEC,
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
    figures = _plotting.draw(spec, result.rows, out / stem)
    return ExperimentResult(name, result.path, figures, result)
