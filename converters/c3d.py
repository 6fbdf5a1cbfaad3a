"""C3D motion-capture files (Vicon, Qualisys, Motion Analysis) through ezc3d.

ezc3d (pyomeca's maintained reader, the source of the shared Vicon file) parses the binary
format; this module maps it onto the common schema: every 3D point is a joint named by its
label (subject-prefixed labels such as ``boite:gauche_ext`` kept as they are), units from
``POINT:UNITS``, rate from ``POINT:RATE``, coordinates ``lab_z_up`` (the C3D convention)
unless the file's ``KINLOG:COORDINATES`` parameter (kinlog's own exports) names another.
A negative residual marks an invalid point: tracking state 0 and a NaN position; the
residuals themselves go to ``extra.residual``.
Analog channels (force plates, EMG) are out of scope and reported as skipped.

ezc3d reads a whole file at once; C3D files hold one trial (minutes, tens of MB), and the
output is still written a batch at a time.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Unpack

import numpy as np
import pyarrow as pa

from converters.base import DEFAULT_BATCH_ROWS, FileReader, ReaderOptions, describe_file
from converters.bounds import float_ns
from converters.errors import ConversionError
from converters.schema import (
    COORDINATES,
    NOT_TRACKED,
    TRACKED,
    build_batch,
    fixed_list_array,
    make_schema,
)
from converters.skeletons import model_from_names

FORMAT = "c3d"
UNITS_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
C3D_MAGIC = 0x50  # byte 2 of every C3D file: the parameter section identifier


def sniff_bytes(head: bytes) -> bool:
    """True for a C3D header: byte 2 is 0x50."""
    return len(head) >= 512 and head[1] == C3D_MAGIC


def _values(group: dict[str, Any], key: str, default: Any = None) -> Any:
    return group[key]["value"] if key in group else default


class C3dReader(FileReader):
    """Reads the 3D points of a C3D file into the common schema."""

    def __init__(
        self, path: str | Path, source: str | None = None, batch_rows: int = DEFAULT_BATCH_ROWS,
        **options: Unpack[ReaderOptions],
    ) -> None:  # fmt: skip
        super().__init__(path, source, batch_rows, **options)
        self._done = 0
        self.points: np.ndarray = np.empty(0)
        self.residuals: np.ndarray = np.empty(0)

    def where(self) -> str:
        """The frame being converted."""
        return f"frame {self._done}"

    def _enter(self) -> None:
        import ezc3d

        try:
            c3d = ezc3d.c3d(str(self.path))
        except (RuntimeError, ValueError, OSError) as err:
            raise ConversionError(self.path, f"not a readable C3D file: {err}", "header") from err
        point = c3d["parameters"]["POINT"]
        labels = [*_values(point, "LABELS", []), *_values(point, "LABELS2", [])]
        self.points = c3d["data"]["points"]  # (4, points, frames)
        self.residuals = c3d["data"]["meta_points"]["residuals"][0]  # (points, frames)
        if self.points.shape[1] == 0:
            raise ConversionError(self.path, "the file holds no 3D points", "POINT:USED")
        labels = labels + [f"point{i}" for i in range(len(labels), self.points.shape[1])]
        given = _values(point, "UNITS", None)
        if not given:
            self.report.notes.append("no POINT:UNITS: read as mm, the C3D default")
        units = str((given or ["mm"])[0]).strip().lower()
        if units not in UNITS_M:
            raise ConversionError(self.path, f"unknown point units {units!r}", "POINT:UNITS")
        self.scale = UNITS_M[units]
        rate = _values(point, "RATE", None) or [c3d["header"]["points"]["frame_rate"]]
        self.rate_hz = float(rate[0])
        if not self.rate_hz > 0:
            raise ConversionError(
                self.path, f"point rate {self.rate_hz} is not positive", "POINT:RATE"
            )
        self.first_frame = int(c3d["header"]["points"]["first_frame"])
        self._check_length()
        self._note_analogs(c3d)
        model = model_from_names(
            f"c3d:{self.path.stem}", _unique(labels[: self.points.shape[1]]), []
        )
        self.meta = describe_file(self, model, self._coordinates(c3d), FORMAT, self.rate_hz)
        self.extra_type = pa.struct(
            [
                pa.field(
                    "residual",
                    pa.list_(pa.field("joint", pa.float32(), nullable=False), model.n_joints),
                    nullable=False,
                )
            ]
        )
        self.schema = make_schema(self.meta, extra=self.extra_type)

    def _check_length(self) -> None:
        """The raw header's frame range against the frames the file's size holds. ezc3d
        returns only the complete frames of a truncated file and rewrites its header and
        parameters to match, so the announced count is read from the file itself."""
        layout = raw_layout(self.path)
        if layout is None:
            return
        announced, complete = layout
        held = min(int(self.points.shape[2]), complete)
        if held < announced:
            self.truncated(
                f"file ends after {held} complete frames of the {announced} its header announces",
                announced - held,
                f"byte {self.path.stat().st_size} (end of file)",
            )
            self.points = self.points[:, :, :held]
            self.residuals = self.residuals[:, :held]

    def _coordinates(self, c3d: dict[str, Any]) -> str:
        """The points' convention: ``KINLOG:COORDINATES`` where kinlog wrote the file (its
        exports may be in a camera frame), else ``lab_z_up``, the C3D convention."""
        given = _values(c3d["parameters"].get("KINLOG", {}), "COORDINATES", None)
        name = str(given[0]).strip() if given else ""
        if name and name not in COORDINATES:
            self.report.notes.append(f"unknown KINLOG:COORDINATES {name!r}: read as lab_z_up")
        return name if name in COORDINATES else "lab_z_up"

    def _note_analogs(self, c3d: dict[str, Any]) -> None:
        analog = c3d["parameters"].get("ANALOG", {})
        used = int(_values(analog, "USED", [0])[0])
        if used:
            rate = float(_values(analog, "RATE", [0.0])[0])
            self.report.notes.append(
                f"{used} analog channels at {rate:g} Hz skipped "
                "(out of scope: kinlog reads 3D points)"
            )

    def close(self) -> None:
        """Drop the decoded arrays."""
        self.points = self.residuals = np.empty(0)

    def position(self) -> int:
        """Bytes consumed, estimated from the share of frames written."""
        total = max(self.points.shape[-1], 1) if self.points.size else 1
        return self.path.stat().st_size * self._done // total

    def _batches(self) -> Iterator[pa.RecordBatch]:
        """Batches of ``batch_rows`` frames; frame numbers count from the file's first."""
        n_frames = self.points.shape[2]
        for start in range(0, n_frames, self.batch_rows):
            stop = min(start + self.batch_rows, n_frames)
            xyz = np.moveaxis(self.points[:3, :, start:stop], (0, 1, 2), (2, 1, 0))
            residual = self.residuals[:, start:stop].T
            valid = (residual >= 0) & np.isfinite(xyz).all(axis=2)
            frames = np.arange(start, stop, dtype=np.int64) + self.first_frame
            self.report.records += stop - start
            self.report.rows += stop - start
            self._done = stop
            yield build_batch(
                self.schema,
                self.source,
                frame=frames,
                device_timestamp_ns=float_ns(
                    frames * (1e9 / self.rate_hz), "frame time", self.path
                ),
                body_id=np.zeros(stop - start, dtype=np.int64),
                positions=np.where(valid[..., None], xyz * self.scale, np.nan),
                tracking_state=np.where(valid, TRACKED, NOT_TRACKED),
                extra=pa.StructArray.from_arrays(
                    [fixed_list_array(residual, self.extra_type[0].type)],
                    fields=list(self.extra_type),
                ),
            )


def raw_layout(path: Path) -> tuple[int, int] | None:
    """(frames the header announces, complete frames the file's size holds), from the raw
    512-byte header: words 2-5 (points, analog values per frame, first and last frame),
    7-8 (scale: negative means float storage) and 9 (data start block). None when the
    header cannot say (a count beyond its 16 bits, a big-endian or unreadable header)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
            fh.seek((head[0] - 1) * 512 + 3 if head else 0)
            processor = fh.read(1)
        size = path.stat().st_size
    except OSError:
        return None
    if len(head) < 512 or processor not in (b"\x54", b"\x55"):  # Intel, DEC: little-endian
        return None
    points, analogs, first, last = struct.unpack_from("<4H", head, 2)
    (scale,) = struct.unpack_from("<f", head, 12)
    (data_start,) = struct.unpack_from("<H", head, 16)
    if last == 0xFFFF or last < first or data_start == 0:
        return None
    value_bytes = 4 if scale < 0 else 2
    frame_bytes = (points * 4 + analogs) * value_bytes
    if frame_bytes == 0:
        return None
    return last - first + 1, max(size - (data_start - 1) * 512, 0) // frame_bytes


def _unique(labels: list[str]) -> list[str]:
    """Labels made unique (C3D does not forbid repeats): a repeat gets ``#2``, ``#3``..."""
    seen: dict[str, int] = {}
    out = []
    for label in (lbl.strip() for lbl in labels):
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f"{label}#{seen[label]}")
    return out
