"""IAC: independent softmax actors trained by REINFORCE with a learnt baseline (C.3).

Each agent i has an MLP (constant input 1 -> 64 ReLU -> |U| logits) and a softmax policy
pi_i; a further MLP (-> 1) is a learnt scalar baseline b of the team reward. On a batch of
(u_j, r_j) the loss is

    L = -(1/B) sum_j (r_j - b) sum_i log pi_i(u_ji) - beta sum_i H(pi_i)
        + (1/B) sum_j (b - r_j)^2,

with the advantage r_j - b held fixed in the actor's term (semi-gradient) and beta the
entropy bonus (0.1, halved after every tenth of the steps).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .._validation import check_float
from ._common import (
    Arrays,
    SoftmaxActors,
    constant_input,
    entropy_and_grad,
    entropy_coefficient,
    mlp_backward,
    mlp_forward,
    mlp_init,
    scatter_columns,
    softmax,
)

__all__ = ["IAC"]


class IAC(SoftmaxActors):
    """Independent actor-critic (REINFORCE with a learnt baseline and an entropy bonus)."""

    name = "iac"
    DEFAULT_REPLAY = "recent"

    def __init__(
        self,
        n_agents: int,
        n_actions: int,
        steps: int,
        hidden: int = 64,
        entropy_start: float = 0.1,
    ) -> None:
        super().__init__(n_agents, n_actions, steps, hidden)
        self.entropy_start = check_float(entropy_start, "entropy_start", low=0.0, func="IAC")
        self._x_actor = constant_input(n_agents)
        self._x_base = constant_input(1)

    def init_params(self, rng: np.random.Generator) -> Arrays:
        return {
            **mlp_init("actor", self.n_agents, 1, self.hidden, self.n_actions, rng),
            **mlp_init("baseline", 1, 1, self.hidden, 1, rng),
        }

    def policies(self, params: Arrays) -> NDArray[np.float64]:
        """The agents' policies, shape (n, |U|)."""
        logits, _ = mlp_forward(params, "actor", self._x_actor)
        return softmax(logits[:, 0, :])

    def baseline(self, params: Arrays) -> float:
        out, _ = mlp_forward(params, "baseline", self._x_base)
        return float(out[0, 0, 0])

    def loss_and_grads(
        self,
        params: Arrays,
        actions: NDArray[np.intp],
        rewards: NDArray[np.float64],
        t: int,
        frozen: Arrays | None = None,
    ) -> tuple[float, Arrays]:
        frozen = params if frozen is None else frozen
        bsz = actions.shape[0]
        beta = entropy_coefficient(t, self.steps, self.entropy_start)
        logits, cache_a = mlp_forward(params, "actor", self._x_actor)
        pi = softmax(logits[:, 0, :])
        b_out, cache_b = mlp_forward(params, "baseline", self._x_base)
        b = b_out[0, 0, 0]
        adv = rewards - self.baseline(frozen)
        logp = np.log(np.maximum(pi, 1e-300))
        sel = logp[np.arange(self.n_agents)[None, :], actions]  # (B, n)
        h, dh = entropy_and_grad(pi)
        loss = (
            -float((adv * sel.sum(axis=1)).mean())
            - beta * float(h.sum())
            + float(((b - rewards) ** 2).mean())
        )
        counts = scatter_columns(
            np.repeat(adv[:, None], self.n_agents, axis=1), actions, self.n_actions
        )
        d_logits = -(counts - adv.sum() * pi) / bsz - beta * dh
        grads, _ = mlp_backward(params, "actor", cache_a, d_logits[:, None, :])
        d_b = np.full((1, 1, 1), 2.0 * float((b - rewards).mean()))
        g_b, _ = mlp_backward(params, "baseline", cache_b, d_b)
        grads.update(g_b)
        return loss, grads
