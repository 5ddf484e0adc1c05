"""Helpers of ``tests/test_fuzz.py`` (issue 15, item 5): cases, their runner and their verdicts.

A *case* is one command line (`CliCase`: a small valid base command with one option changed)
or one call of a public function (`ApiCase`: small valid base arguments with one parameter
replaced). Every case runs in a forked child of a *case server* (``python fuzz_cases.py
serve``, one per test process, with the package imported once): the child gets an address
space limit (``RLIMIT_AS``: what the server already maps plus `MEMORY_MB`), its own empty
working directory, stdin from /dev/null, and `TIMEOUT` seconds before faulthandler dumps its
stack and the server kills its process group. The child reports plain facts (exit status,
stdout, stderr, the escaped exception, output paths it destroyed); `verdict` turns them into
one class:

- ``ok``: success with finite output; ``rejected``: the documented error naming the option or
  parameter that was changed; ``oom``: the command line's documented out-of-memory or overflow
  line (exit 3 or 4);
- failures: ``traceback`` (an exception other than the documented ones escaped, or a
  multi-line / unprefixed error), ``hang`` (over `TIMEOUT`), ``accepted`` (a clearly invalid
  value succeeded), ``unnamed`` (the error does not name what was changed), ``nonfinite``
  (NaN or infinity in a successful result), ``memory`` (a MemoryError escaped an API call),
  ``crash`` (the child died: a signal, the OOM killer), ``clobbered`` (an output replaced a
  FIFO, a symlink, a directory or an input file), ``leftover`` (a temporary file was left),
  ``noise`` (a RuntimeWarning with a successful result).

Nothing here imports hypothesis: the strategies are in test_fuzz.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import faulthandler
import fcntl
import io
import json
import math
import os
import pickle
import re
import resource
import select
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import time
import traceback
import warnings
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Seconds a case may take (then its stack is dumped and it is killed): a hang. The CI
#: profile uses `CI_TIMEOUT`, the slow profile `TIMEOUT`.
TIMEOUT = float(os.environ.get("FUZZ_TIMEOUT", "20"))
CI_TIMEOUT = float(os.environ.get("FUZZ_CI_TIMEOUT", "10"))
#: MiB a case may map beyond what the server already maps when it forks.
MEMORY_MB = int(os.environ.get("FUZZ_MEMORY_MB", "3072"))
#: An input-file case rejected after growing its peak RSS by more than this (MiB) read the
#: file before checking it (e.g. a zip bomb inflated, then refused): a ``memory`` failure.
LATE_REJECT_MB = 1024

FAILURES: tuple[str, ...] = (
    "traceback",
    "hang",
    "accepted",
    "unnamed",
    "nonfinite",
    "memory",
    "crash",
    "clobbered",
    "leftover",
    "noise",
)
#: "related": rejected with a message that names a parameter related to the changed one (a
#: constraint over both, e.g. n_states x min_prob) but not the changed one itself: a pass,
#: counted apart (with examples in the report) so that such messages can be reviewed.
PASSES: tuple[str, ...] = ("ok", "rejected", "related", "oom")

PROG = "tesseract-mb"
HERE = Path(__file__).resolve().parent


# ============================================================================ cases
@dataclasses.dataclass(frozen=True)
class Tok:
    """A value the child builds: ``ctx:NAME`` (an object of `Context`), ``in:FILE`` (a
    fixture file), ``out:NAME`` (a path in the case's own directory), ``fifo``/``symlink``/
    ``outdir``/``missing``/``file`` (special output paths made in the case directory)."""

    kind: str
    name: str = ""

    def __repr__(self) -> str:
        return f"<{self.kind}:{self.name}>" if self.name else f"<{self.kind}>"


@dataclasses.dataclass(frozen=True)
class CliCase:
    command: str
    argv: tuple[Any, ...]  # str or Tok
    option: str  # the option changed ("" for structural cases)
    value: Any  # str, Tok or tuple of them
    invalid: bool  # clearly invalid: must not succeed
    names: tuple[str, ...]  # what an error message may call the option
    base: str
    is_path: bool = False

    def key(self) -> str:
        return repr((self.argv,))

    def repro(self, files: str = "{files}", out: str = "{tmp}") -> str:
        return PROG + " " + shlex.join(resolve_argv(self.argv, files, out))


@dataclasses.dataclass(frozen=True)
class ApiCase:
    target: str
    param: str  # the parameter replaced
    value: Any
    invalid: bool
    label: str  # a short description of the value
    names: tuple[str, ...] = ()  # names the message may use instead of ``param``

    def key(self) -> str:
        return f"{self.target}|{self.param}|{self.label}"

    def repro(self) -> str:
        t = API_TARGETS[self.target]
        kwargs = dict(t.base)
        if self.param.startswith("**"):
            kwargs.update(self.value)
        else:
            kwargs[self.param] = self.value
        if t.varargs:
            args = kwargs.pop("*")
            inner = ", ".join(_short(a) for a in args)
        else:
            inner = ", ".join(f"{k}={_short(v)}" for k, v in kwargs.items())
        return f"{t.func}({inner})"


def _short(v: Any, limit: int = 160) -> str:
    if isinstance(v, np.ndarray):
        text = f"np.array({np.array2string(v, threshold=20, separator=', ')}, dtype={v.dtype})"
    else:
        text = repr(v)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ============================================================================ verdicts
@dataclasses.dataclass
class Verdict:
    cls: str
    detail: str
    seconds: float


_ERROR_LINE = re.compile(rf"^{re.escape(PROG)}( [\w-]+)?: (error: .+|interrupted)$")


def _names_one(message: str, name: str) -> bool:
    word = r"(?<![\w-])" + re.escape(name.lstrip("~@")) + r"(?![\w-])"
    if name.startswith("~"):
        return name[1:].lower() in message.lower()
    if name.startswith("@"):
        return re.search(word, message) is not None
    if name.startswith("-"):
        return re.search(re.escape(name) + r"(?![\w-])", message) is not None
    quoted = "['\"`]" + re.escape(name) + r"(\[\d+\])?['\"`]"
    if re.search(quoted, message) or re.search(r"(?<![\w-])" + re.escape(name) + "=", message):
        return True
    long_name = any(c in name for c in "_-./") or len(name) > 8
    return long_name and re.search(word, message) is not None


def _names_in(message: str, names: Sequence[str]) -> bool:
    """Whether ``message`` names one of ``names``: ``~text`` is found as it is (any case);
    ``@word`` as a word; ``--flag`` as a flag; an identifier quoted (``'n_agents'``,
    ``'cps[1]'``), followed by ``=``, or (with an underscore, a dot, a dash or a slash in it,
    or longer than 8) as a word."""
    return any(_names_one(message, n) for n in names if n and n not in ("~", "@"))


def path_names(value: str) -> list[str]:
    """What an error about the path ``value`` may show: the path, its name, its directory."""
    if value in ("", "."):
        return ["~'.'", "~''", "~'./'"]
    p = Path(value)
    out = [f"~{value}", f"~{value.rstrip('/')}"]
    if str(p.parent) not in ("", ".", "/"):
        out.append(f"~{p.parent}")
    if len(p.name) > 2:
        out.append(f"~{p.name}")
    return out


def _flag_value(argv: Sequence[str], flag: str) -> str | None:
    for i, tok in enumerate(argv):
        if tok == flag and i + 1 < len(argv):
            return argv[i + 1]
        if tok.startswith(flag + "="):
            return tok[len(flag) + 1 :]
    return None


_NONFINITE_WORD = re.compile(r"(?<![\w./-])-?(nan|inf|infinity)(?![\w./-])", re.IGNORECASE)


def verdict(case: CliCase | ApiCase, facts: Mapping[str, Any]) -> Verdict:
    """The class of one case from the facts its child reported."""
    seconds = float(facts.get("seconds", 0.0))
    if facts.get("hang"):
        limit = facts.get("timeout", TIMEOUT)
        return Verdict("hang", f"over {limit:g} s; stack: {facts.get('stack', '')}", seconds)
    if facts.get("crash"):
        return Verdict("crash", str(facts["crash"]), seconds)
    if facts.get("clobbered"):
        return Verdict("clobbered", "; ".join(facts["clobbered"]), seconds)
    if facts.get("leftover"):
        return Verdict("leftover", "left " + ", ".join(facts["leftover"]), seconds)
    if isinstance(case, CliCase):
        return _cli_verdict(case, facts, seconds)
    return _api_verdict(case, facts, seconds)


def _exc_text(exc: Mapping[str, Any]) -> str:
    return f"{exc['type']}: {exc['msg']} [{exc['where']}]"


def _cli_verdict(case: CliCase, facts: Mapping[str, Any], seconds: float) -> Verdict:
    code, out, err = facts["exit"], facts["stdout"], facts["stderr"]
    exc = facts.get("exc")
    if exc is not None:
        cls = "memory" if exc["type"] == "MemoryError" else "traceback"
        return Verdict(cls, "escaped main: " + _exc_text(exc), seconds)
    lines = err.strip().splitlines()
    if code == 0:
        if case.invalid:
            return Verdict("accepted", f"exit 0; stdout: {out.strip()[:200]!r}", seconds)
        bad = _NONFINITE_WORD.search(out)
        if bad:
            at = max(0, bad.start() - 80)
            return Verdict("nonfinite", f"stdout: ...{out[at : bad.end() + 40]!r}", seconds)
        if "RuntimeWarning" in err:
            return Verdict("noise", f"stderr: {err.strip()[:300]!r}", seconds)
        return Verdict("ok", "", seconds)
    if code == 1 and case.command == "check" and not err.strip():
        return Verdict("ok", "a theory check reported a violation (exit 1)", seconds)
    if "Traceback" in err:
        return Verdict("traceback", f"exit {code}; stderr: {err.strip()[-600:]!r}", seconds)
    if len(lines) != 1 or not _ERROR_LINE.match(lines[0]):
        return Verdict(
            "traceback",
            f"exit {code}, not one '{PROG} ...: error: ...' line; stderr: {err.strip()[:600]!r}",
            seconds,
        )
    if code in (3, 4):
        return Verdict("oom", lines[0], seconds)
    if code not in (1, 2):
        return Verdict("traceback", f"undocumented exit {code}: {lines[0]}", seconds)
    names = list(case.names)
    given = case.value if isinstance(case.value, tuple) else (case.value,)
    for v in given:  # e.g. a check's name: "... not used by 'check theorem2'"
        if isinstance(v, str) and len(v) >= 3 and not v.startswith("-"):
            names.append(f"@{v}")
    if case.is_path and case.option:
        value = _flag_value(facts.get("argv", ()), case.option)
        if value is not None:
            names += path_names(value)
    if names and not _names_in(lines[0], names):
        return Verdict("unnamed", lines[0], seconds)
    if case.is_path and facts.get("rss_growth_mb", 0) > LATE_REJECT_MB:
        return Verdict(
            "memory",
            f"rejected only after {facts['rss_growth_mb']:.0f} MiB were read: {lines[0]}",
            seconds,
        )
    return Verdict("rejected", lines[0], seconds)


#: Exceptions an API call may raise for a bad argument (DenseSizeError, TransitionFileError,
#: NonPositiveRowSumError and InvalidParameterError are ValueErrors).
_CLEAN = ("ValueError", "TypeError")


def _api_verdict(case: ApiCase, facts: Mapping[str, Any], seconds: float) -> Verdict:
    exc = facts.get("exc")
    target = API_TARGETS[case.target]
    if exc is None:
        if case.invalid:
            return Verdict("accepted", f"returned {facts.get('result', '')}", seconds)
        if facts.get("nonfinite"):
            return Verdict("nonfinite", f"result has {facts['nonfinite']}", seconds)
        runtime = [w for w in facts.get("warnings", ()) if w[0] == "RuntimeWarning"]
        if runtime:
            return Verdict("noise", f"RuntimeWarning: {runtime[0][1]}", seconds)
        return Verdict("ok", "", seconds)
    if exc["type"] == "MemoryError":
        return Verdict("memory", _exc_text(exc), seconds)
    clean = any(base in exc["mro"] for base in _CLEAN)
    if not clean and target.path_params and case.param in target.path_params:
        clean = "OSError" in exc["mro"]
    if not clean:
        return Verdict("traceback", _exc_text(exc), seconds)
    names = [case.param.lstrip("*"), *case.names, *target.related.get(case.param, ())]
    names += [f"@{n}" for n in names if len(n) >= 5 and not n.startswith(("~", "@"))]
    if isinstance(case.value, str) and len(case.value) >= 3:
        names.append(f"~{case.value}")  # e.g. format='npz': "... not an .npz archive"
    if facts.get("path_value") is not None:
        names += path_names(facts["path_value"])
    if not _names_in(exc["msg"], names):
        return Verdict("unnamed", _exc_text(exc), seconds)
    related = set(target.related.get(case.param, ()))
    own = [n for n in names if n.lstrip("@~") not in related]
    if related and not _names_in(exc["msg"], own):
        return Verdict("related", f"{exc['type']}: {exc['msg'][:300]}", seconds)
    return Verdict("rejected", f"{exc['type']}: {exc['msg'][:300]}", seconds)


# ============================================================================ reports
class Tally:
    """Counts of one test's cases per class, and the failing cases (distinct by a key)."""

    def __init__(self, test: str) -> None:
        self.test = test
        self.counts: dict[str, int] = dict.fromkeys((*PASSES, *FAILURES), 0)
        self.failures: list[dict[str, Any]] = []
        self.related: list[str] = []  # examples of the "related" class
        self.skipped = 0
        self.seconds = 0.0

    def add(self, case: CliCase | ApiCase, v: Verdict, repro: str) -> None:
        self.counts[v.cls] = self.counts.get(v.cls, 0) + 1
        self.seconds += v.seconds
        if v.cls == "related" and len(self.related) < 5:
            self.related.append(f"{repro} -> {v.detail[:300]}")
        if v.cls in FAILURES:
            where = case.command if isinstance(case, CliCase) else case.target
            what = case.option if isinstance(case, CliCase) else case.param
            self.failures.append(
                {
                    "class": v.cls,
                    "where": where,
                    "what": what,
                    "signature": _signature(v.detail),
                    "repro": repro,
                    "detail": v.detail[:1500],
                    "seconds": round(v.seconds, 2),
                }
            )

    @property
    def cases(self) -> int:
        return sum(self.counts.values())

    def distinct(self) -> list[dict[str, Any]]:
        """One failure per (class, command or function, option or parameter, message shape)."""
        out: dict[tuple[str, ...], dict[str, Any]] = {}
        for f in self.failures:
            k = (f["class"], f["where"], f["what"], f["signature"])
            if k not in out or len(f["repro"]) < len(out[k]["repro"]):
                out[k] = {**f, "count": out.get(k, {}).get("count", 0) + 1}
            else:
                out[k]["count"] += 1
        return sorted(out.values(), key=lambda f: (f["class"], f["where"], f["what"]))

    def summary(self) -> str:
        counts = ", ".join(f"{k} {v}" for k, v in self.counts.items() if v)
        skipped = f", {self.skipped} skipped after repeated hangs" if self.skipped else ""
        lines = [
            f"{self.test}: {self.cases} cases ({counts}{skipped}) in {self.seconds:.1f} s of cases"
        ]
        for f in self.distinct():
            lines.append(
                f"  [{f['class']}] x{f['count']} {f['repro']}\n      -> {f['detail'][:400]}"
            )
        return "\n".join(lines)

    def write(self) -> None:
        """Merge this test's counts into the JSON file named by $FUZZ_REPORT (if set)."""
        path = os.environ.get("FUZZ_REPORT")
        if not path:
            return
        with open(path, "a+", encoding="utf-8") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            fh.seek(0)
            text = fh.read()
            doc = json.loads(text) if text.strip() else {"tests": {}}
            doc["tests"][self.test] = {
                "cases": self.cases,
                "skipped_after_hangs": self.skipped,
                "counts": self.counts,
                "case_seconds": round(self.seconds, 1),
                "distinct_failures": self.distinct(),
                "related_examples": self.related,
            }
            total: dict[str, int] = {}
            for t in doc["tests"].values():
                for k, n in t["counts"].items():
                    total[k] = total.get(k, 0) + n
            doc["total"] = {"cases": sum(total.values()), **total}
            doc["failures_per_class"] = {k: total.get(k, 0) for k in FAILURES}
            fh.seek(0)
            fh.truncate()
            json.dump(doc, fh, indent=1)


def _signature(detail: str) -> str:
    """A message with its numbers, quoted values and paths blanked: failures that differ
    only in those are one failure."""
    s = detail.split("; stack:")[0]
    s = re.sub(r"'[^']*'|\"[^\"]*\"", "'_'", s)
    s = re.sub(r"/\S+", "PATH", s)
    s = re.sub(r"[-+]?\d[\d.e+_-]*", "N", s)
    return s[:160]


# ============================================================================ the command line
def cli_parser() -> Any:
    from tesseract_mb import cli

    return cli._build_parser()


@dataclasses.dataclass(frozen=True)
class CliOption:
    """One option (or positional) of a subcommand, read from the argparse parser."""

    command: str
    flags: tuple[str, ...]  # empty for a positional
    dest: str
    kind: str  # int float choice rank counts methods path-in path-out flag boolopt str
    nargs: Any = None
    choices: tuple[str, ...] = ()
    low: float | None = None
    high: float | None = None
    high_open: bool = False
    required: bool = False

    @property
    def flag(self) -> str:
        long = [f for f in self.flags if f.startswith("--")]
        return (long or list(self.flags) or [self.dest])[0]

    def names(self) -> tuple[str, ...]:
        """What an error may call this option: its flags, or the API parameter it feeds."""
        dest = self.dest.removeprefix("opt_")
        extra = CLI_ALIASES.get(self.flag, ())
        base = (*self.flags, dest, f"n_{dest}", dest.replace("_", "-"), *extra)
        if not self.flags:
            base = (*base, f"argument {self.dest}")
        return tuple(dict.fromkeys(base))


#: API names of command-line options where they differ from the option's own name.
CLI_ALIASES: dict[str, tuple[str, ...]] = {
    "--agents": ("n_agents", "agents"),
    "--actions": ("n_actions", "action_counts", "actions"),
    "--states": ("n_states", "states"),
    "--samples": ("n_samples",),
    "--chains": ("n_chains",),
    "--episodes": ("n_episodes",),
    "--iterations": ("n_iter", "max_iter", "iterations"),
    "--reward-rank": ("reward_rank", "rank"),
    "--transition-rank": ("transition_rank",),
    "--fit-reward-rank": ("reward_rank",),
    "--fit-transition-rank": ("transition_rank",),
    "--folds": ("n_folds",),
    "--mom-eps": ("eps",),
    "--mom-rule": ("rule",),
    "--fit-slice-rank": ("slice_rank",),
    "--fit-rtpm-rows": ("rows",),
    "--ridge-holdout": ("holdout",),
    "--fit-structure": ("structure",),
    "--fit-reward-loss": ("reward_loss",),
    "--fit-max-rank": ("max_rank",),
    "--jobs": ("n_jobs",),
    "--square-deal-max-entries": ("max_entries",),
    "--seed": ("seed", "rng", "root_seed"),
    "--seeds": ("seeds", "n_seeds"),
    "--instances": ("instances",),
    "--n-actions": ("n_actions",),
    "--n-states": ("n_states",),
    "--model": ("model",),
    "--data": ("data",),
    "--output": ("output",),
    "--output-dir": ("output_dir", "output"),
    "--policy-output": ("policy_output",),
    "--noise-scale": ("noise_scale",),
    "--burn-in": ("burn_in",),
    "--exponent-tol": ("exponent_tol",),
    "--q-rank": ("q_rank",),
    "--internal-iterations": ("internal_iterations",),
    "--episode-length": ("episode_length",),
    "--env": ("env",),
    "--env-kwargs": ("env_kwargs",),
    "--state-fn": ("state_fn", "state-fn"),
    "--columns": ("columns",),
    "--estimators": ("estimators", "estimator"),
    "--layout": ("~layout",),
    "--rewards": ("~rewards",),
    "--transitions": ("~transitions",),
    "--team-reward": ("reward",),
}

#: Output options (by dest) and the suffixes each is written in.
OUT_SUFFIXES: dict[str, tuple[str, ...]] = {
    "output": (".npz",),
    "save_model": (".npz",),
    "save_policy": (".npz", ".csv"),
    "policy_output": (".npz", ".csv"),
    "output_dir": (),
}


def cli_options() -> dict[str, list[CliOption]]:
    """Every option of every subcommand (help, debug and version left out)."""
    import argparse

    parser = cli_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out: dict[str, list[CliOption]] = {}
    for command, p in sub.choices.items():
        opts = []
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            opts.append(_cli_option(command, a))
        out[command] = opts
    return out


def _closure(fn: Any) -> dict[str, Any]:
    names = getattr(getattr(fn, "__code__", None), "co_freevars", ())
    cells = getattr(fn, "__closure__", None) or ()
    return {n: c.cell_contents for n, c in zip(names, cells, strict=False)}


def _cli_option(command: str, a: Any) -> CliOption:
    import argparse

    flags = tuple(a.option_strings)
    common = {"command": command, "flags": flags, "dest": a.dest, "required": bool(a.required)}
    if isinstance(a, argparse._StoreTrueAction):
        return CliOption(kind="flag", **common)
    if isinstance(a, argparse.BooleanOptionalAction):
        return CliOption(kind="boolopt", **common)
    t = a.type
    qual = getattr(t, "__qualname__", "")
    choices = tuple(a.choices) if a.choices is not None else ()
    if t is Path:
        kind = "path-out" if a.dest in OUT_SUFFIXES else "path-in"
        return CliOption(kind=kind, nargs=a.nargs, **common)
    if qual.startswith("_int_at_least"):
        low = _closure(t).get("low", 0)
        return CliOption(kind="int", nargs=a.nargs, low=low, high=2**62, **common)
    if qual.startswith("_float_in"):
        c = _closure(t)
        return CliOption(
            kind="float",
            nargs=a.nargs,
            low=c.get("low"),
            high=c.get("high"),
            high_open=bool(c.get("high_open", False)),
            **common,
        )
    if qual.startswith("_rank_or_auto"):
        return CliOption(kind="rank", nargs=a.nargs, low=1, high=2**62, **common)
    if qual.startswith("_action_counts"):
        return CliOption(kind="counts", nargs=a.nargs, **common)
    if qual.startswith("_methods"):
        from tesseract_mb.cli import METHODS

        return CliOption(kind="methods", nargs=a.nargs, choices=tuple(METHODS), **common)
    if choices:
        return CliOption(kind="choice", nargs=a.nargs, choices=choices, **common)
    return CliOption(kind="str", nargs=a.nargs, **common)


def _s(*argv: str) -> tuple[Any, ...]:
    return tuple(
        Tok(a[1:].split("/")[0], a.split("/", 1)[1]) if a.startswith("@") else a for a in argv
    )


_TINY = ("--agents", "2", "--actions", "2", "--states", "2")
_RUN = ("--episodes", "1", "--chains", "5", "--episode-length", "2", "--method", "tabular")
#: Small valid command lines (every one exits 0 in well under a second, but experiment),
#: by command and name; a case changes one option of one of them.
CLI_BASES: dict[str, dict[str, tuple[Any, ...]]] = {
    "generate": {"default": _s("generate", *_TINY, "-o", "@out/m.npz")},
    "sample": {
        "default": _s("sample", "-m", "@in/mmdp.npz", "--samples", "50", "-o", "@out/d.npz")
    },
    "estimate": {
        "generated": _s("estimate", *_TINY, "--samples", "100", "--method", "tabular"),
        "model+data": _s(
            "estimate", "-m", "@in/mmdp.npz", "-d", "@in/dataset.npz", "--method", "tabular"
        ),
        "data": _s("estimate", "-d", "@in/data.csv", "--method", "tabular"),
    },
    "fit": {"default": _s("fit", "-d", "@in/data.csv", "-o", "@out/f.npz", "--method", "tabular")},
    "plan": {
        "generated": _s("plan", *_TINY),
        "model": _s("plan", "-m", "@in/mmdp.npz"),
        "fitted": _s("plan", "-m", "@in/fitted.npz"),
    },
    "import": {
        "default": _s(
            "import", "--rewards", "@in/R.npy", "--transitions", "@in/P.npy", "-o", "@out/i.npz"
        )
    },
    "run": {
        "generated": _s("run", *_TINY, *_RUN),
        "model": _s("run", "-m", "@in/mmdp.npz", *_RUN),
        "game": _s("run", "--game", "tensor", "--agents", "2", "--actions", "2", *_RUN),
        "env": _s("run", "--env", "pettingzoo.classic.rps_v2:parallel_env", *_RUN),
    },
    "check": {
        "default": _s(
            "check",
            "theorem1",
            "--quick",
            "--instances",
            "1",
            "--agents",
            "2",
            "--actions",
            "2",
            "--states",
            "2",
        ),
    },
    "experiment": {
        "default": _s(
            "experiment",
            "theorem3",
            "--quick",
            "--in-process",
            "--seeds",
            "1",
            "-o",
            "@out/exp",
        )
    },
}
for _bases in CLI_BASES.values():
    for _name in _bases:
        _bases[_name] = (*_bases[_name], "--quiet")

_ALS = (("--method", "als"),)
_MOM = (("--method", "als-mom"),)
#: What an option needs to have an effect: (command or "*", flag) -> (base names or None,
#: options to set first). Without an entry an option is tried on every base of its command.
CLI_CONTEXT: dict[tuple[str, str], tuple[tuple[str, ...] | None, tuple[tuple[str, str], ...]]] = {
    ("*", "--folds"): (None, _MOM),
    ("*", "--fold-mode"): (None, _MOM),
    ("*", "--mom-rule"): (None, (*_MOM, ("--mom-eps", "0.1"))),
    ("*", "--mom-eps"): (None, (*_MOM, ("--mom-rule", "cluster"), ("--mom-eps", "0.1"))),
    ("*", "--fit-slice-rank"): (None, (("--method", "rtpm"),)),
    ("*", "--fit-rtpm-rows"): (None, (("--method", "rtpm"),)),
    ("*", "--ridge-holdout"): (None, _ALS),
    ("*", "--fit-structure"): (None, _ALS),
    ("*", "--fit-reward-loss"): (None, _ALS),
    ("*", "--fit-max-rank"): (None, (*_ALS,)),
    ("*", "--square-deal-max-entries"): (None, (("--method", "square-deal"),)),
    ("*", "--noise-scale"): (None, (("--reward-noise", "gaussian"),)),
    ("sample", "--delta"): (None, (("--policy", "random"),)),
    ("estimate", "--delta"): (None, (("--policy", "random"),)),
    ("estimate", "--holdout"): (("data",), ()),
    ("estimate", "--columns"): (("data",), ()),
    ("estimate", "--n-states"): (("data",), ()),
    ("estimate", "--n-actions"): (("data",), ()),
    ("estimate", "--fit-reward-rank"): (None, _ALS),
    ("estimate", "--fit-transition-rank"): (None, _ALS),
    ("fit", "--reward-rank"): (None, _ALS),
    ("fit", "--transition-rank"): (None, _ALS),
    ("run", "--fit-reward-rank"): (None, _ALS),
    ("run", "--fit-transition-rank"): (None, _ALS),
    ("run", "--temperature"): (None, (("--behaviour", "softmax"),)),
    ("run", "--env-kwargs"): (("env",), ()),
    ("run", "--state-fn"): (("env",), (("--n-states", "1"), ("--state-fn", "envmod:state_fn"))),
    ("run", "--n-states"): (("env",), (("--state-fn", "envmod:state_fn"), ("--n-states", "1"))),
    ("run", "--square-deal-max-entries"): (
        ("generated", "model"),
        (("--method", "square-deal"), ("--chains", "50")),
    ),
    ("run", "--team-reward"): (("env",), ()),
    ("check", "--estimators"): (None, (("name", "lemma1"),)),
    ("check", "--iterations"): (None, (("name", "corollary1"),)),
    ("check", "--exponent-tol"): (
        None,
        (("name", "theorem2"), ("--agents", ""), ("--actions", ""), ("--states", "")),
    ),
    ("experiment", "--scheduler"): (None, (("--in-process", ""),)),
}


def option_context(opt: CliOption) -> tuple[list[str], tuple[tuple[str, str], ...]]:
    """The bases an option is tried on and the options set before it."""
    names, extra = CLI_CONTEXT.get(
        (opt.command, opt.flag), CLI_CONTEXT.get(("*", opt.flag), (None, ()))
    )
    bases = list(CLI_BASES[opt.command]) if names is None else list(names)
    return bases, extra


def _arity(argv: Sequence[Any], i: int, opts: Mapping[str, CliOption]) -> int:
    """How many tokens after argv[i] belong to the option there."""
    opt = opts.get(argv[i]) if isinstance(argv[i], str) else None
    if opt is None or opt.kind in ("flag", "boolopt"):
        return 0
    if opt.nargs == "+":
        j = i + 1
        while j < len(argv) and not (isinstance(argv[j], str) and argv[j].startswith("--")):
            j += 1
        return j - i - 1
    return 1


def set_option(
    argv: Sequence[Any],
    opt: CliOption,
    values: Sequence[Any] | None,
    *,
    table: Mapping[str, CliOption],
    equals: bool = False,
) -> tuple[Any, ...]:
    """``argv`` without ``opt`` (any of its flags), then ``opt`` with ``values`` appended
    (a positional replaces the command's positional; ``values=None`` only removes it)."""
    if not opt.flags:  # a positional: argv[1] (check NAME, experiment NAME)
        if values is None:
            return tuple(argv)
        return (argv[0], *values, *argv[2:])
    out: list[Any] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if (
            isinstance(tok, str)
            and tok in opt.flags
            or (
                opt.kind == "boolopt"
                and isinstance(tok, str)
                and tok.replace("--no-", "--") in opt.flags
            )
        ):
            i += 1 + _arity(argv, i, table)
            continue
        out.append(tok)
        i += 1
    if values is None:
        return tuple(out)
    if opt.kind in ("flag", "boolopt"):
        return (*out, *values)
    if equals and len(values) == 1 and isinstance(values[0], str):
        return (*out, f"{opt.flag}={values[0]}")
    return (*out, opt.flag, *values)


def flag_table(command: str, options: Mapping[str, list[CliOption]]) -> dict[str, CliOption]:
    return {f: o for o in options[command] for f in o.flags}


def with_context(
    base: Sequence[Any],
    extra: Sequence[tuple[str, str]],
    command: str,
    table: Mapping[str, CliOption],
    options: Mapping[str, list[CliOption]],
) -> tuple[Any, ...]:
    argv = tuple(base)
    for flag, value in extra:
        if flag == "name":  # the positional
            pos = next(o for o in options[command] if not o.flags)
            argv = set_option(argv, pos, [value], table=table)
        elif value == "":  # remove the flag
            argv = set_option(argv, table[flag], None, table=table)
        else:
            argv = set_option(argv, table[flag], [value], table=table)
    return argv


def resolve_argv(argv: Sequence[Any], files: str, out: str) -> list[str]:
    return [_resolve_arg(a, files, out) for a in argv]


def _resolve_arg(a: Any, files: str, out: str) -> str:
    if isinstance(a, str):
        return a
    if a.kind == "in":
        return f"{files}/{a.name}" if a.name else ""
    if a.kind == "out":
        return f"{out}/{a.name}"
    return f"{out}/{SPECIAL_OUT[a.kind]}"


#: Special output paths, made in the case directory before the case runs.
SPECIAL_OUT = {
    "fifo": "fifo.npz",
    "symlink": "link.npz",
    "outdir": "adir.npz",
    "missing": "no/such/dir/x.npz",
    "file": "existing.npz",
    "linkdir": "linkdir",
}


# ============================================================================ fixture files
def make_files(d: Path) -> dict[str, str]:
    """Every input file the cases read, in ``d``; returns {file name: what it is}."""
    from tesseract_mb.cli import main

    d.mkdir(parents=True, exist_ok=True)
    what: dict[str, str] = {}

    def cli(*argv: str) -> None:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = main(list(argv))
        assert code == 0, argv

    cli("generate", *_TINY, "--seed", "0", "-o", str(d / "mmdp.npz"))
    what["mmdp.npz"] = "tesseract-mb generate --agents 2 --actions 2 --states 2 --seed 0"
    cli("generate", "--agents", "3", "--actions", "2", "--states", "3", "-o", str(d / "mmdp3.npz"))
    what["mmdp3.npz"] = "tesseract-mb generate --agents 3 --actions 2 --states 3"
    cli(
        "generate",
        "--structure",
        "game",
        "--agents",
        "2",
        "--actions",
        "2",
        "-o",
        str(d / "game.npz"),
    )
    what["game.npz"] = "tesseract-mb generate --structure game --agents 2 --actions 2"
    m = str(d / "mmdp.npz")
    for out in ("dataset.npz", "data.csv", "data.parquet"):
        cli("sample", "-m", m, "--samples", "200", "-o", str(d / out))
        what[out] = f"tesseract-mb sample -m mmdp.npz --samples 200 -o {out}"
    cli(
        "fit",
        "-d",
        str(d / "data.csv"),
        "-o",
        str(d / "fitted.npz"),
        "--method",
        "tabular",
        "--gamma",
        "0.9",
    )
    what["fitted.npz"] = "tesseract-mb fit -d data.csv --method tabular --gamma 0.9"
    cli(
        "fit", "-d", str(d / "data.csv"), "-o", str(d / "fitted_nogamma.npz"), "--method", "tabular"
    )
    what["fitted_nogamma.npz"] = "tesseract-mb fit -d data.csv --method tabular (no gamma)"

    rng = np.random.default_rng(0)
    r = rng.random((2, 2, 2))
    p = rng.random((2, 2, 2, 2))
    p /= p.sum(-1, keepdims=True)
    npy = {
        "R.npy": (r, "R[s, u1, u2] in [0, 1]"),
        "P.npy": (p, "P[s, u1, u2, s'] rows summing to one"),
        "R_nan.npy": (np.where(r > 0.5, np.nan, r), "rewards with NaN"),
        "R_inf.npy": (np.where(r > 0.5, np.inf, r), "rewards with inf"),
        "R_big.npy": (r * 5, "rewards up to 5, outside [0, 1]"),
        "R_neg.npy": (r - 1, "negative rewards"),
        "R_shape.npy": (rng.random((2, 3, 2)), "rewards (2, 3, 2) against P (2, 2, 2, 2)"),
        "R_0d.npy": (np.array(0.5), "a 0-d array"),
        "R_complex.npy": (r + 1j, "complex rewards"),
        "R_str.npy": (r.astype(str), "rewards as strings"),
        "R_empty.npy": (np.zeros((0, 2, 2)), "no states"),
        "R_int.npy": (np.ones((2, 2, 2), dtype=np.int8), "int8 rewards (all 1)"),
        "P_nan.npy": (np.where(p > 0.6, np.nan, p), "transitions with NaN"),
        "P_neg.npy": (p - 0.25, "negative transition probabilities"),
        "P_rows.npy": (p * 2, "rows summing to 2"),
        "P_shape.npy": (p[:, :, :, :1], "P with one next state"),
        "P_int.npy": (np.zeros((2, 2, 2, 2), dtype=np.int64), "int zeros"),
        "P_empty.npy": (np.zeros((2, 2, 2, 0)), "no next states"),
    }
    for name, (arr, desc) in npy.items():
        np.save(d / name, arr)
        what[name] = desc
    np.save(d / "R_obj.npy", np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    what["R_obj.npy"] = "an object (pickle) array"
    (d / "R_text.npy").write_text("1,2,3\n")
    what["R_text.npy"] = "text with a .npy suffix"
    with open(d / "R_header.npy", "wb") as fh:  # a header claiming 8 TB of data, and none
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)}
        )
    what["R_header.npy"] = "an .npy header declaring 10^12 floats, no data"
    huge = np.lib.format.open_memmap(
        d / "R_sparse_big.npy", mode="w+", dtype=np.float64, shape=(2, 4000, 4000)
    )
    del huge  # a sparse 256 MB file (zeros): valid rewards, many joint actions
    what["R_sparse_big.npy"] = "zeros (2, 4000, 4000), 256 MB"

    # Model files, each one fault on a copy of mmdp.npz.
    with np.load(d / "mmdp.npz") as z:
        good = {k: z[k] for k in z.files}

    def variant(name: str, desc: str, **changes: Any) -> None:
        arrays = {k: v for k, v in good.items() if k not in changes or changes[k] is not None}
        arrays.update({k: v for k, v in changes.items() if v is not None})
        for k in [k for k, v in changes.items() if v is None]:
            arrays.pop(k, None)
        np.savez(d / name, **arrays)
        what[name] = desc

    rf, tw, nf = good["reward_factors"], good["transition_weights"], good["next_state_factors"]
    variant(
        "model_nan.npz",
        "mmdp.npz with a NaN reward factor",
        reward_factors=np.where(rf == rf.max(), np.nan, rf),
    )
    variant(
        "model_inf.npz",
        "mmdp.npz with an infinite transition weight",
        transition_weights=np.where(tw == tw.max(), np.inf, tw),
    )
    variant("model_complex.npz", "mmdp.npz with complex reward factors", reward_factors=rf + 0j)
    variant(
        "model_complex2.npz",
        "mmdp.npz with complex reward factors (imaginary parts)",
        reward_factors=rf + 1j,
    )
    variant(
        "model_str.npz",
        "mmdp.npz with reward weights as strings",
        reward_weights=good["reward_weights"].astype(str),
    )
    variant(
        "model_int8.npz",
        "mmdp.npz with every float array cast to int8",
        **{k: v.astype(np.int8) for k, v in good.items() if v.dtype.kind == "f" and v.ndim > 0},
    )
    variant("model_structure.npz", "mmdp.npz with structure 'bogus'", structure=np.array("bogus"))
    variant("model_version.npz", "mmdp.npz with format_version 99", format_version=np.array(99))
    variant("model_gamma.npz", "mmdp.npz with gamma 1.5", gamma=np.array(1.5))
    variant("model_gamma_nan.npz", "mmdp.npz with gamma NaN", gamma=np.array(np.nan))
    variant(
        "model_negprob.npz", "mmdp.npz with negative next-state factors", next_state_factors=nf - 1
    )
    variant("model_rank0.npz", "mmdp.npz with reward_rank 0", reward_rank=np.array(0))
    variant(
        "model_shape.npz",
        "mmdp.npz with reward factors of 3 actions",
        reward_factors=np.concatenate([rf, rf[:, :, :1]], axis=2),
    )
    variant("model_missing.npz", "mmdp.npz without transition_weights", transition_weights=None)
    variant(
        "model_bigreward.npz",
        "mmdp.npz with reward weights x10 (rewards > 1)",
        reward_weights=good["reward_weights"] * 10,
    )
    variant("model_extra.npz", "mmdp.npz with an extra array", junk=np.arange(3))
    variant("model_bool.npz", "mmdp.npz with gamma a bool", gamma=np.array(True))
    variant(
        "model_format.npz",
        "mmdp.npz with format tag of a dataset",
        format=np.array("tesseract-mb/dataset"),
    )
    raw = (d / "mmdp.npz").read_bytes()
    (d / "model_truncated.npz").write_bytes(raw[: len(raw) * 2 // 3])
    what["model_truncated.npz"] = "the first 2/3 of mmdp.npz"
    _zip_bomb(d / "model_bomb.npz", good)
    what["model_bomb.npz"] = "mmdp.npz whose reward_factors member inflates to 256 MiB of zeros"

    with np.load(d / "dataset.npz") as z:
        ds = {k: z[k] for k in z.files}

    def dvariant(name: str, desc: str, **changes: Any) -> None:
        arrays = {**ds, **changes}
        np.savez(d / name, **arrays)
        what[name] = desc

    n = len(ds["states"])
    dvariant("ds_chain_neg.npz", "dataset.npz with chain -1", chain=np.full(n, -1))
    dvariant("ds_nan.npz", "dataset.npz with NaN rewards", rewards=np.full(n, np.nan))
    dvariant(
        "ds_state_oob.npz",
        "dataset.npz with a state = n_states",
        states=np.where(np.arange(n) == 3, 2, ds["states"]),
    )
    dvariant(
        "ds_action_oob.npz",
        "dataset.npz with an action = n_actions",
        actions=np.where(np.arange(n)[:, None] == 3, 7, ds["actions"]),
    )
    dvariant("ds_short.npz", "dataset.npz with one reward fewer", rewards=ds["rewards"][:-1])
    dvariant("ds_version.npz", "dataset.npz with format_version 99", format_version=np.array(99))
    dvariant("ds_nstates0.npz", "dataset.npz with n_states 0", n_states=np.array(0))
    dvariant("ds_float.npz", "dataset.npz with float states 0.5", states=ds["states"] + 0.5)
    dvariant(
        "ds_policy_nan.npz",
        "dataset.npz with NaN behaviour policies",
        policies=np.full_like(ds["policies"], np.nan),
    )
    dvariant(
        "ds_empty.npz",
        "dataset.npz with no transitions",
        **{k: v[:0] for k, v in ds.items() if v.ndim > 0 and v.shape[0] == n},
    )

    header = "state,action_0,action_1,reward,next_state\n"
    rows = "0,0,1,0.5,1\n1,1,0,1,0\n0,1,1,0,0\n1,0,0,0.25,1\n" * 8  # 32 rows: holdout 0.1 > 1
    csv = {
        "data_extra.csv": (
            header.strip() + ",comment\n" + "".join(r.strip() + ",x\n" for r in rows.splitlines()),
            "an extra column",
        ),
        "data_crlf.csv": ((header + rows).replace("\n", "\r\n"), "CRLF line ends"),
        "data_bom.csv": ("\ufeff" + header + rows, "a UTF-8 byte-order mark"),
        "csv_empty.csv": ("", "an empty file"),
        "csv_header.csv": (header, "a header and no rows"),
        "csv_junk.csv": (header + rows + "1,0,1,notanumber,0\n", "a reward 'notanumber' on line 6"),
        "csv_negstate.csv": (header + rows + "-1,0,1,0.5,0\n", "state -1"),
        "csv_floatstate.csv": (header + rows + "1.5,0,1,0.5,0\n", "state 1.5"),
        "csv_nanreward.csv": (header + rows + "1,0,1,nan,0\n", "a reward 'nan'"),
        "csv_infreward.csv": (header + rows + "1,0,1,inf,0\n", "a reward 'inf'"),
        "csv_missingcol.csv": (
            "state,action_0,action_1,reward\n0,0,1,0.5\n",
            "no next_state column",
        ),
        "csv_hugestate.csv": (header + rows + "100000000000000000000,0,1,0.5,0\n", "state 10^20"),
        "csv_bigstate.csv": (
            header + rows + "1000000000,0,1,0.5,0\n",
            "state 10^9 (|S| inferred 10^9 + 1)",
        ),
        "csv_bigaction.csv": (header + rows + "0,1000000000,1,0.5,0\n", "action 10^9"),
        "csv_negaction.csv": (header + rows + "0,-1,1,0.5,0\n", "action -1"),
        "csv_badprob.csv": (
            "state,action_0,action_1,reward,next_state,behaviour_prob\n0,0,1,0.5,1,1.5\n1,1,0,1,0,0.5\n",
            "behaviour_prob 1.5",
        ),
        "csv_dupheader.csv": (
            "state,state,action_0,reward,next_state\n0,0,0,0.5,1\n",
            "a duplicated column",
        ),
        "csv_semicolon.csv": ((header + rows).replace(",", ";"), "semicolons, not commas"),
        "csv_ragged.csv": (header + rows + "1,0\n", "a short row"),
        "csv_noactions.csv": ("state,reward,next_state\n0,0.5,1\n", "no action columns"),
    }
    for name, (text, desc) in csv.items():
        (d / name).write_text(text, encoding="utf-8", newline="")
        what[name] = desc
    (d / "csv_utf16.csv").write_text(header + rows, encoding="utf-16")
    what["csv_utf16.csv"] = "UTF-16 text"
    (d / "csv_binary.csv").write_bytes(bytes(range(256)) * 4)
    what["csv_binary.csv"] = "binary bytes"
    (d / "garbage.parquet").write_bytes(b"PAR1" + bytes(range(200)) + b"PAR1")
    what["garbage.parquet"] = "junk between parquet magics"
    import pandas as pd

    pd.DataFrame(
        {"state": ["a", "b"], "action_0": [0, 1], "reward": [0.5, 1.0], "next_state": [1, 0]}
    ).to_parquet(d / "pq_strings.parquet")
    what["pq_strings.parquet"] = "states as strings"

    (d / "garbage.npz").write_bytes(b"not an npz at all")
    what["garbage.npz"] = "junk bytes"
    (d / "empty.npz").write_bytes(b"")
    what["empty.npz"] = "an empty file"
    np.savez(d / "foreign.npz", x=np.arange(3))
    what["foreign.npz"] = "an .npz without a format tag"
    (d / "notes.txt").write_text("hello\n")
    what["notes.txt"] = "a text file"
    (d / "adir.npz").mkdir(exist_ok=True)
    what["adir.npz"] = "a directory"
    (d / "adir.csv").mkdir(exist_ok=True)
    what["adir.csv"] = "a directory"
    (d / "fifo_in.csv").unlink(missing_ok=True)
    os.mkfifo(d / "fifo_in.csv")
    what["fifo_in.csv"] = "a FIFO nobody writes to"
    (d / "envmod.py").write_text(
        "def state_fn(observations, env):\n    return 0\n\n"
        "def bad_state_fn(observations, env):\n    return 99\n\n"
        "def raising(**kw):\n    raise RuntimeError('user code failed')\n\n"
        "def not_an_env(**kw):\n    return 42\n"
    )
    what["envmod.py"] = "user code for --env / --state-fn"
    return what


def _zip_bomb(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An .npz whose ``reward_factors`` member inflates to 256 MiB of zeros (1000x)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for k, v in arrays.items():
            if k == "reward_factors":
                continue
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(v), allow_pickle=False)
            z.writestr(f"{k}.npy", buf.getvalue())
        with z.open("reward_factors.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(
                fh, {"descr": "<f8", "fortran_order": False, "shape": (2**25,)}
            )
            chunk = bytes(2**24)
            for _ in range(2**28 // 2**24):
                fh.write(chunk)


#: Input files by role: (file, clearly invalid). "" is the empty path (the working directory).
INPUT_FILES: dict[str, tuple[tuple[str, bool], ...]] = {
    "common": (
        ("missing.npz", True),
        ("adir.npz", True),
        ("garbage.npz", True),
        ("empty.npz", True),
        ("foreign.npz", True),
        ("notes.txt", True),
        ("", True),
        ("fifo_in.csv", True),
    ),
    "mmdp": (
        ("mmdp.npz", False),
        ("mmdp3.npz", False),
        ("game.npz", False),
        ("dataset.npz", True),
        ("data.csv", True),
        ("model_nan.npz", True),
        ("model_inf.npz", True),
        ("model_complex.npz", True),
        ("model_complex2.npz", True),
        ("model_str.npz", True),
        ("model_int8.npz", True),
        ("model_structure.npz", True),
        ("model_version.npz", True),
        ("model_gamma.npz", True),
        ("model_gamma_nan.npz", True),
        ("model_negprob.npz", True),
        ("model_rank0.npz", True),
        ("model_shape.npz", True),
        ("model_missing.npz", True),
        ("model_bigreward.npz", True),
        ("model_extra.npz", False),
        ("model_bool.npz", True),
        ("model_format.npz", True),
        ("model_truncated.npz", True),
        ("model_bomb.npz", True),
    ),
    "data": (
        ("dataset.npz", False),
        ("data.csv", False),
        ("data.parquet", False),
        ("data_extra.csv", False),
        ("data_crlf.csv", False),
        ("data_bom.csv", False),
        ("mmdp.npz", True),
        ("ds_chain_neg.npz", True),
        ("ds_nan.npz", True),
        ("ds_state_oob.npz", True),
        ("ds_action_oob.npz", True),
        ("ds_short.npz", True),
        ("ds_version.npz", True),
        ("ds_nstates0.npz", True),
        ("ds_float.npz", True),
        ("ds_policy_nan.npz", True),
        ("ds_empty.npz", True),
        ("csv_empty.csv", True),
        ("csv_header.csv", True),
        ("csv_junk.csv", True),
        ("csv_negstate.csv", True),
        ("csv_floatstate.csv", True),
        ("csv_nanreward.csv", True),
        ("csv_infreward.csv", True),
        ("csv_missingcol.csv", True),
        ("csv_hugestate.csv", True),
        ("csv_bigstate.csv", False),
        ("csv_bigaction.csv", False),
        ("csv_negaction.csv", True),
        ("csv_badprob.csv", True),
        ("csv_dupheader.csv", True),
        ("csv_semicolon.csv", True),
        ("csv_ragged.csv", True),
        ("csv_noactions.csv", True),
        ("csv_utf16.csv", True),
        ("csv_binary.csv", True),
        ("garbage.parquet", True),
        ("pq_strings.parquet", True),
        ("adir.csv", True),
        ("missing.csv", True),
    ),
    "rewards": (
        ("R.npy", False),
        ("R_nan.npy", True),
        ("R_inf.npy", True),
        ("R_big.npy", True),
        ("R_neg.npy", True),
        ("R_shape.npy", True),
        ("R_0d.npy", True),
        ("R_complex.npy", True),
        ("R_str.npy", True),
        ("R_empty.npy", True),
        ("R_int.npy", False),
        ("R_obj.npy", True),
        ("R_text.npy", True),
        ("R_header.npy", True),
        ("R_sparse_big.npy", True),
        ("P.npy", True),
        ("missing.npy", True),
    ),
    "transitions": (
        ("P.npy", False),
        ("P_nan.npy", True),
        ("P_neg.npy", True),
        ("P_rows.npy", True),
        ("P_shape.npy", True),
        ("P_int.npy", True),
        ("P_empty.npy", True),
        ("R.npy", True),
        ("R_header.npy", True),
        ("R_obj.npy", True),
        ("missing.npy", True),
    ),
}

#: The role of every input option, by (command, dest).
INPUT_ROLE: dict[tuple[str, str], str] = {
    ("sample", "model"): "mmdp",
    ("estimate", "model"): "mmdp",
    ("run", "model"): "mmdp",
    ("plan", "model"): "plan-model",
    ("estimate", "data"): "data",
    ("fit", "data"): "data",
    ("import", "rewards"): "rewards",
    ("import", "transitions"): "transitions",
}


def input_files(command: str, dest: str) -> list[tuple[str, bool]]:
    role = INPUT_ROLE.get((command, dest), "data")
    if role == "plan-model":
        files = [
            *INPUT_FILES["mmdp"],
            ("fitted.npz", False),
            ("fitted_nogamma.npz", False),
        ]
    else:
        files = list(INPUT_FILES[role])
        if role == "mmdp":
            files.append(("fitted.npz", True))
    return [*files, *INPUT_FILES["common"]]


# ============================================================================ API targets
@dataclasses.dataclass(frozen=True)
class Spec:
    """What one parameter accepts, for the strategies and the 'clearly invalid' oracle.

    kind: int, float, choice, bool, rng, rank (int or "auto"), counts (int or ints),
    ints (sequence of ints), obj (a catalogue of objects), array, str, path-in, path-out,
    options (a ``**kwargs`` pseudo-parameter).
    """

    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    optional: bool = False
    choices: tuple[Any, ...] = ()
    catalogue: tuple[tuple[Any, bool, str], ...] = ()  # (value, invalid, label)
    base: Any = None  # array: the valid base value
    simplex: bool = False  # array: last axis sums to one
    nonneg: bool = False
    unit: bool = False  # array: entries in [0, 1]
    index_high: int | tuple[int, ...] | None = None  # int array: in [0, index_high) (per column)
    fixed_shape: bool = True
    nonempty: bool = True  # ints: an empty sequence is invalid


def I(low: int | None = 0, high: int | None = None, optional: bool = False) -> Spec:  # noqa: E743
    return Spec("int", low=low, high=high, optional=optional)


def Fl(
    low: float | None = None,
    high: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    optional: bool = False,
) -> Spec:
    return Spec("float", low=low, high=high, low_open=lo_open, high_open=hi_open, optional=optional)


def C(*choices: Any, optional: bool = False) -> Spec:
    return Spec("choice", choices=tuple(choices), optional=optional)


B = Spec("bool")
RNG = Spec("rng")
GAMMA = Fl(0.0, 1.0, hi_open=True)
GAMMA_OPT = Fl(0.0, 1.0, hi_open=True, optional=True)


def A(base: Any, **kw: Any) -> Spec:
    return Spec("array", base=np.asarray(base), **kw)


def O(*catalogue: tuple[Any, bool], optional: bool = False) -> Spec:  # noqa: E743
    items = tuple((v, bad, repr(v)) for v, bad in catalogue)
    if optional:
        items = ((None, False, "None"), *items)
    return Spec("obj", catalogue=items, optional=optional)


def ctx(name: str) -> Tok:
    return Tok("ctx", name)


_JUNK_OBJECTS = ((None, True), ("x", True), (3, True), (1.5, True), ([], True), ({}, True))
MODEL = O(
    (ctx("mmdp"), False),
    (ctx("cpmodel"), False),
    (ctx("tabular"), False),
    (ctx("game"), False),
    (ctx("dataset"), True),
    (ctx("q"), True),
    (ctx("mmdp3"), False),
    *_JUNK_OBJECTS,
)
MMDP_OBJ = O(
    (ctx("mmdp"), False),
    (ctx("game"), False),
    (ctx("mmdp3"), False),
    (ctx("cpmodel"), True),
    (ctx("tabular"), True),
    (ctx("dataset"), True),
    *_JUNK_OBJECTS,
)
DATASET = O(
    (ctx("dataset"), False),
    (ctx("dataset3"), False),
    (ctx("dataset_tiny"), False),
    (ctx("dataset_logged"), False),
    (ctx("mmdp"), True),
    (ctx("cpmodel"), True),
    *_JUNK_OBJECTS,
)
Q = O(
    (ctx("q"), False),
    (ctx("q3"), False),
    (ctx("q_nan"), True),
    (ctx("cp"), True),
    ([], True),
    ([None], True),
    ([3], True),
    ("q", True),
    (None, True),
)
CP = O(
    (ctx("cp"), False),
    (ctx("cp_b"), False),
    (ctx("cp3"), False),
    (ctx("cp_nan"), True),
    (ctx("cp_inf"), True),
    (ctx("cp_ragged"), True),
    (ctx("cp_1d"), True),
    (ctx("q"), True),
    (None, True),
    ("cp", True),
    (3, True),
    ((None, None), True),
    ((np.ones(1), []), True),
)
CALLBACK = O((ctx("noop"), False), ("x", True), (3, True), optional=True)
POLICY = A(np.full((2, 2, 2), 0.5), simplex=True, nonneg=True)
CP_MODEL_INIT = O(
    (ctx("cpmodel"), False),
    (ctx("tabular"), True),
    (ctx("mmdp"), True),
    ("x", True),
    (3, True),
    optional=True,
)


@dataclasses.dataclass(frozen=True)
class Target:
    func: str  # dotted path, called as func(**kwargs) (func(*kwargs["*"]) when varargs)
    base: Mapping[str, Any]
    params: Mapping[str, Spec]
    related: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    nan_ok: tuple[str, ...] = ()  # result paths that may hold NaN
    path_params: tuple[str, ...] = ()
    varargs: bool = False


def _tm(name: str) -> str:
    return f"tesseract_mb.{name}"


#: Lemma 1's and Theorem 3's f: a positive float or an array of them (one per (s, u)).
F_VALUES = O(
    (1.0, False),
    (0.5, False),
    (1e-300, False),
    ([0.5, 2.0], False),
    (np.array([[1.0, 0.9]]), False),
    (0.0, True),
    (-1.0, True),
    (math.nan, True),
    (math.inf, True),
    ("0.5", True),
    ([0.5, -1.0], True),
    ([[0.5], [1.0, 2.0]], True),
    (None, True),
    (10**400, True),
    (1 + 1j, True),
)

_MODEL_POLICY = {"model": ("policy",), "policy": ("model",)}
_MMDP_POLICY = {"mmdp": ("policy",), "policy": ("mmdp",)}
_DS_NAN = ("behaviour_prob",)


#: mmdp.npz's MMDP as arrays (the MMDP constructor's base arguments).
def _mmdp_fields() -> dict[str, Any]:
    from tesseract_mb import generate_mmdp

    m = generate_mmdp(2, 2, 2, rng=0)
    return {
        "reward_weights": np.array(m.reward_weights),
        "reward_factors": tuple(np.array(f) for f in m.reward_factors),
        "transition_weights": np.array(m.transition_weights),
        "transition_factors": tuple(np.array(f) for f in m.transition_factors),
        "next_state_factors": np.array(m.next_state_factors),
        "gamma": 0.9,
        "reward_rank": int(m.reward_rank),
        "transition_rank": int(m.transition_rank),
        "structure": "custom",
    }


def _factor_tuple(base: tuple[np.ndarray, ...]) -> Spec:
    bad = [
        (tuple(np.where(f == f.max(), np.nan, f) for f in base), True, "factors with NaN"),
        (base[:1], True, "one factor fewer"),
        ((*base, base[0]), True, "one factor more"),
        (tuple(f[:, :1] for f in base), False, "one action per agent"),
        (tuple(f[..., :1] for f in base), True, "one component fewer"),
        ((-base[0], *base[1:]), True, "the first factor negated"),
        (list(base), False, "a list, not a tuple"),
        (np.stack(base), True, "one stacked array"),
        ((), True, "no factors"),
        (None, True, "None"),
        ("x", True, "'x'"),
    ]
    return Spec("obj", catalogue=((base, False, "the base factors"), *bad))


def _api_targets() -> dict[str, Target]:
    mf = _mmdp_fields()
    ds_base = {
        "states": np.array([0, 1, 1, 0]),
        "actions": np.array([[0, 1], [1, 0], [1, 1], [0, 0]]),
        "rewards": np.array([0.5, 1.0, 0.0, 0.25]),
        "next_states": np.array([1, 1, 0, 0]),
    }
    cpf = {
        "weights": np.array([1.0, 0.5]),
        "factors": [
            np.array([[1.0, 0.0], [0.5, 1.0]]),
            np.array([[1.0, 2.0], [0.0, 1.0], [1.0, 1.0]]),
        ],
    }
    t: dict[str, Target] = {}
    t["generate_mmdp"] = Target(
        _tm("generate_mmdp"),
        {
            "n_agents": 2,
            "n_actions": 2,
            "n_states": 2,
            "reward_rank": 2,
            "transition_rank": 2,
            "gamma": 0.9,
            "structure": "mixture",
            "min_prob": 1e-3,
            "rng": 0,
        },
        {
            "n_agents": I(1),
            "n_actions": I(1),
            "n_states": I(1),
            "reward_rank": I(1),
            "transition_rank": I(1),
            "gamma": GAMMA,
            "structure": C("mixture", "independent", "shared"),
            "min_prob": Fl(0.0, 0.5, hi_open=True),
            "rng": RNG,
        },
        related={"n_states": ("min_prob",)},
    )
    t["tensor_game"] = Target(
        _tm("tensor_game"),
        {"n_agents": 2, "n_actions": 2, "rank": 1, "rng": 0, "max_entries": 10**8},
        {
            "n_agents": I(1),
            "n_actions": I(1),
            "rank": I(1),
            "rng": RNG,
            "max_entries": I(1, optional=True),
        },
        related={"n_agents": ("max_entries",), "n_actions": ("max_entries",)},
    )
    t["sample_transitions"] = Target(
        _tm("sample_transitions"),
        {
            "mmdp": ctx("mmdp"),
            "policy": POLICY.base,
            "n_samples": 20,
            "n_chains": None,
            "burn_in": 5,
            "reward_noise": "bernoulli",
            "noise_scale": 0.1,
            "initial_states": None,
            "rng": 0,
            "progress": False,
        },
        {
            "mmdp": MMDP_OBJ,
            "policy": POLICY,
            "n_samples": I(1),
            "n_chains": I(1, optional=True),
            "burn_in": I(0),
            "reward_noise": C("bernoulli", "gaussian", "none"),
            "noise_scale": Fl(0.0),
            "initial_states": A(np.zeros(20, dtype=int), index_high=2, optional=True),
            "rng": RNG,
            "progress": B,
        },
        related={**_MMDP_POLICY, "n_samples": ("n_chains",), "initial_states": ("n_chains",)},
        nan_ok=_DS_NAN,
    )
    t["estimate_model"] = Target(
        _tm("estimate_model"),
        {
            "dataset": ctx("dataset"),
            "reward_rank": 1,
            "transition_rank": 2,
            "method": "als",
            "n_folds": 5,
            "fold_mode": "contiguous",
            "rule": "ball",
            "eps": None,
            "holdout": 0.2,
            "slice_rank": None,
            "gamma": None,
            "init": None,
            "project": True,
            "max_rank": 6,
            "reward_loss": "squared",
            "n_jobs": 1,
            "rng": 0,
        },
        {
            "dataset": DATASET,
            "reward_rank": Spec("rank"),
            "transition_rank": Spec("rank"),
            "method": C("als", "als-mom", "rtpm"),
            "n_folds": I(3),
            "fold_mode": C("random", "contiguous", "chains"),
            "rule": C("ball", "cluster"),
            "eps": Fl(0.0, lo_open=True, optional=True),
            "holdout": Fl(0.0, 0.5, lo_open=True),
            "slice_rank": I(1, optional=True),
            "gamma": GAMMA_OPT,
            "init": CP_MODEL_INIT,
            "project": B,
            "max_rank": I(1),
            "reward_loss": C("squared", "huber"),
            "n_jobs": I(1, 1024),
            "rng": RNG,
        },
        related={
            "reward_rank": ("transition_rank",),
            "transition_rank": ("reward_rank",),
            "rule": ("eps",),
            "init": ("reward_rank", "transition_rank"),
        },
    )
    from tesseract_mb.estimators.registry import ESTIMATORS

    t["fit_model"] = Target(
        _tm("fit_model"),
        {
            "method": "tabular",
            "dataset": ctx("dataset"),
            "reward_rank": None,
            "transition_rank": None,
            "gamma": None,
            "init": None,
            "n_jobs": 1,
            "rng": 0,
        },
        {
            "method": C(*ESTIMATORS),
            "dataset": DATASET,
            "reward_rank": Spec("rank", optional=True),
            "transition_rank": I(1, optional=True),
            "gamma": GAMMA_OPT,
            "init": O((ctx("tabular"), False), ("x", True), (3, True), optional=True),
            "n_jobs": I(1, 1024),
            "rng": RNG,
            "**options": Spec(
                "options",
                catalogue=(
                    ({"reward_fill": "mean"}, False, "reward_fill='mean'"),
                    ({"reward_fill": "bogus"}, True, "reward_fill='bogus'"),
                    ({"transition_fill": 3}, True, "transition_fill=3"),
                    ({"no_such_option": 1}, True, "no_such_option=1"),
                    ({"max_rank": 3}, True, "max_rank=3 (an als option)"),
                ),
            ),
        },
        related={"method": ("reward_rank", "transition_rank")},
    )
    t["fit_tabular"] = Target(
        _tm("fit_tabular"),
        {
            "dataset": ctx("dataset"),
            "reward_fill": "zero",
            "transition_fill": "uniform",
            "gamma": None,
        },
        {
            "dataset": DATASET,
            # a number is a documented fill (e.g. pessimistic -1 for unseen joint actions)
            "reward_fill": Spec("choice", choices=("zero", "mean"), low=-1e300, high=1e300),
            "transition_fill": C("uniform", "marginal", "zero"),
            "gamma": GAMMA_OPT,
        },
    )
    t["evaluate_policy"] = Target(
        _tm("evaluate_policy"),
        {"model": ctx("mmdp"), "policy": POLICY.base, "gamma": None},
        {"model": MODEL, "policy": POLICY, "gamma": GAMMA_OPT},
        related={**_MODEL_POLICY, "model": ("policy", "gamma")},
    )
    t["policy_iteration"] = Target(
        _tm("policy_iteration"),
        {
            "model": ctx("mmdp"),
            "gamma": None,
            "policy": None,
            "max_iter": 100,
            "exact_max_entries": 10**6,
            "n_restarts": 16,
            "rng": 0,
        },
        {
            "model": MODEL,
            "gamma": GAMMA_OPT,
            "policy": dataclasses.replace(POLICY, optional=True),
            "max_iter": I(1),
            "exact_max_entries": I(1),
            "n_restarts": I(1),
            "rng": RNG,
        },
        related={"model": ("gamma",), "policy": ("model",)},
    )
    t["bellman_iteration"] = Target(
        _tm("bellman_iteration"),
        {
            "model": ctx("mmdp"),
            "policy": POLICY.base,
            "rank": 2,
            "gamma": None,
            "n_iter": 3,
            "tol": None,
            "q0": None,
            "state_weights": None,
            "max_iter_projection": 20,
            "track_errors": True,
            "rng": 0,
        },
        {
            "model": MODEL,
            "policy": POLICY,
            "rank": I(1),
            "gamma": GAMMA_OPT,
            "n_iter": I(1),
            "tol": Fl(0.0, optional=True),
            "q0": O(
                (ctx("q"), False),
                (ctx("q3"), False),
                (ctx("q_nan"), True),
                ([], True),
                ("x", True),
                optional=True,
            ),
            "state_weights": A(np.ones(2), nonneg=True, optional=True),
            "max_iter_projection": I(1),
            "track_errors": B,
            "rng": RNG,
        },
        related={**_MODEL_POLICY, "model": ("policy", "gamma")},
    )
    t["bellman_operator"] = Target(
        _tm("bellman_operator"),
        {"model": ctx("mmdp"), "q": ctx("q"), "policy": POLICY.base, "gamma": None},
        {"model": MODEL, "q": Q, "policy": POLICY, "gamma": GAMMA_OPT},
        related={"model": ("policy", "q", "gamma"), "q": ("model",), "policy": ("model",)},
    )
    t["greedy_actions"] = Target(
        _tm("greedy_actions"),
        {"q": ctx("q"), "exact_max_entries": 10**6, "n_restarts": 16, "max_rounds": 100, "rng": 0},
        {"q": Q, "exact_max_entries": I(1), "n_restarts": I(1), "max_rounds": I(1), "rng": RNG},
    )
    t["improve_policy"] = Target(
        _tm("improve_policy"),
        {
            "q": ctx("q"),
            "kind": "greedy",
            "epsilon": 0.1,
            "temperature": 1.0,
            "exact_max_entries": 10**6,
            "n_restarts": 16,
            "actions": None,
            "rng": 0,
        },
        {
            "q": Q,
            "kind": C("greedy", "epsilon-greedy", "softmax"),
            "epsilon": Fl(0.0, 1.0),
            "temperature": Fl(0.0, lo_open=True),
            "exact_max_entries": I(1),
            "n_restarts": I(1),
            "actions": A(np.array([[0, 1], [1, 0]]), index_high=2, optional=True),
            "rng": RNG,
        },
        related={"actions": ("q",)},
    )
    t["project_rank"] = Target(
        _tm("project_rank"),
        {
            "cp": ctx("q0"),
            "rank": 1,
            "init": None,
            "n_restarts": 1,
            "max_iter": 50,
            "tol": 1e-14,
            "rng": 0,
        },
        {
            "cp": CP,
            "rank": I(1),
            "init": O(
                (ctx("cp_rank1"), False),
                (ctx("cp_nan"), True),
                (ctx("cp3"), True),
                ("x", True),
                optional=True,
            ),
            "n_restarts": I(1),
            "max_iter": I(1),
            "tol": Fl(0.0, lo_open=True),
            "rng": RNG,
        },
        related={"init": ("rank", "cp")},
    )
    t["run_tesseract"] = Target(
        _tm("run_tesseract"),
        {
            "env": ctx("mmdp"),
            "gamma": None,
            "judge": None,
            "n_episodes": 1,
            "episode_length": 2,
            "n_chains": 5,
            "reset": False,
            "reward_rank": None,
            "transition_rank": None,
            "q_rank": None,
            "internal_iterations": 2,
            "delta": None,
            "method": "tabular",
            "method_options": None,
            "warm_start": True,
            "behaviour": "epsilon-greedy",
            "temperature": 0.1,
            "reward_noise": "bernoulli",
            "exact_max_entries": 10**6,
            "n_jobs": 1,
            "rng": 0,
            "callback": None,
        },
        {
            "env": O(
                (ctx("mmdp"), False),
                (ctx("game"), False),
                (ctx("env"), False),
                (ctx("dataset"), True),
                (ctx("cpmodel"), True),
                *_JUNK_OBJECTS,
            ),
            "gamma": GAMMA_OPT,
            "judge": O(
                (ctx("mmdp"), False),
                (ctx("mmdp3"), True),
                (ctx("cpmodel"), True),
                ("x", True),
                optional=True,
            ),
            "n_episodes": I(1),
            "episode_length": I(1),
            "n_chains": I(1),
            "reset": B,
            "reward_rank": Spec("rank", optional=True),
            "transition_rank": Spec("rank", optional=True),
            "q_rank": I(1, optional=True),
            "internal_iterations": I(1),
            "delta": Fl(0.0, 0.5, lo_open=True, optional=True),
            "method": C(*ESTIMATORS),
            "method_options": O(
                ({}, False),
                ({"reward_fill": "mean"}, False),
                ({"reward_fill": "bogus"}, True),
                ({"no_such_option": 1}, True),
                ("x", True),
                (3, True),
                ([("a", 1)], True),
                optional=True,
            ),
            "warm_start": B,
            "behaviour": C("epsilon-greedy", "softmax"),
            "temperature": Fl(0.0, lo_open=True),
            "reward_noise": C("bernoulli", "gaussian", "none"),
            "exact_max_entries": I(1),
            "n_jobs": I(1, 1024),
            "rng": RNG,
            "callback": CALLBACK,
        },
        related={
            "judge": ("env",),
            "reward_rank": ("transition_rank", "method"),
            "transition_rank": ("reward_rank", "method"),
            "method_options": ("reward_fill", "no_such_option", "method"),
            "env": ("gamma",),
        },
        nan_ok=("regret", "history"),
    )
    t["Dataset.from_arrays"] = Target(
        _tm("Dataset.from_arrays"),
        {
            **ds_base,
            "n_states": None,
            "n_actions": None,
            "episode": None,
            "behaviour_prob": None,
            "reward_noise": "unknown",
        },
        {
            "states": A(ds_base["states"], index_high=10**6),
            "actions": A(ds_base["actions"], index_high=10**6),
            "rewards": A(ds_base["rewards"]),
            "next_states": A(ds_base["next_states"], index_high=10**6),
            "n_states": I(1, optional=True),
            "n_actions": Spec("counts", optional=True),
            "episode": A(np.array([0, 0, 1, 1]), optional=True),
            "behaviour_prob": A(np.full(4, 0.25), nonneg=True, unit=True, optional=True),
            "reward_noise": C("unknown", "bernoulli", "gaussian", "none"),
        },
        related={
            "n_states": ("states", "next_states"),
            "n_actions": ("actions",),
            "states": ("n_states",),
            "next_states": ("n_states",),
            "actions": ("n_actions",),
        },
        nan_ok=_DS_NAN,
    )
    t["uniform_policy"] = Target(
        _tm("uniform_policy"),
        {"n_states": 2, "n_agents": 2, "n_actions": 2},
        {"n_states": I(1), "n_agents": I(1), "n_actions": Spec("counts")},
        related={"n_actions": ("n_agents",)},
    )
    t["random_policy"] = Target(
        _tm("random_policy"),
        {
            "n_states": 2,
            "n_agents": 2,
            "n_actions": 2,
            "delta": 0.0,
            "concentration": 1.0,
            "rng": 0,
        },
        {
            "n_states": I(1),
            "n_agents": I(1),
            "n_actions": Spec("counts"),
            "delta": Fl(0.0, 0.5),
            "concentration": Fl(0.0, lo_open=True),
            "rng": RNG,
        },
        related={"n_actions": ("n_agents", "delta")},
    )
    t["deterministic_policy"] = Target(
        _tm("deterministic_policy"),
        {"actions": np.array([[0, 1], [1, 0]]), "n_actions": 2},
        {
            "actions": A(np.array([[0, 1], [1, 0]]), index_high=2, fixed_shape=False),
            "n_actions": Spec("counts"),
        },
        related={"n_actions": ("actions",), "actions": ("n_actions",)},
    )
    t["check_policy"] = Target(
        _tm("check_policy"),
        {
            "policy": POLICY.base,
            "n_states": 2,
            "n_agents": 2,
            "n_actions": 2,
            "action_counts": None,
            "name": "policy",
        },
        {
            "policy": POLICY,
            "n_states": I(1, optional=True),
            "n_agents": I(1, optional=True),
            "n_actions": I(1, optional=True),
            "action_counts": Spec("ints", optional=True, low=1),
            "name": Spec("str"),
        },
        related={
            "n_states": ("policy",),
            "n_agents": ("policy",),
            "n_actions": ("policy",),
            "action_counts": ("policy",),
        },
    )
    t["joint_probability"] = Target(
        _tm("joint_probability"),
        {"policy": POLICY.base, "states": np.array([0, 1]), "actions": np.array([[0, 1], [1, 1]])},
        {
            "policy": POLICY,
            "states": A(np.array([0, 1]), index_high=2),
            "actions": A(np.array([[0, 1], [1, 1]]), index_high=2),
        },
        related={
            "states": ("actions", "policy"),
            "actions": ("states", "policy"),
            "policy": ("states", "actions"),
        },
    )
    for name in ("expected_rewards", "state_transition_matrix"):
        t[name] = Target(
            _tm(name),
            {"mmdp": ctx("mmdp"), "policy": POLICY.base},
            {"mmdp": MMDP_OBJ, "policy": POLICY},
            related=_MMDP_POLICY,
        )
    t["stationary_distribution"] = Target(
        _tm("stationary_distribution"),
        {"transition_matrix": np.array([[0.9, 0.1], [0.2, 0.8]])},
        {"transition_matrix": A(np.array([[0.9, 0.1], [0.2, 0.8]]), simplex=True, nonneg=True)},
    )
    t["model_errors"] = Target(
        _tm("model_errors"),
        {"mmdp": ctx("mmdp"), "estimate": ctx("cpmodel")},
        {"mmdp": MMDP_OBJ, "estimate": MODEL},
        related={"mmdp": ("estimate",), "estimate": ("mmdp",)},
    )
    t["heldout_report"] = Target(
        _tm("heldout_report"),
        {
            "dataset": ctx("dataset"),
            "methods": ["tabular"],
            "holdout": 0.1,
            "reward_rank": None,
            "transition_rank": None,
            "options": None,
            "n_jobs": 1,
            "rng": 0,
        },
        {
            "dataset": DATASET,
            "methods": O(
                (["tabular"], False),
                (["tabular", "als"], False),
                ([], True),
                (["foo"], True),
                ("tabular", True),
                (None, True),
                ([3], True),
            ),
            "holdout": Fl(0.0, 0.5, lo_open=True),
            "reward_rank": I(1, optional=True),
            "transition_rank": I(1, optional=True),
            "options": O(
                ({}, False),
                ({"tabular": {"reward_fill": "mean"}}, False),
                ({"tabular": {"reward_fill": "bogus"}}, True),
                ({"foo": {}}, True),
                ("x", True),
                optional=True,
            ),
            "n_jobs": I(1, 1024),
            "rng": RNG,
        },
        related={
            "options": ("reward_fill", "foo", "methods"),
            "methods": ("method", "reward_rank", "transition_rank"),
            "dataset": ("holdout",),
        },
    )
    t["score_heldout"] = Target(
        _tm("score_heldout"),
        {
            "train": ctx("dataset"),
            "test": ctx("dataset"),
            **{k: v for k, v in t["heldout_report"].base.items() if k != "dataset"},
        },
        {
            "train": DATASET,
            "test": DATASET,
            "methods": t["heldout_report"].params["methods"],
            "holdout": Fl(0.0, 1.0, lo_open=True, hi_open=True),
            "reward_rank": I(1, optional=True),
            "transition_rank": I(1, optional=True),
            "options": t["heldout_report"].params["options"],
            "n_jobs": I(1, 1024),
            "rng": RNG,
        },
        related={
            **{k: t["heldout_report"].related[k] for k in ("options", "methods")},
            "train": ("test",),
            "test": ("train",),
        },
    )
    rng = np.random.default_rng(0)
    r = rng.random((2, 2, 2))
    p = rng.random((2, 2, 2, 2))
    p /= p.sum(-1, keepdims=True)
    t["import_dense"] = Target(
        _tm("import_dense"),
        {
            "rewards": r,
            "transitions": p,
            "gamma": 0.9,
            "action_counts": None,
            "layout": "auto",
            "rescale_rewards": False,
            "max_entries": 10**7,
        },
        {
            "rewards": A(r, unit=True),
            "transitions": A(p, simplex=True, nonneg=True),
            "gamma": GAMMA,
            "action_counts": Spec("ints", optional=True, low=1),
            "layout": C("auto", "tensor", "mdptoolbox"),
            "rescale_rewards": B,
            "max_entries": I(1, optional=True),
        },
        related={
            "rewards": ("transitions",),
            "transitions": ("rewards",),
            "action_counts": ("rewards", "transitions", "layout"),
            "layout": ("rewards", "transitions", "action_counts"),
        },
    )
    t["lemma1_bound"] = Target(
        _tm("lemma1_bound"),
        {"f": 1.0, "eps": 0.1, "n_states": 2},
        {"f": F_VALUES, "eps": Fl(0.0), "n_states": I(1)},
    )
    t["theorem1_bound"] = Target(
        _tm("theorem1_bound"),
        {"reward_rank": 2, "transition_rank": 2, "n_states": 2},
        {"reward_rank": I(1), "transition_rank": I(1), "n_states": I(1)},
    )
    t["theorem2_terms"] = Target(
        _tm("theorem2_terms"),
        {
            "mmdp": ctx("mmdp"),
            "policy": POLICY.base,
            "eps": 0.1,
            "delta": 0.1,
            "c1": 1.0,
            "c2": 1.0,
            "rank": None,
        },
        {
            "mmdp": MMDP_OBJ,
            "policy": POLICY,
            "eps": Fl(0.0, lo_open=True),
            "delta": Fl(0.0, 1.0, lo_open=True, hi_open=True),
            "c1": Fl(0.0, lo_open=True),
            "c2": Fl(0.0, lo_open=True),
            "rank": I(1, optional=True),
        },
        related={**_MMDP_POLICY, "rank": ("k1", "k2")},
        # documented: inf when M is, when Delta underflows (tiny c1) or a term overflows
        nan_ok=(".n0", ".m_folds", ".n1", ".n2", ".n3"),
    )
    t["theorem3_bound"] = Target(
        _tm("theorem3_bound"),
        {"f": 1.0, "eps": 0.1, "n_states": 2, "gamma": 0.9, "first_term": True},
        {"f": F_VALUES, "eps": Fl(0.0), "n_states": I(1), "gamma": GAMMA, "first_term": B},
    )
    t["transition_tv"] = Target(
        _tm("transition_tv"),
        {"truth": ctx("mmdp"), "estimate": ctx("cpmodel"), "policy": None, "max_entries": 10**6},
        {
            "truth": MMDP_OBJ,
            "estimate": MODEL,
            "policy": dataclasses.replace(POLICY, optional=True),
            "max_entries": I(1, optional=True),
        },
        related={"truth": ("estimate", "policy"), "estimate": ("truth",), "policy": ("truth",)},
    )
    t["evaluation_error"] = Target(
        _tm("evaluation_error"),
        {
            "truth": ctx("mmdp"),
            "estimate": ctx("cpmodel"),
            "policy": POLICY.base,
            "gamma": None,
            "max_entries": 10**6,
        },
        {
            "truth": MMDP_OBJ,
            "estimate": MODEL,
            "policy": POLICY,
            "gamma": GAMMA_OPT,
            "max_entries": I(1, optional=True),
        },
        related={
            "truth": ("estimate", "policy"),
            "estimate": ("truth", "gamma"),
            "policy": ("truth",),
        },
    )
    t["rank_certificate"] = Target(
        _tm("rank_certificate"),
        {"mmdp": ctx("mmdp"), "policy": POLICY.base, "rtol": 1e-11, "max_entries": 10**6},
        {
            "mmdp": MMDP_OBJ,
            "policy": POLICY,
            "rtol": Fl(0.0, lo_open=True),
            "max_entries": I(1, optional=True),
        },
        related=_MMDP_POLICY,
    )
    t["samples_to_accuracy"] = Target(
        _tm("samples_to_accuracy"),
        {
            "method": "tabular",
            "n_agents": 2,
            "n_actions": 2,
            "rank": 1,
            "target": 0.5,
            "seeds": 1,
            "start": None,
            "max_samples": 64,
            "growth": 2.0,
            "rng": 0,
        },
        {
            "method": C("als", "rtpm", "tabular"),
            "n_agents": I(2),
            "n_actions": I(2),
            "rank": I(1),
            "target": Fl(0.0, lo_open=True),
            "seeds": I(1),
            "start": I(1, optional=True),
            "max_samples": I(1, optional=True),
            "growth": Fl(1.0, lo_open=True),
            "rng": RNG,
        },
        related={"start": ("max_samples",), "max_samples": ("start",), "rank": ("n_actions",)},
        nan_ok=("needed", "error"),
    )
    t["scaling_sweep"] = Target(
        _tm("scaling_sweep"),
        {
            "axis": "actions",
            "values": [2, 3],
            "fixed": 2,
            "methods": ("tabular",),
            "rank": 1,
            "target": 0.5,
            "seeds": 1,
            "growth": 2.0,
            "rng": 0,
            "progress": None,
        },
        {
            "axis": C("actions", "agents"),
            "values": Spec("ints", low=2),
            "fixed": I(2),
            "methods": O(
                (("tabular",), False),
                (("tabular", "als"), False),
                ((), True),
                (("foo",), True),
                ("tabular", True),
                (None, True),
            ),
            "rank": I(1),
            "target": Fl(0.0, lo_open=True),
            "seeds": I(1),
            "growth": Fl(1.0, lo_open=True),
            "rng": RNG,
            "progress": CALLBACK,
        },
        related={"methods": ("method",)},
        nan_ok=("needed", "exponent", "error"),
    )
    from tesseract_mb.checks import CHECK_NAMES

    t["run_check"] = Target(
        _tm("run_check"),
        {
            "name": "theorem1",
            "quick": True,
            "instances": 1,
            "seed": 0,
            "agents": [2],
            "actions": [2],
            "states": [2],
            "estimators": None,
            "bound": None,
            "n_iter": None,
            "exponent_tol": 0.25,
            "progress": None,
        },
        {
            "name": C(*CHECK_NAMES),
            "quick": B,
            "instances": I(1, optional=True),
            "seed": I(0),
            "agents": Spec("ints", low=1, optional=True),
            "actions": Spec("ints", low=1, optional=True),
            "states": Spec("ints", low=1, optional=True),
            "estimators": O(
                (["tabular"], False), ([], True), (["foo"], True), ("tabular", True), optional=True
            ),
            "bound": O(("x", True), (3, True), optional=True),
            "n_iter": I(1, optional=True),
            "exponent_tol": Fl(0.0),
            "progress": O(("x", True), (3, True), optional=True),
        },
        related={
            "estimators": ("estimator",),
            "name": ("agents", "actions", "states", "estimators", "n_iter"),
            "agents": ("n_agents",),
            "actions": ("n_actions",),
            "states": ("n_states",),
        },
        nan_ok=("tightness", "extra", "rows"),
    )
    for save, load, obj, fname, kind in (
        ("save_mmdp", "load_mmdp", MMDP_OBJ, "mmdp.npz", "mmdp"),
        ("save_dataset", "load_dataset", DATASET, "dataset.npz", "dataset"),
        ("save_model", "load_model", MODEL, "fitted.npz", "model"),
    ):
        arg = "dataset" if kind == "dataset" else ("mmdp" if kind == "mmdp" else "model")
        base_obj = {"mmdp": ctx("mmdp"), "dataset": ctx("dataset"), "model": ctx("cpmodel")}[kind]
        params: dict[str, Spec] = {arg: obj, "path": Spec("path-out", choices=(".npz",))}
        base: dict[str, Any] = {arg: base_obj, "path": Tok("out", "x.npz")}
        if save == "save_model":
            base.update({"n_samples": None, "seed": None, "metadata": None})
            params.update(
                {
                    "n_samples": I(0, optional=True),
                    "seed": I(0, optional=True),
                    "metadata": O(
                        ({"a": 1}, False),
                        ({"a": np.nan}, True),
                        ({"a": object()}, True),
                        ("x", True),
                        ({1: 2}, True),
                        optional=True,
                    ),
                }
            )
        t[save] = Target(_tm(save), base, params, path_params=("path",), nan_ok=_DS_NAN)
        mmdp_ok = {f for f, bad in INPUT_FILES["mmdp"] if not bad}
        valid_in = {
            "mmdp": mmdp_ok,
            "dataset": {"dataset.npz"},
            "model": {*mmdp_ok, "fitted.npz", "fitted_nogamma.npz"},
        }[kind]
        names = [f for f, _ in (*INPUT_FILES["mmdp"], *INPUT_FILES["data"], *INPUT_FILES["common"])]
        cat = tuple(
            (Tok("in", f), f not in valid_in, f)
            for f in dict.fromkeys([*names, "fitted.npz", "fitted_nogamma.npz"])
        )
        t[load] = Target(
            _tm(load),
            {"path": Tok("in", fname)},
            {"path": Spec("path-in", catalogue=cat)},
            path_params=("path",),
            nan_ok=_DS_NAN,
        )
    data_cat = tuple(
        (Tok("in", f), bad, f) for f, bad in (*INPUT_FILES["data"], *INPUT_FILES["common"])
    )
    t["read_transitions"] = Target(
        _tm("read_transitions"),
        {
            "path": Tok("in", "data.csv"),
            "columns": None,
            "n_states": None,
            "n_actions": None,
            "reward_noise": "unknown",
            "format": None,
        },
        {
            "path": Spec("path-in", catalogue=data_cat),
            "columns": O(
                ("state=state", False),
                ({"state": "state"}, False),
                ("foo", True),
                ("=", True),
                ("state=", True),
                ("state=nosuch", True),
                ({"bogus": "state"}, True),
                (3, True),
            ),
            "n_states": I(1, optional=True),
            "n_actions": Spec("counts", optional=True),
            "reward_noise": C("unknown", "bernoulli", "gaussian", "none"),
            "format": C("csv", "parquet", "npz", optional=True),
        },
        related={
            "n_states": ("state", "next_state", "states"),
            "n_actions": ("action_0", "action_1", "actions"),
            "format": ("path",),
            "path": ("format",),
        },
        path_params=("path",),
        nan_ok=_DS_NAN,
    )
    t["write_transitions"] = Target(
        _tm("write_transitions"),
        {"dataset": ctx("dataset"), "path": Tok("out", "d.csv"), "format": None},
        {
            "dataset": DATASET,
            "path": Spec("path-out", choices=(".csv", ".parquet", ".npz")),
            "format": C("csv", "parquet", "npz", optional=True),
        },
        related={"format": ("path",), "path": ("format",)},
        path_params=("path",),
    )
    t["MMDP"] = Target(
        _tm("MMDP"),
        mf,
        {
            "reward_weights": A(mf["reward_weights"]),
            "reward_factors": _factor_tuple(mf["reward_factors"]),
            "transition_weights": A(mf["transition_weights"]),
            "transition_factors": _factor_tuple(mf["transition_factors"]),
            "next_state_factors": A(mf["next_state_factors"]),
            "gamma": GAMMA,
            "reward_rank": I(1),
            "transition_rank": I(1),
            "structure": C("mixture", "independent", "shared", "game", "custom"),
        },
        related={k: tuple(x for x in mf if x != k) for k in mf if k not in ("gamma", "structure")},
    )
    cp = {"cp": ctx("cp")}
    t["cp.make_cp"] = Target(
        _tm("cp.make_cp"),
        {**cpf, "name": "cp"},
        {
            "weights": Spec("array", base=cpf["weights"], optional=True),
            "factors": Spec(
                "obj",
                catalogue=(
                    (cpf["factors"], False, "the base factors"),
                    ([np.where(f > 0.9, np.nan, f) for f in cpf["factors"]], True, "NaN factors"),
                    ([cpf["factors"][0], cpf["factors"][1][:, :1]], True, "ragged ranks"),
                    ([], True, "[]"),
                    (None, True, "None"),
                    ([np.ones(2)], True, "a 1-d factor"),
                    (np.ones((2, 2)), True, "an array, not a list"),
                    ("ab", True, "'ab'"),
                ),
            ),
            "name": Spec("str"),
        },
        related={"weights": ("factors", "cp"), "factors": ("weights", "cp")},
    )
    t["cp.as_cp"] = Target(
        _tm("cp.as_cp"), {"cp": ctx("cp"), "name": "cp"}, {"cp": CP, "name": Spec("str")}
    )
    t["cp.random_cp"] = Target(
        _tm("cp.random_cp"),
        {"shape": (2, 3), "rank": 2, "rng": ctx("gen"), "nonnegative": False},
        {"shape": Spec("ints", low=1), "rank": I(1), "rng": Spec("rng"), "nonnegative": B},
    )
    t["cp.to_dense"] = Target(
        _tm("cp.to_dense"),
        {**cp, "max_entries": None},
        {"cp": CP, "max_entries": I(1, optional=True)},
        related={"cp": ("max_entries",)},
    )
    t["cp.from_dense"] = Target(
        _tm("cp.from_dense"),
        {
            "tensor": np.arange(6.0).reshape(2, 3),
            "rtol": 1e-12,
            "max_entries": 10**7,
            "name": "tensor",
        },
        {
            "tensor": A(np.arange(6.0).reshape(2, 3), fixed_shape=False),
            "rtol": Fl(0.0, 1.0, lo_open=True, hi_open=True),
            "max_entries": I(1, optional=True),
            "name": Spec("str"),
        },
        related={"tensor": ("max_entries",)},
    )
    t["cp.constant_cp"] = Target(
        _tm("cp.constant_cp"),
        {"value": 0.5, "shape": (2, 3), "last": None},
        {
            "value": Fl(),
            "shape": Spec("ints", low=1),
            "last": A(np.ones(3), optional=True, fixed_shape=False),
        },
        related={"last": ("shape",), "shape": ("last",)},
    )
    t["cp.contract"] = Target(
        _tm("cp.contract"),
        {**cp, "mode": 0, "vector": np.array([0.5, 0.5])},
        {"cp": CP, "mode": I(-2, 1), "vector": A(np.array([0.5, 0.5]))},
        related={"vector": ("mode", "cp"), "mode": ("vector", "cp"), "cp": ("vector", "mode")},
    )
    t["cp.evaluate"] = Target(
        _tm("cp.evaluate"),
        {**cp, "indices": np.array([[0, 1], [1, 2]])},
        {"cp": CP, "indices": A(np.array([[0, 1], [1, 2]]), index_high=(2, 3), fixed_shape=False)},
        related={"indices": ("cp",), "cp": ("indices",)},
    )
    t["cp.evaluate_fibers"] = Target(
        _tm("cp.evaluate_fibers"),
        {**cp, "indices": np.array([[0], [1]]), "mode": -1},
        {
            "cp": CP,
            "indices": A(np.array([[0], [1]]), index_high=2, fixed_shape=False),
            "mode": I(-2, 1),
        },
        related={"indices": ("cp", "mode"), "cp": ("indices",), "mode": ("indices",)},
    )
    for name in ("inner", "distance"):
        t[f"cp.{name}"] = Target(
            _tm(f"cp.{name}"),
            {"a": ctx("cp"), "b": ctx("cp_b")},
            {"a": CP, "b": CP},
            related={"a": ("b",), "b": ("a",)},
        )
    t["cp.relative_error"] = Target(
        _tm("cp.relative_error"),
        {"estimate": ctx("cp_b"), "truth": ctx("cp")},
        {"estimate": CP, "truth": CP},
        related={"estimate": ("truth",), "truth": ("estimate",)},
    )
    t["cp.inner_rank1"] = Target(
        _tm("cp.inner_rank1"),
        {**cp, "vectors": [np.array([1.0, 0.0]), np.array([0.0, 1.0, 0.0])]},
        {
            "cp": CP,
            "vectors": Spec(
                "obj",
                catalogue=(
                    ([np.array([1.0, 0.0]), np.array([0.0, 1.0, 0.0])], False, "the base vectors"),
                    ([np.array([1.0, 0.0])], True, "one vector"),
                    ([np.array([1.0, np.nan]), np.array([0.0, 1.0, 0.0])], True, "NaN"),
                    ([np.array([1.0, 0.0]), np.array([0.0, 1.0])], True, "wrong length"),
                    ([], True, "[]"),
                    (None, True, "None"),
                    ("ab", True, "'ab'"),
                ),
            ),
        },
        related={"vectors": ("cp",), "cp": ("vectors",)},
    )
    t["cp.norm"] = Target(_tm("cp.norm"), dict(cp), {"cp": CP})
    structural = dataclasses.replace(  # the rank and shape of a CP with NaN weights are defined
        CP,
        catalogue=tuple(
            (v, bad and label not in ("<ctx:cp_nan>", "<ctx:cp_inf>"), label)
            for v, bad, label in CP.catalogue
        ),
    )
    for name in ("cp_rank", "cp_shape"):
        t[f"cp.{name}"] = Target(_tm(f"cp.{name}"), dict(cp), {"cp": structural})
    t["cp.scale"] = Target(_tm("cp.scale"), {**cp, "c": 2.0}, {"cp": CP, "c": Fl()})
    t["cp.max_entry"] = Target(
        _tm("cp.max_entry"),
        {**cp, "max_entries": 10**8, "chunk": 2**20},
        {"cp": CP, "max_entries": I(1, optional=True), "chunk": I(1)},
        related={"cp": ("max_entries",)},
    )
    t["cp.check_dense_size"] = Target(
        _tm("cp.check_dense_size"),
        {"shape": (2, 3), "max_entries": None, "what": "tensor"},
        {
            "shape": Spec("ints", low=0, nonempty=False),
            "max_entries": I(0, optional=True),
            "what": Spec("str"),
        },
        related={"shape": ("max_entries", "entries"), "max_entries": ("shape", "entries")},
    )
    t["cp.concatenate"] = Target(
        _tm("cp.concatenate"),
        {"*": (ctx("cp"), ctx("cp_b"))},
        {
            "*": Spec(
                "obj",
                catalogue=(
                    ((ctx("cp"), ctx("cp_b")), False, "two CPs"),
                    ((ctx("cp"),), False, "one CP"),
                    ((), True, "nothing"),
                    ((ctx("cp"), ctx("cp3")), True, "different shapes"),
                    ((ctx("cp"), None), True, "a None"),
                    ((ctx("cp"), ctx("cp_nan")), True, "a NaN CP"),
                ),
            )
        },
        related={"*": ("cps", "cp", "concatenate")},
        varargs=True,
    )
    coords = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    t["estimators.als.fit_cp_als"] = Target(
        _tm("estimators.als.fit_cp_als"),
        {
            "coords": coords,
            "values": np.array([1.0, 2.0, 2.0, 4.0]),
            "shape": (2, 2),
            "rank": 1,
            "counts": None,
            "ridge": 1e-9,
            "simplex_rows": False,
            "init": "svd",
            "n_restarts": 1,
            "max_iter": 50,
            "tol": 1e-8,
            "extrapolate": True,
            "solver": "als",
            "rng": 0,
        },
        {
            "coords": A(coords, index_high=2),
            "values": A(np.array([1.0, 2.0, 2.0, 4.0]), fixed_shape=False),
            "shape": Spec("ints", low=1),
            "rank": I(1),
            "counts": A(np.ones(4), nonneg=True, optional=True),
            "ridge": Fl(0.0),
            "simplex_rows": B,
            "init": O(
                ("svd", False),
                ("random", False),
                (ctx("cp_init"), False),
                ("bogus", True),
                (ctx("cp_nan"), True),
                (3, True),
                (None, True),
            ),
            "n_restarts": I(1),
            "max_iter": I(1),
            "tol": Fl(0.0, lo_open=True),
            "extrapolate": B,
            "solver": C("als", "lm"),
            "rng": RNG,
        },
        related={
            "coords": ("values", "shape", "counts"),
            "values": ("coords", "simplex_rows"),
            "shape": ("coords",),
            "counts": ("coords", "values"),
            "simplex_rows": ("values",),
            "init": ("rank", "shape"),
            "solver": ("simplex_rows", "values"),
        },
    )
    return t


class _LazyTargets(dict):  # type: ignore[type-arg]
    """`API_TARGETS`, built on first use (it imports the package)."""

    def _fill(self) -> None:
        if not dict.__len__(self):
            self.update(_api_targets())

    def __getitem__(self, k: str) -> Target:
        self._fill()
        return dict.__getitem__(self, k)

    def __iter__(self):  # type: ignore[no-untyped-def]
        self._fill()
        return dict.__iter__(self)

    def __len__(self) -> int:
        self._fill()
        return dict.__len__(self)

    def keys(self):  # type: ignore[no-untyped-def]
        self._fill()
        return dict.keys(self)

    def items(self):  # type: ignore[no-untyped-def]
        self._fill()
        return dict.items(self)


API_TARGETS: dict[str, Target] = _LazyTargets()


# ============================================================================ the child's side
class Context:
    """The objects API cases take (``Tok("ctx", name)``), built once in the server."""

    def __init__(self) -> None:
        import tesseract_mb as tm
        from tesseract_mb import cp as cpm
        from tesseract_mb.environment import MMDPEnvironment

        self.tm = tm
        m = tm.generate_mmdp(2, 2, 2, rng=0)
        m3 = tm.generate_mmdp(3, 2, 3, rng=1)
        u = tm.uniform_policy(2, 2, 2)
        ds = tm.sample_transitions(m, u, 200, rng=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cpmodel = tm.estimate_model(ds, reward_rank=1, transition_rank=2, rng=0)
        q = list(tm.evaluate_policy(m, u).q)
        w = np.array([1.0, 0.5])
        f = [np.array([[1.0, 0.0], [0.5, 1.0]]), np.array([[1.0, 2.0], [0.0, 1.0], [1.0, 1.0]])]
        self.objects: dict[str, Any] = {
            "mmdp": m,
            "mmdp3": m3,
            "game": tm.tensor_game(2, 2, 1, rng=0),
            "dataset": ds,
            "dataset3": tm.sample_transitions(m3, tm.uniform_policy(3, 3, 2), 100, rng=0),
            "dataset_tiny": tm.sample_transitions(m, u, 3, rng=0),
            "dataset_logged": tm.Dataset.from_arrays(
                [0, 1, 1, 0], [[0, 1], [1, 0], [1, 1], [0, 0]], [0.5, 1.0, 0.0, 0.25], [1, 1, 0, 0]
            ),
            "cpmodel": cpmodel,
            "tabular": tm.fit_tabular(ds, gamma=0.9),
            "q": q,
            "q3": list(tm.evaluate_policy(m3, tm.uniform_policy(3, 3, 2)).q),
            "q_nan": [cpm.CPTensor((np.array(q[0].weights) * np.nan, list(q[0].factors))), *q[1:]],
            "q0": q[0],
            "cp": cpm.make_cp(w, f),
            "cp_b": cpm.make_cp(np.array([0.3, 2.0]), [f[0] * 0.5, f[1] + 1]),
            "cp3": cpm.make_cp(None, [np.ones((2, 1)), np.ones((3, 1)), np.ones((4, 1))]),
            "cp_rank1": cpm.make_cp(None, [np.ones((2, 1)), np.ones((2, 1)), np.ones((2, 1))]),
            "cp_init": cpm.make_cp(None, [np.ones((2, 1)), np.ones((2, 1))]),
            "cp_nan": cpm.CPTensor((np.array([np.nan, 1.0]), [f[0], f[1]])),
            "cp_inf": cpm.CPTensor((np.array([np.inf, 1.0]), [f[0], f[1]])),
            "cp_ragged": (w, [f[0], f[1][:, :1]]),
            "cp_1d": (w, [np.ones(2), np.ones(3)]),
            "gen": np.random.default_rng(0),
            "noop": _noop,
            "env": MMDPEnvironment(m),
        }

    def get(self, name: str) -> Any:
        return self.objects[name]


def _noop(*args: Any, **kwargs: Any) -> None:
    return None


def _child_value(v: Any, c: Context, files: Path, out: Path) -> Any:
    if isinstance(v, Tok):
        if v.kind == "ctx":
            if v.name == "gen":
                return np.random.default_rng(0)
            return c.get(v.name)
        if v.kind == "in":
            return str(files / v.name) if v.name else ""
        if v.kind == "out":
            return str(out / v.name)
        return str(out / SPECIAL_OUT[v.kind])
    if isinstance(v, tuple):
        return tuple(_child_value(x, c, files, out) for x in v)
    if isinstance(v, list):
        return [_child_value(x, c, files, out) for x in v]
    return v


def _func(path: str) -> Callable[..., Any]:
    import importlib

    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for p in parts[i:]:
            obj = getattr(obj, p)
        return obj  # type: ignore[no-any-return]
    raise ImportError(path)


#: Result fields documented to hold NaN or inf: unknown behaviour probabilities, and the
#: ridges of CPModel diagnostics (inf: the constant tensor won; nan: not fitted).
NAN_OK = ("behaviour_prob", "_ridges")


def _nonfinite(obj: Any, nan_ok: Sequence[str], path: str = "result", depth: int = 0) -> str | None:
    """The path to the first NaN or infinity in a result (None if none)."""
    if depth > 6 or any(k in path for k in (*nan_ok, *NAN_OK)):
        return None
    if isinstance(obj, bool | str | bytes | type(None)):
        return None
    if isinstance(obj, float | np.floating | complex | np.complexfloating):
        return None if np.isfinite(obj) else f"{path} = {obj!r}"
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and obj.size and not np.all(np.isfinite(obj)):
            return f"{path} (array {obj.shape}) with {np.count_nonzero(~np.isfinite(obj))} NaN/inf"
        if obj.dtype.kind == "O":
            for i, x in enumerate(obj.flat[:200]):
                bad = _nonfinite(x, nan_ok, f"{path}[{i}]", depth + 1)
                if bad:
                    return bad
        return None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for fld in dataclasses.fields(obj):
            bad = _nonfinite(getattr(obj, fld.name, None), nan_ok, f"{path}.{fld.name}", depth + 1)
            if bad:
                return bad
        return None
    if type(obj).__name__ == "CPTensor":
        return _nonfinite(
            [obj.weights, *obj.factors], nan_ok, f"{path}(weights, factors)", depth + 1
        )
    if isinstance(obj, Mapping):
        for k, x in list(obj.items())[:200]:
            bad = _nonfinite(x, nan_ok, f"{path}[{k!r}]", depth + 1)
            if bad:
                return bad
        return None
    if isinstance(obj, list | tuple):
        for i, x in enumerate(list(obj)[:200]):
            bad = _nonfinite(x, nan_ok, f"{path}[{i}]", depth + 1)
            if bad:
                return bad
        return None
    return None


def _exc_facts(exc: BaseException) -> dict[str, Any]:
    tb = traceback.extract_tb(exc.__traceback__)
    frames = [f for f in tb if "fuzz_cases" not in f.filename]
    where = " <- ".join(
        f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(frames[-4:])
    )
    return {
        "type": type(exc).__name__,
        "mro": [k.__name__ for k in type(exc).__mro__],
        "msg": " ".join(str(exc).split())[:1500],
        "where": where,
    }


def _snapshot(d: Path) -> dict[str, tuple[int, int, int, int]]:
    out = {}
    for p in d.iterdir():
        st = os.lstat(p)
        out[p.name] = (st.st_mode, st.st_ino, st.st_size, st.st_mtime_ns)
    return out


def _make_specials(out: Path) -> None:
    os.mkfifo(out / SPECIAL_OUT["fifo"])
    (out / "target.bin").write_bytes(b"keep me")
    (out / SPECIAL_OUT["symlink"]).symlink_to(out / "target.bin")
    (out / SPECIAL_OUT["outdir"]).mkdir()
    (out / SPECIAL_OUT["file"]).write_bytes(b"old")
    (out / "realdir").mkdir()
    (out / SPECIAL_OUT["linkdir"]).symlink_to(out / "realdir")


def _check_specials(out: Path) -> list[str]:
    bad = []
    if not (out / SPECIAL_OUT["fifo"]).is_fifo():
        bad.append(f"the FIFO {SPECIAL_OUT['fifo']} was replaced")
    link = out / SPECIAL_OUT["symlink"]
    if not link.is_symlink():
        bad.append(f"the symlink {SPECIAL_OUT['symlink']} was replaced")
    if (out / "target.bin").read_bytes() != b"keep me":
        bad.append("the symlink's target was overwritten")
    if not (out / SPECIAL_OUT["outdir"]).is_dir() or (out / SPECIAL_OUT["outdir"]).is_symlink():
        bad.append(f"the directory {SPECIAL_OUT['outdir']} was replaced")
    if not (out / SPECIAL_OUT["linkdir"]).is_symlink():
        bad.append("the directory symlink was replaced")
    return bad


def _leftovers(out: Path) -> list[str]:
    found = []
    for root, _dirs, names in os.walk(out):
        for n in names:
            if n.endswith(".tmp") and n.startswith("."):
                found.append(str(Path(root, n).relative_to(out)))
    return found


def _run_in_child(case: CliCase | ApiCase, c: Context, files: Path, out: Path) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    os.chdir(out)
    _make_specials(out)
    before = _snapshot(files)
    start = time.perf_counter()
    if isinstance(case, CliCase):
        facts = _run_cli(case, files, out)
    else:
        facts = _run_api(case, c, files, out)
    facts["seconds"] = time.perf_counter() - start
    clobbered = _check_specials(out)
    after = _snapshot(files)
    for name in sorted(set(before) | set(after)):
        if before.get(name) != after.get(name):
            clobbered.append(f"the input file {name} was changed or removed")
    facts["clobbered"] = clobbered
    facts["leftover"] = _leftovers(out)
    return facts


def _run_cli(case: CliCase, files: Path, out: Path) -> dict[str, Any]:
    from tesseract_mb.cli import main

    argv = resolve_argv(case.argv, str(files), str(out))
    sys.path.insert(0, str(files))  # the user's own module (envmod.py) next to its data
    obuf, ebuf = io.BytesIO(), io.BytesIO()
    stdout = io.TextIOWrapper(obuf, encoding="utf-8", errors="surrogateescape", write_through=True)
    stderr = io.TextIOWrapper(ebuf, encoding="utf-8", errors="backslashreplace", write_through=True)
    exc_facts = None
    code: Any = None
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException as exc:  # noqa: BLE001 - the point: what escaped main
            exc_facts = _exc_facts(exc)
        finally:
            stdout.flush()
            stderr.flush()
    return {
        "exit": code,
        "stdout": obuf.getvalue().decode("utf-8", "replace")[-6000:],
        "stderr": ebuf.getvalue().decode("utf-8", "replace")[-6000:],
        "exc": exc_facts,
        "argv": argv,
    }


def _run_api(case: ApiCase, c: Context, files: Path, out: Path) -> dict[str, Any]:
    t = API_TARGETS[case.target]
    func = _func(t.func)
    kwargs = dict(t.base)
    if case.param.startswith("**"):
        kwargs.update(case.value)
    else:
        kwargs[case.param] = case.value
    kwargs = {k: _child_value(v, c, files, out) for k, v in kwargs.items()}
    path_value = kwargs.get(case.param) if case.param in t.path_params else None
    exc_facts = None
    result = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            try:
                result = func(*kwargs["*"]) if t.varargs else func(**kwargs)
            except BaseException as exc:  # noqa: BLE001
                exc_facts = _exc_facts(exc)
    facts: dict[str, Any] = {
        "exc": exc_facts,
        "path_value": path_value if isinstance(path_value, str) else None,
        "warnings": [(w.category.__name__, str(w.message)[:300]) for w in caught],
    }
    if exc_facts is None:
        facts["nonfinite"] = _nonfinite(result, t.nan_ok)
        facts["result"] = _short(result, 200)
    return facts


# ============================================================================ the server
def _send(fd: int, obj: Any) -> None:
    data = pickle.dumps(obj)
    os.write(fd, struct.pack("<Q", len(data)))
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _recv(fd: int, deadline: float | None = None) -> Any:
    def read(n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([fd], [], [], left)[0]:
                    raise TimeoutError
            chunk = os.read(fd, n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return buf

    (size,) = struct.unpack("<Q", read(8))
    return pickle.loads(read(size))


def _vm_bytes() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def _rss_mb_of(usage: resource.struct_rusage) -> float:
    return usage.ru_maxrss / 1024.0


def serve() -> None:
    """The case server: reads (case, files dir, out dir) requests on stdin, answers facts."""
    proto_in = os.dup(0)
    proto_out = os.dup(1)
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(2, 1)  # stray prints of the server go to its log (stderr)
    os.environ.setdefault("MPLBACKEND", "Agg")
    warnings.simplefilter("default")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    import tesseract_mb.cli  # noqa: F401
    import tesseract_mb.envs  # noqa: F401
    import tesseract_mb.experiments  # noqa: F401

    with contextlib.suppress(Exception):
        import pettingzoo.classic.rps_v2  # noqa: F401
    c = Context()
    _ = len(API_TARGETS)
    base_rss = _rss_mb_of(resource.getrusage(resource.RUSAGE_SELF))
    _send(proto_out, {"ready": True, "pid": os.getpid()})
    while True:
        try:
            req = _recv(proto_in)
        except EOFError:
            return
        case, files, out = req["case"], Path(req["files"]), Path(req["out"])
        timeout = float(req.get("timeout", TIMEOUT))
        _send(proto_out, _fork_case(case, c, files, out, base_rss, timeout))
        shutil.rmtree(out, ignore_errors=True)


def _fork_case(
    case: CliCase | ApiCase,
    c: Context,
    files: Path,
    out: Path,
    base_rss: float,
    timeout: float = TIMEOUT,
) -> dict[str, Any]:
    r, w = os.pipe()
    hang_file = out.parent / f".{out.name}.stack"
    out.mkdir(parents=True, exist_ok=True)
    limit = _vm_bytes() + MEMORY_MB * 2**20
    pid = os.fork()
    if pid == 0:  # the child
        try:
            os.close(r)
            os.setpgid(0, 0)
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
            resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
            hf = open(hang_file, "w")  # noqa: SIM115
            faulthandler.dump_traceback_later(timeout, exit=True, file=hf)
            facts = _run_in_child(case, c, files, out)
            faulthandler.cancel_dump_traceback_later()
            _send(w, facts)
        except BaseException as exc:  # noqa: BLE001
            with contextlib.suppress(BaseException):
                _send(w, {"crash": "the case runner failed: " + _exc_text(_exc_facts(exc))})
        os._exit(0)
    os.close(w)
    deadline = time.monotonic() + timeout + 10
    facts: dict[str, Any] | None = None
    try:
        facts = _recv(r, deadline)
    except (TimeoutError, EOFError, pickle.UnpicklingError, struct.error):
        facts = None
    finally:
        os.close(r)
    if facts is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)
    _, status, usage = os.wait4(pid, 0)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)  # whatever the case started (e.g. a Dask cluster)
    stack = ""
    with contextlib.suppress(OSError):
        stack = hang_file.read_text()
        hang_file.unlink()
    if facts is None:
        if stack.strip():
            frames = [ln.strip() for ln in stack.splitlines() if ln.strip().startswith("File")]
            inner = [f for f in frames if "fuzz_cases" not in f][:6]
            facts = {"hang": True, "stack": " <- ".join(inner), "timeout": timeout}
        elif os.WIFSIGNALED(status):
            sig = os.WTERMSIG(status)
            facts = {"crash": f"killed by signal {sig} ({signal.Signals(sig).name})"}
        else:
            facts = {
                "hang": True,
                "stack": "(no stack: killed at the deadline)",
                "timeout": timeout,
            }
    facts["rss_growth_mb"] = max(0.0, _rss_mb_of(usage) - base_rss)
    return facts


class Runner:
    """The test's end of a case server (one per test process, restarted if it dies)."""

    def __init__(self, files: Path, work: Path) -> None:
        self.files, self.work = files, work
        self.proc: subprocess.Popen[bytes] | None = None
        self.n = 0
        self.log = work / "server.log"

    def start(self) -> None:
        env = {
            **os.environ,
            "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "MPLBACKEND": "Agg",
            "PYTHONHASHSEED": "0",
            "TQDM_DISABLE": "0",
        }
        env.pop("PYTEST_XDIST_WORKER", None)
        env.pop("PYTEST_CURRENT_TEST", None)
        self._log = open(self.log, "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, str(HERE / "fuzz_cases.py"), "serve"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            env=env,
            cwd=self.work,
        )
        assert self.proc.stdout is not None
        try:
            ready = _recv(self.proc.stdout.fileno(), time.monotonic() + 120)
        except (TimeoutError, EOFError) as exc:
            self.close()
            tail = self.log.read_text(errors="replace")[-3000:]
            raise RuntimeError(f"the case server did not start:\n{tail}") from exc
        assert ready.get("ready"), ready

    def run(self, case: CliCase | ApiCase, timeout: float = TIMEOUT) -> dict[str, Any]:
        if self.proc is None or self.proc.poll() is not None:
            self.start()
        assert self.proc is not None
        assert self.proc.stdin is not None
        assert self.proc.stdout is not None
        self.n += 1
        out = self.work / f"case{self.n}"
        try:
            req = {"case": case, "files": str(self.files), "out": str(out), "timeout": timeout}
            _send(self.proc.stdin.fileno(), req)
            return _recv(self.proc.stdout.fileno(), time.monotonic() + timeout + 60)  # type: ignore[no-any-return]
        except (TimeoutError, EOFError, BrokenPipeError, OSError) as exc:
            self.close()
            return {"crash": f"the case server died ({type(exc).__name__}); see {self.log}"}

    def close(self) -> None:
        if self.proc is not None:
            for stream in (self.proc.stdin, self.proc.stdout):
                with contextlib.suppress(Exception):
                    stream.close()  # type: ignore[union-attr]
            with contextlib.suppress(Exception):
                self.proc.kill()
            with contextlib.suppress(Exception):
                self.proc.wait(10)
            self.proc = None
        with contextlib.suppress(Exception):
            self._log.close()


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    import fuzz_cases  # the classes pickled by the tests live in this module, not __main__

    fuzz_cases.serve()
