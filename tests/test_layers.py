"""Data flows downhill: no package imports one that builds on it (the CLI on top, the pipeline and models below)."""

from __future__ import annotations

import ast

import pytest

from tests.conftest import REPO

#: package -> the modules it must not import (at any depth, lazily or not)
NOT_IMPORTED = {
    "study": ("cli",),
    "continual": ("cli", "training.trainer", "training.launch"),
    "evaluation": ("cli",),
    "reporting": ("cli",),
    "training": ("cli", "study", "reporting"),
    "pipeline": ("cli", "training", "study", "reporting", "evaluation", "continual"),
    "policies": ("cli", "training", "continual", "study"),
    "sim": ("cli", "training", "study"),
    # the extraction stages, the maths and the schemas sit below every consumer of their artifacts
    "stages": ("cli", "training", "study", "reporting", "evaluation", "continual", "policies", "exporting"),
    "hyperbolic": ("cli", "training", "study", "reporting", "evaluation", "continual", "policies", "stages", "pipeline"),
    "schemas": ("cli", "training", "study", "reporting", "evaluation", "continual", "policies", "stages"),
    "exporting": ("cli", "training", "study", "reporting", "evaluation", "continual"),
}


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


@pytest.mark.parametrize("package", sorted(NOT_IMPORTED))
def test_a_package_does_not_import_the_layers_above_it(package: str) -> None:
    above = NOT_IMPORTED[package]
    found = [
        f"{path.relative_to(REPO)}:{line} imports {name}"
        for path in sorted((REPO / package).rglob("*.py"))
        for line, name in _imports(ast.parse(path.read_text()))
        if any(name == a or name.startswith(a + ".") for a in above)
    ]
    assert not found, "pass what is needed in instead (a protocol or a callable): " + "; ".join(found)
