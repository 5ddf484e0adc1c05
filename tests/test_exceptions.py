"""Every error and warning class lives in `tesseract_mb.exceptions`."""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest

import tesseract_mb
from tesseract_mb import exceptions

PACKAGE = Path(tesseract_mb.__file__).parent

#: Where each class is raised, and so also importable from (its first home).
RAISED_IN = {
    "ConvergenceWarning": ("tesseract_mb.estimators.als", "tesseract_mb.estimators"),
    "InsufficientDataWarning": ("tesseract_mb.estimators.model", "tesseract_mb.estimators"),
    "SuspectFitWarning": ("tesseract_mb.estimators.lm",),
    "DenseSizeError": ("tesseract_mb.cp", "tesseract_mb"),
    "InvalidParameterError": ("tesseract_mb._validation",),
    "SweepRunError": ("tesseract_mb.sweep",),
    "NonPositiveRowSumError": ("tesseract_mb.theory",),
    "TransitionFileError": ("tesseract_mb.logs",),
}


def _bases_are_exceptions(node: ast.ClassDef) -> bool:
    names = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
    return any(n.endswith(("Error", "Warning", "Exception")) for n in names)


def test_no_module_but_exceptions_defines_an_error_or_warning_class() -> None:
    found = []
    for path in PACKAGE.rglob("*.py"):
        if path.name == "exceptions.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            public = isinstance(node, ast.ClassDef) and not node.name.startswith("_")
            if public and _bases_are_exceptions(node):  # private control-flow signals may stay
                found.append(f"{path.relative_to(PACKAGE)}:{node.name}")
    assert not found, found


@pytest.mark.parametrize("name", exceptions.__all__)
def test_each_class_is_defined_once_and_reachable_where_raised(name: str) -> None:
    import importlib

    cls = getattr(exceptions, name)
    assert cls.__module__ == "tesseract_mb.exceptions"
    assert issubclass(cls, Exception) or issubclass(cls, Warning)
    for module in RAISED_IN[name]:
        assert getattr(importlib.import_module(module), name) is cls, module


def test_exceptions_cover_the_table() -> None:
    assert set(exceptions.__all__) == set(RAISED_IN)


def test_exceptions_module_imports_nothing_of_the_package() -> None:
    tree = ast.parse((PACKAGE / "exceptions.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0, "exceptions.py is the lowest module"
            assert not (node.module or "").startswith("tesseract_mb")


def test_the_planner_reaches_its_warning_without_importing_an_estimator() -> None:
    tree = ast.parse((PACKAGE / "planning.py").read_text())
    sources = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level}
    assert "exceptions" in sources
    assert not any((m or "").startswith("estimators") for m in sources), sources


def test_errors_with_fields_survive_pickling() -> None:
    err = exceptions.TransitionFileError("bad", path="x.csv", row=3, column="reward", line=4)
    back = pickle.loads(pickle.dumps(err))
    assert (str(back), back.path, back.row, back.column, back.line) == (
        "bad",
        "x.csv",
        3,
        "reward",
        4,
    )
    run = exceptions.SweepRunError("failed", {"n": 3}, 1, 7)
    assert (run.config, run.replicate, run.seed) == ({"n": 3}, 1, 7)
