"""The house: three packages on floors, kinlog in rooms by stage, no import running back up.

converters/ and fusion/ know nothing of kinlog (and of each other); inside kinlog/ each room
may import only the rooms below it (``ALLOWED``), no module outside ``kinlog/cli/`` imports
typer, and at most four modules sit directly in ``kinlog/``. Read from the source with ast
(no import side effects), so a new module is checked the day it is added.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
KINLOG = ROOT / "kinlog"

ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "config": {"errors"},
    "session": {"errors", "config"},
    "io": {"errors", "config", "session"},
    "evaluate": {"errors", "config", "session"},
    "record": {"errors", "config", "session", "evaluate"},
    "simulate": {"errors", "config", "session", "io"},
    "curate": {"errors", "config", "session", "io", "evaluate", "record"},
    "cli": {"errors", "config", "session", "io", "evaluate", "record", "simulate", "curate"},
    "api": {"errors", "config", "session", "io", "evaluate", "record"},
    "__init__": {"api", "io", "session"},
}
"""Room -> the kinlog rooms it may import. Floors, bottom up: errors; config and session;
io, evaluate, record, simulate (record may use evaluate's truth, simulate io's writers);
curate; cli; the notebook facade ``api`` beside it."""


def imports(path: Path) -> set[str]:
    """Every module name ``path`` imports (absolute imports, anywhere in the file)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def room_of(path: Path) -> str:
    """The room of a kinlog module: its subpackage, or its own name directly in kinlog/."""
    parts = path.relative_to(KINLOG).parts
    return parts[0].removesuffix(".py")


def kinlog_modules() -> list[Path]:
    return sorted(KINLOG.rglob("*.py"))


@pytest.mark.parametrize("package", ["converters", "fusion"])
def test_lower_floors_never_import_upward(package: str) -> None:
    forbidden = {"kinlog", "converters", "fusion"} - {package}
    for path in sorted((ROOT / package).rglob("*.py")):
        tops = {name.split(".")[0] for name in imports(path)}
        assert not tops & forbidden, f"{path.relative_to(ROOT)} imports {tops & forbidden}"


def test_every_room_is_known_and_imports_only_rooms_below() -> None:
    bad = []
    for path in kinlog_modules():
        room = room_of(path)
        assert room in ALLOWED, f"{path.relative_to(ROOT)}: room {room!r} is not in ALLOWED"
        for name in imports(path):
            parts = name.split(".")
            if parts[0] != "kinlog" or len(parts) < 2 or parts[1] == room:
                continue
            if parts[1] not in ALLOWED[room]:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "imports running back up:\n" + "\n".join(bad)


def test_only_the_cli_imports_typer() -> None:
    users = [
        str(p.relative_to(ROOT))
        for p in kinlog_modules()
        if room_of(p) != "cli" and any(n.split(".")[0] == "typer" for n in imports(p))
    ]
    assert not users


def test_at_most_four_modules_directly_in_kinlog() -> None:
    loose = sorted(p.name for p in KINLOG.glob("*.py"))
    assert len(loose) <= 4, loose
    assert "__init__.py" in loose


def test_the_floor_check_catches_an_upward_import(tmp_path: Path) -> None:
    """The check itself can fail: an import of the CLI from a session module is reported."""
    module = tmp_path / "bad.py"
    module.write_text("from kinlog.cli.support import say\n")
    assert "kinlog.cli.support" in imports(module)
    assert "cli" not in ALLOWED["session"]
