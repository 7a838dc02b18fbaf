"""Every import statement of a Python file, those inside functions included (the two structure
tests read the package through this one walk)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path


def import_statements(path: Path) -> Iterator[tuple[int, str, list[str]]]:
    """(line, module, names): ``import a.b`` -> (n, "a.b", []); ``from a import b, c`` -> (n, "a", ["b", "c"]).
    Relative imports are left out (the package uses none)."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module, [alias.name for alias in node.names]


def function_level_imports(path: Path) -> Iterator[tuple[int, str]]:
    """(line, module) of each import inside a function body."""
    for function in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(function):
                if isinstance(node, ast.Import):
                    yield node.lineno, node.names[0].name
                elif isinstance(node, ast.ImportFrom) and node.module:
                    yield node.lineno, node.module
