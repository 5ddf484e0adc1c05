"""The starts of `fit_cp_lm`: SVD, random or given factors (`_initial`), and for signed
values the sign-solving start (`_sign_start`).

The sign start fits magnitudes to |y| with LM (`._lm_core`), solves each component's signs
as parity equations over GF(2) (`_gf2_solve`, `_assign_signs`), then polishes. Used by the
restart search of `tesseract_mb.estimators.lm`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..cp import CPTensor, as_cp, cp_shape
from ._lm_core import _Layout, _lm, _Run
from .als import unfolding_gram

__all__ = [
    "DOMINANCE",
    "SIGN_EPS",
    "SIGN_POLISH_ITER",
    "SIGN_ROUNDS",
    "_gf2_solve",
    "_initial",
    "_sign_start",
]

#: init="signs": the weights 1 / (|y| + eps median|y|)^2 of the magnitude fits, cycled over
#: the restarts (None: unweighted). Heavy-tailed entries (products of n signed factors)
#: would otherwise leave the small entries, which pin down the signs, no weight.
SIGN_EPS: tuple[float | None, ...] = (1.0, None, 0.1)

#: init="signs": an entry's sign constrains component r's factor signs when r's predicted
#: magnitude exceeds this many times the others' together.
DOMINANCE = 2.0

#: init="signs": sign-assignment and polish rounds per restart, and LM iterations per polish.
SIGN_ROUNDS = 3

SIGN_POLISH_ITER = 100


def _initial(
    init: str | CPTensor,
    idx: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    rng: np.random.Generator,
) -> list[NDArray[np.float64]]:
    rms = float(np.sqrt(np.average(y * y, weights=c))) if c.sum() > 0 else 1.0
    scale = ((rms or 1.0) / math.sqrt(rank)) ** (1.0 / len(shape))
    nonneg = bool(np.all(y >= 0))
    if isinstance(init, str) and init == "random":
        # Nonnegative data: positive factors (ALS's start, the right orthant for them);
        # otherwise signed, Gaussian ones.
        if nonneg:
            return [scale * rng.uniform(0.2, 1.0, size=(s, rank)) for s in shape]
        return [scale * rng.standard_normal((s, rank)) for s in shape]
    if isinstance(init, str):  # "svd": leading eigenvectors of each zero-filled unfolding
        a = []
        for j, s in enumerate(shape):
            lead = np.linalg.eigh(unfolding_gram(idx, y, shape, j))[1][:, ::-1][:, :rank]
            if lead.shape[1] < rank:
                lead = np.hstack([lead, rng.standard_normal((s, rank - lead.shape[1])) / s])
            if nonneg:  # eigenvectors have no sign: point them into the positive orthant
                lead = lead * np.where(lead.sum(axis=0) < 0, -1.0, 1.0)
            a.append(scale * math.sqrt(s) * (lead + 0.01 * rng.standard_normal(lead.shape)))
        return a
    cp = as_cp(init, name="init")
    if cp_shape(cp) != shape:
        raise ValueError(f"The 'init' CP tensor has shape {cp_shape(cp)}; expected {shape}.")
    if cp.factors[0].shape[1] != rank:
        raise ValueError(
            f"The 'init' CP tensor has {cp.factors[0].shape[1]} components; expected {rank}."
        )
    factors = [np.array(f, dtype=float) for f in cp.factors]
    factors[0] = factors[0] * cp.weights[None, :]
    return factors


def _gf2_solve(rows: list[int], rhs: list[int]) -> int:
    """A solution of the parity equations popcount(rows[j] & x) = rhs[j] (mod 2), greedy.

    Equations are taken in order and each is kept only if it is consistent with those kept
    before it (incremental Gaussian elimination over GF(2), one Python int bitmask per
    equation, pivot on the highest set bit); free bits are 0. numpy and scipy have no GF(2)
    elimination, and the greedy rule (drop the contradicted, later = less trusted equations)
    is sequential by nature: this loop over equations is the gap it fills.
    """
    basis: dict[int, tuple[int, int]] = {}
    for v, b in zip(rows, rhs, strict=True):
        while v:
            p = v.bit_length() - 1
            if p not in basis:
                basis[p] = (v, b)
                break
            bv, bb = basis[p]
            v, b = v ^ bv, b ^ bb
    x = 0
    for p in sorted(basis):  # back-substitution: lower pivots are already set
        v, b = basis[p]
        if b ^ (bin(v & ~(1 << p) & x).count("1") & 1):
            x |= 1 << p
    return x


def _assign_signs(
    mags: list[NDArray[np.float64]], idx: NDArray[np.int64], y: NDArray[np.float64]
) -> list[NDArray[np.float64]]:
    """Signed factors with magnitudes ``mags``, signs solved from the entries' signs.

    Where component r dominates entry j (its magnitude prod_i M_i[u_ji, r] above
    `DOMINANCE` times the others' sum), sign(y_j) = prod_i sign(A_i[u_ji, r]): one parity
    equation in component r's sign bits (one per factor entry), the most dominated entries
    first (`_gf2_solve`).
    """
    n, k = len(mags), mags[0].shape[1]
    offsets = np.concatenate([[0], np.cumsum([f.shape[0] for f in mags])])
    bits = (idx + offsets[:-1][None, :]).astype(object)
    masks = (np.ones_like(bits) << bits).sum(axis=1)  # one bit per mode: the sum is the OR
    comp = _components(mags, idx)
    out = [np.array(f, dtype=float) for f in mags]
    for r in range(k):
        dominance = comp[:, r] / (comp.sum(axis=1) - comp[:, r] + 1e-300)
        sel = np.flatnonzero((dominance > DOMINANCE) & (y != 0))
        sel = sel[np.argsort(-dominance[sel], kind="stable")]
        x = _gf2_solve(masks[sel].tolist(), (y[sel] < 0).astype(int).tolist())
        flips = np.array([(x >> b) & 1 for b in range(int(offsets[-1]))], dtype=float)
        for i in range(n):
            out[i][:, r] *= 1.0 - 2.0 * flips[offsets[i] : offsets[i + 1]]
    return out


def _magnitudes(
    idx: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    rng: np.random.Generator,
    eps: float | None,
) -> list[NDArray[np.float64]]:
    """|A_i| of a nonnegative-start LM fit of |y| (weighted, see `SIGN_EPS`)."""
    ay = np.abs(y)
    w = c if eps is None else c / (ay + eps * float(np.median(ay)) + 1e-300) ** 2
    start = _initial("random", idx, ay, c, shape, rank, rng)  # positive: |y| >= 0
    run = _lm(start, _Layout(idx, shape, rank), ay, w, 0.0, SIGN_POLISH_ITER, 1e-10)
    return [np.abs(f) for f in run.a]


def _sign_start(
    idx: NDArray[np.int64],
    y: NDArray[np.float64],
    c: NDArray[np.float64],
    shape: tuple[int, ...],
    rank: int,
    lay: _Layout,
    ridge: float,
    rng: np.random.Generator,
    eps: float | None,
    tol: float,
) -> _Run:
    """One restart of init="signs": magnitudes, signs, polish; repeated, best run kept.

    Products of n signed factors behave like a parity puzzle for local methods: flipping a
    factor entry's sign passes it through zero, which empties its predictions, so LM from a
    random start stalls in wrong sign patterns (0 of 20 restarts at n = 5 even at rank one).
    Nonnegative fits have no such barrier. So: (1) fit |y| from a positive start, M_i =
    |A_i|; (2) solve every component's signs from the entries it dominates
    (`_assign_signs`); (3) polish with LM on y. If that does not interpolate, (4) replace
    one component's magnitudes by a rank-one fit of |y - the other components| (the |y| fit
    tends to miss one component) and redo 2-3, for each component; then start 2 again from
    the magnitudes of the polished fit (`SIGN_ROUNDS` rounds).
    """
    power = float(c @ (y * y)) or 1.0
    mags = _magnitudes(idx, y, c, shape, rank, rng, eps)
    best: _Run | None = None

    def polish(m: list[NDArray[np.float64]]) -> _Run:
        nonlocal best
        run = _lm(_assign_signs(m, idx, y), lay, y, c, ridge, SIGN_POLISH_ITER, tol)
        if best is None or run.losses[-1] < best.losses[-1]:
            best = run
        return run

    def done() -> bool:
        return best is not None and best.losses[-1] <= tol * tol * power

    for _ in range(SIGN_ROUNDS):
        run = polish(mags)
        if done():
            break
        for r in range(rank if rank > 1 else 0):
            others = _predict_without(run.a, idx, r)
            single = _magnitudes(idx, y - others, c, shape, 1, rng, eps)
            swapped = [np.abs(f).copy() for f in run.a]
            for i, f in enumerate(swapped):
                f[:, r] = single[i][:, 0]
            polish(swapped)
            if done():
                break
        if done():
            break
        mags = [np.abs(f) for f in run.a]
    assert best is not None
    return best


def _components(a: list[NDArray[np.float64]], idx: NDArray[np.int64]) -> NDArray[np.float64]:
    """Every component's value at every observed entry: (m, k), prod_i A_i[u_ji, r]."""
    comp = np.ones((idx.shape[0], a[0].shape[1]))
    for i, f in enumerate(a):
        comp *= f[idx[:, i]]
    return comp


def _predict_without(
    a: list[NDArray[np.float64]], idx: NDArray[np.int64], r: int
) -> NDArray[np.float64]:
    """The entries of every component but r at ``idx``."""
    comp = _components(a, idx)
    return comp.sum(axis=1) - comp[:, r]
