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

from converters.base import RowTextReader, describe_file, integer_column, parse_numbers
from converters.bounds import scaled_ns
from converters.schema import build_batch, make_schema
from converters.skeletons import KINECT_V2

FORMAT = "kinect_v2_csv"
RATE_HZ = 30.0
TICK_NS = 100  # KinectReader writes TimeSpan ticks
_N_FIELDS = 1 + 4 * KINECT_V2.n_joints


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

        Every row ends with a comma, so a last line without its newline is complete only
        when it still ends with one; else it is the row the file was cut in."""
        for lines, numbers in self.line_chunks(
            strip=",", complete=lambda raw: raw.rstrip().endswith(",")
        ):
            self.drop_partial(lines, numbers)
            if not lines:
                continue
            values = parse_numbers(self, lines, numbers.__getitem__, _N_FIELDS, ",")
            ticks = integer_column(self, values[:, 0], numbers, "timestamp")
            joints = values[:, 1:].reshape(len(lines), KINECT_V2.n_joints, 4)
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
            self.report.rows += len(lines)
            yield build_batch(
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
