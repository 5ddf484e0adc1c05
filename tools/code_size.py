"""Functions over a screen and modules over 700 lines (issue 16's house rules).

A function's size is its code lines: neither blank, nor comment-only, nor its docstring. A
module's size is its line count. A module or function may exceed the limit when a comment
``# size: <why>`` in its first lines (a module) or right above its ``def`` says why.

    python tools/code_size.py            # the offenders; exit status 1 if any
    python tools/code_size.py --all      # every function over 40 lines, for planning
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

MAX_FUNCTION = 60
MAX_MODULE = 700


def _docstring_lines(node: ast.AST) -> set[int]:
    body = getattr(node, "body", None)
    first = body[0] if body else None
    is_doc = isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
    if is_doc and isinstance(first.value.value, str):
        return set(range(first.lineno, (first.end_lineno or first.lineno) + 1))
    return set()


def function_sizes(path: Path) -> list[tuple[str, int, int, bool]]:
    """(qualified name, first line, code lines, excused) of every function in ``path``."""
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    out: list[tuple[str, int, int, bool]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                skip = _docstring_lines(child)
                for inner in ast.walk(child):
                    if inner is not child and isinstance(
                        inner, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
                    ):
                        skip |= _docstring_lines(inner)
                start = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                count = 0
                for no in range(child.lineno, child.end_lineno + 1):
                    s = lines[no - 1].strip()
                    if no in skip or not s or s.startswith("#"):
                        continue
                    count += 1
                above = lines[max(start - 3, 0) : start - 1]
                excused = any(a.strip().startswith("# size:") for a in above)
                out.append((name, child.lineno, count, excused))
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")

    visit(tree, "")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--all", action="store_true", help="list every function over 40 lines")
    ap.add_argument("root", nargs="?", default="tesseract_mb")
    args = ap.parse_args()
    bad = 0
    for path in sorted(Path(args.root).rglob("*.py")):
        n = len(path.read_text().splitlines())
        head = path.read_text().splitlines()[:30]
        excused = any(h.strip().startswith("# size:") for h in head)
        if n > MAX_MODULE:
            print(f"{path}: {n} lines{' (excused)' if excused else ''}")
            bad += not excused
        for name, line, size, ok in function_sizes(path):
            if size > MAX_FUNCTION or (args.all and size > 40):
                print(f"{path}:{line} {name}: {size} code lines{' (excused)' if ok else ''}")
                bad += size > MAX_FUNCTION and not ok
    print(f"{bad} over the limits")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
