"""The shared trainer of the one-step baselines: MLPs, Adam with L2, schedules, the loop.

Every network of Appendix C.3.1 is a feed-forward MLP with one hidden layer of 64 ReLU
units. The per-agent networks of one component are stacked along a leading "group" axis
(one MLP per agent, evaluated together), so every array below has shape
``(G, ...)`` with ``G`` the number of networks in the group.

A tensor game is stateless, so every network's input is the constant 1 (``x`` has shape
``(G, 1, 1)``). An MLP on a constant input is equivalent to free output parameters (its
output layer's bias alone could represent any output), but the MLP is kept so that the
optimisation (Adam on the hidden and output layers, L2 on all of them) is the paper's.

Gradients are explicit (no autodiff); ``tests/test_baselines.py`` checks each one against
central finite differences.

Replay (C.3.1 says "training happens after each environment step", batch 32): every
environment step is stored; after it, one gradient step is taken on a batch of 32 of the
stored steps: ``"buffer"`` draws them uniformly (with replacement) from every step so far,
``"recent"`` takes the last 32 (fewer at the start). The value-based methods (VDN, QMIX)
default to ``"buffer"`` (a replay buffer, as in pymarl); the actor-critic methods (IAC, TAC)
to ``"recent"``, which keeps their policy-gradient / critic updates nearly on-policy.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._validation import as_generator, check_choice, check_float, check_int
from ..mmdp import MMDP

__all__ = [
    "REPLAYS",
    "Adam",
    "BaselineResult",
    "Method",
    "Params",
    "entropy_and_grad",
    "entropy_coefficient",
    "epsilon",
    "leave_one_out_prod",
    "mlp_backward",
    "mlp_forward",
    "mlp_init",
    "sample_categorical",
    "softmax",
    "softmax_backward",
    "train",
]

Arrays = dict[str, NDArray[np.float64]]

#: How the batch of each training step is drawn from the stored steps.
REPLAYS: tuple[str, ...] = ("buffer", "recent")
REWARD_NOISES: tuple[str, ...] = ("none", "bernoulli", "gaussian")


# ---------------------------------------------------------------------- MLP
def mlp_init(
    prefix: str, n_nets: int, n_in: int, n_hidden: int, n_out: int, rng: np.random.Generator
) -> Arrays:
    """Parameters of ``n_nets`` MLPs ``n_in -> n_hidden (ReLU) -> n_out``.

    Weights and biases are uniform in ``(-1/sqrt(fan_in), 1/sqrt(fan_in))`` (PyTorch's
    ``nn.Linear`` default). Keys: ``prefix + ".W1"`` (G, n_in, H), ``".b1"`` (G, H),
    ``".W2"`` (G, H, n_out), ``".b2"`` (G, n_out).
    """
    a1, a2 = 1.0 / np.sqrt(n_in), 1.0 / np.sqrt(n_hidden)
    return {
        f"{prefix}.W1": rng.uniform(-a1, a1, (n_nets, n_in, n_hidden)),
        f"{prefix}.b1": rng.uniform(-a1, a1, (n_nets, n_hidden)),
        f"{prefix}.W2": rng.uniform(-a2, a2, (n_nets, n_hidden, n_out)),
        f"{prefix}.b2": rng.uniform(-a2, a2, (n_nets, n_out)),
    }


def mlp_forward(
    params: Arrays, prefix: str, x: NDArray[np.float64]
) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...]]:
    """Outputs (G, B, n_out) of the stacked MLPs on inputs ``x`` (G, B, n_in), and a cache."""
    pre = x @ params[f"{prefix}.W1"] + params[f"{prefix}.b1"][:, None, :]
    h = np.maximum(pre, 0.0)
    out = h @ params[f"{prefix}.W2"] + params[f"{prefix}.b2"][:, None, :]
    return out, (x, pre, h)


def mlp_backward(
    params: Arrays,
    prefix: str,
    cache: tuple[NDArray[np.float64], ...],
    d_out: NDArray[np.float64],
) -> tuple[Arrays, NDArray[np.float64]]:
    """Gradients of the parameters given d loss / d outputs (G, B, n_out); and d loss / d x."""
    x, pre, h = cache
    w1, w2 = params[f"{prefix}.W1"], params[f"{prefix}.W2"]
    d_h = d_out @ np.swapaxes(w2, 1, 2)
    d_pre = d_h * (pre > 0.0)
    grads = {
        f"{prefix}.W1": np.swapaxes(x, 1, 2) @ d_pre,
        f"{prefix}.b1": d_pre.sum(axis=1),
        f"{prefix}.W2": np.swapaxes(h, 1, 2) @ d_out,
        f"{prefix}.b2": d_out.sum(axis=1),
    }
    return grads, d_pre @ np.swapaxes(w1, 1, 2)


def constant_input(n_nets: int) -> NDArray[np.float64]:
    """The input of a stateless game's networks: the constant 1, shape (G, 1, 1)."""
    return np.ones((n_nets, 1, 1))


# ---------------------------------------------------------------------- small maths
def softmax(logits: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise softmax of (..., |U|) logits."""
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def softmax_backward(pi: NDArray[np.float64], d_pi: NDArray[np.float64]) -> NDArray[np.float64]:
    """d loss / d logits from d loss / d pi, for ``pi = softmax(logits)`` (row-wise)."""
    return pi * (d_pi - (pi * d_pi).sum(axis=-1, keepdims=True))


def entropy_and_grad(
    pi: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Entropies H(pi_i) (rows) and their gradients w.r.t. the logits of ``pi = softmax``."""
    logp = np.log(np.maximum(pi, 1e-300))
    h = -(pi * logp).sum(axis=-1)
    return h, -pi * (logp + h[..., None])


def leave_one_out_prod(c: NDArray[np.float64], axis: int) -> NDArray[np.float64]:
    """Products over ``axis`` of all entries but one (no division): out[i] = prod_{l != i} c[l]."""
    c = np.moveaxis(c, axis, 0)
    ones = np.ones_like(c[:1])
    before = np.cumprod(np.concatenate([ones, c[:-1]]), axis=0)
    after = np.cumprod(np.concatenate([ones, c[:0:-1]]), axis=0)[::-1]
    return np.moveaxis(before * after, 0, axis)


def sample_categorical(pi: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.intp]:
    """One draw per row of (n, |U|) probabilities, one uniform of ``rng`` per row."""
    u = rng.random((pi.shape[0], 1))
    a = (np.cumsum(pi, axis=1) < u).sum(axis=1)
    return np.minimum(a, pi.shape[1] - 1).astype(np.intp)


# ---------------------------------------------------------------------- schedules
def epsilon(t: int, steps: int, start: float = 0.9, end: float = 0.05) -> float:
    """Epsilon at step t: linear from ``start`` to ``end`` over the first half, then ``end``."""
    half = max(steps / 2.0, 1.0)
    return float(start + (end - start) * min(t / half, 1.0))


def entropy_coefficient(t: int, steps: int, start: float = 0.1) -> float:
    """Entropy bonus at step t: ``start``, halved after every tenth of the steps."""
    tenth = max(steps / 10.0, 1.0)
    return float(start * 0.5 ** np.floor(t / tenth))


# ---------------------------------------------------------------------- parameters, Adam
class Params:
    """Named arrays held as views of one flat vector (so Adam is a few vector operations)."""

    def __init__(self, arrays: Arrays) -> None:
        self.keys = tuple(arrays)
        self.shapes = {k: arrays[k].shape for k in self.keys}
        self.flat = np.concatenate([np.asarray(arrays[k], float).ravel() for k in self.keys])
        self.views: Arrays = {}
        pos = 0
        for k in self.keys:
            size = int(np.prod(self.shapes[k]))
            self.views[k] = self.flat[pos : pos + size].reshape(self.shapes[k])
            pos += size

    def flatten(self, grads: Arrays) -> NDArray[np.float64]:
        """A gradient dict in the flat layout (missing keys are zero)."""
        return np.concatenate(
            [
                np.asarray(grads[k]).ravel() if k in grads else np.zeros(self.views[k].size)
                for k in self.keys
            ]
        )

    def copy_arrays(self) -> Arrays:
        """A deep copy of the arrays (for frozen / target values)."""
        return {k: v.copy() for k, v in self.views.items()}


class Adam:
    """Adam (Kingma & Ba) with L2 regularisation added to the gradient (PyTorch's weight_decay)."""

    def __init__(
        self,
        size: int,
        lr: float = 0.01,
        weight_decay: float = 0.001,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.lr, self.weight_decay, self.betas, self.eps = lr, weight_decay, betas, eps
        self.m = np.zeros(size)
        self.v = np.zeros(size)
        self.t = 0

    def step(self, flat: NDArray[np.float64], grad: NDArray[np.float64]) -> None:
        """Update ``flat`` in place."""
        b1, b2 = self.betas
        self.t += 1
        g = grad + self.weight_decay * flat if self.weight_decay else grad
        self.m *= b1
        self.m += (1.0 - b1) * g
        self.v *= b2
        self.v += (1.0 - b2) * g * g
        m_hat = self.m / (1.0 - b1**self.t)
        v_hat = self.v / (1.0 - b2**self.t)
        flat -= self.lr * m_hat / (np.sqrt(v_hat) + self.eps)


# ---------------------------------------------------------------------- methods
class Method:
    """One baseline: its parameters, how it acts, its loss gradients and its greedy action.

    Subclasses set ``name``, take their own options as keyword arguments of ``__init__``
    after the common ones (`options` reads them and their defaults from there), and implement
    `init_params`, `act`, `loss_and_grads` and `greedy`. ``loss_and_grads(params, actions,
    rewards, t, frozen)`` returns the loss and its gradient w.r.t. ``params``, where the
    quantities a semi-gradient holds fixed (IAC's baseline in the advantage, TAC's critic in
    the actor's objective) are read from ``frozen`` (``params`` itself when None).
    """

    name: str = ""
    DEFAULT_REPLAY: str = "buffer"

    @classmethod
    def options(cls) -> dict[str, Any]:
        """The method's own options and their defaults: the parameters its ``__init__``
        adds to `Method`'s (one source of truth for the trainer, the CLI and the docs)."""
        common = set(inspect.signature(Method.__init__).parameters)
        return {
            name: p.default
            for name, p in inspect.signature(cls.__init__).parameters.items()
            if name not in common
        }

    def __init__(self, n_agents: int, n_actions: int, steps: int, hidden: int = 64) -> None:
        self.n_agents, self.n_actions, self.steps, self.hidden = (
            n_agents,
            n_actions,
            steps,
            hidden,
        )

    def init_params(self, rng: np.random.Generator) -> Arrays:
        raise NotImplementedError

    def act(self, params: Arrays, t: int, rng: np.random.Generator) -> NDArray[np.intp]:
        raise NotImplementedError

    def loss_and_grads(
        self,
        params: Arrays,
        actions: NDArray[np.intp],
        rewards: NDArray[np.float64],
        t: int,
        frozen: Arrays | None = None,
    ) -> tuple[float, Arrays]:
        raise NotImplementedError

    def greedy(self, params: Arrays) -> NDArray[np.intp]:
        raise NotImplementedError


class SoftmaxActors(Method):
    """A method whose agents play factorised softmax policies (``policies(params)``: (n, |U|)):
    it acts by sampling them and its greedy joint action is each agent's most probable one."""

    def policies(self, params: Arrays) -> NDArray[np.float64]:
        raise NotImplementedError

    def act(self, params: Arrays, t: int, rng: np.random.Generator) -> NDArray[np.intp]:
        return sample_categorical(self.policies(params), rng)

    def greedy(self, params: Arrays) -> NDArray[np.intp]:
        return np.argmax(self.policies(params), axis=1).astype(np.intp)


def scatter_columns(
    values: NDArray[np.float64], actions: NDArray[np.intp], n_actions: int
) -> NDArray[np.float64]:
    """``out[i, k] = sum_j values[j, i] * (actions[j, i] == k)``: shape (n, |U|), O(B n)."""
    n = actions.shape[1]
    flat = (np.arange(n)[None, :] * n_actions + actions).ravel()
    out = np.bincount(flat, weights=values.ravel(), minlength=n * n_actions)
    return out.reshape(n, n_actions).astype(np.float64)


# ---------------------------------------------------------------------- results, loop
@dataclass(frozen=True, eq=False)
class BaselineResult:
    """Result of `tesseract_mb.baselines.run_baseline`.

    Attributes
    ----------
    name : str
        The method.
    steps : int array (E,)
        Environment steps at which the greedy joint action was evaluated.
    rewards : float array (E,)
        Mean reward R(u) of the greedy / most probable joint action at those steps.
    action : tuple of int
        The final greedy joint action.
    reward : float
        Its mean reward.
    options : dict
        Every option used (defaults filled in).
    params : dict of arrays
        The final network parameters.
    """

    name: str
    steps: NDArray[np.int64]
    rewards: NDArray[np.float64]
    action: tuple[int, ...]
    reward: float
    options: dict[str, Any] = field(default_factory=dict)
    params: Arrays = field(default_factory=dict, repr=False)


COMMON_OPTIONS: dict[str, Any] = {
    "lr": 0.01,
    "weight_decay": 0.001,
    "batch_size": 32,
    "hidden": 64,
    "eval_every": None,  # steps // 100 (at least 1)
    "replay": None,  # the method's default
    "reward_noise": "none",
}


def check_game(game: Any, func: str) -> tuple[int, int]:
    """(n, |U|) of a one-state MMDP whose agents all have the same number of actions."""
    if not isinstance(game, MMDP):
        raise TypeError(
            f"The 'game' parameter of {func} must be an MMDP (e.g. tesseract_mb.tensor_game). "
            f"Got {type(game).__name__} instead."
        )
    if game.n_states != 1:
        raise ValueError(
            f"The 'game' parameter of {func} must be a one-state (stateless) MMDP. "
            f"Got {game.n_states} states instead."
        )
    shape = game.action_shape
    if len(set(shape)) != 1:
        raise ValueError(
            f"The 'game' parameter of {func} must give every agent the same number of "
            f"actions. Got action shape {shape} instead."
        )
    return len(shape), shape[0]


def check_options(
    method_cls: type[Method], options: dict[str, Any], steps: int, func: str
) -> dict[str, Any]:
    """Fill in defaults and validate the common options (methods validate their own)."""
    allowed = {**COMMON_OPTIONS, **method_cls.options()}
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(
            f"The {unknown[0]!r} parameter is not an option of {func} for "
            f"{method_cls.name!r}. Allowed: {', '.join(sorted(allowed))}."
        )
    opts = {**allowed, **options}
    opts["lr"] = check_float(opts["lr"], "lr", low=0.0, low_open=True, func=func)
    opts["weight_decay"] = check_float(opts["weight_decay"], "weight_decay", low=0.0, func=func)
    opts["batch_size"] = check_int(opts["batch_size"], "batch_size", low=1, func=func)
    opts["hidden"] = check_int(opts["hidden"], "hidden", low=1, func=func)
    if opts["eval_every"] is None:
        opts["eval_every"] = max(1, steps // 100)
    opts["eval_every"] = check_int(opts["eval_every"], "eval_every", low=1, func=func)
    if opts["replay"] is None:
        opts["replay"] = method_cls.DEFAULT_REPLAY
    opts["replay"] = check_choice(opts["replay"], "replay", REPLAYS, func=func)
    opts["reward_noise"] = check_choice(
        opts["reward_noise"], "reward_noise", REWARD_NOISES, func=func
    )
    return opts


def train(
    method: Method,
    game: MMDP,
    steps: int,
    rng: int | np.random.Generator | None,
    *,
    lr: float = 0.01,
    weight_decay: float = 0.001,
    batch_size: int = 32,
    eval_every: int = 100,
    replay: str = "buffer",
    reward_noise: str = "none",
    options: dict[str, Any] | None = None,
    callback: Callable[[int, Arrays], None] | None = None,
) -> BaselineResult:
    """Run ``method`` on the stateless ``game`` for ``steps`` environment steps.

    Each step: act (one joint action), observe its reward (``game.observe_rewards`` with
    ``reward_noise``; ``"none"`` gives the deterministic R(u)), store it, and take one Adam
    step on a batch of ``batch_size`` stored steps (see the module's note on replay). Every
    ``eval_every`` steps (and after the last) the greedy joint action's mean reward R(u) is
    recorded. Cost per step: O(batch n |U| k + network sizes); never |U|^n.
    """
    gen = as_generator(rng)
    n = method.n_agents
    params = Params(method.init_params(gen))
    adam = Adam(params.flat.size, lr=lr, weight_decay=weight_decay)
    buf_a = np.zeros((steps, n), dtype=np.intp)
    buf_r = np.zeros(steps)
    state0 = np.zeros(1, dtype=np.intp)
    eval_steps: list[int] = []
    eval_rewards: list[float] = []

    def evaluate(t: int) -> None:
        a = method.greedy(params.views)
        eval_steps.append(t)
        eval_rewards.append(float(game.reward_at(state0, a[None, :])[0]))

    for t in range(steps):
        a = method.act(params.views, t, gen)
        r = game.observe_rewards(state0, a[None, :], gen, noise=reward_noise)[0]
        buf_a[t], buf_r[t] = a, r
        if replay == "buffer":
            idx = gen.integers(0, t + 1, size=batch_size)
        else:
            idx = np.arange(max(0, t + 1 - batch_size), t + 1)
        _, grads = method.loss_and_grads(params.views, buf_a[idx], buf_r[idx], t)
        adam.step(params.flat, params.flatten(grads))
        if callback is not None:
            callback(t, params.views)
        if (t + 1) % eval_every == 0 or t + 1 == steps:
            evaluate(t + 1)
    final = method.greedy(params.views)
    return BaselineResult(
        name=method.name,
        steps=np.asarray(eval_steps, dtype=np.int64),
        rewards=np.asarray(eval_rewards),
        action=tuple(int(x) for x in final),
        reward=float(game.reward_at(state0, final[None, :])[0]),
        options=dict(options or {}),
        params=params.copy_arrays(),
    )
