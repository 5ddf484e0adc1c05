"""Re-run the commands of the command pages and write what they print into the page.

``OPENBLAS_NUM_THREADS=1 python docs/update_command_pages.py`` runs every ```bash block of
each page of ``tests/test_docs.py``'s COMMAND_PAGES in an empty directory (its ```python
blocks too, in page order) and replaces the ```text block that follows each ```bash or ```python
block with what it prints. ``tests/test_docs.py`` checks the committed pages against a run,
timings aside.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import sys
import tempfile
import warnings
from pathlib import Path

DOCS = Path(__file__).resolve().parent
FENCE = re.compile(r"^```(\w+)[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def update(page: Path) -> None:
    from tesseract_mb.cli import main

    text = page.read_text(encoding="utf-8")
    blocks = list(FENCE.finditer(text))
    namespace: dict[str, object] = {"__name__": "docs_page"}
    replacements: list[tuple[int, int, str]] = []
    here = Path.cwd()
    with tempfile.TemporaryDirectory() as work:
        os.chdir(work)
        try:
            for i, block in enumerate(blocks):
                lang, body = block.group(1), block.group(2)
                printed = io.StringIO()
                if lang == "python":
                    with contextlib.redirect_stdout(printed):
                        exec(compile(body, f"{page.name} [block {i}]", "exec"), namespace)
                elif lang == "bash":
                    for line in body.strip().splitlines():
                        with contextlib.redirect_stdout(printed):
                            code = main(shlex.split(line, comments=True)[1:])
                        if code != 0:
                            raise SystemExit(f"{page.name}: {line!r} exited {code}")
                else:
                    continue
                if i + 1 < len(blocks) and blocks[i + 1].group(1) == "text":
                    nxt = blocks[i + 1]
                    new = "```text\n" + printed.getvalue().rstrip() + "\n```"
                    replacements.append((nxt.start(), nxt.end(), new))
        finally:
            os.chdir(here)
    for start, end, new in reversed(replacements):
        text = text[:start] + new + text[end:]
    page.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    sys.path.insert(0, str(DOCS.parent / "tests"))
    from test_docs import COMMAND_PAGES

    warnings.simplefilter("ignore")
    for name in COMMAND_PAGES:
        update(DOCS / name)
