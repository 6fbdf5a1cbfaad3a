"""Azure Kinect body-tracking CSV exports (k4abt joints, one body per line).

Header: ``timestamp`` (device microseconds), ``body_idx``, then per joint ``NAME (c)``,
``NAME (x)``, ``NAME (y)``, ``NAME (z)``: confidence 0-3 and millimetres in the depth camera
frame (x right, y down, z forward). ``;`` or ``,`` separated; columns are found by name, so
their order does not matter. An orientation export (``NAME (w)`` ... ``NAME (z)``) of the
same device can be merged by (timestamp, body): the two files do not have the same rows, so
rows of it with no position row are counted as dropped, and position rows with no orientation
keep NaN orientations.

Confidence follows docs/design.md: 0 none -> not tracked, 1 low -> inferred, 2 medium and 3 high
-> tracked; the raw level is kept in ``extra.confidence``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Unpack

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv

from converters.base import (
    DEFAULT_BATCH_ROWS,
    ConversionReport,
    ReaderOptions,
    RowTextReader,
    describe_file,
    integer_column,
    parse_numbers,
)
from converters.bounds import TIMESTAMP_LIMIT_NS, scaled_ns
from converters.schema import (
    INFERRED,
    NOT_TRACKED,
    TRACKED,
    build_batch,
    fixed_list_array,
    make_schema,
)
from converters.skeletons import AZURE_KINECT

FORMAT = "azure_kinect_csv"
RATE_HZ = 30.0
_J = AZURE_KINECT.n_joints
# Azure confidence level (0 none, 1 low, 2 medium, 3 high) -> schema tracking state.
CONFIDENCE_TO_TRACKING = np.array([NOT_TRACKED, INFERRED, TRACKED, TRACKED], dtype=np.uint8)
EXTRA_TYPE = pa.struct(
    [pa.field("confidence", pa.list_(pa.field("joint", pa.uint8(), nullable=False), _J),
              nullable=False)]
)  # fmt: skip


def sniff(head: str) -> bool:
    """True when the header names timestamp, body_idx and k4abt joint columns."""
    header = head.split("\n", 1)[0]
    return header.startswith("timestamp") and "body_idx" in header and "PELVIS (" in header


def _separator(header: str) -> str:
    return ";" if header.count(";") > header.count(",") else ","


def _column_index(
    reader: RowTextReader, header: list[str], suffixes: str
) -> tuple[int, int, np.ndarray]:
    """Column of timestamp, of body_idx, and per joint and suffix letter, by name."""
    plain: dict[str, int] = {}
    found: dict[tuple[int, str], int] = {}
    for col, raw in enumerate(header):
        name = raw.strip()
        if not (name.endswith(")") and " (" in name):
            plain[name] = col
            continue
        joint, letter = name[:-1].rsplit(" (", 1)
        try:
            key = (AZURE_KINECT.index(joint), letter)
        except KeyError:
            raise reader.error(f"column {name!r}: unknown k4abt joint {joint!r}", 1) from None
        if key in found:
            raise reader.error(f"column {name!r} appears twice (SPINE_NAVEL/NAVAL?)", 1)
        found[key] = col
    missing = [n for n in ("timestamp", "body_idx") if n not in plain]
    missing += [f"{joint} ({s})" for j, joint in enumerate(AZURE_KINECT.joints)
                for s in suffixes if (j, s) not in found]  # fmt: skip
    if missing and suffixes == "cxyz" and all((j, "w") in found for j in range(_J)):
        raise reader.error(
            "this is an Azure Kinect orientation export (NAME (w)..(z) columns, no "
            "positions): convert the positions CSV of the same device and pass this file "
            "with --orientations",
            1,
        )
    if missing:
        shown = ", ".join(missing[:4]) + (" ..." if len(missing) > 4 else "")
        raise reader.error(f"header lacks {len(missing)} columns: {shown}", 1)
    table = np.array([[found[(j, s)] for s in suffixes] for j in range(_J)], dtype=np.intp)
    return plain["timestamp"], plain["body_idx"], table


class _AzureRows(RowTextReader):
    """One Azure CSV file's header and numeric rows; ``suffixes`` says which export it is."""

    suffixes = "cxyz"

    def _open(self) -> None:
        header = self.readline()
        if header is None:
            raise self.error("empty file, expected a header line", 1)
        self.sep = _separator(header)
        names = header.split(self.sep)
        self.n_fields = len(names)
        self.ts_col, self.body_col, self.joint_cols = _column_index(self, names, self.suffixes)

    def rows(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]]:
        """(timestamps in us, body ids, joint values (rows, J, len(suffixes)), line numbers).

        Numbers are parsed by pyarrow's CSV reader a few MB of whole lines at a time; at the
        first block it cannot take as clean (a short row, a word, a blank line, a NaN, a
        timestamp that is no integer in range) the line-by-line path takes over from that
        block's first row, so errors name the same line as before."""
        skip = 0
        if self.ends_with_newline():
            for values, numbers in self._fast_blocks():
                self.report.records += len(numbers)
                self.line_no = numbers[-1]
                yield self._split(values, numbers)
                skip += len(numbers)
            if self._fast_complete:
                return
        yield from self._line_rows(skip)

    def _split(self, values: np.ndarray, numbers: list[int]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:  # fmt: skip
        ts = integer_column(self, values[:, self.ts_col], numbers, "timestamp")
        body = integer_column(self, values[:, self.body_col], numbers, "body_idx")
        return ts, body, values[:, self.joint_cols], numbers

    def _line_rows(
        self, skip: int
    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]]:
        """The line-by-line path, past ``skip`` data rows the fast path already gave (the
        text file still stands after the header)."""
        self.report.records = 0  # recounted, skipped rows included
        for lines, numbers in self.line_chunks():
            if skip:
                skip = self.skip_rows(lines, numbers, skip)
            self.drop_partial(lines, numbers)
            if not lines:
                continue
            values = parse_numbers(self, lines, numbers.__getitem__, self.n_fields, self.sep)
            yield self._split(values, numbers)




    def _fast_blocks(self) -> Iterator[tuple[np.ndarray, list[int]]]:
        """(rows, fields) float64 blocks with their line numbers; stops at the first block
        that is not clean (see :meth:`rows`)."""
        names = [f"c{i}" for i in range(self.n_fields)]
        options = {
            "read_options": pa_csv.ReadOptions(column_names=names),
            "parse_options": pa_csv.ParseOptions(delimiter=self.sep, quote_char=False),
            "convert_options": pa_csv.ConvertOptions(
                column_types=dict.fromkeys(names, pa.float64())
            ),
        }
        limit = TIMESTAMP_LIMIT_NS // 1000
        line = 2
        for text, last in self.whole_line_blocks(skip_first_line=True):
            if text:
                try:
                    table = pa_csv.read_csv(pa.py_buffer(text), **options)
                except (pa.ArrowInvalid, pa.ArrowTypeError, OSError):
                    return
                if table.num_rows != text.count(b"\n") or any(
                    col.null_count for col in table.columns
                ):
                    return  # blank lines or empty cells: the line path counts lines
                values = np.column_stack(
                    [col.to_numpy() for col in table.combine_chunks().columns]
                )
                ts, body = values[:, self.ts_col], values[:, self.body_col]
                if not (
                    np.isfinite(values).all()
                    and (np.abs(ts) <= limit).all()
                    and (ts == np.round(ts)).all()
                    and (np.abs(body) < 2.0**63).all()
                    and (body == np.round(body)).all()
                ):
                    return
                yield values, list(range(line, line + len(values)))
                line += len(values)
            if last:
                self._fast_complete = True


class _OrientationRows(_AzureRows):
    suffixes = "wxyz"


class AzureCsvReader(_AzureRows):
    """Reads an Azure Kinect positions CSV (and optionally its orientations CSV)."""

    def __init__(
        self,
        path: str | Path,
        source: str | None = None,
        batch_rows: int = DEFAULT_BATCH_ROWS,
        orientations: str | Path | None = None,
        **options: Unpack[ReaderOptions],
    ) -> None:
        super().__init__(path, source, batch_rows, **options)
        self.orientations_path = None if orientations is None else Path(orientations)

    def _open(self) -> None:
        super()._open()
        self.meta = describe_file(self, AZURE_KINECT, "azure_depth_camera", FORMAT, RATE_HZ)
        self.schema = make_schema(
            self.meta, orientations=self.orientations_path is not None, extra=EXTRA_TYPE
        )

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """Batches in file order. With an orientation file timestamps must not go backwards
        (the streaming merge needs order); alone, out-of-order rows are kept for sync to sort."""
        merge = (
            None
            if self.orientations_path is None
            else _Merge(self.orientations_path, self.allow_truncated)
        )
        last = None
        try:
            for ts, body, joints, numbers in self.rows():
                if merge is not None:
                    last = _check_ascending(self, ts, numbers, last)
                yield self._batch(ts, body, joints, numbers, merge)
            if merge is not None:
                merge.finish(self.report)
        finally:
            if merge is not None:
                merge.reader.close()

    def _batch(self, ts: np.ndarray, body: np.ndarray, joints: np.ndarray, numbers: list[int],
               merge: _Merge | None) -> pa.RecordBatch:  # fmt: skip
        confidence = joints[:, :, 0]
        bad = ~np.isin(confidence, (0, 1, 2, 3)).all(axis=1)
        if bad.any():
            raise self.error("confidence is not 0, 1, 2 or 3", numbers[int(np.argmax(bad))])
        level = confidence.astype(np.uint8)
        self.report.rows += len(ts)
        return build_batch(
            self.schema,
            self.source,
            frame=self.frame_numbers(ts),
            device_timestamp_ns=scaled_ns(
                ts, 1000, "timestamp (us)", self.path, f"lines {numbers[0]}-{numbers[-1]}"
            ),
            body_id=body,
            positions=joints[:, :, 1:4] / 1000.0,  # mm -> m
            tracking_state=CONFIDENCE_TO_TRACKING[level],
            orientations=None if merge is None else merge.lookup(ts, body),
            extra=pa.StructArray.from_arrays(
                [fixed_list_array(level, EXTRA_TYPE[0].type)], fields=list(EXTRA_TYPE)
            ),
        )


def _check_ascending(
    reader: RowTextReader, ts: np.ndarray, numbers: list[int], last: int | None
) -> int:
    """Refuse a timestamp smaller than the one before it; returns the chunk's last one."""
    steps = np.diff(ts if last is None else np.r_[last, ts])
    back = np.flatnonzero(steps < 0)
    if back.size:
        row = back[0] + (1 if last is None else 0)
        raise reader.error("timestamp goes backwards", numbers[row])
    return int(ts[-1])


class _Merge:
    """Streams an orientation CSV alongside the positions, matching rows by (timestamp, body).

    Only orientation rows not older than the current position chunk are held, so memory
    stays bounded by one chunk of each file.
    """

    def __init__(self, path: Path, allow_truncated: bool) -> None:
        self.reader = _OrientationRows(path, allow_truncated=allow_truncated)
        self.reader.__enter__()
        self.chunks = self.reader.rows()
        self.pending: dict[tuple[int, int], np.ndarray] = {}
        self.last: int | None = None  # last orientation timestamp read
        self.exhausted = False
        self.missing = 0
        self.matched = 0
        self.stale = 0

    def _read_past(self, ts: int) -> None:
        while not self.exhausted and (self.last is None or self.last <= ts):
            chunk = next(self.chunks, None)
            if chunk is None:
                self.exhausted = True
                return
            o_ts, o_body, quats, numbers = chunk
            self.last = _check_ascending(self.reader, o_ts, numbers, self.last)
            self.pending.update(zip(zip(o_ts.tolist(), o_body.tolist(), strict=True), quats,
                                    strict=True))  # fmt: skip

    def lookup(self, ts: np.ndarray, body: np.ndarray) -> np.ndarray:
        """Orientations (rows, J, 4) for these position rows, NaN where the file has none."""
        newest = int(ts[-1])
        self._read_past(newest)
        out = np.full((len(ts), _J, 4), np.nan)
        for i, key in enumerate(zip(ts.tolist(), body.tolist(), strict=True)):
            quat = self.pending.pop(key, None)
            if quat is None:
                self.missing += 1
            else:
                self.matched += 1
                out[i] = quat
        # Older rows can no longer match (the newest instant may continue in the next chunk).
        stale = [key for key in self.pending if key[0] < newest]
        for key in stale:
            del self.pending[key]
        self.stale += len(stale)
        return out

    def finish(self, report: ConversionReport) -> None:
        """Count what is left of the orientation file as dropped, note what was missing."""
        rest = sum(len(chunk[0]) for chunk in self.chunks)
        report.notes.extend(self.reader.report.notes)
        report.truncated += self.reader.report.truncated
        dropped = self.stale + len(self.pending) + rest
        if dropped:
            report.dropped["orientation row with no position row"] += dropped
        if self.missing and self.matched == 0:
            report.notes.append(
                f"warning: none of the {self.missing} position rows has an orientation row "
                f"(all orientations NaN): is {self.reader.path.name} from the same take and "
                "device? Its timestamps and body ids do not match"
            )
        elif self.missing:
            report.notes.append(
                f"{self.missing} position rows have no orientation row (NaN orientations)"
            )
