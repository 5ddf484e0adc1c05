"""The figure code every experiment shares: the axes' finish, and drawing a spec's figures
and saving each as PNG and SVG, deterministically (the same rows give the same bytes)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ._spec import _Spec

#: Figures are rendered with these settings: a fixed SVG id salt and resolution, so that the
#: files do not change from run to run or machine to machine.
RC_PARAMS: dict[str, Any] = {"svg.hashsalt": "tesseract-mb", "figure.dpi": 100}
#: The size of a panel figure (NAME-KEY.*), drawn on one axes.
PANEL_FIGSIZE: tuple[float, float] = (6, 4.2)


def finish_axes(ax: Any) -> None:
    """The grid (major and minor lines) and the legend of a line plot's axes."""
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def save(fig: Any, path_stem: Path) -> list[Path]:
    """Save ``fig`` as ``STEM.png`` and ``STEM.svg``, without their date and software fields,
    each written to a temporary file and moved into place."""
    paths = []
    for ext, meta in (("png", {"Software": None}), ("svg", {"Date": None})):
        path = path_stem.with_name(f"{path_stem.name}.{ext}")
        tmp = path.with_name(path.name + ".tmp")
        fig.savefig(tmp, format=ext, metadata=meta)
        tmp.replace(path)
        paths.append(path)
    return paths


def draw(spec: _Spec, rows: list[dict[str, str]], stem: Path) -> tuple[Path, ...]:
    """Draw ``spec``'s figure of ``rows`` (``STEM.png``, ``STEM.svg``) and its panels, if any
    (``STEM-KEY.png``, ``STEM-KEY.svg``); the paths, in that order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    with matplotlib.rc_context(RC_PARAMS):
        fig, axes = plt.subplots(*spec.layout, figsize=spec.figsize, constrained_layout=True)
        try:
            spec.plot(rows, axes)
            paths += save(fig, stem)
        finally:
            plt.close(fig)
        for key, draw_panel in (spec.panels(rows) if spec.panels is not None else {}).items():
            fig, ax = plt.subplots(figsize=PANEL_FIGSIZE, constrained_layout=True)
            try:
                draw_panel(ax)
                paths += save(fig, stem.with_name(f"{stem.name}-{key}"))
            finally:
                plt.close(fig)
    return tuple(paths)
