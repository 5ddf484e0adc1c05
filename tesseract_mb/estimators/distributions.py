"""P-hat a distribution: certified lower bounds of CP tensors and the shrink toward q_0.

A fitted P-hat(s) = q_0 + D(u, s') (the ``simplex_rows`` form: intercept plus zero-sum part)
sums to one over s' for every joint action exactly, but its signed factors can make entries
negative. `shrink_to_distribution` makes it a certified distribution without |U|^n work:
for one agent j, P'(s) = q_0 + m(u_j) D with m(a) in [0, 1] (a mixture with the data-chosen
default q_0 whose weight depends on agent j's action), m set from a certified lower bound of
D over the joint actions with u_j = a (`fibre_lower_bounds`). It is an exact CP tensor with
the same components, its rows still sum to one, and actions whose slices are nonnegative are
untouched. `lift_to_distribution` is the fallback without a positive intercept. Used by
`estimate_model` (per-state ALS fits) and `fit_joint_model`; measured in the docstring of
`tesseract_mb.estimators.joint` and in ``benchmarks/bench_joint.py``.

Estimates whose rows do not sum to one (RTPM's slices, fitted one next state at a time) are
first put in that form by `complete_rows`: P + q (1 - sum_s' P), exactly a CP tensor with
the same components plus the intercept q (a data-chosen default distribution).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import check_int
from ..cp import CPTensor, as_cp

__all__ = [
    "BOUND_ENTRIES",
    "MARGIN",
    "FibreBounds",
    "Projection",
    "complete_rows",
    "fibre_lower_bounds",
    "lift_to_distribution",
    "shrink_to_distribution",
]

#: Head entries (enumerated joint actions of the first agents) times next states that
#: `fibre_lower_bounds` may evaluate per tensor: the bound is exact when every agent fits.
BOUND_ENTRIES = 2**18


@dataclass(frozen=True)
class FibreBounds:
    """Result of `fibre_lower_bounds`.

    Attributes
    ----------
    lower : float array (d,), or (|U_keep|, d) with ``keep``
        lower[j] <= min over all joint actions u of T(u, j) (with ``keep``: over those with
        u_keep = a, for every action a of that agent).
    exact : bool
        Whether every agent was enumerated (then the bounds are the minima themselves).
    head_agents : tuple of int
        The agents whose joint actions were enumerated.
    """

    lower: NDArray[np.float64]
    exact: bool
    head_agents: tuple[int, ...]


def _product_range(
    factors: Sequence[NDArray[np.float64]], k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact min and max over u of prod_i F_i[u_i, r] for every column r: two (k,) arrays.

    The agents' entries are chosen independently, and for a fixed entry x of the next agent
    the extremes of (partial product) * x are at the extremes of the partial product, so a
    running min / max is exact: O(n |U| k).
    """
    lo, hi = np.ones(k), np.ones(k)
    for f in factors:
        cand = np.concatenate([lo[None, :] * f, hi[None, :] * f])
        lo, hi = cand.min(axis=0), cand.max(axis=0)
    return lo, hi


def _lower_bounds(
    weights: NDArray[np.float64],
    acts: Sequence[NDArray[np.float64]],
    last: NDArray[np.float64],
    keep: int | None,
    max_entries: int,
) -> FibreBounds:
    """`fibre_lower_bounds` on validated factors; ``keep`` is enumerated and not minimised."""
    d, k = last.shape
    forced = [] if keep is None else [keep]
    size = 1 if keep is None else acts[keep].shape[0]
    head = list(forced)
    for i in sorted(range(len(acts)), key=lambda i: acts[i].shape[0]):
        if i == keep:
            continue
        if size * acts[i].shape[0] * d > max_entries:
            break
        head.append(i)
        size *= acts[i].shape[0]
    tail = [i for i in range(len(acts)) if i not in head]
    lo, hi = _product_range([acts[i] for i in tail], k)
    a = weights[None, :].copy()
    for i in head:  # the head's joint actions, one row each, ``keep`` slowest: (H, k)
        a = (a[:, None, :] * acts[i][None, :, :]).reshape(-1, k)
    ap, an = np.maximum(a, 0.0), np.minimum(a, 0.0)
    bp, bn = np.maximum(last, 0.0), np.minimum(last, 0.0)
    # min(c lo, c hi) with c = a b: the sign of c picks lo (c >= 0) or hi (c < 0).
    low = ap @ (bp * lo).T + an @ (bn * lo).T + ap @ (bn * hi).T + an @ (bp * hi).T
    groups = 1 if keep is None else acts[keep].shape[0]
    low = low.reshape(groups, -1, d).min(axis=1)
    return FibreBounds(low[0] if keep is None else low, not tail, tuple(sorted(head)))


def fibre_lower_bounds(
    p: CPTensor, *, keep: int | None = None, max_entries: int = BOUND_ENTRIES
) -> FibreBounds:
    """Certified lower bounds of min_u T(u, j) for every index j of the last mode.

    T is a CP tensor of order n + 1 (joint actions, then e.g. the next state). The joint
    actions of the head agents (smallest first, as many as keep (head size) x d within
    ``max_entries``) are enumerated; for each head action h and component r the coefficient
    c = w_r prod_{head} A_i[h_i, r] C[j, r] multiplies a tail product whose exact range
    [lo_r, hi_r] is known (`_product_range`), so sum_r min(c lo_r, c hi_r) bounds T(h, ., j)
    from below. Four (H, k) x (k, d) products give all of them: O(H k d + n |U| k), never
    prod_i |U_i| unless that fits in ``max_entries`` (then the bound is exact).

    Parameters
    ----------
    p : CPTensor
        Order n + 1 >= 2.
    keep : int in [0, n - 1], optional
        An agent whose action is not minimised over: the bounds are then per action of it
        (that agent is always enumerated).
    max_entries : int >= 1, default `BOUND_ENTRIES`

    Returns
    -------
    FibreBounds

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import random_cp, to_dense
    >>> t = random_cp((3, 4, 5), 2, rng=np.random.default_rng(0))
    >>> b = fibre_lower_bounds(t)
    >>> b.exact, bool(np.allclose(b.lower, to_dense(t).min(axis=(0, 1))))
    (True, True)
    >>> bool(np.all(fibre_lower_bounds(t, max_entries=5).lower <= to_dense(t).min(axis=(0, 1))))
    True
    >>> fibre_lower_bounds(t, keep=1).lower.shape  # one row per action of agent 1
    (4, 5)
    """
    f = "fibre_lower_bounds"
    p = as_cp(p, name="p")
    max_entries = check_int(max_entries, "max_entries", low=1, func=f)
    *acts, last = p.factors
    if not acts:
        raise ValueError(f"The 'p' parameter of {f} must have order >= 2.")
    if keep is not None:
        keep = check_int(keep, "keep", low=0, high=len(acts) - 1, func=f)
    return _lower_bounds(p.weights, acts, last, keep, max_entries)


#: Relative margin of `shrink_to_distribution`: entries end >= MARGIN * q_0(s'), not at
#: zero, so rounding in a later evaluation cannot make them negative.
MARGIN = 1e-6


@dataclass(frozen=True)
class Projection:
    """How `shrink_to_distribution` (or its fallback) made a P-hat(s) a distribution.

    Attributes
    ----------
    method : {"none", "shrink", "lift"}
        "none": certified nonnegative as fitted; "shrink": the action-dependent part was
        shrunk toward the intercept at some actions of one agent; "lift": the fallback
        `lift_to_distribution` (no positive intercept to shrink toward).
    agent : int
        The agent whose actions carry the shrink factors (-1 if none).
    factors : float array
        m(a) in [0, 1] for every action a of that agent (1: untouched); empty otherwise.
    raw_lower : float
        Certified lower bound of the entries before the projection.
    certified_min : float
        Certified lower bound of the entries after it (>= 0).
    exact : bool
        Whether the bounds were exact minima.
    """

    method: str
    agent: int
    factors: NDArray[np.float64]
    raw_lower: float
    certified_min: float
    exact: bool


def _intercept(p: CPTensor) -> int | None:
    """A component whose action factors are all constant (the intercept q_0), or None."""
    *acts, _ = p.factors
    for r in range(p.weights.shape[0]):
        if all(float(np.ptp(f[:, r])) == 0.0 for f in acts):
            return r
    return None


def shrink_to_distribution(
    p: CPTensor, *, max_entries: int = BOUND_ENTRIES
) -> tuple[CPTensor, Projection]:
    """Shrink P-hat toward its intercept where it is negative: a certified distribution.

    ``p`` is an order-(n+1) CP tensor whose fibres sum to one, with an intercept q_0 > 0 (a
    component constant in the actions, as every ``simplex_rows`` fit has):
    P = q_0 + D(u, s'). For one agent j, P' = q_0 + m(u_j) D(u, s') with m(a) in [0, 1]: a
    mixture of P with the default distribution q_0 of weight 1 - m(u_j), and exactly a CP
    tensor with the same components (agent j's factor rows of D scaled by m). With
    L_j(a, s') a certified lower bound of D over the joint actions with u_j = a
    (`fibre_lower_bounds` with ``keep=j``), m(a) = min(1, min over s' with
    L_j(a, s') < -q_0(s') of (1 - MARGIN) q_0(s') / -L_j(a, s')) is the largest factor that
    keeps every entry with u_j = a nonnegative; the agent j with the largest mean m is
    used. Rows still sum to one (D's do to zero). Without a positive intercept,
    `lift_to_distribution` is used instead.

    Returns
    -------
    (CPTensor, Projection)

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import CPTensor, to_dense
    >>> ones, sign = np.ones((2, 1)), np.array([[1.0], [-1.0]])
    >>> # q_0 + 0.3 a(u) c with a zero-sum c: entry (u=1, s'=0) is 0.2 - 0.3 < 0
    >>> p = CPTensor((np.array([1.0, 0.3]), [np.hstack([ones, sign]),
    ...                                       np.array([[0.2, 1.0], [0.8, -1.0]])]))
    >>> q, info = shrink_to_distribution(p)
    >>> info.method, info.factors.round(3).tolist()  # only action 1 is shrunk
    ('shrink', [1.0, 0.667])
    >>> bool(to_dense(q).min() >= 0), to_dense(q).sum(axis=1).round(12).tolist()
    (True, [1.0, 1.0])
    """
    f = "shrink_to_distribution"
    p = as_cp(p, name="p")
    max_entries = check_int(max_entries, "max_entries", low=1, func=f)
    *acts, last = p.factors
    if not acts:
        raise ValueError(f"The 'p' parameter of {f} must have order >= 2.")
    whole = _lower_bounds(p.weights, acts, last, None, max_entries)
    raw = float(whole.lower.min())
    if raw >= 0.0:
        return p, Projection("none", -1, np.zeros(0), raw, raw, whole.exact)
    r0 = _intercept(p)
    q0 = None if r0 is None else p.weights[r0] * np.prod([a[0, r0] for a in acts]) * last[:, r0]
    if q0 is None or float(q0.min()) <= 0.0:
        lifted, deficit, _ = lift_to_distribution(p, max_entries=max_entries)
        total = float(deficit.sum())
        cert = float(((whole.lower + deficit) / (1.0 + total)).min())
        return lifted, Projection("lift", -1, np.zeros(0), raw, cert, whole.exact)
    rest = [r for r in range(p.weights.shape[0]) if r != r0]
    w, facs, c = p.weights[rest], [a[:, rest] for a in acts], last[:, rest]
    best: tuple[float, int, NDArray[np.float64], NDArray[np.float64], bool] | None = None
    for j in range(len(acts)):
        b = _lower_bounds(w, facs, c, j, max_entries)  # bounds of D per action of agent j
        low = b.lower
        bad = low < -q0[None, :]
        ratio = np.where(bad, (1.0 - MARGIN) * q0[None, :] / np.where(bad, -low, 1.0), 1.0)
        m = np.minimum(ratio.min(axis=1), 1.0)
        if best is None or float(m.mean()) > best[0]:
            best = (float(m.mean()), j, m, low, b.exact)
    assert best is not None  # at least one agent
    _, j, m, low, exact = best
    factors = [a.copy() for a in p.factors]
    factors[j][:, rest] *= m[:, None]
    cert = float((q0[None, :] + m[:, None] * np.minimum(low, 0.0)).min())
    return CPTensor((p.weights.copy(), factors)), Projection("shrink", j, m, raw, cert, exact)


def lift_to_distribution(
    p: CPTensor, *, max_entries: int = BOUND_ENTRIES
) -> tuple[CPTensor, NDArray[np.float64], FibreBounds]:
    """P' = (P + d) / (1 + sum d), d = max(0, -L): every entry of P' certified nonnegative.

    ``p`` is an order-(n+1) CP tensor whose fibres over the last mode sum to one (a P-hat(s)),
    L its certified lower bounds (`fibre_lower_bounds`). P' is the mixture
    (1 - lambda) P + lambda d / sum d with lambda = sum d / (1 + sum d), the smallest weight
    of any mixture of P with a fixed distribution q that is nonnegative: such a mixture needs
    lambda q(s') >= (1 - lambda) d(s') at every s', and summing over s' gives
    lambda >= sum d / (1 + sum d). It is the fallback of `shrink_to_distribution` (no
    positive intercept), and far worse than it when a few joint actions are bad (the weight
    is the same for all of them). The deficit is folded into a component whose action
    factors are constant (the intercept of a ``simplex_rows`` fit), so the number of
    components is unchanged; without such a component one is appended.

    Returns
    -------
    (CPTensor, float array (d,), FibreBounds)
        The lifted tensor, the deficit d and the bounds of ``p``.

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import CPTensor, to_dense
    >>> w = np.array([1.0, 0.3])  # q_0 + 0.3 a(u) c with a zero-sum c: entries down to -0.1
    >>> a, c = np.array([[1.0, 1.0], [1.0, -1.0]]), np.array([[0.2, 1.0], [0.8, -1.0]])
    >>> p = CPTensor((w, [a, c]))
    >>> lifted, deficit, _ = lift_to_distribution(p)
    >>> deficit.round(3).tolist(), bool(to_dense(lifted).min() >= 0)
    ([0.1, 0.0], True)
    >>> to_dense(lifted).sum(axis=1).round(12).tolist()
    [1.0, 1.0]
    """
    p = as_cp(p, name="p")
    bounds = fibre_lower_bounds(p, max_entries=max_entries)
    deficit = np.maximum(-bounds.lower, 0.0)
    total = float(deficit.sum())
    if total == 0.0:
        return p, deficit, bounds
    *acts, last = p.factors
    r = _intercept(p)
    inv = 1.0 / (1.0 + total)
    if r is not None:
        level = p.weights[r] * float(np.prod([f[0, r] for f in acts]))
        weights = p.weights * inv
        weights[r] = inv
        new_acts = [f.copy() for f in acts]
        for f in new_acts:
            f[:, r] = 1.0
        new_last = last.copy()
        new_last[:, r] = level * last[:, r] + deficit
        return CPTensor((weights, [*new_acts, new_last])), deficit, bounds
    weights = np.concatenate([p.weights * inv, [inv]])
    factors = [np.hstack([f, np.ones((f.shape[0], 1))]) for f in acts]
    factors.append(np.hstack([last, deficit[:, None]]))
    return CPTensor((weights, factors)), deficit, bounds


def complete_rows(p: CPTensor, default: ArrayLike) -> CPTensor:
    """P + q (1 - sum_s' P): rows summing to one, in the intercept-plus-zero-sum form.

    ``p`` is an order-(n+1) CP tensor over (u_1, ..., u_n, s') whose fibres need not sum to
    one (RTPM fits every slice P(s, s') on its own); ``default`` is a distribution q over s'
    with q > 0. With P = sum_r w_r a_r(u) (x) c_r,
    P'(u, s') = q(s') + sum_r w_r a_r(u) (c_r(s') - q(s') sum_s' c_r(s')): the same
    components with zero-sum next-state factors, plus the intercept q. Every row of P' sums
    to one exactly, and wherever P's row sums to one already P' = P. Follow with
    `shrink_to_distribution` for nonnegative entries (it shrinks toward q where needed).

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import CPTensor, to_dense
    >>> p = CPTensor((np.ones(1), [np.array([[1.0], [0.5]]), np.array([[0.6], [0.6]])]))
    >>> q = complete_rows(p, [0.5, 0.5])  # rows of p sum to 1.2 and 0.6
    >>> to_dense(q).round(3).tolist()
    [[0.5, 0.5], [0.5, 0.5]]
    >>> q.weights.shape[0]  # one component plus the intercept
    2
    """
    f = "complete_rows"
    p = as_cp(p, name="p")
    *acts, last = p.factors
    if not acts:
        raise ValueError(f"The 'p' parameter of {f} must have order >= 2.")
    q = np.asarray(default, dtype=float)
    if q.shape != (last.shape[0],) or not np.all(np.isfinite(q)) or float(q.min()) <= 0.0:
        raise ValueError(
            f"The 'default' parameter of {f} must be {last.shape[0]} positive finite numbers "
            f"(a distribution over the last mode). Got shape {q.shape}."
        )
    q = q / q.sum()
    zero_sum = last - q[:, None] * last.sum(axis=0, keepdims=True)
    weights = np.concatenate([[1.0], p.weights])
    factors = [np.hstack([np.ones((a.shape[0], 1)), a]) for a in acts]
    factors.append(np.hstack([q[:, None], zero_sum]))
    return CPTensor((weights, factors))
