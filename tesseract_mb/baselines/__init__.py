"""Model-free baselines for one-step cooperative tensor games (Appendix C.3, Figure 11).

IAC, VDN, QMIX and TAC (Tesseract's actor-critic with a rank-k CP critic) on the stateless
games of `tesseract_mb.tensor_game`, in numpy with explicit gradients, trained as in
Appendix C.3.1: one hidden layer of 64 ReLU units per network, Adam (lr 0.01, L2 0.001),
batch 32, one training step after every environment step; epsilon-greedy (0.9 -> 0.05 over
the first half of the steps) for VDN and QMIX; a learnt baseline and an entropy bonus (0.1,
halved every tenth of the steps) for IAC and TAC; TAC's critic rank 2.

Games are stateless, so each network's input is the constant 1: a one-hidden-layer MLP on a
constant input is equivalent to free output parameters, but the MLPs are kept so that the
optimisation is the paper's. Rewards are evaluated only at sampled joint actions
(`MMDP.reward_at` / `MMDP.observe_rewards`); the |U|^n reward tensor is never built, and
the cost of a step does not depend on |U|^n.

Examples
--------
>>> import tesseract_mb as tm
>>> from tesseract_mb.baselines import run_baseline
>>> res = run_baseline("vdn", tm.tensor_game(3, 3, 2, rng=0), steps=200, rng=0)
>>> len(res.action), int(res.steps[-1])
(3, 200)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._validation import as_generator, check_choice, check_int
from ..mmdp import MMDP
from ._common import BaselineResult, Method, check_game, check_options, train
from .iac import IAC
from .qmix import QMIX
from .tac import TAC, expected_critic
from .vdn import VDN

__all__ = [
    "BASELINES",
    "IAC",
    "QMIX",
    "TAC",
    "VDN",
    "BaselineResult",
    "expected_critic",
    "make_method",
    "run_baseline",
]

#: The methods of `run_baseline`.
BASELINES: tuple[str, ...] = ("iac", "vdn", "qmix", "tac")

_CLASSES: dict[str, type[Method]] = {"iac": IAC, "vdn": VDN, "qmix": QMIX, "tac": TAC}
_COMMON_TRAIN = ("lr", "weight_decay", "batch_size", "eval_every", "replay", "reward_noise")


def make_method(name: str, game: MMDP, steps: int, **options: Any) -> tuple[Method, dict[str, Any]]:
    """The method object for ``game`` and ``steps``, and every option (defaults filled in)."""
    f = "run_baseline"
    name = check_choice(name, "name", BASELINES, func=f)
    n, u = check_game(game, f)
    steps = check_int(steps, "steps", low=1, func=f)
    cls = _CLASSES[name]
    opts = check_options(cls, options, steps, f)
    own = {k: opts[k] for k in cls.options()}
    return cls(n, u, steps, hidden=opts["hidden"], **own), opts


def run_baseline(
    name: str,
    game: MMDP,
    *,
    steps: int,
    rng: int | np.random.Generator | None = None,
    **options: Any,
) -> BaselineResult:
    """Train one baseline on a stateless game; the greedy joint action's reward curve.

    Parameters
    ----------
    name : {"iac", "vdn", "qmix", "tac"}
    game : MMDP
        A one-state MMDP whose agents have the same number of actions
        (e.g. `tesseract_mb.tensor_game`).
    steps : int >= 1
        Environment steps (one joint action each); one training step follows each.
    rng : int, Generator or None
        Everything random (initialisation, actions, replay, reward noise) draws from it.
    **options
        Common: ``lr`` (0.01), ``weight_decay`` (L2, 0.001), ``batch_size`` (32),
        ``hidden`` (64), ``eval_every`` (steps // 100), ``replay`` ("buffer" or "recent";
        "buffer" for VDN / QMIX, "recent" for IAC / TAC), ``reward_noise`` ("none",
        "bernoulli", "gaussian"; "none" observes R(u) itself).
        VDN, QMIX: ``epsilon_start`` (0.9), ``epsilon_end`` (0.05); QMIX: ``embed_dim`` (32).
        IAC, TAC: ``entropy_start`` (0.1); TAC: ``critic_rank`` (2).

    Returns
    -------
    BaselineResult
    """
    method, opts = make_method(name, game, steps, **options)
    gen = as_generator(rng)
    return train(
        method,
        game,
        method.steps,
        gen,
        options=opts,
        **{k: opts[k] for k in _COMMON_TRAIN},
    )
