"""``kinlog curate``: a corpus of sessions and capture files into one report (``kinlog.curate``).

Progress (items done) goes to stderr, the summary to stdout (``--json``: machine-readable). A
Ctrl-C keeps what finished: rerunning the same command finishes the rest.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from kinlog.cli.support import JsonFlag, emit_json, reports_errors, say, stderr, stdout

if TYPE_CHECKING:
    from kinlog.curate.run import CurateResult, OnItem


@contextmanager
def items_bar(description: str = "curating") -> Iterator[OnItem]:
    """A rich bar on stderr of items done out of items, fed by ``curate``'s callback; shown
    only when stderr is a terminal, so scripts see clean stderr."""
    if not sys.stderr.isatty():
        yield lambda done, total: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    bar = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("items"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=stderr, transient=True,
    )  # fmt: skip
    task = bar.add_task(description, total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    with bar:
        yield update


def result_doc(result: CurateResult) -> dict[str, object]:
    """The ``--json`` document of a run."""
    return {
        "report": str(result.report),
        "summary": str(result.summary),
        "items": result.items,
        "rows": result.rows,
        "computed": result.computed,
        "unchanged": result.unchanged,
        "errors": result.errors,
        "duplicates": result.duplicates,
        "skipped": result.skipped,
        "seconds": round(result.seconds, 3),
    }


@reports_errors
def curate_command(
    corpus: Annotated[
        Path,
        typer.Argument(help="Folder of sessions and capture files.", exists=True,
                       file_okay=False),
    ],
    output: Annotated[
        Path,
        typer.Option("-o", "--output", help="Report Parquet file; REPORT.md and REPORT_plots/ "
                     "are written beside it."),
    ],
    workers: Annotated[
        int | None,
        typer.Option(help="Worker processes of the local Dask cluster (default: one per CPU)."),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(help="Run on an existing Dask cluster, e.g. tcp://host:8786; its workers "
                     "must see CORPUS (and --rrd-dir) at the same paths."),
    ] = None,
    rrd_dir: Annotated[
        Path | None,
        typer.Option("--rrd-dir", help="Also record each session to DIR/<path>.rrd (raw files "
                     "open in the viewer as they are)."),
    ] = None,
    json_out: JsonFlag = False,
) -> None:
    """Curate a corpus: metrics and flags per item and sensor, worst first; resumable."""
    from kinlog.curate.cluster import dask_client
    from kinlog.curate.run import curate
    from kinlog.curate.store import parts_dir

    try:
        with dask_client(workers, scheduler) as client, items_bar() as progress:
            result = curate(corpus, output, client, rrd_dir, progress)
    except KeyboardInterrupt:
        say(f"kinlog: interrupted; finished items are kept in {parts_dir(output.resolve())}, "
            "run the same command again to finish")  # fmt: skip
        raise typer.Exit(130) from None
    if json_out:
        emit_json(result_doc(result))
        return
    stdout.print(
        f"{result.items} items in {result.rows} rows ({result.computed} measured, "
        f"{result.unchanged} unchanged since the last report): {result.errors} errors, "
        f"{result.duplicates} duplicate rows, {len(result.skipped)} files skipped\n"
        f"report {result.report}\nsummary {result.summary}"
    )
