"""Dense models from other toolkits: R and P arrays in, exact per-state CP tensors out.

Two layouts are read:

- **tensor**: ``rewards[s, u_1, ..., u_n]`` and ``transitions[s, u_1, ..., u_n, s']``, the
  toolkit's own (`tesseract_mb.theory.dense_model` writes it);
- **mdptoolbox** (pymdptoolbox / mdptoolbox-hiive): ``transitions[a, s, s']`` (an array or a
  list of |A| matrices) and ``rewards[s, a]`` (or ``rewards[a, s, s']``, the expected reward
  being sum_{s'} P[a, s, s'] R[a, s, s'], or ``rewards[s]``), with a flat joint action
  ``a = ravel_multi_index((u_1, ..., u_n), action_counts)`` (C order: agent 0 varies
  slowest), so the agents' action counts must be given.

Every R(s) and P(s) is converted to CP form exactly (`tesseract_mb.cp.from_dense`: the
unfolding ranks bound the CP rank from below, simultaneous diagonalisation finds the
smallest rank it can verify, a Tucker expansion is the exact fallback), checked to 1e-12 of
the largest entry, and the ranks found are reported with their lower bounds. The input is
validated first (rows of P are distributions, rewards finite) with errors that name the
array and the entry; it is dense by nature, so it is refused above ``max_entries``
entries (`tesseract_mb.cp.DenseSizeError`).

The theory of the toolkit needs rewards in [0, 1]. Rewards outside it are refused unless
``rescale_rewards=True`` maps them affinely onto [0, 1] (r' = (r - low) / (high - low)),
which changes every value V into (V - low / (1 - gamma)) / (high - low) and so keeps every
policy's ranking and the optimal policy; the map is reported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import PROB_TOL, check_choice, check_int
from .cp import DEFAULT_MAX_DENSE, CPTensor, from_dense
from .exceptions import DenseSizeError

__all__ = ["LAYOUTS", "DenseConversion", "convert_dense"]

LAYOUTS: tuple[str, ...] = ("auto", "tensor", "mdptoolbox")


@dataclass(frozen=True, eq=False)
class DenseConversion:
    """Result of `convert_dense`: every R(s) and P(s) in CP form, and what was certified.

    `tesseract_mb.mmdp.MMDP.from_dense` and `tesseract_mb.mmdp.import_dense` build the
    MMDP from it (this module sits below the MMDP, which uses it).

    Attributes
    ----------
    rewards, transitions : tuple of CPTensor
        R(s) (order n) and P(s) (order n + 1, next state last), exact to 1e-12 of the
        largest entry.
    layout : str
        The layout read ("tensor" or "mdptoolbox").
    reward_ranks, transition_ranks : int arrays (|S|,)
        CP components of every R(s) and P(s).
    reward_lower_bounds, transition_lower_bounds : int arrays (|S|,)
        The largest numerical unfolding rank of each: the CP rank is at least this, so a
        rank equal to it is certified minimal.
    max_error : float
        Largest entry-wise difference between the CP model and the (rescaled) input.
    reward_scale : (float, float)
        (low, high) of the affine map r' = (r - low) / (high - low); (0, 1) if none.
    """

    rewards: tuple[CPTensor, ...]
    transitions: tuple[CPTensor, ...]
    layout: str
    reward_ranks: NDArray[np.int64]
    transition_ranks: NDArray[np.int64]
    reward_lower_bounds: NDArray[np.int64]
    transition_lower_bounds: NDArray[np.int64]
    max_error: float
    reward_scale: tuple[float, float]

    @property
    def certified_minimal(self) -> bool:
        """Whether every rank equals its lower bound."""
        return bool(
            np.all(self.reward_ranks == self.reward_lower_bounds)
            and np.all(self.transition_ranks == self.transition_lower_bounds)
        )

    def summary(self) -> dict[str, Any]:
        """JSON-ready dict of the ranks, bounds, error and reward map."""
        return {
            "layout": self.layout,
            "reward_ranks": self.reward_ranks.tolist(),
            "reward_lower_bounds": self.reward_lower_bounds.tolist(),
            "transition_ranks": self.transition_ranks.tolist(),
            "transition_lower_bounds": self.transition_lower_bounds.tolist(),
            "certified_minimal": self.certified_minimal,
            "max_error": self.max_error,
            "reward_scale": list(self.reward_scale),
        }


def _as_real(value: Any, name: str, func: str) -> NDArray[np.float64]:
    if isinstance(value, list | tuple) and value and all(np.ndim(v) == 2 for v in value):
        value = np.stack([np.asarray(v) for v in value])  # mdptoolbox's list of |A| matrices
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise TypeError(
            f"The {name!r} parameter of {func} must be a real array. Got a "
            f"{type(value).__name__} that is not one ({exc})."
        ) from None
    if arr.dtype.kind not in "biuf":
        raise TypeError(
            f"The {name!r} parameter of {func} must be a real array. Got dtype {arr.dtype}."
        )
    arr = arr.astype(float)
    if not np.all(np.isfinite(arr)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(
            f"The {name!r} parameter of {func} must be finite; entry {idx} is {arr[idx]}."
        )
    return arr


def _counts(action_counts: Sequence[int] | None, func: str) -> tuple[int, ...] | None:
    if action_counts is None:
        return None
    if isinstance(action_counts, str | bytes) or not isinstance(
        action_counts, Sequence | np.ndarray
    ):
        raise TypeError(
            f"The 'action_counts' parameter of {func} must be a sequence of ints. "
            f"Got {action_counts!r} instead."
        )
    counts = tuple(check_int(c, "action_counts", low=1, func=func) for c in action_counts)
    if not counts:
        raise ValueError(f"The 'action_counts' parameter of {func} needs at least one agent.")
    return counts


def _detect(
    r: NDArray[np.float64], p: NDArray[np.float64], counts: tuple[int, ...] | None, func: str
) -> str:
    """The layout of (r, p): "tensor" or "mdptoolbox" (an error if it is ambiguous)."""
    tensor = p.ndim >= 3 and r.shape == p.shape[:-1] and p.shape[0] == p.shape[-1]
    if counts is not None:
        tensor = tensor and tuple(r.shape[1:]) == counts
    toolbox = (
        counts is not None
        and p.ndim == 3
        and p.shape[1] == p.shape[2]
        and p.shape[0] == math.prod(counts)
    )
    if tensor and toolbox and r.ndim == 2 and r.shape[1] == p.shape[0]:
        raise ValueError(
            f"The arrays of {func} fit both layouts (one agent with as many actions as "
            "states): say layout='tensor' (R[s, u], P[s, u, s']) or layout='mdptoolbox' "
            "(R[s, a], P[a, s, s'])."
        )
    if tensor:
        return "tensor"
    if toolbox:
        return "mdptoolbox"
    given = "" if counts is None else f" with action_counts={counts}"
    raise ValueError(
        f"{func} could not read the layout of 'rewards' {r.shape} and 'transitions' "
        f"{p.shape}{given}: expected R[s, u_1..u_n] with P[s, u_1..u_n, s'] (tensor layout, "
        "the action counts, if given, those of u_1..u_n), or P[a, s, s'] with R[s, a] and "
        "the agents' action counts, whose product is the number of a (mdptoolbox layout)."
    )


def _from_mdptoolbox(
    r: NDArray[np.float64], p: NDArray[np.float64], counts: tuple[int, ...], func: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tensor-layout (R, P) from mdptoolbox's P[a, s, s'] and R[s, a] / R[a, s, s'] / R[s]."""
    if p.ndim != 3 or p.shape[1] != p.shape[2] or p.shape[0] != math.prod(counts):
        raise ValueError(
            f"The 'transitions' parameter of {func} (mdptoolbox layout) must have shape "
            f"(A, S, S) with A = prod(action_counts) = {math.prod(counts)}. Got {p.shape}."
        )
    n_joint, ns = p.shape[0], p.shape[1]
    if r.shape == (ns, n_joint):
        r_sa = r
    elif r.shape == (n_joint, ns, ns):
        r_sa = np.einsum("ast,ast->sa", p, r)
    elif r.shape == (ns,):
        r_sa = np.repeat(r[:, None], n_joint, axis=1)
    else:
        raise ValueError(
            f"The 'rewards' parameter of {func} (mdptoolbox layout) must have shape (S, A) = "
            f"{(ns, n_joint)}, (A, S, S) or (S,). Got {r.shape}."
        )
    rewards = r_sa.reshape((ns, *counts))
    transitions = np.transpose(p, (1, 0, 2)).reshape((ns, *counts, ns))
    return rewards, transitions


def _check_input_size(transitions: Any, max_entries: int | None, func: str) -> None:
    """Refuse a transition array above ``max_entries`` from its shape, before any copy."""
    if isinstance(transitions, list | tuple) and transitions:
        shape: tuple[int, ...] = (len(transitions), *np.shape(transitions[0]))
    else:
        shape = tuple(np.shape(transitions))
    limit = DEFAULT_MAX_DENSE if max_entries is None else max_entries
    if math.prod(shape) > limit:
        raise DenseSizeError(
            f"The 'transitions' parameter of {func} has shape {shape} "
            f"({math.prod(shape):.3g} entries), above max_entries={limit:.3g}: a dense import "
            "holds the whole model in memory; raise max_entries if this one fits."
        )


def _check_transitions(p: NDArray[np.float64], func: str) -> None:
    if p.size and p.min() < -PROB_TOL:
        idx = tuple(int(i) for i in np.unravel_index(np.argmin(p), p.shape))
        raise ValueError(
            f"The 'transitions' parameter of {func} must hold probabilities; P{list(idx)} = "
            f"{p[idx]:.6g} is negative."
        )
    dev = np.abs(p.sum(axis=-1) - 1.0)
    if dev.size and dev.max() > 1e-9:
        idx = tuple(int(i) for i in np.unravel_index(np.argmax(dev), dev.shape))
        raise ValueError(
            f"The 'transitions' parameter of {func} must have rows that sum to one over the "
            f"next state (its last axis); the row P{list(idx)} sums to {p[idx].sum():.15g}."
        )


def _to_tensor_layout(
    r: NDArray[np.float64],
    p: NDArray[np.float64],
    layout: str,
    counts: tuple[int, ...] | None,
    f: str,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """R[s, u_1..u_n] and P[s, u_1..u_n, s'] from the arrays in ``layout``, checked."""
    if layout == "mdptoolbox":
        if counts is None:
            raise ValueError(
                f"The mdptoolbox layout of {f} has a flat joint action: give the agents' "
                "'action_counts' (their product is the number of actions)."
            )
        return _from_mdptoolbox(r, p, counts, f)
    if p.ndim < 3 or r.shape != p.shape[:-1] or p.shape[0] != p.shape[-1]:
        raise ValueError(
            f"The tensor layout of {f} needs rewards R[s, u_1..u_n] and transitions "
            f"P[s, u_1..u_n, s'] with as many next states as states. Got {r.shape} and "
            f"{p.shape}."
        )
    if counts is not None and tuple(r.shape[1:]) != counts:
        raise ValueError(
            f"The 'action_counts' parameter of {f} is {counts} but the arrays have joint "
            f"actions of shape {tuple(r.shape[1:])}."
        )
    return r, p


def _unit_rewards(
    r: NDArray[np.float64], rescale: bool, f: str
) -> tuple[NDArray[np.float64], tuple[float, float]]:
    """Rewards in [0, 1] (the theory's bounded rewards), affinely rescaled if allowed; the
    (low, high) that mapped onto (0, 1)."""
    low, high = float(r.min()), float(r.max())
    if low >= 0.0 and high <= 1.0:
        return r, (0.0, 1.0)
    if not rescale:
        raise ValueError(
            f"The 'rewards' parameter of {f} must lie in [0, 1] (the theory's bounded "
            f"rewards); they range over [{low:.6g}, {high:.6g}]. Pass "
            "rescale_rewards=True (--rescale-rewards) to map them affinely onto [0, 1], "
            "which keeps the optimal policy (a discounted model that never ends: every "
            "step gets the same shift)."
        )
    scale = (low, high) if high > low else (low, low + 1.0)
    return (r - scale[0]) / (scale[1] - scale[0]), scale


def convert_dense(
    rewards: ArrayLike,
    transitions: ArrayLike,
    *,
    action_counts: Sequence[int] | None = None,
    layout: str = "auto",
    rescale_rewards: bool = False,
    max_entries: int | None = DEFAULT_MAX_DENSE,
    func: str = "convert_dense",
) -> DenseConversion:
    """Convert a dense model to exact per-state CP tensors (see the module docstring).

    Parameters
    ----------
    rewards, transitions : arrays
        Tensor layout R[s, u_1..u_n], P[s, u_1..u_n, s'], or mdptoolbox layout P[a, s, s']
        (array or list of matrices) with R[s, a], R[a, s, s'] or R[s].
    action_counts : sequence of int, optional
        (|U_1|, ..., |U_n|): needed for the mdptoolbox layout, checked for the tensor one.
    layout : {"auto", "tensor", "mdptoolbox"}, default "auto"
    rescale_rewards : bool, default False
        Map rewards outside [0, 1] affinely onto [0, 1] instead of refusing them.
    max_entries : int or None, default 10^7
        Size guard on the transition array.
    func : str
        The caller named in error messages.

    Returns
    -------
    DenseConversion

    Examples
    --------
    >>> import numpy as np
    >>> p = np.full((2, 3, 3, 2), 0.5)                      # |S| = 2, two agents, 3 actions
    >>> r = np.broadcast_to(np.linspace(0, 1, 3), (2, 3, 3))  # depends on agent 1 only
    >>> conv = convert_dense(r, p)
    >>> conv.reward_ranks.tolist(), conv.transition_ranks.tolist(), conv.certified_minimal
    ([1, 1], [1, 1], True)
    """
    f = func
    layout = check_choice(layout, "layout", LAYOUTS, func=f)
    counts = _counts(action_counts, f)
    if max_entries is not None:
        max_entries = check_int(max_entries, "max_entries", low=1, func=f)
    _check_input_size(transitions, max_entries, f)
    p = _as_real(transitions, "transitions", f)
    r = _as_real(rewards, "rewards", f)
    if p.ndim < 2:
        raise ValueError(
            f"The 'transitions' parameter of {f} must have the next state as its "
            f"last axis: P[s, u_1..u_n, s'] or P[a, s, s']. Got shape {p.shape}."
        )
    _check_transitions(p, f)  # in the layout given, so the indices are the user's
    if layout == "auto":
        layout = _detect(r, p, counts, f)
    r, p = _to_tensor_layout(r, p, layout, counts, f)
    r, scale = _unit_rewards(r, rescale_rewards, f)
    ns = r.shape[0]
    r_conv = [from_dense(r[s], max_entries=None, name=f"rewards[{s}]") for s in range(ns)]
    p_conv = [from_dense(p[s], max_entries=None, name=f"transitions[{s}]") for s in range(ns)]
    return DenseConversion(
        rewards=tuple(c.cp for c in r_conv),
        transitions=tuple(c.cp for c in p_conv),
        layout=layout,
        reward_ranks=np.array([c.rank for c in r_conv], dtype=np.int64),
        transition_ranks=np.array([c.rank for c in p_conv], dtype=np.int64),
        reward_lower_bounds=np.array([c.lower_bound for c in r_conv], dtype=np.int64),
        transition_lower_bounds=np.array([c.lower_bound for c in p_conv], dtype=np.int64),
        max_error=float(max(c.max_error for c in (*r_conv, *p_conv))),
        reward_scale=scale,
    )
