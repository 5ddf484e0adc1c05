"""argparse value types: bounded numbers, ranks, action counts, methods; one-line errors."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any, NoReturn

from ..estimators.registry import Option, estimator_names

#: Every registered estimator (`tesseract_mb.estimators.registry`), in registry order.
METHODS: tuple[str, ...] = estimator_names()


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as a single line (no usage dump, no traceback)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


#: The largest integer any option takes: numpy's int64 holds it, and no size, count or
#: seed of this toolkit comes near it (larger values overflowed deep inside, unnamed).
MAX_INT_OPTION = 2**62


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an int >= {low}, got {text!r}")
        if value > MAX_INT_OPTION:
            raise argparse.ArgumentTypeError(
                f"must be an int in [{low}, 2^62], got {text!r} (far beyond any size this "
                "toolkit can use)"
            )
        return value

    return parse


def _rank_or_auto(text: str) -> int | str:
    """A CP rank (int >= 1) or "auto" (chosen from data)."""
    if text == "auto":
        return text
    try:
        return _int_at_least(1)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be an int >= 1 or 'auto', got {text!r}") from None


def _float_in(low: float, high: float, *, high_open: bool = False) -> Callable[[str], float]:
    right = ")" if high_open else "]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be a number in [{low}, {high}{right}, got {text!r}"
            ) from None
        bad = not math.isfinite(value) or value < low or value > high
        if bad or (high_open and value >= high):
            raise argparse.ArgumentTypeError(
                f"must be a number in [{low}, {high}{right}, got {text!r}"
            )
        return value

    return parse


def _action_counts(text: str) -> tuple[int, ...]:
    """``10`` or ``10,10,5``: one action count for every agent, or one per agent."""
    parts = [t.strip() for t in text.split(",")]
    try:
        counts = tuple(int(t) for t in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be an int >= 1 or comma-separated ints >= 1 (one per agent), got {text!r}"
        ) from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(
            f"must be an int >= 1 or comma-separated ints >= 1 (one per agent), got {text!r}"
        )
    return counts


def _option_type(opt: Option) -> Callable[[str], Any]:
    if opt.kind == "int":
        return _int_at_least(int(opt.low if opt.low is not None else 0))
    if opt.kind == "float":
        low = -math.inf if opt.low is None else opt.low
        high = math.inf if opt.high is None else opt.high
        return _float_in(low, high, high_open=opt.high_open)
    return str


def _int_in(low: int, high: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = _int_at_least(low)(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be an int in [{low}, {high}], got {text!r}")
        return value

    return parse


def _methods(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"must name at least one of {', '.join(METHODS)}")
    for name in names:
        if name not in METHODS:
            raise argparse.ArgumentTypeError(
                f"unknown method {name!r}; choose from {', '.join(METHODS)} (comma-separated)"
            )
    return names
