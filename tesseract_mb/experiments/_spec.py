"""What an experiment is: its grid, its run function, its figure and its seed counts."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class _Spec:
    """One experiment. ``configs(quick, seeds, root)`` is the grid (instances explicit in the
    configurations), ``run(config, seed)`` a top-level function of the experiment's module
    (so that Dask workers can import it) and ``plot(rows, axes)`` draws the CSV rows on the
    ``layout`` of axes."""

    configs: Callable[[bool, int, int], list[dict[str, Any]]]
    run: Callable[[dict[str, Any], int], dict[str, Any]]
    plot: Callable[[list[dict[str, str]], Any], None]
    seeds: int
    quick_seeds: int
    layout: tuple[int, int] = (1, 2)
    figsize: tuple[float, float] = (11, 4.2)
    # Extra figures, one per key (NAME-KEY.png / .svg), each drawn on its own axes.
    panels: Callable[[list[dict[str, str]]], dict[str, Callable[[Any], None]]] | None = None
