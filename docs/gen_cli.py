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
    return "\n".join(out)


if __name__ == "__main__":
    PAGE.write_text(render())
