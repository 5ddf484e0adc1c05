"""Fuzzing the command line and the public API with bad input (issue 15, item 5).

Every case is a small valid command line or call with ONE option or parameter changed to a
value drawn by hypothesis: valid and invalid values, huge integers (10^20, 2^63), negative
numbers, 0, NaN, inf, empty and junk strings, missing files, directories, FIFOs, symlinks and
damaged model / data files. Each case runs in a forked child of a case server
(`fuzz_cases.Runner`) within ``FUZZ_TIMEOUT`` seconds (default 20) and ``FUZZ_MEMORY_MB``
MiB (default 3072) of address space, and must end in one of:

- success with finite output (and, for a clearly invalid value, that is a failure:
  "accepted");
- API: a TypeError or ValueError (DenseSizeError, TransitionFileError, ... are ValueErrors)
  whose message names the parameter changed;
- CLI (``main(argv)`` in process): a non-zero exit with one stderr line ``tesseract-mb
  [COMMAND]: error: ...`` naming the option changed, no traceback; exits 3 and 4 (out of
  memory, numeric overflow) are the documented lines for what no guard caught.

Profiles:

- CI (default): ``python -m pytest tests/test_fuzz.py -q``: a few hundred derandomized
  cases per run (the same every time);
- slow: ``python -m pytest -m slow tests/test_fuzz.py -p no:randomly`` runs >= 10^4 cases
  (``FUZZ_SLOW_CLI`` cases per command, ``FUZZ_SLOW_API`` per function). With
  ``FUZZ_REPORT=path.json`` every test merges its counts per class (and one reproducer per
  distinct failure) into that file; each test also prints its summary (``-s``).

A test fails on any failing case, listing one reproducer per distinct failure (class,
command or function, option or parameter, message shape).
"""

from __future__ import annotations

import math
import os
import string
from collections.abc import Callable
from pathlib import Path
from typing import Any

import fuzz_cases as fc
import numpy as np
import pytest
from fuzz_cases import Tok
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

#: Cases per command / per function in CI, and in the slow profile.
CI_CLI = int(os.environ.get("FUZZ_CI_CLI", "24"))
CI_API = int(os.environ.get("FUZZ_CI_API", "10"))
SLOW_CLI = int(os.environ.get("FUZZ_SLOW_CLI", "800"))
SLOW_API = int(os.environ.get("FUZZ_SLOW_API", "150"))
#: Commands whose valid cases take seconds (a sweep): the share of valid values drawn, and
#: fewer cases in CI.
EXPENSIVE = {"experiment": 0.15, "check": 0.5}
CI_FEWER = {"experiment": 6, "check": 12}
#: In CI (a 10 s bound), what takes seconds even when valid is left out: a valid experiment
#: sweep (only invalid values are tried), and 'check theorem2' / 'check all'.
CI_INVALID_ONLY = {"experiment"}
#: Time bound multipliers: an experiment is a sweep (its quick runs take 5-10 s alone).
SLOWER = {"experiment": 2}
#: After this many hangs of one option or parameter, its further cases are skipped (each
#: would cost the whole time bound; the report has its reproducers).
MAX_HANGS = 3
CI_SKIP = {("check", "--exponent-tol"), ("experiment", "--quick"), ("experiment", "--in-process")}
CI_SKIP_VALUES = {("check", "name"): ("theorem2", "all")}
#: Counts whose valid values cost time in proportion (an episode of `run --env` with a
#: PettingZoo game takes about 30 ms: 1000 of them take 30 s, legitimately; writing 10^7
#: samples compressed takes longer than 20 s): a valid value
#: drawn above the limit is tried at the limit, so the time bound catches hangs, not work.
COSTLY = {("run", "--episodes"): 300, ("sample", "--samples"): 10**6}

OPTIONS = fc.cli_options()
COMMANDS = sorted(OPTIONS)
API = sorted(fc.API_TARGETS)
MAX_INT = 2**62

# ============================================================================ values
_JUNK_TEXT = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
    max_size=10,
)
_SPECIAL_TEXT = (
    "",
    " ",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "+inf",
    "1e999",
    "-1e999",
    "1e300",
    "-1e300",
    "1.5",
    "2.0",
    "1e3",
    "0x10",
    "abc",
    "None",
    "null",
    "1,2",
    "1 2",
    "\u0663",
    " 2 ",
    "+2",
    "2_0",
    "-0",
    "\udcff",
    "--",
    "-",
    "ü",
    "'",
    "%s",
    "{}",
)


def _parse_int(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


def _parse_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _bad_int(text: str, low: float, high: float = MAX_INT) -> bool:
    v = _parse_int(text)
    return v is None or v < low or v > high


def _bad_float(text: str, o: fc.CliOption) -> bool:
    v = _parse_float(text)
    if v is None or not math.isfinite(v):
        return True
    low = -math.inf if o.low is None else o.low
    high = math.inf if o.high is None else o.high
    return v < low or v > high or (o.high_open and v >= high)


def _bad_counts(text: str) -> bool:
    parts = [t.strip() for t in text.split(",")]
    vals = [_parse_int(t) for t in parts]
    return not vals or any(v is None or v < 1 for v in vals)


def _bad_methods(text: str, choices: tuple[str, ...]) -> bool:
    names = [t.strip() for t in text.split(",") if t.strip()]
    return not names or any(n not in choices for n in names)


def _mixed(valid: st.SearchStrategy[Any], invalid: st.SearchStrategy[Any], share: float) -> Any:
    """``valid`` about ``share`` of the time, else ``invalid``."""
    if share <= 0:
        return invalid
    k = max(1, round(share * 8))
    return st.one_of(*([valid] * k), *([invalid] * (8 - k)))


def _int_strings(low: int) -> tuple[st.SearchStrategy[str], st.SearchStrategy[str]]:
    valid = st.one_of(
        st.integers(low, low + 3).map(str),
        st.sampled_from([10**3, 10**5, 10**6, 10**7, 10**9, 2**31, 2**32, 10**12, MAX_INT]).map(
            str
        ),
    )
    invalid = st.one_of(
        st.sampled_from([low - 1, -1, -(2**63), 10**20, 2**63, 2**64, MAX_INT + 1]).map(str),
        st.sampled_from(_SPECIAL_TEXT),
        _JUNK_TEXT,
    )
    return valid, invalid


def _float_strings(o: fc.CliOption) -> tuple[st.SearchStrategy[str], st.SearchStrategy[str]]:
    low = -1e6 if o.low is None or not math.isfinite(o.low) else o.low
    high = 1e6 if o.high is None or not math.isfinite(o.high) else o.high
    edges = [low, (low + high) / 2, low + 1e-12, 5e-324, 1e-300]
    if not o.high_open:
        edges.append(high)
    if o.high is None or not math.isfinite(o.high):
        edges += [1e300, 1.7976931348623157e308]
    valid = st.one_of(
        st.floats(low, high, exclude_max=o.high_open, allow_nan=False).map(repr),
        st.sampled_from(edges).map(repr),
    )
    outside = [low - 1, low - 1e-9, -1e300]
    if o.high is not None and math.isfinite(o.high):
        outside += [high + 1, high + 1e-9, 1e300]
    invalid = st.one_of(
        st.sampled_from(outside).map(repr), st.sampled_from(_SPECIAL_TEXT), _JUNK_TEXT
    )
    return valid, invalid


@st.composite
def _path_text(draw: Any) -> str:
    """Junk relative paths inside the case directory (no absolute path, no '..')."""
    text = draw(st.text(alphabet=string.ascii_letters + string.digits + "._-/ \u00e9", max_size=14))
    text = text.lstrip("/").replace("..", "__")
    return text + draw(st.sampled_from(["", ".npz", ".csv", ".parquet", ".npy", "/"]))


_ENV = (
    ("pettingzoo.classic.rps_v2:parallel_env", False, ()),
    ("pettingzoo.classic.rps_v2:env", False, ()),
    ("", True, ()),
    ("nocolon", True, ("nocolon",)),
    (":", True, ()),
    ("zz_no_such_module:make", True, ("zz_no_such_module",)),
    ("math:pi", True, ("math:pi",)),
    ("math:nosuch", True, ("nosuch",)),
    ("json:loads", True, ("json:loads",)),
    ("envmod:raising", True, ("envmod:raising",)),
    ("envmod:not_an_env", True, ("envmod:not_an_env",)),
)
_STR_VALUES: dict[str, tuple[tuple[str, bool, tuple[str, ...]], ...]] = {
    "columns": (
        ("state=state", False, ()),
        ("reward=reward,next_state=next_state", False, ()),
        ("", False, ()),
        ("foo", True, ("foo",)),
        ("=", True, ()),
        ("state=", True, ()),
        ("state=nosuch", True, ("nosuch",)),
        ("a=b=c", True, ("a=b=c",)),
        ("bogus=state", True, ("bogus",)),
        ("state=reward", True, ()),
    ),
    "env": _ENV,
    "env_kwargs": (
        ("{}", False, ()),
        ('{"max_cycles": 3}', False, ()),
        ('{"num_actions": 2}', False, ()),
        ("[]", True, ()),
        ("1", True, ()),
        ("{", True, ()),
        ("null", True, ()),
        ('{"nosuch": 1}', True, ("nosuch",)),
        # the environment's own parameter: what it accepts is its business (rps runs)
        ('{"max_cycles": -1}', False, ("max_cycles",)),
        ('{"num_actions": 100000000}', False, ("num_actions",)),
    ),
    "state_fn": (
        ("envmod:state_fn", False, ()),
        ("envmod:bad_state_fn", True, ("bad_state_fn",)),
        ("nocolon", True, ("nocolon",)),
        ("zz_no_such_module:f", True, ("zz_no_such_module",)),
        ("math:pi", True, ("math:pi",)),
    ),
    "scheduler": (
        ("tcp://127.0.0.1:1", True, ("127.0.0.1:1",)),
        ("", True, ()),
        ("junk", True, ("junk",)),
        ("localhost:99999", True, ("99999",)),
    ),
}


def _json_object(text: str) -> bool:
    import json

    try:
        return isinstance(json.loads(text), dict)
    except ValueError:
        return False


def _names(o: fc.CliOption, extra: tuple[str, ...] = ()) -> tuple[str, ...]:
    return (*o.names(), *extra)


@st.composite
def _option_value(
    draw: Any, o: fc.CliOption, argv: tuple[Any, ...], ci: bool = False
) -> tuple[tuple[Any, ...], bool, tuple[str, ...]]:
    """(values to put after the flag, clearly invalid, extra names an error may use)."""
    share = EXPENSIVE.get(o.command, 0.5)
    if ci and o.command in CI_INVALID_ONLY:
        share = 0.0
    k = o.kind
    if k == "flag":
        return (o.flag,), False, ()
    if k == "boolopt":
        return (draw(st.sampled_from([o.flag, o.flag.replace("--", "--no-", 1)])),), False, ()
    if k in ("int", "float", "rank", "counts", "methods", "choice"):
        if k == "int":
            valid, invalid = _int_strings(int(o.low or 0))
            bad: Callable[[str], bool] = lambda t: _bad_int(t, o.low or 0)  # noqa: E731
        elif k == "float":
            valid, invalid = _float_strings(o)
            bad = lambda t: _bad_float(t, o)  # noqa: E731
        elif k == "rank":
            v, invalid = _int_strings(1)
            valid = st.one_of(v, st.just("auto"))
            invalid = st.one_of(invalid, st.sampled_from(["Auto", "auto ", "AUTO", "auto,1"]))
            bad = lambda t: t != "auto" and _bad_int(t, 1)  # noqa: E731
        elif k == "counts":
            valid = st.one_of(
                st.sampled_from(["2", "2,2", "1,2", " 2 , 2 ", "3", "2,2,2"]),
                st.sampled_from(["1000000000", "2,1000000", str(MAX_INT), str(10**20)]),
            )
            invalid = st.one_of(
                st.sampled_from(["", ",", "0", "2,0", "-1", "a", "2,,2", "2;2", "1.5", "nan"]),
                _JUNK_TEXT,
            )
            bad = _bad_counts
        elif k == "methods":
            valid = st.one_of(
                st.sampled_from(o.choices),
                st.lists(st.sampled_from(o.choices), min_size=1, max_size=3).map(",".join),
            )
            invalid = st.one_of(
                st.sampled_from(["", ",", "foo", "tabular,foo", "TABULAR", "als;rtpm"]), _JUNK_TEXT
            )
            bad = lambda t: _bad_methods(t, o.choices)  # noqa: E731
        else:
            skip = CI_SKIP_VALUES.get((o.command, o.dest), ()) if ci else ()
            valid = st.sampled_from([c for c in o.choices if c not in skip])
            invalid = st.one_of(
                st.sampled_from(
                    ["", "bogus", *(c.upper() for c in o.choices), *(c + " " for c in o.choices)]
                ),
                _JUNK_TEXT,
            )
            bad = lambda t: t not in o.choices  # noqa: E731
        one = _mixed(valid, invalid, share)
        if o.nargs == "+":
            values = tuple(draw(st.lists(one, min_size=1, max_size=3)))
            return values, any(bad(v) for v in values), ()
        text = draw(one)
        return (text,), bad(text), ()
    if k == "path-in":
        files = fc.input_files(o.command, o.dest)
        f, invalid = draw(st.sampled_from(files))
        if draw(st.integers(0, 9)) == 0:
            junk = draw(_path_text())
            return (Tok("in", junk),), True, (junk,) if len(junk) > 2 else ()
        return (Tok("in", f),), invalid, (f,) if f else ("'.'", "''", "directory")
    if k == "path-out":
        return draw(_out_value(o, argv))
    if k == "str":
        table = _STR_VALUES.get(o.dest)
        if table is None or draw(st.integers(0, 5)) == 0:
            text = draw(st.one_of(_JUNK_TEXT, st.sampled_from(_SPECIAL_TEXT)))
            if o.dest in ("env", "state_fn"):  # never import a module named by chance
                text = "zz_" + text.replace(":", "") + ":f"
                return (text,), True, ()
            if o.dest == "env_kwargs":  # "" is no kwargs; else it must be a JSON object
                return (text,), text != "" and not _json_object(text), ()
            return (text,), o.dest == "scheduler", ()
        text, invalid, extra = draw(st.sampled_from(table))
        return (text,), invalid, extra
    raise AssertionError(f"no strategy for {o}")


@st.composite
def _out_value(
    draw: Any, o: fc.CliOption, argv: tuple[Any, ...]
) -> tuple[tuple[Any, ...], bool, tuple[str, ...]]:
    suffixes = fc.OUT_SUFFIXES.get(o.dest, (".npz",))
    inputs = [a for a in argv if isinstance(a, Tok) and a.kind == "in"]
    choices: list[tuple[Any, bool, tuple[str, ...]]]
    if o.dest == "output_dir":
        choices = [
            (Tok("out", "exp"), False, ()),
            (Tok("out", ""), False, ()),
            (Tok("linkdir"), False, ()),
            (Tok("file"), True, (fc.SPECIAL_OUT["file"],)),
            (Tok("fifo"), True, (fc.SPECIAL_OUT["fifo"],)),
            (Tok("symlink"), True, (fc.SPECIAL_OUT["symlink"],)),
            (Tok("missing"), True, ("no/such", "no/such/dir")),
        ]
    else:
        choices = [
            *((Tok("out", "x" + s), False, ()) for s in suffixes),
            *((Tok("out", "X" + s.upper()), False, ()) for s in suffixes),
            (Tok("file"), not fc.SPECIAL_OUT["file"].endswith(suffixes), ()),
            # generate writes any name; sample picks the format by the suffix; the rest check it
            (Tok("out", "x.txt"), o.command != "generate", ()),
            (Tok("out", "x"), o.command != "generate", ()),
            (Tok("fifo"), True, (fc.SPECIAL_OUT["fifo"],)),
            (Tok("symlink"), True, (fc.SPECIAL_OUT["symlink"],)),
            (Tok("outdir"), True, (fc.SPECIAL_OUT["outdir"],)),
            (Tok("linkdir"), True, (fc.SPECIAL_OUT["linkdir"],)),
            (Tok("missing"), True, ("no/such", "no/such/dir")),
            (Tok("out", ""), True, ()),
            *((tok, True, (tok.name,)) for tok in inputs),
        ]
    if draw(st.integers(0, 7)) == 0:
        junk = draw(_path_text())
        return (Tok("out", junk),), False, ()
    value, invalid, extra = draw(st.sampled_from(choices))
    return (value,), invalid, extra


@st.composite
def cli_cases(draw: Any, command: str, ci: bool = False) -> fc.CliCase:
    if command == "(global)":
        argv, invalid, names = draw(
            st.sampled_from(
                [
                    ((), True, ("~COMMAND",)),
                    (("frobnicate",), True, ("~frobnicate",)),
                    (("--version",), False, ()),
                    (("-h",), False, ()),
                    (("--debug",), True, ("~COMMAND",)),
                    (("--frobnicate", "generate"), True, ("--frobnicate",)),
                    (("",), True, ("~''",)),
                    (("GENERATE",), True, ("~GENERATE",)),
                ]
            )
        )
        return fc.CliCase("(global)", argv, "", "", invalid, names, "global")
    table = fc.flag_table(command, OPTIONS)
    opts = [o for o in OPTIONS[command] if o.dest not in ("quiet",)]
    if ci:
        opts = [o for o in opts if (command, o.flag) not in CI_SKIP]
        if command in CI_INVALID_ONLY:
            opts = [o for o in opts if o.kind not in ("flag", "boolopt", "str")]
    pick = draw(st.integers(0, len(opts) + 1))
    if pick >= len(opts):
        return draw(_structural_case(command, table, ci))
    o = opts[pick]
    bases, extra = fc.option_context(o)
    base_name = draw(st.sampled_from(bases))
    base = fc.with_context(fc.CLI_BASES[command][base_name], extra, command, table, OPTIONS)
    values, invalid, more = draw(_option_value(o, base, ci))
    limit = COSTLY.get((command, o.flag))
    if limit is not None and not invalid and len(values) == 1 and isinstance(values[0], str):
        drawn = _parse_int(values[0].strip())
        if drawn is not None and drawn > limit:
            values = (str(limit),)  # a valid count this large is minutes of work, not a hang
    equals = (
        o.kind not in ("flag", "boolopt")
        and o.flag.startswith("--")
        and len(values) == 1
        and isinstance(values[0], str)
        and draw(st.booleans())
    )
    argv = fc.set_option(base, o, values, table=table, equals=equals)
    return fc.CliCase(
        command,
        argv,
        o.flag,
        values,
        invalid,
        _names(o, more),
        base_name,
        is_path=o.kind in ("path-in", "path-out"),
    )


@st.composite
def _structural_case(
    draw: Any, command: str, table: dict[str, fc.CliOption], ci: bool = False
) -> fc.CliCase:
    base_name = draw(st.sampled_from(list(fc.CLI_BASES[command])))
    base = fc.CLI_BASES[command][base_name]
    valued = [o for o in OPTIONS[command] if o.flags and o.kind not in ("flag", "boolopt")]
    kinds = ["missing-value", "unknown", "stray", "required", "twice"]
    if ci and command in CI_INVALID_ONLY:
        kinds = kinds[:3]
    kind = draw(st.sampled_from(kinds))
    if kind == "missing-value":
        o = draw(st.sampled_from(valued))
        return fc.CliCase(command, (*base, o.flag), o.flag, "", True, o.names(), base_name)
    if kind == "unknown":
        flag = draw(st.sampled_from(["--no-such-option", "--seed-", "-Z", "--json=1"]))
        return fc.CliCase(
            command, (*base, flag), flag, "", True, (flag, flag.split("=")[0]), base_name
        )
    if kind == "stray":
        word = draw(st.sampled_from(["stray", "1", "generate"]))
        return fc.CliCase(command, (*base, word), "", word, True, (f"~{word}",), base_name)
    if kind == "required":
        req = [o for o in OPTIONS[command] if o.required and o.flags]
        if not req:
            return fc.CliCase(command, base, "", "", False, (), base_name)
        o = draw(st.sampled_from(req))
        argv = fc.set_option(base, o, None, table=table)
        return fc.CliCase(command, argv, o.flag, "", True, o.names(), base_name)
    present = [o for o in valued if any(a in o.flags for a in base if isinstance(a, str))]
    if not present:
        return fc.CliCase(command, base, "", "", False, (), base_name)
    o = draw(st.sampled_from(present))
    i = next(i for i, a in enumerate(base) if a in o.flags)
    return fc.CliCase(
        command, (*base, base[i], base[i + 1]), o.flag, "", False, o.names(), base_name
    )


# ---------------------------------------------------------------------- API values
class _Other:
    """An object of no type the package knows."""

    def __repr__(self) -> str:
        return "_Other()"


_ANY_TYPE = (
    ("x", "'x'"),
    (None, "None"),
    ([1], "[1]"),
    (b"2", "b'2'"),
    (1 + 2j, "(1+2j)"),
    ({}, "{}"),
)


def _int_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    low = -3 if s.low is None else int(s.low)
    high = s.high

    def bad(v: int) -> bool:
        return (s.low is not None and v < s.low) or (high is not None and v > high)

    top = low + 3 if high is None else min(low + 3, int(high))
    valid = st.integers(low, top).map(lambda v: (v, False, repr(v)))
    big = st.sampled_from([10**6, 10**9, 2**31, 2**62, 2**63, 10**20]).map(
        lambda v: (v, bad(v), repr(v))
    )
    outside = [v for v in (low - 1, -1, -(2**63), -(10**20)) if bad(v)]
    if high is not None:
        outside += [int(high) + 1, 2**63]
    numbers = (
        st.sampled_from(outside).map(lambda v: (v, True, repr(v))) if outside else st.nothing()
    )
    other = st.sampled_from(
        [
            (1.5, True, "1.5"),
            (math.nan, True, "nan"),
            (math.inf, True, "inf"),
            (-math.inf, True, "-inf"),
            ("2", True, "'2'"),
            (None, not s.optional, "None"),
            ([2], True, "[2]"),
            (2 + 0j, True, "(2+0j)"),
            (True, False, "True"),
            (float(max(low, 2)), False, f"{float(max(low, 2))!r}"),
            (np.int64(max(low, 2)), False, f"np.int64({max(low, 2)})"),
            (np.float64(math.nan), True, "np.float64(nan)"),
            (_Other(), True, "_Other()"),
        ]
    )
    return st.one_of(valid, big, numbers, other)


def _float_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    low = -1e6 if s.low is None else float(s.low)
    high = 1e6 if s.high is None else float(s.high)

    def bad(v: float) -> bool:
        if not math.isfinite(v):
            return True
        if s.low is not None and (v < s.low or (s.low_open and v <= s.low)):
            return True
        return s.high is not None and (v > s.high or (s.high_open and v >= s.high))

    valid = st.floats(
        low, high, exclude_min=s.low_open, exclude_max=s.high_open, allow_nan=False
    ).map(lambda v: (v, bad(v), repr(v)))
    edges = [low, high, low + 1e-12, high - 1e-12, 5e-324, 1e-300, 1e300, -1e300, 0.0, -0.0, 1.0]
    edge = st.sampled_from(edges).map(lambda v: (v, bad(v), repr(v)))
    other = st.sampled_from(
        [
            (math.nan, True, "nan"),
            (math.inf, True, "inf"),
            (-math.inf, True, "-inf"),
            ("0.5", True, "'0.5'"),
            (None, not s.optional, "None"),
            ([0.5], True, "[0.5]"),
            (0.5 + 1j, True, "(0.5+1j)"),
            (True, False, "True"),
            (10**400, s.high is not None, "10**400"),
            (np.float32(0.5), bad(0.5), "np.float32(0.5)"),
            (np.float64(math.nan), True, "np.float64(nan)"),
            (_Other(), True, "_Other()"),
        ]
    )
    return st.one_of(valid, edge, other)


def _choice_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    valid = st.sampled_from(s.choices).map(lambda v: (v, False, repr(v)))
    fixed = [
        ("", True, "''"),
        ("bogus", True, "'bogus'"),
        (None, not s.optional, "None"),
        (3, s.high is None or not s.low <= 3 <= s.high, "3"),  # a number where one is allowed
        (list(s.choices[:1]), True, repr(list(s.choices[:1]))),
    ]
    fixed += [(c.upper(), c.upper() not in s.choices, repr(c.upper())) for c in s.choices]
    fixed += [(c + " ", True, repr(c + " ")) for c in s.choices]
    junk = _JUNK_TEXT.map(lambda t: (t, t not in s.choices, repr(t)))
    out = [valid, st.sampled_from(fixed), junk]
    if s.high is not None:  # also a number in [low, high] (fit_tabular's reward_fill)
        out.append(_float_param(fc.Spec("float", low=s.low, high=s.high)))
    return st.one_of(*out)


def _bool_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    return st.sampled_from(
        [
            (True, False, "True"),
            (False, False, "False"),
            (np.True_, False, "np.True_"),
            (0, False, "0"),
            (1, False, "1"),
            ("yes", True, "'yes'"),
            ("no", True, "'no'"),
            ("", True, "''"),
            (None, True, "None"),
            (0.5, True, "0.5"),
            ([True], True, "[True]"),
        ]
    )


def _rng_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    return st.sampled_from(
        [
            (None, False, "None"),
            (0, False, "0"),
            (7, False, "7"),
            (2**63, False, "2**63"),
            (10**20, False, "10**20"),
            (Tok("ctx", "gen"), False, "np.random.default_rng(0)"),
            (-1, True, "-1"),
            (-(2**63), True, "-2**63"),
            (1.5, True, "1.5"),
            (math.nan, True, "nan"),
            ("seed", True, "'seed'"),
            ([1.5], True, "[1.5]"),
            (True, False, "True"),
            ([1, 2], False, "[1, 2]"),
            (_Other(), True, "_Other()"),
        ]
    )


def _rank_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    return st.one_of(
        _int_param(fc.Spec("int", low=1, optional=s.optional)),
        st.sampled_from(
            [("auto", False, "'auto'"), ("Auto", True, "'Auto'"), ("auto ", True, "'auto '")]
        ),
    )


def _counts_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    return st.sampled_from(
        [
            (2, False, "2"),
            ((2, 2), False, "(2, 2)"),
            ([2, 2], False, "[2, 2]"),
            ((2, 3), False, "(2, 3)"),
            ((2,), False, "(2,)"),
            ((2, 2, 2), False, "(2, 2, 2)"),
            (10**9, False, "10**9"),
            (0, True, "0"),
            (-1, True, "-1"),
            ((2, 0), True, "(2, 0)"),
            ((), True, "()"),
            ("2", True, "'2'"),
            (1.5, True, "1.5"),
            ((2.5, 2), True, "(2.5, 2)"),
            (None, not s.optional, "None"),
            (math.nan, True, "nan"),
            (10**20, True, "10**20"),
            (np.array([2, 2]), False, "np.array([2, 2])"),
        ]
    )


def _ints_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    low = int(s.low or 0)
    items = [
        ([max(low, 2)], False),
        ((max(low, 2), max(low, 3)), False),
        ([max(low, 3)], False),
        ([], s.nonempty),
        ([low - 1], True),
        ([-1], low > -1),
        ("2", True),
        ([2.5], True),
        ([None], True),
        (None, not s.optional),
        ([math.nan], True),
        (2, True),
        ([10**6], False),
        ([10**20], False),
        (np.array([2, 3]), False),
    ]
    return st.sampled_from([(v, bad, fc._short(v)) for v, bad in items])


def _array_variants(s: fc.Spec) -> list[tuple[Any, bool, str]]:
    base = np.asarray(s.base)
    ints = base.dtype.kind in "iu"
    shaped = s.fixed_shape
    out: list[tuple[Any, bool, str]] = [
        (base, False, "the base array"),
        (base.tolist(), False, "the base as a list"),
        (None, not s.optional, "None"),
    ]

    def put(v: Any, label: str) -> tuple[Any, bool, str]:
        b = base.astype(float if not isinstance(v, int) or not ints else base.dtype).copy()
        b.flat[0] = v
        return b, _bad_array(s, b), label

    out += [put(math.nan, "NaN at [0]"), put(math.inf, "inf at [0]"), put(-math.inf, "-inf at [0]")]
    out.append(put(-1 if ints else -0.25, "a negative entry"))
    if ints:
        out += [put(2**62, "2**62 at [0]"), put(10**18, "10**18 at [0]")]
        if s.index_high is not None:
            high = int(np.max(s.index_high))
            out.append(put(high, f"{high} (out of range) at [0]"))
        out.append((base + 0.5, True, "fractional entries"))
        out.append((base.astype(float), False, "integral floats"))
    else:
        out += [put(1e300, "1e300 at [0]"), (base * 2, _bad_array(s, base * 2), "base * 2")]
    out += [
        (base[:0], shaped, "empty"),
        (base[None], shaped, "an extra leading axis"),
        (base.reshape(-1) if base.ndim > 1 else base[0], shaped, "one axis fewer"),
        (base[:-1], shaped and base.shape[0] > 1, "one row fewer"),
        (np.full(base.shape, "a"), True, "strings"),
        (np.full(base.shape, None, dtype=object), True, "an object array of None"),
        ([[0, 1], [0]], True, "a ragged list"),
        (base + 1j, True, "complex entries"),
        (base.astype(bool), False, "booleans"),
        (0.5, shaped, "a scalar"),
        ({"a": 1}, True, "a dict"),
        ("abc", True, "'abc'"),
    ]
    return out


def _bad_array(s: fc.Spec, a: np.ndarray) -> bool:
    """Whether an array of the base's shape is clearly invalid for ``s``."""
    a = np.asarray(a)
    if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
        return True
    base = np.asarray(s.base)
    if base.dtype.kind in "iu":
        if a.dtype.kind == "f" and np.any(a != np.round(a)):
            return True
        if (s.index_high is not None or s.nonneg) and np.any(a < 0):
            return True
        return bool(s.index_high is not None and a.size and np.any(a >= np.asarray(s.index_high)))
    if (s.nonneg or s.simplex) and np.any(a < 0):
        return True
    if s.unit and np.any((a < 0) | (a > 1)):
        return True
    with np.errstate(over="ignore", invalid="ignore"):  # 1e308 entries overflow the row sum
        return bool(s.simplex and not np.allclose(a.sum(axis=-1), 1.0, atol=1e-9))


def _array_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    base = np.asarray(s.base)
    variants = st.sampled_from(_array_variants(s))
    if base.dtype.kind in "iu":
        top = None if s.index_high is None else int(np.max(s.index_high))
        hi = (top if top is not None and top < 10 else 4) + 1
        elems = st.integers(-2, hi)
        arrays = hnp.arrays(np.int64, base.shape, elements=elems)
    else:
        elems = st.one_of(
            st.floats(-2, 2), st.sampled_from([0.0, 1.0, 0.5, math.nan, math.inf, 1e308])
        )
        arrays = hnp.arrays(np.float64, base.shape, elements=elems)
    drawn = arrays.map(lambda a: (a, _bad_array(s, a), "drawn " + fc._short(a, 80)))
    out = [variants, variants, drawn]
    if s.simplex:  # valid random distributions too
        pos = hnp.arrays(np.float64, base.shape, elements=st.floats(0.01, 1.0))
        out.append(
            pos.map(lambda a: a / a.sum(axis=-1, keepdims=True)).map(
                lambda a: (a, _bad_array(s, a), "a drawn distribution")
            )
        )
    return st.one_of(*out)


def _obj_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    return st.sampled_from(s.catalogue)


def _str_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    return st.one_of(
        _JUNK_TEXT.map(lambda t: (t, False, repr(t))),
        st.sampled_from([(3, False, "3"), (None, False, "None"), ("", False, "''")]),
    )


def _path_out_param(s: fc.Spec) -> st.SearchStrategy[tuple[Any, bool, str]]:
    items = [
        *((Tok("out", "x" + suf), False, f"<tmp>/x{suf}") for suf in s.choices),
        (Tok("file"), False, "an existing regular file"),
        (Tok("fifo"), True, "a FIFO"),
        (Tok("symlink"), True, "a symlink"),
        (Tok("outdir"), True, "a directory"),
        (Tok("linkdir"), True, "a symlink to a directory"),
        (Tok("missing"), True, "a path in a missing directory"),
        ("", True, "''"),
        (3, True, "3"),
        (None, True, "None"),
    ]
    return st.sampled_from(items)


_PARAM = {
    "int": _int_param,
    "float": _float_param,
    "choice": _choice_param,
    "bool": _bool_param,
    "rng": _rng_param,
    "rank": _rank_param,
    "counts": _counts_param,
    "ints": _ints_param,
    "array": _array_param,
    "obj": _obj_param,
    "options": _obj_param,
    "str": _str_param,
    "path-in": _obj_param,
    "path-out": _path_out_param,
}


@st.composite
def api_cases(draw: Any, name: str) -> fc.ApiCase:
    t = fc.API_TARGETS[name]
    param = draw(st.sampled_from(sorted(t.params)))
    spec = t.params[param]
    value, invalid, label = draw(_PARAM[spec.kind](spec))
    names: tuple[str, ...] = ()
    if spec.kind == "options":
        names = tuple(value)
    if spec.kind in ("path-in", "path-out") and isinstance(value, Tok):
        names = tuple(x for x in (value.name, fc.SPECIAL_OUT.get(value.kind, "")) if x)
    return fc.ApiCase(name, param, value, invalid, label, names)


# ============================================================================ running
def _shared_files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture files, made once for all xdist workers (in the parent of their basetemps)."""
    import fcntl

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    files = root / "fuzz-files"
    with open(root / "fuzz-files.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (files / "done").exists():
            fc.make_files(files)
            (files / "done").write_text("")
    return files


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory) -> Any:
    files = _shared_files(tmp_path_factory)
    work = tmp_path_factory.mktemp("fuzz-work")
    r = fc.Runner(files, work)
    r.start()
    yield r
    r.close()


def _repro(case: fc.CliCase | fc.ApiCase) -> str:
    return case.repro() if isinstance(case, fc.ApiCase) else case.repro("{files}", "{tmp}")


def _fuzz(
    runner: Any, strategy: st.SearchStrategy[Any], n: int, test: str, timeout: float
) -> fc.Tally:
    tally = fc.Tally(test)
    seen: set[str] = set()
    hangs: dict[tuple[str, str], int] = {}

    @settings(
        max_examples=n,
        derandomize=True,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def one(case: fc.CliCase | fc.ApiCase) -> None:
        key = case.key()
        if key in seen:
            return
        seen.add(key)
        where = (getattr(case, "command", ""), getattr(case, "option", getattr(case, "param", "")))
        if hangs.get(where, 0) >= MAX_HANGS:  # each costs the time bound: enough reproducers
            tally.skipped += 1
            return
        limit = timeout * SLOWER.get(where[0], 1)
        v = fc.verdict(case, runner.run(case, limit))
        tally.add(case, v, _repro(case))
        if v.cls == "hang":
            hangs[where] = hangs.get(where, 0) + 1
        if v.cls == "clobbered":  # an input file was changed: make them again
            fc.make_files(runner.files)

    one()
    tally.write()
    print("\n" + tally.summary())
    return tally


def _check(tally: fc.Tally) -> None:
    assert not tally.failures, tally.summary()


_CLI_PARAMS = [*COMMANDS, "(global)"]


@pytest.mark.parametrize("command", _CLI_PARAMS)
def test_fuzz_cli(runner: Any, command: str) -> None:
    n = CI_FEWER.get(command, CI_CLI if command != "(global)" else 8)
    _check(_fuzz(runner, cli_cases(command, ci=True), n, f"cli {command}", fc.CI_TIMEOUT))


@pytest.mark.parametrize("name", API)
def test_fuzz_api(runner: Any, name: str) -> None:
    _check(_fuzz(runner, api_cases(name), CI_API, f"api {name}", fc.CI_TIMEOUT))


@pytest.mark.slow
@pytest.mark.parametrize("command", _CLI_PARAMS)
def test_fuzz_cli_slow(runner: Any, command: str) -> None:
    n = SLOW_CLI if command != "(global)" else 20
    if command in EXPENSIVE:
        n = int(n * (0.4 if command == "check" else 0.2))
    _check(_fuzz(runner, cli_cases(command), n, f"cli-slow {command}", fc.TIMEOUT))


@pytest.mark.slow
@pytest.mark.parametrize("name", API)
def test_fuzz_api_slow(runner: Any, name: str) -> None:
    _check(_fuzz(runner, api_cases(name), SLOW_API, f"api-slow {name}", fc.TIMEOUT))


# ============================================================================ the suite itself
def _base_cases(command: str, every: bool) -> list[fc.CliCase]:
    """Every base of ``command`` alone, and with the context of each option (on the first base
    only unless ``every``)."""
    table = fc.flag_table(command, OPTIONS)
    seen: dict[tuple[Any, ...], fc.CliCase] = {}
    for name, argv in fc.CLI_BASES[command].items():
        seen[argv] = fc.CliCase(command, argv, "", "", False, (), name)
    for o in OPTIONS[command]:
        if (command, o.flag) in NO_BASE_CHECK:
            continue
        bases, extra = fc.option_context(o)
        for name in bases if every else bases[:1]:
            argv = fc.with_context(fc.CLI_BASES[command][name], extra, command, table, OPTIONS)
            seen.setdefault(argv, fc.CliCase(command, argv, "", "", False, (), name))
    return list(seen.values())


#: Contexts that are not valid alone: --scheduler drops --in-process (a valid run would then
#: start a Dask cluster); every case of it gives a scheduler address.
NO_BASE_CHECK = {("experiment", "--scheduler")}


def _bases_succeed(runner: Any, cases: list[Any]) -> None:
    bad = []
    for case in cases:
        v = fc.verdict(case, runner.run(case, fc.TIMEOUT))
        if v.cls != "ok":
            bad.append(f"{_repro(case)}: {v.cls} {v.detail}")
    assert not bad, "\n".join(bad)


def _api_base_cases() -> list[fc.ApiCase]:
    out = []
    for name, t in fc.API_TARGETS.items():
        param = next(iter(t.params))
        out.append(fc.ApiCase(name, param, t.base.get(param, {}), False, "base"))
    return out


@pytest.mark.parametrize("command", COMMANDS)
def test_fuzz_bases_succeed(runner: Any, command: str) -> None:
    """Every base command line (alone and with each option's context) succeeds, so an error
    of a case comes from the one value it changed (the expensive commands' contexts: slow)."""
    cases = _base_cases(command, every=False)
    if command in EXPENSIVE:  # seconds per case: the bases alone (experiment's: slow only)
        cases = cases[: len(fc.CLI_BASES[command])] if command != "experiment" else []
    _bases_succeed(runner, cases)


def test_fuzz_api_bases_succeed(runner: Any) -> None:
    _bases_succeed(runner, _api_base_cases())


@pytest.mark.slow
@pytest.mark.parametrize("command", COMMANDS)
def test_fuzz_bases_succeed_slow(runner: Any, command: str) -> None:
    _bases_succeed(runner, _base_cases(command, every=True))


def test_fuzz_covers_every_option_and_function() -> None:
    """Every subcommand option has a strategy, every API target a base for every parameter
    (a new option or parameter is fuzzed without editing this file, or fails here)."""
    import inspect

    import tesseract_mb as tm

    for opts in OPTIONS.values():
        for o in opts:
            assert o.kind in {
                "int",
                "float",
                "choice",
                "rank",
                "counts",
                "methods",
                "path-in",
                "path-out",
                "flag",
                "boolopt",
                "str",
            }, o
    for name, t in fc.API_TARGETS.items():
        assert set(t.params) <= {*t.base, "**options"}, name
        func = fc._func(t.func)
        sig = inspect.signature(func)
        declared = {
            p.name
            for p in sig.parameters.values()
            if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and p.name != "self"
        }
        if not t.varargs:
            assert declared == set(t.params) - {"**options"}, (name, declared ^ set(t.params))
    functions = {
        n for n in tm.__all__ if callable(getattr(tm, n)) and not isinstance(getattr(tm, n), type)
    }
    targeted = {t.func.removeprefix("tesseract_mb.") for t in fc.API_TARGETS.values()}
    assert not functions - targeted, sorted(functions - targeted)


def test_fuzz_verdicts() -> None:
    """The verdicts themselves: a hang, a clean error naming the option, one naming another,
    and warnings before the error line."""
    hang = fc.verdict(
        fc.ApiCase("cp.check_dense_size", "shape", (2, 3), False, "x"),
        {"hang": True, "stack": "x"},
    )
    assert hang.cls == "hang"
    ok = fc.verdict(
        fc.CliCase("generate", ("generate",), "--agents", "0", True, ("--agents",), "default"),
        {
            "exit": 2,
            "stdout": "",
            "stderr": "tesseract-mb generate: error: argument --agents: must be an int >= 1\n",
        },
    )
    assert ok.cls == "rejected", ok
    unnamed = fc.verdict(
        fc.CliCase("generate", ("generate",), "--states", "9", False, ("--states",), "default"),
        {"exit": 2, "stdout": "", "stderr": "tesseract-mb generate: error: bad min_prob\n"},
    )
    assert unnamed.cls == "unnamed"
    two = fc.verdict(
        fc.CliCase("generate", ("generate",), "--states", "9", False, ("--states",), "default"),
        {"exit": 2, "stdout": "", "stderr": "w.py:1: RuntimeWarning: overflow\nx\n"},
    )
    assert two.cls == "traceback"


def test_fuzz_names() -> None:
    """What counts as naming an option or a parameter."""
    names = fc._names_in
    assert names("argument --agents: must be an int", ["--agents"])
    assert not names("argument --agents-x: bad", ["--agents"])
    assert names("The 'n_agents' parameter of f", ["n_agents"])
    assert names("The 'cps[1]' parameter must be", ["cps"])
    assert names("give 'reward' its own column with columns=.", ["columns"])
    assert not names("2 states and 3 agents", ["states"])  # short names must be quoted
    assert names("The estimate has 1 states", ["@estimate"])
    assert names("unrecognized arguments: stray", ["~stray"])
    assert names("The output '/tmp/x/a.npz' is a directory", fc.path_names("/tmp/x/a.npz"))
    assert names("The model file '.' is a directory", fc.path_names(""))
    assert not names("bad min_prob", ["--states", "states", "n_states"])
