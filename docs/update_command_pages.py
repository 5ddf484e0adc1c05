"""Run the command pages' blocks; re-write what they print into the pages.

``OPENBLAS_NUM_THREADS=1 python docs/update_command_pages.py`` runs every ```bash block
(``tesseract-mb ...`` lines) and ```python block of each page in COMMAND_PAGES, in page order,
in an empty directory, and replaces the ```text block that follows each of them with what it
printed. ``tests/test_docs.py`` runs the pages through the same :func:`run_page` and checks the
committed ```text blocks against a fresh run, timings aside.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

DOCS = Path(__file__).resolve().parent
COMMAND_PAGES = ("own-data.md", "own-env.md", "large-datasets.md")
FENCE = re.compile(r"^```(\w+)[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


@dataclass(frozen=True)
class Ran:
    """One ```bash or ```python block run: its text, what it printed, the ```text after it."""

    body: str
    printed: str
    shown: re.Match[str] | None  # the ```text block that follows, if any


def run_page(page: Path, workdir: Path) -> list[Ran]:
    """Run ``page``'s bash and python blocks in ``workdir``, in order, in one namespace."""
    from tesseract_mb.cli import main

    text = page.read_text(encoding="utf-8")
    blocks = list(FENCE.finditer(text))
    namespace: dict[str, object] = {"__name__": f"docs_{page.stem.replace('-', '_')}"}
    ran: list[Ran] = []
    here = Path.cwd()
    os.chdir(workdir)
    try:
        for i, block in enumerate(blocks):
            lang, body = block.group(1), block.group(2)
            printed = io.StringIO()
            if lang == "python":
                with contextlib.redirect_stdout(printed):
                    exec(compile(body, f"{page.name} [block {i}]", "exec"), namespace)
            elif lang == "bash":
                for line in body.strip().splitlines():
                    argv = shlex.split(line, comments=True)
                    if argv[0] != "tesseract-mb":
                        raise ValueError(f"{page.name}: {line!r} is not a tesseract-mb command")
                    with contextlib.redirect_stdout(printed):
                        code = main(argv[1:])
                    if code != 0:
                        raise RuntimeError(f"{page.name}: {line!r} exited {code}")
            else:
                continue
            follows = i + 1 < len(blocks) and blocks[i + 1].group(1) == "text"
            ran.append(Ran(body.strip(), printed.getvalue(), blocks[i + 1] if follows else None))
    finally:
        os.chdir(here)
    return ran


def update(page: Path) -> None:
    """Replace each shown ```text block of ``page`` with what its command prints now."""
    text = page.read_text(encoding="utf-8")
    with tempfile.TemporaryDirectory() as work:
        ran = run_page(page, Path(work))
    for r in reversed([r for r in ran if r.shown is not None]):
        assert r.shown is not None
        new = "```text\n" + r.printed.rstrip() + "\n```"
        text = text[: r.shown.start()] + new + text[r.shown.end() :]
    page.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    warnings.simplefilter("ignore")
    for name in COMMAND_PAGES:
        update(DOCS / name)
