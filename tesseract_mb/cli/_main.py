"""``main``: the top-level parser, the commands in order, errors as exit statuses."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from .. import __version__
from ..exceptions import SweepRunError
from . import check, estimate, experiment, fit, generate, imports, plan, run, sample
from ._shared import PROG
from ._types import _Parser

#: Exit statuses of `main` (also in ``--help`` and docs/cli.md).
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_MEMORY, EXIT_OVERFLOW, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130
EXIT_CODES_HELP = """exit status:
  0    success
  1    a run failed (a sweep's run, a theory check's violation)
  2    bad input: the one-line message names the parameter and what is allowed
  3    out of memory: the input asks for arrays larger than this machine holds
  4    numeric overflow: a number too large for the computation
  130  interrupted (Ctrl-C)
--debug (before the command) shows the traceback instead of the one-line message."""


def _build_parser() -> _Parser:
    parser = _Parser(
        prog=PROG,
        description="Model-based multi-agent RL with low-rank tensors (model-based Tesseract).",
        epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the Python traceback of an error instead of its one-line message",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    generate.add_parser(sub)
    sample.add_parser(sub)
    estimate.add_parser(sub)
    fit.add_parser(sub)
    plan.add_parser(sub)
    imports.add_parser(sub)
    run.add_parser(sub)
    check.add_parser(sub)
    experiment.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tesseract-mb`` console script; returns the exit status.

    Errors print one line (``tesseract-mb COMMAND: error: ...``) and return the statuses
    of `EXIT_CODES_HELP`; with ``--debug`` they propagate with their traceback.
    """
    parser = _build_parser()
    tokens = sys.argv[1:] if argv is None else list(argv)
    for tok in tokens:
        # argparse drops a value "--" given as --option=-- and keeps the default silently
        if isinstance(tok, str) and tok.startswith("--") and tok.endswith("=--"):
            parser.error(f"argument {tok[:-3]}: expected a value, got '--'")
    args = parser.parse_args(argv)
    if args.debug:
        return int(args.func(args))
    try:
        return int(args.func(args))
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except SweepRunError as exc:  # a run of a sweep failed: say which, without a traceback
        print(f"{PROG} {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_FAILED
    except (ValueError, TypeError, OSError) as exc:
        print(f"{PROG} {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as exc:  # a size no guard caught: one line, not a traceback
        print(
            f"{PROG} {args.command}: error: out of memory ({' '.join(str(exc).split())}); "
            "the input asks for arrays larger than this machine holds.",
            file=sys.stderr,
        )
        return EXIT_MEMORY
    except OverflowError as exc:  # e.g. an int too large for a C integer
        print(
            f"{PROG} {args.command}: error: numeric overflow ({' '.join(str(exc).split())}); "
            "a number given is too large for the computation.",
            file=sys.stderr,
        )
        return EXIT_OVERFLOW
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
