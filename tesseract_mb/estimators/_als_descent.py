"""CP-ALS at one ridge: the starts, the restarts and the extrapolated descent (`_fit`).

Builds the `CPFit` that `fit_cp_als` returns (`tesseract_mb.estimators.als` re-exports it);
the ridge path of `._als_path` calls `_fit` once per ridge, its losing fits stopped early
through `_Watch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from .._paged import Arena
from ..cp import CPTensor, as_cp, cp_shape
from ..exceptions import ConvergenceWarning
from ._als_problem import _Problem, _Work
from ._als_sweep import _objective, _rebalance, _State, _sweep

__all__ = ["WATCH_SWEEPS", "CPFit", "_Watch", "_fit"]


@dataclass(frozen=True)
class CPFit:
    """Result of `fit_cp_als`.

    Attributes
    ----------
    cp : CPTensor
        The fitted tensor (with ``simplex_rows``, component 0 is the intercept q_0).
    n_iter : int
        Sweeps run by the winning restart.
    losses : float array
        Objective after every sweep of the winning restart (non-increasing).
    converged : bool
    ridge : float
    restart : int
        Which restart won (lowest final objective).
    """

    cp: CPTensor
    n_iter: int
    losses: NDArray[np.float64]
    converged: bool
    ridge: float
    restart: int

    @property
    def loss(self) -> float:
        """Final objective."""
        return float(self.losses[-1])


def _init_state(init: Any, pb: _Problem, rank: int, rng: np.random.Generator) -> _State:
    shape, trailing = pb.shape, pb.trailing
    d = pb.y.shape[1]
    order = len(shape) + (1 if trailing else 0)
    q0, rms = pb.start
    q0 = q0.copy()
    scale = (rms / rank) ** (1.0 / order)
    if isinstance(init, str) and init == "random":
        a = [scale * rng.uniform(0.2, 1.0, size=(s, rank)) for s in shape]
        cm = scale * rng.standard_normal((d, rank)) if trailing else np.ones((1, rank))
    elif isinstance(init, str):  # "svd": leading eigenvectors of each unfolding's Gram matrix
        a = []
        for j, s in enumerate(shape):
            lead = pb.svd_directions(j)[:, :rank]
            if lead.shape[1] < rank:  # fewer actions than the rank: pad randomly
                lead = np.hstack([lead, rng.uniform(0.2, 1.0, (s, rank - lead.shape[1]))])
            lead = lead * np.where(lead.sum(axis=0) < 0, -1.0, 1.0)
            a.append(scale * np.sqrt(s) * (lead + 0.01 * rng.standard_normal(lead.shape)))
        cm = scale * rng.standard_normal((d, rank)) if trailing else np.ones((1, rank))
    else:
        cp = as_cp(init, name="init")
        want = (*shape, d) if trailing else shape
        if cp_shape(cp) != want:
            raise ValueError(f"The 'init' CP tensor has shape {cp_shape(cp)}; expected {want}.")
        w = cp.weights
        factors = [f.copy() for f in cp.factors]
        if pb.simplex_rows:  # component 0 is the intercept: keep its q_0, fit the rest
            q0 = w[0] * factors[-1][:, 0] * np.prod([f[0, 0] for f in factors[:-1]])
            q0 = q0 + (1.0 - q0.sum()) / d
            factors = [f[:, 1:] for f in factors]
            w = w[1:]
        if factors[0].shape[1] != rank:
            raise ValueError(
                f"The 'init' CP tensor has {factors[0].shape[1]} free components; expected {rank}."
            )
        factors[0] = factors[0] * w[None, :]
        a = factors[: len(shape)]
        cm = factors[-1] if trailing else np.ones((1, rank))
    if pb.simplex_rows:
        cm = cm - cm.mean(axis=0, keepdims=True)
    st = _State(a=[np.array(f, dtype=float) for f in a], c=np.array(cm, dtype=float), q0=q0)
    _rebalance(st, trailing)
    return st


def _copy_state(st: _State) -> _State:
    return _State(a=[f.copy() for f in st.a], c=st.c.copy(), q0=st.q0.copy())


def _extrapolate(st: _State, prev: _State, beta: float) -> _State:
    """st + beta (st - prev), factor by factor (keeps sum(q_0) = 1 and zero-sum columns)."""
    return _State(
        a=[f + beta * (f - g) for f, g in zip(st.a, prev.a, strict=True)],
        c=st.c + beta * (st.c - prev.c),
        q0=st.q0 + beta * (st.q0 - prev.q0),
    )


def _to_cp(st: _State, trailing: bool, simplex_rows: bool) -> CPTensor:
    mats = st.a + ([st.c] if trailing else [])
    norms = np.array([np.linalg.norm(f, axis=0) for f in mats])
    safe = np.where(norms > 0, norms, 1.0)
    weights = np.prod(norms, axis=0)
    factors = [f / s for f, s in zip(mats, safe, strict=True)]
    if simplex_rows:
        ones = [np.ones((f.shape[0], 1)) for f in st.a]
        factors = [np.hstack([o, f]) for o, f in zip(ones, factors[:-1], strict=True)] + [
            np.hstack([st.q0[:, None], factors[-1]])
        ]
        weights = np.concatenate([[1.0], weights])
    return CPTensor((weights, factors))


#: Path fits whose held-out error stays above the best candidate's this many sweeps in a
#: row are stopped (see `_Watch`).
WATCH_SWEEPS = 3


class _Run(NamedTuple):
    """A fit, the power sum_j c_j ||T(u_j, .)||^2 of its fitted values, its held-out error.

    The held-out error is NaN for a fit that was not watched.
    """

    fit: CPFit
    power: float
    held_out: float


@dataclass(frozen=True, eq=False)
class _Watch:
    """Held-out entries watched during a path fit, and the error that makes it a loser.

    A fit whose held-out error stays above ``above`` (the best candidate's so far) for
    ``sweeps`` sweeps in a row is stopped there: along the path such fits are the slow
    drifts into overfitting at ridges past the best, and their ranking is already plain.
    """

    val: _Problem
    above: float
    sweeps: int = WATCH_SWEEPS

    def held_out(self, st: _State) -> float:
        """sum_j c_j ||y_j - T(u_j, .)||^2 over the held-out entries."""
        return _objective(st, self.val, 0.0, self.val.work(st.c.shape[1]))[0]


def _fit(
    pb: _Problem,
    rank: int,
    ridge: float,
    init: Any,
    n_restarts: int,
    max_iter: int,
    tol: float,
    rng: np.random.Generator,
    *,
    warn: bool,
    accelerate: bool = True,
    watch: _Watch | None = None,
) -> _Run:
    ws = pb.work(rank)
    best: tuple[_State, list[float], bool, int, float] | None = None
    for r, stream in enumerate(rng.spawn(n_restarts)):
        st = _init_state(init if r == 0 else "random", pb, rank, stream)
        st, losses, converged, power = _descend(
            st, pb, ridge, ws, (max_iter, tol), accelerate, watch
        )
        if best is None or losses[-1] < best[1][-1]:
            best = (st, losses, converged, r, power)
    assert best is not None  # n_restarts >= 1
    st, losses, converged, r, power = best
    if not converged and warn:
        _parallel.warn(
            f"fit_cp_als stopped at max_iter={max_iter} before the fitted values changed by "
            f"less than tol={tol:g} (relative) in a sweep.",
            ConvergenceWarning,
        )
    fit = CPFit(
        cp=_to_cp(st, pb.trailing, pb.simplex_rows),
        n_iter=len(losses) - 1,
        losses=np.asarray(losses),
        converged=converged,
        ridge=ridge,
        restart=r,
    )
    return _Run(fit, power, math.nan if watch is None else watch.held_out(st))


def _descend(
    st: _State,
    pb: _Problem,
    ridge: float,
    ws: _Work,
    stop: tuple[int, float],
    accelerate: bool,
    watch: _Watch | None,
) -> tuple[_State, list[float], bool, float]:
    """One restart of `_fit`: sweeps to ``stop`` (max_iter, tol); state, losses, converged, power.

    The power is sum_j c_j ||T(u_j, .)||^2 of the final fitted values; a ``watch`` may end
    the sweeps early.
    """
    max_iter, tol = stop
    # A paged problem's fitted values go to three sets of arrays on its arena, reused: the
    # last sweep's (pred), this sweep's and its extrapolation's; in memory, fresh arrays.
    slots = pb.fit_slots(3)
    held = [0, 1, 2]  # slots[held[0]]: pred; [1]: the sweep's; [2]: the extrapolation's
    loss, pred, _ = _objective(st, pb, ridge, ws, None if slots is None else slots[held[0]])
    losses = [loss]
    converged = False
    beta, beta_max = 0.5, 1.0
    above = 0
    for _ in range(max_iter):
        prev = _copy_state(st) if accelerate else None
        loss, new, free = _sweep(st, pb, ridge, ws, None if slots is None else slots[held[1]])
        if prev is not None:
            # Extrapolation (Ang & Gillis' HER): try st + beta (st - prev); keep it only
            # if it lowers the objective, so the loss still never increases. It shortens
            # the swamps of ALS on nearly collinear factors.
            trial = _extrapolate(st, prev, beta)
            t_loss, t_pred, t_free = _objective(
                trial, pb, ridge, ws, None if slots is None else slots[held[2]]
            )
            if t_loss < loss:
                st, loss, new, free = trial, t_loss, t_pred, t_free
                held[1], held[2] = held[2], held[1]
                beta = min(beta_max, 1.05 * beta)
                beta_max = min(1.0, 1.01 * beta_max)
            else:
                beta_max = beta
                beta = beta / 1.5
        losses.append(loss)
        # Stop on the relative change of the fitted values: with noisy data the loss is
        # dominated by the noise and barely moves while the fit still does. (The fitted
        # values are weighted by sqrt(c): these are the count-weighted sums; one array
        # per piece of the problem.)
        change = 0.0
        for p, q in zip(pred, new, strict=True):
            p -= q
            change += float(np.vdot(p, p))
            Arena.release(p, q)  # of a paged problem (`paged_fits`); else nothing
        pred = new
        held[0], held[1] = held[1], held[0]
        # A fit whose free components died (their fitted power is at rounding level) sits
        # at a fixed point of ridge ALS: the next sweeps keep it there.
        if change <= tol * tol * _power(new) or free <= 1e-20 * pb.free_power:
            converged = True
            break
        if watch is not None:
            above = above + 1 if watch.held_out(st) > watch.above else 0
            if above >= watch.sweeps:
                break
    return st, losses, converged, _power(pred)


def _power(parts: list[NDArray[np.float64]]) -> float:
    """The squared norm of the pieces' arrays, summed."""
    total = 0.0
    for p in parts:
        total += float(np.vdot(p, p))
        Arena.release(p)
    return total
