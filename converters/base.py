"""What every reader shares: the reader protocol, the conversion report, and text parsing.

Readers are context managers behind :class:`SkeletonReader`: opening one reads the header
(so ``schema`` is known before any data), ``batches()`` then yields record batches of at most
``batch_rows`` rows, so memory stays bounded however long the file is. The report counts
every input record as converted or dropped with a reason.
"""

from __future__ import annotations

import hashlib
import io
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from types import TracebackType
from typing import IO, Protocol, Self, TypedDict, Unpack

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from converters.bounds import POSITION_EXTENT_M, check_rate, validate_batch
from converters.errors import ConversionError
from converters.schema import StreamMeta
from converters.skeletons import SkeletonModel

# Rows per record batch: large enough that per-batch overhead vanishes, small enough that a
# batch of 32-joint rows with orientations and extras stays around 10 MB.
DEFAULT_BATCH_ROWS = 8192


@dataclass
class ConversionReport:
    """Counts of what a conversion did with its input, for the CLI and ``inspect``.

    ``records`` counts the format's own records (frames for per-frame formats, lines for
    per-row formats); ``dropped`` maps a reason to how many records were not converted;
    ``invalid_joints`` maps a reason to how many joint samples the bounds check set not
    tracked (:func:`converters.bounds.validate_batch`); ``truncated`` counts the records a
    truncated file announces but lacks (the partial one included), converted with
    ``allow_truncated``; ``notes`` say what else the user should know.
    """

    records: int = 0
    rows: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)
    invalid_joints: Counter[str] = field(default_factory=Counter)
    truncated: int = 0

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form, as stored in kinlog Arrow files and printed by ``--json``."""
        return {
            "records": self.records,
            "rows": self.rows,
            "dropped": dict(self.dropped),
            "notes": list(self.notes),
            "invalid_joints": dict(self.invalid_joints),
            "truncated": self.truncated,
        }

    @classmethod
    def from_dict(cls, doc: object, path: str | Path | None = None) -> ConversionReport:
        """Inverse of :meth:`to_dict`, type-checked (the document comes from a file); the
        keys added later (``invalid_joints``, ``truncated``) may be absent."""

        def counts(value: object, key: str) -> Counter[str]:
            if not isinstance(value, dict) or not all(
                isinstance(k, str) and type(v) is int and v >= 0 for k, v in value.items()
            ):
                raise ConversionError(path, f"report {key!r} is not a map of counts", "report")
            return Counter(value)

        def count(value: object, key: str) -> int:
            if type(value) is not int or value < 0:
                raise ConversionError(path, f"report {key!r} is not a count: {value!r}", "report")
            return value

        if not isinstance(doc, dict) or not {"records", "rows", "dropped", "notes"} <= set(doc):
            raise ConversionError(path, "malformed conversion report", "report")
        notes = doc["notes"]
        if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
            raise ConversionError(path, "report 'notes' is not a list of strings", "report")
        return cls(
            records=count(doc["records"], "records"),
            rows=count(doc["rows"], "rows"),
            dropped=counts(doc["dropped"], "dropped"),
            notes=list(notes),
            invalid_joints=counts(doc.get("invalid_joints", {}), "invalid_joints"),
            truncated=count(doc.get("truncated", 0), "truncated"),
        )


class SkeletonReader(Protocol):
    """A reader of one skeleton stream in the common schema."""

    path: Path
    source: str
    """The source name stored in the rows (the file's stem unless given)."""
    meta: StreamMeta
    schema: pa.Schema
    report: ConversionReport

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...

    def batches(self) -> Iterator[pa.RecordBatch]:
        """Record batches in ``schema``, in file order; fills ``report`` as it goes."""
        ...

    def position(self) -> int:
        """Bytes of the input consumed so far (approximately), for progress bars."""
        ...


class ReaderOptions(TypedDict, total=False):
    """The options every reader takes (``open_reader`` passes them to any format)."""

    allow_truncated: bool
    max_extent_m: float


class FileReader:
    """What every reader of one input file starts with: the path, the source name its rows
    get (default: the file's stem), the batch size, the bounds and an empty report.

    The base owns the two entry points and subclasses fill in ``_enter`` (read the header,
    set ``meta`` and ``schema``) and ``_batches``. Around them it guarantees, for every
    format: the frame rate is within bounds, every batch passes
    :func:`~converters.bounds.validate_batch`, a file with no records (frames or rows)
    is refused (unless ``empty_ok``), and any exception of a parser or library below
    (``ValueError``, ``struct.error``, ``RecursionError``, sqlite, zstd ...) surfaces as a
    :class:`ConversionError` naming the file and :meth:`where` it was.

    ``allow_truncated``: a file shorter than its header says converts its complete records,
    the truncation noted in the report (:meth:`truncated`), instead of being refused.
    ``max_extent_m``: the position bound (default
    :data:`~converters.bounds.POSITION_EXTENT_M`).
    """

    path: Path
    meta: StreamMeta
    schema: pa.Schema
    empty_ok = False  # True for kinlog's own files, where an empty stream is a valid result

    def __init__(self, path: str | Path, source: str | None = None,
                 batch_rows: int = DEFAULT_BATCH_ROWS, *, allow_truncated: bool = False,
                 max_extent_m: float = POSITION_EXTENT_M) -> None:  # fmt: skip
        self.path = Path(path)
        self.source = source or self.path.stem
        self.batch_rows = batch_rows
        self.report = ConversionReport()
        self.allow_truncated = allow_truncated
        if not (isinstance(max_extent_m, int | float) and 0 < max_extent_m < float("inf")):
            raise ConversionError(self.path, f"max_extent_m {max_extent_m!r} is not a positive "
                                  "finite number of metres")  # fmt: skip
        self.max_extent_m = float(max_extent_m)

    def __enter__(self) -> Self:
        try:
            self._enter()
            meta = getattr(self, "meta", None)  # helpers (a merged second file) have none
            if meta is not None:
                check_rate(meta.rate_hz, self.path, "header")
        except ConversionError:
            self.close()
            raise
        except Exception as err:
            self.close()
            raise self.unexpected(err) from err
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _enter(self) -> None:
        """Open the input and read its header: set ``meta`` and ``schema``."""
        raise NotImplementedError

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """The format's batches, before the bounds check."""
        raise NotImplementedError

    def batches(self) -> Iterator[pa.RecordBatch]:
        """Record batches in ``schema``, in file order, each checked against the bounds;
        fills ``report`` as it goes."""
        inner = self._batches()
        while True:
            try:
                batch = next(inner)
            except StopIteration:
                break
            except ConversionError:
                raise
            except Exception as err:
                raise self.unexpected(err) from err
            yield validate_batch(
                batch, self.path, self.report.invalid_joints, self.max_extent_m, self.where()
            )
        if self.report.records == 0 and not self.empty_ok:
            raise ConversionError(
                self.path, "holds no frames (a header and no data?): nothing to convert",
                self.where(),
            )  # fmt: skip

    def where(self) -> str:
        """Where in the input the reader is, for error messages (records read so far)."""
        return f"record {self.report.records}"

    def unexpected(self, err: BaseException) -> ConversionError:
        """A library's or parser's own exception as the one error type, naming the place."""
        text = str(err).splitlines()[0][:200] if str(err) else ""
        return ConversionError(
            self.path,
            f"damaged or malformed input ({type(err).__name__}{': ' + text if text else ''})",
            self.where(),
        )

    def truncated(self, message: str, missing: int, where: str | None = None) -> None:
        """The file ends before what its header announces: refuse it, or with
        ``allow_truncated`` note it and count ``missing`` records (the caller then converts
        the complete records only)."""
        if not self.allow_truncated:
            raise ConversionError(
                self.path,
                f"{message} (truncated); --allow-truncated converts the complete frames",
                where or self.where(),
            )
        self.report.truncated += max(missing, 1)
        self.report.notes.append(f"truncated: {message}; the complete frames were converted")

    def close(self) -> None:
        """Release what the reader holds (files, arrays); safe to call twice."""


FAST_BLOCK_BYTES = 1 << 22
"""Bytes of text a reader's block-parsing fast path parses at a time (memory stays bounded by
the block)."""


class TextReader(FileReader):
    """Base for text formats: owns the open file, its name and the current line number.

    Subclasses read their header in ``_open`` and implement ``batches``; errors go through
    :meth:`error`, which names the file and line.
    """

    def __init__(self, path: str | Path, source: str | None = None,
                 batch_rows: int = DEFAULT_BATCH_ROWS,
                 **options: Unpack[ReaderOptions]) -> None:  # fmt: skip
        super().__init__(path, source, batch_rows, **options)
        self.line_no = 0
        self._file: IO[str] | None = None
        self.partial_line = False  # the last line read is the file's last and has no newline

    def _enter(self) -> None:
        try:
            # newline=None: universal newlines, so CRLF and LF files read the same.
            self._file = open(self.path, encoding="utf-8", newline=None)  # noqa: SIM115
        except OSError as err:
            raise ConversionError(self.path, f"cannot read: {err.strerror}") from err
        self._open()

    def where(self) -> str:
        """The current line."""
        return f"line {self.line_no}"

    def close(self) -> None:
        """Close the file; safe to call twice."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def _open(self) -> None:
        """Read the header and set ``meta`` and ``schema``."""
        raise NotImplementedError

    def lines(self) -> Iterator[str]:
        """The file's remaining lines (newline kept), uncounted: callers count what they take.

        Text is decoded a buffer at a time, so a byte that is not UTF-8 surfaces a little
        ahead of the line being parsed: the error says "near" that line.
        """
        if self._file is None:
            raise RuntimeError(f"{type(self).__name__} used outside its 'with' block")
        lines = iter(self._file)
        while True:
            try:
                line = next(lines)
            except StopIteration:
                return
            except UnicodeDecodeError as err:
                raise ConversionError(self.path, f"not UTF-8 text ({err.reason})",
                                      f"near line {self.line_no + 1}") from err  # fmt: skip
            self.partial_line = not line.endswith("\n")
            yield line

    def take(self, n: int) -> list[str]:
        """The next ``n`` lines (fewer at end of file), counted."""
        block = list(islice(self.lines(), n))
        self.line_no += len(block)
        return block

    _fast_complete = False
    """Set by a reader's block-parsing fast path when it converted the whole file."""
    _fast_pos = 0
    """Bytes a reader's fast path (which reads the file on its own handle) has read."""

    def position(self) -> int:
        """Bytes read from the file so far, by whichever path is reading (the line path's
        file, ahead of the parser by at most one buffer, or a fast path's own handle)."""
        own = self._file.buffer.tell() if isinstance(self._file, io.TextIOWrapper) else 0
        return max(own, self._fast_pos)

    def whole_line_blocks(self, skip_first_line: bool = False) -> Iterator[tuple[bytes, bool]]:
        """The file, read on its own handle, as ``(text, last)`` blocks of whole lines of
        about `FAST_BLOCK_BYTES` each (a block-parsing fast path's input): each block is cut
        after its last newline and the rest carried into the next; the ``last`` block is
        whatever remains at end of file (possibly empty, possibly a line without its
        newline). Keeps `position` current; ``skip_first_line`` passes over a header line."""
        with open(self.path, "rb") as fh:
            if skip_first_line:
                fh.readline()
            pending = b""
            while True:
                data = fh.read(FAST_BLOCK_BYTES)
                self._fast_pos = fh.tell()
                text = pending + data
                cut = text.rfind(b"\n") + 1 if data else len(text)
                text, pending = text[:cut], text[cut:]
                yield text, not data
                if not data:
                    return

    def ends_with_newline(self) -> bool:
        """Whether the file's last byte ends a line (an empty file counts as ended): a fast
        path parses only files whose last row is whole, the line path reports the rest."""
        size = self.path.stat().st_size
        if size == 0:
            return True
        with open(self.path, "rb") as fh:
            fh.seek(size - 1)
            return fh.read(1) == b"\n"

    def readline(self) -> str | None:
        """The next line without its newline, or None at end of file; counts lines."""
        block = self.take(1)
        return block[0].rstrip("\n") if block else None

    def error(self, message: str, line: int | None = None) -> ConversionError:
        """An error naming this file and a line (the current one unless given)."""
        return ConversionError(self.path, message, f"line {line or self.line_no}")


def parse_numbers(
    reader: TextReader,
    lines: list[str],
    line_of: Callable[[int], int],
    n_fields: int,
    sep: str,
) -> np.ndarray:
    """Parse ``lines`` of ``n_fields`` numbers each into a float64 ``(len(lines), n_fields)``.

    ``sep`` " " means any run of blanks and tabs (BVH writers use both), anything else one
    separator character (spaces around it allowed). Arrow splits the lines and parses the
    cells in C++ (:func:`number_cells`), about 3x numpy's text parser here; only when a line
    has another field count or a cell is not a finite number does it walk line by line to
    name the first bad line and field (``line_of(i)`` is the file line number of
    ``lines[i]``).
    """
    values = number_rows(lines, n_fields, sep)
    if values is not None and np.isfinite(values).all():
        return values
    raise _first_bad_line(reader, lines, line_of, n_fields, sep)


def split_cells(lines: list[str], sep: str) -> pa.ListArray:
    """Every line's cells as an Arrow list array (split in C++): ``sep`` " " splits at runs
    of ASCII whitespace and ignores it at either end; another ``sep`` splits at each one."""
    text = pa.array(lines, pa.string())
    if sep == " ":
        return pc.ascii_split_whitespace(pc.ascii_trim_whitespace(text))
    return pc.split_pattern(text, sep)


def number_cells(cells: pa.Array, empty_nan: bool = False) -> np.ndarray | None:
    """Arrow string cells as float64 (Arrow's cast: correctly rounded, so the same doubles
    as ``float`` and numpy give), or None when a cell is not a number. A cell with blanks
    around its number is read without them; with ``empty_nan`` an empty cell is NaN (an
    occluded value in a Motive export), else it is not a number."""
    if empty_nan:
        cells = pc.if_else(pc.equal(cells, ""), pa.scalar(None, pa.string()), cells)
    try:
        values = pc.cast(cells, pa.float64())
    except pa.ArrowInvalid:
        try:
            values = pc.cast(pc.ascii_trim_whitespace(cells), pa.float64())
        except pa.ArrowInvalid:
            return None
    return np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float64)


def number_rows(lines: list[str], n_fields: int, sep: str) -> np.ndarray | None:
    """``lines`` as a float64 ``(len(lines), n_fields)`` when every line has ``n_fields``
    cells (see :func:`split_cells`) and each is a number; else None."""
    cells = split_cells(lines, sep)
    counts = pc.list_value_length(cells).to_numpy(zero_copy_only=False)
    if not (counts == n_fields).all():
        return None
    values = number_cells(pc.list_flatten(cells))
    return None if values is None else values.reshape(len(lines), n_fields)


def _first_bad_line(
    reader: TextReader,
    lines: list[str],
    line_of: Callable[[int], int],
    n_fields: int,
    sep: str,
) -> ConversionError:
    for offset, line in enumerate(lines):
        fields = line.split(None if sep == " " else sep)
        if len(fields) != n_fields:
            return reader.error(f"expected {n_fields} fields, found {len(fields)}", line_of(offset))
        for col, text in enumerate(fields, start=1):
            try:
                ok = np.isfinite(float(text))
            except ValueError:
                ok = False
            if not ok:
                return reader.error(
                    f"field {col} is not a finite number: {text!r}", line_of(offset)
                )
    return reader.error("malformed numeric block", line_of(0))


def describe_file(
    reader: object,
    skeleton: SkeletonModel,
    coordinates: str,
    source_format: str,
    rate_hz: float | None,
    sha256: str | None = None,
) -> StreamMeta:
    """The metadata of a stream ``reader`` converts from its file ``reader.path``: the file's
    name and sha256 (``sha256`` when the reader hashes something else, e.g. a bag folder)
    and the reader's own class as the converter."""
    path: Path = reader.path  # type: ignore[attr-defined]
    return StreamMeta(
        skeleton=skeleton,
        coordinates=coordinates,
        source_format=source_format,
        source_file=path.name,
        source_sha256=file_sha256(path) if sha256 is None else sha256,
        converter=f"{type(reader).__module__}.{type(reader).__qualname__}",
        rate_hz=rate_hz,
    )


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file, read in chunks (a 2 GB dump is hashed without loading it)."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                digest.update(block)
    except OSError as err:
        raise ConversionError(path, f"cannot read: {err.strerror}") from err
    return digest.hexdigest()


class RowTextReader(TextReader):
    """Base for one-record-per-line text formats (CSV exports): chunks of data lines.

    Frames are numbered by distinct device timestamp in file order, so two bodies of one
    instant share a frame and a dropped frame shows as a timestamp gap, not a renumbering.
    """

    def __init__(self, path: str | Path, source: str | None = None,
                 batch_rows: int = DEFAULT_BATCH_ROWS,
                 **options: Unpack[ReaderOptions]) -> None:  # fmt: skip
        super().__init__(path, source, batch_rows, **options)
        self._last_timestamp: int | None = None
        self._frame = -1
        self.partial_row: int | None = None

    @staticmethod
    def skip_rows(lines: list[str], numbers: list[int], skip: int) -> int:
        """Drop up to ``skip`` leading rows of a chunk (rows a fast path already converted)
        in place; returns how many are still to skip in later chunks."""
        drop = min(skip, len(lines))
        del lines[:drop], numbers[:drop]
        return skip - drop

    def drop_partial(self, lines: list[str], numbers: list[int], missing: int = 1,
                     announced: int | None = None) -> None:  # fmt: skip
        """Refuse the chunk's last line when it is the file's partial last row, or with
        ``allow_truncated`` drop it from ``lines`` and ``numbers`` and note the truncation
        (``missing``: records the file lacks, the partial one included; ``announced``: the
        records the header says the file holds)."""
        if self.partial_row is None or not numbers or numbers[-1] != self.partial_row:
            return
        of = "" if announced is None else f" of the {announced} its header announces"
        self.truncated(
            f"file ends inside line {self.partial_row} (no line end), a partial row, after "
            f"{self.report.records - 1} complete records{of}",
            missing,
            f"line {self.partial_row}",
        )
        self.report.dropped["partial row at the end of a truncated file"] += 1
        del lines[-1], numbers[-1]

    def line_chunks(self, strip: str = "", complete: Callable[[str], bool] | None = None
                    ) -> Iterator[tuple[list[str], list[int]]]:  # fmt: skip
        """Non-blank data lines (stripped of trailing ``strip`` characters) with their numbers,
        ``batch_rows`` at a time.

        A last line without its newline (every writer of these formats ends each row with
        one) is a row the file was cut in, unless ``complete(line)`` says otherwise: its
        number goes to ``partial_row``, for the reader to refuse or drop it
        (:meth:`drop_partial`)."""
        lines: list[str] = []
        numbers: list[int] = []
        for raw in self.lines():
            self.line_no += 1
            line = raw.rstrip().rstrip(strip)
            if not line:
                continue
            if self.partial_line and not (complete is not None and complete(raw)):
                self.partial_row = self.line_no
            self.report.records += 1
            lines.append(line)
            numbers.append(self.line_no)
            if len(lines) >= self.batch_rows:
                yield lines, numbers
                lines, numbers = [], []
        if lines:
            yield lines, numbers

    def frame_numbers(self, timestamps: np.ndarray) -> np.ndarray:
        """Ordinal of each row's distinct timestamp, continuing across chunks."""
        prev = self._last_timestamp
        new = np.ones(len(timestamps), dtype=bool)
        new[1:] = timestamps[1:] != timestamps[:-1]
        if prev is not None and len(timestamps):
            new[0] = timestamps[0] != prev
        frames = self._frame + np.cumsum(new)
        if len(timestamps):
            self._frame = int(frames[-1])
            self._last_timestamp = int(timestamps[-1])
        return frames


def integer_column(reader: TextReader, values: np.ndarray, numbers: list[int],
                   what: str) -> np.ndarray:  # fmt: skip
    """A parsed column that must hold integers (timestamps, ids) as int64.

    Values are exact in float64 up to 2**53, far beyond any device clock in these formats.
    """
    beyond = np.flatnonzero(~(np.abs(values) < 2.0**63))
    if beyond.size:
        raise reader.error(f"{what} {values[beyond[0]]!r} is out of the int64 range",
                           numbers[beyond[0]])  # fmt: skip
    ints = values.astype(np.int64)
    bad = np.flatnonzero(ints != values)
    if bad.size:
        raise reader.error(f"{what} {values[bad[0]]!r} is not an integer", numbers[bad[0]])
    return ints
