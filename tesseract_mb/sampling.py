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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm.auto import tqdm

from ._io import atomic_write, open_npz
from ._validation import as_generator, check_choice, check_float, check_int
from .mmdp import MMDP
from .policies import check_policy

__all__ = [
    "REWARD_NOISES",
    "Dataset",
    "load_dataset",
    "sample_transitions",
    "save_dataset",
]

REWARD_NOISES: tuple[str, ...] = ("bernoulli", "gaussian", "none")

DATASET_FORMAT = "tesseract-mb/dataset"
DATASET_FORMAT_VERSION = 1


def _ro(a: ArrayLike, dtype: Any) -> NDArray[Any]:
    src = np.asarray(a)
    if np.dtype(dtype).kind == "i" and src.size and src.dtype.kind not in "iu":
        raise TypeError(f"expected integers, got dtype {src.dtype}")
    out = np.array(src, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Dataset:
    """Columnar transitions ``(s_t, u_t, r_t, s_{t+1})`` with their behaviour policies.

    Attributes
    ----------
    states, next_states : int arrays (N,)
    actions : int array (N, n)
    rewards : float array (N,)
        Observed (noisy) rewards.
    behaviour_prob : float array (N,)
        pi(u_t | s_t) = prod_i pi_i(u_{t,i} | s_t) under the policy that drew the sample.
    policies : float array (m, |S|, n, |U|)
        The behaviour policies used; ``policy_index[t]`` says which one drew sample t
        (Algorithm 1 changes its behaviour policy between episodes).
    policy_index, chain : int arrays (N,)
    n_states, n_actions : int
    reward_noise : str
    """

    states: NDArray[np.int64]
    actions: NDArray[np.int64]
    rewards: NDArray[np.float64]
    next_states: NDArray[np.int64]
    behaviour_prob: NDArray[np.float64]
    policies: NDArray[np.float64]
    policy_index: NDArray[np.int64]
    chain: NDArray[np.int64]
    n_states: int
    n_actions: int
    reward_noise: str = "bernoulli"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name, dt in (
            ("states", np.int64),
            ("actions", np.int64),
            ("next_states", np.int64),
            ("policy_index", np.int64),
            ("chain", np.int64),
            ("rewards", float),
            ("behaviour_prob", float),
            ("policies", float),
        ):
            try:
                set_(self, name, _ro(getattr(self, name), dt))
            except (TypeError, ValueError) as exc:
                raise TypeError(f"The {name!r} field of Dataset must be an array of {dt}.") from exc
        set_(self, "n_states", check_int(self.n_states, "n_states", low=1, func="Dataset"))
        set_(self, "n_actions", check_int(self.n_actions, "n_actions", low=1, func="Dataset"))
        check_choice(self.reward_noise, "reward_noise", REWARD_NOISES, func="Dataset")
        self._validate()

    def _validate(self) -> None:
        n_samples = self.states.shape[0]
        if self.states.ndim != 1:
            raise ValueError(f"Dataset 'states' must be 1-d. Got shape {self.states.shape}.")
        if (
            self.actions.ndim != 2
            or self.actions.shape[0] != n_samples
            or self.actions.shape[1] < 1
        ):
            raise ValueError(
                f"Dataset 'actions' must have shape ({n_samples}, n). Got {self.actions.shape}."
            )
        for name in ("rewards", "next_states", "behaviour_prob", "policy_index", "chain"):
            arr = getattr(self, name)
            if arr.shape != (n_samples,):
                raise ValueError(
                    f"Dataset {name!r} must have shape ({n_samples},). Got {arr.shape}."
                )
        if not np.all(np.isfinite(self.rewards)):
            raise ValueError("Dataset 'rewards' contains NaN or infinity.")
        for name, arr, hi in (
            ("states", self.states, self.n_states),
            ("next_states", self.next_states, self.n_states),
            ("actions", self.actions, self.n_actions),
        ):
            if arr.size and (arr.min() < 0 or arr.max() >= hi):
                raise ValueError(f"Dataset {name!r} must hold integers in [0, {hi - 1}].")
        pols = self.policies
        if pols.ndim != 4 or pols.shape[1:] != (self.n_states, self.n_agents, self.n_actions):
            raise ValueError(
                "Dataset 'policies' must have shape (m, |S|, n, |U|) = "
                f"(m, {self.n_states}, {self.n_agents}, {self.n_actions}). Got {pols.shape}."
            )
        for j in range(pols.shape[0]):
            check_policy(pols[j], name=f"policies[{j}]")
        if n_samples and (self.policy_index.min() < 0 or self.policy_index.max() >= pols.shape[0]):
            raise ValueError(
                f"Dataset 'policy_index' must hold integers in [0, {pols.shape[0] - 1}]."
            )
        if n_samples:
            expect = self.per_agent_probs().prod(axis=1)
            if not np.allclose(expect, self.behaviour_prob, rtol=1e-9, atol=0.0):
                raise ValueError(
                    "Dataset 'behaviour_prob' disagrees with its policies: it must equal "
                    "prod_i pi_i(u_i | s) under policies[policy_index]."
                )

    @property
    def n_samples(self) -> int:
        """N."""
        return int(self.states.shape[0])

    @property
    def n_agents(self) -> int:
        """n."""
        return int(self.actions.shape[1])

    def per_agent_probs(self) -> NDArray[np.float64]:
        """pi_i(u_{t,i} | s_t) for every sample and agent: shape (N, n)."""
        n = self.n_agents
        return self.policies[
            self.policy_index[:, None], self.states[:, None], np.arange(n)[None, :], self.actions
        ]

    def state_counts(self) -> NDArray[np.int64]:
        """Number of samples recorded in each state: shape (|S|,)."""
        return np.bincount(self.states, minlength=self.n_states).astype(np.int64)

    def subset(self, index: ArrayLike) -> Dataset:
        """The samples at ``index`` (an integer or boolean array), sharing the policies."""
        idx = np.asarray(index)
        return Dataset(
            states=self.states[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_states=self.next_states[idx],
            behaviour_prob=self.behaviour_prob[idx],
            policies=self.policies,
            policy_index=self.policy_index[idx],
            chain=self.chain[idx],
            n_states=self.n_states,
            n_actions=self.n_actions,
            reward_noise=self.reward_noise,
        )

    def concatenate(self, other: Dataset) -> Dataset:
        """This dataset followed by ``other`` (e.g. a new episode); policies are appended."""
        if not isinstance(other, Dataset):
            raise TypeError(f"Can only concatenate a Dataset. Got {type(other).__name__}.")
        if (other.n_states, other.n_agents, other.n_actions) != (
            self.n_states,
            self.n_agents,
            self.n_actions,
        ):
            raise ValueError("Datasets with different |S|, n or |U| cannot be concatenated.")
        noise = self.reward_noise if self.reward_noise == other.reward_noise else "none"
        return Dataset(
            states=np.concatenate([self.states, other.states]),
            actions=np.concatenate([self.actions, other.actions]),
            rewards=np.concatenate([self.rewards, other.rewards]),
            next_states=np.concatenate([self.next_states, other.next_states]),
            behaviour_prob=np.concatenate([self.behaviour_prob, other.behaviour_prob]),
            policies=np.concatenate([self.policies, other.policies]),
            policy_index=np.concatenate(
                [self.policy_index, other.policy_index + self.policies.shape[0]]
            ),
            chain=np.concatenate([self.chain, other.chain + (self.chain.max(initial=-1) + 1)]),
            n_states=self.n_states,
            n_actions=self.n_actions,
            reward_noise=noise,
        )


def _draw_categorical(cum: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.int64]:
    """Inverse-CDF draws from cumulative probabilities ``cum`` (last axis) and uniforms ``u``."""
    idx = (u[..., None] >= cum).sum(axis=-1)
    return np.minimum(idx, cum.shape[-1] - 1).astype(np.int64)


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
    f = "sample_transitions"
    if not isinstance(mmdp, MMDP):
        raise TypeError(f"The 'mmdp' parameter of {f} must be an MMDP. Got {type(mmdp).__name__}.")
    ns, n, nu = mmdp.n_states, mmdp.n_agents, mmdp.n_actions
    pi = check_policy(policy, n_states=ns, n_agents=n, n_actions=nu)
    n_samples = check_int(n_samples, "n_samples", low=1, func=f)
    chains = (
        min(n_samples, 1000) if n_chains is None else check_int(n_chains, "n_chains", low=1, func=f)
    )
    burn_in = check_int(burn_in, "burn_in", low=0, func=f)
    reward_noise = check_choice(reward_noise, "reward_noise", REWARD_NOISES, func=f)
    noise_scale = check_float(noise_scale, "noise_scale", low=0.0, func=f)
    gen = as_generator(rng)
    if initial_states is None:
        state = gen.integers(0, ns, size=chains)
    else:
        state = np.asarray(initial_states)
        if (
            state.shape != (chains,)
            or not np.issubdtype(state.dtype, np.integer)
            or (state.min() < 0 or state.max() >= ns)
        ):
            raise ValueError(
                f"The 'initial_states' parameter of {f} must be {chains} integers in [0, {ns - 1}]."
            )
        state = state.astype(np.int64)

    cum_pi = np.cumsum(pi, axis=2)
    agents = np.arange(n)[None, :]

    def step(s: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        acts = _draw_categorical(cum_pi[s], gen.random((s.shape[0], n)))
        probs = mmdp._next_state_probs(s, acts)
        nxt = _draw_categorical(np.cumsum(probs, axis=1), gen.random((s.shape[0],)))
        return acts, nxt

    n_steps = math.ceil(n_samples / chains)
    bar = tqdm(
        total=burn_in + n_steps, desc="sampling", unit="step", disable=not progress, leave=False
    )
    for _ in range(burn_in):
        _, state = step(state)
        bar.update()

    size = n_steps * chains
    states = np.empty(size, dtype=np.int64)
    actions = np.empty((size, n), dtype=np.int64)
    nexts = np.empty(size, dtype=np.int64)
    for t in range(n_steps):
        rows = slice(t * chains, (t + 1) * chains)
        acts, nxt = step(state)
        states[rows], actions[rows], nexts[rows] = state, acts, nxt
        state = nxt
        bar.update()
    bar.close()
    states, actions, nexts = states[:n_samples], actions[:n_samples], nexts[:n_samples]

    mean = mmdp._reward_at(states, actions)
    if reward_noise == "bernoulli":
        rewards = (gen.random(n_samples) < mean).astype(float)
    elif reward_noise == "gaussian":
        rewards = mean + noise_scale * gen.standard_normal(n_samples)
    else:
        rewards = mean
    behaviour = pi[states[:, None], agents, actions].prod(axis=1)
    return Dataset(
        states=states,
        actions=actions,
        rewards=rewards,
        next_states=nexts,
        behaviour_prob=behaviour,
        policies=pi[None],
        policy_index=np.zeros(n_samples, np.int64),
        chain=np.tile(np.arange(chains), n_steps)[:n_samples],
        n_states=ns,
        n_actions=nu,
        reward_noise=reward_noise,
    )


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


def save_dataset(dataset: Dataset, path: str | Path) -> Path:
    """Save to one ``.npz`` file (temporary file, then rename)."""
    if not isinstance(dataset, Dataset):
        raise TypeError(f"The 'dataset' parameter must be a Dataset. Got {type(dataset).__name__}.")
    arrays: dict[str, Any] = {name: getattr(dataset, name) for name in _DATASET_FIELDS}
    arrays.update(
        format=np.array(DATASET_FORMAT),
        format_version=np.array(DATASET_FORMAT_VERSION),
        n_states=np.array(dataset.n_states),
        n_actions=np.array(dataset.n_actions),
        reward_noise=np.array(dataset.reward_noise),
    )
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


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
    try:
        # .item() hands Dataset the stored Python scalar, so its type checks apply (a size of
        # 3.5, "3" or True is rejected instead of being truncated or coerced by int()).
        return Dataset(
            **{name: data[name] for name in _DATASET_FIELDS},
            n_states=data["n_states"].item(),
            n_actions=data["n_actions"].item(),
            reward_noise=data["reward_noise"].item(),
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Dataset file {str(path)!r} is invalid: {exc}") from exc
