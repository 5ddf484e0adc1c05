"""Median-of-means boosting: pick one of M independent estimates, robustly, in CP form.

The proof of Theorem 2 boosts the confidence of an estimator that is eps/3-accurate with
probability above one half: fit M independent estimates (on disjoint folds of the samples)
and output one with the largest cluster of others within 2 eps / 3 (ALGORITHMS.md
section 4). Two selection rules:

- ``"cluster"`` (the paper's rule, needs eps): ``argmax_m #{m' : d(T_m, T_m') <= 2 eps / 3}``.
- ``"ball"`` (eps-free, Hsu-Sabato / Lugosi-Mendelson): ``r_m`` is the smallest radius whose
  ball around T_m holds more than M / 2 of the estimates; output ``argmin_m r_m``. If more
  than half of the estimates are within eps of the truth, the output is within 3 eps.

All M (M - 1) / 2 distances are Frobenius distances of CP tensors computed through Gram
matrices (O(n k^2 |U|) each), never densifying.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .._validation import check_choice, check_float
from ..cp import CPTensor, distance

__all__ = ["MOM_RULES", "MoMSelection", "pairwise_distances", "select_median_of_means"]

MOM_RULES: tuple[str, ...] = ("ball", "cluster")


@dataclass(frozen=True)
class MoMSelection:
    """Which estimate the rule picked, and why.

    Attributes
    ----------
    index : int
        Position of the selected estimate.
    distances : float array (M, M)
        Pairwise Frobenius distances.
    scores : float array (M,)
        ``"ball"``: each estimate's radius r_m (smaller is better); ``"cluster"``: its number
        of neighbours within 2 eps / 3, itself included (larger is better).
    rule : str
    eps : float or None
    """

    index: int
    distances: NDArray[np.float64]
    scores: NDArray[np.float64]
    rule: str
    eps: float | None


def pairwise_distances(estimates: Sequence[CPTensor]) -> NDArray[np.float64]:
    """Symmetric (M, M) matrix of Frobenius distances between CP tensors of one shape."""
    m = len(estimates)
    out = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1, m):
            out[i, j] = out[j, i] = distance(estimates[i], estimates[j])
    return out


def select_median_of_means(
    estimates: Sequence[CPTensor], *, rule: str = "ball", eps: float | None = None
) -> MoMSelection:
    """Select one estimate among M by the ``"ball"`` or the paper's ``"cluster"`` rule.

    Parameters
    ----------
    estimates : sequence of CPTensor, all of one shape
    rule : {"ball", "cluster"}, default "ball"
    eps : float > 0
        Target accuracy; required by ``"cluster"``, ignored by ``"ball"``.

    Returns
    -------
    MoMSelection

    Examples
    --------
    >>> import numpy as np
    >>> from tesseract_mb.cp import make_cp
    >>> good = [make_cp([1.0 + 0.01 * i], [np.ones((2, 1)), np.ones((3, 1))]) for i in range(3)]
    >>> bad = make_cp([9.0], [np.ones((2, 1)), np.ones((3, 1))])
    >>> select_median_of_means([bad, *good]).index in (1, 2, 3)
    True
    """
    check_choice(rule, "rule", MOM_RULES, func="select_median_of_means")
    if len(estimates) == 0:
        raise ValueError("select_median_of_means needs at least one estimate.")
    if rule == "cluster":
        if eps is None:
            raise ValueError("The 'cluster' rule needs 'eps', the target accuracy.")
        eps = check_float(eps, "eps", low=0.0, low_open=True, func="select_median_of_means")
    d = pairwise_distances(estimates)
    m = d.shape[0]
    if rule == "cluster":
        assert eps is not None
        scores = (d <= 2.0 * eps / 3.0).sum(axis=1).astype(float)
        index = int(np.argmax(scores))
    else:
        # r_m: the distance to the (floor(M/2) + 1)-th closest estimate, itself included,
        # so that the closed ball of radius r_m holds more than M / 2 of them.
        need = m // 2 + 1
        scores = np.sort(d, axis=1)[:, need - 1]
        index = int(np.argmin(scores))
    return MoMSelection(index=index, distances=d, scores=scores, rule=rule, eps=eps)
