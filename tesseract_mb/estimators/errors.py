"""Frobenius errors of an estimated model against the true MMDP, computed without densifying."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._validation import Checked, Instance, has_member, validate_params
from ..cp import CPTensor, as_cp, cp_shape, evaluate, evaluate_fibers
from ..mmdp import MMDP
from ..protocols import Model
from ..sparse import SparseTensor, Tensor, frobenius_distance, frobenius_norm, tensor_slice

__all__ = ["ModelErrors", "ModelEstimate", "model_errors", "native_tensors"]

#: Kept as a name for what `model_errors` compares: any `Model`.
ModelEstimate = Model


@validate_params(model=Checked("a Model (per-state 'rewards' and 'transitions')"))
def native_tensors(model: Model) -> tuple[Sequence[Any], Sequence[Any]]:
    """A model's per-state tensors in their own exact form (sparse tables, dense fits) if it
    has one (``native_rewards`` / ``native_transitions``), else its CP tensors."""
    return _native(model)


def _native(model: Model) -> tuple[Sequence[Any], Sequence[Any]]:
    """`native_tensors` without the parameter declaration."""
    rewards = getattr(model, "native_rewards", None)
    transitions = getattr(model, "native_transitions", None)
    if rewards is None or transitions is None:
        return model.rewards, model.transitions
    return rewards, transitions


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


def _sparse_sq_distances(estimate: SparseTensor, truth: CPTensor) -> NDArray[np.float64]:
    """Squared distances ``||X(., s') - T(., s')||^2`` of every trailing slice (one if none).

    Split into the observed joint actions, summed entry by entry (exact, no cancellation),
    and the others, ``||fill - T||^2`` minus its observed part through Gram matrices. With
    every joint action observed the second part is exactly zero, so a perfect estimate gets
    error 0 rather than the ``sqrt(eps) ||T||`` of ``||X||^2 + ||T||^2 - 2 <X, T>``. One
    evaluation of T at the m observed joint actions serves every slice: O(m n k + n k^2 |U|).
    """
    cp = as_cp(truth)
    if cp_shape(cp) != estimate.full_shape:
        raise ValueError(
            f"The estimate has shape {estimate.full_shape} but the true tensor has shape "
            f"{cp_shape(cp)}."
        )
    if estimate.trailing:
        weights = cp.weights[None, :] * cp.factors[-1]  # slice s' has weights w * C[s', :]
        factors = cp.factors[:-1]
        at = evaluate_fibers(cp, estimate.coords, mode=-1) if estimate.nnz else None
    else:
        weights = cp.weights[None, :]
        factors = cp.factors
        at = evaluate(cp, estimate.coords)[:, None] if estimate.nnz else None
    fill = estimate.fill
    if at is None:
        observed = np.zeros_like(fill)
        fill_observed = np.zeros_like(fill)
    else:
        observed = np.sum((estimate.values - at) ** 2, axis=0)
        fill_observed = np.sum((fill[None, :] - at) ** 2, axis=0)
    total = math.prod(estimate.shape)
    if estimate.nnz == total:
        return observed
    gram = np.ones((weights.shape[1], weights.shape[1]))
    sums = np.ones(weights.shape[1])
    for f in factors:
        gram *= f.T @ f
        sums *= f.sum(axis=0)
    t_sq = np.einsum("dr,rq,dq->d", weights, gram, weights)
    t_sum = weights @ sums
    fill_sq = float(total) * fill**2 - 2.0 * fill * t_sum + t_sq  # ||fill - T(., s')||^2
    out: NDArray[np.float64] = observed + np.maximum(fill_sq - fill_observed, 0.0)
    return out


def _errors_one_state(
    r_hat: Tensor, p_hat: Tensor, r_true: CPTensor, p_true: CPTensor, ns: int
) -> tuple[float, float, NDArray[np.float64]]:
    """(||R-hat - R||, ||P-hat - P||, [||P-hat(s') - P(s')|| for s']) for one state."""
    if isinstance(r_hat, SparseTensor):
        r_err = math.sqrt(float(_sparse_sq_distances(r_hat, r_true)[0]))
    else:
        r_err = frobenius_distance(r_hat, r_true)
    if isinstance(p_hat, SparseTensor):
        if not p_hat.trailing:
            raise ValueError("A sparse transition estimate needs its next-state (trailing) mode.")
        sq = _sparse_sq_distances(p_hat, p_true)
        # ||P-hat - P||^2 is the sum of the squared slice distances, exactly.
        return r_err, math.sqrt(float(sq.sum())), np.sqrt(sq)
    p_err = frobenius_distance(p_hat, p_true)
    slices = np.array(
        [frobenius_distance(tensor_slice(p_hat, sn), tensor_slice(p_true, sn)) for sn in range(ns)]
    )
    return r_err, p_err, slices


@validate_params(
    mmdp=Instance(MMDP, "an MMDP"),
    estimate=Checked("a model with per-state 'rewards' and 'transitions' (any Model)"),
)
def model_errors(mmdp: MMDP, estimate: Model) -> ModelErrors:
    """Compare an estimate (any estimator's `Model`) with the true MMDP.

    Every distance is computed in CP / sparse form (O(m n k) or O(n k^2 |U|) per state), on
    the estimate's native tensors where it has them (`native_tensors`). For a sparse
    (tabular) estimate the m observed joint actions are compared entry by entry, so an
    estimate that is exact wherever it has data has error exactly 0 once every joint action
    is observed.
    """
    ns = mmdp.n_states
    if not (has_member(estimate, "rewards") and has_member(estimate, "transitions")):
        raise TypeError(
            "The 'estimate' parameter of model_errors must be a model with per-state "
            f"'rewards' and 'transitions' sequences (e.g. a TabularModel). "
            f"Got {type(estimate).__name__} instead."
        )
    rewards, transitions = _native(estimate)
    if len(rewards) != ns or len(transitions) != ns:
        raise ValueError(
            f"The estimate must hold one reward and one transition tensor per state ({ns}). "
            f"Got {len(rewards)} and {len(transitions)}."
        )
    r_err = np.empty(ns)
    p_err = np.empty(ns)
    r_norm = np.empty(ns)
    p_norm = np.empty(ns)
    slices = np.empty((ns, ns))
    for s in range(ns):
        r_true, p_true = mmdp.reward(s), mmdp.transition(s)
        r_err[s], p_err[s], slices[s] = _errors_one_state(
            rewards[s], transitions[s], r_true, p_true, ns
        )
        r_norm[s] = frobenius_norm(r_true)
        p_norm[s] = frobenius_norm(p_true)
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
