"""Regenerate docs/cli.md from the commands' --help texts: ``python docs/gen_cli.py``.

tests/test_cli.py checks that the committed page equals what this script writes.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

COMMANDS = (
    "generate",
    "sample",
    "estimate",
    "fit",
    "plan",
    "import",
    "run",
    "check",
    "experiment",
)
PAGE = Path(__file__).with_name("cli.md")

#: The fuzz suite's measured numbers (tests/test_fuzz.py), kept with the page.
FUZZ = """
## Bad input: the fuzz suite

Every command's options and every public function's parameters are fuzzed with bad input by
`tests/test_fuzz.py` (cases built by `tests/fuzz_cases.py`): a valid command line or call with
one option or parameter changed to a value drawn by hypothesis (valid values, huge integers such
as 10^20 and 2^63, negative numbers, 0, NaN, inf, empty and junk strings, complex, string and
ragged arrays, missing files, directories, FIFOs, symlinks, damaged model and data files). Each
case runs in a forked child with a time bound (20 s; 10 s in CI) and 3 GiB of address space and
must end in success with finite output, or in an error that names what was changed (the CLI:
exit 2 and one `tesseract-mb COMMAND: error: ...` line, no traceback; exits 3 and 4 for memory
and overflow). It fails on a traceback, a hang, a clearly invalid value accepted, a message that
does not name the parameter, NaN or inf in a result, a late memory blow-up, a crash, an output
that replaced a non-regular file, a temporary file left behind, or a RuntimeWarning.

- CI profile (part of `python3 -m pytest`): 89 tests, 824 cases (derandomized: the same every
  run), 28 s on 2 cores (`python3 -m pytest tests/test_fuzz.py -n 2`), none failing.
- Slow profile, `python3 -m pytest -m slow tests/test_fuzz.py
  -p no:randomly -n 2` (12 min on 2 cores; `FUZZ_REPORT=report.json` writes the counts):
  **11 833 cases, 0 tracebacks, 0 hangs, 0 invalid inputs accepted, 0 unnamed messages, 0
  non-finite results, 0 crashes, 0 clobbered files, 0 leftovers** (the final run; its `run`
  and `sample` targets re-run after valid counts that are minutes of work were capped, see
  `COSTLY` in `tests/test_fuzz.py`):

| target | cases | succeeded | rejected naming the parameter | exit 3 or 4 (memory, overflow) |
|---|---|---|---|---|
| generate | 713 | 157 | 556 | 0 |
| sample | 642 | 149 | 493 | 0 |
| estimate | 750 | 239 | 510 | 1 |
| fit | 696 | 163 | 532 | 1 |
| plan | 697 | 223 | 474 | 0 |
| import | 519 | 87 | 432 | 0 |
| run | 747 | 235 | 512 | 0 |
| check | 299 | 79 | 220 | 0 |
| experiment | 111 | 40 | 71 | 0 |
| global options | 8 | 2 | 6 | 0 |
| 66 public functions | 6651 | 2289 | 4362 | 0 |

Of the API rejections, 36 name another parameter than the one changed, counted apart (class
`related`) for review: each is a mismatch between two given parameters whose message names
the other side with the sizes it was checked against (a policy shaped for another model: "The
'policy' parameter must have shape (3, 3, 2) (|S|, n, |U|; n_states=3, action_counts=(2, 2,
2))"), or a parameter the changed value makes necessary ("The estimator 'als' needs
'reward_rank' and 'transition_rank'"). The two cases in the last column ended in the
documented one-line exit 3 or 4 instead of a size guard's exit 2; the report keeps counts,
not their command lines. Reaching zero took four rounds of fixes (issue 15): huge integers
overflowing `float()` in the validators; complex, string and ragged arrays accepted or refused
with numpy's unnamed message; unbounded iteration, burn-in, episode and seed counts; a FIFO
input that blocked; Theorem 2's terms overflowing for a subnormal eps; a quadratic
re-validation in Algorithm 1's dataset.
"""


def render() -> str:
    env = dict(os.environ, COLUMNS="100")
    out = [
        "# Command line",
        "",
        "Generated from `tesseract-mb COMMAND --help` by `python docs/gen_cli.py`; every "
        "command also takes `--seed`, `--json` and `--quiet`.",
        "",
    ]
    for cmd in ("", *COMMANDS):  # "": the top-level help (commands, --debug, exit statuses)
        text = subprocess.run(
            [sys.executable, "-m", "tesseract_mb.cli", *([cmd] if cmd else []), "--help"],
            capture_output=True,
            text=True,
            env=env,
            check=True,
        ).stdout.rstrip()
        title = f"tesseract-mb {cmd}" if cmd else "tesseract-mb (exit statuses)"
        out += [f"## {title}", "", "```text", text, "```", ""]
    out += [FUZZ.strip(), ""]
    return "\n".join(out)


if __name__ == "__main__":
    PAGE.write_text(render())
