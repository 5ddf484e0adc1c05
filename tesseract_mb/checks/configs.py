"""A grid check's configurations, checked against the limits before any instance is built.

`configurations` expands a `SizeGrid` (or the sizes and estimators a caller gives instead)
into the dicts the runners measure: every agents x actions x states x transition structure
(x estimator, for `ESTIMATOR_CHECKS`). Every size, the number of instances and every dense
reference is checked first, so an oversized request is refused before any work.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._validation import approx, check_choice, check_int
from ..estimators.registry import estimator_names
from ..mmdp import STRUCTURES
from ..theory import DEFAULT_MAX_THEORY_ENTRIES, MAX_UNFOLDING_ORDER
from .grids import (
    ESTIMATOR_CHECKS,
    ESTIMATORS,
    MAX_CHECK_INSTANCES,
    MAX_CHECK_SIZES,
    SizeGrid,
)

#: The keys of every grid check's configuration (and "estimator" for `ESTIMATOR_CHECKS`).
CONFIG_KEYS = ("agents", "actions", "states", "structure")


def _sizes_of(key: str, given: Any, default: tuple[int, ...], func: str) -> tuple[int, ...]:
    """One swept size (agents, actions or states): the given ints >= 1, or the grid's."""
    if given is None:
        return default
    allowed = "a non-empty sequence of ints >= 1, or None"
    if isinstance(given, str | bytes) or not isinstance(given, Sequence | np.ndarray):
        raise TypeError(
            f"The {key!r} parameter of {func} must be {allowed}. Got {given!r} instead."
        )
    if len(given) > MAX_CHECK_INSTANCES:  # before converting each of them
        raise ValueError(
            f"The {key!r} parameter of {func} must be {allowed}, at most "
            f"{MAX_CHECK_INSTANCES} of them. Got {len(given)} values instead."
        )
    if len(given) == 0:
        raise ValueError(f"The {key!r} parameter of {func} must be {allowed}. Got an empty one.")
    return tuple(check_int(v, key, low=1, high=MAX_CHECK_SIZES[key], func=func) for v in given)


def check_dense(n: int, u: int, ns: int, name: str, func: str) -> None:
    """Every grid check compares with dense references of |S| |U|^n |S| entries (refused above
    `DEFAULT_MAX_THEORY_ENTRIES`), and theorem1 with the 2^(n-1) - 1 unfoldings of each
    Q^pi(s): a configuration above either is refused before any work."""
    log10 = n * math.log10(u) + 2.0 * math.log10(ns)  # no big int for a huge n
    if log10 > 30 or ns * ns * u**n > DEFAULT_MAX_THEORY_ENTRIES:
        shown = approx(ns * ns * u**n) if log10 <= 30 else f"about 1e{math.floor(log10)}"
        raise ValueError(
            f"{func}: the {name} check at agents={n}, actions={u} and states={ns} compares "
            f"with a dense model of |S| |U|^n |S| = {shown} entries; at most "
            f"{DEFAULT_MAX_THEORY_ENTRIES:.0e} are built (fewer agents, actions or states)."
        )
    if name == "theorem1" and n > MAX_UNFOLDING_ORDER:
        raise ValueError(
            f"{func}: the theorem1 check at agents={n} measures the 2^{n - 1} - 1 unfoldings of "
            f"every order-{n} Q^pi(s); at most order {MAX_UNFOLDING_ORDER} (fewer agents)."
        )


def _estimators_of(estimators: Sequence[str] | None, func: str) -> tuple[str, ...]:
    """The registered estimators asked for (each once, in order), or `ESTIMATORS`."""
    if estimators is not None and (
        isinstance(estimators, str | bytes) or not isinstance(estimators, Sequence)
    ):
        raise TypeError(
            f"The 'estimators' parameter of {func} must be a sequence of registered "
            f"estimator names, or None. Got {estimators!r} instead."
        )
    if estimators is not None and len(estimators) == 0:
        raise ValueError(
            f"The 'estimators' parameter of {func} must name at least one estimator, or be "
            "None (all of them)."
        )
    names = estimator_names()
    return tuple(
        dict.fromkeys(
            check_choice(e, "estimators", names, func=func) for e in estimators or ESTIMATORS
        )
    )


def _check_total(
    name: str,
    sizes: dict[str, tuple[int, ...]],
    methods: tuple[str | None, ...],
    count: int,
    func: str,
) -> None:
    """At most `MAX_CHECK_INSTANCES` instances over the whole grid."""
    total = (
        len(sizes["agents"])
        * len(sizes["actions"])
        * len(sizes["states"])
        * len(STRUCTURES)
        * len(methods)
        * count
    )
    if total > MAX_CHECK_INSTANCES:
        raise ValueError(
            f"{func}: {len(sizes['agents'])} agents x {len(sizes['actions'])} actions x "
            f"{len(sizes['states'])} states sizes x {len(STRUCTURES)} structures"
            + (f" x {len(methods)} estimators" if name in ESTIMATOR_CHECKS else "")
            + f" x instances={count} make {total} instances; at most {MAX_CHECK_INSTANCES} are "
            "run (fewer sizes or instances)."
        )


def configurations(
    name: str,
    grid: SizeGrid,
    agents: Sequence[int] | None,
    actions: Sequence[int] | None,
    states: Sequence[int] | None,
    estimators: Sequence[str] | None,
    count: int,
    func: str,
) -> list[dict[str, Any]]:
    """The check's configurations on ``grid`` (or the sizes given); sizes, the dense
    references and the number of instances (``count`` per configuration) are checked
    before any configuration is built."""
    sizes = {
        key: _sizes_of(key, given, getattr(grid, key), func)
        for key, given in (("agents", agents), ("actions", actions), ("states", states))
    }
    chosen = _estimators_of(estimators, func)  # checked even where no estimator is swept
    methods: tuple[str | None, ...] = chosen if name in ESTIMATOR_CHECKS else (None,)
    _check_total(name, sizes, methods, count, func)
    triples = list(itertools.product(sizes["agents"], sizes["actions"], sizes["states"]))
    for n, u, ns in triples:
        check_dense(n, u, ns, name, func)
    out = []
    for (n, u, ns), st in itertools.product(triples, STRUCTURES):
        cfg = {"agents": n, "actions": u, "states": ns, "structure": st}
        if name in ESTIMATOR_CHECKS:
            out.extend({**cfg, "estimator": method} for method in methods)
        else:
            out.append(cfg)
    return out
