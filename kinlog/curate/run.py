"""Curating a corpus: every item measured on a Dask cluster, rows flushed as they finish, the
report and summary written (see ``kinlog.curate``)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
from distributed import Client, Future, as_completed

from converters.base import file_sha256
from converters.registry import open_reader
from converters.schema import (
    kinlog_version,
)
from kinlog.curate.items import FILE, SESSION, Item, ItemResult, describe, discover
from kinlog.curate.metrics import (
    AZURE_COMPANION,
    RULES,
    disagreement,
    mocap_error_cm,
    summarised,
)
from kinlog.curate.report import flag_counts, summary_paths, write_summary
from kinlog.curate.store import (
    PartWriter,
    finalise,
    load_existing,
    parts_dir,
    session_sha256,
    stored_hashes,
    write_report,
)
from kinlog.errors import KinlogError
from kinlog.record.recorder import RecordOptions, record_session
from kinlog.session.directory import Session, open_session
from kinlog.session.manifest import SourceSpec

TICK_S = 0.25
"""How often, while no item finishes, the run looks whether finished rows are due a flush."""


def file_row(item: Item) -> dict[str, Any]:
    """The row of a capture file, read once through its converter."""
    with open_reader(item.location) as reader:
        doc = summarised(reader.meta, reader.batches(), reader.schema, item.location.stem)
    return {"item_id": item.path, "source": item.location.stem, **doc}


def source_row(item: Item, session: Session, spec: SourceSpec) -> dict[str, Any]:
    """The row of one session source (an error row when its file does not load)."""
    row: dict[str, Any] = {"item_id": f"{item.path}#{spec.name}", "source": spec.name,
                           "role": spec.role}  # fmt: skip
    try:
        meta, table = session.source(spec.name)
        row.update(summarised(meta, iter(table.to_batches()), table.schema, spec.name))
    except Exception as err:
        row["error"] = describe(err)
    return row


def session_rows(item: Item, rrd_dir: Path | None) -> list[dict[str, Any]]:
    """One row per source, then the session-wide columns on the Kinect rows; a failing
    session-wide step leaves its column null with a note, it does not fail the rows."""
    session = open_session(item.location)
    rows = [source_row(item, session, spec) for spec in session.manifest.sources]
    kinects = [r for r in rows if r["role"] == "kinect" and not r.get("error")]
    for column, step in session_steps(item, session, rrd_dir):
        try:
            values = step()
        except Exception as err:
            for row in kinects:
                row.setdefault("notes", []).append(f"{column}: {describe(err)}")
            continue
        for row in kinects:
            row[column] = values.get(row["source"])
    return rows


def session_steps(item: Item, session: Session, rrd_dir: Path | None
                  ) -> list[tuple[str, Callable[[], dict[str, Any]]]]:  # fmt: skip
    """The session-wide steps: column name, and a function giving each Kinect its value."""
    names = [s.name for s in session.manifest.kinects]
    steps: list[tuple[str, Callable[[], dict[str, Any]]]] = [
        ("disagreement_m", lambda: disagreement(session))
    ]
    if session.manifest.mocap:
        steps.append(("mocap_error_cm", lambda: dict.fromkeys(names, mocap_error_cm(session))))
    if rrd_dir is not None:
        path = rrd_dir / item.rrd_name
        steps.append(("rrd", lambda: dict.fromkeys(names, record(session, path))))
    return steps


def record(session: Session, path: Path) -> str:
    """Record the session to ``path`` with kinlog.record's defaults; returns the path."""
    record_session(session, path, RecordOptions())
    return str(path)


def error_row(item: Item, message: str) -> dict[str, Any]:
    """The one row of an item that failed as a whole."""
    return {"item_id": item.path, "error": message}


def curate_item(item: Item, previous_sha256: str | None, rrd_dir: Path | None) -> ItemResult:
    """The Dask task: hash the item; unchanged since the report (same sha256), stop there;
    otherwise measure it. Never raises: any failure becomes an error row."""
    started = time.perf_counter()
    try:
        if item.kind == SESSION:
            sha, size = session_sha256(item.location)
        else:
            sha, size = file_sha256(item.location), item.location.stat().st_size
    except Exception as err:  # unreadable: no sha256, so the next run tries again
        return ItemResult(item.path, None, finished(item, [error_row(item, describe(err))],
                                                    None, None, started))  # fmt: skip
    if sha == previous_sha256:
        return ItemResult(item.path, sha, None)
    try:
        rows = session_rows(item, rrd_dir) if item.kind == SESSION else [file_row(item)]
    except Exception as err:
        rows = [error_row(item, describe(err))]
    return ItemResult(item.path, sha, finished(item, rows, sha, size, started))


def finished(item: Item, rows: list[dict[str, Any]], sha: str | None, size: int | None,
             started: float | None) -> list[dict[str, Any]]:  # fmt: skip
    """Rows stamped with the item's identity, version, time (``started``: perf_counter at
    its start, None when unknown) and flags."""
    common = {"path": item.path, "kind": item.kind, "sha256": sha, "size_bytes": size,
              "kinlog_version": kinlog_version(), "computed_at": datetime.now(UTC),
              "seconds": None if started is None else time.perf_counter() - started}  # fmt: skip
    companion = _companion_on_disk(item)
    for row in rows:
        row.update(common)
        if row.get("error"):
            # an Azure orientation CSV read alone fails by design: it belongs to its positions
            # file (`--orientations`), so it is a companion, not a bad item
            row["flags"] = ["companion"] if companion else ["error"]
        else:
            row["flags"] = [r.flag for r in RULES if r.applies(row)]
    return rows


def _companion_on_disk(item: Item) -> bool:
    """Whether ``item`` is an Azure orientation CSV whose positions file lies beside it."""
    orientations, positions = AZURE_COMPANION
    if item.kind != FILE or not item.location.name.lower().endswith(orientations):
        return False
    name = item.location.name[: -len(orientations)] + positions
    return (item.location.parent / name).is_file()


def result_of(future: Future, item: Item) -> ItemResult:
    """A finished task's result; a failed one (its worker died, or it was cancelled) as an
    error row without sha256, so the next run tries the item again."""
    if future.status == "finished":
        return future.result()
    cause = "cancelled" if future.status == "cancelled" else describe(future.exception())
    row = error_row(item, f"task failed on its worker: {cause}")
    return ItemResult(item.path, None, finished(item, [row], None, None, None))


@contextmanager
def submitted(client: Client, items: list[Item], previous: dict[str, str],
              rrd_dir: Path | None) -> Iterator[Iterator[ItemResult | None]]:  # fmt: skip
    """One task per item (``client.map``: one submission for all); results as they finish.
    Each future is dropped once read, so its result leaves the worker and a later worker
    death cannot make the cluster recompute it; unfinished tasks are cancelled on exit."""
    futures = client.map(curate_item, items, [previous.get(i.path) for i in items],
                         [rrd_dir] * len(items), pure=False)  # fmt: skip
    pending = dict(zip(futures, items, strict=True))
    del futures

    def results() -> Iterator[ItemResult | None]:
        # a None every TICK_S while nothing finishes, so the caller can flush finished rows
        # within a second instead of waiting for the next item to finish
        done = as_completed(list(pending))
        while not done.is_empty():
            batch = done.next_batch(block=False)
            if not batch:
                time.sleep(TICK_S)
                yield None
            for future in batch:
                yield result_of(future, pending.pop(future))

    try:
        yield results()
    finally:
        client.cancel(list(pending))


def is_output(path: Path, report: Path, rrd_dir: Path | None) -> bool:
    """True for a file curation writes (report, summary, plots, parts, recordings): when
    they lie inside the corpus they are neither items nor skipped files."""
    markdown, plots_dir = summary_paths(report)
    folders = [plots_dir, parts_dir(report)] + ([rrd_dir] if rrd_dir is not None else [])
    return path in (report, markdown) or any(path.is_relative_to(f) for f in folders)


@dataclass(frozen=True)
class CurateResult:
    """What a run did, for the CLI and tests."""

    report: Path
    summary: Path
    items: int
    rows: int
    computed: int  # items measured in this run
    unchanged: int  # items skipped: same sha256 as in the report
    errors: int  # error rows in the report
    duplicates: int  # duplicate rows in the report
    skipped: list[str]
    seconds: float


OnItem = Callable[[int, int], None]
"""Called with (items done, items) after each item; raising from it interrupts the run."""


def curate(corpus: Path, report: Path, client: Client, rrd_dir: Path | None = None,
           progress: OnItem | None = None) -> CurateResult:  # fmt: skip
    """Curate every item under ``corpus`` on ``client``'s cluster into ``report`` (module
    docstring: items, metrics, flags, resuming). Paths go to the workers absolute: on a
    remote cluster they must see the corpus at the same path."""
    started = time.perf_counter()
    corpus = corpus.resolve()
    if not corpus.is_dir():
        raise KinlogError(f"{corpus}: not a directory")
    report = report.resolve()
    report.parent.mkdir(parents=True, exist_ok=True)
    rrd_dir = None if rrd_dir is None else rrd_dir.resolve()
    if rrd_dir is not None:
        rrd_dir.mkdir(parents=True, exist_ok=True)
    items, skipped = discover(corpus)
    skipped = [p for p in skipped if not is_output(corpus / p, report, rrd_dir)]
    existing = load_existing(report)
    writer, unchanged = PartWriter(parts_dir(report)), set()
    try:
        with submitted(client, items, stored_hashes(existing), rrd_dir) as results:
            done = 0
            for result in results:
                if result is None:
                    writer.flush_if_due()
                    continue
                done += 1
                if result.rows is None:
                    unchanged.add(result.path)
                else:
                    writer.add(result.rows)
                if progress is not None:
                    progress(done, len(items))
    finally:
        writer.flush()
    unchanged_paths = pa.array(sorted(unchanged), pa.string())
    kept = existing.filter(pc.is_in(existing.column("path"), value_set=unchanged_paths))
    table = finalise(pa.concat_tables([kept, *writer.tables]))
    write_report(table, report, corpus, skipped)
    summary = write_summary(table, report, corpus, skipped)
    shutil.rmtree(parts_dir(report), ignore_errors=True)
    flags = flag_counts(table.select(["flags"]).to_pylist())
    return CurateResult(report, summary, len(items), table.num_rows, len(items) - len(unchanged),
                        len(unchanged), flags["error"], flags["duplicate"], skipped,
                        time.perf_counter() - started)  # fmt: skip
