"""fusion knows arrays and nothing else (docs/design.md): what its modules may import and call."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

FUSION = Path(__file__).resolve().parents[2] / "fusion"
MODULES = sorted(FUSION.glob("*.py"))
FORBIDDEN = {"kinlog", "converters", "rerun", "pyarrow", "io", "pathlib", "shutil", "tomllib"}


def imported(path: Path) -> set[str]:
    """Top-level names of the modules ``path`` imports."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_every_module_is_checked():
    """The parametrized checks below see every module, the kernel's included (an empty glob
    would pass them all)."""
    names = {m.name for m in MODULES}
    assert {"kernel.py", "reference.py", "methods.py"} <= names
    assert len(MODULES) == len(list(FUSION.glob("*.py")))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_upward_imports_no_io(path):
    assert not imported(path) & FORBIDDEN
    calls = [
        n.func.id
        for n in ast.walk(ast.parse(path.read_text()))
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
    ]
    assert "open" not in calls


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_only_the_reference_uses_filterpy(path):
    uses_filterpy = "filterpy" in imported(path)
    assert uses_filterpy == (path.name == "reference.py")
    if path.name == "reference.py":
        engine_modules = {"engine", "kernel", "block", "runner", "baselines", "smoother"}
        engine_modules |= {"chisquare", "methods"}
        assert not {f"fusion.{m}" for m in engine_modules} & imported_modules(path)


def imported_modules(path: Path) -> set[str]:
    """Full names of the modules ``path`` imports from."""
    tree = ast.parse(path.read_text())
    return {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
