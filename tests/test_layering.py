"""The folders' import rules, checked on every import statement (function-level ones included).

core (errors, progress, sources) and runtime (the drone) import no torch or onnx and none of
models, export or tools; core imports no runtime either. models (training) imports no runtime, export or
tools; export imports no tools. CLIs live in tools/.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: onnx and onnxscript come with the train extra only; the drone's install has neither.
FORBIDDEN = {
    "core": (
        "torch",
        "onnx",
        "onnxscript",
        "vismem.runtime",
        "vismem.models",
        "vismem.export",
        "vismem.tools",
    ),
    "runtime": ("torch", "onnx", "onnxscript", "vismem.models", "vismem.export", "vismem.tools"),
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
    offenders = [
        str(path.relative_to(REPO))
        for folder in FORBIDDEN
        for path in (REPO / folder).rglob("*.py")
        if any(module == "argparse" for _, module in imported_modules(path))
    ]
    assert not offenders, offenders


def test_every_vismem_import_resolves() -> None:
    """Function-level imports included: a module moved without its callers fails here, not in the field."""
    import importlib

    missing = []
    for folder in ("core", "runtime", "models", "export", "tools"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if (
                    isinstance(node, ast.ImportFrom)
                    and node.level == 0
                    and (node.module or "").startswith("vismem")
                ):
                    module = importlib.import_module(node.module)
                    for alias in node.names:
                        if not hasattr(module, alias.name):
                            try:
                                importlib.import_module(f"{node.module}.{alias.name}")
                            except ImportError:
                                missing.append(
                                    f"{path.relative_to(REPO)}:{node.lineno}: {node.module}.{alias.name}"
                                )
    assert not missing, "\n".join(missing)
