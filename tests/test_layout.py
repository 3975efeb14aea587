"""The floors of the layout hold: each folder imports only what it may (DESIGN.md's layout table)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: Which of the project's packages each floor may import (prefix match on the dotted name).
ALLOWED = {
    "service.tracking": ("service.tracking",),
    "service.recording": ("service.recording", "service.tracking"),
    "drivers": ("drivers", "service.tracking"),
    "sim": ("sim", "service.tracking", "drivers"),
}
PROJECT = ("service", "drivers", "sim")


def floor_of(module: str) -> str | None:
    return next((floor for floor in sorted(ALLOWED, key=len, reverse=True)
                 if module == floor or module.startswith(floor + ".")), None)


def project_imports(path: Path) -> list[tuple[int, str]]:
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in PROJECT]


def modules() -> list[tuple[str, Path]]:
    return [(".".join(path.relative_to(REPO).with_suffix("").parts), path)
            for top in PROJECT for path in sorted((REPO / top).rglob("*.py"))]


@pytest.mark.parametrize(("module", "path"), [m for m in modules() if floor_of(m[0]) is not None],
                         ids=lambda value: value if isinstance(value, str) else "")
def test_imports_follow_the_floors(module: str, path: Path) -> None:
    floor = floor_of(module)
    assert floor is not None
    wrong = [f"{path.relative_to(REPO)}:{line}: imports {name}" for line, name in project_imports(path)
             if not any(name == allowed or name.startswith(allowed + ".") for allowed in ALLOWED[floor])]
    assert not wrong, "\n".join(wrong)


def test_the_checker_sees_a_wrong_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("from service.config import DaemonConfig\nimport service.tracking.types\n")
    assert project_imports(bad) == [(1, "service.config.DaemonConfig"), (2, "service.tracking.types")]
    assert floor_of("service.tracking.paths") == "service.tracking" and floor_of("service.cli") is None
