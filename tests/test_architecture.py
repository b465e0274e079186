"""The core imports nothing from nuplan-devkit: only nuplan_te_planner/devkit/ touches it."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "nuplan_te_planner"


def _imported_modules(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


def test_only_the_devkit_package_imports_nuplan():
    offenders = [
        f"{path.relative_to(PACKAGE.parent)}: {module}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if "devkit" not in path.relative_to(PACKAGE).parts
        for module in _imported_modules(path)
        if module == "nuplan" or module.startswith("nuplan.")
    ]
    assert offenders == []


def test_the_core_does_not_import_the_devkit_adapter():
    offenders = [
        f"{path.relative_to(PACKAGE.parent)}: {module}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if path.relative_to(PACKAGE).parts[0] not in ("devkit", "cli.py")
        for module in _imported_modules(path)
        if module.startswith("nuplan_te_planner.devkit")
    ]
    assert offenders == []


def test_nothing_outside_the_benchmarks_imports_them():
    """The benchmarks (among them the agent-by-agent decoder, a Python loop over agents) stay off the planner's path."""
    offenders = [
        f"{path.relative_to(PACKAGE.parent)}: {module}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if path.relative_to(PACKAGE).parts[0] != "benchmarks"
        for module in _imported_modules(path)
        if module.startswith("nuplan_te_planner.benchmarks")
    ]
    assert offenders == []
