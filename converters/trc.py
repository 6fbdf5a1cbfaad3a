"""OpenSim TRC marker files (``PathFileType 4``), written a chunk of frames at a time.

The layout OpenSim's ``TRCFileAdapter`` reads, tab-separated: ``PathFileType 4 (X/Y/Z)
<file name>``; the keys ``DataRate CameraRate NumFrames NumMarkers Units OrigDataRate
OrigDataStartFrame OrigNumFrames`` and a line of their values; ``Frame# Time`` and the marker
names, each followed by two empty cells so a name sits over its X column; the component
labels ``X1 Y1 Z1 X2 ...``; an empty line; then one row per frame, ``Frame# Time X1 Y1 Z1 ...``
with frames counted from 1. Every cell is followed by a tab, as OpenSim writes it: its reader
counts the empty cells of a missing marker between tabs, so a missing last marker would
otherwise lose its cells. Missing markers are empty cells (OpenSim reads them as NaN).

A ``comment`` (kinlog: the coordinate frame) goes into a fifth field of the first line, after
the file name: OpenSim keeps that line whole as the table's ``header`` metadata and Pose2Sim
skips it, so neither is disturbed; tabs and newlines in it are folded to spaces.

kinlog writes no TRC reader: the format carries no coordinate convention or tracking states,
so reading one back could not restore a kinlog stream's metadata.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import IO, Self

import numpy as np

from converters.arrow_file import atomic_path
from converters.errors import ConversionError

UNITS = {"mm": 1000.0, "m": 1.0}
HEADER_KEYS = (
    "DataRate",
    "CameraRate",
    "NumFrames",
    "NumMarkers",
    "Units",
    "OrigDataRate",
    "OrigDataStartFrame",
    "OrigNumFrames",
)


class TrcWriter:
    """Writes a TRC file of ``n_frames`` frames of ``markers`` sampled at ``rate_hz``.

    The frame count goes into the header before any data, so it is given up front; closing
    with fewer or more frames written is an error (and leaves no file behind).
    """

    def __init__(
        self,
        path: str | Path,
        markers: Sequence[str],
        rate_hz: float,
        n_frames: int,
        units: str = "mm",
        comment: str | None = None,
    ) -> None:
        if units not in UNITS:
            raise ValueError(f"units must be one of {sorted(UNITS)}, got {units!r}")
        self.path = Path(path)
        self.markers = list(markers)
        self.rate_hz = rate_hz
        self.n_frames = n_frames
        self.units = units
        self.comment = None if comment is None else " ".join(comment.split())
        self.written = 0
        self._stack = ExitStack()

    def __enter__(self) -> Self:
        try:
            tmp = self._stack.enter_context(atomic_path(self.path))
            self._file: IO[str] = self._stack.enter_context(
                open(tmp, "w", encoding="utf-8", newline="\n")
            )
            self._file.write(self._header())
        except OSError as err:
            self._stack.close()
            raise ConversionError(self.path, f"cannot write: {err.strerror or err}") from err
        return self

    def _header(self) -> str:
        rate = f"{self.rate_hz:.6g}"
        values = (rate, rate, self.n_frames, len(self.markers), self.units, rate, 1, self.n_frames)
        names = "".join(f"{name}\t\t\t" for name in self.markers)
        xyz = "".join(f"X{i}\tY{i}\tZ{i}\t" for i in range(1, len(self.markers) + 1))
        first = f"PathFileType\t4\t(X/Y/Z)\t{self.path.name}"
        if self.comment:
            first += f"\t{self.comment}"
        return (
            f"{first}\n"
            + "\t".join(HEADER_KEYS)
            + "\n"
            + "\t".join(str(v) for v in values)
            + "\n"
            + f"Frame#\tTime\t{names}\n"
            + f"\t\t{xyz}\n\n"
        )

    def write(self, times_s: np.ndarray, positions_m: np.ndarray) -> None:
        """Append frames: ``times_s`` (n,) seconds, ``positions_m`` (n, markers, 3) metres with
        NaN for a missing marker (a marker with any NaN coordinate is written as missing)."""
        n = len(times_s)
        values = np.asarray(positions_m, dtype=np.float64) * UNITS[self.units]
        cells = np.char.mod("%.6f", values)
        cells[np.repeat(~np.isfinite(values).all(axis=2, keepdims=True), 3, axis=2)] = ""
        cells = cells.reshape(n, -1)
        frames = np.arange(self.written + 1, self.written + n + 1)
        self._file.writelines(
            f"{frame}\t{t:.9f}\t" + "\t".join(row) + "\t\n"
            for frame, t, row in zip(frames, times_s, cells.tolist(), strict=True)
        )
        self.written += n

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None and self.written != self.n_frames:
            error = ValueError(
                f"{self.path}: wrote {self.written} frames, the header says {self.n_frames}"
            )
            self._stack.__exit__(type(error), error, None)
            raise error
        self._stack.__exit__(exc_type, exc, tb)
