"""Logged arrays checked and converted for `Dataset.from_arrays`, one column at a time.

Integer and float columns, |S| and every |U_i| given or inferred (an inferred size far above
the distinct labels seen is refused) and logged behaviour probabilities; also the largest
sizes a dataset may declare (`MAX_STATES`, `MAX_ACTIONS`). Used by `_dataset`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_array, check_int
from .policies import action_counts_of

#: Largest |S| and per-agent |U_i| a dataset may declare: models hold arrays of these sizes
#: (next-state factors are |S| long per component, factors |U_i| long), never their product.
MAX_STATES = 100_000
MAX_ACTIONS = 1_000_000
#: An inferred size (largest label + 1) above this many times the distinct labels seen, and
#: above `INFER_MIN`, is refused: a stray label would otherwise size every model array.
INFER_SLACK = 64
INFER_MIN = 1024


def _state_count(st: NDArray[np.int64], nx: NDArray[np.int64], n_states: int | None, f: str) -> int:
    """|S| of logged states and next states: given (every state below it), or inferred."""
    for name, arr in (("states", st), ("next_states", nx)):
        _check_non_negative(arr, name, f)
    if n_states is None:
        _check_inferred(np.concatenate([st, nx]), "'states' / 'next_states'", "n_states", f)
        return int(max(st.max(), nx.max())) + 1
    ns = check_int(n_states, "n_states", low=1, high=MAX_STATES, func=f)
    for name, arr in (("states", st), ("next_states", nx)):
        _check_below(arr, ns, name, f, what="n_states")
    return ns


def _action_counts(ac: NDArray[np.int64], n_actions: Any, f: str) -> tuple[int, ...]:
    """Every agent's |U_i| of logged joint actions: given (every action below it), or inferred."""
    n_agents = ac.shape[1]
    for i in range(n_agents):
        _check_non_negative(ac[:, i], "actions", f, agent=i)
    if n_actions is None:
        for i in range(n_agents):
            _check_inferred(ac[:, i], "'actions'", "n_actions", f, agent=i)
        return tuple(int(c) + 1 for c in ac.max(axis=0))
    counts = action_counts_of(n_agents, n_actions, f)
    for i in range(n_agents):
        _check_below(ac[:, i], counts[i], "actions", f, what="n_actions", agent=i)
    return counts


def _behaviour_column(behaviour_prob: Any, n_rows: int, f: str) -> NDArray[np.float64]:
    """Logged behaviour probabilities, checked to lie in (0, 1]; NaN where not logged."""
    if behaviour_prob is None:
        return np.full(n_rows, np.nan)
    prob = _float_column(behaviour_prob, "behaviour_prob", f, rows=n_rows)
    bad = np.flatnonzero((prob <= 0) | (prob > 1))
    if bad.size:
        raise ValueError(
            f"The 'behaviour_prob' parameter of {f} must hold probabilities in (0, 1]. "
            f"Got {prob[bad[0]]!r} at index {bad[0]}."
        )
    return prob


def _int_column(
    value: ArrayLike,
    name: str,
    func: str,
    *,
    ndim: int = 1,
    rows: int | None = None,
) -> NDArray[np.int64]:
    """An integer array of ``ndim`` dimensions (and ``rows`` rows); integral floats accepted.

    Ranges are checked by the caller (episode ids may be negative, states may not).
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"The {name!r} parameter of {func} must be an integer array.") from exc
    if arr.ndim != ndim or (rows is not None and arr.shape[0] != rows):
        want = f"({rows if rows is not None else 'N'},{' n' if ndim == 2 else ''})"
        raise ValueError(
            f"The {name!r} parameter of {func} must have shape {want}. Got {arr.shape} instead."
        )
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    if arr.dtype.kind == "b" or arr.dtype.kind not in "f":
        if arr.size == 0:
            return arr.astype(np.int64)
        raise TypeError(
            f"The {name!r} parameter of {func} must hold integers. Got dtype {arr.dtype}."
        )
    flat = arr.reshape(arr.shape[0], -1)
    bad = ~np.isfinite(flat) | (flat != np.round(flat))
    if bad.any():
        row, col = np.argwhere(bad)[0]
        where = f" (agent {col})" if ndim == 2 else ""
        raise ValueError(
            f"The {name!r} parameter of {func} must hold integers. Got {flat[row, col]!r} at "
            f"index {row}{where}."
        )
    return arr.astype(np.int64)


def _float_column(value: ArrayLike, name: str, func: str, *, rows: int) -> NDArray[np.float64]:
    arr = as_array(value, name, func)
    if arr.dtype.kind not in "iuf" or arr.ndim != 1 or arr.shape[0] != rows:
        raise TypeError(
            f"The {name!r} parameter of {func} must be a 1-d array of {rows} numbers. "
            f"Got a {arr.dtype} array of shape {arr.shape} instead."
        )
    out = arr.astype(float)
    bad = np.flatnonzero(~np.isfinite(out))
    if bad.size:
        raise ValueError(
            f"The {name!r} parameter of {func} must be finite. Got {out[bad[0]]!r} at index "
            f"{bad[0]}."
        )
    return out


def _check_inferred(
    values: NDArray[np.int64], name: str, size: str, func: str, *, agent: int | None = None
) -> None:
    """Refuse a size inferred from a stray label: far more than the distinct labels seen."""
    top = int(values.max()) + 1
    distinct = int(np.unique(values).size)
    if top > max(INFER_MIN, INFER_SLACK * distinct):
        who = f" of agent {agent}" if agent is not None else ""
        raise ValueError(
            f"The {name} data{who} of {func} hold {top - 1} but only {distinct} "
            f"distinct values: the inferred {size}={top} would size every model array. Number "
            f"them 0..k-1, or give {size} explicitly."
        )


def _check_non_negative(
    arr: NDArray[np.int64], name: str, func: str, *, agent: int | None = None
) -> None:
    bad = np.flatnonzero(arr < 0)
    if bad.size:
        who = f" (agent {agent})" if agent is not None else ""
        raise ValueError(
            f"The {name!r} parameter of {func} must hold non-negative integers. Got "
            f"{arr[bad[0]]} at index {bad[0]}{who}."
        )


def _check_below(
    arr: NDArray[np.int64],
    limit: int,
    name: str,
    func: str,
    *,
    what: str,
    agent: int | None = None,
) -> None:
    bad = np.flatnonzero(arr >= limit)
    if bad.size:
        who = f" of agent {agent}" if agent is not None else ""
        raise ValueError(
            f"The {name!r} parameter{who} of {func} must hold integers in [0, {limit - 1}] "
            f"({what}={limit}). Got {arr[bad[0]]} at index {bad[0]}."
        )
