"""QMIX: a monotonic mixing network over the agents' utilities (C.3).

The agents' utilities Q_i are VDN's (MLP: constant input 1 -> 64 ReLU -> |U|). The mixer is

    Q_tot(u) = w2 . elu(W1^T q(u) + b1) + b2,    q(u) = (Q_1(u_1), ..., Q_n(u_n)),

with W1 (n, E) and w2 (E,) non-negative. In QMIX W1, b1, w2, b2 are the outputs of
hypernetworks of the state (absolute values for the weights); a tensor game is stateless, so
the hypernetwork is one MLP (constant input 1 -> 64 ReLU -> n E + E + E + 1 outputs) and
W1 = |raw W1|, w2 = |raw w2|. The embedding dimension E defaults to 32 (pymarl's
``mixing_embed_dim``). Squared loss to the reward (one-step game: no bootstrapping);
epsilon-greedy exploration and per-agent argmax as VDN (monotonicity makes the per-agent
argmax the argmax of Q_tot).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .._validation import check_int
from ._common import (
    Arrays,
    constant_input,
    mlp_backward,
    mlp_forward,
    mlp_init,
    scatter_columns,
)
from .vdn import VDN

__all__ = ["QMIX"]


class QMIX(VDN):
    """QMIX with a state-free (constant-input) hypernetwork."""

    name = "qmix"

    def __init__(
        self,
        n_agents: int,
        n_actions: int,
        steps: int,
        hidden: int = 64,
        epsilon_start: float = 0.9,
        epsilon_end: float = 0.05,
        embed_dim: int = 32,
    ) -> None:
        super().__init__(n_agents, n_actions, steps, hidden, epsilon_start, epsilon_end)
        self.embed_dim = check_int(embed_dim, "embed_dim", low=1, func="QMIX")
        self._x_hyper = constant_input(1)

    def init_params(self, rng: np.random.Generator) -> Arrays:
        n, e = self.n_agents, self.embed_dim
        return {
            **super().init_params(rng),
            **mlp_init("hyper", 1, 1, self.hidden, n * e + 2 * e + 1, rng),
        }

    def _mixer(self, raw: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        n, e = self.n_agents, self.embed_dim
        w1_raw = raw[: n * e].reshape(n, e)
        b1 = raw[n * e : n * e + e]
        w2_raw = raw[n * e + e : n * e + 2 * e]
        b2 = raw[-1]
        return w1_raw, b1, w2_raw, b2

    def mixer(self, params: Arrays) -> tuple[NDArray[np.float64], ...]:
        """(W1 (n, E) >= 0, b1 (E,), w2 (E,) >= 0, b2 ()) of the mixing network."""
        out, _ = mlp_forward(params, "hyper", self._x_hyper)
        w1_raw, b1, w2_raw, b2 = self._mixer(out[0, 0])
        return np.abs(w1_raw), b1, np.abs(w2_raw), b2

    def q_total(self, params: Arrays, actions: NDArray[np.intp]) -> NDArray[np.float64]:
        w1, b1, w2, b2 = self.mixer(params)
        q = self.chosen(self.utilities(params), actions)
        pre = q @ w1 + b1
        return np.where(pre > 0, pre, np.expm1(np.minimum(pre, 0.0))) @ w2 + b2

    def loss_and_grads(
        self,
        params: Arrays,
        actions: NDArray[np.intp],
        rewards: NDArray[np.float64],
        t: int,
        frozen: Arrays | None = None,
    ) -> tuple[float, Arrays]:
        out_q, cache_q = mlp_forward(params, "q", self._x)
        q_all = out_q[:, 0, :]
        out_h, cache_h = mlp_forward(params, "hyper", self._x_hyper)
        w1_raw, b1, w2_raw, b2 = self._mixer(out_h[0, 0])
        w1, w2 = np.abs(w1_raw), np.abs(w2_raw)
        q = self.chosen(q_all, actions)  # (B, n)
        pre = q @ w1 + b1  # (B, E)
        neg = np.exp(np.minimum(pre, 0.0))
        hid = np.where(pre > 0, pre, neg - 1.0)
        err = hid @ w2 + b2 - rewards
        d_tot = 2.0 * err / actions.shape[0]  # (B,)
        d_w2 = hid.T @ d_tot
        d_b2 = d_tot.sum()
        d_pre = d_tot[:, None] * w2[None, :] * np.where(pre > 0, 1.0, neg)
        d_w1 = q.T @ d_pre
        d_b1 = d_pre.sum(axis=0)
        d_q = d_pre @ w1.T  # (B, n)
        d_raw = np.concatenate(
            [
                (d_w1 * np.sign(w1_raw)).ravel(),
                d_b1,
                d_w2 * np.sign(w2_raw),
                [d_b2],
            ]
        )
        grads, _ = mlp_backward(params, "hyper", cache_h, d_raw[None, None, :])
        g_q, _ = mlp_backward(
            params, "q", cache_q, scatter_columns(d_q, actions, self.n_actions)[:, None, :]
        )
        grads.update(g_q)
        return float((err**2).mean()), grads
