"""Sampling transitions from an MMDP with many parallel chains, and datasets on disk.

`sample_transitions` runs ``n_chains`` Markov chains side by side under a factorised
behaviour policy: each step draws every chain's joint action, reward and next state in a few
vectorised operations (O(C n (|U| + k) + C k |S|) for C chains), so the Python loop is over
time steps only, never over samples or joint actions. The recorded columns (DESIGN.md,
"Sampler") are state, actions, reward, next state and the behaviour probability
pi(u_t | s_t) that importance weighting needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm.auto import tqdm

from ._dataset import DATASET_NOISES, REWARD_NOISES, Dataset
from ._dataset_columns import INFER_MIN as INFER_MIN  # re-exported
from ._dataset_columns import INFER_SLACK as INFER_SLACK  # re-exported
from ._dataset_columns import MAX_ACTIONS as MAX_ACTIONS  # re-exported
from ._dataset_columns import MAX_STATES as MAX_STATES  # re-exported
from ._io import atomic_write, open_npz
from ._validation import (
    NONE,
    PATH,
    SEED,
    Checked,
    Flag,
    Instance,
    Int,
    Options,
    Real,
    as_generator,
    check_memory,
    validate_params,
)
from .mmdp import MMDP, draw_categorical
from .policies import check_policy, cumulative_policy

__all__ = [
    "DATASET_NOISES",
    "REWARD_NOISES",
    "Dataset",
    "load_dataset",
    "sample_transitions",
    "save_dataset",
]

#: Burn-in steps (each a step of every chain) `sample_transitions` accepts: a step costs
#: about 0.1 ms even for two agents (1 ms at n = 10 with 1000 chains), so more would run for
#: minutes, and the chains mix long before (the generated MMDPs' floor min_prob).
MAX_BURN_IN = 10**5
#: Largest burn-in in transitions (burn_in * n_chains): 0.3 us each at n = 2, 1.3 us at
#: n = 10 (measured with 10^5 chains), so at most about 30 s of discarded steps.
MAX_BURN_IN_TRANSITIONS = 2 * 10**7

DATASET_FORMAT = "tesseract-mb/dataset"
DATASET_FORMAT_VERSION = 1


#: Largest Gaussian reward noise (rewards lie in [0, 1]; far above, the data is only noise
#: and the estimators' moments overflow).
MAX_NOISE_SCALE = 1e6


@validate_params(
    mmdp=Instance(MMDP, "an MMDP"),
    policy=Checked("an (|S|, n, |U|) array of per-agent distributions"),
    n_samples=Int(1),
    n_chains=(Int(1), NONE),
    burn_in=Int(0, MAX_BURN_IN),
    reward_noise=Options(REWARD_NOISES),
    noise_scale=Real(0.0, MAX_NOISE_SCALE),
    initial_states=Checked("n_chains integers in [0, |S| - 1], or None"),
    rng=SEED,
    progress=Flag(),
)
def sample_transitions(
    mmdp: MMDP,
    policy: ArrayLike,
    n_samples: int,
    *,
    n_chains: int | None = None,
    burn_in: int = 100,
    reward_noise: str = "bernoulli",
    noise_scale: float = 0.1,
    initial_states: ArrayLike | None = None,
    rng: int | np.random.Generator | None = None,
    progress: bool = False,
) -> Dataset:
    """Sample ``n_samples`` transitions from ``n_chains`` parallel chains under ``policy``.

    Parameters
    ----------
    mmdp : MMDP
    policy : array (|S|, n, |U|)
        Factorised behaviour policy.
    n_samples : int >= 1
        N, the number of recorded transitions (time-major: step t of every chain, then t+1).
    n_chains : int >= 1, default min(N, 1000)
    burn_in : int >= 0, default 100
        Unrecorded steps before recording (the proof's t_mix term).
    reward_noise : {"bernoulli", "gaussian", "none"}, default "bernoulli"
        Observed reward: Bernoulli(R(s, u)) (stays in {0, 1}), R + noise_scale N(0, 1), or R.
    noise_scale : float >= 0, default 0.1
        Standard deviation of the Gaussian noise.
    initial_states : int array (n_chains,), optional
        Default: uniform over states.
    rng : int, Generator or None
    progress : bool, default False
        Show a progress bar on stderr.

    Returns
    -------
    Dataset

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> d = sample_transitions(m, uniform_policy(2, 3, 4), 500, rng=1)
    >>> d.n_samples, d.actions.shape
    (500, (500, 3))
    """
    ns, n, nu = mmdp.n_states, mmdp.n_agents, mmdp.n_actions
    pi = check_policy(policy, n_states=ns, action_counts=mmdp.action_shape)
    chains = min(n_samples, 1000) if n_chains is None else n_chains
    _check_sampling_size(n_samples, chains, burn_in, n)
    gen = as_generator(rng)
    state = _initial_states(initial_states, chains, ns, gen)
    cum_pi = cumulative_policy(pi, mmdp.action_shape)

    def step(s: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        acts = draw_categorical(cum_pi[s], gen.random((s.shape[0], n)))
        return acts, mmdp.sample_next_states(s, acts, gen)

    n_steps = math.ceil(n_samples / chains)
    states, actions, nexts = _run_chains(step, state, burn_in, n_steps, n, progress)
    states, actions, nexts = states[:n_samples], actions[:n_samples], nexts[:n_samples]
    # All the reward noise at once, after the trajectories (the streams of earlier versions).
    rewards = mmdp.observe_rewards(states, actions, gen, noise=reward_noise, scale=noise_scale)
    return _under_policy(
        pi,
        states,
        actions,
        rewards,
        nexts,
        chain=np.tile(np.arange(chains), n_steps)[:n_samples],
        n_states=ns,
        n_actions=nu,
        reward_noise=reward_noise,
        action_counts=mmdp.action_shape,
    )


def _under_policy(
    pi: NDArray[np.float64],
    states: NDArray[np.int64],
    actions: NDArray[np.int64],
    rewards: NDArray[np.float64],
    next_states: NDArray[np.int64],
    **fields: Any,
) -> Dataset:
    """The `Dataset` of transitions drawn under one factorised policy ``pi``: each sample's
    behaviour probability prod_i pi_i(u_i | s), and ``pi`` as its only policy.

    ``fields`` are the other `Dataset` fields (chain, n_states, n_actions, ...).
    """
    agents = np.arange(actions.shape[1])[None, :]
    return Dataset(
        states=states,
        actions=actions,
        rewards=rewards,
        next_states=next_states,
        behaviour_prob=pi[states[:, None], agents, actions].prod(axis=1),
        policies=pi[None],
        policy_index=np.zeros(states.shape[0], np.int64),
        **fields,
    )


def _check_sampling_size(n_samples: int, chains: int, burn_in: int, n_agents: int) -> None:
    """Refuse a burn-in or a dataset too large before drawing anything."""
    f = "sample_transitions"
    if burn_in * chains > MAX_BURN_IN_TRANSITIONS:
        raise ValueError(
            f"{f}: 'burn_in' ({burn_in}) steps of n_chains={chains} chains are "
            f"{burn_in * chains:.3g} discarded transitions; at most "
            f"{MAX_BURN_IN_TRANSITIONS:.0e} (fewer chains or a shorter burn-in)."
        )
    # the dataset's arrays: states, actions (n), rewards, next states, behaviour
    # probabilities, policy index and chain, 8 bytes each, and as much again while drawing
    size = math.ceil(n_samples / chains) * chains
    check_memory(
        2 * 8 * (n_agents + 6) * size,
        f"n_samples={n_samples} in n_chains={chains} chains ({size} samples, a whole step of "
        "every chain)",
        f,
    )


def _initial_states(
    initial_states: ArrayLike | None, chains: int, ns: int, gen: np.random.Generator
) -> NDArray[np.int64]:
    """The chains' first states: given (checked), or uniform over the states."""
    if initial_states is None:
        return gen.integers(0, ns, size=chains)
    state = np.asarray(initial_states)
    if (
        state.shape != (chains,)
        or not np.issubdtype(state.dtype, np.integer)
        or (state.min() < 0 or state.max() >= ns)
    ):
        raise ValueError(
            f"The 'initial_states' parameter of sample_transitions must be {chains} integers "
            f"in [0, {ns - 1}]."
        )
    return state.astype(np.int64)


def _run_chains(
    step: Callable[[NDArray[np.int64]], tuple[NDArray[np.int64], NDArray[np.int64]]],
    state: NDArray[np.int64],
    burn_in: int,
    n_steps: int,
    n_agents: int,
    progress: bool,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """``burn_in`` unrecorded steps of every chain, then ``n_steps`` recorded ones
    (time-major): the states, joint actions and next states."""
    chains = state.shape[0]
    bar = tqdm(
        total=burn_in + n_steps, desc="sampling", unit="step", disable=not progress, leave=False
    )
    for _ in range(burn_in):
        _, state = step(state)
        bar.update()
    size = n_steps * chains
    states = np.empty(size, dtype=np.int64)
    actions = np.empty((size, n_agents), dtype=np.int64)
    nexts = np.empty(size, dtype=np.int64)
    for t in range(n_steps):
        rows = slice(t * chains, (t + 1) * chains)
        acts, nxt = step(state)
        states[rows], actions[rows], nexts[rows] = state, acts, nxt
        state = nxt
        bar.update()
    bar.close()
    return states, actions, nexts


_DATASET_FIELDS = (
    "states",
    "actions",
    "rewards",
    "next_states",
    "behaviour_prob",
    "policies",
    "policy_index",
    "chain",
)


@validate_params(
    dataset=Instance(Dataset, "a Dataset"),
    path=PATH,
)
def save_dataset(dataset: Dataset, path: str | Path) -> Path:
    """Save to one ``.npz`` file (temporary file, then rename)."""
    arrays: dict[str, Any] = {name: getattr(dataset, name) for name in _DATASET_FIELDS}
    arrays.update(
        format=np.array(DATASET_FORMAT),
        format_version=np.array(DATASET_FORMAT_VERSION),
        n_states=np.array(dataset.n_states),
        n_actions=np.array(dataset.n_actions),
        action_counts=np.array(dataset.action_shape, dtype=np.int64),
        reward_noise=np.array(dataset.reward_noise),
        terminal=dataset.terminal_flags,
    )
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


@validate_params(path=PATH)
def load_dataset(path: str | Path) -> Dataset:
    """Load and validate a dataset saved by `save_dataset` (no pickles are read)."""
    data = open_npz(path, DATASET_FORMAT, DATASET_FORMAT_VERSION, "dataset")
    missing = [
        k for k in (*_DATASET_FIELDS, "n_states", "n_actions", "reward_noise") if k not in data
    ]
    if missing:
        raise ValueError(f"Dataset file {str(path)!r} is missing the fields {missing}.")
    for key in ("n_states", "n_actions", "reward_noise"):
        if data[key].shape != ():
            raise ValueError(
                f"Dataset file {str(path)!r} is invalid: the field {key!r} must be a scalar. "
                f"Got shape {data[key].shape}."
            )
    terminal = data.get("terminal")  # absent from files written before it existed
    if terminal is not None and terminal.dtype != bool:
        raise ValueError(
            f"Dataset file {str(path)!r} is invalid: the field 'terminal' must be a bool "
            f"array. Got {terminal.dtype}."
        )
    counts = data.get("action_counts")  # absent from files written before it existed
    if counts is not None and (counts.ndim != 1 or counts.dtype.kind not in "iu"):
        raise ValueError(
            f"Dataset file {str(path)!r} is invalid: the field 'action_counts' must be a 1-d "
            f"integer array. Got a {counts.dtype} array of shape {counts.shape}."
        )
    if data["states"].size == 0:
        raise ValueError(
            f"Dataset file {str(path)!r} holds no transitions; a dataset needs at least one."
        )
    try:
        # .item() hands Dataset the stored Python scalar, so its type checks apply (a size of
        # 3.5, "3" or True is rejected instead of being truncated or coerced by int()).
        return Dataset(
            **{name: data[name] for name in _DATASET_FIELDS},
            n_states=data["n_states"].item(),
            n_actions=data["n_actions"].item(),
            reward_noise=data["reward_noise"].item(),
            action_counts=None if counts is None else tuple(counts.tolist()),
            terminal=terminal,
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Dataset file {str(path)!r} is invalid: {exc}") from exc
