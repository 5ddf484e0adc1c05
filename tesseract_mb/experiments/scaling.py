"""``scaling``: samples to reach relative error 0.1 against |U| (fixed n) and n (fixed |U|)
for ALS, RTPM and tabular, with fitted exponents and the curves |U|^(n/2), |U|^n and D."""

from __future__ import annotations

import math
from typing import Any

from ..scaling import fit_exponent, samples_to_accuracy
from ._plotting import finish_axes
from ._spec import _Spec


def scaling_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """Samples one method needs at one size: the median error over ``seeds`` instances.

    Exactly the measurement of ``tesseract-mb check theorem2`` (the same instances for the
    same ``root``), so the figure and the check report the same numbers.
    """
    res = samples_to_accuracy(
        str(config["method"]),
        int(config["agents"]),
        int(config["actions"]),
        rank=int(config["rank"]),
        target=float(config["target"]),
        seeds=int(config["seeds"]),
        rng=int(config["root"]),
    )
    del seed  # fixed by root and the size (every method sees the same instances)
    return {
        "needed": -1 if res.needed is None else res.needed,
        "degrees_of_freedom": res.degrees_of_freedom,
        "joint_actions": res.joint_actions,
        "curve": ";".join(f"{n}:{e!r}" for n, e in res.curve),
    }


def _scaling_configs(quick: bool, seeds: int, root: int) -> list[dict[str, Any]]:
    sweeps = (
        (("actions", (3, 4, 6), 3), ("agents", (2, 3, 4), 4))
        if quick
        else (("actions", (4, 6, 8, 12), 3), ("agents", (2, 3, 4, 5), 4))
    )
    out = []
    for axis, values, fixed in sweeps:
        for v in values:
            n, u = (fixed, v) if axis == "actions" else (v, fixed)
            for method in ("als", "rtpm", "tabular"):
                out.append(
                    {
                        "axis": axis,
                        "method": method,
                        "agents": n,
                        "actions": u,
                        "rank": 2,
                        "target": 0.1,
                        "seeds": seeds,
                        "root": root,
                    }
                )
    return out


def _plot_scaling(rows: list[dict[str, str]], ax_pair: Any) -> None:
    for ax, axis in zip(ax_pair, ("actions", "agents"), strict=True):
        sel = [r for r in rows if r["axis"] == axis]
        if not sel:
            continue
        xkey = "actions" if axis == "actions" else "agents"
        fixed = int(sel[0]["agents" if axis == "actions" else "actions"])
        for method in ("als", "rtpm", "tabular"):
            ms = sorted(
                (r for r in sel if r["method"] == method and int(r["needed"]) > 0),
                key=lambda r: int(r[xkey]),
            )
            if not ms:
                continue
            xs = [float(r[xkey]) for r in ms]
            ys = [float(r["needed"]) for r in ms]
            label = method
            if len(xs) >= 2:
                if axis == "actions":
                    label += f" (a = {fit_exponent(xs, ys).exponent:.2f})"
                else:
                    t = [x * math.log(fixed) for x in xs]
                    label += f" (c = {fit_exponent(t, ys, log_x=False).exponent:.2f})"
            ax.plot(xs, ys, marker="o", label=label)
        xs = sorted({float(r[xkey]) for r in sel})
        d = [float(next(r["degrees_of_freedom"] for r in sel if float(r[xkey]) == x)) for x in xs]
        joint = [float(next(r["joint_actions"] for r in sel if float(r[xkey]) == x)) for x in xs]
        first = [r for r in sel if r["method"] == "als" and float(r[xkey]) == xs[0]]
        anchor = float(first[0]["needed"]) if first and int(first[0]["needed"]) > 0 else 1.0
        ax.plot(xs, [anchor * v / d[0] for v in d], "k:", label="D (scaled)")
        ax.plot(
            xs, [anchor * math.sqrt(v / joint[0]) for v in joint], "k--", label="|U|^(n/2) (scaled)"
        )
        ax.plot(xs, [anchor * v / joint[0] for v in joint], "k-.", label="|U|^n (scaled)")
        ax.set_yscale("log")
        if axis == "actions":
            ax.set_xscale("log")
            ax.set_xlabel(f"|U| (n = {fixed})")
        else:
            ax.set_xlabel(f"n (|U| = {fixed})")
        ax.set_ylabel("samples until the median error over instances is <= 0.1")
        finish_axes(ax)


SPEC = _Spec(_scaling_configs, scaling_run, _plot_scaling, seeds=5, quick_seeds=2)
