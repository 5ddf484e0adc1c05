"""The documentation's Python examples run: every ```python block of the tutorial pages.

The blocks of each page run in order in one namespace, as a reader pasting them into one
session would; a failure names the page and the block. The documentation site itself is
built by ``mkdocs build --strict`` in .ci/run (it needs docs/requirements.txt).
"""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = ("getting-started.md", "tutorial.md")
# A fenced block opened by ```python at the start of a line, up to the closing fence.
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def python_blocks(page: Path) -> list[str]:
    """The ```python blocks of a Markdown page, in order."""
    return BLOCK.findall(page.read_text(encoding="utf-8"))


def test_block_extraction() -> None:
    text = "a\n```python\nx = 1\n```\n```bash\nls\n```\n```python\ny = x + 1\n```\n"
    assert BLOCK.findall(text) == ["x = 1\n", "y = x + 1\n"]


def test_the_tutorial_has_code() -> None:
    assert len(python_blocks(DOCS / "tutorial.md")) >= 8, "docs/tutorial.md lost its examples"


@pytest.mark.parametrize("name", PAGES)
def test_page_examples_run(name: str) -> None:
    page = DOCS / name
    namespace: dict[str, object] = {"__name__": f"docs_{page.stem.replace('-', '_')}"}
    for i, code in enumerate(python_blocks(page), start=1):
        compiled = compile(code, f"{page.name} [block {i}]", "exec")
        # Printed values are for the reader; swallow them so pytest output stays short.
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                exec(compiled, namespace)
            except Exception as exc:  # pragma: no cover - reported with the block
                pytest.fail(f"docs/{name}, python block {i} raised {exc!r}:\n{code}")
