"""TAC: factorised softmax actors with a low-rank CP critic (Tesseract's actor-critic, C.3).

Critic: Q(u) = sum_r w_r prod_i A_i[u_i, r], rank k (default 2). Each factor matrix A_i
(|U|, k) is produced by agent i's MLP (constant input 1 -> 64 ReLU -> |U| k), squashed by a
sigmoid (the paper's factor "initialisation and sigmoid squashing"; the factors of a tensor
game are non-negative), and the weights w (k,) are free parameters, initialised to
2^n / k so that the initial critic is about 1 everywhere. The critic is fitted by squared
loss to the observed rewards: L_critic = (1/B) sum_j (Q(u_j) - r_j)^2.

Actors: agent i's MLP (-> |U| logits) and softmax pi_i. The actor maximises the critic's
expected value under the factorised policy plus the entropy bonus beta sum_i H(pi_i)
(beta = 0.1, halved after every tenth of the steps), with the critic held fixed:

    J(pi) = E_{u ~ pi}[Q(u)] = sum_r w_r prod_i (pi_i . A_i[:, r]),

whose gradient w.r.t. every pi_i is exact and costs O(n |U| k) (`expected_critic`). This
is the expectation of the paper's sampled policy gradient E[Q(u) grad log pi(u)] (the two
are equal for a factorised policy), computed without sampling noise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import check_float, check_int
from ._common import (
    Arrays,
    SoftmaxActors,
    constant_input,
    entropy_and_grad,
    entropy_coefficient,
    leave_one_out_prod,
    mlp_backward,
    mlp_forward,
    mlp_init,
    scatter_columns,
    softmax,
    softmax_backward,
)

__all__ = ["TAC", "expected_critic"]


def expected_critic(
    weights: ArrayLike, factors: ArrayLike, policies: ArrayLike
) -> tuple[float, NDArray[np.float64]]:
    """E_{u ~ pi}[Q(u)] of a CP critic under a factorised policy, and its gradient.

    Parameters
    ----------
    weights : array (k,)
    factors : array (n, |U|, k)
        Q(u) = sum_r weights[r] prod_i factors[i, u_i, r].
    policies : array (n, |U|)
        pi_i (any vectors: the value is multilinear in them).

    Returns
    -------
    value : float
        sum_r w_r prod_i (pi_i . A_i[:, r]).
    grad : array (n, |U|)
        d value / d pi_i[u] = sum_r w_r A_i[u, r] prod_{l != i} (pi_l . A_l[:, r]).
    """
    w = np.asarray(weights, float)
    a = np.asarray(factors, float)
    pi = np.asarray(policies, float)
    c = np.einsum("iu,iur->ir", pi, a)  # (n, k)
    value = float(w @ np.prod(c, axis=0))
    loo = leave_one_out_prod(c, axis=0) * w[None, :]  # (n, k)
    return value, np.einsum("iur,ir->iu", a, loo)


def _sigmoid(z: NDArray[np.float64]) -> NDArray[np.float64]:
    return 0.5 * (1.0 + np.tanh(0.5 * z))


class TAC(SoftmaxActors):
    """Tesseract actor-critic on a stateless game (rank-k CP critic, exact actor gradient)."""

    name = "tac"
    DEFAULT_REPLAY = "recent"

    def __init__(
        self,
        n_agents: int,
        n_actions: int,
        steps: int,
        hidden: int = 64,
        entropy_start: float = 0.1,
        critic_rank: int = 2,
    ) -> None:
        super().__init__(n_agents, n_actions, steps, hidden)
        self.entropy_start = check_float(entropy_start, "entropy_start", low=0.0, func="TAC")
        self.critic_rank = check_int(critic_rank, "critic_rank", low=1, func="TAC")
        self._x = constant_input(n_agents)

    def init_params(self, rng: np.random.Generator) -> Arrays:
        n, u, k = self.n_agents, self.n_actions, self.critic_rank
        return {
            **mlp_init("actor", n, 1, self.hidden, u, rng),
            **mlp_init("critic", n, 1, self.hidden, u * k, rng),
            "critic.w": np.full(k, 2.0**n / k),
        }

    def policies(self, params: Arrays) -> NDArray[np.float64]:
        """The agents' policies, shape (n, |U|)."""
        logits, _ = mlp_forward(params, "actor", self._x)
        return softmax(logits[:, 0, :])

    def critic(self, params: Arrays) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(weights (k,), factors (n, |U|, k)) of the CP critic."""
        out, _ = mlp_forward(params, "critic", self._x)
        z = out[:, 0, :].reshape(self.n_agents, self.n_actions, self.critic_rank)
        return params["critic.w"].copy(), _sigmoid(z)

    def q_values(self, params: Arrays, actions: NDArray[np.intp]) -> NDArray[np.float64]:
        """The critic at a batch of joint actions (B, n): shape (B,)."""
        w, a = self.critic(params)
        rows = a[np.arange(self.n_agents)[None, :], actions]  # (B, n, k)
        return np.prod(rows, axis=1) @ w

    def loss_and_grads(
        self,
        params: Arrays,
        actions: NDArray[np.intp],
        rewards: NDArray[np.float64],
        t: int,
        frozen: Arrays | None = None,
    ) -> tuple[float, Arrays]:
        frozen = params if frozen is None else frozen
        n, u, k = self.n_agents, self.n_actions, self.critic_rank
        bsz = actions.shape[0]
        # critic: squared loss at the batch
        out_c, cache_c = mlp_forward(params, "critic", self._x)
        a = _sigmoid(out_c[:, 0, :].reshape(n, u, k))
        w = params["critic.w"]
        rows = a[np.arange(n)[None, :], actions]  # (B, n, k)
        prods = np.prod(rows, axis=1)  # (B, k)
        err = prods @ w - rewards
        d_q = 2.0 * err / bsz  # (B,)
        d_w = prods.T @ d_q
        d_rows = d_q[:, None, None] * w[None, None, :] * leave_one_out_prod(rows, axis=1)
        d_a = np.stack(
            [scatter_columns(d_rows[:, :, r], actions, u) for r in range(k)], axis=2
        )  # (n, |U|, k)
        d_z = d_a * a * (1.0 - a)
        grads, _ = mlp_backward(params, "critic", cache_c, d_z.reshape(n, 1, u * k))
        grads["critic.w"] = d_w
        # actor: -E_pi[Q] (frozen critic) - beta sum_i H(pi_i)
        beta = entropy_coefficient(t, self.steps, self.entropy_start)
        logits, cache_a = mlp_forward(params, "actor", self._x)
        pi = softmax(logits[:, 0, :])
        w_f, a_f = self.critic(frozen)
        value, d_pi = expected_critic(w_f, a_f, pi)
        h, dh = entropy_and_grad(pi)
        d_logits = softmax_backward(pi, -d_pi) - beta * dh
        g_a, _ = mlp_backward(params, "actor", cache_a, d_logits[:, None, :])
        grads.update(g_a)
        loss = float((err**2).mean()) - value - beta * float(h.sum())
        return loss, grads
