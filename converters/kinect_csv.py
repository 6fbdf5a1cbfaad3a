"""Kinect v2 joint CSV as written by Microsoft's KinectReader (LabanotationSuite).

No header; one tracked body per line: a timestamp in 100 ns ticks (arbitrary origin), then
for each of the 25 joints X, Y, Z (metres, Kinect v2 camera space) and the tracking state,
and a trailing comma. A frame the sensor dropped is simply absent (a ~66 ms gap), and stays a
gap: converters never resample.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv

from converters.base import RowTextReader, describe_file, integer_column, parse_numbers
from converters.bounds import TIMESTAMP_LIMIT_NS, scaled_ns
from converters.schema import build_batch, make_schema
from converters.skeletons import KINECT_V2

FORMAT = "kinect_v2_csv"
RATE_HZ = 30.0
TICK_NS = 100  # KinectReader writes TimeSpan ticks
_N_FIELDS = 1 + 4 * KINECT_V2.n_joints
# Column names for pyarrow's CSV reader: the fields, then the empty cell after the trailing
# comma.
_NAMES = [f"f{i}" for i in range(_N_FIELDS + 1)]


def sniff(head: str) -> bool:
    """True when the first line is a tick count and 25 joints of (x, y, z, state)."""
    first = head.split("\n", 1)[0].strip().rstrip(",").split(",")
    return len(first) == _N_FIELDS and first[0].isdigit()


class KinectCsvReader(RowTextReader):
    """Reads a KinectReader joint CSV into the common schema, a batch at a time."""

    def _open(self) -> None:
        self.meta = describe_file(self, KINECT_V2, "kinect_v2_camera", FORMAT, RATE_HZ)
        self.schema = make_schema(self.meta)

    _carry: tuple[int, int] = (-1, 0)  # (last frame, rows of it seen) across batches

    def _index_within_frame(self, frames: np.ndarray) -> np.ndarray:
        """0 for the first row of each frame, 1 for the second, ... (several bodies at one
        instant), continuing a frame that a batch boundary split."""
        starts = np.r_[0, np.flatnonzero(np.diff(frames)) + 1]
        counts = np.diff(np.r_[starts, len(frames)])
        index = np.arange(len(frames)) - np.repeat(starts, counts)
        last_frame, seen = self._carry
        if len(frames) and frames[0] == last_frame:
            index[: counts[0]] += seen
        self._carry = (int(frames[-1]), int(index[-1]) + 1) if len(frames) else self._carry
        return np.asarray(index)

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """Batches of ``batch_rows`` lines; bodies of one timestamp get ids 0, 1, ...

        Numbers are parsed by pyarrow's CSV reader (C++, a block at a time). Anything it
        does not take as a clean block of 102-field rows (a short row, a word, non-UTF-8,
        a NaN, a bad state, a file not ending in a newline), the line-by-line path takes
        over from the first row of the block, so errors name the same line as before."""
        done = 0
        if self.ends_with_newline():
            for values in self._arrow_blocks():
                if not self._clean(values):
                    break
                for start in range(0, len(values), self.batch_rows):
                    chunk = values[start : start + self.batch_rows]
                    self.report.records += len(chunk)
                    self.line_no = self.report.records  # approximate: blank lines uncounted
                    yield self._batch(chunk, None)
                done += len(values)
            else:
                if self._fast_complete:
                    return
        yield from self._line_batches(skip=done)



    def _arrow_blocks(self) -> Iterator[np.ndarray]:
        """(rows, 101) float64 blocks, pyarrow's CSV parser on a few MB of whole lines at a
        time (memory stays bounded by the block); stops at the first block it cannot
        parse (the line path then names the error)."""
        options = {
            "read_options": pa_csv.ReadOptions(column_names=_NAMES),
            "parse_options": pa_csv.ParseOptions(quote_char=False),
            "convert_options": pa_csv.ConvertOptions(
                column_types=dict.fromkeys(_NAMES[:-1], pa.float64()),
                include_columns=_NAMES[:-1],
            ),
        }
        for text, last in self.whole_line_blocks():
            if text.strip():
                try:
                    table = pa_csv.read_csv(pa.py_buffer(text), **options)
                except (pa.ArrowInvalid, pa.ArrowTypeError, OSError):
                    return
                if any(col.null_count for col in table.columns):
                    return
                if table.num_rows:
                    yield np.column_stack(
                        [col.to_numpy() for col in table.combine_chunks().columns]
                    )
            if last:
                self._fast_complete = True



    def _clean(self, values: np.ndarray) -> bool:
        """True when the block needs no error: finite values, integral timestamps in
        range, states 0-2 (else the line path names the offending line)."""
        ts = values[:, 0]
        return bool(
            np.isfinite(values).all()
            and (np.abs(ts) <= TIMESTAMP_LIMIT_NS // TICK_NS).all()
            and (ts == np.round(ts)).all()
            and np.isin(values[:, 4::4], (0, 1, 2)).all()
        )

    def _line_batches(self, skip: int) -> Iterator[pa.RecordBatch]:
        """The line-by-line path, from the start of the file, past ``skip`` data rows the
        fast path already converted."""
        assert self._file is not None
        self._file.seek(0)
        self.line_no = 0
        self.report.records = 0
        for lines, numbers in self.line_chunks(
            strip=",", complete=lambda raw: raw.rstrip().endswith(",")
        ):
            if skip:
                skip = self.skip_rows(lines, numbers, skip)
            self.drop_partial(lines, numbers)
            if not lines:
                continue
            values = parse_numbers(self, lines, numbers.__getitem__, _N_FIELDS, ",")
            yield self._batch(values, numbers)

    def _batch(self, values: np.ndarray, numbers: list[int] | None) -> pa.RecordBatch:
        """A batch from parsed rows; ``numbers`` (their lines) name errors, when known."""
        rows = len(values)
        if numbers is None:
            numbers = list(range(self.line_no - rows + 1, self.line_no + 1))
        ticks = integer_column(self, values[:, 0], numbers, "timestamp")
        joints = values[:, 1:].reshape(rows, KINECT_V2.n_joints, 4)
        tracking = joints[:, :, 3]
        bad = np.argwhere(~np.isin(tracking, (0, 1, 2)))
        if bad.size:
            row, joint = bad[0]
            raise self.error(
                f"tracking state {tracking[row, joint]:g} of joint "
                f"{KINECT_V2.joints[joint]} is not 0, 1 or 2",
                numbers[row],
            )
        frames = self.frame_numbers(ticks)
        self.report.rows += rows
        return build_batch(
            self.schema,
            self.source,
            frame=frames,
            device_timestamp_ns=scaled_ns(
                ticks,
                TICK_NS,
                "timestamp (ticks)",
                self.path,
                f"lines {numbers[0]}-{numbers[-1]}",
            ),
            body_id=self._index_within_frame(frames),
            positions=joints[:, :, :3],
            tracking_state=tracking,
        )
