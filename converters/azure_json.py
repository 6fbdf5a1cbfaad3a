"""Azure Kinect Body Tracking ``offline_processor`` JSON, read as a stream.

The SDK sample writes one object: ``bone_list``, ``frames``, ``joint_names``,
``k4abt_sdk_version``, ``source_file`` (alphabetical: the joint names come *after* the
frames). Each frame has ``bodies``, ``frame_id``, ``num_bodies``, ``timestamp_usec``; each
body ``body_id``, ``joint_positions`` (32 x [x, y, z] mm, depth camera frame) and
``joint_orientations`` (32 x [w, x, y, z]). The JSON carries no confidence, so every joint
is tracked (docs/design.md).

A long recording's JSON runs to gigabytes, so it is never parsed whole: the joint names are
read from the file's tail, then the ``frames`` array is decoded one element at a time.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Unpack

import numpy as np
import pyarrow as pa

from converters.base import DEFAULT_BATCH_ROWS, FileReader, ReaderOptions, describe_file
from converters.bounds import TIMESTAMP_LIMIT_NS, check_int, scaled_ns
from converters.errors import ConversionError
from converters.schema import TRACKED, build_batch, make_schema
from converters.skeletons import AZURE_KINECT

FORMAT = "azure_kinect_json"
_READ = 1 << 20
_TAIL = 1 << 16
_J = AZURE_KINECT.n_joints


def sniff(head: str) -> bool:
    """True for a JSON object whose keys are the offline_processor's."""
    text = head.lstrip()
    return (
        text.startswith("{")
        and '"frames"' in text
        and ('"bone_list"' in text or '"k4abt_sdk_version"' in text or '"joint_positions"' in text)
    )


class _ArrayStream:
    """Decodes the elements of one JSON array from a file, a buffer at a time."""

    def __init__(self, fh: IO[str], path: Path, reader: FileReader) -> None:
        self.fh, self.path, self.reader = fh, path, reader
        self.buf, self.pos, self.eof = "", 0, False
        self.decoder = json.JSONDecoder()

    def _more(self) -> bool:
        try:
            chunk = self.fh.read(_READ)
        except UnicodeDecodeError as err:
            where = f"near byte {self.fh.buffer.tell()}"  # type: ignore[attr-defined]
            raise ConversionError(self.path, f"not UTF-8 text ({err.reason})", where) from err
        if not chunk:
            self.eof = True
            return False
        self.buf = self.buf[self.pos :] + chunk
        self.pos = 0
        return True

    def _skip(self, chars: str) -> str:
        """Skip ``chars``; the next character, or '' at end of file."""
        while True:
            while self.pos < len(self.buf) and self.buf[self.pos] in chars:
                self.pos += 1
            if self.pos < len(self.buf) or not self._more():
                return self.buf[self.pos : self.pos + 1]

    def seek_key(self, key: str) -> None:
        """Advance past ``"key":`` and the array's opening bracket."""
        marker = f'"{key}"'
        while (found := self.buf.find(marker, self.pos)) < 0:
            self.pos = max(0, len(self.buf) - len(marker))
            if not self._more():
                raise ConversionError(self.path, f"no {marker} array in the file", "header")
        self.pos = found + len(marker)
        if self._skip(" \t\r\n:") != "[":
            raise ConversionError(self.path, f"{marker} is not an array", "header")
        self.pos += 1

    def _at_end(self, err: json.JSONDecodeError) -> bool:
        """True when decoding failed because the text ran out: the document does not end
        with the ``}`` that closes it (a complete file always does)."""
        return self.eof and not self.buf.rstrip().endswith("}")

    def __iter__(self) -> Iterator[Any]:
        index = 0
        while (nxt := self._skip(" \t\r\n,")) != "]":
            if nxt == "":
                self.reader.truncated(
                    f"file ends inside the frames array, after {index} complete frames",
                    1,
                    f"record {index}",
                )
                return
            try:
                value, end = self.decoder.raw_decode(self.buf, self.pos)
            except json.JSONDecodeError as err:
                if not self.eof and self._more():
                    continue
                if self._at_end(err):
                    self.reader.truncated(
                        f"file ends inside frame {index} of the frames array", 1,
                        f"record {index}",
                    )  # fmt: skip
                    return
                raise ConversionError(
                    self.path, f"malformed JSON: {err.msg}", f"record {index}"
                ) from err
            self.pos = end
            index += 1
            yield value


class AzureJsonReader(FileReader):
    """Reads an offline_processor JSON into the common schema, a batch of bodies at a time."""

    def __init__(
        self, path: str | Path, source: str | None = None, batch_rows: int = DEFAULT_BATCH_ROWS,
        **options: Unpack[ReaderOptions],
    ) -> None:  # fmt: skip
        super().__init__(path, source, batch_rows, **options)
        self._fh: IO[str] | None = None

    def _enter(self) -> None:
        try:
            self._fh = open(self.path, encoding="utf-8")  # noqa: SIM115 (closed by close())
            self.joints = self._joint_order()
        except OSError as err:
            raise ConversionError(self.path, f"cannot read: {err.strerror}") from err
        except UnicodeDecodeError as err:
            raise ConversionError(self.path, f"not UTF-8 text ({err.reason})", "tail") from err
        self.meta = describe_file(self, AZURE_KINECT, "azure_depth_camera", FORMAT, 30.0)
        self.schema = make_schema(self.meta, orientations=True)

    def close(self) -> None:
        """Close the file; safe to call twice."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def _joint_order(self) -> np.ndarray:
        """For each k4abt joint, its index in the file's ``joint_names`` (read from the tail)."""
        assert self._fh is not None
        size = self.path.stat().st_size
        self._fh.seek(max(0, size - _TAIL))
        tail = self._fh.read()
        self._fh.seek(0)
        where = tail.rfind('"joint_names"')
        if where < 0 and self.allow_truncated and '"frames"' in self._fh.read(_TAIL):
            self._fh.seek(0)
            self.report.notes.append(
                'no "joint_names" at the end (a truncated file?): joints read in the '
                "k4abt order the SDK writes"
            )
            return np.arange(_J)
        if where < 0:
            raise ConversionError(
                self.path,
                'no "joint_names" near the end of the file '
                "(truncated, or not an offline_processor JSON?)",
                "tail",
            )
        start = tail.index("[", where)
        try:
            names, _ = json.JSONDecoder().raw_decode(tail, start)
            order = np.array([AZURE_KINECT.index(n) for n in names])
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ConversionError(self.path, f"joint_names: {err}", "tail") from err
        if sorted(order.tolist()) != list(range(_J)):
            raise ConversionError(
                self.path,
                f"joint_names lists {len(names)} joints, not the {_J} k4abt joints",
                "tail",
            )
        return np.argsort(order)

    def position(self) -> int:
        """Bytes read so far."""
        return self._fh.tell() if self._fh is not None else 0

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """Batches of up to ``batch_rows`` bodies; frames without a body are counted.

        A file that ends inside the frames array is truncated: refused, or with
        ``allow_truncated`` its complete frames converted (a cut frame never is)."""
        assert self._fh is not None
        frames = _ArrayStream(self._fh, self.path, self)
        frames.seek_key("frames")
        rows: list[tuple[int, int, int, Any, Any]] = []
        for index, frame in enumerate(frames):
            self.report.records += 1
            bodies = self._bodies(frame, index)
            if not bodies:
                self.report.dropped["frame with no body"] += 1
            rows.extend(bodies)
            if len(rows) >= self.batch_rows:
                yield self._batch(rows)
                rows = []
        if rows:
            yield self._batch(rows)

    def _bodies(self, frame: Any, index: int) -> list[tuple[int, int, int, Any, Any]]:
        """The frame's bodies; ids and timestamps must be JSON integers (not strings, bools
        or fractions) within range, checked before any arithmetic."""
        where = f"record {index}"
        try:
            frame_id = check_int(frame["frame_id"], "frame_id", self.path, where)
            stamp = check_int(frame["timestamp_usec"], "timestamp_usec", self.path, where,
                              -TIMESTAMP_LIMIT_NS // 1000, TIMESTAMP_LIMIT_NS // 1000)  # fmt: skip
            return [
                (
                    frame_id,
                    stamp,
                    check_int(b["body_id"], "body_id", self.path, where),
                    b["joint_positions"],
                    b["joint_orientations"],
                )
                for b in frame["bodies"]
            ]
        except (KeyError, TypeError, ValueError) as err:
            raise ConversionError(
                self.path, f"frame lacks or garbles {err}", f"record {index}"
            ) from err

    def _batch(self, rows: list[tuple[int, int, int, Any, Any]]) -> pa.RecordBatch:
        try:
            positions = _numbers([r[3] for r in rows])[:, self.joints] / 1000
            quats = _numbers([r[4] for r in rows])[:, self.joints]
        except (ValueError, IndexError, TypeError) as err:
            raise ConversionError(
                self.path,
                f"joint arrays are not {_J} x 3 / {_J} x 4: {err}",
                f"records up to {self.report.records - 1}",
            ) from err
        if positions.shape[1:] != (_J, 3) or quats.shape[1:] != (_J, 4):
            raise ConversionError(
                self.path,
                f"joint arrays have shapes {positions.shape[1:]} and {quats.shape[1:]}",
                "frames",
            )
        self.report.rows += len(rows)
        return build_batch(
            self.schema,
            self.source,
            frame=np.array([r[0] for r in rows]),
            device_timestamp_ns=scaled_ns(
                np.array([r[1] for r in rows], dtype=np.int64), 1000, "timestamp_usec", self.path
            ),
            body_id=np.array([r[2] for r in rows]),
            positions=positions,
            tracking_state=np.full((len(rows), _J), TRACKED),
            orientations=quats,
        )


def _numbers(values: list[Any]) -> np.ndarray:
    """Nested JSON arrays of numbers as float64; strings are refused (numpy would parse
    ``"1.5"`` silently). NaN and Infinity (Python's JSON reads them) pass here and are set
    not tracked by the bounds check."""
    array = np.array(values)
    if array.dtype.kind not in "fiu":
        raise ValueError(f"values of type {array.dtype} where numbers belong")
    return array.astype(np.float64)
