"""Greedy steps on a CP Q: the greedy joint action and the policies built from it.

`greedy_actions` (exact search or per-agent best responses with restarts) and
`improve_policy` (greedy, epsilon-greedy, softmax), re-exported by `tesseract_mb.planning`,
whose `policy_iteration` takes the greedy step here; Algorithm 1 uses both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import (
    MAX_EXHAUSTIVE,
    MAX_ITER,
    MAX_RESTARTS,
    SEED,
    Checked,
    Int,
    Options,
    Real,
    as_generator,
    shown,
    validate_params,
)
from .cp import CPTensor, as_cp, cp_shape, max_entry
from .exceptions import InvalidParameterError
from .policies import deterministic_policy, mix_policies, uniform_policy

__all__ = ["IMPROVEMENTS", "greedy_actions", "improve_policy"]

IMPROVEMENTS: tuple[str, ...] = ("greedy", "epsilon-greedy", "softmax")


def _q_states(q: Sequence[CPTensor], func: str) -> tuple[CPTensor, ...]:
    """Q as one CP tensor per state, checked (no model to compare the count with)."""
    if isinstance(q, (CPTensor, str, bytes)) or not isinstance(q, Sequence) or len(q) == 0:
        raise InvalidParameterError(
            f"The 'q' parameter of {func} must be a non-empty sequence of CP tensors (one per "
            f"state). Got {shown(q)} instead."
        )
    return tuple(as_cp(x, name=f"q[{s}]") for s, x in enumerate(q))


def _best_responses(
    cp: CPTensor, start: NDArray[np.intp], max_rounds: int
) -> tuple[NDArray[np.intp], float]:
    """Coordinate ascent over agents from ``start``: each agent takes its best action given
    the others, until no agent changes (a local maximum); O(n k |U|) per agent update."""
    u = start.copy()
    n = len(cp.factors)
    rows = np.array([cp.factors[i][u[i]] for i in range(n)])  # (n, k)
    for _ in range(max_rounds):
        changed = False
        for i in range(n):
            others = cp.weights * np.prod(np.delete(rows, i, axis=0), axis=0)
            scores = cp.factors[i] @ others
            a = int(np.argmax(scores))
            if scores[a] > scores[u[i]] + 1e-15 * max(abs(scores[a]), 1.0):
                u[i] = a
                rows[i] = cp.factors[i][a]
                changed = True
        if not changed:
            break
    value = float((cp.weights * np.prod(rows, axis=0)).sum())
    return u, value


@validate_params(
    q=Checked("a non-empty sequence of CP tensors, one per state"),
    exact_max_entries=Int(1, MAX_EXHAUSTIVE),
    n_restarts=Int(1, MAX_RESTARTS),
    max_rounds=Int(1, MAX_ITER),
    rng=SEED,
)
def greedy_actions(
    q: Sequence[CPTensor],
    *,
    exact_max_entries: int = 10**6,
    n_restarts: int = 16,
    max_rounds: int = 100,
    rng: int | np.random.Generator | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """argmax_u Q(s)(u) for every state: the joint actions (|S|, n) and their values (|S|,).

    Exact (an exhaustive search in chunks, `max_entry`) when the
    joint space has at most ``exact_max_entries`` entries; otherwise alternating per-agent
    best responses from the heaviest component's per-agent argmax and ``n_restarts - 1``
    random joint actions, the best local maximum kept (not guaranteed global).
    """
    f = "greedy_actions"
    q = _q_states(q, f)
    gen = as_generator(rng)
    acts, vals = [], []
    for cp in q:
        shape = cp_shape(cp)
        if math.prod(shape) <= exact_max_entries:
            value, index = max_entry(cp, max_entries=exact_max_entries)
            acts.append(np.array(index, dtype=np.intp))
            vals.append(value)
            continue
        # Start 0: per agent, the argmax of the heaviest component (exact for rank 1 with
        # nonnegative factors); the other starts are random joint actions.
        size = np.abs(cp.weights) * np.prod([np.abs(a).max(axis=0) for a in cp.factors], axis=0)
        heavy = int(np.argmax(size))
        sign = 1.0 if cp.weights[heavy] >= 0 else -1.0
        first = [
            int(np.argmax((sign if i == 0 else 1.0) * a[:, heavy]))
            for i, a in enumerate(cp.factors)
        ]
        starts = [np.array(first, dtype=np.intp)]
        starts += [gen.integers(0, np.array(shape)).astype(np.intp) for _ in range(n_restarts - 1)]
        best_u, best_v = None, -math.inf
        for st in starts:
            u, v = _best_responses(cp, st, max_rounds)
            if v > best_v:
                best_u, best_v = u, v
        assert best_u is not None
        acts.append(best_u)
        vals.append(best_v)
    return np.array(acts, dtype=np.intp), np.array(vals)


@validate_params(
    q=Checked("a non-empty sequence of CP tensors, one per state"),
    kind=Options(IMPROVEMENTS),
    epsilon=Real(0.0, 1.0),
    temperature=Real(0.0, low_open=True),
    exact_max_entries=Int(1, MAX_EXHAUSTIVE),
    n_restarts=Int(1, MAX_RESTARTS),
    actions=Checked("greedy joint actions, an int array (|S|, n), or None"),
    rng=SEED,
)
def improve_policy(
    q: Sequence[CPTensor],
    *,
    kind: str = "greedy",
    epsilon: float = 0.1,
    temperature: float = 1.0,
    exact_max_entries: int = 10**6,
    n_restarts: int = 16,
    actions: ArrayLike | None = None,
    rng: int | np.random.Generator | None = None,
) -> NDArray[np.float64]:
    """A factorised policy (|S|, n, |U|) from Q: greedy, epsilon-greedy or softmax.

    ``actions`` (|S|, n), if given, are the greedy joint actions to build on (e.g. from a
    `greedy_actions` call already made); otherwise they are searched for.

    - ``"greedy"``: every agent plays its part of the greedy joint action (deterministic).
    - ``"epsilon-greedy"``: each agent plays it with probability 1 - epsilon and a uniform
      action otherwise, so every action keeps probability at least epsilon / |U|.
    - ``"softmax"``: agent i plays a with probability proportional to
      exp(Q(s)(a, u*_{-i}) / temperature), the other agents at the greedy joint action u*
      (the factorised analogue of a Boltzmann policy).
    """
    f = "improve_policy"
    q = _q_states(q, f)
    shape = cp_shape(q[0])
    if actions is None:
        acts, _ = greedy_actions(
            q, exact_max_entries=exact_max_entries, n_restarts=n_restarts, rng=rng
        )
    else:
        acts = np.asarray(actions)
        if (
            acts.shape != (len(q), len(shape))
            or not np.issubdtype(acts.dtype, np.integer)
            or acts.min() < 0
            or np.any(acts >= np.array(shape))
        ):
            raise ValueError(
                f"The 'actions' parameter of {f} must be {len(q)} joint actions of shape "
                f"{shape} (int array ({len(q)}, {len(shape)}))."
            )
    greedy = deterministic_policy(acts, shape)
    if kind == "greedy":
        return greedy
    if kind == "epsilon-greedy":
        ns, n = acts.shape
        return mix_policies(greedy, uniform_policy(ns, n, shape), epsilon)
    out = np.zeros_like(greedy)
    for s, x in enumerate(q):
        cp = as_cp(x, name="q")
        rows = np.array([cp.factors[i][acts[s, i]] for i in range(len(shape))])
        for i in range(len(shape)):
            scores = cp.factors[i] @ (cp.weights * np.prod(np.delete(rows, i, axis=0), axis=0))
            z = (scores - scores.max()) / temperature
            e = np.exp(z)
            out[s, i, : e.shape[0]] = e / e.sum()
    return out
