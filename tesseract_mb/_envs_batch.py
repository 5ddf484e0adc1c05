"""The shared machinery of `tesseract_mb.envs`: the lazy import and the batch of copies.

`_import` loads pettingzoo or gymnasium on first use (`envs` and `_envs_out`); `_Batch` holds
n copies of an external environment reset and stepped side by side, with the checks of their
states and spaces and the factory of copies, for `envs.from_pettingzoo` and `from_gymnasium`.
"""

from __future__ import annotations

import copy
import functools
import importlib
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._validation import check_int
from .sampling import MAX_STATES


def _import(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError as exc:  # pragma: no cover - both are dependencies
        raise ImportError(
            f"tesseract_mb.envs needs {name.split('.')[0]} (a dependency of tesseract-mb): "
            f"pip install {name.split('.')[0]}."
        ) from exc


# ====================================================================== in: shared machinery
class _Batch:
    """n copies of an external environment, reset and stepped side by side."""

    def __init__(
        self,
        make: Callable[[], Any],
        first: Any,
        n_states: int,
        action_shape: tuple[int, ...],
        name: str,
    ) -> None:
        self._make = make
        self._pool = [first]
        self.n_states = n_states
        self.action_shape = action_shape
        self.n_agents = len(action_shape)
        self.name = name
        self._states = np.zeros(0, dtype=np.int64)
        self.truncated = np.zeros(0, dtype=bool)
        self._rng: np.random.Generator | None = None

    @property
    def states(self) -> NDArray[np.int64]:
        return self._states.copy()

    def _begin_step(
        self, actions: NDArray[np.int64]
    ) -> tuple[
        NDArray[np.int64],
        NDArray[np.float64],
        NDArray[np.int64],
        NDArray[np.bool_],
        NDArray[np.bool_],
    ]:
        """The checked actions and empty outputs of a step over the current episodes."""
        n = self._states.shape[0]
        acts = np.asarray(actions, dtype=np.int64)
        if acts.shape != (n, self.n_agents):
            raise ValueError(f"Expected actions of shape ({n}, {self.n_agents}). Got {acts.shape}.")
        empty = np.zeros(n, dtype=bool)
        return acts, np.empty(n), np.empty(n, dtype=np.int64), empty, empty.copy()

    def _copies(self, n: int) -> list[Any]:
        while len(self._pool) < n:
            self._pool.append(self._make())
        return self._pool[:n]

    def _seed(self) -> int:
        assert self._rng is not None
        return int(self._rng.integers(0, 2**31 - 1))

    def _check_state(self, s: Any, i: int) -> int:
        if not isinstance(s, int | np.integer) or not 0 <= int(s) < self.n_states:
            raise ValueError(
                f"{self.name}: the state of episode {i} is {s!r}; states must be integers in "
                f"[0, {self.n_states - 1}] (give a state_fn that numbers them)."
            )
        return int(s)


def _call_state_fn(fn: Callable[..., Any], obs: Any, env: Any) -> Any:
    """The user's ``state_fn``, its failure reported as a ValueError naming it."""
    try:
        return fn(obs, env)
    except Exception as exc:
        raise ValueError(
            f"state_fn {getattr(fn, '__name__', fn)!r} raised {type(exc).__name__}: {exc}"
        ) from exc


def _discrete(space: Any, what: str, func: str) -> tuple[int, int]:
    """(n, start) of a gymnasium Discrete space, or a clear error naming what it is."""
    spaces = _import("gymnasium.spaces")
    if not isinstance(space, spaces.Discrete):
        raise TypeError(
            f"{func} supports Discrete {what} only; got {space!r}. Continuous or structured "
            "spaces need discretising first"
            + (" (or a state_fn for observations)." if "observation" in what else ".")
        )
    return int(space.n), int(space.start)


def _state_count(n: int | None, func: str) -> int:
    if n is None:
        raise ValueError(f"{func} with a state_fn needs n_states (the number of states).")
    return check_int(n, "n_states", low=1, high=MAX_STATES, func=func)


def _factory(env: Any, func: str, kind: str) -> tuple[Callable[[], Any], Any]:
    """(make another copy, the first copy) from an environment or a no-argument factory."""
    if isinstance(env, type) or (callable(env) and not hasattr(env, "step")):
        try:
            first = env()
        except Exception as exc:
            raise ValueError(
                f"The environment factory {getattr(env, '__name__', env)!r} given to {func} "
                f"raised {type(exc).__name__}: {exc}"
            ) from exc
        return env, first
    if not hasattr(env, "step") or not hasattr(env, "reset"):
        raise TypeError(
            f"The 'env' parameter of {func} must be a {kind} environment or a function that "
            f"makes one. Got {type(env).__name__}."
        )
    return functools.partial(copy.deepcopy, env), env
