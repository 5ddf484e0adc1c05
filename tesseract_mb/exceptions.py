"""Every error and warning class of the package, in one low module.

Any stage can raise or warn with them without importing another stage (the planner does not
import an estimator to reach `ConvergenceWarning`). Each is also importable from the module
that raises it, where it was first defined.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "ConvergenceWarning",
    "DenseSizeError",
    "InsufficientDataWarning",
    "InvalidParameterError",
    "NonPositiveRowSumError",
    "SuspectFitWarning",
    "SweepRunError",
    "TransitionFileError",
]


# ---------------------------------------------------------------------- errors
class InvalidParameterError(ValueError, TypeError):
    """A parameter outside its declared constraints (both a ValueError and a TypeError, as
    scikit-learn's: a wrong type and a wrong value are one mistake, the caller's)."""


class DenseSizeError(ValueError):
    """Raised when an operation would allocate a dense array above the size limit."""


class TransitionFileError(ValueError):
    """Bad input in a transitions file.

    The message names the file, the data row (1-based: the first row after the header is
    row 1; for CSV also the line of the file), the column and what is allowed.

    Attributes
    ----------
    path : str
        The file.
    row : int or None
        1-based data row, where one applies.
    column : str or None
        The column as the file names it, where one applies.
    line : int or None
        For CSV, the line of the file where the row starts (the header is line 1).
    """

    def __init__(
        self,
        message: str,
        *,
        path: str,
        row: int | None = None,
        column: str | None = None,
        line: int | None = None,
    ) -> None:
        super().__init__(message)
        self.path = path
        self.row = row
        self.column = column
        self.line = line

    def __reduce__(self) -> tuple[Any, ...]:
        # Keyword-only fields: pickling (process pools) must rebuild them explicitly.
        return (_rebuild_error, (str(self), self.path, self.row, self.column, self.line))


def _rebuild_error(
    message: str, path: str, row: int | None, column: str | None, line: int | None
) -> TransitionFileError:
    return TransitionFileError(message, path=path, row=row, column=column, line=line)


class NonPositiveRowSumError(ValueError):
    """A row of P-hat sums to zero or less, so Lemma 1's f = 1 / sum is undefined.

    Lemma 1 puts every row sum within eps |S| of one, so this can only happen when
    eps |S| >= 1, where the lemma says nothing.
    """


class SweepRunError(RuntimeError):
    """A run of a sweep raised; the original exception is ``__cause__``.

    Attributes
    ----------
    config : dict
        The configuration of the run.
    replicate : int
        Its replicate index.
    seed : int
        The seed it was called with.
    """

    def __init__(self, message: str, config: dict[str, Any], replicate: int, seed: int) -> None:
        super().__init__(message)
        self.config = config
        self.replicate = replicate
        self.seed = seed


# ---------------------------------------------------------------------- warnings
class ConvergenceWarning(UserWarning):
    """An iterative fit stopped at ``max_iter`` before meeting its tolerance."""


class InsufficientDataWarning(UserWarning):
    """A state has too few samples for the requested fit; a documented fallback was used."""


class SuspectFitWarning(UserWarning):
    """A completion fit matches the entries it saw far better than held-out ones."""
