"""The ``tesseract-mb`` command line: generate, sample, estimate, fit, plan, import, run, check,
experiment.

stdout carries only the result (a table, or JSON with ``--json`` recording the seed, the full
config and the package version); progress bars go to stderr and stay quiet when stderr is not
a terminal or with ``--quiet``. Bad input gives a one-line error and exit status 2, never a
traceback.
"""

from __future__ import annotations

from ._main import EXIT_CODES_HELP as EXIT_CODES_HELP
from ._main import EXIT_FAILED as EXIT_FAILED
from ._main import EXIT_INTERRUPTED as EXIT_INTERRUPTED
from ._main import EXIT_MEMORY as EXIT_MEMORY
from ._main import EXIT_OK as EXIT_OK
from ._main import EXIT_OVERFLOW as EXIT_OVERFLOW
from ._main import EXIT_USAGE as EXIT_USAGE
from ._main import _build_parser as _build_parser
from ._main import main
from ._shared import DEFAULT_FIT_RANK as DEFAULT_FIT_RANK
from ._shared import POLICY_FORMAT as POLICY_FORMAT
from ._shared import PROG as PROG
from ._shared import _fit_stream as _fit_stream
from ._shared import _report_stream as _report_stream
from ._shared import _streams as _streams
from ._types import MAX_INT_OPTION as MAX_INT_OPTION
from ._types import METHODS as METHODS

__all__ = ["main"]
