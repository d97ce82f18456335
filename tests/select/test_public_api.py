"""Every top-K algorithm is reached through ``mergekit_dpt.select``'s public names only."""

from __future__ import annotations

import ast
from pathlib import Path

import mergekit_dpt
import mergekit_dpt.select as select

PACKAGE = Path(mergekit_dpt.__file__).resolve().parent


def _imports(path: Path) -> list[tuple[int, str, list[str]]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out.extend((node.lineno, a.name, []) for a in node.names)
    return out


def test_nothing_outside_select_imports_its_private_modules() -> None:
    offending = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.is_relative_to(PACKAGE / "select"):
            continue
        for line, module, names in _imports(path):
            private = module.startswith("mergekit_dpt.select.")
            unknown = module == "mergekit_dpt.select" and set(names) - set(select.__all__)
            if private or unknown:
                offending.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {module} {names}")
    assert offending == []


def test_every_public_name_resolves() -> None:
    assert sorted(select.__all__) == sorted(set(select.__all__))
    for name in select.__all__:
        assert getattr(select, name) is not None
