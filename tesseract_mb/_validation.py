"""Parameter checks shared by every public entry point.

One message template for every bad parameter (after scikit-learn's):
``The 'rank' parameter of fit_cp_als must be an int in [1, inf). Got 0 instead.``
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "PROB_TOL",
    "as_generator",
    "check_choice",
    "check_finite_array",
    "check_float",
    "check_int",
]


#: Tolerance of every probability check (non-negative, rows summing to one) on model data.
PROB_TOL = 1e-12


def _where(func: str | None) -> str:
    return f" of {func}" if func else ""


def check_int(
    value: Any,
    name: str,
    *,
    low: int | None = None,
    high: int | None = None,
    func: str | None = None,
) -> int:
    """Return ``value`` as an ``int`` after checking its type and range (inclusive bounds)."""
    lo = "-inf" if low is None else str(low)
    hi = "inf)" if high is None else f"{high}]"
    allowed = f"an int in [{lo}, {hi}" if low is not None else f"an int in (-inf, {hi}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(
            f"The {name!r} parameter{_where(func)} must be {allowed}. Got {value!r} instead."
        )
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(
            f"The {name!r} parameter{_where(func)} must be {allowed}. Got {value!r} instead."
        )
    return value


def check_float(
    value: Any,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    func: str | None = None,
) -> float:
    """Return ``value`` as a finite ``float`` in the given interval."""
    left = "(" if (low_open or low is None) else "["
    right = ")" if (high_open or high is None) else "]"
    lo = "-inf" if low is None else repr(low)
    hi = "inf" if high is None else repr(high)
    allowed = f"a finite float in {left}{lo}, {hi}{right}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(
            f"The {name!r} parameter{_where(func)} must be {allowed}. Got {value!r} instead."
        )
    value = float(value)
    bad = not np.isfinite(value)
    if low is not None:
        bad |= value <= low if low_open else value < low
    if high is not None:
        bad |= value >= high if high_open else value > high
    if bad:
        raise ValueError(
            f"The {name!r} parameter{_where(func)} must be {allowed}. Got {value!r} instead."
        )
    return value


def check_choice(
    value: Any, name: str, choices: tuple[str, ...], *, func: str | None = None
) -> str:
    """Check a string option against its allowed values (before any work is done)."""
    if not isinstance(value, str) or value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        raise ValueError(
            f"The {name!r} parameter{_where(func)} must be one of {allowed}. Got {value!r} instead."
        )
    return value


def check_finite_array(
    value: ArrayLike,
    name: str,
    *,
    ndim: int | None = None,
    shape: tuple[int | None, ...] | None = None,
    dtype: Any = float,
    func: str | None = None,
) -> NDArray[Any]:
    """Convert to an array of ``dtype`` and check dimensions, shape and finiteness."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(
            f"The {name!r} parameter{_where(func)} must be an array of {np.dtype(dtype).name}. "
            f"Got {type(value).__name__} instead."
        ) from exc
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(
            f"The {name!r} parameter{_where(func)} must be a {ndim}-d array. "
            f"Got an array of shape {arr.shape} instead."
        )
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            want is None or want == got for want, got in zip(shape, arr.shape, strict=False)
        )
        if not ok:
            want_s = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(
                f"The {name!r} parameter{_where(func)} must have shape {want_s}. "
                f"Got shape {arr.shape} instead."
            )
    if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        raise ValueError(
            f"The {name!r} parameter{_where(func)} must be finite; it contains NaN or infinity."
        )
    return arr


def as_generator(seed: int | np.random.Generator | None, name: str = "rng") -> np.random.Generator:
    """Normalise ``int | Generator | None`` into a ``numpy.random.Generator``."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None:
        return np.random.default_rng()
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise TypeError(
            f"The {name!r} parameter must be a non-negative int, a numpy.random.Generator or None. "
            f"Got {seed!r} instead."
        )
    return np.random.default_rng(int(seed))
