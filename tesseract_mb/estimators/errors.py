"""Frobenius errors of an estimated model against the true MMDP, computed without densifying."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..mmdp import MMDP
from ..sparse import SparseTensor, Tensor, frobenius_distance, frobenius_norm, tensor_slice

__all__ = ["ModelErrors", "ModelEstimate", "model_errors"]


class ModelEstimate(Protocol):
    """Anything with per-state ``rewards`` (order n) and ``transitions`` (order n + 1)."""

    @property
    def rewards(self) -> Sequence[Tensor]: ...

    @property
    def transitions(self) -> Sequence[Tensor]: ...


@dataclass(frozen=True)
class ModelErrors:
    """||R-hat - R||_F and ||P-hat - P||_F, per state and over all states.

    Attributes
    ----------
    reward_error, reward_relative : float
        ``sqrt(sum_s ||R-hat(s) - R(s)||^2)`` and that divided by ``sqrt(sum_s ||R(s)||^2)``.
    transition_error, transition_relative : float
        The same for P(s) as order-(n+1) tensors.
    reward_errors, transition_errors, reward_norms, transition_norms : arrays (|S|,)
    slice_errors : array (|S|, |S|)
        ``||P-hat(s, s') - P(s, s')||_F``.
    epsilon : float
        The largest Frobenius error over every R-hat(s) and P-hat(s, s'): the eps of
        Lemma 1 and Theorem 3.
    """

    reward_error: float
    reward_relative: float
    transition_error: float
    transition_relative: float
    reward_errors: NDArray[np.float64]
    transition_errors: NDArray[np.float64]
    reward_norms: NDArray[np.float64]
    transition_norms: NDArray[np.float64]
    slice_errors: NDArray[np.float64]
    epsilon: float

    def summary(self) -> dict[str, Any]:
        """The scalar errors as a JSON-ready dict."""
        return {
            "reward_error": self.reward_error,
            "reward_relative": self.reward_relative,
            "transition_error": self.transition_error,
            "transition_relative": self.transition_relative,
            "epsilon": self.epsilon,
        }


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else (0.0 if a == 0 else math.inf)


def _slice_distances(estimate: Tensor, truth: Any) -> NDArray[np.float64]:
    if isinstance(estimate, SparseTensor):
        return estimate.slice_distances_cp(truth)
    d = truth.factors[-1].shape[0]
    return np.array(
        [frobenius_distance(tensor_slice(estimate, i), tensor_slice(truth, i)) for i in range(d)]
    )


def model_errors(mmdp: MMDP, estimate: ModelEstimate) -> ModelErrors:
    """Compare an estimate (CP or sparse tensors per state) with the true MMDP.

    Every distance is computed in CP / sparse form (O(m n k) or O(n k^2 |U|) per state).
    """
    if not isinstance(mmdp, MMDP):
        raise TypeError(f"The 'mmdp' parameter must be an MMDP. Got {type(mmdp).__name__}.")
    ns = mmdp.n_states
    if len(estimate.rewards) != ns or len(estimate.transitions) != ns:
        raise ValueError(
            f"The estimate must hold one reward and one transition tensor per state ({ns}). "
            f"Got {len(estimate.rewards)} and {len(estimate.transitions)}."
        )
    r_err = np.empty(ns)
    p_err = np.empty(ns)
    r_norm = np.empty(ns)
    p_norm = np.empty(ns)
    slices = np.empty((ns, ns))
    for s in range(ns):
        r_true, p_true = mmdp.reward(s), mmdp.transition(s)
        r_err[s] = frobenius_distance(estimate.rewards[s], r_true)
        p_err[s] = frobenius_distance(estimate.transitions[s], p_true)
        r_norm[s] = frobenius_norm(r_true)
        p_norm[s] = frobenius_norm(p_true)
        for sn in range(ns):
            slices[s, sn] = frobenius_distance(
                tensor_slice(estimate.transitions[s], sn), mmdp.transition_slice(s, sn)
            )
    r_tot = math.sqrt(float(r_err @ r_err))
    p_tot = math.sqrt(float(p_err @ p_err))
    return ModelErrors(
        reward_error=r_tot,
        reward_relative=_ratio(r_tot, math.sqrt(float(r_norm @ r_norm))),
        transition_error=p_tot,
        transition_relative=_ratio(p_tot, math.sqrt(float(p_norm @ p_norm))),
        reward_errors=r_err,
        transition_errors=p_err,
        reward_norms=r_norm,
        transition_norms=p_norm,
        slice_errors=slices,
        epsilon=float(max(r_err.max(), slices.max())),
    )
