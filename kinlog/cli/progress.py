"""Progress on stderr for anything that takes longer than a second.

The bar appears only once a job has run for ``delay_s``: short conversions print nothing,
long ones show bytes done, rate and time left. stdout stays free for ``--json`` output.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Protocol

from rich.console import Console
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TextColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)


class Update(Protocol):
    """Report how far a job is, in the units of its total."""

    def __call__(self, completed: int) -> None: ...


@contextmanager
def progress_bar(description: str, total: int, delay_s: float = 1.0,
                 console: Console | None = None) -> Iterator[Update]:  # fmt: skip
    """A callback taking the bytes done so far; the bar starts after ``delay_s``."""
    console = console or Console(stderr=True)
    progress = Progress(
        TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
        TimeRemainingColumn(), console=console, transient=True,
    )  # fmt: skip
    task = progress.add_task(description, total=total)
    start = time.monotonic()
    started = False

    def update(completed: int) -> None:
        nonlocal started
        if not started and time.monotonic() - start >= delay_s:
            progress.start()
            started = True
        progress.update(task, completed=completed)

    try:
        yield update
    finally:
        if started:
            progress.stop()
