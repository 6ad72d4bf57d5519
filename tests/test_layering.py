"""The folders' import rules, checked on every import statement (function-level ones included).

core (errors, progress, sources) and runtime (the drone) import no torch and none of models,
export or tools; core imports no runtime either. models (training) imports no runtime, export or
tools; export imports no tools. CLIs live in tools/.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "core": ("torch", "vismem.runtime", "vismem.models", "vismem.export", "vismem.tools"),
    "runtime": ("torch", "vismem.models", "vismem.export", "vismem.tools"),
    "models": ("vismem.runtime", "vismem.export", "vismem.tools"),
    "export": ("vismem.tools",),
}


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in a file, wherever in the file it stands."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_folders_import_only_what_their_layer_may(folder: str) -> None:
    violations = [
        f"{path.relative_to(REPO)}:{line}: imports {module}"
        for path in sorted((REPO / folder).rglob("*.py"))
        for line, module in imported_modules(path)
        if any(module == banned or module.startswith(banned + ".") for banned in FORBIDDEN[folder])
    ]
    assert not violations, "\n".join(violations)


def test_command_lines_live_in_tools() -> None:
    offenders = [str(path.relative_to(REPO)) for folder in FORBIDDEN for path in (REPO / folder).rglob("*.py")
                 if any(module == "argparse" for _, module in imported_modules(path))]
    assert not offenders, offenders
