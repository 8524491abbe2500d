"""The one contract between the packages, read from every import statement of both.

``paragon`` reaches the data side only through ``paragon_data.model_interface``; the data side
(``qc``, ``report``, ``demo``, the CLI and the rest) reaches the model only through the names
``paragon/__init__.py`` exports. Imports inside functions count as much as those at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import paragon

ROOT = Path(__file__).resolve().parents[2]


def imports(package: str) -> list[tuple[str, str, list[str]]]:
    """(file, imported module, imported names) for every import statement under ``package``."""
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            where = f"{path.relative_to(ROOT)}:{node.lineno}" if hasattr(node, "lineno") else ""
            if isinstance(node, ast.Import):
                found += [(where, alias.name, []) for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found.append((where, node.module, [alias.name for alias in node.names]))
    return found


def test_the_model_imports_nothing_of_the_data_side_but_its_interface_module() -> None:
    outside = [
        f"{where}: {module} {names}"
        for where, module, names in imports("paragon")
        if module.split(".")[0] == "paragon_data" and module != "paragon_data.model_interface"
    ]
    assert not outside, "paragon/ imports paragon_data besides model_interface:\n" + "\n".join(outside)


def test_the_data_side_uses_only_the_models_public_api() -> None:
    public = set(paragon.__all__)
    private = [
        f"{where}: {module} {names}"
        for where, module, names in imports("paragon_data")
        if module.split(".")[0] == "paragon" and (module != "paragon" or not set(names) <= public)
    ]
    assert not private, "paragon_data/ reaches past paragon's public API:\n" + "\n".join(private)
    assert all(hasattr(paragon, name) for name in public)


def test_the_interface_module_names_only_what_the_model_uses() -> None:
    from paragon_data import model_interface

    used = {
        name for _, module, names in imports("paragon") if module == "paragon_data.model_interface" for name in names
    }
    assert used == set(model_interface.__all__)
