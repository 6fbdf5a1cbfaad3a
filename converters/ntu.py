"""NTU RGB+D ``.skeleton`` files: Kinect v2 SDK body frames dumped as text.

Layout (see ``shared/data/README.md``): a frame count, then per frame a body count and per
body an info line of 10 fields, a joint count (25) and 25 joint lines of 12 fields (x y z in
metres, depth and colour pixel coordinates, orientation w x y z, tracking state). The file has
no clock: frames are 30 Hz, so the device time of frame k is k / 30 s.

The body id is a 64-bit tracking id that exceeds float64's exact range, so info lines are
parsed as integers field by field; the joint lines, 96 % of the file, go through numpy's C
parser a batch at a time.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pyarrow as pa

from converters.base import TextReader, describe_file, parse_numbers
from converters.schema import build_batch, fixed_list_array, make_schema
from converters.skeletons import KINECT_V2

FORMAT = "ntu_skeleton"
RATE_HZ = 30.0
_N_JOINTS = KINECT_V2.n_joints
_INFO_FIELDS = 10
_JOINT_FIELDS = 12

_pt = pa.list_(pa.field("axis", pa.float32(), nullable=False), 2)
EXTRA_TYPE = pa.struct(
    [
        pa.field("clipped_edges", pa.int32(), nullable=False),
        pa.field("hand_left_confidence", pa.uint8(), nullable=False),
        pa.field("hand_left_state", pa.uint8(), nullable=False),
        pa.field("hand_right_confidence", pa.uint8(), nullable=False),
        pa.field("hand_right_state", pa.uint8(), nullable=False),
        pa.field("is_restricted", pa.uint8(), nullable=False),
        pa.field("lean", _pt, nullable=False),
        pa.field("body_tracking_state", pa.uint8(), nullable=False),
        pa.field("depth_xy", pa.list_(pa.field("joint", _pt, nullable=False), _N_JOINTS),
                 nullable=False),
        pa.field("color_xy", pa.list_(pa.field("joint", _pt, nullable=False), _N_JOINTS),
                 nullable=False),
    ]
)  # fmt: skip


def sniff(head: str) -> bool:
    """True when the text starts like an NTU dump: a count, a count, a 10-field info line."""
    lines = head.splitlines()
    if len(lines) < 4:
        return False
    try:
        int(lines[0])
        n_bodies = int(lines[1])
    except ValueError:
        return False
    if n_bodies == 0:
        return len(lines[2].split()) == 1
    return len(lines[2].split()) == _INFO_FIELDS and lines[3].strip() == str(_N_JOINTS)


class _Truncated(Exception):
    """The file ends inside a frame (caught in ``_batches``)."""


class _Chunk:
    """Rows collected for one record batch: per-body info and the raw joint lines."""

    def __init__(self) -> None:
        self.frames: list[int] = []
        self.info: list[list[int | float]] = []
        self.joint_lines: list[str] = []
        self.joint_line_nos: list[int] = []

    def __len__(self) -> int:
        return len(self.frames)

    def cut(self, rows: int) -> None:
        """Keep the first ``rows`` bodies (drop a frame the file ends inside)."""
        del self.frames[rows:], self.info[rows:], self.joint_line_nos[rows:]
        del self.joint_lines[rows * _N_JOINTS :]


class NtuReader(TextReader):
    """Reads an NTU RGB+D ``.skeleton`` file into the common schema, a batch at a time."""

    def _open(self) -> None:
        first = self.readline()
        self.n_frames = self._int(first, "frame count")
        self.meta = describe_file(self, KINECT_V2, "kinect_v2_camera", FORMAT, RATE_HZ)
        self.schema = make_schema(self.meta, orientations=True, extra=EXTRA_TYPE)

    def _int(self, line: str | None, what: str) -> int:
        if line is None:
            if what != "frame count":
                raise _Truncated
            raise self.error(f"file ends where the {what} should be (truncated?)", self.line_no + 1)
        try:
            value = int(line)
        except ValueError:
            raise self.error(f"expected the {what} (an integer), found {line[:40]!r}") from None
        if value < 0:
            raise self.error(f"negative {what} {value}")
        return value

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """One batch per ``batch_rows`` bodies; frames with no body add no row.

        A file that ends before the frame count of line 1 is truncated: refused, or with
        ``allow_truncated`` its complete frames converted (the cut frame dropped whole)."""
        chunk = _Chunk()
        for frame in range(self.n_frames):
            start = len(chunk)
            try:
                n_bodies = self._int(self.readline(), f"body count of frame {frame}")
                self.report.records += 1
                if n_bodies == 0:
                    self.report.dropped["frame with no body"] += 1
                for _ in range(n_bodies):
                    self._read_body(frame, chunk, last=frame == self.n_frames - 1)
            except _Truncated:
                self.truncated(
                    f"file ends inside frame {frame} of the {self.n_frames} its first "
                    "line announces",
                    self.n_frames - frame,
                    f"line {self.line_no + 1}",
                )
                chunk.cut(start)
                break
            if len(chunk) >= self.batch_rows:
                yield self._flush(chunk)
                chunk = _Chunk()
        else:
            if len(chunk):
                yield self._flush(chunk)
            self._check_end()
            return
        if len(chunk):
            yield self._flush(chunk)

    def _read_body(self, frame: int, chunk: _Chunk, last: bool) -> None:
        info_line = self.readline()
        if info_line is None or self.partial_line:
            raise _Truncated
        fields = info_line.split()
        if len(fields) != _INFO_FIELDS:
            raise self.error(f"body info line has {len(fields)} fields, expected {_INFO_FIELDS}")
        try:
            info: list[int | float] = [int(f) for f in fields[:7]]
            info += [float(fields[7]), float(fields[8]), int(fields[9])]
        except ValueError as err:
            raise self.error(f"body info line: {err}") from err
        # Hand confidences and states, the restricted flag and the body's tracking state are
        # small SDK enums; clipped edges a bit mask; lean two finite numbers.
        if not -(2**63) <= info[0] < 2**63:
            raise self.error(f"body id {info[0]} is out of the int64 range")
        small = info[2:7] + info[9:10]
        if not (all(0 <= v <= 255 for v in small) and 0 <= info[1] < 2**31
                and all(np.isfinite(info[7:9]))):  # fmt: skip
            raise self.error("body info line holds a value out of range for its field")
        n_joints = self._int(self.readline(), "joint count")
        if self.partial_line:
            raise _Truncated
        if n_joints != _N_JOINTS:
            raise self.error(f"joint count {n_joints}, expected {_N_JOINTS} (Kinect v2)")
        first = self.line_no + 1
        block = self.take(_N_JOINTS)
        # A joint line cut short has fewer fields, except at the very end of a complete file.
        if len(block) < _N_JOINTS or (self.partial_line and not last):
            raise _Truncated
        chunk.frames.append(frame)
        chunk.info.append(info)
        chunk.joint_lines.extend(block)
        chunk.joint_line_nos.append(first)

    def _flush(self, chunk: _Chunk) -> pa.RecordBatch:
        rows = len(chunk)
        starts = chunk.joint_line_nos
        values = parse_numbers(
            self, chunk.joint_lines, lambda i: starts[i // _N_JOINTS] + i % _N_JOINTS,
            _JOINT_FIELDS, " ",
        ).reshape(rows, _N_JOINTS, _JOINT_FIELDS)  # fmt: skip
        tracking = values[:, :, 11]
        bad = np.argwhere(~np.isin(tracking, (0, 1, 2)))
        if bad.size:
            body, joint = bad[0]
            raise self.error(f"tracking state {tracking[body, joint]:g} is not 0, 1 or 2",
                             chunk.joint_line_nos[body] + joint)  # fmt: skip
        info = np.array(chunk.info, dtype=np.float64)
        self.report.rows += rows
        frames = np.array(chunk.frames, dtype=np.int64)
        return build_batch(
            self.schema,
            self.source,
            frame=frames,
            device_timestamp_ns=frames * 1_000_000_000 // int(RATE_HZ),
            body_id=np.array([int(i[0]) for i in chunk.info], dtype=np.int64),
            positions=values[:, :, 0:3],
            tracking_state=tracking,
            orientations=values[:, :, 7:11],
            extra=_extra(info, values),
        )

    def _check_end(self) -> None:
        """Anything but blank lines after the last promised frame means a wrong frame count."""
        for line in self.lines():
            self.line_no += 1
            if line.strip():
                raise self.error(
                    f"data after the last of the {self.n_frames} frames the header announces"
                )


def _extra(info: np.ndarray, values: np.ndarray) -> pa.StructArray:
    """The NTU fields beyond the schema's columns, so nothing of the file is lost."""
    columns = [
        info[:, 1],
        *(info[:, i] for i in range(2, 7)),
        info[:, 7:9],
        info[:, 9],
        values[:, :, 3:5],
        values[:, :, 5:7],
    ]
    arrays = [
        fixed_list_array(col, f.type) if isinstance(f.type, pa.FixedSizeListType)
        else pa.array(col.astype(f.type.to_pandas_dtype()), type=f.type)
        for col, f in zip(columns, EXTRA_TYPE, strict=True)
    ]  # fmt: skip
    return pa.StructArray.from_arrays(arrays, fields=list(EXTRA_TYPE))
