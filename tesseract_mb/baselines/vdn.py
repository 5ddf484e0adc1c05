"""VDN: Q_tot(u) = sum_i Q_i(u_i), fitted by squared loss to the observed rewards (C.3).

Each agent i has an MLP (constant input 1 -> 64 ReLU -> |U| utilities Q_i). The game is
one-step, so the regression target is the reward itself (no bootstrapping, no target
network): L = (1/B) sum_j (Q_tot(u_j) - r_j)^2. Agents act epsilon-greedily and
independently (each explores with probability epsilon, annealed linearly from 0.9 to 0.05
over the first half of the steps); the greedy joint action is the per-agent argmax.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .._validation import check_float
from ._common import (
    Arrays,
    Method,
    constant_input,
    epsilon,
    mlp_backward,
    mlp_forward,
    mlp_init,
    scatter_columns,
)

__all__ = ["VDN"]


class VDN(Method):
    """Value decomposition network with epsilon-greedy exploration."""

    name = "vdn"
    DEFAULT_REPLAY = "buffer"

    def __init__(
        self,
        n_agents: int,
        n_actions: int,
        steps: int,
        hidden: int = 64,
        epsilon_start: float = 0.9,
        epsilon_end: float = 0.05,
    ) -> None:
        super().__init__(n_agents, n_actions, steps, hidden)
        f = type(self).__name__
        self.epsilon_start = check_float(epsilon_start, "epsilon_start", low=0.0, high=1.0, func=f)
        self.epsilon_end = check_float(epsilon_end, "epsilon_end", low=0.0, high=1.0, func=f)
        self._x = constant_input(n_agents)

    def init_params(self, rng: np.random.Generator) -> Arrays:
        return mlp_init("q", self.n_agents, 1, self.hidden, self.n_actions, rng)

    def utilities(self, params: Arrays) -> NDArray[np.float64]:
        """The agents' utilities Q_i, shape (n, |U|)."""
        out, _ = mlp_forward(params, "q", self._x)
        return out[:, 0, :]

    def act(self, params: Arrays, t: int, rng: np.random.Generator) -> NDArray[np.intp]:
        eps = epsilon(t, self.steps, self.epsilon_start, self.epsilon_end)
        explore = rng.random(self.n_agents) < eps
        random = rng.integers(0, self.n_actions, size=self.n_agents)
        return np.where(explore, random, self.greedy(params)).astype(np.intp)

    def greedy(self, params: Arrays) -> NDArray[np.intp]:
        return np.argmax(self.utilities(params), axis=1).astype(np.intp)

    def chosen(self, q: NDArray[np.float64], actions: NDArray[np.intp]) -> NDArray[np.float64]:
        """Q_i(u_ji) for a batch: shape (B, n)."""
        return q[np.arange(self.n_agents)[None, :], actions]

    def q_total(self, params: Arrays, actions: NDArray[np.intp]) -> NDArray[np.float64]:
        """Q_tot of a batch of joint actions (B, n): shape (B,)."""
        return self.chosen(self.utilities(params), actions).sum(axis=1)

    def loss_and_grads(
        self,
        params: Arrays,
        actions: NDArray[np.intp],
        rewards: NDArray[np.float64],
        t: int,
        frozen: Arrays | None = None,
    ) -> tuple[float, Arrays]:
        out, cache = mlp_forward(params, "q", self._x)
        q = out[:, 0, :]
        err = self.chosen(q, actions).sum(axis=1) - rewards
        d_tot = 2.0 * err / actions.shape[0]
        d_q = scatter_columns(
            np.repeat(d_tot[:, None], self.n_agents, axis=1), actions, self.n_actions
        )
        grads, _ = mlp_backward(params, "q", cache, d_q[:, None, :])
        return float((err**2).mean()), grads
