"""kinlog's own Arrow IPC files: written atomically, read back with validation.

A converted file is an Arrow IPC *file* (``pyarrow.ipc.open_file`` reads it) in the common
schema. The conversion report is only known once the input is read to its end, after the
schema has been written, so it travels as the custom metadata of one final zero-row batch;
readers of the plain Arrow file see an empty batch and nothing else.
"""

from __future__ import annotations

import glob
import json
import mmap
import os
import re
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Unpack

import pyarrow as pa
import pyarrow.ipc as ipc

from converters.base import ConversionReport, FileReader, ReaderOptions
from converters.errors import ConversionError
from converters.schema import StreamMeta

FORMAT = "kinlog_arrow"
REPORT_KEY = b"kinlog_report"
ARROW_MAGIC = b"ARROW1"


TEMP_SUFFIX = ".tmp"
"""Temporary files are ``.<final name>.<writer's pid>.<random>.tmp`` beside the final file:
hidden, and naming the process that writes them, so a later write can tell a live writer's
file from the leftover of a killed one (:func:`stale_temp_files`)."""


def _temp_pattern(final: Path) -> re.Pattern[str]:
    return re.compile(re.escape(f".{final.name}.") + r"(\d+)\.[^.]+" + re.escape(TEMP_SUFFIX))


def _pid_started_after(pid: int, mtime: float) -> bool:
    """True when process ``pid`` started after ``mtime`` (Linux: its /proc entry's time), so
    it cannot have written a file last modified then: the pid was reused."""
    try:
        return os.stat(f"/proc/{pid}").st_ctime > mtime + 1.0
    except OSError:
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def stale_temp_files(path: str | Path) -> list[Path]:
    """Temp files of ``path`` left by a writer that was killed (SIGKILL, power loss): the
    writer's naming pattern, and the pid it names is gone, or was reused by a process that
    started after the file was last written. A live writer's temp file is never listed."""
    final = Path(path)
    pattern = _temp_pattern(final)
    stale = []
    try:
        candidates = list(final.parent.glob(f".{glob.escape(final.name)}.*{TEMP_SUFFIX}"))
    except OSError:
        return []
    for tmp in candidates:
        found = pattern.fullmatch(tmp.name)
        if found is None:
            continue
        pid = int(found[1])
        if pid == os.getpid():
            continue
        try:
            mtime = tmp.stat().st_mtime
        except OSError:
            continue
        if not _alive(pid) or _pid_started_after(pid, mtime):
            stale.append(tmp)
    return sorted(stale)


def remove_stale_temp_files(path: str | Path) -> list[Path]:
    """Remove :func:`stale_temp_files` of ``path``; the ones removed."""
    removed = []
    for tmp in stale_temp_files(path):
        try:
            tmp.unlink()
        except OSError:
            continue
        removed.append(tmp)
    return removed


@contextmanager
def _sigterm_as_exit() -> Iterator[None]:
    """While the block runs, SIGTERM raises SystemExit(143) instead of killing the process
    outright, so ``finally`` blocks (the temp file's removal) run. Only in the main thread
    and only when no handler is installed (a program's own handler is left alone)."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return

    def exit_on_term(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, exit_on_term)
    try:
        yield
    finally:
        if signal.getsignal(signal.SIGTERM) is exit_on_term:  # not replaced meanwhile
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces it only when the block succeeds.

    On any exception, KeyboardInterrupt and SystemExit included (SIGTERM is turned into
    SystemExit while the block runs), the temporary file is removed, so a failed write
    leaves nothing behind and never a half-written file under the final name. A SIGKILL
    cannot be caught: the next write to ``path`` removes what such a run left
    (:func:`remove_stale_temp_files`).
    """
    final = Path(path)
    remove_stale_temp_files(final)
    with _sigterm_as_exit():
        fd, tmp = tempfile.mkstemp(
            prefix=f".{final.name}.{os.getpid()}.", suffix=TEMP_SUFFIX, dir=final.parent
        )
        try:
            os.close(fd)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; the final file gets the usual mode
            yield Path(tmp)
            os.replace(tmp, final)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def write_arrow(
    path: str | Path,
    schema: pa.Schema,
    batches: Iterable[pa.RecordBatch],
    report: ConversionReport,
) -> ConversionReport:
    """Write ``batches`` into an Arrow IPC file at ``path``, atomically.

    ``report`` is the reader's, stored once ``batches`` is exhausted (the reader fills it
    while it yields); pass ``reader.batches()`` or any pass-through of it. Temp files a
    killed earlier write left are removed first and noted in ``report``.
    """
    removed = remove_stale_temp_files(path)
    if removed:
        report.notes.append(
            f"removed {len(removed)} temporary file(s) an interrupted earlier write of "
            f"{Path(path).name} left: {', '.join(p.name for p in removed)}"
        )
    try:
        with atomic_path(path) as tmp, ipc.new_file(tmp, schema) as writer:
            # The trailing batch is a zero-row slice of the last one: IPC files allow one
            # dictionary per field, and an empty batch of its own would bring an empty one.
            last = pa.RecordBatch.from_pylist([], schema=schema)
            for batch in batches:
                writer.write_batch(batch)
                last = batch
            stored = json.dumps(report.to_dict())
            writer.write_batch(last.slice(0, 0), custom_metadata={REPORT_KEY: stored})
    except OSError as err:
        raise ConversionError(path, f"cannot write: {err.strerror or err}") from err
    return report


def sniff_bytes(head: bytes) -> bool:
    """True for an Arrow IPC file (magic bytes), kinlog's or anyone's."""
    return head.startswith(ARROW_MAGIC)


class ArrowReader(FileReader):
    """Reads a kinlog Arrow file: validated metadata, data batches, the stored report.

    The data is validated as well as the schema, a batch at a time: Arrow's own structural
    check (``validate(full=True)``: offsets, dictionary indices), then the bounds every
    reader applies (:func:`converters.bounds.validate_batch`). A valid batch is yielded as
    the memory-mapped view it is; only a batch with invalid positions is rebuilt.
    """

    empty_ok = True  # an empty stream (no body ever seen) is a valid kinlog file

    def __init__(self, path: str | Path, source: str | None = None,
                 **options: Unpack[ReaderOptions]) -> None:  # fmt: skip
        super().__init__(path, source, **options)
        self.source = source  # type: ignore[assignment]  # rows keep their stored source
        self._file: ipc.RecordBatchFileReader | None = None

    def _enter(self) -> None:
        try:
            # Memory-mapped: read_all() and batches are views of the file, not copies. The map
            # is Python's, so release_pages() can hand read pages back to the page cache.
            with open(self.path, "rb") as fh:
                self._map = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            self._file = ipc.open_file(pa.BufferReader(pa.py_buffer(self._map)))
        except (pa.ArrowInvalid, OSError, ValueError) as err:
            raise ConversionError(self.path, f"not a readable Arrow IPC file: {err}") from err
        self.schema = self._file.schema
        self.meta = StreamMeta.from_schema(self.schema, self.path)
        last = self._file.num_record_batches - 1
        if last >= 0:
            self._done = last
            _, custom = self._file.get_batch_with_custom_metadata(last)
            if custom is not None and REPORT_KEY in custom:
                try:
                    doc = json.loads(custom[REPORT_KEY])
                except ValueError as err:
                    raise ConversionError(
                        self.path, f"the stored conversion report is not JSON: {err}", "report"
                    ) from err
                self.report = ConversionReport.from_dict(doc, self.path)
            self._done = 0

    def close(self) -> None:
        """Drop the IPC reader (the map goes with the last batch that views it)."""
        self._file = None

    def where(self) -> str:
        """The record batch being read."""
        return f"record batch {self._done}"

    def release_pages(self) -> None:
        """Drop the file's pages from this process's memory (they stay in the OS page cache
        and come back on the next read), so reading a long file in chunks keeps the
        resident set bounded by the chunk, not the file."""
        if hasattr(self, "_map"):
            self._map.madvise(mmap.MADV_DONTNEED)

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """The data batches, one at a time (memory-mapped reading stays bounded), each
        structurally validated (a damaged file must not reach numpy views)."""
        if self._file is None:
            raise RuntimeError("ArrowReader used outside its 'with' block")
        for i in range(self._file.num_record_batches):
            self._done = i
            batch = self._file.get_batch(i)
            batch.validate(full=True)
            if batch.num_rows:
                yield batch
        self._done = self._file.num_record_batches

    _done = 0

    def position(self) -> int:
        """Bytes consumed, estimated from the share of batches read."""
        total = max(self._file.num_record_batches if self._file is not None else 1, 1)
        return self.path.stat().st_size * self._done // total

    def read_all(self) -> pa.Table:
        """The whole stream as one table (for files that fit in memory)."""
        return pa.Table.from_batches(list(self.batches()), schema=self.schema)
