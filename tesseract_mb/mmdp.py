"""Finite multi-agent MDPs with low-CP-rank rewards and transitions, generators and files.

An `MMDP` holds, for every state s, the reward tensor R(s) (order n, over joint actions)
and the transition tensor P(s) (order n+1, the next state as the last mode) as CP tensors
(Assumptions 1-2 of the paper). The factors of all states are stacked into arrays
``(|S|, |U|, K)`` so that the sampler evaluates R(s_t, u_t) and P(s_t)(u_t, .) for many chains
in one vectorised step; `MMDP.reward` and `MMDP.transition` give the per-state
``CPTensor`` views.

Generators (DESIGN.md, "Generator"): `generate_mmdp` with the ``"mixture"``
transition structure (P(s) itself has rank k2) or the ``"independent"`` one (cyclic edges:
every slice P(s, s') has rank <= k2 but its own gates, so P(s) has 1 + floor(|S| (k2 - 1) / 2)
components for |S| >= 2 and Q^pi(s) can exceed rank k1 + k2), or the ``"shared"`` one
(every state's P(s) is a slice of one rank-k2 CP tensor over (s, u_1..u_n, s'): the states
share their action and next-state factors), and `tensor_game` (Appendix C.3).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_write, open_npz
from ._mmdp_generators import generate_mmdp, tensor_game  # re-exported: the generators
from ._mmdp_model import (  # re-exported: the model, its dense import and structure names
    GENERATOR_STRUCTURES,
    MMDP,
    SAVED_STRUCTURES,
    STRUCTURES,
    DenseImport,
    import_dense,
)
from ._mmdp_model import draw_categorical as draw_categorical  # re-exported: sampling's draws
from ._validation import PATH, Instance, validate_params

__all__ = [
    "MMDP",
    "DenseImport",
    "GENERATOR_STRUCTURES",
    "STRUCTURES",
    "generate_mmdp",
    "import_dense",
    "load_mmdp",
    "save_mmdp",
    "tensor_game",
]

#: Format tag and version written into every MMDP file.
MMDP_FORMAT = "tesseract-mb/mmdp"
MMDP_FORMAT_VERSION = 1
#: The version written when agents have different action counts (factors stored per agent).
MMDP_RAGGED_FORMAT_VERSION = 2


# ---------------------------------------------------------------------- files
_MMDP_ARRAYS = ("reward_weights", "transition_weights", "next_state_factors")


@validate_params(mmdp=Instance(MMDP, "an MMDP"), path=PATH)
def save_mmdp(mmdp: MMDP, path: str | Path) -> Path:
    """Save to a single ``.npz`` file (written to a temporary file, then renamed)."""
    arrays: dict[str, Any] = {
        "format": np.array(MMDP_FORMAT),
        "format_version": np.array(MMDP_FORMAT_VERSION),
        "gamma": np.array(mmdp.gamma),
        "reward_rank": np.array(mmdp.reward_rank),
        "transition_rank": np.array(mmdp.transition_rank),
        "structure": np.array(mmdp.structure),
    }
    if len(set(mmdp.action_shape)) == 1:
        arrays["reward_factors"] = np.stack(mmdp.reward_factors)
        arrays["transition_factors"] = np.stack(mmdp.transition_factors)
    else:  # agents with different action counts: one array per agent (format version 2)
        arrays["format_version"] = np.array(MMDP_RAGGED_FORMAT_VERSION)
        for i in range(mmdp.n_agents):
            arrays[f"reward_factors_{i}"] = mmdp.reward_factors[i]
            arrays[f"transition_factors_{i}"] = mmdp.transition_factors[i]
    for name in _MMDP_ARRAYS:
        arrays[name] = getattr(mmdp, name)
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


@validate_params(path=PATH)
def load_mmdp(path: str | Path) -> MMDP:
    """Load and fully validate an MMDP saved by `save_mmdp` (no pickles are read)."""
    data = open_npz(path, MMDP_FORMAT, (MMDP_FORMAT_VERSION, MMDP_RAGGED_FORMAT_VERSION), "MMDP")
    needed = [*_MMDP_ARRAYS, "gamma", "reward_rank", "transition_rank", "structure"]
    stacked = int(data["format_version"]) == MMDP_FORMAT_VERSION
    agents = sum(1 for k in data if k.startswith("reward_factors_"))
    if stacked:
        needed += ["reward_factors", "transition_factors"]
    else:
        kinds = ("reward", "transition")
        needed += [f"{kind}_factors_{i}" for kind in kinds for i in range(max(agents, 1))]
    missing = [k for k in needed if k not in data]
    if missing:
        raise ValueError(f"MMDP file {str(path)!r} is missing the fields {missing}.")
    if stacked:
        reward_factors = tuple(data["reward_factors"])
        transition_factors = tuple(data["transition_factors"])
    else:
        reward_factors = tuple(data[f"reward_factors_{i}"] for i in range(agents))
        transition_factors = tuple(data[f"transition_factors_{i}"] for i in range(agents))
    for key in ("gamma", "reward_rank", "transition_rank", "structure"):
        if data[key].shape != ():
            raise ValueError(
                f"MMDP file {str(path)!r} is invalid: the field {key!r} must be a scalar. "
                f"Got shape {data[key].shape}."
            )
    if data["structure"].dtype.kind != "U" or str(data["structure"]) not in SAVED_STRUCTURES:
        raise ValueError(
            f"MMDP file {str(path)!r} is invalid: the field 'structure' must be one of "
            f"{', '.join(SAVED_STRUCTURES)}; got {data['structure']!r}."
        )
    arrays = {
        "reward_weights": data["reward_weights"],
        "transition_weights": data["transition_weights"],
        "next_state_factors": data["next_state_factors"],
    }
    arrays.update({f"reward_factors[{i}]": f for i, f in enumerate(reward_factors)})
    arrays.update({f"transition_factors[{i}]": f for i, f in enumerate(transition_factors)})
    for key, arr in arrays.items():
        if arr.dtype.kind != "f" or arr.dtype.itemsize < 4:
            raise ValueError(
                f"MMDP file {str(path)!r} is invalid: the field {key!r} must hold real floats "
                f"(float32 or float64); got dtype {arr.dtype}."
            )
    try:
        # .item() hands MMDP the stored Python scalar, so its type checks apply (a rank of
        # 2.5 or a string gamma is rejected instead of being truncated or coerced by int()).
        return MMDP(
            reward_weights=data["reward_weights"],
            reward_factors=reward_factors,
            transition_weights=data["transition_weights"],
            transition_factors=transition_factors,
            next_state_factors=data["next_state_factors"],
            gamma=data["gamma"].item(),
            reward_rank=data["reward_rank"].item(),
            transition_rank=data["transition_rank"].item(),
            structure=data["structure"].item(),
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"MMDP file {str(path)!r} is invalid: {exc}") from exc
