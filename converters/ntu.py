"""NTU RGB+D ``.skeleton`` files: Kinect v2 SDK body frames dumped as text.

Layout (see ``shared/data/README.md``): a frame count, then per frame a body count and per
body an info line of 10 fields, a joint count (25) and 25 joint lines of 12 fields (x y z in
metres, depth and colour pixel coordinates, orientation w x y z, tracking state). The file has
no clock: frames are 30 Hz, so the device time of frame k is k / 30 s.

The body id is a 64-bit tracking id that exceeds float64's exact range, so it is parsed as
an integer. Numbers are parsed by Arrow's string kernels, 4 MB of whole frames at a time; the
line-by-line path (which names the line of an error) takes over at the first block that is not
clean, and parses its joint lines, 96 % of the file, with Arrow too
(:func:`converters.base.parse_numbers`).
"""

from __future__ import annotations

from collections.abc import Generator, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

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
        """One batch per ``batch_rows`` bodies at most; frames with no body add no row.

        The fast path (:meth:`_fast_batches`) parses blocks of lines with pyarrow; at the
        first block it cannot take as clean, complete frames the line-by-line path takes
        over from that block's first frame, so errors (and truncation) are reported by the
        same code, naming the same line, as before."""
        frame, line = 0, 2
        text_line = self.line_no  # where the text file stands (the fast path reads its own)
        if self.ends_with_newline():
            frame, line = yield from self._fast_batches()
            if self._fast_complete:
                return
        self.line_no = text_line
        while self.line_no < line - 1:  # the line path resumes at a frame's first line
            if self.readline() is None:
                break
        yield from self._line_batches(frame)




    def _fast_batches(self) -> Generator[pa.RecordBatch, None, tuple[int, int]]:
        """Batches from pyarrow-parsed blocks of whole frames; returns (frame, line) where
        it stopped: the first frame it did not convert and that frame's first line."""
        frame, line = 0, 2  # line 1 holds the frame count
        carry: pa.Array = pa.array([], pa.string())
        for text, _ in self.whole_line_blocks(skip_first_line=True):
            try:
                block = _lines(text.decode("utf-8"))
            except UnicodeDecodeError:
                return frame, line
            lines = pa.concat_arrays([carry, block]) if len(carry) else block
            try:
                frames, info, body_ids, values, used, empty = _parse_frames(
                    lines, frame, self.n_frames
                )
            except (_NotClean, pa.ArrowInvalid, pa.ArrowTypeError, ValueError):
                return frame, line
            self.report.records += used[1]
            if empty:
                self.report.dropped["frame with no body"] += empty
            for start in range(0, len(frames), self.batch_rows):
                stop = start + self.batch_rows
                yield self._build(frames[start:stop], info[start:stop], body_ids[start:stop],
                                  values[start:stop])  # fmt: skip
            frame += used[1]
            line += used[0]
            self.line_no = line - 1
            carry = lines.slice(used[0])
        if frame < self.n_frames or any(pc.utf8_trim_whitespace(carry).to_pylist()):
            return frame, line  # truncated, or data after the last frame: the line path says
        self._fast_complete = True
        return frame, line

    def _line_batches(self, first: int) -> Iterator[pa.RecordBatch]:
        """The line-by-line path, from frame ``first`` (the file at its first line).

        A file that ends before the frame count of line 1 is truncated: refused, or with
        ``allow_truncated`` its complete frames converted (the cut frame dropped whole)."""
        chunk = _Chunk()
        for frame in range(first, self.n_frames):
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
                self.report.dropped["partial frame at the end of a truncated file"] += 1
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
        return self._build(
            np.array(chunk.frames, dtype=np.int64),
            np.array(chunk.info, dtype=np.float64),
            np.array([int(i[0]) for i in chunk.info], dtype=np.int64),
            values,
        )

    def _build(self, frames: np.ndarray, info: np.ndarray, body_ids: np.ndarray,
               values: np.ndarray) -> pa.RecordBatch:  # fmt: skip
        """A batch of bodies: frame numbers, info fields (float64, body id inexact),
        exact body ids and joint values (bodies, 25, 12)."""
        self.report.rows += len(frames)
        return build_batch(
            self.schema,
            self.source,
            frame=frames,
            device_timestamp_ns=frames * 1_000_000_000 // int(RATE_HZ),
            body_id=body_ids,
            positions=values[:, :, 0:3],
            tracking_state=values[:, :, 11],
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




def _lines(text: str) -> pa.Array:
    """The lines of ``text`` (which ends with a newline, or is empty) as an Arrow string
    array, without their line ends (LF or CRLF), split in C++."""
    if not text:
        return pa.array([], pa.string())
    lines = pc.list_flatten(pc.split_pattern(pa.array([text], pa.string()), "\n"))
    lines = lines.slice(0, len(lines) - 1)  # the empty piece after the last newline
    return pc.utf8_rtrim(lines, characters="\r") if "\r" in text else lines


class _NotClean(Exception):
    """A block the fast path leaves to the line path (which names the error)."""


def _parse_frames(
    lines: pa.Array, first_frame: int, n_frames: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, int], int]:
    """The complete frames at the start of ``lines`` (an Arrow array of the file's lines),
    parsed by Arrow's string kernels: (frame of each body, info (bodies, 10) float64, exact
    body ids, joint values (bodies, 25, 12), (lines used, frames used), frames with no
    body). Raises _NotClean for anything the line path must look at: a field count, a
    non-integer count, a non-finite value, a state or info field out of range."""
    n = len(lines)
    length = np.asarray(pc.utf8_length(lines).to_numpy(zero_copy_only=False))
    tokens = np.asarray(pc.count_substring(lines, " ").to_numpy(zero_copy_only=False)) + 1
    tokens[length == 0] = 0
    single = np.flatnonzero(tokens == 1)
    counts = np.full(n, -1, dtype=np.int64)
    counts[single] = pc.cast(lines.take(pa.array(single)), pa.int64()).to_numpy()
    info_at: list[int] = []
    frame_of: list[int] = []
    i, frame, empty = 0, first_frame, 0
    per_body = 2 + _N_JOINTS
    while frame < n_frames and i < n:
        bodies = int(counts[i])
        if bodies < 0:
            raise _NotClean
        if i + 1 + bodies * per_body > n:
            break  # the frame continues in the next block
        info_at.extend(range(i + 1, i + 1 + bodies * per_body, per_body))
        frame_of.extend([frame] * bodies)
        empty += bodies == 0
        i += 1 + bodies * per_body
        frame += 1
    at = np.array(info_at, dtype=np.int64)
    joint_at = (at[:, None] + 2 + np.arange(_N_JOINTS)).reshape(-1)
    if not (
        (tokens[at] == _INFO_FIELDS).all()
        and (counts[at + 1] == _N_JOINTS).all()
        and (tokens[joint_at] == _JOINT_FIELDS).all()
    ):
        raise _NotClean
    fields = pc.list_flatten(pc.split_pattern(lines.take(pa.array(joint_at)), " "))
    values = np.asarray(pc.cast(fields, pa.float64()).to_numpy())
    values = values.reshape(len(at), _N_JOINTS, _JOINT_FIELDS)
    cells = pc.list_flatten(pc.split_pattern(lines.take(pa.array(at)), " "))
    grid = np.asarray(cells.to_numpy(zero_copy_only=False), dtype=object).reshape(len(at), 10)
    body_ids = np.asarray(pc.cast(pa.array(grid[:, 0], pa.string()), pa.int64()).to_numpy())
    small = pc.cast(pa.array(grid[:, [1, 2, 3, 4, 5, 6, 9]].reshape(-1), pa.string()), pa.int64())
    ints = np.asarray(small.to_numpy()).reshape(len(at), 7)
    lean_cells = pa.array(grid[:, 7:9].reshape(-1), pa.string())
    lean = np.asarray(pc.cast(lean_cells, pa.float64()).to_numpy()).reshape(len(at), 2)
    info = np.zeros((len(at), _INFO_FIELDS))
    info[:, 0] = body_ids
    info[:, [1, 2, 3, 4, 5, 6, 9]] = ints
    info[:, 7:9] = lean
    if not (
        np.isfinite(values).all()
        and np.isin(values[:, :, 11], (0, 1, 2)).all()
        and ((ints[:, 1:] >= 0) & (ints[:, 1:] <= 255)).all()
        and ((ints[:, 0] >= 0) & (ints[:, 0] < 2**31)).all()
        and np.isfinite(lean).all()
    ):
        raise _NotClean
    return (np.array(frame_of, dtype=np.int64), info, body_ids, values,
            (i, frame - first_frame), int(empty))  # fmt: skip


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
