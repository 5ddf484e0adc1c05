"""Parameter checks shared by every public entry point.

One message template for every bad parameter (after scikit-learn's):
``The 'rank' parameter of fit_cp_als must be an int in [1, inf). Got 0 instead.``
"""

from __future__ import annotations

import functools
import inspect
import math
import numbers
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import InvalidParameterError

__all__ = [
    "MAX_EXHAUSTIVE",
    "MAX_ITER",
    "MAX_RANK",
    "MAX_RESTARTS",
    "NONE",
    "PATH",
    "PROB_TOL",
    "SEED",
    "SHAPE",
    "Checked",
    "Flag",
    "Instance",
    "Implements",
    "Int",
    "InvalidParameterError",
    "Options",
    "Real",
    "Seed",
    "approx",
    "as_array",
    "as_generator",
    "as_real",
    "check_memory",
    "check_param",
    "gib",
    "has_member",
    "shown",
    "user_stacklevel",
    "validate_params",
    "check_choice",
    "check_finite_array",
    "check_float",
    "check_index_rows",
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
    """Return ``value`` as an ``int`` after checking its type and range (inclusive bounds):
    `check_param` with `Int`, for checks that depend on other values (made in a body)."""
    return check_param(value, name, Int(low, high), func)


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
    """Return ``value`` as a finite ``float`` in the given interval: `check_param` with `Real`."""
    return check_param(value, name, Real(low, high, low_open, high_open), func)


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


def as_array(value: Any, name: str, func: str | None = None, dtype: Any = None) -> NDArray[Any]:
    """``np.asarray(value, dtype)``, with a ragged or unconvertible value refused naming the
    parameter (numpy's own message names neither)."""
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        what = "an array" if dtype is None else f"an array of {np.dtype(dtype).name}"
        reason = "ragged nested sequences" if "inhomogeneous" in str(exc) else str(exc)
        raise InvalidParameterError(
            f"The {name!r} parameter{_where(func)} must be {what}. Got {_shown(value)} "
            f"instead ({reason})."
        ) from None


def as_real(value: Any, name: str, func: str | None = None) -> NDArray[np.float64]:
    """The value as a float array; complex, string, object and ragged values are refused
    naming the parameter (``np.asarray(value, dtype=float)`` would drop imaginary parts with
    a warning and parse numeric strings)."""
    arr = as_array(value, name, func)
    if arr.dtype.kind not in "biuf":
        raise InvalidParameterError(
            f"The {name!r} parameter{_where(func)} must be real numbers. Got "
            f"{_shown(value)} instead."
        )
    return arr.astype(float, copy=False)


def check_index_rows(
    rows: ArrayLike,
    shape: Sequence[int],
    name: str,
    func: str | None = None,
    *,
    min_rows: int = 0,
) -> NDArray[np.int64]:
    """``rows`` as an int64 (m, len(shape)) array of indices inside ``shape``, the one check
    of every coordinate array (observed entries, joint actions, tensor indices).

    One flat row of len(shape) indices, or an empty list, is read as (m, len(shape)). A
    non-integer dtype, a wrong shape, fewer than ``min_rows`` rows or an index outside
    ``shape`` raise `InvalidParameterError` (a ValueError and a TypeError) naming ``name``.
    """
    where = f"The {name!r} parameter{_where(func)}"
    shape = tuple(int(s) for s in shape)
    n = len(shape)
    idx = as_array(rows, name, func)
    if idx.size == 0 or (idx.ndim == 1 and idx.size == n):
        idx = idx.reshape(-1, n) if n else idx
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise InvalidParameterError(f"{where} must hold integers. Got dtype {idx.dtype} instead.")
    if idx.ndim != 2 or idx.shape[1] != n:
        raise InvalidParameterError(
            f"{where} must be an integer array of shape (m, {n}) for the shape {shape}. "
            f"Got shape {idx.shape} instead."
        )
    if idx.shape[0] < min_rows:
        raise InvalidParameterError(
            f"{where} must hold at least {min_rows} row(s); {name!r} is empty."
        )
    if idx.size and (idx.min() < 0 or np.any(idx.max(axis=0) >= np.asarray(shape))):
        raise InvalidParameterError(
            f"{where} must lie inside the shape {shape}: column i in [0, shape[i] - 1]. "
            f"Got values in [{idx.min()}, {idx.max()}] instead."
        )
    return idx.astype(np.int64, copy=False)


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
    if np.dtype(dtype).kind == "f":  # complex parts, strings and ragged lists refused
        value = as_real(value, name, func)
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


_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__)) + os.sep


def user_stacklevel() -> int:
    """The ``stacklevel`` for a ``warnings.warn`` called right after this: the first frame
    outside the package, so a warning points at the user's line however deep the package's
    own calls (and `validate_params`'s wrappers) nest."""
    frame = sys._getframe(1)  # the function about to warn: stacklevel 1
    level = 1
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE_DIR):
        frame = frame.f_back  # type: ignore[assignment]
        level += 1
    return level


def approx(x: float) -> str:
    """``x`` to 3 significant digits, also for an int too large for a float."""
    if x < 1e300:
        return f"{x:.3g}"
    return f"about 1e{math.floor(math.log10(x))}"


def gib(n_bytes: float) -> str:
    """A byte count in GiB (3 significant digits), also for an int too large for a float."""
    return approx(n_bytes / 2**30 if n_bytes < 2**1000 else int(n_bytes) >> 30)


def physical_memory() -> int | None:
    """Bytes of physical memory, or None where the platform does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(n_bytes: float, what: str, func: str) -> None:
    """Refuse, before allocating, work whose arrays alone would not fit in this machine's
    physical memory, saying how much they need."""
    total = physical_memory()
    if total is not None and n_bytes > total:
        raise ValueError(
            f"{func}: {what} need about {gib(n_bytes)} GiB; this machine has {gib(total)} GiB."
        )


def as_generator(seed: int | np.random.Generator | None, name: str = "rng") -> np.random.Generator:
    """``int | Generator | None`` (checked as `SEED`) as a ``numpy.random.Generator``."""
    value = check_param(seed, name, SEED, None)
    return value if isinstance(value, np.random.Generator) else np.random.default_rng(value)


# --- Parameter constraints declared as data (after scikit-learn's `_parameter_constraints`) ---
#
# A public function states what each parameter accepts next to its signature:
#
#     @validate_params(n_agents=Int(1), gamma=Real(0.0, 1.0, high_open=True),
#                      structure=Options(GENERATOR_STRUCTURES), rng=SEED,
#                      policy=Checked("an (|S|, n, |U|) array, checked with the model"))
#     def f(n_agents, gamma, structure, rng, policy): ...
#
# and one validator checks them before the body runs, with the one message template above
# (function, parameter, what is allowed, what was given), and passes the converted values on
# (an int-like numpy scalar becomes an int). Checks that relate parameters to each other or to
# sizes (memory estimates before allocation) stay in the body, next to the work they guard.
# The declarations are kept on the function as ``__parameter_constraints__`` so tests (and
# readers) can see them; every parameter of a decorated function must be declared.


class _Rejected(Exception):
    """A constraint's refusal of a value (the validator then tries the next one)."""


@dataclass(frozen=True)
class Int:
    """An int (not a bool) in [low, high]; None bounds are open-ended."""

    low: int | None = None
    high: int | None = None

    def describe(self) -> str:
        lo = "-inf" if self.low is None else str(self.low)
        hi = "inf)" if self.high is None else f"{self.high}]"
        return f"an int in [{lo}, {hi}" if self.low is not None else f"an int in (-inf, {hi}"

    def convert(self, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _Rejected()
        v = int(value)
        if (self.low is not None and v < self.low) or (self.high is not None and v > self.high):
            raise _Rejected()
        return v


@dataclass(frozen=True)
class Real:
    """A finite real number (not a bool) in the interval; the result is a float."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def describe(self) -> str:
        left = "(" if (self.low_open or self.low is None) else "["
        right = ")" if (self.high_open or self.high is None) else "]"
        lo = "-inf" if self.low is None else repr(self.low)
        hi = "inf" if self.high is None else repr(self.high)
        return f"a finite float in {left}{lo}, {hi}{right}"

    def convert(self, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _Rejected()
        try:
            v = float(value)
        except OverflowError:  # an int beyond the float range
            raise _Rejected() from None
        bad = not math.isfinite(v)
        if self.low is not None:
            bad |= v <= self.low if self.low_open else v < self.low
        if self.high is not None:
            bad |= v >= self.high if self.high_open else v > self.high
        if bad:
            raise _Rejected()
        return v


@dataclass(frozen=True)
class Options:
    """One of the given strings."""

    choices: tuple[str, ...]

    def describe(self) -> str:
        return "one of " + ", ".join(repr(c) for c in self.choices)

    def convert(self, value: Any) -> str:
        if not isinstance(value, str):
            raise _Rejected()
        if value not in self.choices:
            raise _Rejected()
        return value


@dataclass(frozen=True)
class Flag:
    """A bool (numpy's included); ints are refused, so a swapped argument is caught."""

    def describe(self) -> str:
        return "a bool"

    def convert(self, value: Any) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise _Rejected()
        return bool(value)


@dataclass(frozen=True)
class Seed:
    """A seed for `as_generator`: a non-negative int, a numpy Generator or None (passed on
    unchanged, so the body's stream is the caller's)."""

    def describe(self) -> str:
        return "a non-negative int, a numpy.random.Generator or None"

    def convert(self, value: Any) -> Any:
        if value is None or isinstance(value, np.random.Generator):
            return value
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _Rejected()
        if value < 0:
            raise _Rejected()
        return int(value)


@dataclass(frozen=True)
class Shape:
    """A tensor shape: a non-empty sequence of ints >= 1 (converted to a tuple)."""

    def describe(self) -> str:
        return "a non-empty sequence of ints >= 1 (a tensor shape)"

    def convert(self, value: Any) -> tuple[int, ...]:
        if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
            raise _Rejected()
        if np.ndim(value) != 1 or len(value) == 0:
            raise _Rejected()
        out = []
        for v in value:
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral) or v < 1:
                raise _Rejected()
            out.append(int(v))
        return tuple(out)


@dataclass(frozen=True)
class Null:
    """None."""

    def describe(self) -> str:
        return "None"

    def convert(self, value: Any) -> None:
        if value is not None:
            raise _Rejected()
        return None


@dataclass(frozen=True)
class Instance:
    """An instance of ``cls`` (described as ``what``)."""

    cls: type | tuple[type, ...]
    what: str

    def describe(self) -> str:
        return self.what

    def convert(self, value: Any) -> Any:
        if not isinstance(value, self.cls):
            raise _Rejected()
        return value


def has_member(obj: Any, name: str) -> bool:
    """Whether ``obj`` has the attribute, without evaluating a property (a tabular model's
    ``rewards`` is its CP form, built on first access)."""
    if name in getattr(obj, "__dict__", {}) or hasattr(type(obj), name):
        return True
    return hasattr(obj, name)  # a dynamic attribute (no class attribute to evaluate)


@dataclass(frozen=True)
class Implements:
    """An object with every member of the runtime protocol ``protocol``, looked up without
    evaluating properties (``isinstance`` with a runtime protocol calls each property: a
    tabular model's CP form would be built just to check the argument)."""

    protocol: type
    what: str

    def describe(self) -> str:
        return self.what

    def convert(self, value: Any) -> Any:
        members = {*vars(self.protocol).get("__annotations__", {}), *vars(self.protocol)}
        if not all(has_member(value, m) for m in members if not m.startswith("_")):
            raise _Rejected()
        return value


@dataclass(frozen=True)
class Checked:
    """A parameter the body checks itself (arrays against the model's sizes, models, files):
    declared, with what it must be, but not checked here."""

    what: str

    def describe(self) -> str:
        return self.what

    def convert(self, value: Any) -> Any:
        return value


Constraint = Int | Real | Options | Flag | Seed | Shape | Null | Instance | Implements | Checked

#: the usual seed parameter
SEED = Seed()
#: Upper bounds on counts that only cost time (iterations, restarts) or grow cubic work
#: (ranks): far above any useful value, and far below a hang.
MAX_ITER = 10**6
MAX_RESTARTS = 10**4
MAX_RANK = 1000
#: Exhaustive searches and dense references: entries evaluated one chunk at a time, so memory
#: stays small, but 10^10 of them already take minutes.
MAX_EXHAUSTIVE = 10**10
#: None
NONE = Null()
#: a tensor shape
SHAPE = Shape()
#: a file path
PATH = Instance((str, os.PathLike), "a path (str or os.PathLike)")


def _any_of(constraints: tuple[Constraint, ...]) -> str:
    described = [c.describe() for c in constraints]
    return (
        described[0] if len(described) == 1 else ", ".join(described[:-1]) + " or " + described[-1]
    )


def _shown(value: Any) -> str:
    """How a rejected value is quoted: scalars and short strings as they are, anything
    else by its type (a dataset's repr would bury the message)."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        digits = len(str(abs(int(value))))
        if digits > 24:
            return f"an int of {digits} digits"
    if value is None or isinstance(value, (bool, numbers.Number, np.generic)):
        return repr(value)
    if isinstance(value, (str, bytes)):
        text = repr(value)
        return text if len(text) <= 80 else text[:77] + "..."
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    return f"a {type(value).__name__}"


#: How error messages quote a value (public name for the other modules).
shown = _shown


def check_param(
    value: Any, name: str, allowed: Constraint | tuple[Constraint, ...], func: str | None
) -> Any:
    """Check one value against its declared constraint(s); the first that accepts converts it."""
    options = allowed if isinstance(allowed, tuple) else (allowed,)
    for c in options:
        try:
            return c.convert(value)
        except _Rejected:
            pass
    raise InvalidParameterError(
        f"The {name!r} parameter{_where(func)} must be {_any_of(options)}. "
        f"Got {_shown(value)} instead."
    )


F = TypeVar("F", bound=Callable[..., Any])


def validate_params(**constraints: Constraint | tuple[Constraint, ...]) -> Callable[[F], F]:
    """Declare every parameter's constraints on a public function; checked on each call."""

    def decorate(fn: F) -> F:
        sig = inspect.signature(fn)
        params = [p for p in sig.parameters if p not in ("self", "cls")]
        missing = sorted(set(params) - set(constraints))
        unknown = sorted(set(constraints) - set(params))
        if missing or unknown:  # a programming error in the package, caught at import
            raise AssertionError(
                f"validate_params on {fn.__qualname__}: undeclared {missing}, unknown {unknown}"
            )
        func = fn.__name__

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            try:
                bound = sig.bind(*args, **kwargs)
            except TypeError as exc:
                raise TypeError(f"{func}: {exc}") from None
            for name, value in bound.arguments.items():
                if name in constraints:
                    bound.arguments[name] = check_param(value, name, constraints[name], func)
            return fn(*bound.args, **bound.kwargs)

        wrapper.__parameter_constraints__ = dict(constraints)  # type: ignore[attr-defined]
        return wrapper  # type: ignore[return-value]

    return decorate
