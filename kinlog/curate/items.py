"""What a corpus holds: session and file items, discovered under a folder."""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

from converters.registry import FORMATS, REFUSED
from kinlog.errors import USER_ERRORS
from kinlog.session.manifest import MANIFEST_NAME

SESSION: Literal["session"] = "session"
FILE: Literal["file"] = "file"
"""The two kinds of item: a session directory, or a capture file."""

SUFFIXES = frozenset(s for f in FORMATS.values() for s in f.suffixes) | frozenset(REFUSED)


@dataclass(frozen=True)
class Item:
    """A unit of work: a session directory or a capture file, absolute and relative."""

    kind: Literal["session", "file"]
    location: Path
    path: str  # relative to the corpus, POSIX separators ("." for the corpus itself)

    @property
    def rrd_name(self) -> str:
        """File name of its recording: the relative path with ``%`` and ``/`` escaped
        (``%25``, ``%2F``), so no two paths share a name (``x/y`` and ``x__y`` did) and two
        sessions with the same manifest name never overwrite each other."""
        escaped = self.path.replace("%", "%25").replace("/", "%2F")
        stem = self.location.name if self.path == "." else escaped
        return f"{stem}.rrd"


def discover(corpus: Path) -> tuple[list[Item], list[str]]:
    """Items under ``corpus`` in path order, and the skipped files (suffix no converter
    knows), relative; nothing is opened."""
    items: list[Item] = []
    skipped: list[str] = []
    for folder, dirs, files in os.walk(corpus):
        here = Path(folder)
        rel = here.relative_to(corpus)
        if MANIFEST_NAME in files:
            items.append(Item(SESSION, here, rel.as_posix()))
            dirs[:] = []
            continue
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(f for f in files if not f.startswith(".")):
            path = (rel / name).as_posix()
            if Path(name).suffix.lower() in SUFFIXES:
                items.append(Item(FILE, here / name, path))
            else:
                skipped.append(path)
    return sorted(items, key=lambda i: i.path), sorted(skipped)


class ItemResult(NamedTuple):
    """What a task returns: the item's rows, or None when its sha256 is unchanged."""

    path: str
    sha256: str | None
    rows: list[dict[str, Any]] | None


def describe(err: BaseException) -> str:
    """A one-line error: kinlog's own errors by message, anything else by type and message
    with the innermost frame, so a converter bug is findable from the report."""
    if isinstance(err, USER_ERRORS):
        return str(err)
    where = traceback.extract_tb(err.__traceback__)
    at = f" (at {Path(where[-1].filename).name}:{where[-1].lineno})" if where else ""
    return f"{type(err).__name__}: {err}{at}"
