"""The rank search of `tesseract_mb._dense_cp`: a verified rank-k CP form, or None.

Groups the modes into three super-modes and diagonalises simultaneously (Jennrich's pencil,
De Lathauwer's rank-1 detection), splits the super-mode columns back into their modes and
polishes (`_dense_cp_polish`); used by `_dense_cp._from_higher_order` for k = L, L + 1, ...
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np

from ._dense_cp_linalg import (
    _LOWER_BOUND_RTOL,
    Array,
    _balanced_split,
    _dense_error,
    _khatri_rao,
    _left_svd,
    _lstsq,
    _mode_product,
    _svd,
    _unfold,
)
from ._dense_cp_polish import _polish

#: Jennrich: eigenvalues whose imaginary part exceeds this fraction of their scale are complex.
_IMAG_RTOL = 1e-8
#: Random pencils tried per grouping and rank.
_PENCILS = 2
#: A rank-1 detection kernel must have singular values below this fraction of the largest.
_KERNEL_RTOL = 1e-4
#: Eigenvalues of a pencil closer than this fraction of their scale form one eigenspace.
_CLUSTER_RTOL = 1e-7
#: A decomposition farther than this from the input (relative max error) is not polished.
_POLISH_START = 1e-2
#: Largest ``rows x columns^2`` (flops) of the rank-1 detection kernel (De Lathauwer's method).
_SD_BUDGET = 2 * 10**8


# ------------------------------------------------------------------------- rank search
Groups = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]
_Algorithm = Callable[[Array, int, tuple[Array, Array], np.random.Generator], Iterator[list[Array]]]


def _groupings(shape: tuple[int, ...]) -> list[tuple[Groups, tuple[int, int, int]]]:
    """Groupings ``(A, B, C)`` of the modes into three super-modes, with their sizes.

    Exhaustive (A and B unordered) up to order 8; beyond, C is a single mode and A, B the
    most balanced split of the others.
    """
    d = len(shape)
    out: list[Groups] = []
    if d <= 8:
        for cmask in range(1, 2**d):
            c = tuple(i for i in range(d) if cmask >> i & 1)
            rest = [i for i in range(d) if not cmask >> i & 1]
            if len(rest) < 2:
                continue
            for mask in range(1, 2 ** (len(rest) - 1)):  # rest[-1] always in B: no repeats
                a = tuple(m for j, m in enumerate(rest) if mask >> j & 1)
                b = tuple(m for m in rest if m not in a)
                out.append((a, b, c))
    else:
        for pencil in range(d):
            left, right = _balanced_split([i for i in range(d) if i != pencil], shape)
            out.append((tuple(left), tuple(right), (pencil,)))
    sized = []
    for g in out:
        pa, pb, pc = (math.prod(shape[i] for i in m) for m in g)
        sized.append((g, (pa, pb, pc)))
    return sized


def _jennrich_candidates(
    groupings: list[tuple[Groups, tuple[int, int, int]]], k: int, limit: int
) -> list[Groups]:
    """Groupings where Jennrich applies (A, B of size >= k): smallest C first (the last mode
    on ties, so a trailing next-state mode is the pencil mode), then the most balanced A, B."""
    ok = [(g, p) for g, p in groupings if min(p[0], p[1]) >= k]
    ok.sort(key=lambda gp: (gp[1][2], -min(gp[1][:2]), -max(gp[1][:2]), [-i for i in gp[0][2]]))
    return [g for g, _ in ok[:limit]]


def _detection_rows(ia: int, ib: int, k: int) -> int:
    ia, ib = min(ia, k), min(ib, k)
    return (ia * (ia - 1) // 2) * (ib * (ib - 1) // 2)


def _sd_candidates(
    groupings: list[tuple[Groups, tuple[int, int, int]]], k: int, limit: int
) -> list[Groups]:
    """Groupings where De Lathauwer's rank-1 detection applies: C of size >= k and enough
    2 x 2 minors of the (A, B) slices, C(I_A, 2) C(I_B, 2) >= k (k - 1) / 2, within budget
    (about k <= 25)."""
    ok = []
    for g, p in groupings:
        rows = _detection_rows(p[0], p[1], k)
        cols = k * (k + 1) // 2
        cost = min(rows, 4 * cols) * cols**2
        if p[2] >= k and 2 * rows >= k * (k - 1) and cost <= _SD_BUDGET:
            ok.append((g, p, rows))
    ok.sort(key=lambda gpr: (gpr[1][2], -gpr[2], [-i for i in gpr[0][2]]))
    return [g for g, _, _ in ok[:limit]]


def _search(
    core: Array,
    k: int,
    atol: float,
    groupings: list[tuple[Groups, tuple[int, int, int]]],
    cache: dict[tuple[int, ...], Array],
) -> tuple[Array, list[Array], float] | None:
    """A verified rank-``k`` CP form by simultaneous diagonalisation and ALS polish, or None.

    Jennrich's pencil first (it needs two super-modes of size >= k); where no grouping
    allows it or it fails, De Lathauwer's generalisation (one super-mode of size >= k).
    """
    attempts: list[tuple[Groups, _Algorithm]] = [
        (g, _jennrich) for g in _jennrich_candidates(groupings, k, 4)
    ]
    attempts += [(g, _sd_cp) for g in _sd_candidates(groupings, k, 4)]
    scale = float(np.max(np.abs(core)))
    for groups, algo in attempts:
        perm = [i for g in groups for i in g]
        sizes = [math.prod(core.shape[i] for i in g) for g in groups]
        t3 = np.transpose(core, perm).reshape(sizes)
        bases = (_left_basis(core, groups[0], cache), _left_basis(core, groups[1], cache))
        rng = np.random.default_rng(0)
        for sup in algo(t3, k, bases, rng):
            shapes = [[core.shape[i] for i in g] for g in groups]
            weights, factors = _split_columns(sup, shapes)
            factors = [factors[j] for j in np.argsort(perm)]  # back to the original mode order
            if _dense_error(weights, factors, core) > _POLISH_START * scale:
                continue  # not in the basin of an exact decomposition: ALS would stagnate
            weights, factors = _polish(core, weights, factors, atol)
            err = _dense_error(weights, factors, core)
            if err <= atol:
                return weights, factors, err
    return None


def _left_basis(core: Array, modes: tuple[int, ...], cache: dict[tuple[int, ...], Array]) -> Array:
    """Left singular vectors of the unfolding with ``modes`` as rows, cached across ranks k."""
    if modes not in cache:
        cache[modes] = _left_svd(_unfold(core, list(modes)))[0]
    return cache[modes]


def _jennrich(
    t3: Array, k: int, bases: tuple[Array, Array], rng: np.random.Generator
) -> Iterator[list[Array]]:
    """Super-mode factors ``[A, B, C]`` by Jennrich's simultaneous diagonalisation.

    Projected onto the top-k left singular vectors of the A and B unfoldings, the slices
    ``M_x = T x_C x`` are ``A' diag(C^T x) B'^T`` with invertible k x k ``A'``, ``B'``; the
    eigenvectors of ``M_x M_y^+`` are the columns of ``A'``. Yields one candidate per random
    pencil that has real eigenvalues (two pencils at most).
    """
    ua, ub = bases[0][:, :k], bases[1][:, :k]
    if ua.shape[1] < k or ub.shape[1] < k:
        return
    proj = _mode_product(_mode_product(t3, ua.T, 0), ub.T, 1)  # (k, k, I_C)
    for _ in range(_PENCILS):
        x, y = rng.standard_normal((2, t3.shape[2]))
        vecs = _pencil_eigenvectors(proj @ x, proj @ y)
        if vecs is not None:
            yield _complete_from_a(t3, ua @ vecs)


def _sd_cp(
    t3: Array, k: int, bases: tuple[Array, Array], rng: np.random.Generator
) -> Iterator[list[Array]]:
    """Super-mode factors ``[A, B, C]`` by rank-1 detection and simultaneous diagonalisation.

    For ``C`` of full column rank, the top-k left singular vectors ``F`` of the ``(A B) x C``
    unfolding satisfy ``A (.) B = F W``; the bilinear map ``phi`` of 2 x 2 minors vanishes on
    rank-1 matrices, so the symmetric ``M`` with ``sum_rs M_rs phi(F_r, F_s) = 0`` form a
    k-dimensional space ``W D W^T`` whose pencil has the columns of ``W`` as eigenvectors
    (De Lathauwer 2006, Sections 2-4). ``A`` and ``B`` are first compressed to at most k rows,
    and at most ``4 k (k + 1) / 2`` minors (a random subset) are used.
    """
    ua, ub = bases[0][:, :k], bases[1][:, :k]
    small = _mode_product(_mode_product(t3, ua.T, 0), ub.T, 1)
    ia, ib = ua.shape[1], ub.shape[1]
    u, s, _ = _svd(small.reshape(ia * ib, -1))
    if s.size < k or not s[k - 1] > _LOWER_BOUND_RTOL * s[0]:
        return  # C has no k independent columns: this grouping cannot see rank k
    f = u[:, :k] * s[:k]
    kernel = _rank1_detection_kernel(f.T.reshape(k, ia, ib), rng)
    if kernel is None:
        return
    r, q = np.triu_indices(k)
    mats = np.zeros((k, k, k))
    mats[:, r, q] = kernel
    mats[:, q, r] = kernel
    for _ in range(_PENCILS):
        x, y = rng.standard_normal((2, k))
        w = _pencil_eigenvectors(np.tensordot(x, mats, 1), np.tensordot(y, mats, 1))
        if w is None:
            continue
        ab = f @ w
        a, b = np.empty((ia, k)), np.empty((ib, k))
        for col in range(k):
            a[:, col], b[:, col] = _leading_pair(ab[:, col].reshape(ia, ib))
        a, b = ua @ a, ub @ b
        kr = _khatri_rao([a, b])
        c = _lstsq(kr, t3.reshape(kr.shape[0], -1)).T
        yield [a, b, c]


def _rank1_detection_kernel(e: Array, rng: np.random.Generator) -> Array | None:
    """The k vectors ``theta`` (upper triangles of symmetric ``M``) with
    ``sum_rs M_rs phi(E_r, E_s) = 0`` for the k matrices ``e[r]``, or None unless the kernel
    is exactly k-dimensional (up to rounding)."""
    k, ia, ib = e.shape
    i1, i2 = np.triu_indices(ia, 1)
    j1, j2 = np.triu_indices(ib, 1)
    r, q = np.triu_indices(k)
    n_minors = i1.size * j1.size
    pick = np.arange(n_minors)
    if n_minors > 4 * r.size:  # many more minors than unknowns: a random subset
        pick = np.sort(rng.choice(n_minors, 4 * r.size, replace=False))
    ii, jj = np.divmod(pick, j1.size)
    a11, a22 = e[:, i1[ii], j1[jj]], e[:, i2[ii], j2[jj]]
    a12, a21 = e[:, i1[ii], j2[jj]], e[:, i2[ii], j1[jj]]
    phi = a11[r] * a22[q] + a11[q] * a22[r] - a12[r] * a21[q] - a12[q] * a21[r]
    phi[r != q] *= 2.0  # M_rs and M_sr share one unknown
    # The kernel from the small triangular factor: QR then SVD, never a basis of the minors.
    tri = np.linalg.qr(phi.T, mode="r") if phi.shape[1] > phi.shape[0] else phi.T
    try:
        _, sv, vt = np.linalg.svd(tri, full_matrices=True)
    except np.linalg.LinAlgError:
        return None
    sv = np.concatenate([sv, np.zeros(vt.shape[0] - sv.size)])
    if not (sv[-k - 1] > _LOWER_BOUND_RTOL * sv[0] and sv[-k] <= _KERNEL_RTOL * sv[0]):
        return None  # no k-dimensional kernel: not rank k, or not unique at rank k
    return vt[-k:]


def _pencil_eigenvectors(mx: Array, my: Array) -> Array | None:
    """Eigenvectors of ``mx pinv(my)``, or None if the eigenvalues are materially complex.

    A repeated eigenvalue (components whose pencil-mode columns are parallel, like the
    zero-sum next-state columns of a mixture with two next states) has a whole eigenspace,
    in which ``eig`` may return nearly dependent vectors; it is replaced by an orthonormal
    basis of the null space of ``M - lambda I``. Any basis of it gives a valid decomposition.
    """
    m = mx @ np.linalg.pinv(my)
    try:
        vals, vecs = np.linalg.eig(m)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(vecs))):
        return None
    scale = max(float(np.max(np.abs(vals))), np.finfo(float).tiny)
    # eig returns complex arrays whenever one eigenvalue is complex; a materially complex
    # pair means no real rank-k decomposition is seen from this pencil.
    if np.iscomplexobj(vals) and float(np.max(np.abs(vals.imag))) > _IMAG_RTOL * scale:
        return None
    vals, vecs = np.real(vals), np.real(vecs)
    order = np.argsort(vals)
    vals, vecs = vals[order], vecs[:, order]
    breaks = np.flatnonzero(np.diff(vals) > _CLUSTER_RTOL * scale) + 1
    for idx in np.split(np.arange(vals.size), breaks):
        if idx.size > 1:
            shifted = m - vals[idx].mean() * np.eye(m.shape[0])
            vecs[:, idx] = _svd(shifted)[2][-idx.size :].T
    return vecs


def _complete_from_a(t3: Array, a: Array) -> list[Array]:
    """``[A, B, C]`` from ``A``: each row of ``pinv(A) T_(A)`` is ``vec(b_r c_r^T)``."""
    k = a.shape[1]
    ia, ib, ic = t3.shape
    kr = _lstsq(a, t3.reshape(ia, -1))  # (k, I_B I_C)
    b, c = np.empty((ib, k)), np.empty((ic, k))
    for r in range(k):
        b[:, r], c[:, r] = _leading_pair(kr[r].reshape(ib, ic))
    return [a, b, c]


def _split_columns(sup: list[Array], mode_shapes: list[list[int]]) -> tuple[Array, list[Array]]:
    """Split every super-mode column into the outer product of its modes' unit columns.

    Exact when the tensor has rank k: a super-mode column is then the vectorised outer
    product of its modes' columns.
    """
    k = sup[0].shape[1]
    weights = np.ones(k)
    factors: list[Array] = []
    for mat, shapes in zip(sup, mode_shapes, strict=True):
        cols = [_rank1_split(mat[:, r], shapes) for r in range(k)]
        weights *= np.array([w for w, _ in cols])
        factors.extend(np.stack([vs[j] for _, vs in cols], axis=1) for j in range(len(shapes)))
    return weights, factors


def _rank1_split(v: Array, shapes: list[int]) -> tuple[float, list[Array]]:
    """``v ~ w vec(v_1 (x) ... (x) v_m)`` with unit ``v_j``, by successive leading pairs."""
    out: list[Array] = []
    rest = v
    for size in shapes[:-1]:
        left, rest = _leading_pair(rest.reshape(size, -1))
        nrm = float(np.linalg.norm(left))
        out.append(left / nrm if nrm > 0 else left)
        rest = rest * nrm
    nrm = float(np.linalg.norm(rest))
    out.append(rest / nrm if nrm > 0 else rest)
    return nrm, out


def _leading_pair(x: Array) -> tuple[Array, Array]:
    """``(s u, v)`` for the leading singular triple of a matrix that should be rank 1.

    Small matrices by SVD; larger ones by two power steps from the largest column, which is
    exact for a rank-1 matrix and accurate to ``(s_2 / s_1)^2`` otherwise, in ``O(size)``.
    """
    if x.size <= 4096:
        u, s, vt = _svd(x)
        return u[:, 0] * s[0], vt[0]
    u = x[:, int(np.argmax(np.einsum("ij,ij->j", x, x)))]
    for _ in range(2):
        nrm = float(np.linalg.norm(u))
        if nrm == 0.0:
            return np.zeros(x.shape[0]), np.zeros(x.shape[1])
        v = x.T @ (u / nrm)
        nv = float(np.linalg.norm(v))
        if nv == 0.0:
            return np.zeros(x.shape[0]), np.zeros(x.shape[1])
        v = v / nv
        u = x @ v
    return u, v
