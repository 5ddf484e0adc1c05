"""Fitted models on disk: one versioned ``.npz`` per model, never a pickle.

`save_model` writes any estimator's model (`CPModel`, `TabularModel`, `SquareDealModel`)
with its metadata (method, ranks, number of samples, seed, package version, and any extra
JSON-serialisable fields); `load_model` reads it back, validating every array, and also
reads the toolkit's MMDP files (so a planner can take either). `read_model_metadata` gives
the metadata alone.

Layout: the format tag ``tesseract-mb/model`` and `MODEL_FORMAT_VERSION`, a ``kind``
("cp", "tabular", "square-deal"), scalars ``n_states``, ``gamma`` (NaN: none) and
``action_counts``, the metadata as a JSON string (parsed with `json`, never evaluated), and
per-state arrays named ``reward_{s}_...`` / ``transition_{s}_...``. A file written by another
format version, a truncated file or a foreign one is refused with a clear error.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._io import atomic_write, open_npz, package_version
from .._validation import NONE, Instance, Int, validate_params
from ..cp import CPTensor, as_cp, cp_shape
from ..mmdp import MMDP_FORMAT, load_mmdp
from ..protocols import Model
from ..sparse import SparseTensor
from .convex import ConvexFit, SlicedEstimate, SquareDealModel, unfolding_shape
from .model import CPModel, ModelDiagnostics
from .tabular import TabularModel

__all__ = [
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "load_model",
    "read_model_metadata",
    "save_model",
]

MODEL_FORMAT = "tesseract-mb/model"
MODEL_FORMAT_VERSION = 1

_DIAG_FIELDS = tuple(ModelDiagnostics.__dataclass_fields__)
_CONVEX_SCALARS = (
    "split",
    "rank",
    "rank_rtol",
    "solver",
    "backend",
    "lam",
    "n_iter",
    "converged",
    "status",
    "objective",
)


_PATH = Instance((str, os.PathLike), "a str or path-like")


# ---------------------------------------------------------------------- writing
def _put_cp(arrays: dict[str, Any], prefix: str, cp: CPTensor) -> None:
    arrays[f"{prefix}_weights"] = np.asarray(cp.weights, dtype=float)
    for i, f in enumerate(cp.factors):
        arrays[f"{prefix}_factor_{i}"] = np.asarray(f, dtype=float)


def _put_sparse(arrays: dict[str, Any], prefix: str, t: SparseTensor) -> None:
    arrays[f"{prefix}_coords"] = t.coords
    arrays[f"{prefix}_values"] = t.values
    arrays[f"{prefix}_fill"] = t.fill


def _put_convex(arrays: dict[str, Any], prefix: str, fit: ConvexFit) -> None:
    arrays[f"{prefix}_matrix"] = fit.matrix
    arrays[f"{prefix}_shape"] = np.asarray(fit.shape, dtype=np.int64)
    arrays[f"{prefix}_singular_values"] = fit.singular_values
    for name in _CONVEX_SCALARS:
        value = getattr(fit, name)
        arrays[f"{prefix}_{name}"] = np.array(math.nan if value is None else value)


def _model_arrays(model: Model) -> tuple[str, dict[str, Any]]:
    arrays: dict[str, Any] = {}
    if isinstance(model, CPModel):
        for s in range(model.n_states):
            _put_cp(arrays, f"reward_{s}", model.rewards[s])
            _put_cp(arrays, f"transition_{s}", model.transitions[s])
        for name in _DIAG_FIELDS:
            arrays[f"diag_{name}"] = np.asarray(getattr(model.diagnostics, name))
        return "cp", arrays
    if isinstance(model, TabularModel):
        for s in range(model.n_states):
            _put_sparse(arrays, f"reward_{s}", model.reward_tables[s])
            _put_sparse(arrays, f"transition_{s}", model.transition_tables[s])
            arrays[f"counts_{s}"] = model.counts[s]
        arrays["state_counts"] = model.state_counts
        return "tabular", arrays
    if isinstance(model, SquareDealModel):
        for s in range(model.n_states):
            _put_convex(arrays, f"reward_{s}", model.reward_fits[s])
            for sn, fit in enumerate(model.transition_fits[s].slices):
                _put_convex(arrays, f"transition_{s}_{sn}", fit)
        return "square-deal", arrays
    raise TypeError(
        "The 'model' parameter of save_model must be a fitted model (CPModel, TabularModel or "
        f"SquareDealModel); save an MMDP with save_mmdp. Got {type(model).__name__}."
    )


@validate_params(
    model=Instance(
        (CPModel, TabularModel, SquareDealModel),
        "a fitted model (CPModel, TabularModel or SquareDealModel; save an MMDP with save_mmdp)",
    ),
    path=_PATH,
    n_samples=(Int(0), NONE),
    seed=(Int(0), NONE),
    metadata=(Instance(Mapping, "a mapping of str to JSON-serialisable values"), NONE),
)
def save_model(
    model: Model,
    path: str | Path,
    *,
    n_samples: int | None = None,
    seed: int | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Save a fitted model to one ``.npz`` (a temporary file, then renamed into place).

    Parameters
    ----------
    model : CPModel, TabularModel or SquareDealModel
    path : path
    n_samples : int, optional
        Transitions it was fitted on (recorded in the metadata).
    seed : int, optional
        The seed of the fit (recorded).
    metadata : mapping, optional
        Further JSON-serialisable fields (options, data file, held-out metrics...).

    Returns
    -------
    Path

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy, fit_tabular
    >>> m = generate_mmdp(2, 3, 2, rng=0)
    >>> tab = fit_tabular(sample_transitions(m, uniform_policy(2, 2, 3), 200, rng=1))
    >>> p = save_model(tab, pathlib.Path(tempfile.mkdtemp()) / "tab.npz", n_samples=200)
    >>> load_model(p).method, read_model_metadata(p)["n_samples"]
    ('tabular', 200)
    """
    f = "save_model"
    bad_keys = [k for k in (metadata or {}) if not isinstance(k, str)]
    if bad_keys:  # JSON would turn them into strings: the file would not give them back
        raise TypeError(
            f"The 'metadata' parameter of {f} must be a mapping of str to JSON-serialisable "
            f"values. Got the key {bad_keys[0]!r} instead."
        )
    kind, arrays = _model_arrays(model)
    meta = {
        "method": getattr(model, "method", kind),
        "reward_rank": getattr(model, "reward_rank", None),
        "transition_rank": getattr(model, "transition_rank", None),
        "n_samples": n_samples,
        "seed": seed,
        "package_version": package_version(),
        **dict(metadata or {}),
    }
    try:
        text = json.dumps(meta, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"The 'metadata' parameter of {f} must be a mapping of str to JSON-serialisable "
            f"values: {exc}."
        ) from exc
    arrays.update(
        format=np.array(MODEL_FORMAT),
        format_version=np.array(MODEL_FORMAT_VERSION),
        kind=np.array(kind),
        n_states=np.array(model.n_states),
        action_counts=np.asarray(model.action_shape, dtype=np.int64),
        gamma=np.array(math.nan if model.gamma is None else float(model.gamma)),
        metadata=np.array(text),
    )
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


# ---------------------------------------------------------------------- reading
class _Reader:
    """Typed access to the arrays of one model file, every error naming the file."""

    def __init__(self, path: Path, data: dict[str, NDArray[Any]]) -> None:
        self.path = path
        self.data = data

    def fail(self, what: str) -> ValueError:
        return ValueError(f"Model file {str(self.path)!r} is invalid: {what}")

    def array(
        self, key: str, kind: str = "f", ndim: int | None = None, *, finite: bool = True
    ) -> NDArray[Any]:
        """The field ``key``: "f" (real numbers), "i" (integers) or "U" (text)."""
        if key not in self.data:
            raise self.fail(f"the field {key!r} is missing (truncated or foreign file?).")
        a = self.data[key]
        if a.dtype.kind not in {"f": "fiu", "i": "iu", "U": "U"}[kind]:
            raise self.fail(f"the field {key!r} has dtype {a.dtype}.")
        if ndim is not None and a.ndim != ndim:
            raise self.fail(f"the field {key!r} must be {ndim}-d; it has shape {a.shape}.")
        if finite and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise self.fail(f"the field {key!r} contains NaN or infinity.")
        return a

    def scalar(self, key: str, kind: str, *, finite: bool = True) -> Any:
        return self.array(key, kind, ndim=0, finite=finite).item()

    def cp(self, prefix: str, order: int) -> CPTensor:
        w = self.array(f"{prefix}_weights", ndim=1)
        factors = [self.array(f"{prefix}_factor_{i}", ndim=2) for i in range(order)]
        try:
            cp = CPTensor((w.astype(float), [f.astype(float) for f in factors]))
            return as_cp(cp, name=prefix)
        except (TypeError, ValueError) as exc:
            raise self.fail(str(exc)) from exc

    def sparse(self, prefix: str, shape: tuple[int, ...], trailing: bool) -> SparseTensor:
        try:
            return SparseTensor(
                shape,
                self.array(f"{prefix}_coords", "i", ndim=2),
                self.array(f"{prefix}_values", ndim=2),
                self.array(f"{prefix}_fill", ndim=1),
                trailing=trailing,
            )
        except (TypeError, ValueError) as exc:
            raise self.fail(f"{prefix}: {exc}") from exc

    def convex(self, prefix: str, shape: tuple[int, ...]) -> ConvexFit:
        got = tuple(int(x) for x in self.array(f"{prefix}_shape", "i", ndim=1))
        if got != shape:
            raise self.fail(f"{prefix} has shape {got}; the model's joint actions are {shape}.")
        matrix = self.array(f"{prefix}_matrix", ndim=2).astype(float)
        found = {name: self.data.get(f"{prefix}_{name}") for name in _CONVEX_SCALARS}
        missing = [k for k, v in found.items() if v is None or v.shape != ()]
        if missing:
            raise self.fail(f"{prefix} is missing the scalars {missing}.")
        scalars = {k: v for k, v in found.items() if v is not None}  # lam NaN: noise-free
        split = int(scalars["split"].item())
        if not 0 < split < len(shape) or matrix.shape != unfolding_shape(shape, split):
            raise self.fail(f"{prefix} has an unfolding of shape {matrix.shape} at split {split}.")
        lam = float(scalars["lam"].item())
        return ConvexFit(
            matrix=matrix,
            shape=shape,
            split=split,
            singular_values=self.array(f"{prefix}_singular_values", ndim=1).astype(float),
            rank=int(scalars["rank"].item()),
            rank_rtol=float(scalars["rank_rtol"].item()),
            solver=str(scalars["solver"].item()),
            backend=str(scalars["backend"].item()),
            lam=None if math.isnan(lam) else lam,
            n_iter=int(scalars["n_iter"].item()),
            converged=bool(scalars["converged"].item()),
            status=str(scalars["status"].item()),
            objective=float(scalars["objective"].item()),
        )


def _read(path: str | Path) -> tuple[_Reader, dict[str, Any]]:
    p = Path(path)
    data = open_npz(p, MODEL_FORMAT, MODEL_FORMAT_VERSION, "model")
    rd = _Reader(p, data)
    try:
        meta = json.loads(rd.scalar("metadata", "U"))
    except json.JSONDecodeError as exc:
        raise rd.fail(f"its metadata is not JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise rd.fail("its metadata is not a JSON object.")
    return rd, meta


@validate_params(path=_PATH)
def read_model_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata saved with a model (method, ranks, n_samples, seed, package version...)."""
    return _read(path)[1]


def _is_mmdp_file(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            tag = z["format"] if "format" in z.files else None
            return tag is not None and tag.shape == () and str(tag) == MMDP_FORMAT
    except Exception:  # unreadable: open_npz below says so clearly
        return False


@validate_params(path=_PATH)
def load_model(path: str | Path) -> Model:
    """Load a fitted model saved by `save_model`, or an MMDP saved by `save_mmdp`.

    Raises
    ------
    ValueError
        For a missing, foreign, truncated or corrupt file, or one from another format
        version; the message names the file and the problem.
    """
    p = Path(path)
    if p.is_file() and _is_mmdp_file(p):
        return load_mmdp(p)
    rd, meta = _read(p)
    kind = rd.scalar("kind", "U")
    ns = int(rd.scalar("n_states", "i"))
    shape = tuple(int(u) for u in rd.array("action_counts", "i", ndim=1))
    gamma_v = float(rd.scalar("gamma", "f", finite=False))
    gamma = None if math.isnan(gamma_v) else gamma_v
    if ns < 1 or not shape or min(shape) < 1:
        raise rd.fail(f"n_states {ns} and action_counts {shape} must be positive.")
    if gamma is not None and not 0.0 <= gamma < 1.0:
        raise rd.fail(f"gamma {gamma} is outside [0, 1).")
    method = str(meta.get("method", kind))
    if kind == "cp":
        return _load_cp(rd, meta, ns, shape, gamma, method)
    if kind == "tabular":
        rewards = tuple(rd.sparse(f"reward_{s}", shape, False) for s in range(ns))
        transitions = tuple(rd.sparse(f"transition_{s}", shape, True) for s in range(ns))
        counts = tuple(rd.array(f"counts_{s}", "i", ndim=1) for s in range(ns))
        for s in range(ns):
            if transitions[s].fill.shape[0] != ns or counts[s].shape[0] != rewards[s].nnz:
                raise rd.fail(f"the tables of state {s} do not match {ns} states.")
            if counts[s].size and counts[s].min() < 1:
                raise rd.fail(f"the visit counts of state {s} must be positive.")
        state_counts = rd.array("state_counts", "i", ndim=1)
        if state_counts.shape != (ns,) or (state_counts < 0).any():
            raise rd.fail(f"'state_counts' must be {ns} non-negative counts.")
        return TabularModel(
            rewards, transitions, counts, state_counts.astype(np.int64), gamma=gamma
        )
    if kind == "square-deal":
        fits = tuple(rd.convex(f"reward_{s}", shape) for s in range(ns))
        slices = tuple(
            SlicedEstimate(tuple(rd.convex(f"transition_{s}_{sn}", shape) for sn in range(ns)))
            for s in range(ns)
        )
        return SquareDealModel(fits, slices, gamma=gamma)
    raise rd.fail(f"unknown model kind {kind!r} (this version reads cp, tabular, square-deal).")


def _load_cp(
    rd: _Reader,
    meta: dict[str, Any],
    ns: int,
    shape: tuple[int, ...],
    gamma: float | None,
    method: str,
) -> CPModel:
    n = len(shape)
    rewards = tuple(rd.cp(f"reward_{s}", n) for s in range(ns))
    transitions = tuple(rd.cp(f"transition_{s}", n + 1) for s in range(ns))
    for s in range(ns):
        if cp_shape(rewards[s]) != shape or cp_shape(transitions[s]) != (*shape, ns):
            raise rd.fail(
                f"R({s}) has shape {cp_shape(rewards[s])} and P({s}) "
                f"{cp_shape(transitions[s])}; expected {shape} and {(*shape, ns)}."
            )
    diag: dict[str, Any] = {}
    for name in _DIAG_FIELDS:
        a = rd.array(f"diag_{name}", "f", finite=False)  # ridges may be inf / NaN
        listed = name in ("unvisited", "fallback_states")
        diag[name] = tuple(int(x) for x in a.ravel()) if listed else a
    try:
        diagnostics = ModelDiagnostics(**diag)
    except (TypeError, ValueError) as exc:
        raise rd.fail(f"diagnostics: {exc}") from exc
    k1, k2 = meta.get("reward_rank"), meta.get("transition_rank")
    if not (isinstance(k1, int) and isinstance(k2, int) and k1 >= 1 and k2 >= 1):
        raise rd.fail(f"a CP model needs integer ranks in its metadata; got {[k1, k2]}.")
    return CPModel(rewards, transitions, method, k1, k2, diagnostics, gamma=gamma)
