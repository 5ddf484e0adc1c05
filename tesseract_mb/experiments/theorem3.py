"""``theorem3``: the measured sup policy-evaluation error against Theorem 3's bound, on the
instances of the theorem3 check."""

from __future__ import annotations

import math
from typing import Any

from ..checks import measure_instance
from ._plotting import finish_axes
from ._spec import _Spec


def theorem3_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """Theorem 3 on one instance of the theorem3 check (measured sup error and bound)."""
    cfg = {k: config[k] for k in ("agents", "actions", "states", "structure", "estimator")}
    out = measure_instance("theorem3", cfg, int(config["instance_seed"]))
    del seed
    keep = (
        "measured",
        "bound",
        "tightness",
        "violated",
        "vacuous",
        "entrywise_tightness",
        "signed",
    )
    return {k: out.get(k, math.nan) for k in keep}


def _theorem3_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    # Instance j is the theorem3 check's instance with seed root + j.
    agents = (1, 2, 3)
    out = []
    for n in agents:
        for u in (3,) if quick else (2, 3):
            for ns in (3,) if quick else (2, 3, 4):
                for structure in ("mixture", "independent"):
                    for estimator in ("als", "rtpm", "tabular"):
                        for inst in range(seeds):
                            out.append(
                                {
                                    "agents": n,
                                    "actions": u,
                                    "states": ns,
                                    "structure": structure,
                                    "estimator": estimator,
                                    "instance_seed": root + inst,
                                }
                            )
    return out


def _plot_theorem3(rows: list[dict[str, str]], ax_pair: Any) -> None:
    ax, ax_t = ax_pair
    lo, hi = math.inf, 0.0
    for est in ("als", "rtpm", "tabular"):
        sel = [r for r in rows if r["estimator"] == est and not _truthy(r["vacuous"])]
        b = [float(r["bound"]) for r in sel]
        y = [float(r["measured"]) for r in sel]
        ax.scatter(b, y, s=12, alpha=0.7, label=est)
        # An automatic range: a violation (tightness > 1) must show, not fall off the axis.
        ax_t.hist([float(r["tightness"]) for r in sel], bins=30, alpha=0.5, label=est)
        if b:
            lo, hi = min(lo, *b, *y), max(hi, *b, *y)
    if hi > 0:
        ax.plot([lo, hi], [lo, hi], "k--", label="y = x (the bound)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Theorem 3 bound")
    ax.set_ylabel("measured sup |Q - Q-hat|")
    finish_axes(ax)
    ax_t.set_xlabel("tightness = measured / bound")
    ax_t.set_ylabel("instances")
    ax_t.legend(fontsize=8)


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("true", "1", "1.0")


SPEC = _Spec(_theorem3_configs, theorem3_run, _plot_theorem3, seeds=5, quick_seeds=1)
