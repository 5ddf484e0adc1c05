"""The polish of `tesseract_mb._dense_cp`: ALS sweeps, then Levenberg-Marquardt steps.

Refines a candidate CP form close to the input until its max error is within tolerance;
used by the rank search (`_dense_cp_search._search`) on every algebraic candidate.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
import tensorly as tl

from ._dense_cp_linalg import Array, _khatri_rao, _lstsq, _unfold

#: ALS sweeps used to polish a Jennrich decomposition.
_POLISH_SWEEPS = 100
#: Levenberg-Marquardt steps after ALS, and the largest number of parameters it handles.
_LM_STEPS = 30
_LM_MAX_PARAMS = 1000
#: ... and the largest relative max error (after ALS) from which it starts.
_LM_START = 1e-6


# ------------------------------------------------------------------------- ALS polish
def _polish(
    t: Array, weights: Array, factors: list[Array], atol: float
) -> tuple[Array, list[Array]]:
    """ALS sweeps, then Levenberg-Marquardt steps if ALS crawls, until max error <= atol/2.

    ALS converges linearly, slowly when the factors are nearly collinear (the generators'
    nonnegative factors, or a rank above two mode sizes); from the close start that the
    algebraic step gives, Gauss-Newton converges quadratically. It forms the ``P x P``
    normal matrix (``P = k sum_i I_i`` parameters), so it runs only for ``P <= 1000``, and
    only from within ``1e-6`` (relative max error) of the input.
    """
    small = weights.shape[0] * sum(t.shape) <= _LM_MAX_PARAMS
    # A diverging step may overflow; such candidates fail the finite dense check instead.
    with np.errstate(over="ignore", invalid="ignore"):
        factors, err = _als(t, _balance(weights, factors), atol, _POLISH_SWEEPS, stop_early=small)
        if 0.5 * atol < err <= _LM_START * float(np.max(np.abs(t))) and small:
            factors = _levenberg_marquardt(t, _balance(*_normalise(factors)), atol, _LM_STEPS)
        return _normalise(factors)


def _balance(weights: Array, factors: list[Array]) -> list[Array]:
    """Unit-norm factors rescaled so every mode carries ``|w_r|^(1/d)`` (the sign in mode 0)."""
    root = np.abs(weights) ** (1.0 / len(factors))
    out = [f * root for f in factors]
    out[0] = out[0] * np.where(weights < 0, -1.0, 1.0)
    return out


def _als(
    t: Array, factors: list[Array], atol: float, n_iter: int, *, stop_early: bool
) -> tuple[list[Array], float]:
    """Alternating least squares until the max error is <= atol/2: ``(factors, max error)``.

    Written here rather than calling tensorly's ``parafac`` for two reasons: each mode is
    solved by ``lstsq`` on the Khatri-Rao matrix, not by the normal equations, whose squared
    condition number loses the last digits on the nearly parallel factors of the generators;
    and the stopping rule is the max-norm error this module must certify, checked for the
    price of one matrix product per sweep. With ``stop_early``, stops when ten sweeps fail to
    halve the error (a faster method takes over).
    """
    d = t.ndim
    factors = [f.copy() for f in factors]
    errors: list[float] = []
    for _ in range(n_iter):
        for i in range(d):
            kr = _khatri_rao([factors[j] for j in range(d) if j != i])
            unf = _unfold(t, [i])
            sol = _lstsq(kr, unf.T)  # (k, I_i)
            factors[i] = sol.T
            if i < d - 1:  # keep the scale in the factor about to be solved
                nrm = np.linalg.norm(factors[i], axis=0)
                nrm = np.where(nrm > 0, nrm, 1.0)
                factors[i] = factors[i] / nrm
                factors[i + 1] = factors[i + 1] * nrm
        errors.append(float(np.max(np.abs(kr @ sol - unf.T))))
        if not math.isfinite(errors[-1]) or errors[-1] <= 0.5 * atol:
            break
        if stop_early and len(errors) > 10 and errors[-1] > 0.5 * errors[-11]:
            break
    return factors, errors[-1] if errors else math.inf


def _levenberg_marquardt(t: Array, factors: list[Array], atol: float, n_iter: int) -> list[Array]:
    """Damped Gauss-Newton on ``0.5 ||dense(factors) - t||^2`` with the exact normal matrix.

    Stops at max error <= atol/2, after ``n_iter`` steps or after five rejected steps in a row.
    """
    f = [x.copy() for x in factors]
    res = _reconstruct(f) - t
    cost = float(np.sum(res**2))
    jtj, grad = _normal_equations(f, res)
    mu, rejected = 1e-8 * float(np.max(np.diag(jtj))), 0
    for _ in range(n_iter):
        if not float(np.max(np.abs(res))) > 0.5 * atol or rejected >= 5:
            break
        try:
            chol = scipy.linalg.cho_factor(jtj + mu * np.eye(jtj.shape[0]))
        except np.linalg.LinAlgError:
            mu, rejected = mu * 10.0, rejected + 1
            continue
        step = scipy.linalg.cho_solve(chol, -grad)
        trial, pos = [], 0
        for x in f:
            trial.append(x + step[pos : pos + x.size].reshape(x.shape))
            pos += x.size
        trial_res = _reconstruct(trial) - t
        trial_cost = float(np.sum(trial_res**2))
        if trial_cost < cost:
            f, res, cost, mu, rejected = trial, trial_res, trial_cost, mu / 10.0, 0
            jtj, grad = _normal_equations(f, res)
        else:
            mu, rejected = mu * 10.0, rejected + 1
    return f


def _normal_equations(f: list[Array], res: Array) -> tuple[Array, Array]:
    """``(J^T J, J^T r)`` of the CP map at unit-weight factors ``f``, residual ``res``.

    For ``vec(A_n)`` in row-major order ``J^T J`` has diagonal blocks ``I (x) G_n`` and
    off-diagonal blocks ``[(i, r), (j, s)] = A_n[i, s] A_m[j, r] G_nm[r, s]``, with ``G_n``,
    ``G_nm`` the Hadamard products of the Gram matrices ``A_l^T A_l`` over ``l != n`` and
    ``l != n, m`` (Tomasi and Bro 2006, Section 2.2); ``J^T r`` is the MTTKRP of the residual.
    """
    d, k = len(f), f[0].shape[1]
    sizes = [x.shape[0] * k for x in f]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    grams = np.stack([x.T @ x for x in f])
    jtj = np.empty((offsets[-1], offsets[-1]))
    grad = np.empty(offsets[-1])
    for n in range(d):
        sn = slice(offsets[n], offsets[n + 1])
        others = [m for m in range(d) if m != n]
        grad[sn] = (_unfold(res, [n]) @ _khatri_rao([f[m] for m in others])).ravel()
        jtj[sn, sn] = np.kron(np.eye(f[n].shape[0]), np.prod(grams[others], axis=0))
        for m in others[n:]:  # m > n
            g = np.prod(grams[[q for q in others if q != m]], axis=0)
            block = np.einsum("is,jr,rs->irjs", f[n], f[m], g).reshape(sizes[n], sizes[m])
            jtj[sn, offsets[m] : offsets[m + 1]] = block
            jtj[offsets[m] : offsets[m + 1], sn] = block.T
    return jtj, grad


def _reconstruct(factors: list[Array]) -> Array:
    """The dense tensor of unit-weight factors (tensorly's ``cp_to_tensor``)."""
    return np.asarray(tl.cp_to_tensor((np.ones(factors[0].shape[1]), factors)), dtype=float)


def _normalise(factors: list[Array]) -> tuple[Array, list[Array]]:
    weights = np.ones(factors[0].shape[1])
    out = []
    for f in factors:
        nrm = np.linalg.norm(f, axis=0)
        weights = weights * nrm
        out.append(f / np.where(nrm > 0, nrm, 1.0))
    return weights, out
