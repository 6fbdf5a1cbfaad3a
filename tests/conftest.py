"""Shared fixtures: the real third-party files in ../shared/data, skipped when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Child processes (examples, the CLI, live servers) import this checkout, not whatever kinlog
# an editable install elsewhere on the machine points at: the suite tests the code beside it.
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
)

SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real files; tests using it skip with the reason when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test files not found at {SHARED_DATA} (clone shared/ beside the repo)")
    return SHARED_DATA
