"""The documentation's Python examples run: every ```python block of the tutorial pages.

The blocks of each page run in order in one namespace, as a reader pasting them into one
session would; a failure names the page and the block. The documentation site itself is
built by ``mkdocs build --strict`` in .ci/run (it needs docs/requirements.txt).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
import sys
from pathlib import Path
from typing import Any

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


# ---------------------------------------------------------------------- command pages
#: Pages whose ```bash blocks are commands to run in order in an empty directory and whose
#: ```python blocks run in the same directory, in page order; a block followed by a ```text
#: block must print its lines (in order, timings aside).
def _load_runner() -> Any:
    """docs/update_command_pages.py: the one runner of the command pages."""
    path = DOCS / "update_command_pages.py"
    spec = importlib.util.spec_from_file_location("update_command_pages", path)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


runner = _load_runner()
COMMAND_PAGES = runner.COMMAND_PAGES
FENCE = runner.FENCE
SECONDS = re.compile(r"\d+\.\d+ s\b")
RATE = re.compile(r"[\d.]+(e[+-]\d+)? rows/s\b")


def normalise(text: str) -> list[str]:
    """Lines without timings, dashes or runs of spaces: what a re-run must reproduce."""
    out: list[str] = []
    timed = False
    for raw in text.splitlines():
        line = RATE.sub("<r> rows/s", SECONDS.sub("<t> s", raw)).strip()
        if not line or set(line) == {"-"}:
            continue
        words = line.split()
        if words[-1] == "seconds":
            timed = True
        elif timed and len(words) > 1 and re.fullmatch(r"\d+\.\d+", words[-1]):
            words = words[:-1]  # the seconds column of a table
        else:
            timed = False
        out.append(" ".join(words))
    return out


def test_normalise_masks_timings() -> None:
    got = normalise("m  a  seconds\n------\nals  0.5  1.23\nfit in 4.56 s; done\n")
    assert got == ["m a seconds", "als 0.5", "fit in <t> s; done"]
    assert normalise("pass 1.50 s (2.3e+05 rows/s), 8.1 rows/s") == [
        "pass <t> s (<r> rows/s), <r> rows/s"
    ]


def run_command_page(page: Path, workdir: Path) -> list[tuple[str, list[str], list[str]]]:
    """Run a page's blocks in ``workdir``; (command block, expected lines, printed lines)."""
    return [
        (r.body, normalise(r.shown.group(2)) if r.shown else [], normalise(r.printed))
        for r in runner.run_page(page, workdir)
    ]


@pytest.mark.parametrize("name", COMMAND_PAGES)
@pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
    # PettingZoo 1.28 warns on importing its classic environments by module
    "ignore:The old environment creation API:DeprecationWarning",
)
def test_command_page_runs_and_prints_what_it_shows(name: str, tmp_path: Path) -> None:
    for commands, expected, printed in run_command_page(DOCS / name, tmp_path):
        it = iter(printed)
        missing = [line for line in expected if not any(line == got for got in it)]
        assert not missing, (
            f"docs/{name}: after\n{commands}\nthese lines were not printed (in order):\n"
            + "\n".join(missing)
            + "\nprinted:\n"
            + "\n".join(printed)
        )


@pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)
def test_readme_own_data_commands_run_as_written(tmp_path: Path) -> None:
    """The README's "Bring your own data" commands, in an empty directory."""
    readme = (DOCS.parent / "README.md").read_text(encoding="utf-8")
    section = readme.split("### Bring your own data", 1)[1]
    lang, body = FENCE.findall(section)[0]
    assert lang == "bash"
    page = tmp_path / "readme-block.md"
    page.write_text(f"```bash\n{body}```\n", encoding="utf-8")
    work = tmp_path / "work"
    work.mkdir()
    ((commands, _, printed),) = run_command_page(page, work)
    assert "fit --data logs.csv" in commands
    assert (work / "model.npz").is_file()
    assert (work / "policy.csv").is_file()
    # The numbers the README quotes next to these commands are the ones they print.
    quoted = re.search(
        r"held-out reward RMSE is ([\d.]+) against the tabular\s+baseline's "
        r"([\d.]+)",
        readme,
    )
    assert quoted is not None, "the README no longer quotes the held-out RMSEs"
    als, base = quoted.groups()
    assert any(line.startswith(f"als {als} ") for line in printed), printed
    assert any(line.startswith(f"baseline {base} ") for line in printed), printed
